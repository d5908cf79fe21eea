"""The one interface of the scene sources: a source samples a scene, gives the camera its
views use, samples camera poses and renders views. Two sources implement it: the ray caster
(``raycast``: primitives, exact ray casting) and the physics generator (``pybullet``: YCB
meshes dropped with pybullet, real depth cameras and their sensor model); writers.make_source
builds one by name."""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..structures import Camera
from ..utils.errors import UserInputError
from .cameras import CameraPose

GENERATORS = ("raycast", "pybullet")

# The most objects a scene holds, for both sources: the ray caster draws 1-20 per scene; the
# physics generator's (min, max) is bounded by it (each dropped object adds simulation time:
# 80 took 12 s a scene, 2000 minutes, with most falling off the table).
MAX_OBJECTS = 20


def check_objects(objects: Sequence[int], where: str = "objects") -> Tuple[int, int]:
    """(min, max) objects per scene as ints; UserInputError naming ``where`` unless
    1 <= min <= max <= MAX_OBJECTS."""
    try:
        lo, hi = (int(x) for x in objects)
    except (TypeError, ValueError):
        raise UserInputError(f"{where} must be (min, max) objects per scene, got {objects!r}") from None
    if not 1 <= lo <= hi:
        raise UserInputError(f"{where} must be (min, max) with 1 <= min <= max, got {(lo, hi)}")
    if hi > MAX_OBJECTS:
        raise UserInputError(f"{where} {lo} {hi}: a scene holds at most {MAX_OBJECTS} objects "
                             f"(msm_plugin.scenegen.MAX_OBJECTS); give a max of {MAX_OBJECTS} or less")
    return lo, hi

# Label codes of a RenderedView: the dataset writers map these to each layout's convention.
LABEL_BACKGROUND, LABEL_FLOOR, LABEL_TABLE, LABEL_FIRST_OBJECT = 0, 1, 2, 3


@dataclass
class RenderedView:
    """rgb: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres, 0 = no reading (after
    degradation, if any); depth_mm: the same as uint16 millimetres; label: (H, W) int32 with
    0 background (walls, nothing), 1 floor, 2 table, 3 + k object k of the scene's objects."""

    rgb: np.ndarray
    depth: np.ndarray
    depth_mm: np.ndarray
    label: np.ndarray


class SceneSource(abc.ABC):
    """Scenes, cameras, poses and views of one generator. A scene has ``objects`` (a list) and
    ``describe()`` (a JSON-able dict); all randomness comes from the ``rng`` arguments."""

    name: str

    @abc.abstractmethod
    def scene(self, rng: np.random.Generator, *, on_floor: bool = False, max_objects: int = MAX_OBJECTS):
        """A random scene: objects on a table, or on the floor (``on_floor``); at most
        ``max_objects`` (a layout's own bound) unless the source's own minimum is larger."""

    @abc.abstractmethod
    def camera(self, scene, camera: Camera) -> Camera:
        """The intrinsics the views of ``scene`` use, given the requested ``camera`` (its size)."""

    @abc.abstractmethod
    def pose(self, rng: np.random.Generator, scene, *, distance_range: Optional[tuple] = None,
             elevation_deg: Optional[tuple] = None) -> CameraPose:
        """A camera pose looking at the scene's objects (None: the source's default ranges)."""

    @abc.abstractmethod
    def render(self, scene, camera: Camera, pose: CameraPose, *, show_background: bool = True,
               show_table: bool = True, objects: Optional[Sequence[int]] = None, degrade: bool = False,
               rng: Optional[np.random.Generator] = None) -> RenderedView:
        """One view. objects: indices into scene.objects to show (None: all); degrade:
        sensor-like depth (needs ``rng``, which also draws image noise when given)."""

    def nominal_cameras(self, camera: Camera) -> List[Camera]:
        """The intrinsics the views may use for the requested ``camera``, before any per-scene
        jitter (checked before a set is written); the ray caster uses ``camera`` itself."""
        return [camera]

    def close(self) -> None:
        """Free what the source holds (a physics client); it may be used again afterwards."""

