"""Surface normals of an organised point cloud, and the part of a plane's inliers that faces
the way the plane does (a table's top, not the bands where walls and object sides cross it)."""
from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np

from .table_plane import TablePlane, check_xyz, table_top

__all__ = ["facing_top", "smoothed_normals", "surface_normals"]


def surface_normals(xyz: np.ndarray, step: int = 2) -> Tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) unit surface normals of (H, W, 3) points from central differences ``step``
    pixels wide, and (H, W) bool: where the four points they use and the point itself are
    valid (depth z > 0). Elsewhere the normal is meaningless."""
    valid = xyz[..., 2] > 0
    dx, dy = np.zeros_like(xyz), np.zeros_like(xyz)
    ok = np.zeros(valid.shape, dtype=bool)
    s = int(step)
    dx[:, s:-s] = xyz[:, 2 * s:] - xyz[:, :-2 * s]
    dy[s:-s] = xyz[2 * s:] - xyz[:-2 * s]
    ok[s:-s, s:-s] = (valid[s:-s, 2 * s:] & valid[s:-s, :-2 * s] & valid[2 * s:, s:-s] & valid[:-2 * s, s:-s]
                      & valid[s:-s, s:-s])
    n = np.cross(dx, dy)
    length = np.linalg.norm(n, axis=-1)
    ok &= length > 0
    return n / np.maximum(length, 1e-12)[..., None], ok


def _window_radius(width: int) -> int:
    """Pixels: the normals' difference step and window radius at a frame width (3 at 640)."""
    return max(2, int(round(3 * width / 640)))


def smoothed_normals(xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) normals averaged over a window (noisy or quantised depth: a 5 mm step between
    neighbours tilts a single difference by tens of degrees) and (H, W) bool where known. The
    difference step and the window grow with the frame's width (3 and 7 pixels at 640)."""
    step = _window_radius(xyz.shape[1])
    window = 2 * step + 1
    normals, ok = surface_normals(np.where(np.isfinite(xyz), xyz, 0.0).astype(np.float32), step=step)
    normals = np.where(ok[..., None], normals, 0.0).astype(np.float32)
    summed = cv2.boxFilter(normals, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(ok.astype(np.float32), -1, (window, window), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    length = np.linalg.norm(summed, axis=-1)
    known = (count > 0) & (length > 0)
    return summed / np.maximum(length, 1e-12)[..., None], known


def facing_top(plane: TablePlane, xyz: np.ndarray, *, max_angle: float = 60.0) -> TablePlane:
    """``plane`` with its table top (``support``, and the origin, hull and rms that follow from
    it) less the points whose surface faces another way: more than ``max_angle`` degrees from
    the plane's normal (window-averaged normals; points without one stay), but for those next
    to what is left. A plane's inlier band crosses every wall and object side at the table's
    height, and the largest image-connected patch of inliers runs along those bands, so that
    the table's hull spans the room (the wall behind a table then stands "over the table").
    The points next to the top that come back are the table's own edge (whose normals the
    window tilts) and the top centimetre of its side: an object flush with the edge stands over
    it; a band that crosses a wall touches the top at one end only, and comes back that far.
    ``plane`` as it is when nothing is left."""
    xyz = check_xyz(xyz)
    if not 0.0 < max_angle <= 90.0:
        raise ValueError(f"facing_top: need 0 < max_angle <= 90 degrees, got {max_angle}")
    normals, known = smoothed_normals(xyz)
    cos = np.abs(normals @ np.asarray(plane.normal, dtype=np.float32))
    top = plane.support & ~(known & (cos < np.cos(np.radians(max_angle))))
    if not top.any():
        return plane
    reach = 2 * _window_radius(xyz.shape[1]) + 1
    near = cv2.dilate(top.astype(np.uint8), np.ones((reach, reach), np.uint8)).astype(bool)
    return table_top(plane, xyz, plane.support & near)
