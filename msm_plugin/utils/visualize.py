"""Drawing label maps: colour overlays with contours, and confidence heat maps (BGR uint8)."""
from __future__ import annotations

import colorsys
from typing import Optional

import cv2
import numpy as np

from .arrays import as_numpy

__all__ = ["id_colors", "overlay", "confidence_heatmap", "side_by_side"]


def id_colors(num: int) -> np.ndarray:
    """(num + 1, 3) uint8 BGR colours: index 0 black, ids 1..num well-separated hues
    (golden-ratio steps), the same colour for the same id in every image."""
    colors = np.zeros((num + 1, 3), dtype=np.uint8)
    for i in range(1, num + 1):
        h = (0.1 + i * 0.618034) % 1.0
        s = 0.65 + 0.35 * ((i * 7) % 3) / 2
        r, g, b = colorsys.hsv_to_rgb(h, s, 1.0)
        colors[i] = (int(b * 255), int(g * 255), int(r * 255))
    return colors


def overlay(label_map, bgr, *, alpha: float = 0.5, contour_thickness: int = 1) -> np.ndarray:
    """Blend a colour per object id into ``bgr`` and draw each object's contour.

    Args:
        label_map: (H, W) integer ids, 0 background (numpy array or tensor).
        bgr: (H, W, 3) uint8 BGR image.
        alpha: weight of the object colour inside masks.
        contour_thickness: contour line width in pixels (0: no contours).
    Returns (H, W, 3) uint8 BGR.
    """
    label = as_numpy(label_map).astype(np.int64)
    img = as_numpy(bgr)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"overlay: bgr must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
    if label.shape != img.shape[:2]:
        raise ValueError(f"overlay: label map {label.shape} and image {img.shape[:2]} differ in size")
    if label.min(initial=0) < 0:
        raise ValueError("overlay: label ids must be >= 0")
    colors = id_colors(int(label.max(initial=0)))
    out = img.astype(np.float32)
    fg = label > 0
    out[fg] = (1 - alpha) * out[fg] + alpha * colors[label[fg]].astype(np.float32)
    out = out.round().clip(0, 255).astype(np.uint8)
    if contour_thickness > 0:
        for i in np.unique(label[fg]):
            m = (label == i).astype(np.uint8)
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, contours, -1, (255, 255, 255), contour_thickness)
    return out


def confidence_heatmap(confidence, bgr: Optional[np.ndarray] = None, *, alpha: float = 0.6) -> np.ndarray:
    """A JET colour map of an (H, W) confidence in [0, 1] (values are clipped), optionally
    blended over ``bgr``. Returns (H, W, 3) uint8 BGR."""
    conf = as_numpy(confidence).astype(np.float32)
    if conf.ndim != 2:
        raise ValueError(f"confidence_heatmap: expected (H, W), got {conf.shape}")
    heat = cv2.applyColorMap((np.clip(np.nan_to_num(conf), 0, 1) * 255).round().astype(np.uint8), cv2.COLORMAP_JET)
    if bgr is None:
        return heat
    img = as_numpy(bgr)
    if img.shape[:2] != conf.shape:
        raise ValueError(f"confidence_heatmap: confidence {conf.shape} and image {img.shape[:2]} differ in size")
    return cv2.addWeighted(heat, alpha, img.astype(np.uint8), 1 - alpha, 0)


def side_by_side(*images: np.ndarray, gap: int = 2) -> np.ndarray:
    """Concatenate same-height BGR images left to right with white gaps."""
    if not images:
        raise ValueError("side_by_side: no images")
    h = images[0].shape[0]
    if any(im.shape[0] != h for im in images):
        raise ValueError(f"side_by_side: heights differ: {[im.shape[0] for im in images]}")
    sep = np.full((h, gap, 3), 255, dtype=np.uint8)
    parts = []
    for k, im in enumerate(images):
        if k:
            parts.append(sep)
        parts.append(im)
    return np.concatenate(parts, axis=1)
