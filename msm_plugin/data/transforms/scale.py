"""Scale jitter and mirroring of whole RGB-D training samples.

Both keep the XYZ physically consistent. A crop of the image, resized, is the view of a camera
with a longer focal length at the same place: the camera-frame XYZ of every pixel stays what
it was, so XYZ is cropped and resized (nearest, as ``resize_rgbd``) but its values are kept.
A horizontal mirror of the image is the view of the mirrored world, whose camera-frame x is
negated.
"""
from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np


def random_scale_crop(image: np.ndarray, xyz: np.ndarray, label: np.ndarray, rng: np.random.Generator, *,
                      scale_range: Tuple[float, float], size: Tuple[int, int]):
    """Crop a random window of ``s`` x the (H, W) sample's height and width, s drawn from
    uniform(scale_range) (0 < s <= 1), at a uniformly random position, and resize it to
    ``size`` (h, w): image bilinear, xyz and label nearest.

    With ``size`` = s0 x (H, W), objects come out 1 / s x s0 times their size in the sample
    (s < s0: enlarged, as from a closer camera; s > s0: shrunk).

    Returns (image (h, w, 3), xyz (h, w, 3), label (h, w)), the inputs' dtypes.
    """
    lo, hi = (float(v) for v in scale_range)
    if not 0 < lo <= hi <= 1:
        raise ValueError(f"random_scale_crop: scale_range must satisfy 0 < lo <= hi <= 1, got {scale_range}")
    H, W = label.shape
    h, w = (int(v) for v in size)
    s = rng.uniform(lo, hi)
    ch, cw = max(1, int(round(s * H))), max(1, int(round(s * W)))
    y0 = int(rng.integers(0, H - ch + 1))
    x0 = int(rng.integers(0, W - cw + 1))
    sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
    img = cv2.resize(np.ascontiguousarray(image[sl]), (w, h), interpolation=cv2.INTER_LINEAR)
    xz = cv2.resize(np.ascontiguousarray(xyz[sl]), (w, h), interpolation=cv2.INTER_NEAREST)
    lab = cv2.resize(np.ascontiguousarray(label[sl]).astype(np.int32), (w, h),
                     interpolation=cv2.INTER_NEAREST).astype(label.dtype)
    return img, xz, lab


def horizontal_flip(image: np.ndarray, xyz: np.ndarray, label: np.ndarray):
    """Mirror (H, W, 3) image, (H, W, 3) camera-frame xyz and (H, W) label left-right; x of
    every valid point is negated (missing depth stays 0). Returns new contiguous arrays."""
    xz = np.ascontiguousarray(xyz[:, ::-1])
    xz[..., 0] *= -1.0
    xz[..., 0] += 0.0  # no -0.0 where depth is missing
    return np.ascontiguousarray(image[:, ::-1]), xz, np.ascontiguousarray(label[:, ::-1])
