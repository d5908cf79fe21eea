"""Pinhole intrinsics of a user's camera: reading a camera JSON and checking the values.

A camera JSON holds fx, fy and the principal point as x_offset / y_offset (the authors'
camera_params.json) or cx / cy, in pixels; img_width / img_height (optional) give the image
size the intrinsics are for.
"""
from __future__ import annotations

import json
import math
import warnings
from typing import Mapping, Optional

from .io import DataFileError

_KEYS = {"fx": ("fx",), "fy": ("fy",), "cx": ("x_offset", "cx"), "cy": ("y_offset", "cy")}
_SIZE_KEYS = {"width": ("img_width", "width"), "height": ("img_height", "height")}


def read_camera_json(path: str) -> dict:
    """{"fx", "fy", "cx", "cy"} floats, plus "width" and "height" ints when the file gives the
    image size. Raises FileNotFoundError or DataFileError naming the file and the key."""
    path = str(path)
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"camera file not found: {path!r}") from None
    except (OSError, ValueError) as e:
        raise DataFileError(f"cannot parse camera file {path!r}: {e}") from None
    if not isinstance(data, dict):
        raise DataFileError(f"camera file {path!r} must hold a JSON object with fx, fy, x_offset, y_offset")
    camera = {}
    for key, names in {**_KEYS, **_SIZE_KEYS}.items():
        name = next((n for n in names if n in data), None)
        if name is None:
            if key in _SIZE_KEYS:
                continue
            raise DataFileError(f"camera file {path!r} has no {' or '.join(names)!r} (keys: {sorted(data)})")
        value = data[name]
        try:
            if isinstance(value, bool):
                raise ValueError
            camera[key] = float(value) if key in _KEYS else int(value)
        except (TypeError, ValueError):
            kind = "a number" if key in _KEYS else "an integer"
            raise DataFileError(f"camera file {path!r}: {name!r} is {value!r}, not {kind}") from None
    check_intrinsics(camera, path)
    return camera


def check_intrinsics(camera: Mapping[str, float], where: str, *, height: Optional[int] = None,
                     width: Optional[int] = None) -> None:
    """Raise DataFileError (naming ``where`` and the key) unless fx, fy are finite and > 0 and
    cx, cy finite; with the image size, also unless the camera's own "width"/"height" (if any)
    match it and the principal point lies within one image size of the image (a principal
    point outside the image itself warns)."""
    for key in ("fx", "fy", "cx", "cy"):
        if key not in camera:
            raise DataFileError(f"{where}: camera intrinsics lack {key!r}")
        try:
            v = float(camera[key])
        except (TypeError, ValueError):
            raise DataFileError(f"{where}: camera {key} is {camera[key]!r}, not a number") from None
        if not math.isfinite(v) or (key in ("fx", "fy") and v <= 0):
            what = "a focal length in pixels, > 0" if key in ("fx", "fy") else "a finite principal point in pixels"
            raise DataFileError(f"{where}: camera {key} = {camera[key]!r} must be {what}")
    if height is None or width is None:
        return
    cam_w, cam_h = camera.get("width"), camera.get("height")
    if cam_w is not None and cam_h is not None and (int(cam_w), int(cam_h)) != (int(width), int(height)):
        raise DataFileError(f"{where}: the frame is {width}x{height} but the camera intrinsics are for {cam_w}x{cam_h} "
                            "images (img_width/img_height); give intrinsics for this resolution")
    cx, cy = float(camera["cx"]), float(camera["cy"])
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        raise DataFileError(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies far outside the "
                            f"{width}x{height} frame; the intrinsics are for another camera or resolution")
    if not (0 <= cx <= width and 0 <= cy <= height):
        warnings.warn(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {width}x{height} frame; "
                      "fine for a crop, otherwise check the intrinsics", UserWarning, stacklevel=2)
