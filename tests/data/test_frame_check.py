"""data.frame_check.check_frame, the one input check of msm-segment, the ROS node and the
Predictor: what it refuses (one line starting with where the frame came from), what it only
warns about, and that NaN is missing depth while inf and sentinels are errors."""
import numpy as np
import pytest

from msm_plugin.data.frame import MIN_VALID_DEPTH_FRACTION
from msm_plugin.data.frame_check import FrameError, check_frame, new_warnings, valid_depth_mask
from msm_plugin.data.io import DataFileError, MAX_PIXELS_ENV
from msm_plugin.utils.errors import UserInputError

H, W = 24, 32


def _frame(z=0.8):
    bgr = np.full((H, W, 3), 100, np.uint8)
    xyz = np.zeros((H, W, 3), np.float32)
    xyz[..., 2] = z
    return bgr, xyz


def _bad(bgr, xyz, **kw):
    with pytest.raises(UserInputError) as e:
        check_frame(bgr, xyz, where="cam7", **kw)
    assert isinstance(e.value, FrameError) and isinstance(e.value, DataFileError)  # the readers' callers catch it too
    message = str(e.value)
    assert message.startswith("cam7") and "\n" not in message
    return message


def test_a_good_frame_passes_without_warnings():
    bgr, xyz = _frame()
    xyz[:4] = np.nan  # NaN: no depth, as some cameras write it
    xyz[4:8] = 0.0
    assert check_frame(bgr, xyz, where="cam7") == []
    assert check_frame(bgr, None, where="cam7") == []  # a model without depth input
    assert valid_depth_mask(xyz).sum() == (H - 8) * W


@pytest.mark.parametrize("case, expected", [
    ("bool", r"xyz must be \(H, W, 3\) floating-point metres .* got 24 x 32 x 3 bool"),
    ("int", r"xyz must be .* got 24 x 32 x 3 int32"),
    ("xyz_2d", r"xyz must be .* got 24 x 32 float32"),
    ("bgr_float", r"colour image must be \(H, W, 3\) uint8 BGR, got 24 x 32 x 3 float32"),
    ("bgr_gray", r"colour image must be .* got 24 x 32 uint8"),
    ("empty", r"the frame is empty \(32 x 0 pixels\)"),
    ("mismatch", r"xyz is 32 x 12 but the colour image 32 x 24"),
])
def test_a_wrong_dtype_or_shape_is_refused(case, expected):
    bgr, xyz = _frame()
    bgr, xyz = {"bool": (bgr, xyz > 0), "int": (bgr, xyz.astype(np.int32)), "xyz_2d": (bgr, xyz[..., 2]),
                "bgr_float": (bgr.astype(np.float32), xyz), "bgr_gray": (bgr[..., 0], xyz),
                "empty": (bgr[:0], xyz[:0]), "mismatch": (bgr, xyz[:12])}[case]
    import re

    assert re.search(expected, _bad(bgr, xyz))


def test_inf_and_sentinel_values_are_refused_nan_is_missing():
    bgr, xyz = _frame()
    xyz[0, 0, 2] = np.inf
    assert "holds inf at 1 pixel(s)" in _bad(bgr, xyz)
    xyz[0, 0] = (0.0, 0.0, 1e30)  # a float sentinel for "no depth"
    assert "holds 1e+30 at 1 pixel(s), beyond 1e+06 m: a sentinel, not a depth" in _bad(bgr, xyz)
    xyz[0, 0] = (-1e30, 0.0, 0.8)
    assert "holds -1e+30" in _bad(bgr, xyz)
    xyz[0, 0] = (np.nan, np.nan, np.nan)
    assert check_frame(bgr, xyz, where="cam7") == []


@pytest.mark.parametrize("z", [800.0, 50.0, 1e5])
def test_depth_that_cannot_be_metres_is_refused(z):
    bgr, xyz = _frame(z)  # millimetres (or finer) read as metres
    assert "looks like millimetres or finer units, not metres" in _bad(bgr, xyz)


def test_far_or_near_depth_warns():
    bgr, xyz = _frame(7.5)  # a table 0.75 m away in 0.1 mm units, read as millimetres
    (note,) = check_frame(bgr, xyz, where="cam7")
    assert note.startswith("cam7: median depth 7.5 m") and "0.1 mm units?" in note
    bgr, xyz = _frame(0.001)  # 1 m in uint16 "millimetres"
    (note,) = check_frame(bgr, xyz, where="cam7")
    assert "under 2 cm" in note and "metres" in note
    assert check_frame(*_frame(4.9), where="cam7") == [] and check_frame(*_frame(0.03), where="cam7") == []


@pytest.mark.parametrize("fill", [0.0, np.nan])
def test_no_valid_depth_is_refused_unless_allowed(fill):
    bgr, xyz = _frame(fill)
    assert "has no valid depth (every pixel 0 or NaN)" in _bad(bgr, xyz)
    assert check_frame(bgr, xyz, where="cam7", allow_missing_depth=True) == [
        "cam7 has no valid depth; its result is from colour alone"]


def test_a_valid_depth_share_under_one_percent_is_refused_unless_allowed():
    bgr, xyz = _frame(0.0)
    need = int(np.ceil(MIN_VALID_DEPTH_FRACTION * H * W))
    xyz.reshape(-1, 3)[: need - 1, 2] = 0.8
    assert f"valid depth at only {need - 1} of {H * W} pixels" in _bad(bgr, xyz)
    (note,) = check_frame(bgr, xyz, where="cam7", allow_missing_depth=True)
    assert note.startswith("cam7 has valid depth at only") and "mostly from colour" in note
    xyz.reshape(-1, 3)[: need, 2] = 0.8
    assert check_frame(bgr, xyz, where="cam7") == []


def test_the_image_size_limit_is_the_file_readers(monkeypatch):
    bgr, xyz = _frame()
    monkeypatch.setenv(MAX_PIXELS_ENV, str(H * W - 1))
    message = _bad(bgr, xyz)
    assert f"32 x 24 = 768 pixels, over the limit of {H * W - 1}" in message and MAX_PIXELS_ENV in message
    assert "over the limit" in _bad(bgr, None)  # also for a model without depth
    monkeypatch.setenv(MAX_PIXELS_ENV, str(H * W))
    assert check_frame(bgr, xyz, where="cam7") == []


def test_new_warnings_are_once_per_cause():
    shown = set()
    first = check_frame(*_frame(7.5), where="cam7")
    assert new_warnings(first, shown) == first
    assert new_warnings(check_frame(*_frame(8.25), where="cam7"), shown) == []  # another median, one cause
    near = check_frame(*_frame(0.001), where="cam7")
    assert new_warnings(near, shown) == near
