"""COCO-format instance sets (UOAIS-Sim, our generator's "coco" layout).

Our extra fields per image: "depth_file_name" (uint16 mm PNG, relative to image_root) and
"camera" {"fx", "fy", "cx", "cy"}. UOAIS-style annotations with "visible_mask" use that
mask instead of "segmentation" (which is amodal there).

``file_name`` and ``depth_file_name`` must lie inside ``image_root``: an absolute path or one
that leaves it with ``..`` is refused, unless the set is loaded with
``allow_outside_root=True`` (or ``MSM_ALLOW_OUTSIDE_ROOT=1`` in the environment) for images
kept elsewhere. Image ids must be unique, and every annotation's ``image_id`` must name an
image.
"""
from __future__ import annotations

import json
import os
from typing import List, Optional

from ..catalog import register_dataset
from ..io import DataFileError

OUTSIDE_ROOT_ENV = "MSM_ALLOW_OUTSIDE_ROOT"


def _outside_root_allowed(allow: Optional[bool]) -> bool:
    if allow is not None:
        return bool(allow)
    return os.environ.get(OUTSIDE_ROOT_ENV, "") not in ("", "0")


def load_coco_json(json_file: str, image_root: str, *, allow_outside_root: Optional[bool] = None) -> List[dict]:
    """Dataset dicts with "annotations" (segmentation, bbox, category_id, iscrowd, id) per image.

    Args:
        allow_outside_root: accept image paths outside ``image_root`` (absolute, or leaving it
            with ``..``); None: ``MSM_ALLOW_OUTSIDE_ROOT`` decides (default: refuse).
    Raises DataFileError naming the file and the entry for a malformed JSON.
    """
    allow_outside = _outside_root_allowed(allow_outside_root)
    try:
        with open(json_file) as fh:
            data = json.load(fh)
    except (OSError, ValueError) as e:
        raise DataFileError(f"cannot read COCO json {json_file!r}: {e}") from None
    if not isinstance(data, dict):
        raise DataFileError(f"COCO json {json_file!r} is not a JSON object with 'images' and 'annotations'")
    for key in ("images", "annotations"):
        if not isinstance(data.get(key), list):
            raise DataFileError(f"COCO json {json_file!r} lacks the {key!r} list")

    def need(entry, kind: str, index: int, keys) -> None:
        if not isinstance(entry, dict):
            raise DataFileError(f"COCO json {json_file!r}: {kind}[{index}] is not an object")
        for key in keys:
            if key not in entry:
                raise DataFileError(f"COCO json {json_file!r}: {kind}[{index}] (id {entry.get('id')}) lacks {key!r}")

    def inside(rel, k: int, img: dict, key: str) -> str:
        if not isinstance(rel, str) or not rel:
            raise DataFileError(f"COCO json {json_file!r}: images[{k}] (id {img['id']}) {key} {rel!r} is not a path")
        path = os.path.join(image_root, rel)
        if not allow_outside:
            escapes = os.path.isabs(rel) or os.path.normpath(rel).split(os.sep)[0] == os.pardir
            if escapes:
                raise DataFileError(
                    f"COCO json {json_file!r}: images[{k}] (id {img['id']}) {key} {rel!r} lies outside the image "
                    f"root {image_root!r}; give paths relative to it, or, for images kept elsewhere, load with "
                    f"allow_outside_root=True ({OUTSIDE_ROOT_ENV}=1)")
        return path

    image_ids: dict = {}
    for k, img in enumerate(data["images"]):
        need(img, "images", k, ("id", "file_name", "height", "width"))
        try:
            hash(img["id"])
        except TypeError:
            raise DataFileError(f"COCO json {json_file!r}: images[{k}] id {img['id']!r} is not a number") from None
        if img["id"] in image_ids:
            raise DataFileError(f"COCO json {json_file!r}: images[{k}] has id {img['id']!r}, as images[{image_ids[img['id']]}] "
                                "does; image ids must be unique (each annotation names its image by id)")
        image_ids[img["id"]] = k
    per_image: dict = {}
    for k, ann in enumerate(data["annotations"]):
        need(ann, "annotations", k, ("image_id",))
        try:
            known = ann["image_id"] in image_ids
        except TypeError:
            known = False
        if not known:
            raise DataFileError(f"COCO json {json_file!r}: annotations[{k}] (id {ann.get('id')}) has image_id "
                                f"{ann['image_id']!r}, which no image has; fix the image_id or remove the annotation")
        per_image.setdefault(ann["image_id"], []).append(ann)
    dicts = []
    for k, img in enumerate(data["images"]):
        anns = []
        for a in per_image.get(img["id"], []):
            seg = a.get("visible_mask", a.get("segmentation"))
            if seg is None:
                raise DataFileError(f"COCO json {json_file!r}: annotation {a.get('id')} has no segmentation")
            anns.append({"segmentation": seg, "bbox": a.get("bbox"), "category_id": a.get("category_id", 1),
                         "iscrowd": a.get("iscrowd", 0), "id": a.get("id")})
        d = {"file_name": inside(img["file_name"], k, img, "file_name"), "height": img["height"],
             "width": img["width"], "image_id": img["id"], "annotations": anns, "background_labels": []}
        depth = img.get("depth_file_name")
        if depth:
            d["depth_file_name"] = inside(depth, k, img, "depth_file_name")
        if img.get("camera"):
            try:
                d["camera"] = {key: float(img["camera"][key]) for key in ("fx", "fy", "cx", "cy")}
            except (KeyError, TypeError, ValueError):
                raise DataFileError(f"COCO json {json_file!r}: images[{k}] (id {img['id']}) camera {img['camera']} "
                                    "needs numbers fx, fy, cx, cy") from None
        dicts.append(d)
    return dicts


def register_coco_instances(name: str, metadata: dict, json_file: str, image_root: str, *,
                            allow_outside_root: Optional[bool] = None, overwrite: bool = False) -> None:
    """Register a COCO-format instance JSON lazily under ``name`` (``allow_outside_root``: see
    ``load_coco_json``)."""
    meta = {"json_file": json_file, "image_root": image_root, "evaluator_type": "uois", **(metadata or {})}
    register_dataset(name, lambda: load_coco_json(json_file, image_root, allow_outside_root=allow_outside_root),
                     meta, overwrite=overwrite)
