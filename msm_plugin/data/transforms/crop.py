"""Zoom-in training crops: a padded square around one random object, resized to a fixed size.

The box, its padding and the RGB / XYZ resampling are the zoom-in inference's
(``msm_plugin.structures.crops``: inclusive boxes, align_corners=True bilinear), so the
training crops are the pixels the published zoom-in stage is run on at test time; only the
box's shape differs, as in the published training (a square padded by a random fraction of
its side, instead of the tight box padded by 25% per axis). The label map, the targets, is
resized "nearest_aligned": the source pixel nearest to where the image crop samples.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from ...structures.crops import crop_rgbd, pad_boxes, square_boxes, tight_boxes


def zoom_in_box(mask: np.ndarray, padding: float) -> Tuple[int, int, int, int]:
    """Inclusive (x_min, y_min, x_max, y_max): the (H, W) mask's tight box made square about
    its centre (``square_boxes``), padded by ``padding`` x its side on each side and clipped
    to the image (``pad_boxes``)."""
    if not mask.any():
        raise ValueError("zoom_in_box: empty mask")
    h, w = mask.shape
    box = pad_boxes(square_boxes(tight_boxes(torch.from_numpy(mask)[None])), padding=padding, height=h, width=w)
    x0, y0, x1, y1 = box[0].tolist()
    return x0, y0, x1, y1


def crop_resize(image: np.ndarray, xyz: np.ndarray, label: np.ndarray, box: Tuple[int, int, int, int],
                size: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop the inclusive box (x_min, y_min, x_max, y_max) from image (H, W, 3) uint8, xyz
    (H, W, 3) and label (H, W) and resize to size x size with ``crop_rgbd`` (image and xyz
    bilinear, label nearest_aligned). Returns arrays of the inputs' dtypes."""
    boxes = torch.tensor([box], dtype=torch.long)
    rgb, xz, lab = crop_rgbd(
        torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1),
        torch.from_numpy(np.ascontiguousarray(xyz)).permute(2, 0, 1),
        torch.from_numpy(label.astype(np.int64)), boxes, size=size, label_mode="nearest_aligned",
    )
    return (rgb[0].permute(1, 2, 0).numpy(), xz[0].permute(1, 2, 0).numpy().astype(xyz.dtype, copy=False),
            lab[0].numpy().astype(label.dtype))


def zoom_in_crop(image: np.ndarray, xyz: np.ndarray, label: np.ndarray, rng: np.random.Generator, *,
                 crop_size: int = 224, pad_range: Tuple[float, float] = (0.05, 0.5)):
    """Pick a random object id (> 0) of ``label`` (H, W) and crop around it (``zoom_in_box``
    with a padding drawn from uniform(pad_range), then ``crop_resize``).

    Returns (image, xyz, label, box), box inclusive; inputs unchanged when there is no object.
    """
    ids = np.unique(label)
    ids = ids[ids > 0]
    if ids.size == 0:
        return image, xyz, label, (0, 0, label.shape[1] - 1, label.shape[0] - 1)
    target = ids[rng.integers(ids.size)]
    box = zoom_in_box(label == target, rng.uniform(*pad_range))
    img, xz, lab = crop_resize(image, xyz, label, box, crop_size)
    return img, xz, lab, box
