"""The onnxruntime backend runs the pipeline it says it runs: tools/export_onnx.py exports a
config's whole pipeline (a ZoomInRefiner's two networks, the first stage's metadata naming the
zoom-in graph and its paste rule), msm-segment runs it as torch does, refuses a missing zoom-in
graph (unless --no-zoom-in) and a graph given in the other's place, and the export's size and
opset are what the command line says or one line. All as real command lines, in one batch."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers.cli_batch import one_line, run_batch
from helpers.tiny_model import box_frame, save_tiny_model
from helpers.tiny_pipeline import save_tiny_pipeline

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from msm_plugin.export import OnnxRuntimeModel, build_onnxruntime_predictor, export_model_files  # noqa: E402
from msm_plugin.modeling.zoom_in import ZoomInRefiner  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SEGMENT, EXPORT = ROOT / "msm_plugin" / "cli" / "segment.py", ROOT / "tools" / "export_onnx.py"
RULE = {"crop_size": 64, "keep_unrefined": True, "min_inside": 0.45}  # the tiny pipeline's (not the shipped 96, 0.3)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(folder, case name -> result) of every command line, in one subprocess."""
    d = tmp_path_factory.mktemp("onnx_pipeline")
    pipeline, pipeline_weights = save_tiny_pipeline(d)
    plain, plain_weights = save_tiny_model(d)
    # in-process exports for the cases that need a changed folder: the first stage alone, a
    # pipeline-less model
    (d / "alone").mkdir()
    export_model_files(pipeline, pipeline_weights, str(d / "alone" / "m.onnx"))
    (d / "alone" / "m.zoom_in.onnx").unlink()
    export_model_files(plain, plain_weights, str(d / "plain.onnx"))
    frame, _ = box_frame()
    cv2.imwrite(str(d / "000001-color.png"), frame.bgr)
    cv2.imwrite(str(d / "000001-depth.png"), np.round(frame.xyz[..., 2] * 1000).astype(np.uint16))
    (d / "camera_params.json").write_text(json.dumps({"fx": 100.0, "fy": 100.0, "x_offset": 64.0, "y_offset": 48.0}))
    pair = ["--color", d / "000001-color.png", "--depth", d / "000001-depth.png", "--camera", d / "camera_params.json"]
    onnx = [SEGMENT, *pair, "--backend", "onnxruntime"]
    # on this frame the tiny networks' masks all go to the table refiner, which replaces them by
    # its own objects: off, so that the label maps show what the zoom-in did
    bare = "--no-table-refine"
    plain_export = [EXPORT, "--config-file", plain, "--weights", plain_weights]
    cases = {
        "export": [EXPORT, "--config-file", pipeline, "--weights", pipeline_weights, "--output", d / "m.onnx"],
        "export_480": [*plain_export, "--output", d / "big.onnx", "--height", 480, "--width", 640],
        "opset_5": [*plain_export, "--output", d / "x.onnx", "--opset", 5],
        "opset_99": [*plain_export, "--output", d / "x.onnx", "--opset", 99],
        "size_20000": [*plain_export, "--output", d / "x.onnx", "--height", 20000, "--width", 20000],
        "size_0": [*plain_export, "--output", d / "x.onnx", "--height", 0, "--width", 0],
        "torch": [SEGMENT, *pair, "--config-file", pipeline, "--weights", pipeline_weights, bare,
                  "--output", d / "torch"],
        "onnx": [*onnx, "--onnx", d / "m.onnx", bare, "--output", d / "onnx"],
        "onnx_given": [*onnx, "--onnx", d / "m.onnx", "--zoom-in-onnx", d / "m.zoom_in.onnx", bare,
                       "--output", d / "given"],
        "missing": [*onnx, "--onnx", d / "alone" / "m.onnx", "--output", d / "x"],
        "no_zoom_in": [*onnx, "--onnx", d / "alone" / "m.onnx", "--no-zoom-in", bare, "--output", d / "no_zoom"],
        "torch_no_zoom_in": [SEGMENT, *pair, "--config-file", pipeline, "--weights", pipeline_weights, "--no-zoom-in",
                             bare, "--output", d / "torch_no_zoom"],
        "zoom_as_first": [*onnx, "--onnx", d / "m.zoom_in.onnx", "--output", d / "x"],
        "first_as_zoom": [*onnx, "--onnx", d / "m.onnx", "--zoom-in-onnx", d / "m.onnx", "--output", d / "x"],
        "zoom_for_plain": [*onnx, "--onnx", d / "plain.onnx", "--zoom-in-onnx", d / "m.zoom_in.onnx", "--output",
                           d / "x"],
        "zoom_and_no": [*onnx, "--onnx", d / "m.onnx", "--zoom-in-onnx", d / "m.zoom_in.onnx", "--no-zoom-in",
                        "--output", d / "x"],
        # the 480 x 640 export resizes the frame to its own input size, which its graph takes
        "run_480": [*onnx, "--onnx", d / "big.onnx", "--output", d / "big"],
    }
    results = run_batch([{"argv": argv} for argv in cases.values()], d)
    return d, dict(zip(cases, results))


def _ok(result):
    assert result["rc"] == 0 and "Traceback" not in result["stderr"], result["stderr"][-3000:]


def test_export_writes_the_zoom_in_graph_beside_the_first_stage_with_its_rule(run):
    d, results = run
    _ok(results["export"])
    first, zoom = OnnxRuntimeModel(onnx_file=str(d / "m.onnx")), OnnxRuntimeModel(onnx_file=str(d / "m.zoom_in.onnx"))
    assert first.metadata.graph == "first_stage" and zoom.metadata.graph == "zoom_in"
    assert first.metadata.zoom_in_graph == "m.zoom_in.onnx"
    assert {k: first.metadata.zoom_in_rule[k] for k in RULE} == RULE
    assert zoom.input_size == (64, 64) and zoom.fixed_size == (64, 64)  # at the crop size
    assert zoom.metadata.table_refiner is None and first.metadata.table_refiner is not None
    assert "m.zoom_in.onnx" in results["export"]["stdout"]


def test_msm_segment_onnx_runs_the_zoom_in_the_metadata_promises_as_torch_does(run):
    d, results = run
    for name in ("torch", "onnx", "onnx_given"):
        _ok(results[name])
    for name in ("000001-label.png", "000001-instances.json"):
        torch_bytes = (d / "torch" / name).read_bytes()
        assert (d / "onnx" / name).read_bytes() == torch_bytes, name
        assert (d / "given" / name).read_bytes() == torch_bytes, name
    # the paste rule comes from the metadata (not msm-segment's constants: 96 or 224, min_inside 0.3)
    zoom = build_onnxruntime_predictor(str(d / "m.onnx"), num_threads=1).model.model
    assert isinstance(zoom, ZoomInRefiner) and isinstance(zoom.second_stage, OnnxRuntimeModel)
    assert {k: getattr(zoom, k) for k in RULE} == RULE
    assert zoom.second_stage.onnx_file == str(d / "m.zoom_in.onnx")


def test_a_missing_zoom_in_graph_is_refused_unless_no_zoom_in(run):
    d, results = run
    line = one_line(results["missing"], "msm-segment")
    assert str(d / "alone" / "m.onnx") in line and "m.zoom_in.onnx" in line and "missing" in line
    assert "--no-zoom-in" in line
    _ok(results["no_zoom_in"])
    _ok(results["torch_no_zoom_in"])
    # the first stage alone, as torch runs it (its scores equal up to float rounding)
    assert (d / "no_zoom" / "000001-label.png").read_bytes() == (d / "torch_no_zoom" / "000001-label.png").read_bytes()
    a, b = (json.loads((d / n / "000001-instances.json").read_text())["instances"]
            for n in ("no_zoom", "torch_no_zoom"))
    assert [(x["id"], x["area"], x["bbox"]) for x in a] == [(x["id"], x["area"], x["bbox"]) for x in b]
    np.testing.assert_allclose([x["score"] for x in a], [x["score"] for x in b], rtol=1e-5)
    # and the zoom-in changes the result: leaving it out is not the same pipeline
    assert (d / "no_zoom" / "000001-label.png").read_bytes() != (d / "onnx" / "000001-label.png").read_bytes()
    predictor = build_onnxruntime_predictor(str(d / "alone" / "m.onnx"), zoom_in=False, num_threads=1)
    assert isinstance(predictor.model.model, OnnxRuntimeModel)


def test_a_graph_given_in_the_others_place_is_refused_naming_the_file_and_its_kind(run):
    d, results = run
    line = one_line(results["zoom_as_first"], "msm-segment")
    assert str(d / "m.zoom_in.onnx") in line and "zoom-in graph" in line and "not a first stage" in line
    line = one_line(results["first_as_zoom"], "msm-segment")
    assert str(d / "m.onnx") in line and "first-stage graph" in line and "not a zoom-in graph" in line
    line = one_line(results["zoom_for_plain"], "msm-segment")
    assert str(d / "plain.onnx") in line and "has no zoom-in" in line
    assert "--no-zoom-in" in one_line(results["zoom_and_no"], "msm-segment")


def test_export_size_is_the_command_lines_and_bad_sizes_or_opsets_are_one_line(run):
    d, results = run
    _ok(results["export_480"])
    big = OnnxRuntimeModel(onnx_file=str(d / "big.onnx"))
    assert big.input_size == (480, 640) and big.fixed_size == (480, 640)
    _ok(results["run_480"])
    assert (d / "big" / "000001-label.png").is_file()
    for name, words in (("opset_5", ("--opset 5", "between 16 and")), ("opset_99", ("--opset 99", "between 16 and")),
                        ("size_20000", ("20000x20000", "between 32 and 4096")),
                        ("size_0", ("0x0", "between 32 and 4096"))):
        line = one_line(results[name], "export_onnx.py")
        assert all(w in line for w in words), line
    assert not (d / "x.onnx").exists()
    shutil.rmtree(d / "alone")
