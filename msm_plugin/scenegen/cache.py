"""Synthetic tabletop sets generated on first use and cached on disk.

A set is a pure function of its ``SyntheticSetSpec`` (the generator draws scene i from
``default_rng([seed, i])``), so it is cached under
``<root>/synthetic_tabletop/<split>_<hash of the spec's parameters>/`` (root: $MSM_DATASETS,
default ./datasets). Generation writes into a private ``<folder>.partial-<pid>`` folder and
renames it into place when complete: an interrupted run leaves no half-written cache, and the
next run starts again (stale partial folders of dead processes are removed).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from dataclasses import dataclass
from typing import Optional, Tuple

from ..data.datasets.builtin import datasets_root
from ..utils.errors import UserFacingError, UserInputError
from .cameras import tabletop_camera
from .physics.depth_cameras import CAMERA_CHOICES, MIXED
from .physics.sensor import SensorOptions
from .physics.source import DEFAULT_OBJECTS, SceneOptions
from .source import GENERATORS, check_objects
from .writers import generate_dataset

__all__ = ["SyntheticSetSpec", "ensure_cached", "CACHE_FOLDER", "GENERATOR_VERSION", "SIM_VERSION", "EXTRAS_VERSION"]

logger = logging.getLogger(__name__)

CACHE_FOLDER = "synthetic_tabletop"
# Bump when the generator's output changes for the same parameters (invalidates caches).
GENERATOR_VERSION = 1
# Bump when the physics generator's output changes (only its caches carry it).
SIM_VERSION = 4
# Bump when the output of what only some physics sets use changes: SceneOptions (arrangements
# "tower" and "large", distractors, view ranges), the artefact switches of SensorOptions, and
# the camera models beyond "mixed", "realsense" and "kinect" (only those sets carry it, so the
# others keep their caches).
EXTRAS_VERSION = 1
_DONE = "COMPLETE.json"


def _fail(message: str):
    raise UserInputError(f"synthetic tabletop: {message}")


@dataclass(frozen=True)
class SyntheticSetSpec:
    """The parameters of a synthetic Tabletop-layout set (checked on construction).

    Args:
        num_scenes: scenes; each gives 7 Tabletop views.
        split: "train" or "test" (use different seeds for a held-out test set).
        seed: scene i is drawn from default_rng([seed, i]).
        height, width: image size; the Tabletop camera (raycast) or each scene's depth camera
            (pybullet) is scaled to it.
        degrade: sensor-like depth (raycast: noise and holes, default off; pybullet: the
            sensor model of its camera, default on); None resolves to the generator's default.
        focal_scale: multiplies the focal length: 2 renders the central half of the view, i.e.
            a centre crop of a 2x larger image, so objects cover 4x more pixels at the same cost.
        generator: "raycast" (primitives, ray cast) or "pybullet" (physics with YCB meshes, real
            cameras, a sensor model; needs the "sim" extra).
        objects: pybullet: (min, max) objects dropped per scene.
        camera: pybullet: "mixed" (RealSense or Kinect v1 per scene) or a camera model of
            physics.CAMERAS ("realsense", "kinect", "realsense_hd", "xtion", "azure_kinect");
            give height and width in the model's own aspect (16:9 for realsense_hd and
            azure_kinect, physics.WIDE_CAMERAS).
        scene: pybullet: physics.SceneOptions (arrangements, distractors, view ranges);
            None: the defaults.
        sensor: pybullet: physics.SensorOptions (the sensor model's rates and artefact
            switches: 8-bit depth, a range cut-off, missing bands, holes); None: the defaults.
    """

    num_scenes: int
    split: str = "train"
    seed: int = 0
    height: int = 96
    width: int = 128
    degrade: Optional[bool] = None
    focal_scale: float = 1.0
    generator: str = "raycast"
    objects: Tuple[int, int] = DEFAULT_OBJECTS
    camera: str = "mixed"
    scene: Optional[SceneOptions] = None
    sensor: Optional[SensorOptions] = None

    def __post_init__(self):
        if self.split not in ("train", "test"):
            _fail(f"split must be 'train' or 'test', got {self.split!r}")
        if int(self.num_scenes) < 1:
            _fail(f"num_scenes must be >= 1, got {self.num_scenes}")
        if int(self.height) < 8 or int(self.width) < 8:
            _fail(f"height/width must be >= 8, got {self.height}x{self.width}")
        if not float(self.focal_scale) > 0:
            _fail(f"focal_scale must be > 0, got {self.focal_scale}")
        if self.generator not in GENERATORS:
            _fail(f"generator must be 'raycast' or 'pybullet', got {self.generator!r}")
        if int(self.seed) < 0:
            _fail(f"seed must be >= 0, got {self.seed}")
        if self.generator == "pybullet":
            try:
                lo, hi = check_objects(self.objects)
            except UserInputError as e:
                _fail(str(e))
            if self.camera not in CAMERA_CHOICES:
                _fail(f"camera must be one of {', '.join(CAMERA_CHOICES)}, got {self.camera!r}")
            for name, kind in (("scene", SceneOptions), ("sensor", SensorOptions)):
                value = getattr(self, name)
                if value is not None and not isinstance(value, kind):
                    _fail(f"{name} must be a msm_plugin.scenegen.physics.{kind.__name__} or None, got {value!r}")
        else:  # the ray caster draws 1-20 objects with the Tabletop camera: these would be ignored
            lo, hi = (int(x) for x in self.objects)
            if (lo, hi) != tuple(DEFAULT_OBJECTS) or self.camera != "mixed":
                _fail(f"objects={self.objects!r} and camera={self.camera!r} are options of the pybullet generator; "
                      "the raycast generator draws 1-20 objects per scene with the Tabletop camera")
            if self.scene is not None or self.sensor is not None:
                _fail("scene and sensor are options of the pybullet generator; the raycast generator has neither")
        degrade = self.generator == "pybullet" if self.degrade is None else bool(self.degrade)
        for name, value in (("num_scenes", int(self.num_scenes)), ("seed", int(self.seed)),
                            ("height", int(self.height)), ("width", int(self.width)), ("degrade", degrade),
                            ("focal_scale", float(self.focal_scale)), ("objects", (lo, hi))):
            object.__setattr__(self, name, value)

    def params(self) -> dict:
        """What names the cache: the defaults of the later options add no key, so adding an
        option kept the names (and the caches) of the sets made before it."""
        params = {"split": self.split, "num_scenes": self.num_scenes, "seed": self.seed, "height": self.height,
                  "width": self.width, "degrade": self.degrade, "version": GENERATOR_VERSION}
        if self.focal_scale != 1.0:
            params["focal_scale"] = self.focal_scale
        if self.generator != "raycast":
            params["generator"] = self.generator
            params["sim_version"] = SIM_VERSION
            if self.objects != tuple(DEFAULT_OBJECTS):
                params["objects"] = list(self.objects)
            if self.camera != "mixed":
                params["camera"] = self.camera
            scene = self.scene.changed() if self.scene is not None else {}
            sensor = self.sensor.changed() if self.sensor is not None else {}
            if scene:
                params["scene"] = scene
            if sensor:
                params["sensor"] = sensor
            if scene or sensor or self.camera not in ("mixed", *MIXED):
                params["extras_version"] = EXTRAS_VERSION
        return params

    def cache_dir(self, root: Optional[str] = None) -> str:
        """The set's cache folder under datasets root ``root`` (it may not exist yet)."""
        digest = hashlib.sha1(json.dumps(self.params(), sort_keys=True).encode()).hexdigest()[:12]
        return os.path.join(datasets_root(root), CACHE_FOLDER, f"{self.split}_{digest}")

    def generate(self, out: str, *, progress: bool = False, num_workers: int = 1) -> int:
        """Write the set (Tabletop layout) under ``out``; returns the number of images."""
        if self.generator == "raycast":
            kw = dict(intrinsics=tabletop_camera(height=self.height, width=self.width).zoomed(self.focal_scale))
        else:  # the depth camera of each scene, at height x width
            options = {"objects": self.objects, "camera": self.camera, "focal_scale": self.focal_scale}
            if self.scene is not None:
                options["scene_options"] = self.scene
            if self.sensor is not None:
                options["sensor_options"] = self.sensor
            kw = dict(height=self.height, width=self.width, generator=self.generator, generator_options=options)
        return generate_dataset(out, fmt="tod", num_scenes=self.num_scenes, seed=self.seed, degrade=self.degrade,
                                split=self.split, progress=progress, num_workers=num_workers, **kw)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_partials(final: str) -> None:
    parent, base = os.path.split(final)
    if not os.path.isdir(parent):
        return
    for name in os.listdir(parent):
        if not name.startswith(base + ".partial-"):
            continue
        try:
            pid = int(name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(os.path.join(parent, name), ignore_errors=True)


def _generate(spec: SyntheticSetSpec, final: str, progress: bool, num_workers: int) -> None:
    _remove_stale_partials(final)
    partial = f"{final}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    logger.info(f"Generating synthetic tabletop set {spec.params()} into {final}")
    spec.generate(partial, progress=progress, num_workers=num_workers)
    with open(os.path.join(partial, _DONE), "w") as fh:  # the folder is renamed into place below
        json.dump(spec.params(), fh, indent=1)
    try:
        os.rename(partial, final)
    except OSError:
        # another process finished the same set first: use theirs
        if not os.path.isfile(os.path.join(final, _DONE)):
            raise
        shutil.rmtree(partial, ignore_errors=True)


def ensure_cached(spec: SyntheticSetSpec, *, root: Optional[str] = None, progress: bool = True,
                  num_workers: int = 1) -> str:
    """The cache folder of ``spec`` under datasets root ``root``, generated first if it is not
    there (``num_workers`` processes; the output does not depend on it)."""
    final = spec.cache_dir(root)
    if not os.path.isfile(os.path.join(final, _DONE)):
        if os.path.isdir(final):  # a folder without the marker was not made by us: do not use it
            raise FileExistsError(f"{final!r} exists but is not a complete synthetic set (no {_DONE}); remove it")
        base = datasets_root(root)
        for folder in (base, os.path.dirname(final)):
            if os.path.exists(folder) and not os.path.isdir(folder):
                raise UserInputError(f"datasets root {base!r} ($MSM_DATASETS): {folder!r} is a file, not a folder; "
                                     "point MSM_DATASETS (or --root) at a folder")
        try:
            os.makedirs(os.path.dirname(final), exist_ok=True)
            _generate(spec, final, progress, num_workers)
        except (PermissionError, NotADirectoryError) as e:
            raise UserFacingError(f"cannot write the synthetic set into {final!r} ({e.strerror or e}): make the "
                                  "datasets root ($MSM_DATASETS) writable, or point it at another folder") from None
    return final
