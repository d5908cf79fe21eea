"""Reading the files of a dataset with checks: every error names the file.

Depth: datasets store uint16 millimetres (read_depth_mm). A user's frame may also hold
floating-point depth (float32 TIFF, or EXR where OpenCV was built with it), which
read_depth_m takes as metres, as depth cameras' SDKs write it.

Label PNGs may be palette ("indexed") PNGs, as in the Tabletop Object Dataset; cv2 would
expand those to colours, so palette PNGs are read with Pillow, as their indices. A writer for
palette PNGs is here too, for the scene generator.

Every image reader checks the file before decoding it: a frame larger than
``max_image_pixels()`` (``MSM_MAX_IMAGE_PIXELS``, default 50 megapixels) is refused from its
header's size, and a PNG without its IEND chunk or a JPEG without its end-of-image marker
(a truncated file, which OpenCV would decode with grey rows) is refused as truncated.
"""
from __future__ import annotations

import io
import logging
import os
import struct
import warnings
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from msm_plugin.utils.errors import UserFacingError
from msm_plugin.utils.file_io import atomic_write

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_EXR_SIG = b"\x76\x2f\x31\x01"

_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
_TAIL_BYTES = 1024  # the end-of-file markers are looked for in the last KiB (writers may append a few bytes)

MAX_PIXELS_ENV = "MSM_MAX_IMAGE_PIXELS"
DEFAULT_MAX_IMAGE_PIXELS = 50_000_000  # 50 MP: above any depth camera's frame, far below a decoding bomb
DEFAULT_MAX_INSTANCES = 255  # object ids a label map may hold (the training mapper's default)

logger = logging.getLogger(__name__)


class DataFileError(UserFacingError, ValueError):
    """A dataset file that is missing, unreadable or of the wrong kind (message names the file)."""


class DepthUnitWarning(UserWarning):
    """Depth values that do not look like the unit the file is read in (mm or m)."""


def max_image_pixels() -> int:
    """The largest frame (height x width) the readers decode: ``MSM_MAX_IMAGE_PIXELS`` when
    set (a positive integer), else 50,000,000."""
    text = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_IMAGE_PIXELS
    try:
        value = int(float(text))
    except ValueError:
        value = 0
    if value < 1:
        raise UserFacingError(f"{MAX_PIXELS_ENV}={text!r} must be a positive number of pixels")
    return value


def image_file_size(path: str) -> Optional[Tuple[int, int]]:
    """(height, width) from an image file's header, without decoding its pixels (PNG's IHDR,
    else Pillow's lazy open); None when neither can tell."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if head.startswith(_PNG_SIG) and len(head) >= 24 and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return int(height), int(width)
    try:
        from PIL import Image

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow's DecompressionBombWarning: we check the size ourselves
            with Image.open(path) as im:
                width, height = im.size
        return int(height), int(width)
    except Exception as e:  # noqa: BLE001 - a format Pillow cannot open (EXR): OpenCV decides
        if type(e).__name__ == "DecompressionBombError":
            return 1 << 31, 1  # larger than any limit
        return None


def check_image_file(path: str, what: str = "image") -> None:
    """Refuse, naming ``path``, an image file that is missing, larger than ``max_image_pixels()``
    (from its header, before any decoding) or truncated (a PNG without its IEND chunk, a JPEG
    without its end-of-image marker, in the last KiB)."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataFileError(f"{what} file not found: {path!r}")
    size = image_file_size(path)
    limit = max_image_pixels()
    if size is not None and size[0] * size[1] > limit:
        raise DataFileError(
            f"{what} file {path!r} is {size[1]} x {size[0]} pixels, more than the limit of {limit:,} "
            f"({MAX_PIXELS_ENV}); resize it, or raise {MAX_PIXELS_ENV} if it really is a frame")
    with open(path, "rb") as fh:
        head = fh.read(8)
        fh.seek(0, os.SEEK_END)
        fh.seek(max(0, fh.tell() - _TAIL_BYTES))
        tail = fh.read()
    if head.startswith(_PNG_SIG):
        if _PNG_END not in tail:
            raise DataFileError(f"{what} file {path!r} is a truncated PNG (no IEND chunk at its end): "
                                "copy it again or re-export it")
    elif head.startswith(_JPEG_SOI):
        # Entropy-coded data never holds FF D9 (an FF byte there is followed by 00 or a restart
        # marker D0-D7), so the marker near the end means the scan ended; bytes after it are allowed.
        if _JPEG_EOI not in tail:
            raise DataFileError(f"{what} file {path!r} is a truncated JPEG (no end-of-image marker): "
                                "copy it again or re-export it")


def read_image_bgr(path: str) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8 BGR (checked by ``check_image_file`` first)."""
    check_image_file(path, "image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataFileError(f"cannot read image file {path!r} (missing or not an image)")
    return img


def read_depth_mm(path: str) -> np.ndarray:
    """Read a depth PNG that must be single-channel uint16 millimetres: (H, W) uint16."""
    check_image_file(path, "depth")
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
    ("mm" or "m"), have a median implausible for a tabletop camera (2 cm .. 5 m): metres or
    0.1 mm units in a uint16 millimetre image, millimetres in a floating-point metre image.
    (A frame's own check, data.frame_check.check_frame, judges its metres.)"""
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
        elif median > 5000:  # a table 0.5-1 m away in 0.1 mm units (some RGB-D drivers' 16-bit depth)
            warnings.warn(f"{where}: median depth {median:g} (5-10 m read as millimetres) looks like 0.1 mm units, "
                          "not millimetres; divide by 10", DepthUnitWarning, stacklevel=2)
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


def read_depth_image(path: str) -> Tuple[np.ndarray, str]:
    """A user's depth image as it is stored, with its unit: ((H, W) uint16, "mm") or ((H, W)
    float32/float64, "m"), without judging its values. Anything else (8-bit, colour, a file
    that is not an image, EXR this OpenCV cannot read) raises DataFileError naming the file."""
    path = str(path)
    check_image_file(path, "depth")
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
        return depth, "mm"
    if depth.dtype in (np.float32, np.float64):
        logger.info("%s: %s depth, read as metres", path, depth.dtype)
        return depth, "m"
    if depth.dtype == np.uint8:
        raise DataFileError(f"depth file {path!r} is 8-bit: 8-bit depth is usually disparity or a visualisation, "
                            "not depth; save uint16 millimetres (PNG) or float32 metres (TIFF)")
    raise DataFileError(f"depth file {path!r} is {depth.dtype}; depth must be uint16 millimetres or float32 metres")


def read_depth_m(path: str) -> np.ndarray:
    """Read a user's depth image as (H, W) float32 metres, 0 where depth is missing.

    uint16 images are millimetres (divided by 1000); float32/float64 images (TIFF, EXR) are
    metres, and NaN, inf or negative values are missing. Anything else (8-bit, colour) raises
    DataFileError naming the file (``read_depth_image``); implausible units warn
    (DepthUnitWarning, ``check_depth_units``).
    """
    depth, unit = read_depth_image(path)
    if (depth > 0).any():  # all-missing depth is the caller's to refuse
        check_depth_units(depth, str(path), unit=unit)
    return depth_to_metres(depth)


def read_palette_png(path: str) -> np.ndarray:
    """Decode a palette PNG to its (H, W) uint8 index array (not colours)."""
    from PIL import Image

    with open(path, "rb") as fh:
        if fh.read(8) != _PNG_SIG:
            raise DataFileError(f"{path!r} is not a PNG file")
    check_image_file(path, "PNG")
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


def check_label_ids(label: np.ndarray, where: str, *, max_instances: Optional[int] = DEFAULT_MAX_INSTANCES,
                    background_labels: Sequence[int] = ()) -> None:
    """Raise DataFileError naming ``where`` when the (H, W) ``label`` map holds more than
    ``max_instances`` object ids (ids other than 0 and ``background_labels``): label noise, or
    a colour / depth image given as labels. ``max_instances`` 0 or None: no limit. The rule
    the training mapper applies (``max_instances`` 255 there by default)."""
    if not max_instances:
        return
    ids = np.unique(label)
    n = int(((ids != 0) & ~np.isin(ids, list(background_labels))).sum())
    if n > max_instances:
        raise DataFileError(
            f"label file {where!r} has {n} object ids, more than max_instances={max_instances} (tabletop "
            "scenes have tens): label noise, or not a label map? Fix the labels, or raise the mapper's "
            "max_instances in the config (e.g. dataloader.train.mapper.max_instances)")


def read_label(path: str, *, max_instances: Optional[int] = DEFAULT_MAX_INSTANCES,
               background_labels: Sequence[int] = ()) -> np.ndarray:
    """Read a label PNG as (H, W) int64 ids: palette PNGs by index, gray 8/16-bit as values.

    A map with more than ``max_instances`` object ids (255 by default; 0 or None: no limit)
    raises DataFileError (``check_label_ids``, the rule training uses)."""
    path = str(path)
    check_image_file(path, "label")
    with open(path, "rb") as fh:
        head = fh.read(33)
    if head.startswith(_PNG_SIG) and len(head) >= 26 and head[12:16] == b"IHDR" and head[25] == 3:
        lab = read_palette_png(path).astype(np.int64)
        check_label_ids(lab, path, max_instances=max_instances, background_labels=background_labels)
        return lab
    lab = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if lab is None:
        raise DataFileError(f"cannot read label file {path!r} (missing or not an image)")
    if lab.ndim == 3:
        if lab.shape[2] >= 3 and np.array_equal(lab[..., 0], lab[..., 1]) and np.array_equal(lab[..., 0], lab[..., 2]):
            lab = lab[..., 0]
        else:
            raise DataFileError(f"label file {path!r} is a colour image {lab.shape}; expected integer ids")
    lab = lab.astype(np.int64)
    check_label_ids(lab, path, max_instances=max_instances, background_labels=background_labels)
    return lab
