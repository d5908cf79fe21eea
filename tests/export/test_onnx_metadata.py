"""An .onnx file is data: its metadata is a typed, versioned schema of plain values, from which
only msm_plugin's own test-time stages are built. A hostile file naming a callable (the older
layout's ``_target_`` specs, or one smuggled into a stage's keyword values) runs nothing, through
the Python API and msm-segment's real command line (also with --no-table-refine); garbage in any
field is one line naming the file and the field. (The ROS node's backend: tests/ros/test_ros_onnx.py.)"""
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers.cli_batch import one_line, run_batch
from helpers.tiny_model import box_frame, save_tiny_model

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import onnx  # noqa: E402

from msm_plugin.export import (METADATA_KEY, OnnxMetadata, OnnxRuntimeModel, build_onnxruntime_predictor,  # noqa: E402
                               export_onnx, load_first_stage)
from msm_plugin.modeling.test_time import EdgeRefiner, TableRefiner  # noqa: E402
from msm_plugin.utils.errors import UserInputError  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SEGMENT = ROOT / "msm_plugin" / "cli" / "segment.py"


def with_metadata(src: Path, dst: Path, text: str) -> str:
    """A copy of the graph ``src`` whose metadata entry is ``text``."""
    proto = onnx.load(str(src))
    for entry in proto.metadata_props:
        if entry.key == METADATA_KEY:
            entry.value = text
    onnx.save(proto, str(dst))
    return str(dst)


def hostile_old_layout(meta: dict, marker: Path) -> dict:
    """The first layout (format_version 1): the test-time stages as ``_target_`` specs, here
    naming os.system and subprocess.run, each of which would create ``marker``."""
    old = {k: v for k, v in meta.items() if k not in ("schema_version", "graph", "zoom_in")}
    old.update({"format_version": 1, "input_names": ["image", "xyz"], "output_names": ["pred_logits", "pred_masks"],
                "table_refiner": {"_target_": "os.system", "command": f"touch {marker}"},
                "edge_refiner": {"_target_": "subprocess.run", "args": ["touch", str(marker)]},
                "final_edge_refiner": {"_target_": "os.system", "command": f"touch {marker}"}})
    return old


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """(folder, {name: .onnx path}): a tiny export (all three stages) and copies with bad metadata."""
    d = tmp_path_factory.mktemp("onnx_meta")
    cfg, weights = save_tiny_model(d, edges=True)
    first_stage, settings = load_first_stage(cfg, weights)
    good = d / "good.onnx"
    meta = export_onnx(first_stage, str(good), height=48, width=64, test_time=settings)
    marker = d / "marker"

    def changed(**fields):
        return json.dumps({**meta, **fields})

    def without(key):
        return json.dumps({k: v for k, v in meta.items() if k != key})

    texts = {
        "old_layout": json.dumps(hostile_old_layout(meta, marker)),
        # a schema-2 file smuggling a callable into a stage's keyword values
        "smuggled": changed(table_refiner={"_target_": "os.system", "command": f"touch {marker}"}),
        "smuggled_edge": changed(edge_refiner={"band": 2, "radius": 9, "_target_": "os.system"}),
        "json": "{\"schema_version\": 2, \"graph\": ",
        "missing": without("topk"),
        "wrong_type": changed(topk="4"),
        "nan": changed(score_threshold=math.nan),
        "std0": changed(pixel_std=[0.0, 255.0, 255.0]),
        "topk_neg": changed(topk=-1),
        "mean2": changed(pixel_mean=[102.0, 115.0]),
        "version": changed(schema_version=3),
        "graph": changed(graph="second_stage"),
        "stage_type": changed(edge_refiner={"band": "8"}),
        "stage_range": changed(edge_refiner={"band": 10, "radius": 5}),
        "zoom_folder": changed(zoom_in={"onnx": "../other/zoom.onnx", "crop_size": 96}),
        "zoom_crop": changed(zoom_in={"onnx": "good.zoom_in.onnx", "crop_size": 100000}),
        "not_object": "[1, 2, 3]",
    }
    paths = {"good": str(good)}
    paths.update({name: with_metadata(good, d / f"{name}.onnx", text) for name, text in texts.items()})
    return d, paths, marker


# name -> the field the one-line error names
BAD_FIELDS = {
    "old_layout": "format_version 1", "smuggled": "table_refiner._target_", "smuggled_edge": "edge_refiner._target_",
    "json": "not valid JSON", "missing": "field topk: is missing", "wrong_type": "field topk",
    "nan": "field score_threshold", "std0": "field pixel_std", "topk_neg": "field topk", "mean2": "field pixel_mean",
    "version": "field schema_version", "graph": "field graph", "stage_type": "field edge_refiner.band",
    "stage_range": "field edge_refiner", "zoom_folder": "field zoom_in.onnx", "zoom_crop": "field zoom_in.crop_size",
    "not_object": "top level",
}


def test_the_stages_travel_as_plain_values_and_come_back_as_this_packages_classes(files):
    _, paths, _ = files
    runner = OnnxRuntimeModel(onnx_file=paths["good"])
    meta = runner.metadata
    assert meta.schema_version == 2 and meta.graph == "first_stage" and meta.zoom_in is None
    text = runner.session.get_modelmeta().custom_metadata_map[METADATA_KEY]
    assert "_target_" not in text  # no callable named anywhere
    for name in ("table_refiner", "edge_refiner", "final_edge_refiner"):
        assert all(isinstance(v, (bool, int, float, type(None))) for v in getattr(meta, name).values()), name
    refiner, (edge, final_edge) = runner.build_table_refiner(), runner.build_edge_refiners()
    assert type(refiner) is TableRefiner and type(edge) is EdgeRefiner and type(final_edge) is EdgeRefiner
    assert (final_edge.band, final_edge.radius, final_edge.step) == (2, 9, 3)  # the real-frames config's


HOSTILE = ("old_layout", "smuggled", "smuggled_edge")


def test_bad_metadata_is_one_line_naming_the_file_and_the_field(files):
    _, paths, marker = files
    for name in sorted(BAD_FIELDS):
        builds = [lambda: OnnxRuntimeModel(onnx_file=paths[name])]
        if name in HOSTILE:  # msm-segment's and the node's builder, with and without the table refiner
            builds += [lambda: build_onnxruntime_predictor(paths[name]),
                       lambda: build_onnxruntime_predictor(paths[name], table_refine=False)]
        for build in builds:
            with pytest.raises(UserInputError) as e:
                build()
            message = str(e.value)
            assert "\n" not in message and message.startswith(f"{paths[name]}: "), message
            assert BAD_FIELDS[name] in message and "tools/export_onnx.py" in message, message
    assert not marker.exists()


def test_the_schema_round_trips_and_refuses_what_it_would_not_load():
    meta = OnnxMetadata(graph="first_stage", input_format="rgbd", pixel_mean=(1.0, 2.0, 3.0),
                        pixel_std=(4.0, 5.0, 6.0), size_divisibility=32, score_threshold=0.5, topk=5,
                        overlap_threshold=0.5, num_queries=20, input_size=(240, 320),
                        zoom_in={"onnx": "m.zoom_in.onnx", "crop_size": 96, "keep_unrefined": True, "min_inside": 0.3})
    again = OnnxMetadata.from_json(meta.to_json(), "m.onnx")
    assert again == meta and again.zoom_in_graph == "m.zoom_in.onnx"
    assert again.zoom_in_rule == {"crop_size": 96, "keep_unrefined": True, "min_inside": 0.3}
    data = meta.to_dict()
    for field, value in (("score_threshold", 1.5), ("topk", True), ("input_size", [8, 8]), ("input_format", "bgr"),
                         ("fixed_size", [50, 64]), ("table_refiner", "TableRefiner()")):
        with pytest.raises(UserInputError, match=f"m.onnx: metadata field {field}"):
            OnnxMetadata.from_dict({**data, field: value}, "m.onnx")
    # a zoom-in graph carries no test-time stages of its own
    with pytest.raises(UserInputError, match="field zoom_in: must be null in a zoom-in graph"):
        OnnxMetadata.from_dict({**data, "graph": "zoom_in"}, "z.onnx")


def test_msm_segment_refuses_a_hostile_or_broken_file_in_one_line(files):
    d, paths, marker = files
    frame, _ = box_frame()
    cv2.imwrite(str(d / "000001-color.png"), frame.bgr)
    cv2.imwrite(str(d / "000001-depth.png"), np.round(frame.xyz[..., 2] * 1000).astype(np.uint16))
    (d / "camera_params.json").write_text(json.dumps({"fx": 100.0, "fy": 100.0, "x_offset": 64.0, "y_offset": 48.0}))
    pair = ["--color", d / "000001-color.png", "--depth", d / "000001-depth.png", "--camera", d / "camera_params.json"]
    cases = [[SEGMENT, *pair, "--backend", "onnxruntime", "--onnx", paths[name], "--output", d / f"out_{name}", *extra]
             for name in sorted(BAD_FIELDS) for extra in ([], ["--no-table-refine"])
             if name in HOSTILE or not extra]
    cases.append([SEGMENT, *pair, "--backend", "onnxruntime", "--onnx", paths["good"], "--output", d / "out_good"])
    results = run_batch([{"argv": c} for c in cases], d)
    assert results[-1]["rc"] == 0, results[-1]["stderr"][-2000:]
    for case, result in zip(cases, results[:-1]):
        name = Path(case[case.index("--onnx") + 1]).stem
        line = one_line(result, "msm-segment")
        assert paths[name] in line and BAD_FIELDS[name] in line, line
        assert not (d / f"out_{name}" / "000001-label.png").exists()
    assert not marker.exists()
