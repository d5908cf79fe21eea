"""Write synthetic scenes in each dataset's on-disk layout: Tabletop Object Dataset (tod),
OCID, OSD and COCO-format JSON. Scene i is drawn from numpy.random.default_rng([seed, i]),
so the output is a pure function of the arguments.

Scenes, cameras, poses and views come from a scene source (source.SceneSource): the ray
caster (``generator="raycast"``, the default) or the physics generator (``"pybullet"``).
Every file is written atomically (msm_plugin.utils.file_io)."""
from __future__ import annotations

import json
import os
import re
import warnings
from typing import Optional

import cv2
import numpy as np

from ..data.io import MAX_PIXELS_ENV, max_image_pixels, write_palette_png
from ..data.pcd import write_pcd
from ..structures import Camera
from ..utils.errors import UserFacingError, UserInputError
from ..utils.file_io import atomic_write, write_image, write_json
from .cameras import tabletop_camera
from .physics import PhysicsSource
from .raycast import RaycastSource
from .source import GENERATORS, LABEL_FIRST_OBJECT, MAX_OBJECTS, RenderedView, SceneSource

FORMATS = ("tod", "ocid", "osd", "coco")
TOD_SPLIT_DIRS = {"train": "training_set", "test": "test_set"}
COCO_JSON = "annotations/coco_anns_synthetic_{split}.json"
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
# The most objects a scene of these layouts holds, as in the real sets (others: MAX_OBJECTS).
LAYOUT_MAX_OBJECTS = {"ocid": 12, "osd": 15}
# OCID frame names carry the frame's minute and second within the sequence's hour.
MAX_FRAMES_PER_SEQUENCE = 3600


def make_source(generator: str = "raycast", **options) -> SceneSource:
    """A scene source by name: "raycast" (no options) or "pybullet" (options of
    physics.PhysicsSource: objects, camera, focal_scale, intrinsics, sensor_options,
    scene_options)."""
    if generator == "raycast":
        if options:
            raise UserInputError(f"the raycast generator takes no options, got {sorted(options)}")
        return RaycastSource()
    if generator == "pybullet":
        return PhysicsSource(**options)
    raise UserInputError(f"unknown generator {generator!r}; expected one of {GENERATORS}")


def depth_to_pcd_xyz(depth_mm: np.ndarray, intr: Camera) -> np.ndarray:
    """(H, W, 3) float32 camera-frame points from uint16 mm depth; NaN where depth is 0 (a .pcd's
    missing points)."""
    xyz = intr.backproject(depth_mm.astype(np.float32) / 1000.0)
    xyz[depth_mm == 0] = np.nan
    return xyz


def _write_rgb(path: str, view: RenderedView) -> None:
    write_image(path, view.rgb[..., ::-1])  # JPEG at OpenCV's default quality, 95


def _write_png(path: str, array: np.ndarray) -> None:
    write_image(path, array)


def _write_tod_scene(root: str, i: int, rng, intr: Camera, degrade: bool, source) -> int:
    scene = source.scene(rng)
    intr = source.camera(scene, intr)
    d = os.path.join(root, f"scene_{i:05d}")
    os.makedirs(d, exist_ok=True)
    views = []
    for v in range(7):
        pose = source.pose(rng, scene)
        r = source.render(scene, intr, pose, show_table=v >= 1, objects=None if v >= 2 else [],
                          degrade=degrade, rng=rng)
        # TOD labels: 0 background, 1 table, objects from 2.
        seg = np.where(r.label >= LABEL_FIRST_OBJECT, r.label - 1, np.where(r.label == 2, 1, 0))
        _write_rgb(os.path.join(d, f"rgb_{v:05d}.jpeg"), r)
        _write_png(os.path.join(d, f"depth_{v:05d}.png"), r.depth_mm)
        write_palette_png(os.path.join(d, f"segmentation_{v:05d}.png"), seg)
        views.append({"view_num": v, "camera_pos": pose.position.round(5).tolist(),
                      "lookat_pos": pose.lookat().round(5).tolist()})
    desc = {"views": views, "camera_intrinsics": intr.as_dict(with_size=True)}
    desc.update(scene.describe())
    text = json.dumps(desc, indent=1).encode()
    atomic_write(os.path.join(d, "scene_description.txt"), lambda fh: fh.write(text))
    return 7


def _write_ocid_sequence(root: str, i: int, rng, intr: Camera, degrade: bool, frames: int, pcd_data: str,
                         source) -> int:
    kind = "table" if i % 2 == 0 else "floor"
    level = "top" if (i // 2) % 2 == 0 else "bottom"
    seq = os.path.join(root, "ARID20", kind, level, f"seq{i // 4 + 1:02d}")  # (kind, level) cycles every 4
    for sub in ("rgb", "depth", "label", "pcd"):
        os.makedirs(os.path.join(seq, sub), exist_ok=True)
    scene = source.scene(rng, on_floor=kind == "floor", max_objects=LAYOUT_MAX_OBJECTS["ocid"])
    intr = source.camera(scene, intr)
    elev = (50.0, 70.0) if level == "top" else (20.0, 45.0)
    pose = source.pose(rng, scene, distance_range=(0.6, 1.3), elevation_deg=elev)
    n = len(scene.objects)
    # frame j shows the first ceil(n (j + 1) / frames) objects: added group by group; with more
    # frames than objects, a frame repeats the one before it (same view, new sensor noise)
    counts = [max(1, int(np.ceil(n * (j + 1) / frames))) for j in range(frames)]
    for j, count in enumerate(counts):
        r = source.render(scene, intr, pose, objects=list(range(count)), degrade=degrade, rng=rng)
        # OCID labels: 1 floor, 2 table (table scenes), objects above that.
        first = 3 if kind == "table" else 2
        lab = np.where(r.label >= LABEL_FIRST_OBJECT, r.label - LABEL_FIRST_OBJECT + first, r.label)
        stem = f"result_2018-08-{1 + i % 28:02d}-{10 + i // 28 % 12:02d}-{j // 60:02d}-{j % 60:02d}"
        _write_png(os.path.join(seq, "rgb", stem + ".png"), r.rgb[..., ::-1])
        _write_png(os.path.join(seq, "depth", stem + ".png"), r.depth_mm)
        _write_png(os.path.join(seq, "label", stem + ".png"), lab.astype(np.uint8))
        write_pcd(os.path.join(seq, "pcd", stem + ".pcd"), depth_to_pcd_xyz(r.depth_mm, intr), r.rgb, data=pcd_data)
    return len(counts)


def _osd_names(num: int) -> list:
    n_learn = int(round(num * 45 / 111))
    return [f"learn{i}" if i < n_learn else f"test{i - n_learn}" for i in range(num)]


def _write_osd_scene(root: str, name: str, rng, intr: Camera, degrade: bool, pcd_data: str, source) -> int:
    scene = source.scene(rng, max_objects=LAYOUT_MAX_OBJECTS["osd"])
    intr = source.camera(scene, intr)
    pose = source.pose(rng, scene, distance_range=(0.6, 1.3))
    r = source.render(scene, intr, pose, degrade=degrade, rng=rng)
    lab = np.zeros_like(r.label)
    for new, old in enumerate(sorted(set(np.unique(r.label)) - {0, 1, 2}), start=1):
        lab[r.label == old] = new  # OSD: objects 1..N, table and everything else 0
    for sub in ("image_color", "annotation", "disparity", "pcd"):
        os.makedirs(os.path.join(root, sub), exist_ok=True)
    _write_png(os.path.join(root, "image_color", name + ".png"), r.rgb[..., ::-1])
    _write_png(os.path.join(root, "annotation", name + ".png"), lab.astype(np.uint8))
    _write_png(os.path.join(root, "disparity", name + ".png"), r.depth_mm)  # OSD: really depth in mm
    write_pcd(os.path.join(root, "pcd", name + ".pcd"), depth_to_pcd_xyz(r.depth_mm, intr), r.rgb, data=pcd_data)
    return 1


def _coco_scene(root: str, split: str, i: int, rng, intr: Camera, degrade: bool, source) -> tuple:
    """Writes the images of scene i; returns (image record, annotations without their "id")."""
    from pycocotools import mask as mask_utils

    scene = source.scene(rng)
    intr = source.camera(scene, intr)
    pose = source.pose(rng, scene)
    r = source.render(scene, intr, pose, degrade=degrade, rng=rng)
    rel_rgb, rel_depth = f"{split}/color/{i:06d}.png", f"{split}/depth/{i:06d}.png"
    for rel in (rel_rgb, rel_depth):
        os.makedirs(os.path.dirname(os.path.join(root, rel)), exist_ok=True)
    _write_png(os.path.join(root, rel_rgb), r.rgb[..., ::-1])
    _write_png(os.path.join(root, rel_depth), r.depth_mm)
    image = {"id": i, "file_name": rel_rgb, "height": intr.height, "width": intr.width,
             "depth_file_name": rel_depth, "camera": intr.as_dict()}
    anns = []
    for old in sorted(set(np.unique(r.label)) - {0, 1, 2}):
        m = np.asfortranarray((r.label == old).astype(np.uint8))
        rle = mask_utils.encode(m)
        rle["counts"] = rle["counts"].decode("ascii")
        anns.append({"image_id": i, "category_id": 1, "iscrowd": 0, "segmentation": rle,
                     "area": float(mask_utils.area(rle)), "bbox": [float(x) for x in mask_utils.toBbox(rle)]})
    return image, anns


def _check_size(height: int, width: int) -> None:
    """Refuse images larger than the readers take (max_image_pixels): they could not be read."""
    limit = max_image_pixels()
    if int(height) * int(width) > limit:
        raise UserInputError(f"{height} x {width} images are {int(height) * int(width):,} pixels, more than the limit "
                             f"of {limit:,} ({MAX_PIXELS_ENV}) of the readers: choose a smaller height and width, or "
                             f"raise {MAX_PIXELS_ENV} if such frames are meant")


_WORKER_SOURCE: dict = {}


def _write_scene(task: tuple):
    """Write scene i of a set (in this process or a pool worker); returns the writer's result."""
    fmt, out, i, seed, intr, degrade, extra, generator, options = task
    key = (generator, repr(sorted(options.items())))
    if key not in _WORKER_SOURCE:
        _WORKER_SOURCE.clear()
        _WORKER_SOURCE[key] = make_source(generator, **options)
    source = _WORKER_SOURCE[key]
    rng = np.random.default_rng([seed, i])
    if fmt == "tod":
        return _write_tod_scene(os.path.join(out, TOD_SPLIT_DIRS[extra["split"]]), i, rng, intr, degrade, source)
    if fmt == "ocid":
        return _write_ocid_sequence(out, i, rng, intr, degrade, extra["frames"], extra["pcd_data"], source)
    if fmt == "osd":
        return _write_osd_scene(out, extra["names"][i], rng, intr, degrade, extra["pcd_data"], source)
    return _coco_scene(out, extra["split"], i, rng, intr, degrade, source)


def _worker_init() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    cv2.setNumThreads(1)


def generate_dataset(
    out: str,
    *,
    fmt: str,
    num_scenes: int,
    seed: int = 0,
    height: int = 480,
    width: int = 640,
    intrinsics: Optional[Camera] = None,
    degrade: Optional[bool] = None,
    split: str = "train",
    frames_per_sequence: int = 3,
    pcd_data: str = "binary",
    progress: bool = False,
    generator: str = "raycast",
    generator_options: Optional[dict] = None,
    num_workers: int = 1,
) -> int:
    """Write ``num_scenes`` scenes under ``out`` (the dataset root) in layout ``fmt``.

    Args:
        intrinsics: default: the Tabletop camera scaled to height x width (raycast) or the
            scene's camera model at height x width (pybullet).
        degrade: sensor-like depth; default: on for the real-sensor layouts (ocid, osd) with
            raycast, always on with pybullet (its sensor model).
        split: tod: "train" -> out/training_set, "test" -> out/test_set; coco: the JSON's name.
        frames_per_sequence: OCID: frames per sequence (1 to MAX_FRAMES_PER_SEQUENCE), objects
            added one group at a time (more frames than objects repeat a view, new noise).
        generator: "raycast" or "pybullet"; generator_options: the pybullet generator's
            options (objects=(min, max), camera="mixed" or a name of physics.CAMERAS,
            focal_scale, scene_options=physics.SceneOptions, sensor_options=physics.SensorOptions).
        num_workers: > 1: scenes are written by a pool of processes (same output).
    Returns the number of images written.
    """
    if fmt not in FORMATS:
        raise UserInputError(f"unknown format {fmt!r}; expected one of {FORMATS}")
    options = dict(generator_options or {})
    if generator == "pybullet" and intrinsics is not None:
        options["intrinsics"] = intrinsics
    source = make_source(generator, **options)  # checks the generator and its options before any work
    if degrade is None:
        degrade = fmt in ("ocid", "osd") or generator == "pybullet"
    if fmt == "tod" and split not in TOD_SPLIT_DIRS:
        raise UserInputError(f"tod split must be one of {tuple(TOD_SPLIT_DIRS)}, got {split!r}")
    if fmt == "coco" and not _PLAIN_NAME.fullmatch(str(split)):
        raise UserInputError(f"coco split {split!r} must be a plain name (letters, digits, '_', '-', '.', not "
                             "starting with '.'): it names files and folders inside the output root")
    if not 1 <= int(frames_per_sequence) <= MAX_FRAMES_PER_SEQUENCE:
        raise UserInputError(f"frames_per_sequence must be in 1-{MAX_FRAMES_PER_SEQUENCE} (an OCID sequence's frame "
                             f"names hold its minute and second), got {frames_per_sequence}")
    if int(seed) < 0:
        raise UserInputError(f"seed must be >= 0 (scene i is drawn from numpy.random.default_rng([seed, i])), got {seed}")
    _check_size(height if intrinsics is None or intrinsics.height is None else intrinsics.height,
                width if intrinsics is None or intrinsics.width is None else intrinsics.width)
    intr = intrinsics or tabletop_camera(height=height, width=width)
    # the rule check_dataset (the mapper) applies to what it reads, before anything is written
    for camera in source.nominal_cameras(intr):
        camera.check_image(camera.height or height, camera.width or width,
                           "intrinsics" if intrinsics is not None else "focal_scale")
    lo, hi = options.get("objects", (1, MAX_OBJECTS))
    cap = LAYOUT_MAX_OBJECTS.get(fmt)
    if cap is not None and "objects" in options and hi > cap:
        warnings.warn(f"{fmt} scenes hold at most {cap} objects, as the real {fmt.upper()} frames: objects {lo}-{hi} "
                      f"are drawn as {lo}-{max(lo, cap)} per scene", UserWarning, stacklevel=2)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserInputError(f"output {out!r} is a file; give a folder (the dataset root to write)")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:  # a file on the way, a read-only or missing mount
        raise UserFacingError(f"cannot create the output folder {out!r} ({e.strerror or e}); give a folder "
                              "that can be written") from None
    extra = {"split": split, "frames": frames_per_sequence, "pcd_data": pcd_data}
    if fmt == "osd":
        extra["names"] = _osd_names(num_scenes)
    tasks = [(fmt, out, i, seed, intr, degrade, extra, generator, options) for i in range(num_scenes)]
    if num_workers > 1 and num_scenes > 1:
        import multiprocessing as mp

        # spawn: no pybullet client or thread pool is inherited from the parent
        pool = mp.get_context("spawn").Pool(min(int(num_workers), num_scenes), initializer=_worker_init)
        results = pool.imap(_write_scene, tasks, chunksize=1)
    else:
        pool, results = None, map(_write_scene, tasks)
    if progress:
        from tqdm import tqdm

        results = tqdm(results, total=num_scenes, desc=f"synthetic {fmt} ({generator})")
    try:
        results = list(results)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        for source in _WORKER_SOURCE.values():
            getattr(source, "close", lambda: None)()
        _WORKER_SOURCE.clear()
    if fmt != "coco":
        return int(sum(results))
    images, anns = [], []
    for image, scene_anns in results:
        images.append(image)
        anns.extend({"id": len(anns) + 1, **a} for a in scene_anns)
    path = os.path.join(out, COCO_JSON.format(split=split))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_json(path, {"images": images, "annotations": anns,
                      "categories": [{"id": 1, "name": "object", "supercategory": "object"}]})
    return len(images)
