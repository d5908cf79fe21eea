"""Zoom-in: keep the crop instances that belong to their crop's object, and paste them back."""
from typing import Optional

import torch
from torch import Tensor

from msm_plugin.structures import renumber_labels, resize_nearest


def filter_crop_labels(
    crop_labels: Tensor, crop_masks: Tensor, *, threshold: float = 0.5
) -> Tensor:
    """Keep a crop's instance only if >= ``threshold`` of its pixels lie in the crop's mask.

    Args:
        crop_labels: (N, S, S) integer label maps predicted on the crops (0 background).
        crop_masks: (N, S, S) bool first-stage mask of the object each crop was made for.
        threshold: minimum overlap fraction.

    Returns:
        (N, S, S) int64 label maps with the rejected instances set to 0.
    """
    if crop_labels.shape != crop_masks.shape or crop_labels.dim() != 3:
        raise ValueError(
            f"crop_labels {tuple(crop_labels.shape)} and crop_masks {tuple(crop_masks.shape)} "
            "must both be (N, S, S)"
        )
    labels = crop_labels.long().clamp(min=0)
    n = labels.shape[0]
    if n == 0:
        return labels
    num = int(labels.max().item()) + 1
    key = labels + num * torch.arange(n, device=labels.device).view(n, 1, 1)
    flat = key.flatten()
    total = torch.bincount(flat, minlength=n * num).double()
    inside = torch.bincount(
        flat, weights=crop_masks.flatten().to(labels.device).double(), minlength=n * num
    )
    keep = inside >= threshold * total
    keep_pixel = keep[flat].view_as(labels) & (labels > 0)
    return torch.where(keep_pixel, labels, torch.zeros_like(labels))


def filter_crop_labels_with_free(
    crop_labels: Tensor, crop_masks: Tensor, crop_free: Tensor, *, threshold: float = 0.5, min_inside: float = 0.3
) -> Tensor:
    """The instances of a crop that lie, by at least ``min_inside``, in the crop's first-stage
    mask and, by at least ``threshold``, in that mask or on pixels no first-stage object claims
    (``crop_free``): the rest of an object the first stage cut short, or joined to part of a
    neighbour it missed. Instances that lie mostly on other first-stage objects are left out
    (those objects have their own crops).

    Args:
        crop_labels: (N, S, S) integer label maps predicted on the crops (0 background).
        crop_masks: (N, S, S) bool first-stage mask of the object each crop was made for.
        crop_free: (N, S, S) bool pixels of each crop that no first-stage object covers.
        threshold, min_inside: the two fractions.

    Returns:
        (N, S, S) int64 label maps with the other instances set to 0.
    """
    if crop_free.shape != crop_masks.shape:
        raise ValueError(f"crop_free {tuple(crop_free.shape)} and crop_masks {tuple(crop_masks.shape)} differ")
    inside = filter_crop_labels(crop_labels, crop_masks, threshold=min_inside)
    mine_or_free = filter_crop_labels(crop_labels, crop_masks | crop_free, threshold=threshold)
    return torch.where((inside > 0) & (mine_or_free > 0), inside, torch.zeros_like(inside))


def paste_order(
    crop_labels: Tensor, boxes: Tensor, crop_xyz: Optional[Tensor] = None
) -> Tensor:
    """Order in which to paste crops so that nearer objects end up on top.

    With XYZ: farthest first by the mean z (valid pixels, z > 0) of the crop's kept instances,
    or of the whole crop when none is kept; a crop without valid depth counts as infinitely
    far. Without XYZ (RGB-only): by box area, largest first.

    Args:
        crop_labels: (N, S, S) filtered crop label maps.
        boxes: (N, 4) inclusive boxes in the image.
        crop_xyz: optional (N, 3, S, S) resized XYZ crops.

    Returns:
        (N,) int64 crop indices, first to paste first.
    """
    n = crop_labels.shape[0]
    if crop_xyz is None:
        boxes = boxes.long()
        area = (boxes[:, 2] - boxes[:, 0] + 1) * (boxes[:, 3] - boxes[:, 1] + 1)
        key = area.double()
    else:
        z = crop_xyz[:, 2].double()
        valid = z > 0
        obj = crop_labels > 0
        has_obj = obj.flatten(1).any(dim=1).view(n, 1, 1)
        region = torch.where(has_obj, obj, torch.ones_like(obj)) & valid
        count = region.flatten(1).sum(dim=1)
        total = (z * region).flatten(1).sum(dim=1)
        key = torch.where(
            count > 0, total / count.clamp(min=1), torch.full_like(total, float("inf"))
        )
    return torch.argsort(key.to(crop_labels.device), descending=True, stable=True)


def paste_crop_labels(
    crop_labels: Tensor, boxes: Tensor, order: Tensor, *, height: int, width: int
) -> Tensor:
    """Paste crop label maps back into one image label map, later crops on top.

    Each crop is resized (nearest) to its box; its nonzero pixels overwrite the image. Ids of
    different crops never collide; the result is renumbered 1..N (an instance covered
    entirely by later pastes disappears).

    Args:
        crop_labels: (N, S, S) integer, 0 background.
        boxes: (N, 4) inclusive boxes.
        order: (N,) crop indices in paste order.
        height, width: image size.

    Returns:
        (height, width) int64 label map.
    """
    out = torch.zeros((height, width), dtype=torch.long, device=crop_labels.device)
    offset = 0
    for i in order.tolist():
        x0, y0, x1, y1 = (int(v) for v in boxes[i].tolist())
        labels = crop_labels[i].long()
        local = renumber_labels(labels)
        resized = resize_nearest(local, height=y1 - y0 + 1, width=x1 - x0 + 1)
        region = out[y0 : y1 + 1, x0 : x1 + 1]
        fg = resized > 0
        region[fg] = resized[fg] + offset
        offset += int(local.max().item()) if local.numel() else 0
    return renumber_labels(out)


def paste_unrefined(
    refined: Tensor, first_stage: Tensor, kept: Tensor, *, threshold: float = 0.5
) -> Tensor:
    """Give back the first-stage objects of which the second stage kept nothing.

    Each such object keeps its first-stage pixels that no pasted crop instance claims, as a
    new id, if they are at least ``threshold`` of its area (Mask2Former's overlap rule):
    a crop the second stage leaves empty, or fills with instances that lie mostly outside
    the object (a table patch joined to it, say), is no evidence that the object is not
    there, while refined masks that cover it are.

    Args:
        refined: (H, W) int64 label map of the pasted crops (``paste_crop_labels``).
        first_stage: (H, W) integer first-stage label map, ids 1..N (object i + 1 is crop i).
        kept: (N, S, S) filtered crop label maps (``filter_crop_labels``).
        threshold: minimum fraction of an object's area left unclaimed.

    Returns:
        (H, W) int64 label map, renumbered 1..M.
    """
    n = kept.shape[0]
    if n == 0:
        return refined
    out = refined.clone()
    empty = ~(kept > 0).flatten(1).any(dim=1)
    free = refined == 0
    next_id = int(refined.max().item()) + 1
    for i in torch.nonzero(empty).flatten().tolist():
        mask = first_stage == i + 1
        visible = mask & free
        area = int(mask.sum().item())
        if area > 0 and int(visible.sum().item()) >= threshold * area:
            out[visible] = next_id
            free &= ~visible
            next_id += 1
    return renumber_labels(out)
