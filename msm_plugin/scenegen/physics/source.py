"""The physics generator as a scene source: scenes built and settled with pybullet, cameras
like real ones, rendered with TinyRenderer depth and ids and numpy shading, depth through the
sensor model."""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ...structures import Camera
from ...utils.errors import UserInputError
from ..cameras import CameraPose
from ..source import MAX_OBJECTS, RenderedView, SceneSource, check_objects
from .depth_cameras import CAMERA_CHOICES, CAMERAS, pick_camera, sample_view
from .render import render_physics_view
from .sensor import SensorOptions
from .world import PhysicsScene, World

DEFAULT_OBJECTS = (1, 20)
CROWDED_P = 1 / 3  # scenes with 10 or more objects (when objects allows), besides the uniform draw


class PhysicsSource(SceneSource):
    """Scene / pose / render functions of the physics generator (one pybullet client, opened
    on first use).

    Args:
        objects: (min, max) objects per scene, max at most MAX_OBJECTS (some may fall off and
            be removed): a third of the scenes draw from (max(min, 10), max), the others from
            (min, max).
        camera: "mixed" (RealSense or Kinect per scene), "realsense" or "kinect".
        sensor: the sensor model's default when the writer does not decide (see degrade).
        focal_scale: multiplies the camera's focal length (2: the central half of the view).
        intrinsics: fixed intrinsics instead of the camera model's (e.g. a given real camera).
    """

    name = "pybullet"

    def __init__(self, *, objects: Sequence[int] = DEFAULT_OBJECTS, camera: str = "mixed",
                 focal_scale: float = 1.0, intrinsics: Optional[Camera] = None,
                 sensor_options: SensorOptions = SensorOptions(), max_steps: int = 1200):
        lo, hi = check_objects(objects)
        if camera not in CAMERA_CHOICES:
            raise UserInputError(f"unknown camera {camera!r}; expected one of {CAMERA_CHOICES}")
        if not float(focal_scale) > 0:
            raise UserInputError(f"focal_scale must be > 0, got {focal_scale}")
        self.objects, self.camera_choice, self.focal_scale = (lo, hi), camera, float(focal_scale)
        self.fixed_intrinsics = intrinsics
        self.sensor_options = sensor_options
        self.max_steps = int(max_steps)
        self._world: Optional[World] = None

    @property
    def world(self) -> World:
        if self._world is None:
            self._world = World()
        return self._world

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def nominal_cameras(self, camera: Camera) -> list:
        if self.fixed_intrinsics is not None:
            return [self.fixed_intrinsics]
        kinds = tuple(CAMERAS) if self.camera_choice == "mixed" else (self.camera_choice,)
        return [CAMERAS[k].intrinsics(height=camera.height, width=camera.width, focal_scale=self.focal_scale)
                for k in kinds]

    def scene(self, rng: np.random.Generator, *, on_floor: bool = False,
              max_objects: int = MAX_OBJECTS) -> PhysicsScene:
        lo, hi = self.objects
        hi = max(lo, min(hi, int(max_objects)))
        camera = pick_camera(self.camera_choice, rng)
        jitter_seed = int(rng.integers(2 ** 32))  # this unit's intrinsics jitter
        crowded = max(lo, min(10, hi))
        if hi >= 10 and rng.uniform() < CROWDED_P:  # crowded scenes as real frames have them
            num = int(rng.integers(crowded, hi + 1))
        else:
            num = int(rng.integers(lo, hi + 1))
        scene = self.world.build(rng, num_objects=num, on_floor=on_floor, max_steps=self.max_steps)
        scene.camera = camera
        scene.info["intrinsics_seed"] = jitter_seed
        return scene

    def camera(self, scene: PhysicsScene, camera: Camera) -> Camera:
        """The scene's depth camera at ``camera``'s size (or the fixed intrinsics)."""
        if self.fixed_intrinsics is not None:
            return self.fixed_intrinsics
        rng = np.random.default_rng(scene.info["intrinsics_seed"])
        return scene.camera.intrinsics(height=camera.height, width=camera.width, rng=rng,
                                       focal_scale=self.focal_scale)

    def pose(self, rng: np.random.Generator, scene: PhysicsScene, *, distance_range=None,
             elevation_deg=None) -> CameraPose:
        lo, hi = distance_range if distance_range is not None else (0.4, 1.5)
        # no closer than the camera sees (Kinect v1: from about 0.45 m)
        lo = max(lo, scene.camera.min_depth + 0.2)
        kw = {"distance_range": (lo, max(hi, lo + 0.3))}
        if elevation_deg is not None:
            kw["elevation_deg"] = elevation_deg
        # any yaw over the front half of the table; walls and furniture stand at the back
        return sample_view(rng, scene.focus, target_jitter=min(0.08, 0.3 * scene.info.get("spread", 0.1) + 0.02),
                           azimuth=scene.azimuth, azimuth_range_deg=100.0, **kw)

    def render(self, scene: PhysicsScene, camera: Camera, pose: CameraPose, **kw) -> RenderedView:
        return render_physics_view(self.world, scene, camera, pose, sensor_options=self.sensor_options, **kw)
