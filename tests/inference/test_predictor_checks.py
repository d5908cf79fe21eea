"""What the Predictor refuses before (input size, score threshold) and right after (weights
holding NaN) loading a model, and the score threshold it hands on to the table refiner."""
import numpy as np
import pytest
import torch

from helpers.tiny_model import box_frame, save_tiny_model

from msm_plugin.inference import INPUT_SIZE_RANGE, Predictor, check_input_size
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
