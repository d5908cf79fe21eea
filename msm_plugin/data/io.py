"""Reading the files of a dataset with checks: every error names the file.

Depth: datasets store uint16 millimetres (read_depth_mm). A user's frame may also hold
floating-point depth (float32 TIFF, or EXR where OpenCV was built with it), which
read_depth_m takes as metres, as depth cameras' SDKs write it.

Label PNGs may be palette ("indexed") PNGs, as in the Tabletop Object Dataset; cv2 would
expand those to colours, so palette PNGs are read with Pillow, as their indices. A writer for
palette PNGs is here too, for the scene generator.
"""
from __future__ import annotations

import io
import logging
import os
import warnings
from typing import Optional

import cv2
import numpy as np

from msm_plugin.utils.errors import UserFacingError
from msm_plugin.utils.file_io import atomic_write

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_EXR_SIG = b"\x76\x2f\x31\x01"

logger = logging.getLogger(__name__)


class DataFileError(UserFacingError, ValueError):
    """A dataset file that is missing, unreadable or of the wrong kind (message names the file)."""


class DepthUnitWarning(UserWarning):
    """Depth values that do not look like the unit the file is read in (mm or m)."""


def read_image_bgr(path: str) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8 BGR."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataFileError(f"cannot read image file {path!r} (missing or not an image)")
    return img


def read_depth_mm(path: str) -> np.ndarray:
    """Read a depth PNG that must be single-channel uint16 millimetres: (H, W) uint16."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise DataFileError(f"cannot read depth file {path!r} (missing or not an image)")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise DataFileError(
            f"depth file {path!r} must be single-channel uint16 millimetres, got {depth.dtype} {depth.shape}"
        )
    return depth


def check_depth_units(depth: np.ndarray, where: str, *, unit: str = "mm") -> None:
    """Warn (DepthUnitWarning) when the valid (> 0) values of ``depth``, read as ``unit``
    ("mm" or "m"), have a median implausible for a tabletop camera (2 cm .. 10-20 m)."""
    if unit not in ("mm", "m"):
        raise ValueError(f"check_depth_units: unit must be 'mm' or 'm', got {unit!r}")
    depth = np.asarray(depth)
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        warnings.warn(f"{where}: depth has no valid pixel (all zero)", DepthUnitWarning, stacklevel=2)
        return
    median = float(np.median(valid))
    if unit == "mm":
        if median < 20:
            warnings.warn(f"{where}: median depth {median:g} looks like metres (or cm), not millimetres; "
                          "convert to uint16 millimetres", DepthUnitWarning, stacklevel=2)
        elif median > 10000:
            warnings.warn(f"{where}: median depth {median:g} (> 10 m) looks like disparity or sub-millimetre "
                          "units, not millimetres", DepthUnitWarning, stacklevel=2)
    elif median > 20:
        warnings.warn(f"{where}: median depth {median:g} looks like millimetres, not metres (floating-point "
                      "depth and .pcd points are read as metres); divide by 1000", DepthUnitWarning, stacklevel=2)
    elif median < 0.02:
        warnings.warn(f"{where}: median depth {median:g} m (< 2 cm) does not look like metres; floating-point "
                      "depth and .pcd points must be in metres", DepthUnitWarning, stacklevel=2)


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres or float32/float64 metres -> (H, W) float32 metres, 0 where
    depth is missing (0, and for floats NaN, inf or negative)."""
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) / 1000.0
    if depth.dtype not in (np.float32, np.float64):
        raise ValueError(f"depth_to_metres: expected uint16 millimetres or float metres, got {depth.dtype}")
    depth_m = depth.astype(np.float32)
    depth_m[~np.isfinite(depth_m) | (depth_m < 0)] = 0.0
    return depth_m


def read_depth_m(path: str) -> np.ndarray:
    """Read a user's depth image as (H, W) float32 metres, 0 where depth is missing.

    uint16 images are millimetres (divided by 1000); float32/float64 images (TIFF, EXR) are
    metres, and NaN, inf or negative values are missing. Anything else (8-bit, colour) raises
    DataFileError naming the file; implausible units warn (DepthUnitWarning).
    """
    path = str(path)
    if not os.path.isfile(path):
        raise DataFileError(f"depth file not found: {path!r}")
    with open(path, "rb") as fh:
        is_exr = fh.read(4) == _EXR_SIG
    try:
        depth = cv2.imread(path, cv2.IMREAD_UNCHANGED)  # keeps uint16 and float32
    except cv2.error:  # OpenCV built with OpenEXR but OPENCV_IO_ENABLE_OPENEXR unset raises
        depth = None
    if depth is None and (is_exr or path.lower().endswith(".exr")):
        raise DataFileError(
            f"cannot read EXR depth file {path!r}: this OpenCV reads EXR only when built with OpenEXR and run "
            "with OPENCV_IO_ENABLE_OPENEXR=1; save the depth as float32 TIFF (metres) or uint16 PNG (millimetres)")
    if depth is None:
        raise DataFileError(f"cannot read depth file {path!r} (not an image)")
    if depth.ndim != 2:
        raise DataFileError(f"depth file {path!r} has {depth.shape[2]} channels; depth must be single-channel "
                            "uint16 millimetres or float32 metres")
    if depth.dtype == np.uint16:
        depth_m, unit = depth_to_metres(depth), "mm"
    elif depth.dtype in (np.float32, np.float64):
        depth_m, unit = depth_to_metres(depth), "m"
        logger.info("%s: %s depth, read as metres", path, depth.dtype)
    elif depth.dtype == np.uint8:
        raise DataFileError(f"depth file {path!r} is 8-bit: 8-bit depth is usually disparity or a visualisation, "
                            "not depth; save uint16 millimetres (PNG) or float32 metres (TIFF)")
    else:
        raise DataFileError(f"depth file {path!r} is {depth.dtype}; depth must be uint16 millimetres or float32 "
                            "metres")
    if (depth > 0).any():  # all-missing depth is the caller's to refuse
        check_depth_units(depth, path, unit=unit)
    return depth_m


def read_palette_png(path: str) -> np.ndarray:
    """Decode a palette PNG to its (H, W) uint8 index array (not colours)."""
    from PIL import Image

    with open(path, "rb") as fh:
        if fh.read(8) != _PNG_SIG:
            raise DataFileError(f"{path!r} is not a PNG file")
    try:
        with Image.open(path) as im:
            if im.mode != "P":
                raise DataFileError(f"PNG {path!r}: expected a palette PNG, got mode {im.mode}")
            return np.array(im, dtype=np.uint8)
    except (OSError, SyntaxError, ValueError) as e:  # truncated or corrupt image data
        if isinstance(e, DataFileError):
            raise
        raise DataFileError(f"PNG {path!r} has corrupt image data ({e})") from None


def write_palette_png(path: str, index: np.ndarray, palette: Optional[np.ndarray] = None) -> None:
    """Write (H, W) integer ids in 0..255 as an 8-bit palette PNG (palette: (256, 3) uint8 RGB),
    atomically."""
    from PIL import Image

    index = np.asarray(index)
    if index.ndim != 2 or index.min(initial=0) < 0 or index.max(initial=0) > 255:
        raise ValueError(f"write_palette_png: need (H, W) ids in 0..255, got {index.shape}")
    if palette is None:
        rng = np.random.default_rng(0)
        palette = rng.integers(0, 256, size=(256, 3), dtype=np.uint8)
        palette[0] = 0
    im = Image.fromarray(index.astype(np.uint8), mode="P")
    im.putpalette(np.asarray(palette, dtype=np.uint8).tobytes())
    buf = io.BytesIO()
    im.save(buf, format="PNG", compress_level=6)
    atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def read_label(path: str) -> np.ndarray:
    """Read a label PNG as (H, W) int64 ids: palette PNGs by index, gray 8/16-bit as values."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataFileError(f"label file not found: {path!r}")
    with open(path, "rb") as fh:
        head = fh.read(33)
    if head.startswith(_PNG_SIG) and len(head) >= 26 and head[12:16] == b"IHDR" and head[25] == 3:
        return read_palette_png(path).astype(np.int64)
    lab = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if lab is None:
        raise DataFileError(f"cannot read label file {path!r} (missing or not an image)")
    if lab.ndim == 3:
        if lab.shape[2] >= 3 and np.array_equal(lab[..., 0], lab[..., 1]) and np.array_equal(lab[..., 0], lab[..., 2]):
            lab = lab[..., 0]
        else:
            raise DataFileError(f"label file {path!r} is a colour image {lab.shape}; expected integer ids")
    return lab.astype(np.int64)
