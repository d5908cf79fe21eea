"""The classical depth-only baseline of tabletop segmentation: fit the table plane (RANSAC),
keep the points above it and over the table, and split them into 3-D connected components
(msm_plugin.geometry). Objects that touch in 3-D merge (the method's known weakness, with flat
objects below the height threshold).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from msm_plugin.geometry import TablePlane, above_table, check_xyz, components_3d, fit_table_plane, min_pixels
from msm_plugin.geometry.components import neighbour_offsets

__all__ = ["PlaneComponents"]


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
        neighbour_offsets(connectivity)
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
        return min_pixels(self.min_area, height, width)

    def object_mask(self, xyz: np.ndarray, plane: TablePlane) -> np.ndarray:
        """(H, W) bool: valid points higher than ``min_height`` above ``plane`` and over the table."""
        return above_table(xyz, plane, min_height=self.min_height, margin=self.margin)

    def components(self, xyz: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(H, W) int64 ids 1..K of the 3-D connected components of the ``candidates`` pixels,
        largest first, those under :meth:`min_pixels` dropped (0)."""
        return components_3d(xyz, candidates, neighbour_gap=self.neighbour_gap, connectivity=self.connectivity,
                             min_size=self.min_pixels(*candidates.shape))

    def __call__(self, xyz: np.ndarray, plane: Optional[TablePlane] = None) -> np.ndarray:
        """Segment (H, W, 3) ``xyz`` (metres): (H, W) int64 label map, 0 background (table,
        everything off it, missing depth), objects 1..K largest first. ``plane``: a fit to reuse."""
        xyz = check_xyz(xyz)
        if plane is None:
            plane = self.fit_plane(xyz)
        return self.components(xyz, self.object_mask(xyz, plane))
