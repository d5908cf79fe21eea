"""The ray caster as a scene source: scenes of primitives (scene.py), poses around them, exact
ray-cast views (render.py)."""
from __future__ import annotations

from typing import Optional

import numpy as np

from ...structures import Camera
from ..cameras import CameraPose, look_at
from ..source import MAX_OBJECTS, RenderedView, SceneSource
from .render import render_view
from .scene import Scene, sample_scene


def sample_pose(
    rng: np.random.Generator,
    target: np.ndarray,
    *,
    azimuth: float,
    distance_range: tuple = (0.5, 1.5),
    elevation_deg: tuple = (20.0, 70.0),
    azimuth_jitter_deg: float = 45.0,
    target_jitter: float = 0.05,
) -> CameraPose:
    """A camera ``distance_range`` metres from a jittered ``target``, looking down at
    ``elevation_deg`` degrees, azimuth within ``azimuth_jitter_deg`` of ``azimuth`` (radians)."""
    dist = rng.uniform(*distance_range)
    elev = np.deg2rad(rng.uniform(*elevation_deg))
    az = azimuth + np.deg2rad(rng.uniform(-azimuth_jitter_deg, azimuth_jitter_deg))
    tgt = np.asarray(target, dtype=np.float64) + np.r_[rng.uniform(-target_jitter, target_jitter, 2), 0.0]
    offset = dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    return look_at(tgt + offset, tgt)



class RaycastSource(SceneSource):
    """Scenes of primitives rendered by ray casting; views use the camera they are given."""

    name = "raycast"

    def scene(self, rng: np.random.Generator, *, on_floor: bool = False, max_objects: int = MAX_OBJECTS) -> Scene:
        return sample_scene(rng, on_floor=on_floor, max_objects=max_objects)

    def camera(self, scene: Scene, camera: Camera) -> Camera:
        return camera

    def pose(self, rng: np.random.Generator, scene: Scene, *, distance_range: Optional[tuple] = None,
             elevation_deg: Optional[tuple] = None) -> CameraPose:
        kw = {k: v for k, v in (("distance_range", distance_range), ("elevation_deg", elevation_deg)) if v is not None}
        return sample_pose(rng, scene.focus, azimuth=scene.azimuth, **kw)

    def render(self, scene: Scene, camera: Camera, pose: CameraPose, **kw) -> RenderedView:
        return render_view(scene, camera, pose, **kw)
