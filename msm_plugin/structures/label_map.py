"""Integer label maps: renumbering, label map <-> masks, nearest resize, the depth filter.

A label map is an (H, W) int64 tensor with 0 for background and object ids >= 1; masks are
an (N, H, W) bool tensor. The data side (NumPy arrays) goes through the same functions.
"""
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "contiguous_labels",
    "filter_labels_by_depth",
    "label_map_to_masks",
    "masks_to_label_map",
    "renumber_labels",
    "resize_nearest",
]


def renumber_labels(label_map: Tensor, *, background_labels: Sequence[int] = ()) -> Tensor:
    """Map the object ids of a label map to 1..N, keeping their relative order.

    Args:
        label_map: (..., H, W) integer tensor; values <= 0 become background 0.
        background_labels: ids that become background too (e.g. a table, a floor).

    Returns:
        An int64 tensor of the same shape whose nonzero ids are exactly 1..N.
    """
    label_map = label_map.long()
    if len(background_labels):
        drop = torch.as_tensor(list(background_labels), dtype=torch.int64, device=label_map.device)
        label_map = torch.where(torch.isin(label_map, drop), torch.zeros_like(label_map), label_map)
    ids = torch.unique(label_map)
    ids = ids[ids > 0]
    out = torch.zeros_like(label_map)
    if ids.numel() == 0:
        return out
    # searchsorted over the sorted ids gives each id's rank; background stays 0.
    rank = torch.searchsorted(ids, label_map.clamp(min=0)) + 1
    return torch.where(label_map > 0, rank, out)


def contiguous_labels(label: np.ndarray, background_labels: Sequence[int] = ()) -> np.ndarray:
    """:func:`renumber_labels` for a NumPy (H, W) label array (the data mapper's side).

    Returns an int64 array: 0, negative ids and ``background_labels`` as 0, the other ids
    renumbered 1..N in increasing order of their original id.
    """
    lab = torch.from_numpy(np.ascontiguousarray(label, dtype=np.int64))
    return renumber_labels(lab, background_labels=background_labels).numpy()


def label_map_to_masks(label_map: Tensor) -> Tensor:
    """Binary masks of the objects of a label map, in increasing id order.

    Args:
        label_map: (H, W) integer tensor, 0 background.

    Returns:
        (N, H, W) bool masks, one per distinct nonzero id.
    """
    ids = torch.unique(label_map)
    ids = ids[ids > 0]
    return label_map.unsqueeze(0) == ids.view(-1, 1, 1)


def masks_to_label_map(masks: Tensor, *, first_wins: bool = False) -> Tensor:
    """Paint (N, H, W) masks into an (H, W) int64 label map: mask k gets id k + 1.

    Where masks overlap the later mask wins, or with ``first_wins`` the earlier one (for
    masks sorted by decreasing confidence). Pixels of no mask are 0.
    """
    if masks.dim() != 3:
        raise ValueError(f"masks must be (N, H, W), got shape {tuple(masks.shape)}")
    masks = masks.bool()
    label_map = torch.zeros(masks.shape[-2:], dtype=torch.int64, device=masks.device)
    order = range(masks.shape[0] - 1, -1, -1) if first_wins else range(masks.shape[0])
    for k in order:
        label_map[masks[k]] = k + 1
    return label_map


def resize_nearest(labels: Tensor, *, height: int, width: int) -> Tensor:
    """Nearest resize of one (..., h, w) map to (height, width), source index floor(i * h / height)."""
    h, w = labels.shape[-2:]
    rows = (torch.arange(height, device=labels.device) * h) // height
    cols = (torch.arange(width, device=labels.device) * w) // width
    return labels[..., rows[:, None], cols[None, :]]


def filter_labels_by_depth(label_map: Tensor, xyz: Tensor, threshold: float) -> Tensor:
    """Drop objects whose fraction of pixels with valid depth is below ``threshold``.

    Valid depth means z > 0 (missing depth is stored as 0 in the XYZ map). The published
    pipelines use 0.5 for OCID and the demo, 0.8 for OSD. Ids of the kept objects are not
    changed; call :func:`renumber_labels` afterwards for ids 1..N.

    Args:
        label_map: (H, W) integer, 0 background.
        xyz: (3, H, W) float, metres; channel 2 is z.
        threshold: minimum valid-depth fraction in [0, 1].

    Returns:
        (H, W) int64 label map with the dropped objects set to 0.
    """
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"depth filter threshold must be in [0, 1], got {threshold}")
    if xyz.dim() != 3 or xyz.shape[0] != 3 or xyz.shape[-2:] != label_map.shape[-2:]:
        raise ValueError(
            f"xyz must be (3, H, W) matching label_map {tuple(label_map.shape)}, "
            f"got {tuple(xyz.shape)}"
        )
    label_map = label_map.long()
    valid = (xyz[2] > 0).to(label_map.device)
    flat = label_map.flatten().clamp(min=0)
    num = int(flat.max().item()) + 1 if flat.numel() else 1
    total = torch.bincount(flat, minlength=num).double()
    with_depth = torch.bincount(flat, weights=valid.flatten().double(), minlength=num)
    fraction = with_depth / total.clamp(min=1)
    keep = fraction >= threshold
    keep[0] = True
    return torch.where(keep[flat].view_as(label_map), label_map, torch.zeros_like(label_map))
