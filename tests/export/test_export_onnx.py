"""ONNX export of MSMFormer's networks and their onnxruntime runner, in real onnxruntime: the
graph's outputs against torch (the shipped pipeline's first stage and seeded published-size
models), the shared post-processing's label maps on the real frames (the shipped pipeline with
and without its zoom-in graph), the runner's contract and errors, and the two command lines
(tools/export_onnx.py, msm-segment --backend onnxruntime). The metadata's schema and hostile
files: test_onnx_metadata.py; a tiny pipeline's zoom-in and the export's checks: test_onnx_pipeline.py."""
import json

import numpy as np
import pytest
import torch

from helpers.shared_data import FRAMES, ROOT, load_file_module
from helpers.tiny_model import box_frame, save_tiny_model
from helpers.tolerance import assert_close_scaled

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from msm_plugin.config import LazyConfig, instantiate  # noqa: E402
from msm_plugin.export import (OnnxRuntimeModel, build_first_stage, build_onnxruntime_predictor,  # noqa: E402
                               export_model_files, export_onnx, load_first_stage)
from msm_plugin.inference import Predictor  # noqa: E402
from msm_plugin.inference.predictor import build_model, zoom_in_rule  # noqa: E402
from msm_plugin.model_zoo import DEFAULT_CONFIG  # noqa: E402
from msm_plugin.modeling.test_time import trained_model  # noqa: E402
from msm_plugin.utils.errors import UserInputError  # noqa: E402

# float32 whole networks (tests/tolerance.py); the kappa = 30 decoder's masks amplify rounding
RTOL = 1e-4
# the shipped weights at 240 x 320: onnxruntime differs from torch by up to 3.4e-4 of the masks'
# scale (1e-5 at 160 x 224, torch's own float32 against float64 3e-6), most likely a pixel of a
# thresholded cross-attention mask (sigmoid < 0.5) that rounding flips between the two
SHIPPED_RTOL = 1e-3
THREADS = 1


def _rgbd_input(h, w, seed=0, **extra):
    """A model input: random colours on a tilted plane 0.6-1.2 m away."""
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (3, h, w), dtype=torch.uint8, generator=g)
    v, u = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    z = 0.9 + 0.3 * v
    xyz = torch.stack((u * 0.5 * z, v * 0.4 * z, z)).float()
    return {"image": image, "xyz": xyz, **extra}


def _assert_raw_close(got, expected, rtol=RTOL):
    for key in ("pred_logits", "pred_masks"):
        assert_close_scaled(got[key], expected[key], rtol, msg=key)


# ---------------------------------------------------------------- the shipped model
@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """(the shipped pipeline's first-stage MSMFormer in torch, the pipeline exported with free
    height and width: shipped.onnx traced at its input size 240 x 320, shipped.zoom_in.onnx at
    its crop size 96 x 96 beside it)."""
    path = tmp_path_factory.mktemp("onnx") / "shipped.onnx"
    export_model_files(DEFAULT_CONFIG, None, str(path), dynamic=True)
    model = trained_model(build_model(DEFAULT_CONFIG)).first_stage
    return model, str(path)


def test_shipped_model_in_onnxruntime_matches_torch_at_240x320_and_another_size(shipped):
    model, path = shipped
    runner = OnnxRuntimeModel(onnx_file=path, num_threads=THREADS)
    for size in ((240, 320), (160, 224)):
        inputs = [_rgbd_input(*size)]
        with torch.no_grad():
            expected = model.raw_outputs(inputs)  # its own attention ("sdpa"), not the export's
        got = runner.raw_outputs(inputs)
        assert got["pred_masks"].shape == expected["pred_masks"].shape
        _assert_raw_close(got, expected, SHIPPED_RTOL)


def test_the_file_carries_the_preprocessing_and_the_test_time_stages(shipped):
    model, path = shipped
    runner = OnnxRuntimeModel(onnx_file=path)
    assert runner.input_format == "rgbd" and runner.input_names == ["image", "xyz"]
    assert torch.equal(runner.pixel_mean, model.pixel_mean) and torch.equal(runner.pixel_std, model.pixel_std)
    assert runner.size_divisibility == model.size_divisibility and runner.fixed_size is None
    assert (runner.score_threshold, runner.topk, runner.overlap_threshold) == (
        model.score_threshold, model.topk, model.overlap_threshold)
    assert runner.input_size == (240, 320)
    # the test-time stages travel with the config's settings: the refiners and the zoom-in's rule
    wrapper = build_model(DEFAULT_CONFIG)
    edge, final_edge = runner.build_edge_refiners()
    for got, want in ((runner.build_table_refiner(), wrapper.table_refiner), (edge, wrapper.edge_refiner),
                      (final_edge, wrapper.final_edge_refiner)):
        assert (got is None) == (want is None)
        if want is not None:
            assert type(got) is type(want) and vars(got) == vars(want)
    assert runner.metadata.zoom_in_graph == "shipped.zoom_in.onnx"
    from torch import nn

    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    def rule_of(kwargs):  # every setting of a ZoomInRefiner with these keywords (the file has them all)
        z = ZoomInRefiner(first_stage=nn.Identity(), second_stage=nn.Identity(), **kwargs)
        return {k: v for k, v in vars(z).items() if not k.startswith("_") and k != "training"}

    assert rule_of(runner.metadata.zoom_in_rule) == rule_of(zoom_in_rule())
    assert OnnxRuntimeModel(onnx_file=path, score_threshold=0.9).score_threshold == 0.9


@pytest.mark.skipif(not (FRAMES / "camera_params.json").is_file(), reason="../shared/real_frames is absent")
def test_label_maps_equal_torch_on_the_real_frames(shipped):
    from msm_plugin.data.camera import read_camera_json
    from msm_plugin.data.frame import find_frames, load_frame

    _, path = shipped
    torch_predictor = Predictor(zoom_in=False)  # msm-segment --no-zoom-in: the first stage alone
    onnx_predictor = build_onnxruntime_predictor(path, num_threads=THREADS, zoom_in=False)
    camera = read_camera_json(str(FRAMES / "camera_params.json"))
    # two frames of ten objects each, two scenes (the zoom-in graph's test below takes a third)
    jobs = [j for j in find_frames(str(FRAMES)) if any(n in str(j) for n in ("000000", "000003"))]
    assert len(jobs) == 2
    for job in jobs:
        frame = load_frame(camera=camera, **job)
        a, b = torch_predictor(frame), onnx_predictor(frame)
        assert a.label_map.max() >= 1, frame.name
        np.testing.assert_array_equal(b.model_label_map, a.model_label_map, err_msg=frame.name)
        np.testing.assert_array_equal(b.label_map, a.label_map, err_msg=frame.name)
        assert b.scores.keys() == a.scores.keys()
        assert_close_scaled(b.confidence, a.confidence, RTOL, msg=frame.name)


@pytest.mark.skipif(not (FRAMES / "camera_params.json").is_file(), reason="../shared/real_frames is absent")
def test_the_exported_pipeline_gives_msm_segments_default_label_maps(shipped):
    from msm_plugin.data.camera import read_camera_json
    from msm_plugin.data.frame import find_frames, load_frame

    _, path = shipped
    zoom = OnnxRuntimeModel(onnx_file=path.replace(".onnx", ".zoom_in.onnx"))
    assert zoom.metadata.graph == "zoom_in" and zoom.input_size == (96, 96)  # the pipeline's crop size
    torch_predictor = Predictor()  # msm-segment's default: the shipped pipeline, zoom-in included
    onnx_predictor = build_onnxruntime_predictor(path, num_threads=THREADS)  # finds the zoom-in graph beside it
    camera = read_camera_json(str(FRAMES / "camera_params.json"))
    jobs = [j for j in find_frames(str(FRAMES)) if "000006" in str(j)]  # 13 objects
    assert jobs
    for job in jobs:
        frame = load_frame(camera=camera, **job)
        a, b = torch_predictor(frame), onnx_predictor(frame)
        assert not np.array_equal(a.stage_label_maps["model"], a.model_label_map)  # the zoom-in changed masks
        np.testing.assert_array_equal(b.stage_label_maps["model"], a.stage_label_maps["model"], err_msg=frame.name)
        np.testing.assert_array_equal(b.label_map, a.label_map, err_msg=frame.name)


# ---------------------------------------------------------------- published sizes
def _seeded(config_name, overrides=()):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(ROOT / "configs" / "tabletop" / config_name)), list(overrides))
    torch.manual_seed(0)
    model = instantiate(cfg.model).eval()
    return cfg, model


def test_published_size_rgbd_model_matches_torch_at_240x320(tmp_path):
    """configs/tabletop/msmformer_rgbd.py, seeded: traced small with free height and width
    (tracing costs a forward pass), run at 240 x 320 against torch's default attention."""
    torch.set_num_threads(2)
    cfg, model = _seeded("msmformer_rgbd.py")
    first_stage = build_first_stage(cfg.model, weights=model.state_dict())
    path = str(tmp_path / "rgbd.onnx")
    # the check of a dynamic export runs at another size; this test runs at one
    export_onnx(first_stage, path, height=32, width=32, dynamic=True, check_dynamic=False)
    del first_stage
    inputs = [_rgbd_input(240, 320)]
    got = OnnxRuntimeModel(onnx_file=path, num_threads=2).raw_outputs(inputs)
    with torch.no_grad():
        expected = model.raw_outputs(inputs)
    assert got["pred_logits"].shape == (1, 100, 3) and got["pred_masks"].shape == (1, 100, 256, 320)
    _assert_raw_close(got, expected)


def test_published_size_rgb_model_exports_at_a_fixed_size_only(tmp_path):
    """configs/tabletop/msmformer_rgb.py (ResNet-50, deformable-attention pixel decoder),
    seeded: its graph keeps the traced size, so --dynamic is refused; a fixed size matches."""
    torch.set_num_threads(2)
    # the refusal is the deformable pixel decoder's (its level shapes become constants): shown on
    # the same architecture with one encoder and one decoder layer, half the cost of the full one
    cfg, model = _seeded("msmformer_rgb.py", ["model.pixel_decoder.transformer_enc_layers=1",
                                             "model.transformer_decoder.num_layers=1"])
    first_stage = build_first_stage(cfg.model, weights=model.state_dict())
    with pytest.raises(UserInputError, match="keeps the traced input size"):
        export_onnx(first_stage, str(tmp_path / "dyn.onnx"), height=32, width=32, dynamic=True)
    assert not (tmp_path / "dyn.onnx").exists()
    cfg, model = _seeded("msmformer_rgb.py")
    first_stage = build_first_stage(cfg.model, weights=model.state_dict())
    path = str(tmp_path / "rgb.onnx")
    export_onnx(first_stage, path, height=64, width=96)
    runner = OnnxRuntimeModel(onnx_file=path, num_threads=2)
    assert runner.input_names == ["image"] and runner.fixed_size == (64, 96)
    g = torch.Generator().manual_seed(1)
    inputs = [{"image": torch.randint(0, 256, (3, 64, 96), dtype=torch.uint8, generator=g)}]
    with torch.no_grad():
        expected = model.raw_outputs(inputs)
    _assert_raw_close(runner.raw_outputs(inputs), expected)


# ---------------------------------------------------------------- the runner's contract (tiny model)
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(config, weights, MSMFormer, a fixed 48 x 64 export, a dynamic export) of a tiny seeded model."""
    d = tmp_path_factory.mktemp("tiny")
    cfg, weights = save_tiny_model(d)
    first_stage, test_time = load_first_stage(cfg, weights)
    export_onnx(first_stage, str(d / "fixed.onnx"), height=48, width=64, test_time=test_time)
    export_onnx(first_stage, str(d / "dynamic.onnx"), height=48, width=64, dynamic=True, test_time=test_time)
    return cfg, weights, trained_model(build_model(cfg, weights)), str(d / "fixed.onnx"), str(d / "dynamic.onnx")


def test_runner_outputs_follow_the_model_contract_on_a_batch(tiny):
    _, _, model, _, dynamic = tiny
    runner = OnnxRuntimeModel(onnx_file=dynamic, num_threads=THREADS)
    inputs = [_rgbd_input(48, 64, seed=0, height=60, width=80), _rgbd_input(40, 56, seed=1)]
    with torch.no_grad():
        expected = model(inputs)
    got = runner(inputs)
    assert len(got) == 2
    for a, b, size in zip(got, expected, ((60, 80), (40, 56))):
        assert a["label_map"].shape == size and a["label_map"].dtype == torch.int64
        assert a["instances"]["masks"].dtype == torch.bool and a["instances"]["masks"].shape[1:] == size
        assert a["instances"]["masks"].shape[0] == a["instances"]["scores"].shape[0] >= 1
        assert torch.equal(a["label_map"], b["label_map"])
        assert_close_scaled(a["instances"]["scores"], b["instances"]["scores"], RTOL)
        assert_close_scaled(a["confidence"], b["confidence"], RTOL)


def test_a_fixed_size_graph_refuses_another_size_naming_the_file(tiny):
    _, _, _, fixed, _ = tiny
    runner = OnnxRuntimeModel(onnx_file=fixed, num_threads=THREADS)
    assert runner.fixed_size == (64, 64)  # 48 x 64 padded to 32
    assert len(runner([_rgbd_input(48, 64)])) == 1
    with pytest.raises(UserInputError, match=r"fixed.onnx.*64x64.*96x128"):
        runner([_rgbd_input(96, 128)])


def test_runner_errors_name_the_file(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        OnnxRuntimeModel(onnx_file=str(tmp_path / "missing.onnx"))
    (tmp_path / "junk.onnx").write_bytes(b"not a graph")
    with pytest.raises(UserInputError, match="junk.onnx.*cannot load"):
        OnnxRuntimeModel(onnx_file=str(tmp_path / "junk.onnx"))
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(tmp_path / "other.onnx"))
    with pytest.raises(UserInputError, match="other.onnx.*not written by tools/export_onnx.py"):
        OnnxRuntimeModel(onnx_file=str(tmp_path / "other.onnx"))
    with pytest.raises(UserInputError, match="CPU"):
        OnnxRuntimeModel.to(object.__new__(OnnxRuntimeModel), "cuda")


# ---------------------------------------------------------------- the command lines
def test_export_cli_and_msm_segment_onnxruntime_give_the_torch_outputs(tiny, tmp_path):
    import cv2

    from msm_plugin.cli import segment as segment_cli

    cfg, weights, _, _, _ = tiny
    export_cli = load_file_module(ROOT / "tools" / "export_onnx.py", "export_onnx_cli")
    onnx_file = tmp_path / "cli.onnx"
    assert export_cli.main(["--config-file", cfg, "--weights", weights, "--output", str(onnx_file)]) == 0
    meta = json.loads(OnnxRuntimeModel(onnx_file=str(onnx_file)).session.get_modelmeta()
                      .custom_metadata_map["msm_plugin"])
    assert meta["fixed_size"] == [64, 64] and meta["input_size"] == [48, 64]  # the config's input size
    with pytest.raises(SystemExit):
        export_cli.main(["--config-file", cfg, "--output", str(tmp_path / "x.onnx")])  # no --weights
    assert not (tmp_path / "x.onnx").exists()

    frame, _ = box_frame()
    cv2.imwrite(str(tmp_path / "000001-color.png"), frame.bgr)
    cv2.imwrite(str(tmp_path / "000001-depth.png"), np.round(frame.xyz[..., 2] * 1000).astype(np.uint16))
    camera = {"fx": 100.0, "fy": 100.0, "x_offset": 64.0, "y_offset": 48.0}
    (tmp_path / "camera_params.json").write_text(json.dumps(camera))
    args = ["--color", str(tmp_path / "000001-color.png"), "--depth", str(tmp_path / "000001-depth.png"),
            "--camera", str(tmp_path / "camera_params.json")]
    assert segment_cli.main(args + ["--config-file", cfg, "--weights", weights, "--output", str(tmp_path / "torch")]) == 0
    assert segment_cli.main(args + ["--backend", "onnxruntime", "--onnx", str(onnx_file), "--output",
                             str(tmp_path / "onnx")]) == 0
    for name in ("000001-label.png", "000001-instances.json"):
        a = (tmp_path / "torch" / name).read_bytes()
        assert a == (tmp_path / "onnx" / name).read_bytes(), name
    assert segment_cli.main(args + ["--backend", "onnxruntime", "--output", str(tmp_path / "x")]) == 2  # no --onnx
    assert segment_cli.main(args + ["--onnx", str(onnx_file), "--output", str(tmp_path / "x")]) == 2  # no --backend
    assert segment_cli.main(args + ["--zoom-in-onnx", str(onnx_file), "--output", str(tmp_path / "x")]) == 2


# ---------------------------------------------------------------- the benchmark
def test_bench_deploy_runs_both_backends_and_names_the_cpu(tmp_path, capsys):
    bench = load_file_module(ROOT / "bench" / "bench_deploy.py", "bench_deploy")
    out = tmp_path / "deploy.json"
    bench.main(["--models", "shipped", "--size", "64x96", "--warmup", "0", "--repeats", "1", "--threads", "1",
                "--json", str(out)])
    data = json.loads(out.read_text())
    assert data["meta"]["cpu"] == bench.cpu_name() and data["meta"]["cpu"]
    torch_row, onnx_row = data["results"]
    assert (torch_row["backend"], onnx_row["backend"]) == ("torch", "onnxruntime")
    for r in (torch_row, onnx_row):
        assert "error" not in r, r.get("error")
        assert r["median_s"]["total"] > 0 and r["peak_rss_mb"] > 0
    assert onnx_row["label_map_equal"] and onnx_row["export_s"] > 0
    assert onnx_row["max_abs_diff"]["pred_logits"] < 1e-3 and onnx_row["max_abs_diff"]["pred_masks"] < 1e-2
    assert f"CPU: {data['meta']['cpu']}" in capsys.readouterr().out
