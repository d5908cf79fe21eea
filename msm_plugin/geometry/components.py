"""Objects above the table: the points higher than a height over the table plane and over its
extent, and their 3-D connected components.

Neighbouring pixels (8-neighbourhood) are joined when their 3-D points are closer than a metric
gap, so two objects that touch in the image but lie apart in depth stay apart, and objects that
touch in 3-D merge.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .table_plane import TablePlane, check_xyz, valid_points

__all__ = ["REFERENCE_PIXELS", "above_table", "components_3d", "min_pixels", "neighbour_offsets"]

# The pixel count an area in pixels refers to (a 640 x 480 frame); it scales with the frame's area.
REFERENCE_PIXELS = 640 * 480


def neighbour_offsets(connectivity: int):
    """(row, col) offsets of half the neighbourhood: each unordered pixel pair appears once."""
    if connectivity == 4:
        return ((0, 1), (1, 0))
    if connectivity == 8:
        return ((0, 1), (1, 0), (1, 1), (1, -1))
    raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")


def min_pixels(min_area: int, height: int, width: int) -> int:
    """``min_area`` pixels of a 640 x 480 frame at this frame size (at least 1)."""
    return max(1, int(round(min_area * height * width / REFERENCE_PIXELS)))


def above_table(xyz: np.ndarray, plane: TablePlane, *, min_height: float, margin: float = 0.0) -> np.ndarray:
    """(H, W) bool: valid points of (H, W, 3) ``xyz`` higher than ``min_height`` metres above
    ``plane`` and over the table's hull (within ``margin`` metres)."""
    xyz = check_xyz(xyz)
    out = np.zeros(xyz.shape[:2], dtype=bool)
    valid = valid_points(xyz)
    pts = xyz[valid]
    out[valid] = (plane.height(pts) > min_height) & plane.over_table(pts, margin=margin)
    return out


def components_3d(xyz: np.ndarray, candidates: np.ndarray, *, neighbour_gap: float, connectivity: int = 8,
                  min_size: int = 1) -> np.ndarray:
    """(H, W) int64 ids 1..K of the 3-D connected components of the ``candidates`` pixels
    (neighbours closer than ``neighbour_gap`` metres join), largest first; components of
    fewer than ``min_size`` pixels are dropped (0)."""
    xyz = check_xyz(xyz)
    h, w = candidates.shape
    index = np.full((h, w), -1, dtype=np.int64)
    count = int(candidates.sum())
    index[candidates] = np.arange(count)
    rows, cols = [], []
    gap2 = neighbour_gap ** 2
    for dr, dc in neighbour_offsets(connectivity):
        # pixel (r, c) and its neighbour (r + dr, c + dc), over every r, c where both exist
        r0, r1 = 0, h - dr
        c0, c1 = max(0, -dc), min(w, w - dc)
        a = (slice(r0, r1), slice(c0, c1))
        b = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
        both = candidates[a] & candidates[b]
        d2 = ((xyz[a][both].astype(np.float64) - xyz[b][both]) ** 2).sum(-1)
        near = d2 < gap2
        rows.append(index[a][both][near])
        cols.append(index[b][both][near])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(count, count))
    _, comp = connected_components(graph, directed=False)
    sizes = np.bincount(comp, minlength=1)
    order = np.argsort(-sizes, kind="stable")
    kept = order[sizes[order] >= min_size]
    new_id = np.zeros(len(sizes), dtype=np.int64)
    new_id[kept] = np.arange(1, len(kept) + 1)
    labels = np.zeros((h, w), dtype=np.int64)
    labels[candidates] = new_id[comp]
    return labels
