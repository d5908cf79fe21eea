"""Depth -> XYZ, and resizing of aligned image / XYZ / label arrays."""
from __future__ import annotations

from typing import Mapping, Tuple

import cv2
import numpy as np


def depth_to_xyz(depth_m: np.ndarray, camera: Mapping[str, float]) -> np.ndarray:
    """(H, W) depth in metres -> (H, W, 3) float32 camera-frame XYZ (y down); 0 where depth is 0.

    x = (u - cx) z / fx, y = (v - cy) z / fy, z = depth, for integer pixel (u, v).
    """
    h, w = depth_m.shape
    z = depth_m.astype(np.float32)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - np.float32(camera["cx"])) * z / np.float32(camera["fx"])
    y = (v - np.float32(camera["cy"])) * z / np.float32(camera["fy"])
    return np.stack([x, y, z], axis=-1)


def resize_rgbd(image: np.ndarray, xyz: np.ndarray, size: Tuple[int, int]):
    """Resize (H, W, 3) image (bilinear) and (H, W, 3) xyz (nearest) to size (h, w).

    XYZ is metric, so resizing keeps it valid; nearest avoids mixing depths across edges."""
    h, w = size
    img = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    x = cv2.resize(xyz, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, x


def resize_sample(image: np.ndarray, xyz: np.ndarray, label: np.ndarray, size: Tuple[int, int]):
    """Resize (H, W, 3) image (bilinear), (H, W, 3) xyz and (H, W) label (nearest) to size (h, w)."""
    h, w = size
    img, x = resize_rgbd(image, xyz, size)
    lab = cv2.resize(label.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(label.dtype)
    return img, x, lab
