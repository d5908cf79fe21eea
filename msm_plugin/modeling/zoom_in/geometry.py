"""Zoom-in geometry: padded boxes around objects and batched crop-and-resize.

Boxes are (x_min, y_min, x_max, y_max) with inclusive pixel bounds, as the published
pipeline uses them.
"""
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
        mode: "bilinear" (align_corners=True, as the published crops) or "nearest"
            (source index floor(j * crop_len / size), as torch's "nearest").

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
    if mode != "bilinear":
        raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
    src = tensor.float()
    y_lo, y_hi, wy = _bilinear_coords(y0, crop_h, size, h)
    x_lo, x_hi, wx = _bilinear_coords(x0, crop_w, size, w)

    def gather(r, c):
        return src[:, r[:, :, None], c[:, None, :]]  # (C, N, S, S)

    wy = wy[None, :, :, None]
    wx = wx[None, :, None, :]
    top = gather(y_lo, x_lo) * (1 - wx) + gather(y_lo, x_hi) * wx
    bottom = gather(y_hi, x_lo) * (1 - wx) + gather(y_hi, x_hi) * wx
    out = top * (1 - wy) + bottom * wy
    return out.permute(1, 0, 2, 3).contiguous()
