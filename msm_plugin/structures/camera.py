"""The pinhole camera every part of the package shares: intrinsics in pixels, their checks,
back-projection of depth to XYZ, scaling for a resize, and the camera JSON of the authors'
frames (fx, fy, x_offset, y_offset).

A camera sees x = (u - cx) z / fx, y = (v - cy) z / fy for the integer pixel (u, v) (x right,
y down, z forward, metres). Dataset dicts carry a camera as the dict of ``as_dict()``.
"""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, replace
from typing import Mapping, Optional, Union

import numpy as np

from msm_plugin.utils.errors import UserInputError

__all__ = ["Camera", "CameraError", "FOV_RANGE_DEG"]

# The plausible field of view of a pinhole camera, per axis: 2 atan(W / 2 fx) across the
# image's width and 2 atan(H / 2 fy) across its height. Depth cameras see 40-100 degrees;
# intrinsics in millimetres (fx 1.93) or normalised by the image size (fx 0.9) give ~180.
FOV_RANGE_DEG = (1.0, 150.0)

# The keys a camera JSON or dict may use: the authors' camera_params.json has x_offset / y_offset
_KEYS = {"fx": ("fx",), "fy": ("fy",), "cx": ("x_offset", "cx"), "cy": ("y_offset", "cy")}
_SIZE_KEYS = {"width": ("img_width", "width"), "height": ("img_height", "height")}


class CameraError(UserInputError):
    """Camera intrinsics that cannot be used; the message names where they came from."""


def _check_values(values: Mapping[str, object], where: str) -> None:
    for key in ("fx", "fy", "cx", "cy"):
        if key not in values:
            raise CameraError(f"{where}: camera intrinsics lack {key!r}")
        try:
            if isinstance(values[key], bool):
                raise ValueError
            v = float(values[key])
        except (TypeError, ValueError):
            raise CameraError(f"{where}: camera {key} is {values[key]!r}, not a number") from None
        if not math.isfinite(v) or (key in ("fx", "fy") and v <= 0):
            what = "a focal length in pixels, > 0" if key in ("fx", "fy") else "a finite principal point in pixels"
            raise CameraError(f"{where}: camera {key} = {values[key]!r} must be {what}")
    for key in ("height", "width"):
        v = values.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise CameraError(f"{where}: camera {key} = {v!r} must be a positive integer (pixels)")


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels; ``height`` x ``width``: the image size they are for, when
    known. Checked on construction (CameraError); hashable.

    The values keep the scalar type they are given (a numpy float64 stays one), so arithmetic
    with them promotes as it did where they were computed.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    height: Optional[int] = None
    width: Optional[int] = None

    def __post_init__(self):
        _check_values({"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "height": self.height,
                       "width": self.width}, "Camera")

    # ------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, values: Union["Camera", Mapping[str, object]], where: str = "camera") -> "Camera":
        """A camera from a dict with fx, fy and cx / cy (or x_offset / y_offset), and optionally
        width / height (or img_width / img_height); errors name ``where``. Both names of one
        value (x_offset and cx) are refused unless they agree."""
        if isinstance(values, Camera):
            return values
        if not isinstance(values, Mapping):
            raise CameraError(f"{where}: camera intrinsics must be a mapping with fx, fy, cx, cy, got "
                              f"{type(values).__name__}")
        out = {}
        for key, names in {**_KEYS, **_SIZE_KEYS}.items():
            name = next((n for n in names if n in values), None)
            if name is None:
                if key in _SIZE_KEYS:
                    continue
                raise CameraError(f"{where}: camera intrinsics lack {' or '.join(map(repr, names))} "
                                  f"(keys: {sorted(values)})")
            for name in [n for n in names if n in values]:  # x_offset and cx: both must agree
                value = values[name]
                try:
                    if isinstance(value, bool):
                        raise ValueError
                    number = float(value) if key in _KEYS else int(value)
                except (TypeError, ValueError):
                    kind = "a number" if key in _KEYS else "an integer"
                    raise CameraError(f"{where}: {name!r} is {value!r}, not {kind}") from None
                if key in out and not (number == out[key] or (number != number and out[key] != out[key])):
                    first = next(n for n in names if n in values)
                    raise CameraError(f"{where}: {first!r} = {values[first]!r} and {name!r} = {value!r} both give the "
                                      f"camera's {key} and differ; keep one of them")
                out[key] = number
        _check_values(out, where)
        return cls(**out)

    @classmethod
    def from_json(cls, path: str) -> "Camera":
        """A camera JSON (the authors' camera_params.json: fx, fy, x_offset, y_offset, optional
        img_width, img_height; or cx / cy, width / height). Raises FileNotFoundError or
        CameraError naming the file and the key."""
        path = str(path)
        try:
            with open(path) as fh:
                data = json.load(fh)
        except FileNotFoundError:
            raise FileNotFoundError(f"camera file not found: {path!r}") from None
        except (OSError, ValueError) as e:
            raise CameraError(f"cannot parse camera file {path!r}: {e}") from None
        if not isinstance(data, dict):
            raise CameraError(f"camera file {path!r} must hold a JSON object with fx, fy, x_offset, y_offset")
        return cls.from_dict(data, f"camera file {path!r}")

    def as_dict(self, *, with_size: bool = False) -> dict:
        """{"fx", "fy", "cx", "cy"} (the dataset dict's "camera"); ``with_size``: also
        "height", "width"."""
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if with_size:
            out.update(height=self.height, width=self.width)
        return out

    # ------------------------------------------------------------ checks
    def check_image(self, height: int, width: int, where: str) -> None:
        """Raise CameraError naming ``where`` unless this camera suits a ``height`` x ``width``
        image: its own size (if known) equal; the field of view across each axis
        (2 atan(W / 2 fx), 2 atan(H / 2 fy)) within ``FOV_RANGE_DEG`` (1-150 degrees: focal
        lengths in pixels, not millimetres or normalised); the principal point within one
        image size of the image (a principal point outside the image itself only warns: fine
        for a crop)."""
        if self.width is not None and self.height is not None and (self.width, self.height) != (width, height):
            raise CameraError(f"{where}: the frame is {width}x{height} but the camera intrinsics are for "
                              f"{self.width}x{self.height} images (img_width/img_height); give intrinsics for this "
                              "resolution")
        for axis, f, size in (("horizontal", "fx", width), ("vertical", "fy", height)):
            focal = float(getattr(self, f))
            fov = math.degrees(2.0 * math.atan(size / (2.0 * focal)))
            lo, hi = FOV_RANGE_DEG
            if not lo <= fov <= hi:
                raise CameraError(
                    f"{where}: camera {f} = {focal:g} gives a {fov:.1f} degree {axis} field of view for the "
                    f"{width}x{height} frame, outside the plausible {lo:g}-{hi:g}; {f} must be in pixels "
                    f"({size / (2 * math.tan(math.radians(hi / 2))):.0f}-{size / (2 * math.tan(math.radians(lo / 2))):.0f} "
                    f"here: a real sensor has {f} of hundreds of pixels for a 640-wide image), not millimetres "
                    "or normalised by the image size")
        cx, cy = float(self.cx), float(self.cy)
        if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
            raise CameraError(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies far outside the "
                              f"{width}x{height} frame; the intrinsics are for another camera or resolution")
        if not (0 <= cx <= width and 0 <= cy <= height):
            warnings.warn(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {width}x{height} "
                          "frame; fine for a crop, otherwise check the intrinsics", UserWarning, stacklevel=2)

    # ------------------------------------------------------------ geometry
    def resized(self, height: int, width: int) -> "Camera":
        """The same camera for the image resized to ``height`` x ``width`` (needs the size)."""
        if self.height is None or self.width is None:
            raise CameraError("Camera.resized: the camera's own image size is unknown")
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(height), int(width))

    def zoomed(self, focal_scale: float) -> "Camera":
        """Focal lengths times ``focal_scale``, principal point kept: 2 sees the central half."""
        return replace(self, fx=self.fx * focal_scale, fy=self.fy * focal_scale)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth in metres -> (H, W, 3) float32 camera-frame XYZ; 0 where depth is 0."""
        h, w = depth.shape
        z = depth.astype(np.float32)
        u = np.arange(w, dtype=np.float32)[None, :]
        v = np.arange(h, dtype=np.float32)[:, None]
        # Python floats join float32 arithmetic as float32; a numpy float64 value computes in
        # float64 (then cast): each caller gets the precision it always had
        x = (u - self.cx) * z / self.fx
        y = (v - self.cy) * z / self.fy
        return np.stack([x, y, z], axis=-1).astype(np.float32, copy=False)
