"""msm-segment end to end on a synthetic frame and a real RealSense frame; its errors and
warnings; the overlay drawing it shares with the main job."""
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from msm_plugin.config import LazyConfig
from msm_plugin.data.frame import find_frames, load_frame
from msm_plugin.data.io import DepthUnitWarning, check_depth_units
from msm_plugin.model_zoo import DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS
from msm_plugin.cli import segment as segment_cli
from msm_plugin.utils.visualize import confidence_heatmap, id_colors, overlay


ROOT = Path(__file__).resolve().parents[2]
REAL = ROOT.parent / "shared" / "real_frames"
CONFIG = ROOT / "configs" / "synthetic" / "msmformer_rgbd.py"
TINY = ["model.backbone.width=4", "model.backbone.embedding_dim=8", "model.pixel_decoder.in_channels=8",
        "model.pixel_decoder.mask_dim=16", "model.transformer_decoder.in_channels=8",
        "model.transformer_decoder.hidden_dim=16", "model.transformer_decoder.mask_dim=16",
        "model.transformer_decoder.nheads=2", "model.transformer_decoder.dim_feedforward=16",
        "model.transformer_decoder.num_layers=1", "model.topk=3", "demo.input_size=[48,64]"]  # the older layout


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A tiny config (YAML) and random weights whose output is forced to several objects."""
    from msm_plugin.config import instantiate

    d = tmp_path_factory.mktemp("model")
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(CONFIG)), TINY)
    cfg.model.score_threshold = 0.0
    torch.manual_seed(0)
    model = instantiate(cfg.model)
    LazyConfig.save(cfg, str(d / "cfg.yaml"))
    torch.save({"model": model.state_dict()}, d / "w.pth")
    return str(d / "cfg.yaml"), str(d / "w.pth")


@pytest.fixture(scope="module")
def synthetic_pair(tmp_path_factory):
    from msm_plugin.scenegen import tabletop_camera
    from msm_plugin.scenegen.raycast import render_view, sample_pose, sample_scene

    d = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(3)
    intr = tabletop_camera(height=60, width=80)
    scene = sample_scene(rng, num_objects=4)
    view = render_view(scene, intr, sample_pose(rng, scene.focus, azimuth=scene.azimuth), rng=rng)
    cv2.imwrite(str(d / "000001-color.png"), view.rgb[..., ::-1])
    cv2.imwrite(str(d / "000001-depth.png"), view.depth_mm)
    (d / "camera_params.json").write_text(json.dumps(
        {"fx": intr.fx, "fy": intr.fy, "x_offset": intr.cx, "y_offset": intr.cy}))
    return d


def _check_outputs(out_dir: Path, stem: str, size):
    label = cv2.imread(str(out_dir / f"{stem}-label.png"), cv2.IMREAD_UNCHANGED)
    assert label is not None and label.dtype == np.uint16 and label.shape == size
    for kind in ("overlay", "confidence"):
        img = cv2.imread(str(out_dir / f"{stem}-{kind}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == size + (3,) and img.dtype == np.uint8
    from pycocotools import mask as mask_utils

    record = json.loads((out_dir / f"{stem}-instances.json").read_text())
    assert sorted(record) == ["frame", "instances", "notes"] and record["frame"] == stem
    assert all(sorted(note) == ["message", "reason", "stage"] for note in record["notes"])
    instances = record["instances"]
    ids = sorted(int(i) for i in np.unique(label) if i > 0)
    assert [inst["id"] for inst in instances] == ids
    for inst in instances:
        assert isinstance(inst["segmentation"]["counts"], str)
        m = mask_utils.decode({"size": inst["segmentation"]["size"],
                               "counts": inst["segmentation"]["counts"].encode("ascii")}).astype(bool)
        np.testing.assert_array_equal(m, label == inst["id"])
        x, y, w, h = inst["bbox"]
        ys, xs = np.nonzero(m)
        assert (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        assert 0.0 <= inst["score"] <= 1.0 and inst["area"] == m.sum()
    return label, instances


def test_demo_on_a_synthetic_pair_writes_well_formed_outputs(tiny_model, synthetic_pair, tmp_path):
    cfg, w = tiny_model
    rc = segment_cli.main(["--config-file", cfg, "--weights", w, "--color", str(synthetic_pair / "000001-color.png"),
                    "--depth", str(synthetic_pair / "000001-depth.png"), "--output", str(tmp_path)])
    assert rc == 0
    label, instances = _check_outputs(tmp_path, "000001", (60, 80))
    assert len(instances) >= 1  # score threshold 0: the random model predicts something


def test_demo_on_a_folder_and_on_rgb_depth_subfolders(tiny_model, synthetic_pair, tmp_path):
    cfg, w = tiny_model
    sub = tmp_path / "sub"
    (sub / "rgb").mkdir(parents=True)
    (sub / "depth").mkdir()
    shutil.copy(synthetic_pair / "000001-color.png", sub / "rgb" / "a.png")
    shutil.copy(synthetic_pair / "000001-depth.png", sub / "depth" / "a.png")
    shutil.copy(synthetic_pair / "camera_params.json", sub)
    for src, stem in ((synthetic_pair, "000001"), (sub, "a")):
        out = tmp_path / f"out_{stem}"
        assert segment_cli.main(["--config-file", cfg, "--weights", w, "--input-dir", str(src), "--output", str(out)]) == 0
        _check_outputs(out, stem, (60, 80))


def test_demo_reads_a_pcd(tiny_model, synthetic_pair, tmp_path):
    from msm_plugin.data import write_pcd
    from msm_plugin.scenegen import depth_to_pcd_xyz, tabletop_camera

    depth = cv2.imread(str(synthetic_pair / "000001-depth.png"), cv2.IMREAD_UNCHANGED)
    rgb = cv2.imread(str(synthetic_pair / "000001-color.png"))[..., ::-1]
    write_pcd(str(tmp_path / "cloud.pcd"), depth_to_pcd_xyz(depth, tabletop_camera(height=60, width=80)),
              np.ascontiguousarray(rgb))
    cfg, w = tiny_model
    assert segment_cli.main(["--config-file", cfg, "--weights", w, "--pcd", str(tmp_path / "cloud.pcd"),
                      "--output", str(tmp_path / "out")]) == 0
    _check_outputs(tmp_path / "out", "cloud", (60, 80))


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/real_frames is absent")
def test_demo_on_a_real_realsense_frame(tiny_model, tmp_path):
    cfg, w = tiny_model
    rc = segment_cli.main(["--config-file", cfg, "--weights", w, "--color", str(REAL / "000000-color.png"),
                    "--depth", str(REAL / "000000-depth.png"), "--camera", str(REAL / "camera_params.json"),
                    "--output", str(tmp_path)])
    assert rc == 0
    _check_outputs(tmp_path, "000000", (480, 640))


def test_missing_file_and_size_mismatch_are_clear_errors(synthetic_pair, tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="nope-depth.png"):
        load_frame(color=str(synthetic_pair / "000001-color.png"), depth=str(tmp_path / "nope-depth.png"),
                        camera={"fx": 1, "fy": 1, "cx": 0, "cy": 0})
    assert segment_cli.main(["--color", str(tmp_path / "x.png"), "--depth", str(tmp_path / "y.png"), "--fx", "1", "--fy",
                      "1", "--cx", "0", "--cy", "0", "--output", str(tmp_path / "o")]) == 2
    assert "x.png" in capsys.readouterr().err
    small = tmp_path / "small-depth.png"
    cv2.imwrite(str(small), np.full((30, 40), 800, np.uint16))
    with pytest.raises(ValueError, match="size mismatch.*80x60.*40x30"):
        load_frame(color=str(synthetic_pair / "000001-color.png"), depth=str(small),
                        camera={"fx": 1, "fy": 1, "cx": 0, "cy": 0})
    with pytest.raises(ValueError, match="no camera intrinsics"):
        load_frame(color=str(synthetic_pair / "000001-color.png"),
                        depth=str(synthetic_pair / "000001-depth.png"), camera=None)


def test_depth_in_metres_or_disparity_warns():
    with pytest.warns(DepthUnitWarning, match="metres"):
        check_depth_units(np.full((4, 4), 1, np.uint16), "d.png")
    with pytest.warns(DepthUnitWarning, match="disparity"):
        check_depth_units(np.full((4, 4), 40000, np.uint16), "d.png")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_depth_units(np.full((4, 4), 900, np.uint16), "d.png")


def test_overlay_colours_ids_and_draws_contours():
    bgr = np.zeros((20, 20, 3), np.uint8)
    label = np.zeros((20, 20), np.int64)
    label[2:8, 2:8] = 1
    label[10:18, 10:18] = 2
    out = overlay(label, bgr, alpha=1.0)
    colors = id_colors(2)
    assert (out[4, 4] == colors[1]).all() and (out[14, 14] == colors[2]).all()
    assert (out[0, 0] == 0).all()
    assert (out[2, 2] == 255).all()  # contour pixel
    assert not (colors[1] == colors[2]).all()
    with pytest.raises(ValueError, match="differ in size"):
        overlay(label[:10], bgr)
    heat = confidence_heatmap(np.linspace(0, 1, 400).reshape(20, 20))
    assert heat.shape == (20, 20, 3) and heat.dtype == np.uint8 and not (heat[0, 0] == heat[-1, -1]).all()


@pytest.mark.skipif(not all(os.path.isfile(f) for f in (DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS)),
                    reason="no shipped model in msm_plugin/model_zoo")
def test_the_shipped_model_runs_without_a_config(synthetic_pair, tmp_path):
    rc = segment_cli.main(["--input-dir", str(synthetic_pair), "--output", str(tmp_path)])
    assert rc == 0
    _check_outputs(tmp_path, "000001", (60, 80))
    cfg = LazyConfig.load(DEFAULT_CONFIG)  # the whole pipeline: 240 x 320, zoom-in, refined with the table plane
    assert list(cfg.model.input_size) == [240, 320] and cfg.model.table_refiner is not None
    assert cfg.model.model._target_.endswith("ZoomInRefiner") and cfg.model.model.crop_size == 96


def test_missing_inputs_are_reported_before_the_model_is_built(tmp_path, capsys):
    assert segment_cli.main(["--config-file", str(CONFIG), "--color", "a.png", "--depth", "b.png", "--fx", "1", "--fy", "1",
                      "--cx", "0", "--cy", "0", "--output", str(tmp_path)]) == 2
    assert "a.png" in capsys.readouterr().err  # missing inputs are reported before the model is built


def test_demo_refine_runs_the_zoom_in_second_stage(tiny_model, synthetic_pair, tmp_path):
    cfg, w = tiny_model
    rc = segment_cli.main(["--config-file", cfg, "--weights", w, "--refine", "--refine-config-file", cfg,
                    "--refine-weights", w, "--input-dir", str(synthetic_pair), "--output", str(tmp_path)])
    assert rc == 0
    _, instances = _check_outputs(tmp_path, "000001", (60, 80))
    assert all(inst["score"] == 1.0 for inst in instances)  # refined label maps carry no scores
    assert segment_cli.main(["--config-file", cfg, "--weights", w, "--refine", "--input-dir", str(synthetic_pair),
                      "--output", str(tmp_path)]) == 2
    # a zoom-in network given and turned off: refused, naming both
    assert segment_cli.main(["--config-file", cfg, "--weights", w, "--refine", "--refine-config-file", cfg,
                      "--refine-weights", w, "--no-zoom-in", "--input-dir", str(synthetic_pair),
                      "--output", str(tmp_path)]) == 2


# ------------------------------------------------------------------ command line: bad inputs
def _segment(*args, preexec_fn=None):
    """Run msm-segment in a fresh process (as a user does); returns the CompletedProcess."""
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run([sys.executable, "-m", "msm_plugin.cli.segment", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=300, preexec_fn=preexec_fn)


def _one_error_line(r, *needles):
    """Exit 2, no traceback, and the error is one line ``msm-segment: error: ...`` (the last on
    stderr, after any log lines) holding every needle."""
    lines = r.stderr.strip().splitlines()
    errors = [line for line in lines if "error" in line.lower()]
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert errors == lines[-1:] and lines[-1].startswith("msm-segment: error: "), r.stderr
    for n in needles:
        assert n in lines[-1], (n, lines[-1])
    assert "wrote" not in r.stdout
    return lines[-1]


def _pair_args(pair):
    return ["--color", pair / "000001-color.png", "--depth", pair / "000001-depth.png"]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs POSIX resource limits")
def test_cli_a_failed_write_exits_non_zero_naming_the_file(tiny_model, synthetic_pair, tmp_path):
    """A full disk, simulated by a 2 KB file size limit: the small label PNG fits, the overlay does not."""
    import resource
    import signal

    def limit_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG

    cfg, w = tiny_model
    out = tmp_path / "out"
    r = _segment("--config-file", cfg, "--weights", w, *_pair_args(synthetic_pair), "--output", out,
                 preexec_fn=limit_file_size)
    _one_error_line(r, f"cannot write '{out / '000001-overlay.png'}'")
    # the frame's four files change together: none of them, nothing half-written, no temporary file
    assert sorted(os.listdir(out)) == []


@pytest.fixture(scope="module")
def error_runs(tmp_path_factory, synthetic_pair):
    """The command lines with a bad input below, run in ONE subprocess (helpers/cli_batch.py:
    the interpreter and torch start once); name -> (returncode, stdout, stderr) as a real run gives."""
    from types import SimpleNamespace

    from helpers.cli_batch import run_batch
    from msm_plugin.data import write_pcd

    work = tmp_path_factory.mktemp("segment_bad_inputs")
    pair = synthetic_pair
    args = ["--color", pair / "000001-color.png", "--depth", pair / "000001-depth.png"]
    (work / "taken").write_text("a file, not a folder")
    (work / "cam_size.json").write_text(json.dumps({"img_width": 640, "img_height": 480, "fx": 50, "fy": 50,
                                                    "cx": 40, "cy": 30}))
    (work / "cam_abc.json").write_text(json.dumps({"fx": "abc", "fy": 50, "x_offset": 40, "y_offset": 30}))
    write_pcd(str(work / "flat.pcd"), np.random.default_rng(0).random((1, 300, 3)).astype(np.float32) + 0.5,
              np.zeros((1, 300, 3), np.uint8))
    cv2.imwrite(str(work / "zero-depth.png"), np.zeros((60, 80), np.uint16))
    (work / "unmatched").mkdir()
    shutil.copy(pair / "000001-depth.png", work / "unmatched" / "000002-depth.png")
    shutil.copy(pair / "000001-color.png", work / "unmatched" / "000003-color.png")
    tool = ROOT / "msm_plugin" / "cli" / "segment.py"
    cases = {
        "unwritable": [tool, "--config-file", CONFIG, "--weights", work / "never-read.pth", *args,
                       "--output", work / "taken" / "out"],
        "fx_0": [tool, *args, "--fx", 0, "--fy", 50, "--cx", 40, "--cy", 30, "--output", work / "o"],
        "camera_size": [tool, *args, "--camera", work / "cam_size.json", "--output", work / "o"],
        "camera_abc": [tool, *args, "--camera", work / "cam_abc.json", "--output", work / "o"],
        "camera_abc_debug": [tool, *args, "--camera", work / "cam_abc.json", "--output", work / "o", "--debug"],
        "flat_pcd": [tool, "--pcd", work / "flat.pcd", "--output", work / "o"],
        "zero_depth": [tool, "--color", pair / "000001-color.png", "--depth", work / "zero-depth.png",
                       "--camera", pair / "camera_params.json", "--output", work / "o"],
        "unmatched": [tool, "--input-dir", work / "unmatched", "--output", work / "o"],
    }
    results = run_batch([{"argv": argv} for argv in cases.values()], work)
    runs = {name: SimpleNamespace(returncode=r["rc"], stdout=r["stdout"], stderr=r["stderr"])
            for name, r in zip(cases, results)}
    return runs, work, pair


def test_cli_an_unwritable_output_folder_fails_before_the_model(error_runs):
    runs, _, _ = error_runs
    _one_error_line(runs["unwritable"], "output folder", "taken/out", "not writable")


def test_cli_bad_intrinsics_are_refused(error_runs):
    runs, _, _ = error_runs
    _one_error_line(runs["fx_0"], "--fx/--fy/--cx/--cy", "camera fx = 0.0", "> 0")
    _one_error_line(runs["camera_size"], "000001-depth.png", "frame is 80x60", "for 640x480 images (img_width/img_height)")


def test_cli_a_camera_value_that_is_not_a_number_names_file_and_key(error_runs):
    runs, work, _ = error_runs
    _one_error_line(runs["camera_abc"], str(work / "cam_abc.json"), "'fx' is 'abc', not a number")
    r = runs["camera_abc_debug"]
    assert r.returncode != 0 and "Traceback" in r.stderr and "'fx' is 'abc'" in r.stderr


def test_cli_an_unorganised_pcd_is_refused(error_runs):
    runs, _, _ = error_runs
    _one_error_line(runs["flat_pcd"], "flat.pcd", "unorganised point cloud (WIDTH 300 x HEIGHT 1)")


def test_cli_a_frame_without_depth_is_refused(error_runs):
    runs, _, _ = error_runs
    _one_error_line(runs["zero_depth"], "zero-depth.png", "no valid depth", "--allow-missing-depth")


def test_cli_a_folder_of_unmatched_files_is_an_error_listing_them(error_runs):
    runs, _, _ = error_runs
    _one_error_line(runs["unmatched"], "no frames in", "unmatched: 000002-depth.png, 000003-color.png")


def test_cli_float_depth_colour_only_frames_and_unmatched_files(tiny_model, synthetic_pair, tmp_path):
    """One folder: float32 metres TIFF depth, an all-zero depth allowed with --allow-missing-depth,
    and a depth file without a colour file (skipped with a warning naming it)."""
    src = tmp_path / "in"
    src.mkdir()
    depth_mm = cv2.imread(str(synthetic_pair / "000001-depth.png"), cv2.IMREAD_UNCHANGED)
    for stem in ("000001", "000002"):
        shutil.copy(synthetic_pair / "000001-color.png", src / f"{stem}-color.png")
    assert cv2.imwrite(str(src / "000001-depth.tiff"), depth_mm.astype(np.float32) / 1000)
    cv2.imwrite(str(src / "000002-depth.png"), np.zeros_like(depth_mm))
    shutil.copy(synthetic_pair / "000001-depth.png", src / "000003-depth.png")
    shutil.copy(synthetic_pair / "camera_params.json", src)
    cfg, w = tiny_model
    r = _segment("--config-file", cfg, "--weights", w, "--input-dir", src, "--output", tmp_path / "out",
                 "--allow-missing-depth")
    assert r.returncode == 0, r.stderr
    assert "wrote 2 frame(s)" in r.stdout
    assert "000001-depth.tiff: float32 depth, read as metres" in r.stderr
    assert "msm-segment: 000002 has no valid depth; its result is from colour alone" in r.stderr
    assert "msm-segment: warning:" in r.stderr and "skipped 1 colour/depth file(s)" in r.stderr
    assert "000003-depth.png" in r.stderr and "Traceback" not in r.stderr
    for stem in ("000001", "000002"):
        _check_outputs(tmp_path / "out", stem, (60, 80))


def test_the_predictor_resizes_as_the_mapper_does(synthetic_pair):
    from msm_plugin.inference import Predictor
    from msm_plugin.data import read_camera_json
    from msm_plugin.data.transforms import resize_rgbd

    frame = load_frame(color=str(synthetic_pair / "000001-color.png"),
                            depth=str(synthetic_pair / "000001-depth.png"),
                            camera=read_camera_json(str(synthetic_pair / "camera_params.json")))
    seen = {}

    def model(inputs):
        seen.update(inputs[0])
        h, w = inputs[0]["image"].shape[1:]
        return [{"label_map": torch.zeros(60, 80, dtype=torch.long),
                 "instances": {"scores": torch.zeros(0)}, "confidence": torch.zeros(h, w)}]

    # sides within INPUT_SIZE_RANGE, the frame's 4:3 (another aspect is padded: tests/modeling/test_time)
    out = Predictor.from_model(model, input_size=(48, 64))(frame)
    bgr, xyz = resize_rgbd(frame.bgr, frame.xyz, (48, 64))
    np.testing.assert_array_equal(seen["image"].numpy().transpose(1, 2, 0), bgr)
    np.testing.assert_array_equal(seen["xyz"].numpy().transpose(1, 2, 0), xyz)
    assert (seen["height"], seen["width"]) == (60, 80) and out.confidence.shape == (60, 80)


def test_find_frames_warns_about_unmatched_files(synthetic_pair, tmp_path):
    for name in ("000001-color.png", "000001-depth.png"):
        shutil.copy(synthetic_pair / name, tmp_path / name)
    shutil.copy(synthetic_pair / "000001-depth.png", tmp_path / "000009-depth.png")
    (tmp_path / "cloud.pcd").write_text("")
    with pytest.warns(UserWarning) as record:
        frames = find_frames(str(tmp_path))
    assert frames == [{"color": str(tmp_path / "000001-color.png"), "depth": str(tmp_path / "000001-depth.png")}]
    text = " | ".join(str(w.message) for w in record)
    assert "skipped 1 colour/depth file(s) without a partner of the same name: 000009-depth.png" in text
    assert "ignoring its 1 .pcd files" in text


def test_demo_precision_bf16_writes_the_same_outputs_shape(tiny_model, synthetic_pair, tmp_path):
    cfg, w = tiny_model
    args = ["--config-file", cfg, "--weights", w, "--color", str(synthetic_pair / "000001-color.png"),
            "--depth", str(synthetic_pair / "000001-depth.png")]
    assert segment_cli.main(args + ["--output", str(tmp_path / "bf16"), "--precision", "bf16"]) == 0
    _check_outputs(tmp_path / "bf16", "000001", (60, 80))
    with pytest.raises(SystemExit):  # argparse refuses an unknown precision
        segment_cli.argument_parser().parse_args(args + ["--output", str(tmp_path), "--precision", "fp16"])
