"""One check of an RGB-D frame for every front end (msm-segment, the ROS 2 node, Predictor):
dtype and shape, finite values, depth units, the valid-depth share and the size limit.

NaN in ``xyz`` means "no depth at this pixel" (some cameras and .pcd writers store missing
points as NaN), as 0 does; inf, and values no depth sensor measures (beyond
``MAX_COORDINATE_M``, e.g. a 1e30 float sentinel), are errors. A pixel has valid depth when
its three coordinates are finite and its z is > 0.
"""
from __future__ import annotations

import re
from typing import List

import numpy as np

from ..utils.errors import UserInputError
from .io import DataFileError, MAX_PIXELS_ENV, max_image_pixels

__all__ = ["FAR_DEPTH_M", "FrameError", "FrameWarning", "MAX_COORDINATE_M", "MAX_DEPTH_M", "MIN_VALID_DEPTH_FRACTION", "NEAR_DEPTH_M",
           "check_frame", "new_warnings", "valid_depth_mask"]

# the median depth of a tabletop frame lies within 0.2-2 m; a median over MAX_DEPTH_M is no
# distance in metres (millimetres or finer units read as metres), one over FAR_DEPTH_M is
# suspicious (0.1 mm units read as millimetres give 5-20 m for a table 0.5-2 m away)
MAX_DEPTH_M = 20.0
FAR_DEPTH_M = 5.0
# a median under this is nearer than a depth camera measures (metres written as uint16
# millimetres give a few millimetres)
NEAR_DEPTH_M = 0.02
# no coordinate is this large, not even millimetres or 0.1 mm of a room read as metres: a float
# sentinel (1e30, FLT_MAX) or garbage, never a point
MAX_COORDINATE_M = 1e6
# A frame whose depth is valid at fewer than this fraction of its pixels is refused like one
# without any (a real RGB-D frame has 80-98 %; a handful of valid points is a broken or
# misregistered depth image, and an RGB-D model would see next to nothing); also
# msm_plugin.data.frame.MIN_VALID_DEPTH_FRACTION
MIN_VALID_DEPTH_FRACTION = 0.01
# the median is taken over at most this many valid points (a stride of them): exact enough
# for a unit check, and fast on a 50-megapixel frame
_MEDIAN_SAMPLE = 1_000_000


class FrameWarning(UserWarning):
    """A frame that is segmented but may come out wrong (check_frame's warnings, as a front end
    shows them: Predictor.predict once per cause)."""


class FrameError(UserInputError, DataFileError):
    """A frame (arrays, or the files they were read from) that cannot be segmented; the
    message starts with where the frame came from. A UserInputError, and a DataFileError for
    the file readers' callers."""


def valid_depth_mask(xyz: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of (H, W, 3) ``xyz`` whose coordinates are finite and z > 0."""
    return np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)


def _shape(a: np.ndarray) -> str:
    return " x ".join(str(s) for s in a.shape) + f" {a.dtype}"


def check_frame(bgr, xyz, *, where: str, allow_missing_depth: bool = False) -> List[str]:
    """Check one frame before it is segmented; returns warnings for the caller to show once.

    Args:
        bgr: (H, W, 3) uint8 colour image.
        xyz: (H, W, 3) floating-point metres (0 or NaN = no depth), or None (a model
            without depth input: no depth check).
        where: how the frame is named in messages (a file, a topic, "Predictor.predict");
            every message starts with it.
        allow_missing_depth: accept a frame without valid depth, or with valid depth at
            fewer than ``MIN_VALID_DEPTH_FRACTION`` of its pixels (a warning then says so).

    Raises FrameError (a UserInputError) with a one-line message for: a wrong dtype or shape
    (also an empty frame and an xyz of another size), a frame over ``max_image_pixels()``,
    inf or values beyond ``MAX_COORDINATE_M``, a median depth over ``MAX_DEPTH_M`` (not
    metres), and, unless ``allow_missing_depth``, no or too little valid depth.

    Returns warnings (one line each, starting with ``where``): a median depth within
    ``FAR_DEPTH_M``-``MAX_DEPTH_M`` (0.1 mm units?) or under ``NEAR_DEPTH_M`` (metres in
    uint16?), and, when allowed, missing depth.
    """
    bgr = np.asarray(bgr)
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise FrameError(f"{where}: the colour image must be (H, W, 3) uint8 BGR, got {_shape(bgr)}")
    h, w = bgr.shape[:2]
    if h == 0 or w == 0:
        raise FrameError(f"{where}: the frame is empty ({w} x {h} pixels)")
    limit = max_image_pixels()
    if h * w > limit:
        raise FrameError(f"{where}: the frame is {w} x {h} = {h * w:,} pixels, over the limit of {limit:,} "
                         f"({MAX_PIXELS_ENV}); resize it, or raise {MAX_PIXELS_ENV} if the memory allows")
    if xyz is None:
        return []
    xyz = np.asarray(xyz)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or not np.issubdtype(xyz.dtype, np.floating):
        raise FrameError(f"{where}: xyz must be (H, W, 3) floating-point metres (0 or NaN = no depth), got "
                         f"{_shape(xyz)}")
    if xyz.shape[:2] != (h, w):
        raise FrameError(f"{where}: xyz is {xyz.shape[1]} x {xyz.shape[0]} but the colour image {w} x {h}: "
                         "they must be registered pixel for pixel")
    finite = np.isfinite(xyz)
    if np.isinf(xyz).any():
        raise FrameError(f"{where}: xyz holds inf at {int(np.isinf(xyz).any(axis=2).sum())} pixel(s): write 0 or "
                         "NaN where depth is missing")
    huge = finite & (np.abs(xyz) > MAX_COORDINATE_M)
    if huge.any():
        raise FrameError(f"{where}: xyz holds {float(xyz[huge][0]):g} at {int(huge.any(axis=2).sum())} pixel(s), "
                         f"beyond {MAX_COORDINATE_M:g} m: a sentinel, not a depth; write 0 or NaN where depth is "
                         "missing")
    warnings: List[str] = []
    valid = valid_depth_mask(xyz)
    n_valid, n = int(valid.sum()), h * w
    hint = ("fix the depth, or allow it (msm-segment --allow-missing-depth; allow_missing_depth=True in "
            "Python)")
    if n_valid == 0:
        if not allow_missing_depth:
            raise FrameError(f"{where} has no valid depth (every pixel 0 or NaN): an RGB-D model has nothing to go "
                             f"on; {hint} to segment from colour alone")
        return [f"{where} has no valid depth; its result is from colour alone"]
    if n_valid < MIN_VALID_DEPTH_FRACTION * n:
        share = f"{100 * n_valid / n:.2g} %"
        if not allow_missing_depth:
            raise FrameError(f"{where} has valid depth at only {n_valid} of {n} pixels ({share}, under "
                             f"{100 * MIN_VALID_DEPTH_FRACTION:g} %): an RGB-D model would see next to nothing; "
                             f"{hint} to segment mostly from colour")
        warnings.append(f"{where} has valid depth at only {share} of its pixels; its result is mostly from colour")
    z = xyz[..., 2][valid]
    median = float(np.median(z[:: max(1, z.size // _MEDIAN_SAMPLE)]))
    if median > MAX_DEPTH_M:
        raise FrameError(f"{where}: median depth {median:.4g} m (over {MAX_DEPTH_M:g} m) looks like millimetres or "
                         "finer units, not metres: uint16 depth images are millimetres, floating-point depth and "
                         ".pcd points metres (divide by 1000)")
    if median > FAR_DEPTH_M:
        warnings.append(f"{where}: median depth {median:.3g} m ({FAR_DEPTH_M:g}-{MAX_DEPTH_M:g} m) is far for a "
                        "tabletop camera: is the depth in 0.1 mm units? uint16 depth must be millimetres "
                        "(divide 0.1 mm values by 10)")
    elif median < NEAR_DEPTH_M:
        warnings.append(f"{where}: median depth {median:.3g} m (under {100 * NEAR_DEPTH_M:g} cm) is nearer than a "
                        "depth camera measures: is the depth in metres or cm, written where millimetres belong "
                        "(uint16 depth images are millimetres)?")
    return warnings


_NUMBER = re.compile(r"[-+]?\d+(?:[.,]\d+)*(?:e[-+]?\d+)?")


def new_warnings(messages: List[str], shown: set) -> List[str]:
    """The ``messages`` (check_frame's warnings) whose cause is not in ``shown``, adding theirs:
    a cause is a message without its numbers, so a stream of frames warns once per cause."""
    out = []
    for m in messages:
        cause = _NUMBER.sub("#", m)
        if cause not in shown:
            shown.add(cause)
            out.append(m)
    return out
