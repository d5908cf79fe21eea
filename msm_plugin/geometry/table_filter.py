"""A test-time filter of predicted instances: drop the masks that do not lie on the table.

Three failure modes of a model trained on synthetic scenes, seen on real frames, are masks on
the table top itself, on the floor or walls around it, and on the image border where depth is
missing. A mask is kept only when most of its pixels have depth, and most of those are higher
than ``min_above`` over the table plane and project inside the table's extent.
"""
from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

from msm_plugin.utils.arrays import as_numpy

from .components import above_table
from .table_plane import TablePlane, check_xyz, valid_points

__all__ = ["filter_instances_off_table", "filter_label_map_off_table", "on_table_fractions"]


def on_table_fractions(masks, xyz, plane: TablePlane, *, min_above: float = 0.01,
                       margin: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Per mask: (valid fraction (N,), on-table fraction (N,)).

    The valid fraction is the share of a mask's pixels with a depth reading; the on-table
    fraction is the share of those valid pixels higher than ``min_above`` metres above ``plane``
    and over the table's hull (within ``margin`` metres). Empty masks get 0 and 0.

    Args:
        masks: (N, H, W) bool (numpy or torch); xyz: (H, W, 3) metres.
    """
    masks = as_numpy(masks).astype(bool, copy=False)
    xyz = check_xyz(xyz)
    if masks.ndim != 3 or masks.shape[1:] != xyz.shape[:2]:
        raise ValueError(f"masks: expected (N, {xyz.shape[0]}, {xyz.shape[1]}) to match xyz, got {masks.shape}")
    valid = valid_points(xyz)
    on = above_table(xyz, plane, min_height=min_above, margin=margin)
    flat = masks.reshape(len(masks), valid.size)
    area = flat.sum(1)
    n_valid = (flat & valid.ravel()).sum(1)
    n_on = (flat & on.ravel()).sum(1)
    valid_fraction = np.divide(n_valid, area, out=np.zeros(len(masks)), where=area > 0)
    on_fraction = np.divide(n_on, n_valid, out=np.zeros(len(masks)), where=n_valid > 0)
    return valid_fraction, on_fraction


def filter_instances_off_table(masks, scores, xyz, plane: TablePlane, *, min_above: float = 0.01,
                               min_fraction_on_table: float = 0.5, min_valid_fraction: float = 0.5,
                               margin: float = 0.0):
    """Drop the predicted masks that lie off the table.

    A mask is kept when at least ``min_valid_fraction`` of its pixels have depth and at least
    ``min_fraction_on_table`` of those are on the table (see :func:`on_table_fractions`).
    The defaults are "most of its pixels", not values tuned on any frame.

    Args:
        masks: (N, H, W) bool; scores: (N,) float (numpy or torch); xyz: (H, W, 3) metres.
        plane: the table plane, from :func:`msm_plugin.geometry.fit_table_plane`.
    Returns (masks (M, H, W), scores (M,), keep (N,) bool), in the input's types and order.
    """
    valid_fraction, on_fraction = on_table_fractions(masks, xyz, plane, min_above=min_above, margin=margin)
    keep = (valid_fraction >= min_valid_fraction) & (on_fraction >= min_fraction_on_table)
    if len(scores) != len(keep):
        raise ValueError(f"scores: expected {len(keep)} values (one per mask), got {len(scores)}")
    if hasattr(masks, "detach"):  # torch in, torch out
        import torch

        index = torch.from_numpy(keep).to(masks.device)
        return masks[index], scores[index], keep
    return np.asarray(masks)[keep], np.asarray(scores)[keep], keep


def filter_label_map_off_table(label_map, scores: Dict[int, float], xyz, plane: TablePlane,
                               **kwargs) -> Tuple[np.ndarray, Dict[int, float]]:
    """:func:`filter_instances_off_table` on a (H, W) label map: the kept objects are renumbered
    1..M in their original id order; ``scores`` maps id -> score (missing ids score 0).
    Returns (label map (H, W) int64, {new id: score})."""
    label = as_numpy(label_map).astype(np.int64)
    ids = np.array([i for i in np.unique(label) if i > 0], dtype=np.int64)
    masks = label[None] == ids[:, None, None]
    _, _, keep = filter_instances_off_table(masks, np.array([scores.get(int(i), 0.0) for i in ids]), xyz, plane,
                                            **kwargs)
    remap = np.zeros(int(label.max(initial=0)) + 1, dtype=np.int64)
    remap[ids[keep]] = np.arange(1, int(keep.sum()) + 1)
    return remap[label], {j + 1: float(scores.get(int(i), 0.0)) for j, i in enumerate(ids[keep])}
