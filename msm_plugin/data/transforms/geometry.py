"""Depth -> XYZ, and resizing (squeezed, or aspect kept and padded) of aligned image / XYZ / label arrays."""
from __future__ import annotations

from typing import Mapping, Optional, Tuple, Union

import cv2
import numpy as np

from ...structures import Camera


def depth_to_xyz(depth_m: np.ndarray, camera: Union[Camera, Mapping[str, float]]) -> np.ndarray:
    """(H, W) depth in metres -> (H, W, 3) float32 camera-frame XYZ (y down); 0 where depth is 0:
    ``Camera.backproject`` of ``camera`` (a Camera or a dataset dict's camera dict)."""
    return Camera.from_dict(camera).backproject(depth_m)


def resize_rgbd(image: np.ndarray, xyz: Optional[np.ndarray], size: Tuple[int, int]):
    """Resize (H, W, 3) image (bilinear) and (H, W, 3) xyz (nearest; None for an RGB frame,
    returned as None) to size (h, w).

    XYZ is metric, so resizing keeps it valid; nearest avoids mixing depths across edges."""
    h, w = size
    img = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    x = None if xyz is None else cv2.resize(xyz, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, x


def fit_size(size: Tuple[int, int], bound: Tuple[int, int]) -> Tuple[int, int]:
    """(h, w): ``size`` (H, W) scaled by one factor to fit inside ``bound`` (the largest such),
    each side rounded (half up) and at least 1. A size of ``bound``'s aspect gives ``bound``."""
    scale = min(bound[0] / size[0], bound[1] / size[1])
    return tuple(min(b, max(1, int(np.floor(s * scale + 0.5)))) for s, b in zip(size, bound))


def letterbox_rgbd(image: np.ndarray, xyz: Optional[np.ndarray], size: Tuple[int, int]):
    """The frame scaled to fit inside ``size`` keeping its aspect (:func:`fit_size`, resized as
    :func:`resize_rgbd`), then padded at the bottom and right to ``size`` with zeros (black, no
    depth: XYZ 0 is missing depth).

    Returns (image (h, w, 3), xyz (h, w, 3) or None, (h', w') the content's size: the
    top-left region of the result that holds the frame)."""
    content = fit_size(image.shape[:2], size)
    img, x = resize_rgbd(image, xyz, content)
    if content == tuple(size):
        return img, x, content
    out = np.zeros(tuple(size) + img.shape[2:], img.dtype)
    out[: content[0], : content[1]] = img
    if x is not None:
        padded = np.zeros(tuple(size) + x.shape[2:], x.dtype)
        padded[: content[0], : content[1]] = x
        x = padded
    return out, x, content


def resize_sample(image: np.ndarray, xyz: np.ndarray, label: np.ndarray, size: Tuple[int, int]):
    """Resize (H, W, 3) image (bilinear), (H, W, 3) xyz and (H, W) label (nearest) to size (h, w)."""
    h, w = size
    img, x = resize_rgbd(image, xyz, size)
    lab = cv2.resize(label.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(label.dtype)
    return img, x, lab
