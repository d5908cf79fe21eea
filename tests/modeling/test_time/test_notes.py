"""The test-time stages never drop most of what the network found without saying so: a note
(stage, reason, message) in the wrapper's output, the Prediction, msm-segment's instances.json
and one warning line of msm-segment per note. The "network" is a fake that reads its label map
off the painted frame, so that these tests are about the stages, not a network."""
import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from msm_plugin.inference import Predictor
from msm_plugin.modeling import test_time
from msm_plugin.modeling.test_time import MOST_DROPPED, TableRefiner
from msm_plugin.modeling.test_time.notes import REASONS, drops_most, dropped_ids_note
from msm_plugin.structures import model_input
from helpers.box_scene import RAMP_CAMERA, face_scene, make_scene, ramp_table_scene
from helpers.cli_env import cli_env
from helpers.painted_model import PaintedLabelModel, paint_labels

TESTS = Path(__file__).resolve().parents[2]


def _wrapped(label, xyz, **stages):
    """The wrapper's output dict for a frame whose fake network finds ``label``."""
    wrapper = test_time.TestTimeWrapper(model=PaintedLabelModel(), **stages).eval()
    (out,) = wrapper([model_input(paint_labels(label), xyz)])
    return out


def _objects(label) -> int:
    label = np.asarray(label)
    return len(np.unique(label[label > 0]))


def _bare_table_masks():
    """xyz and a label map: box 1 of a two-box scene and three masks on the bare table top (the
    network missed box 2): the refiner drops the three by design (nothing stands there)."""
    s = make_scene(camera=RAMP_CAMERA)
    table = s.surface == 1
    label = np.where(s.label == 1, 1, 0)
    ys, xs = np.nonzero(table)
    for k, (y, x) in enumerate([(ys.max() - 12, xs.min() + 5), (ys.max() - 12, xs.max() - 25),
                                (ys.min() + 3, (xs.min() + xs.max()) // 2)], start=2):
        patch = np.zeros_like(table)
        patch[y:y + 8, x:x + 18] = True
        label[patch & table & (s.label == 0)] = k
    return s.xyz, label


def test_most_is_more_than_half():
    assert MOST_DROPPED == 0.5
    assert drops_most(4, 3) and not drops_most(4, 2) and not drops_most(0, 0) and drops_most(1, 1)
    assert dropped_ids_note("edges", 4, 2, "x") == []
    (note,) = dropped_ids_note("edges", 4, 1, "the edge refiner (edges)")
    assert note == {"stage": "edges", "reason": "dropped_most_objects",
                    "message": "the edge refiner (edges) dropped 3 of the 4 objects it received"}


def test_masks_on_the_bare_table_dropped_say_so_with_the_plane_as_reason():
    xyz, label = _bare_table_masks()
    assert _objects(label) == 4
    out = _wrapped(label, xyz, table_refiner=TableRefiner(add_missed=False))
    assert _objects(out["refined_label_map"].numpy()) == 1  # the three on the bare table go
    (note,) = out["notes"]
    assert note["stage"] == "table" and note["reason"] == "plane_explains_few_objects"
    assert "dropped 3 of the 4 objects" in note["message"] and "only 1 of them stand" in note["message"]
    assert "--no-table-refine" in note["message"]
    # two of three dropped is most; one of two is half, not most: no note
    (note,) = _wrapped(np.where(label == 4, 0, label), xyz, table_refiner=TableRefiner(add_missed=False))["notes"]
    assert note["reason"] == "plane_explains_few_objects" and "dropped 2 of the 3 objects" in note["message"]
    assert _wrapped(np.where(label >= 3, 0, label), xyz, table_refiner=TableRefiner(add_missed=False))["notes"] == []


def test_objects_too_small_for_the_table_refiner_are_named_as_the_cause():
    half = 0.008  # boxes of about 10 pixels: above the table, but under min_area (19 pixels here)
    s = make_scene(camera=RAMP_CAMERA, boxes=((-0.12, 0.0, 0.05, 0.04, 0.08), (0.12, 0.05, half, half, 0.02),
                                              (0.0, 0.15, half, half, 0.02), (0.1, -0.15, half, half, 0.02)))
    result = TableRefiner().refine(s.label, s.xyz, {k: 0.9 for k in range(1, 5)})
    assert result.report.too_small == 3 and result.report.standing == 4
    (note,) = result.report.notes()
    assert note["reason"] == "dropped_most_objects"
    assert "dropped 3 of the 4 objects" in note["message"] and "smaller than 19 pixels (min_area)" in note["message"]


def test_a_frame_without_a_plane_says_the_masks_are_left_unrefined():
    xyz, label = _bare_table_masks()
    out = _wrapped(label, np.zeros_like(xyz), table_refiner=TableRefiner())
    assert torch.equal(out["refined_label_map"], out["label_map"]) and out["table_plane"] is None
    (note,) = out["notes"]
    assert note["stage"] == "table" and note["reason"] == "no_plane" and "0 valid points" in note["message"]


def test_the_objects_the_user_scored_out_are_not_counted_as_dropped():
    xyz, label = _bare_table_masks()
    result = TableRefiner(score_threshold=0.95, add_missed=False).refine(label, xyz, {k: 0.9 for k in range(1, 5)})
    assert _objects(result.label_map) == 0 and result.report.scored_out == 4
    assert result.report.notes() == []


@pytest.mark.parametrize("scene, found", [(ramp_table_scene, 4), (face_scene, 1)])
def test_the_issues_frames_say_why_the_refiner_drops_their_objects(scene, found):
    """Four boxes on a tilted table drawn with numpy (a depth ramp: no plane in 3-D), and a box
    face filling the frame. The refiner before dropped every object of both; whatever it keeps,
    a note says so exactly when it drops more than half, and without the refiner (msm-segment
    --no-table-refine) every object stays, without a note."""
    xyz, label = scene()
    assert _objects(label) == found
    report = TableRefiner().refine(label, xyz, {k: 0.9 for k in range(1, found + 1)}).report
    out = _wrapped(label, xyz, table_refiner=TableRefiner())
    assert out["notes"] == report.notes()
    if report.dropped > MOST_DROPPED * found:
        (note,) = out["notes"]
        assert note["stage"] == "table" and note["reason"] in REASONS and note["reason"] != "no_plane"
        assert f"dropped {report.dropped} of the {found} objects" in note["message"]
    else:
        assert out["notes"] == []
    pred = Predictor.from_model(PaintedLabelModel(), table_refine=True).predict(paint_labels(label), xyz)
    assert pred.notes == out["notes"]
    off = Predictor.from_model(PaintedLabelModel(), table_refine=False).predict(paint_labels(label), xyz)
    assert _objects(off.label_map) == found and off.notes == []


def _dark_table():
    """xyz and a label map: three boxes on a table whose depth is missing but for its 12 rows
    nearest the camera (a black table top): the plane found lies under none of them."""
    s = make_scene(camera=RAMP_CAMERA, boxes=((-0.12, 0.0, 0.05, 0.04, 0.08), (0.12, 0.05, 0.04, 0.06, 0.05),
                                              (0.0, 0.15, 0.04, 0.04, 0.06)))
    xyz = s.xyz.copy()
    ys, _ = np.nonzero(s.surface == 1)
    xyz[(s.surface == 1) & (np.arange(xyz.shape[0])[:, None] < ys.max() - 12)] = 0.0
    return xyz, s.label


def test_a_plane_that_explains_few_objects_keeps_the_learned_masks_and_says_so():
    """The self-check through the wrapper and the Predictor: the plane of a table seen only near
    the camera explains none of the three boxes, so the refiner keeps the masks it received
    (the refined label map is the model's) and its note says so; the rule before dropped all
    three. Without the self-check (nor keep_beyond_hull) they are dropped, with the plane as the
    reason."""
    xyz, label = _dark_table()
    out = _wrapped(label, xyz, table_refiner=TableRefiner())
    assert np.array_equal(out["refined_label_map"].numpy(), label)
    (note,) = out["notes"]
    assert note["stage"] == "table" and note["reason"] == "kept_learned_masks"
    assert "would have dropped 3 of the 3 objects" in note["message"] and "explains only 0" in note["message"]
    pred = Predictor.from_model(PaintedLabelModel(), table_refine=True).predict(paint_labels(label), xyz)
    assert pred.notes == out["notes"] and _objects(pred.label_map) == 3
    off = _wrapped(label, xyz, table_refiner=TableRefiner(keep_learned_masks=False, keep_beyond_hull=False))
    assert _objects(off["refined_label_map"].numpy()) == 0
    assert [n["reason"] for n in off["notes"]] == ["plane_explains_few_objects"]


_DRIVER = r"""
import json, sys
sys.path.insert(0, sys.argv[1])  # tests/, for helpers
from helpers.painted_model import PaintedLabelModel
from msm_plugin.inference import Predictor
from msm_plugin.cli import segment as segment_cli

segment_cli._predictor = lambda args: Predictor.from_model(PaintedLabelModel(), table_refine=not args.no_table_refine)
codes = []
for out, flags in ((sys.argv[3], []), (sys.argv[3] + "-off", ["--no-table-refine"])):
    print("=== case", flush=True, file=sys.stderr)
    codes.append(segment_cli.main(["--input-dir", sys.argv[2], "--output", out] + flags))
print(json.dumps(codes))
"""


def test_msm_segment_writes_the_notes_and_prints_one_warning_line_each(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    cases = {"000001": ramp_table_scene(), "000002": face_scene(), "000003": _bare_table_masks(),
             "000004": _dark_table()}
    for stem, (xyz, label) in cases.items():
        cv2.imwrite(str(frames / f"{stem}-color.png"), paint_labels(label))
        cv2.imwrite(str(frames / f"{stem}-depth.png"), np.round(xyz[..., 2] * 1000).astype(np.uint16))
    (frames / "camera_params.json").write_text(json.dumps(
        {"fx": RAMP_CAMERA["fx"], "fy": RAMP_CAMERA["fy"], "x_offset": RAMP_CAMERA["cx"],
         "y_offset": RAMP_CAMERA["cy"]}))
    run = subprocess.run([sys.executable, "-c", _DRIVER, str(TESTS), str(frames), str(tmp_path / "out")],
                         capture_output=True, text=True, env=cli_env(), timeout=300, cwd=tmp_path)
    assert run.returncode == 0 and json.loads(run.stdout.strip().splitlines()[-1]) == [0, 0], run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    on, off = run.stderr.split("=== case")[1:]
    for stem, (xyz, label) in cases.items():
        record = json.loads((tmp_path / "out" / f"{stem}-instances.json").read_text())
        assert sorted(record) == ["frame", "instances", "notes"] and record["frame"] == stem
        printed = re.findall(rf"msm-segment: warning: {stem}: ([^\n\r]*)", on)
        assert printed == [note["message"] for note in record["notes"]]  # one line per note
        if stem == "000003":  # masks on the bare table: dropped by design, noted for sure
            assert [n["reason"] for n in record["notes"]] == ["plane_explains_few_objects"] and printed
        if stem == "000004":  # a plane that explains none of them: the learned masks kept, and said
            assert [n["reason"] for n in record["notes"]] == ["kept_learned_masks"] and printed
            assert len(record["instances"]) == _objects(label)
        # --no-table-refine: every object the network found, and nothing to say
        kept = json.loads((tmp_path / "out-off" / f"{stem}-instances.json").read_text())
        assert kept["notes"] == [] and len(kept["instances"]) == _objects(label)
        assert f"msm-segment: warning: {stem}:" not in off
