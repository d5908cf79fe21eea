"""Synthetic tabletop sets generated on first use and cached on disk.

The set is a pure function of its parameters (the generator draws scene i from
``default_rng([seed, i])``), so it is cached under
``<root>/synthetic_tabletop/<hash of the parameters>/`` (root: $MSM_DATASETS, default
./datasets). Generation writes into a private ``<hash>.partial-<pid>`` folder and renames it
into place when complete: an interrupted run leaves no half-written cache, and the next
run starts again (stale partial folders of dead processes are removed).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from typing import List, Optional, Sequence

from ..catalog import register_dataset
from .builtin import datasets_root
from .tabletop import OBJECT_VIEWS, load_tabletop

__all__ = ["synthetic_tabletop_dicts", "synthetic_cache_dir", "register_synthetic_tabletop", "CACHE_FOLDER"]

logger = logging.getLogger(__name__)

CACHE_FOLDER = "synthetic_tabletop"
# Bump when the generator's output changes for the same parameters (invalidates caches).
GENERATOR_VERSION = 1
# Bump when the physics generator's output changes (only its caches carry it).
SIM_VERSION = 3
_DONE = "COMPLETE.json"


def _params(split: str, num_scenes: int, seed: int, height: int, width: int, degrade: Optional[bool],
            focal_scale: float = 1.0, generator: str = "raycast", objects: Sequence[int] = (1, 20),
            camera: str = "mixed") -> dict:
    if split not in ("train", "test"):
        raise ValueError(f"synthetic tabletop: split must be 'train' or 'test', got {split!r}")
    if int(num_scenes) < 1:
        raise ValueError(f"synthetic tabletop: num_scenes must be >= 1, got {num_scenes}")
    if int(height) < 8 or int(width) < 8:
        raise ValueError(f"synthetic tabletop: height/width must be >= 8, got {height}x{width}")
    if not float(focal_scale) > 0:
        raise ValueError(f"synthetic tabletop: focal_scale must be > 0, got {focal_scale}")
    if generator not in ("raycast", "pybullet"):
        raise ValueError(f"synthetic tabletop: generator must be 'raycast' or 'pybullet', got {generator!r}")
    if degrade is None:  # each generator's default: the physics generator's sensor model is on
        degrade = generator == "pybullet"
    params = {"split": split, "num_scenes": int(num_scenes), "seed": int(seed), "height": int(height),
              "width": int(width), "degrade": bool(degrade), "version": GENERATOR_VERSION}
    if float(focal_scale) != 1.0:  # keeps the cache names of unzoomed sets unchanged
        params["focal_scale"] = float(focal_scale)
    if generator != "raycast":  # likewise: the default generator and its options add no key
        lo, hi = (int(x) for x in objects)
        if not 1 <= lo <= hi:
            raise ValueError(f"synthetic tabletop: objects must be (min, max) with 1 <= min <= max, got {objects}")
        if camera not in ("mixed", "realsense", "kinect"):
            raise ValueError(f"synthetic tabletop: camera must be mixed, realsense or kinect, got {camera!r}")
        params["generator"] = generator
        params["sim_version"] = SIM_VERSION
        if (lo, hi) != (1, 20):
            params["objects"] = [lo, hi]
        if camera != "mixed":
            params["camera"] = camera
    return params


def synthetic_cache_dir(*, split: str = "train", num_scenes: int, seed: int = 0, height: int = 96,
                        width: int = 128, degrade: Optional[bool] = None, focal_scale: float = 1.0,
                        generator: str = "raycast", objects: Sequence[int] = (1, 20), camera: str = "mixed",
                        root: Optional[str] = None) -> str:
    """The cache folder of a parameter set (it may not exist yet)."""
    params = _params(split, num_scenes, seed, height, width, degrade, focal_scale, generator, objects, camera)
    digest = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
    return os.path.join(datasets_root(root), CACHE_FOLDER, f"{split}_{digest}")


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


def _generate(final: str, params: dict, progress: bool, num_workers: int = 1) -> None:
    from ..synthetic import Intrinsics, generate_dataset

    _remove_stale_partials(final)
    partial = f"{final}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    logger.info(f"Generating synthetic tabletop set {params} into {final}")
    scale = params.get("focal_scale", 1.0)
    generator = params.get("generator", "raycast")
    if generator == "raycast":
        base = Intrinsics.tabletop(height=params["height"], width=params["width"])
        intr = Intrinsics(base.fx * scale, base.fy * scale, base.cx, base.cy, base.height, base.width)
        kw = dict(intrinsics=intr)
    else:  # the camera model of each scene, at height x width
        options = {"objects": tuple(params.get("objects", (1, 20))), "camera": params.get("camera", "mixed"),
                   "focal_scale": scale}
        kw = dict(height=params["height"], width=params["width"], generator=generator, generator_options=options)
    generate_dataset(partial, fmt="tod", num_scenes=params["num_scenes"], seed=params["seed"],
                     degrade=params["degrade"], split=params["split"], progress=progress, num_workers=num_workers,
                     **kw)
    with open(os.path.join(partial, _DONE), "w") as fh:
        json.dump(params, fh, indent=1)
    try:
        os.rename(partial, final)
    except OSError:
        # another process finished the same set first: use theirs
        if not os.path.isfile(os.path.join(final, _DONE)):
            raise
        shutil.rmtree(partial, ignore_errors=True)


def synthetic_tabletop_dicts(
    *,
    split: str = "train",
    num_scenes: int,
    seed: int = 0,
    height: int = 96,
    width: int = 128,
    degrade: Optional[bool] = None,
    focal_scale: float = 1.0,
    views: Sequence[int] = OBJECT_VIEWS,
    root: Optional[str] = None,
    progress: bool = True,
    generator: str = "raycast",
    objects: Sequence[int] = (1, 20),
    camera: str = "mixed",
    num_workers: int = 1,
) -> List[dict]:
    """Dataset dicts of a synthetic Tabletop-layout set, generating it first if not cached.

    Args:
        split: "train" or "test" (use different seeds for a held-out test set).
        num_scenes: scenes; each gives len(views) images.
        seed: scene i is drawn from default_rng([seed, i]).
        height, width: image size; the Tabletop camera is scaled to it.
        degrade: sensor-like depth (raycast: noise and holes, default off; pybullet: the
            sensor model of its camera, default on).
        focal_scale: multiplies the (scaled) Tabletop focal length: 2 renders the central
            half of the view, i.e. a centre crop of a 2x larger image, so objects cover 4x
            more pixels at the same cost.
        views: Tabletop views to use (2..6 show objects).
        root: datasets root (default $MSM_DATASETS or ./datasets).
        progress: show a progress bar while generating.
        generator: "raycast" (primitives, ray cast; the default) or "pybullet" (physics with YCB
            meshes, real cameras, a sensor model: msm_plugin.data.sim; needs the "sim" extra).
        objects: pybullet: (min, max) objects dropped per scene.
        camera: pybullet: "mixed" (RealSense or Kinect v1 per scene), "realsense" or "kinect".
        num_workers: processes generating scenes (the output does not depend on it).
    """
    params = _params(split, num_scenes, seed, height, width, degrade, focal_scale, generator, objects, camera)
    final = synthetic_cache_dir(split=split, num_scenes=num_scenes, seed=seed, height=height, width=width,
                                degrade=degrade, focal_scale=focal_scale, generator=generator, objects=objects,
                                camera=camera, root=root)
    if not os.path.isfile(os.path.join(final, _DONE)):
        if os.path.isdir(final):  # a folder without the marker was not made by us: do not use it
            raise FileExistsError(f"{final!r} exists but is not a complete synthetic set (no {_DONE}); remove it")
        os.makedirs(os.path.dirname(final), exist_ok=True)
        _generate(final, params, progress, num_workers)
    return load_tabletop(final, split=split, views=views)


def register_synthetic_tabletop(name: str, *, overwrite: bool = False, **params) -> None:
    """Register ``name`` for ``synthetic_tabletop_dicts(**params)`` (generated when first loaded)."""
    _params(params.get("split", "train"), params.get("num_scenes", 0), params.get("seed", 0),
            params.get("height", 96), params.get("width", 128), params.get("degrade"),
            params.get("focal_scale", 1.0), params.get("generator", "raycast"), params.get("objects", (1, 20)),
            params.get("camera", "mixed"))
    register_dataset(name, lambda: synthetic_tabletop_dicts(**params),
                     {"evaluator_type": "uois", "background_labels": [1], **params}, overwrite=overwrite)


# The main job's sets (configs/synthetic): 96 x 128, focal length x2, held-out test scenes from another seed.
MAIN_JOB_SETS = {
    "synthetic_tabletop_train": dict(split="train", num_scenes=400, seed=0, height=96, width=128, focal_scale=2.0),
    "synthetic_tabletop_test": dict(split="test", num_scenes=20, seed=1000, height=96, width=128, focal_scale=2.0),
}


def register_synthetic_main_job_sets() -> None:
    """Register the names of MAIN_JOB_SETS (lazily: nothing is generated until loaded)."""
    for name, params in MAIN_JOB_SETS.items():
        register_synthetic_tabletop(name, overwrite=True, **params)
