"""The Tabletop Object Dataset layout: <root>/{training_set,test_set}/<scene>/rgb_%05d.jpeg ..."""
from __future__ import annotations

import json
import os
from typing import List, Optional, Sequence

from ..catalog import register_dataset
from ..io import DataFileError

SPLIT_DIRS = {"train": "training_set", "test": "test_set"}
TOD_CAMERA = {"fx": 579.411, "fy": 579.411, "cx": 320.0, "cy": 240.0}
OBJECT_VIEWS = (2, 3, 4, 5, 6)


def _intrinsics(intr, desc_path: str):
    """(camera dict, height, width) of a scene_description.txt's "camera_intrinsics"."""
    if not isinstance(intr, dict):
        raise DataFileError(f"{desc_path!r}: camera_intrinsics must be an object with fx, fy, cx, cy, height, width")
    values = {}
    for key in ("fx", "fy", "cx", "cy", "height", "width"):
        if key not in intr:
            raise DataFileError(f"{desc_path!r}: camera_intrinsics lacks {key!r} (needs fx, fy, cx, cy, height, width)")
        v = intr[key]
        try:
            if isinstance(v, bool):
                raise TypeError
            values[key] = float(v)
        except (TypeError, ValueError):
            raise DataFileError(f"{desc_path!r}: camera_intrinsics {key!r} is {v!r}, not a number") from None
        if key in ("height", "width") and (values[key] != int(values[key]) or values[key] < 1):
            raise DataFileError(f"{desc_path!r}: camera_intrinsics {key!r} is {v!r}, not a positive integer")
    camera = {k: values[k] for k in ("fx", "fy", "cx", "cy")}
    return camera, int(values["height"]), int(values["width"])


def load_tabletop(root: str, *, split: Optional[str] = "train", views: Sequence[int] = OBJECT_VIEWS) -> List[dict]:
    """Dataset dicts of a TOD folder. ``split`` None: ``root`` itself holds the scene folders.

    The camera comes from scene_description.txt's "camera_intrinsics" (written by our
    generator) when present, else the TOD camera (640 x 480, fx = fy = 579.411).
    """
    base = root if split is None else os.path.join(root, SPLIT_DIRS.get(split, split))
    if not os.path.isdir(base):
        raise FileNotFoundError(f"Tabletop dataset folder not found: {base!r} (root={root!r}, split={split!r})")
    for v in views:
        if not 0 <= int(v) <= 6:
            raise ValueError(f"Tabletop views must be in 0..6, got {v}")
    dicts = []
    for scene in sorted(os.listdir(base)):
        sdir = os.path.join(base, scene)
        if not os.path.isdir(sdir):
            continue
        camera, height, width = dict(TOD_CAMERA), 480, 640
        desc_path = os.path.join(sdir, "scene_description.txt")
        if os.path.isfile(desc_path):
            try:
                with open(desc_path) as fh:
                    desc = json.load(fh)
            except (OSError, ValueError) as e:
                raise DataFileError(f"cannot parse {desc_path!r}: {e}") from None
            intr = desc.get("camera_intrinsics") if isinstance(desc, dict) else None
            if intr:
                camera, height, width = _intrinsics(intr, desc_path)
        for v in views:
            dicts.append({
                "file_name": os.path.join(sdir, f"rgb_{v:05d}.jpeg"),
                "depth_file_name": os.path.join(sdir, f"depth_{v:05d}.png"),
                "label_file_name": os.path.join(sdir, f"segmentation_{v:05d}.png"),
                "height": height, "width": width, "image_id": len(dicts), "camera": camera,
                "background_labels": [1],
            })
    return dicts


def register_tabletop(name: str, root: str, split: Optional[str] = "train", views: Sequence[int] = OBJECT_VIEWS, *,
                      overwrite: bool = False) -> None:
    """Register a TOD folder lazily under ``name`` (no file is read until DatasetCatalog.get)."""
    views = tuple(int(v) for v in views)
    register_dataset(name, lambda: load_tabletop(root, split=split, views=views),
                     {"root": root, "split": split, "evaluator_type": "uois", "background_labels": [1]},
                     overwrite=overwrite)
