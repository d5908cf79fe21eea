"""Tensors as NumPy arrays: the one adapter the NumPy side (geometry, evaluation, drawing,
inference results) takes model outputs through."""
from typing import Any

import numpy as np

__all__ = ["as_numpy"]


def as_numpy(x: Any) -> np.ndarray:
    """A torch tensor (any device; detached, copied to the CPU) or anything array-like as a
    NumPy array (an array is returned as it is). Does not import torch."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch.Tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)
