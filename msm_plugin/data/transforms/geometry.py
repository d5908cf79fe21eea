"""Depth -> XYZ, and resizing of aligned image / XYZ / label arrays."""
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


def resize_sample(image: np.ndarray, xyz: np.ndarray, label: np.ndarray, size: Tuple[int, int]):
    """Resize (H, W, 3) image (bilinear), (H, W, 3) xyz and (H, W) label (nearest) to size (h, w)."""
    h, w = size
    img, x = resize_rgbd(image, xyz, size)
    lab = cv2.resize(label.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(label.dtype)
    return img, x, lab
