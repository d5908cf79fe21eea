"""The shared float comparison of the suite (tests/tolerance.py)."""
import numpy as np
import pytest
import torch

from helpers.tolerance import assert_close_scaled, scaled_error


def test_tolerance_scales_with_the_largest_expected_magnitude():
    expected = torch.tensor([1000.0, 0.0, -3.0])
    # an error of 5e-3 next to 1000 is 5e-6 of the magnitude, also on the element that is 0
    assert_close_scaled(expected + torch.tensor([0.0, 5e-3, 0.0]), expected, 1e-5)
    with pytest.raises(AssertionError, match=r"at index \(1,\)"):
        assert_close_scaled(expected + torch.tensor([0.0, 5e-2, 0.0]), expected, 1e-5)
    assert scaled_error(expected + 2.0, expected) == pytest.approx(2e-3)


def test_floor_bounds_the_scale_of_small_values():
    tiny = torch.tensor([1e-6, 0.0])
    assert scaled_error(tiny + 1e-7, tiny) == pytest.approx(1e-7)  # relative to the floor 1
    assert scaled_error(tiny + 1e-7, tiny, floor=1e-6) == pytest.approx(0.1)
    assert_close_scaled(np.zeros(3), np.full(3, 1e-9), 1e-8)  # numpy, expected zeros


def test_nans_infs_and_shapes():
    a = torch.tensor([float("nan"), float("inf"), 1.0])
    assert_close_scaled(a, a.clone(), 0.0)
    with pytest.raises(AssertionError, match="NaN"):
        assert_close_scaled(torch.tensor([float("nan"), 1.0]), torch.tensor([0.0, 1.0]), 1.0)
    with pytest.raises(AssertionError):
        assert_close_scaled(torch.tensor([float("inf"), 1.0]), torch.tensor([1.0, 1.0]), 1.0)
    with pytest.raises(AssertionError, match="shape"):
        assert_close_scaled(torch.zeros(2), torch.zeros(3), 1.0)
    assert_close_scaled(torch.tensor(2.0, dtype=torch.float64), 2.0 + 1e-13, 1e-12)  # 0-d
