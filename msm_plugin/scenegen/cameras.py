"""Cameras of both scene sources: the Tabletop camera, look-at poses, per-pixel rays, the
pixel box a sphere projects to. Intrinsics are msm_plugin.structures.Camera."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import numpy as np

from ..structures import Camera

# Tabletop Object Dataset camera: 640 x 480, 45 degree vertical field of view.
TOD_FX = TOD_FY = 579.411
TOD_HEIGHT, TOD_WIDTH = 480, 640
TOD_CAMERA = Camera(TOD_FX, TOD_FY, 320.0, 240.0, TOD_HEIGHT, TOD_WIDTH)


def tabletop_camera(*, height: int = TOD_HEIGHT, width: int = TOD_WIDTH) -> Camera:
    """The Tabletop Object Dataset camera, scaled to ``height`` x ``width``."""
    return TOD_CAMERA.resized(height, width)


@dataclass(frozen=True)
class CameraPose:
    """position: (3,) world metres; rotation: (3, 3) whose columns are the camera's x (right),
    y (down) and z (forward) axes in world coordinates (world z points up)."""

    position: np.ndarray
    rotation: np.ndarray

    def lookat(self) -> np.ndarray:
        return self.position + self.rotation[:, 2]


def look_at(position: np.ndarray, target: np.ndarray) -> CameraPose:
    """Pose at ``position`` looking at ``target`` with the image's up roughly world-up."""
    position = np.asarray(position, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return CameraPose(position, np.stack([right, down, forward], axis=1))


def camera_rays(intr: Camera) -> np.ndarray:
    """(H, W, 3) float32 camera-frame ray directions with z = 1, so a ray's parameter is depth."""
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    rays = np.empty((intr.height, intr.width, 3), dtype=np.float32)
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


@lru_cache(maxsize=8)
def cached_rays(intr: Camera) -> np.ndarray:
    """camera_rays, computed once per camera and read-only."""
    rays = camera_rays(intr)
    rays.setflags(write=False)
    return rays


def project_sphere_bbox(intr: Camera, pose: CameraPose, center: np.ndarray, radius: float) -> Optional[tuple]:
    """Conservative pixel box (v0, v1, u0, u1), end-exclusive, covering a world sphere; None when
    it is out of view. The whole image when the camera is inside or near the sphere."""
    p = pose.rotation.T @ (np.asarray(center) - pose.position)
    x, y, z = p
    if z + radius <= 1e-3:
        return None
    if z - radius <= 1e-3:
        return 0, intr.height, 0, intr.width
    us = [intr.cx + intr.fx * (x + sx * radius) / (z + sz * radius) for sx in (-1, 1) for sz in (-1, 1)]
    vs = [intr.cy + intr.fy * (y + sy * radius) / (z + sz * radius) for sy in (-1, 1) for sz in (-1, 1)]
    u0, u1 = max(int(np.floor(min(us))), 0), min(int(np.ceil(max(us))) + 1, intr.width)
    v0, v1 = max(int(np.floor(min(vs))), 0), min(int(np.ceil(max(vs))) + 1, intr.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1
