"""What the Predictor refuses before (input size, score threshold) and right after (weights
holding NaN) loading a model, and the score threshold it hands on to the table refiner."""
import numpy as np
import pytest
import torch

from helpers.tiny_model import box_frame, save_tiny_model

from msm_plugin.inference import INPUT_SIZE_RANGE, Predictor, check_input_size, check_score_threshold
from msm_plugin.utils.errors import UserInputError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return save_tiny_model(tmp_path_factory.mktemp("tiny"))


@pytest.mark.parametrize("size", [(0, 0), (-4, 8), (1, 1), (31, 64), (64, 5000)])
def test_an_input_size_outside_the_range_is_refused(size, tmp_path):
    with pytest.raises(UserInputError, match=rf"input_size {size[0]} {size[1]}: .* each between 32 and 4096"):
        Predictor(str(tmp_path / "never.yaml"), str(tmp_path / "never.pth"), input_size=size)  # before any file
    assert check_input_size(INPUT_SIZE_RANGE) == INPUT_SIZE_RANGE and check_input_size(None) is None


def test_a_non_finite_score_threshold_is_refused(tmp_path):
    with pytest.raises(UserInputError, match="score_threshold nan: must be a finite number"):
        Predictor(str(tmp_path / "never.yaml"), str(tmp_path / "never.pth"), score_threshold=float("nan"))


def test_weights_holding_nan_are_refused_naming_the_file(tiny, tmp_path):
    cfg, w = tiny
    state = torch.load(w, weights_only=True)
    key = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][key] = torch.full_like(state["model"][key], float("nan"))
    torch.save(state, tmp_path / "diverged.pth")
    with pytest.raises(UserInputError, match=rf"diverged.pth: 1 tensor\(s\) hold NaN or inf \(e.g. {key}\): the run "
                                             "that wrote it diverged"):
        Predictor(cfg, str(tmp_path / "diverged.pth"))


def test_the_score_threshold_is_the_table_refiners_too(tiny):
    cfg, w = tiny
    frame = box_frame()[0]
    base = Predictor(cfg, w)
    assert base.table_refiner.score_threshold is None  # the config's: every object kept
    assert 0.0 in base(frame).scores.values()  # the boxes, added from depth alone (the tiny model misses them)
    p = Predictor(cfg, w, score_threshold=0.0)
    assert p.table_refiner.score_threshold == 0.0
    pred = p(frame)
    assert all(s > 0.0 for s in pred.scores.values())
    assert sorted(int(i) for i in np.unique(pred.label_map) if i > 0) == sorted(pred.scores)


# ------------------------------------------------------------------ the frame (data.frame_check)
@pytest.fixture(scope="module")
def predictor(tiny):
    return Predictor(*tiny)


def _bad_frames():
    frame = box_frame()[0]
    bgr, xyz = frame.bgr, frame.xyz
    sentinel = xyz.copy()
    sentinel[xyz[..., 2] == 0] = 1e30  # "no depth" written as a float sentinel
    sentinel[:8] = 1e30
    return {
        "millimetres": (bgr, xyz * 1000, r"median depth .* m \(over 20 m\) looks like millimetres"),
        "sentinel": (bgr, sentinel, r"xyz holds 1e\+30 at \d+ pixel\(s\)"),
        "inf": (bgr, np.where(xyz > 0, np.inf, 0).astype(np.float32), r"xyz holds inf"),
        "all_zero": (bgr, np.zeros_like(xyz), r"has no valid depth \(every pixel 0 or NaN\)"),
        "all_nan": (bgr, np.full_like(xyz, np.nan), r"has no valid depth"),
        "bool": (bgr, xyz > 0, r"xyz must be \(H, W, 3\) floating-point metres .* bool"),
        "empty": (bgr[:0], xyz[:0], r"the frame is empty \(128 x 0 pixels\)"),
        "other_size": (bgr, xyz[:48], r"xyz is 128 x 48 but the colour image 128 x 96"),
    }


@pytest.mark.parametrize("case", list(_bad_frames()))
def test_predict_refuses_a_frame_it_would_segment_silently_wrong(predictor, case):
    bgr, xyz, expected = _bad_frames()[case]
    with pytest.raises(UserInputError, match=r"^Predictor\.predict:? " + expected):
        predictor.predict(bgr, xyz)


def test_predict_applies_the_image_size_limit_of_the_file_readers(predictor, monkeypatch):
    frame = box_frame()[0]
    monkeypatch.setenv("MSM_MAX_IMAGE_PIXELS", str(96 * 128 - 1))  # 10000 x 10000 against the 50 MP default
    with pytest.raises(UserInputError, match=r"Predictor.predict: the frame is 128 x 96 = 12,288 pixels, over the "
                                             r"limit of 12,287 \(MSM_MAX_IMAGE_PIXELS\)"):
        predictor(frame)


def test_predict_takes_nan_as_missing_depth_and_warns_once_per_cause(predictor):
    frame = box_frame()[0]
    holes = frame.xyz.copy()
    holes[:, :16] = 0.0
    with_nan = holes.copy()
    with_nan[:, :16] = np.nan
    np.testing.assert_array_equal(predictor.predict(frame.bgr, with_nan).label_map,
                                  predictor.predict(frame.bgr, holes).label_map)
    fresh = Predictor.from_model(predictor.model)
    with pytest.warns(UserWarning, match=r"Predictor.predict: median depth .* is the depth in 0.1 mm units\?") as rec:
        fresh.predict(frame.bgr, frame.xyz * 10)  # a table 0.5-1 m away in 0.1 mm units, read as millimetres
        fresh.predict(frame.bgr, frame.xyz * 11)
    assert len([w for w in rec if "0.1 mm" in str(w.message)]) == 1
    with pytest.warns(UserWarning, match="Predictor.predict has no valid depth; its result is from colour alone"):
        pred = fresh.predict(frame.bgr, np.zeros_like(frame.xyz), allow_missing_depth=True)
    assert pred.label_map.shape == frame.bgr.shape[:2]


@pytest.mark.parametrize("size", [(8, 8), (10000, 10000), (240.5, 320), ("a", "b"), (240,), 240,
                                  (float("inf"), 320)])
def test_from_model_checks_the_input_size(predictor, size):
    with pytest.raises(UserInputError, match=r"input_size .*: give the model's input height and width in pixels, "
                                             r"each between 32 and 4096"):
        Predictor.from_model(predictor.model, input_size=size)
    assert Predictor.from_model(predictor.model, input_size=(64, 96)).input_size == (64, 96)


@pytest.mark.parametrize("value", [1.5, -0.1])
def test_a_score_threshold_outside_0_1_is_refused(value, tmp_path):
    with pytest.raises(UserInputError, match=rf"score_threshold {value}: scores lie in \[0, 1\]"):
        Predictor(str(tmp_path / "never.yaml"), str(tmp_path / "never.pth"), score_threshold=value)
    assert check_score_threshold(0.0) == 0.0 and check_score_threshold(1) == 1.0


# ------------------------------------------------------------------ the same checks in msm-segment
def test_msm_segment_refuses_a_score_threshold_outside_0_1_and_warns_of_0_1_mm_depth(tiny, tmp_path):
    import json
    from pathlib import Path

    import cv2

    from helpers.cli_batch import one_line, run_batch

    segment = Path(__file__).resolve().parents[2] / "msm_plugin" / "cli" / "segment.py"
    frame = box_frame()[0]
    h, w = frame.bgr.shape[:2]
    cv2.imwrite(str(tmp_path / "000001-color.png"), frame.bgr)
    cv2.imwrite(str(tmp_path / "000001-depth.png"), np.round(frame.xyz[..., 2] * 1000).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "tenth-depth.png"), np.round(frame.xyz[..., 2] * 10000).astype(np.uint16))
    (tmp_path / "cam.json").write_text(json.dumps({"fx": 100.0, "fy": 100.0, "x_offset": w / 2, "y_offset": h / 2}))
    cfg, weights = tiny
    base = [segment, "--config-file", cfg, "--weights", weights, "--color", tmp_path / "000001-color.png",
            "--camera", tmp_path / "cam.json"]
    # the run that logs first: logging.basicConfig binds the first case's stderr in a batch
    cases = [base + ["--depth", tmp_path / "tenth-depth.png", "--output", tmp_path / "tenth"]]
    cases += [base + ["--depth", tmp_path / "000001-depth.png", "--output", tmp_path / "out", "--score-threshold", v]
              for v in ("1.5", "-0.1")]
    tenth, high, low = run_batch([{"argv": a} for a in cases], tmp_path)
    assert "--score-threshold 1.5: scores lie in [0, 1]" in one_line(high, "msm-segment")
    assert "--score-threshold -0.1: scores lie in [0, 1]" in one_line(low, "msm-segment")
    assert not (tmp_path / "out").exists()
    assert tenth["rc"] == 0, tenth["stderr"]
    lines = [line for line in tenth["stderr"].splitlines() if "0.1 mm units" in line]
    assert len(lines) == 1 and lines[0].startswith("msm-segment: 000001: median depth"), tenth["stderr"]
