"""COCO-format instance sets (UOAIS-Sim, our generator's "coco" layout).

Our extra fields per image: "depth_file_name" (uint16 mm PNG, relative to image_root) and
"camera" {"fx", "fy", "cx", "cy"}. UOAIS-style annotations with "visible_mask" use that
mask instead of "segmentation" (which is amodal there).
"""
from __future__ import annotations

import json
import os
from typing import List

from ..catalog import register_dataset


def load_coco_json(json_file: str, image_root: str) -> List[dict]:
    """Dataset dicts with "annotations" (segmentation, bbox, category_id, iscrowd) per image."""
    try:
        with open(json_file) as fh:
            data = json.load(fh)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read COCO json {json_file!r}: {e}") from None
    for key in ("images", "annotations"):
        if key not in data:
            raise ValueError(f"COCO json {json_file!r} lacks the {key!r} field")

    def need(entry, kind: str, index: int, keys) -> None:
        if not isinstance(entry, dict):
            raise ValueError(f"COCO json {json_file!r}: {kind}[{index}] is not an object")
        for key in keys:
            if key not in entry:
                raise ValueError(f"COCO json {json_file!r}: {kind}[{index}] (id {entry.get('id')}) lacks {key!r}")

    per_image: dict = {}
    for k, ann in enumerate(data["annotations"]):
        need(ann, "annotations", k, ("image_id",))
        per_image.setdefault(ann["image_id"], []).append(ann)
    dicts = []
    for k, img in enumerate(data["images"]):
        need(img, "images", k, ("id", "file_name", "height", "width"))
        anns = []
        for a in per_image.get(img["id"], []):
            seg = a.get("visible_mask", a.get("segmentation"))
            if seg is None:
                raise ValueError(f"{json_file!r}: annotation {a.get('id')} has no segmentation")
            anns.append({"segmentation": seg, "bbox": a.get("bbox"), "category_id": a.get("category_id", 1),
                         "iscrowd": a.get("iscrowd", 0)})
        d = {"file_name": os.path.join(image_root, img["file_name"]), "height": img["height"],
             "width": img["width"], "image_id": img["id"], "annotations": anns, "background_labels": []}
        depth = img.get("depth_file_name")
        if depth:
            d["depth_file_name"] = os.path.join(image_root, depth)
        if img.get("camera"):
            try:
                d["camera"] = {key: float(img["camera"][key]) for key in ("fx", "fy", "cx", "cy")}
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"COCO json {json_file!r}: images[{k}] (id {img['id']}) camera {img['camera']} needs "
                                 "numbers fx, fy, cx, cy") from None
        dicts.append(d)
    return dicts


def register_coco_instances(name: str, metadata: dict, json_file: str, image_root: str, *,
                            overwrite: bool = False) -> None:
    """Register a COCO-format instance JSON lazily under ``name``."""
    meta = {"json_file": json_file, "image_root": image_root, "evaluator_type": "uois", **(metadata or {})}
    register_dataset(name, lambda: load_coco_json(json_file, image_root), meta, overwrite=overwrite)
