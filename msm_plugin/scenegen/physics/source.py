"""The physics generator as a scene source: scenes built and settled with pybullet, cameras
like real ones, rendered with TinyRenderer depth and ids and numpy shading, depth through the
sensor model."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ...structures import Camera
from ...utils.errors import UserInputError
from ..cameras import CameraPose
from ..source import MAX_OBJECTS, RenderedView, SceneSource, check_objects
from .depth_cameras import CAMERA_CHOICES, CAMERAS, MIXED, pick_camera, sample_view
from .distractors import DISTRACTORS
from .render import render_physics_view
from .sensor import SensorOptions
from .world import ALL_ARRANGEMENTS, FLAT_KINDS, PhysicsScene, World

DEFAULT_OBJECTS = (1, 20)
CROWDED_P = 1 / 3  # scenes with 10 or more objects (when objects allows), besides the uniform draw
DEFAULT_DISTANCE = (0.4, 1.5)  # metres from the camera to the objects
VIEW_MARGIN = 0.15  # metres: views of explicit SceneOptions distances stay this far beyond the camera's min_depth


def _pair(value, name: str, lo: float, hi: float) -> Optional[tuple]:
    if value is None:
        return None
    try:
        a, b = (float(x) for x in value)
    except (TypeError, ValueError):
        raise UserInputError(f"scene options: {name} must be (min, max), got {value!r}") from None
    if not lo <= a <= b <= hi:
        raise UserInputError(f"scene options: {name} must be (min, max) with {lo:g} <= min <= max <= {hi:g}, "
                             f"got {(a, b)}")
    return a, b


@dataclass(frozen=True)
class SceneOptions:
    """What the scenes and views of a physics set look like, beyond the defaults (each None or
    empty: the generator's default, so sets made without them keep their output and names).

    Args:
        arrangements: each scene arranges its first objects as one of these (drawn uniformly;
            world.ALL_ARRANGEMENTS: "scatter", "row", "cluster", "stack", "lean", "tower",
            "large"); (): drawn with the default probabilities of world.ARRANGEMENTS.
        distractors: in every scene (distractors.DISTRACTORS: "wall", "keyboard", "board",
            "paper", "arm"), labelled background.
        distance_range: (min, max) metres from the camera to the objects (default 0.4-1.5,
            from the camera's min_depth + 0.2); views stay VIEW_MARGIN beyond its min_depth.
        elevation_deg: (min, max) degrees the views look down (default 20-80).
        top_down_p: the fraction of views looking straight down (90 degrees).
        flat_kinds: the generator's labelled flat objects allowed (world.FLAT_KINDS: "paper",
            "book", "marker"); None: all; (): none.
    """

    arrangements: tuple = ()
    distractors: tuple = ()
    distance_range: Optional[tuple] = None
    elevation_deg: Optional[tuple] = None
    top_down_p: float = 0.0
    flat_kinds: Optional[tuple] = None

    def __post_init__(self):
        for name, allowed in (("arrangements", ALL_ARRANGEMENTS), ("distractors", DISTRACTORS),
                              ("flat_kinds", FLAT_KINDS)):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, str):
                value = (value,)
            value = tuple(value)
            bad = [v for v in value if v not in allowed]
            if bad:
                raise UserInputError(f"scene options: unknown {name[:-1].replace('_', ' ')} {bad[0]!r}; "
                                     f"expected some of {', '.join(allowed)}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "distance_range", _pair(self.distance_range, "distance_range", 0.05, 10.0))
        object.__setattr__(self, "elevation_deg", _pair(self.elevation_deg, "elevation_deg", 0.0, 90.0))
        if not 0.0 <= float(self.top_down_p) <= 1.0:
            raise UserInputError(f"scene options: top_down_p must be in [0, 1], got {self.top_down_p}")
        object.__setattr__(self, "top_down_p", float(self.top_down_p))

    def changed(self) -> dict:
        """The fields that differ from the defaults, as plain values (what names a cache)."""
        base = SceneOptions()
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()
                if v != getattr(base, k)}


class PhysicsSource(SceneSource):
    """Scene / pose / render functions of the physics generator (one pybullet client, opened
    on first use).

    Args:
        objects: (min, max) objects per scene, max at most MAX_OBJECTS (some may fall off and
            be removed): a third of the scenes draw from (max(min, 10), max), the others from
            (min, max).
        camera: "mixed" (RealSense or Kinect per scene) or a name of depth_cameras.CAMERAS
            ("realsense", "kinect", "realsense_hd", "xtion", "azure_kinect").
        focal_scale: multiplies the camera's focal length (2: the central half of the view).
        intrinsics: fixed intrinsics instead of the camera model's (e.g. a given real camera).
        sensor_options: the sensor model's rates and artefact switches.
        scene_options: arrangements, distractors and view ranges (SceneOptions).
    """

    name = "pybullet"

    def __init__(self, *, objects=DEFAULT_OBJECTS, camera: str = "mixed",
                 focal_scale: float = 1.0, intrinsics: Optional[Camera] = None,
                 sensor_options: SensorOptions = SensorOptions(), scene_options: SceneOptions = SceneOptions(),
                 max_steps: int = 1200):
        lo, hi = check_objects(objects)
        if camera not in CAMERA_CHOICES:
            raise UserInputError(f"unknown camera {camera!r}; expected one of {CAMERA_CHOICES}")
        if not float(focal_scale) > 0:
            raise UserInputError(f"focal_scale must be > 0, got {focal_scale}")
        self.objects, self.camera_choice, self.focal_scale = (lo, hi), camera, float(focal_scale)
        self.fixed_intrinsics = intrinsics
        self.sensor_options = sensor_options
        self.scene_options = scene_options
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
        kinds = MIXED if self.camera_choice == "mixed" else (self.camera_choice,)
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
        o = self.scene_options
        kw = {}
        if o.arrangements:
            kw["arrangement"] = o.arrangements[int(rng.integers(len(o.arrangements)))] if num >= 2 else "scatter"
        if o.distractors:
            kw["distractors"] = o.distractors
        if o.flat_kinds is not None:
            kw["flat_kinds"] = o.flat_kinds
        scene = self.world.build(rng, num_objects=num, on_floor=on_floor, max_steps=self.max_steps, **kw)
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
        o = self.scene_options
        if distance_range is None and o.distance_range is not None:
            # the set's own range: as asked, only kept VIEW_MARGIN beyond what the camera sees
            lo, hi = o.distance_range
            lo = max(lo, scene.camera.min_depth + VIEW_MARGIN)
            kw = {"distance_range": (lo, max(hi, lo + 0.05))}
        else:
            lo, hi = distance_range if distance_range is not None else DEFAULT_DISTANCE
            # no closer than the camera sees (Kinect v1: from about 0.45 m)
            lo = max(lo, scene.camera.min_depth + 0.2)
            kw = {"distance_range": (lo, max(hi, lo + 0.3))}
        if elevation_deg is None:
            elevation_deg = o.elevation_deg
        if elevation_deg is not None:
            kw["elevation_deg"] = elevation_deg
        if o.top_down_p > 0:
            kw["top_down_p"] = o.top_down_p
        # any yaw over the front half of the table (60 degrees either way where it stands
        # against a wall); walls and furniture stand at the back
        return sample_view(rng, scene.focus, target_jitter=min(0.08, 0.3 * scene.info.get("spread", 0.1) + 0.02),
                           azimuth=scene.azimuth, azimuth_range_deg=scene.info.get("azimuth_range_deg", 100.0), **kw)

    def render(self, scene: PhysicsScene, camera: Camera, pose: CameraPose, **kw) -> RenderedView:
        return render_physics_view(self.world, scene, camera, pose, sensor_options=self.sensor_options, **kw)
