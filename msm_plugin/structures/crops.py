"""Zoom-in crops: padded boxes around objects and batched crop-and-resize, the one crop
convention of zoom-in training (``msm_plugin.data.transforms.crop``) and inference
(``msm_plugin.modeling.zoom_in``).

The convention is the published zoom-in stage's at inference, which its checkpoints were
evaluated with: boxes (x_min, y_min, x_max, y_max) with inclusive pixel bounds, a box's
"width" being x_max - x_min; padding rounded per axis; RGB and XYZ resized bilinear with
align_corners=True; the first-stage mask nearest (source index floor(j * crop_len / size)).
The training crops use the same boxes (made square first) and the same RGB and XYZ
resampling, so a zoom-in model trained here sees at training the pixels it gets at test
time; their labels, the targets, take the source pixel nearest to where the bilinear crop
samples ("nearest_aligned"), so that they stay aligned with the image (the published
floor-nearest is up to half a source pixel off at the crop's edges; it is kept for the
first-stage mask at inference, whose published outputs depend on it).
"""
from typing import Optional, Tuple

import torch
from torch import Tensor


def tight_boxes(masks: Tensor) -> Tensor:
    """Tight inclusive boxes of binary masks.

    Args:
        masks: (N, H, W) bool; every mask must be nonempty.

    Returns:
        (N, 4) int64 boxes (x_min, y_min, x_max, y_max).
    """
    if masks.dim() != 3:
        raise ValueError(f"masks must be (N, H, W), got shape {tuple(masks.shape)}")
    n, h, w = masks.shape
    if n == 0:
        return torch.zeros((0, 4), dtype=torch.long, device=masks.device)
    rows = masks.any(dim=2)  # (N, H)
    cols = masks.any(dim=1)  # (N, W)
    if not bool(rows.any(dim=1).all()):
        raise ValueError("tight_boxes: got an empty mask")
    # argmax of a bool row gives the first True index.
    y_min = rows.int().argmax(dim=1)
    y_max = h - 1 - rows.flip(1).int().argmax(dim=1)
    x_min = cols.int().argmax(dim=1)
    x_max = w - 1 - cols.flip(1).int().argmax(dim=1)
    return torch.stack([x_min, y_min, x_max, y_max], dim=1).long()


def pad_boxes(boxes: Tensor, *, padding: float, height: int, width: int) -> Tensor:
    """Grow boxes by ``padding`` x their width in x and x their height in y, clipped to the image.

    As in the published pipeline, the box "width" is x_max - x_min (not + 1) and the pad is
    rounded to the nearest integer (half to even).

    Args:
        boxes: (N, 4) int64 inclusive boxes (x_min, y_min, x_max, y_max).
        padding: fraction of the box size added on each side (0.25 in the published model).
        height, width: image size for clipping.

    Returns:
        (N, 4) int64 padded boxes inside [0, width-1] x [0, height-1].
    """
    if padding < 0:
        raise ValueError(f"padding must be >= 0, got {padding}")
    boxes = boxes.long()
    x_pad = torch.round((boxes[:, 2] - boxes[:, 0]).double() * padding).long()
    y_pad = torch.round((boxes[:, 3] - boxes[:, 1]).double() * padding).long()
    return torch.stack(
        [
            (boxes[:, 0] - x_pad).clamp(min=0),
            (boxes[:, 1] - y_pad).clamp(min=0),
            (boxes[:, 2] + x_pad).clamp(max=width - 1),
            (boxes[:, 3] + y_pad).clamp(max=height - 1),
        ],
        dim=1,
    )


def square_boxes(boxes: Tensor) -> Tensor:
    """Grow the shorter side of inclusive boxes to the longer one (as x_max - x_min and
    y_max - y_min), about the centre; the extra pixel of an odd difference goes to the
    bottom / right. Not clipped: ``pad_boxes`` clips.

    Args:
        boxes: (N, 4) int64 inclusive boxes (x_min, y_min, x_max, y_max).

    Returns:
        (N, 4) int64 boxes with x_max - x_min == y_max - y_min.
    """
    boxes = boxes.long()
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    side = torch.maximum(w, h)
    grow_x, grow_y = side - w, side - h
    return torch.stack(
        [
            boxes[:, 0] - grow_x // 2,
            boxes[:, 1] - grow_y // 2,
            boxes[:, 2] + grow_x - grow_x // 2,
            boxes[:, 3] + grow_y - grow_y // 2,
        ],
        dim=1,
    )


def _bilinear_coords(start: Tensor, length: Tensor, size: int, limit: int):
    # align_corners=True sampling of [start, start + length - 1] at `size` points, which is
    # what the published crop code (F.upsample_bilinear) does.
    j = torch.arange(size, device=start.device, dtype=torch.float32)
    step = (length - 1).float() / max(size - 1, 1)
    pos = start.float()[:, None] + j[None, :] * step[:, None]  # (N, S)
    lo = pos.floor().long().clamp(0, limit - 1)
    hi = (lo + 1).clamp(max=limit - 1)
    frac = (pos - lo.float()).clamp(0, 1)
    return lo, hi, frac


def crop_and_resize(
    tensor: Tensor, boxes: Tensor, *, size: int, mode: str = "bilinear"
) -> Tensor:
    """Crop boxes out of one image and resize each to size x size, all in one batched gather.

    Args:
        tensor: (C, H, W) image-like tensor (any dtype; bilinear computes in float32).
        boxes: (N, 4) int64 inclusive boxes inside the image.
        size: output side length.
        mode: "bilinear" (align_corners=True, as the published crops), "nearest" (source
            index floor(j * crop_len / size), as torch's "nearest" and the published crop of
            the first-stage mask) or "nearest_aligned" (the source pixel nearest to where
            "bilinear" samples, ties up: labels aligned with the bilinear crops, which
            "nearest" is not by up to half a source pixel at the crop's edges).

    Returns:
        (N, C, size, size) tensor; float32 for bilinear, the input dtype for nearest.
    """
    if tensor.dim() != 3:
        raise ValueError(f"tensor must be (C, H, W), got shape {tuple(tensor.shape)}")
    _, h, w = tensor.shape
    boxes = boxes.to(tensor.device).long()
    x0, y0 = boxes[:, 0], boxes[:, 1]
    crop_w = boxes[:, 2] - x0 + 1
    crop_h = boxes[:, 3] - y0 + 1
    if mode == "nearest":
        j = torch.arange(size, device=tensor.device)
        rows = y0[:, None] + (j[None, :] * crop_h[:, None]) // size  # (N, S)
        cols = x0[:, None] + (j[None, :] * crop_w[:, None]) // size
        out = tensor[:, rows[:, :, None], cols[:, None, :]]  # (C, N, S, S)
        return out.permute(1, 0, 2, 3).contiguous()
    if mode not in ("bilinear", "nearest_aligned"):
        raise ValueError(f"mode must be 'bilinear', 'nearest' or 'nearest_aligned', got {mode!r}")
    y_lo, y_hi, wy = _bilinear_coords(y0, crop_h, size, h)
    x_lo, x_hi, wx = _bilinear_coords(x0, crop_w, size, w)
    if mode == "nearest_aligned":
        rows = torch.where(wy >= 0.5, y_hi, y_lo)
        cols = torch.where(wx >= 0.5, x_hi, x_lo)
        return tensor[:, rows[:, :, None], cols[:, None, :]].permute(1, 0, 2, 3).contiguous()
    src = tensor.float()

    def gather(r, c):
        return src[:, r[:, :, None], c[:, None, :]]  # (C, N, S, S)

    wy = wy[None, :, :, None]
    wx = wx[None, :, None, :]
    top = gather(y_lo, x_lo) * (1 - wx) + gather(y_lo, x_hi) * wx
    bottom = gather(y_hi, x_lo) * (1 - wx) + gather(y_hi, x_hi) * wx
    out = top * (1 - wy) + bottom * wy
    return out.permute(1, 0, 2, 3).contiguous()


def crop_rgbd(
    image: Tensor, xyz: Optional[Tensor], label: Tensor, boxes: Tensor, *, size: int, label_mode: str = "nearest"
) -> Tuple[Tensor, Optional[Tensor], Tensor]:
    """The zoom-in crops of one frame: each box resized to size x size.

    Args:
        image: (3, H, W) uint8 BGR; bilinear, rounded back to uint8.
        xyz: (3, H, W) float XYZ or None; bilinear.
        label: (H, W) integer label map; ``label_mode``.
        boxes: (N, 4) int64 inclusive boxes inside the image.
        size: output side length.
        label_mode: "nearest" (the published inference's crop of the first-stage mask) or
            "nearest_aligned" (training targets, aligned with the image crop); see
            ``crop_and_resize``.

    Returns:
        (N, 3, size, size) uint8 image crops, (N, 3, size, size) float32 XYZ crops (or None)
        and (N, size, size) label crops (the label's dtype).
    """
    rgb = crop_and_resize(image, boxes, size=size, mode="bilinear").round().clamp(0, 255).to(torch.uint8)
    crop_xyz = crop_and_resize(xyz, boxes, size=size, mode="bilinear") if xyz is not None else None
    if label_mode not in ("nearest", "nearest_aligned"):
        raise ValueError(f"label_mode must be 'nearest' or 'nearest_aligned', got {label_mode!r}")
    crop_label = crop_and_resize(label[None], boxes, size=size, mode=label_mode)[:, 0]
    return rgb, crop_xyz, crop_label
