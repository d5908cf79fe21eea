"""Float comparisons whose tolerance scales with the magnitude of what is compared.

Rounding error of a sum, a matmul or a fused attention kernel is proportional to the size
of its operands, not to each output element: an element near 0 that is the difference of
large terms carries the same absolute error as its large neighbours, and how large that
error is depends on the CPU's instruction set and thread count (the summation order). So
an element-wise ``rtol`` is too strict near zero and a fixed ``atol`` is too strict for
large tensors. The rule here:

    max |actual - expected| <= rtol * max(floor, max |expected|)

one tolerance for the whole tensor, relative to its largest expected magnitude, with
``floor`` (1 by default) the magnitude below which the tolerance stops shrinking (so
expected zeros compare against ``rtol * floor``, not against 0).

Pick ``rtol`` as a multiple of the dtype's resolution (float32 eps ~1.2e-7, float64
~2.2e-16) times how much the computation amplifies rounding, with >= 10x headroom over
what any CPU / thread count gives. The suite uses: float32 few ops 1e-5; float32 whole
networks or kappa = 30 decoders 1e-4 (1e-5 of their magnitude was seen); float64 1e-12
for a few ops, 1e-10 for decoders. A mistake (a stale weight, a dropped term) is O(1e-2)
or more of the magnitude, far above these.
"""
from typing import Optional

import numpy as np
import torch

__all__ = ["assert_close_scaled", "scaled_error"]


def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    return torch.as_tensor(np.array(x))  # a copy: the array may be read-only


def scaled_error(actual, expected, floor: float = 1.0) -> float:
    """max |actual - expected| / max(floor, max |expected|), computed in float64."""
    a = _as_tensor(actual).to(torch.float64).cpu()
    b = _as_tensor(expected).to(torch.float64).cpu()
    if a.shape != b.shape:
        raise AssertionError(f"shape mismatch: actual {tuple(a.shape)} vs expected {tuple(b.shape)}")
    if a.numel() == 0:
        return 0.0
    if not torch.equal(torch.isnan(a), torch.isnan(b)):
        return float("inf")
    finite = torch.isfinite(b)
    scale = max(floor, float(b[finite].abs().max()) if finite.any() else 0.0)
    return float(_abs_diff(a, b).max()) / scale


def _abs_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # equal entries (NaN with NaN, inf with the same inf included) differ by 0
    same = (a == b) | (torch.isnan(a) & torch.isnan(b))
    return torch.where(same, torch.zeros_like(a), (a - b).abs().nan_to_num(float("inf")))


def assert_close_scaled(actual, expected, rtol: float, *, floor: float = 1.0, msg: Optional[str] = None) -> None:
    """Assert ``max|actual - expected| <= rtol * max(floor, max|expected|)`` (module docstring).

    Args:
        actual, expected: tensors or arrays of the same shape (any float/int dtype; compared
            in float64). NaNs must be at the same places.
        rtol: tolerance relative to the largest expected magnitude.
        floor: magnitude below which the tolerance does not shrink further.
        msg: prefix of the failure message.
    """
    a = _as_tensor(actual).to(torch.float64).cpu()
    b = _as_tensor(expected).to(torch.float64).cpu()
    err = scaled_error(a, b, floor=floor)
    if err <= rtol:
        return
    head = f"{msg}: " if msg else ""
    if err == float("inf"):
        raise AssertionError(f"{head}NaNs at different places")
    diff = _abs_diff(a, b)
    idx = tuple(int(i) for i in np.unravel_index(int(diff.argmax()), tuple(diff.shape))) if diff.dim() else ()
    finite = torch.isfinite(b)
    scale = max(floor, float(b[finite].abs().max()) if finite.any() else 0.0)
    raise AssertionError(
        f"{head}max |actual - expected| = {float(diff.max()):.3g} at index {idx} "
        f"(actual {float(a[idx]):.9g}, expected {float(b[idx]):.9g}) > rtol {rtol:.3g} x scale {scale:.3g} "
        f"= {rtol * scale:.3g}"
    )
