"""The classical depth-only baseline of tabletop segmentation: fit the table plane (RANSAC),
keep the points above it and over the table, and split them into 3-D connected components.

Neighbouring pixels (8-neighbourhood) are joined when their 3-D points are closer than a metric
gap, so two objects that touch in the image but lie apart in depth stay apart, and objects that
touch in 3-D merge (the method's known weakness, with flat objects below the height threshold).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from msm_plugin.geometry.table_plane import TablePlane, _check_xyz, fit_table_plane, valid_points

__all__ = ["PlaneComponents"]

# The pixel count that ``min_area`` refers to (a 640 x 480 frame); it scales with the frame's area.
REFERENCE_PIXELS = 640 * 480


def _neighbour_pairs(connectivity: int):
    """(row, col) offsets of half the neighbourhood: each unordered pixel pair appears once."""
    if connectivity == 4:
        return ((0, 1), (1, 0))
    if connectivity == 8:
        return ((0, 1), (1, 0), (1, 1), (1, -1))
    raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")


class PlaneComponents:
    """RANSAC table plane + 3-D connected components of the points above it.

    Args:
        min_height: a point belongs to an object when it is higher than this above the table
            plane, metres (1 cm: above the depth noise on the table, below most objects).
        neighbour_gap: neighbouring pixels join one component when their points are closer
            than this, metres.
        min_area: components smaller than this many pixels of a 640 x 480 frame are dropped
            (scaled with the frame's area: 75 pixels at 320 x 240).
        margin: points whose projection lies up to this far outside the table's hull still
            count as over the table, metres.
        connectivity: 4 or 8, the pixel neighbourhood.
        plane_threshold, ransac_iterations, seed: passed to :func:`fit_table_plane`.
    """

    def __init__(self, *, min_height: float = 0.01, neighbour_gap: float = 0.015, min_area: int = 300,
                 margin: float = 0.0, connectivity: int = 8, plane_threshold: float = 0.01,
                 ransac_iterations: int = 256, seed: int = 0):
        if min_height < 0 or neighbour_gap <= 0 or min_area < 0:
            raise ValueError(f"need min_height >= 0, neighbour_gap > 0, min_area >= 0; got {min_height}, "
                             f"{neighbour_gap}, {min_area}")
        _neighbour_pairs(connectivity)
        self.min_height = float(min_height)
        self.neighbour_gap = float(neighbour_gap)
        self.min_area = int(min_area)
        self.margin = float(margin)
        self.connectivity = int(connectivity)
        self.plane_threshold = float(plane_threshold)
        self.ransac_iterations = int(ransac_iterations)
        self.seed = int(seed)

    def fit_plane(self, xyz: np.ndarray) -> TablePlane:
        """The table plane of (H, W, 3) ``xyz`` with this segmenter's RANSAC settings."""
        return fit_table_plane(xyz, distance_threshold=self.plane_threshold, num_iterations=self.ransac_iterations,
                               seed=self.seed)

    def min_pixels(self, height: int, width: int) -> int:
        """The smallest kept component at this frame size, pixels."""
        return max(1, int(round(self.min_area * height * width / REFERENCE_PIXELS)))

    def object_mask(self, xyz: np.ndarray, plane: TablePlane) -> np.ndarray:
        """(H, W) bool: valid points higher than ``min_height`` above ``plane`` and over the table."""
        xyz = _check_xyz(xyz)
        out = np.zeros(xyz.shape[:2], dtype=bool)
        valid = valid_points(xyz)
        pts = xyz[valid]
        out[valid] = (plane.height(pts) > self.min_height) & plane.over_table(pts, margin=self.margin)
        return out

    def components(self, xyz: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(H, W) int64 ids 1..K of the 3-D connected components of the ``candidates`` pixels,
        largest first, those under :meth:`min_pixels` dropped (0)."""
        xyz = _check_xyz(xyz)
        h, w = candidates.shape
        index = np.full((h, w), -1, dtype=np.int64)
        count = int(candidates.sum())
        index[candidates] = np.arange(count)
        rows, cols = [], []
        gap2 = self.neighbour_gap ** 2
        for dr, dc in _neighbour_pairs(self.connectivity):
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
        kept = order[sizes[order] >= self.min_pixels(h, w)]
        new_id = np.zeros(len(sizes), dtype=np.int64)
        new_id[kept] = np.arange(1, len(kept) + 1)
        labels = np.zeros((h, w), dtype=np.int64)
        labels[candidates] = new_id[comp]
        return labels

    def __call__(self, xyz: np.ndarray, plane: Optional[TablePlane] = None) -> np.ndarray:
        """Segment (H, W, 3) ``xyz`` (metres): (H, W) int64 label map, 0 background (table,
        everything off it, missing depth), objects 1..K largest first. ``plane``: a fit to reuse."""
        xyz = _check_xyz(xyz)
        if plane is None:
            plane = self.fit_plane(xyz)
        return self.components(xyz, self.object_mask(xyz, plane))
