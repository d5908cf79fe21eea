"""The model input batch: checks, XYZ cleaning, normalisation and padding of a list of input
dicts (docs/CONTRACTS.md, "Model input") into (images, xyz, image_sizes)."""
from typing import List, NamedTuple, Optional, Sequence, Tuple, TypeVar, Union

import numpy as np
import torch
from torch import Tensor

__all__ = ["ImageBatch", "batch_inputs", "check_inputs", "clean_xyz", "content_size", "model_input", "pad_to",
           "padded_size"]

ArrayT = TypeVar("ArrayT", Tensor, np.ndarray)


class ImageBatch(NamedTuple):
    """A padded batch: ``images`` (B, 3, Hp, Wp) float32, ``xyz`` (B, 3, Hp, Wp) float32 or
    None, ``image_sizes`` the unpadded (H, W) of each input. Unpacks as a tuple."""

    images: Tensor
    xyz: Optional[Tensor]
    image_sizes: List[Tuple[int, int]]


def clean_xyz(xyz: ArrayT, *, channel_dim: int = 0) -> ArrayT:
    """Missing depth as 0: a point with any non-finite coordinate (NaN from an organised
    .pcd, inf) gets all three coordinates set to 0; finite points are returned unchanged.

    Args:
        xyz: a float tensor or array with 3 coordinates along ``channel_dim``: (3, H, W)
            model inputs (``channel_dim=0``) or (H, W, 3) arrays (``channel_dim=-1``).

    Returns:
        The same type, shape and dtype.
    """
    if xyz.shape[channel_dim] != 3:
        raise ValueError(f"xyz needs 3 coordinates along dim {channel_dim}, got shape {tuple(xyz.shape)}")
    if isinstance(xyz, Tensor):
        valid = torch.isfinite(xyz).all(dim=channel_dim, keepdim=True)
        return torch.where(valid, xyz, torch.zeros((), dtype=xyz.dtype, device=xyz.device))
    xyz = np.asarray(xyz)
    valid = np.isfinite(xyz).all(axis=channel_dim, keepdims=True)
    return np.where(valid, xyz, np.zeros((), dtype=xyz.dtype))


def model_input(image: np.ndarray, xyz: Optional[np.ndarray] = None, *, height: Optional[int] = None,
                width: Optional[int] = None, device: Union[str, torch.device, None] = None) -> dict:
    """One model input dict (docs/CONTRACTS.md, "Model input") from arrays.

    Args:
        image: (H, W, 3) uint8 BGR.
        xyz: (H, W, 3) float metres (0 = no depth), or None for an RGB-only input.
        height, width: the size the outputs are wanted at (default: the image's).
        device: where the tensors go (default: CPU, sharing memory where the arrays allow).

    Returns:
        ``{"image": (3, H, W) uint8, "xyz": (3, H, W) float32 (when given), "height", "width"}``.
    """
    h, w = image.shape[:2]
    out = {"image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))}
    if xyz is not None:
        out["xyz"] = torch.from_numpy(np.ascontiguousarray(xyz.transpose(2, 0, 1), dtype=np.float32))
    if device is not None:
        out = {k: v.to(device) for k, v in out.items()}
    out["height"] = h if height is None else int(height)
    out["width"] = w if width is None else int(width)
    return out


def check_inputs(batched_inputs: Sequence[dict], *, use_xyz: Optional[bool] = True, where: str = "model") -> bool:
    """Check a batch of model input dicts; returns whether XYZ is used.

    Every input needs "image", a (3, H, W) uint8 tensor. ``use_xyz``: True, every input
    needs "xyz", a (3, H, W) float tensor of the image's size; None, XYZ is used when every
    input has it (some with and some without is an error); False, "xyz" is ignored.
    Errors name ``where`` (the model), the input index and the field.
    """
    if not isinstance(batched_inputs, (list, tuple)) or len(batched_inputs) == 0:
        raise ValueError(f"{where}: expected a non-empty list of input dicts")
    for i, d in enumerate(batched_inputs):
        image = d.get("image") if isinstance(d, dict) else None
        if not isinstance(image, Tensor):
            keys = sorted(d) if isinstance(d, dict) else type(d)
            raise ValueError(f"{where}: input {i} has no 'image' tensor (keys: {keys})")
        if image.dtype != torch.uint8:
            raise TypeError(f"{where}: input {i} 'image' must be uint8 BGR, got {image.dtype}")
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"{where}: input {i} 'image' must be (3, H, W), got shape {tuple(image.shape)}")
        if d.get("image_size") is not None:
            _check_image_size(d["image_size"], tuple(image.shape[-2:]), f"{where}: input {i}")
    if use_xyz is False:
        return False
    has_xyz = [d.get("xyz") is not None for d in batched_inputs]
    if use_xyz is None:
        if not any(has_xyz):
            return False
        if not all(has_xyz):
            raise ValueError(f"{where}: inputs {[i for i, h in enumerate(has_xyz) if not h]} have no 'xyz' "
                             "and the others have: give it to all inputs or none")
    for i, d in enumerate(batched_inputs):
        xyz, image = d.get("xyz"), d["image"]
        if xyz is None:
            raise ValueError(f"{where}: input {i} has no 'xyz' (keys: {sorted(d)})")
        if not isinstance(xyz, Tensor) or not xyz.is_floating_point():
            kind = xyz.dtype if isinstance(xyz, Tensor) else type(xyz)
            raise TypeError(f"{where}: input {i} 'xyz' must be a float tensor in metres, got {kind}")
        if xyz.dim() != 3 or xyz.shape[0] != 3:
            raise ValueError(f"{where}: input {i} 'xyz' must be (3, H, W), got shape {tuple(xyz.shape)}")
        if xyz.shape[-2:] != image.shape[-2:]:
            raise ValueError(
                f"{where}: input {i} 'image' {tuple(image.shape[-2:])} and 'xyz' "
                f"{tuple(xyz.shape[-2:])} differ in size"
            )
    return True


def _check_image_size(value, shape: Tuple[int, int], where: str) -> None:
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    ok = ok and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
    if not ok or not (1 <= value[0] <= shape[0] and 1 <= value[1] <= shape[1]):
        raise ValueError(f"{where} 'image_size' must be (h, w) integers within the image's {shape}, got {value!r}")


def content_size(d: dict) -> Tuple[int, int]:
    """(h, w) of an input's content: its optional "image_size" (the top-left region that holds
    the frame; the rest is padding, e.g. a TestTimeWrapper's letterbox), else its image's (H, W)."""
    size = d.get("image_size")
    return tuple(d["image"].shape[-2:]) if size is None else (int(size[0]), int(size[1]))


def padded_size(sizes: Sequence[Tuple[int, int]], size_divisibility: int = 1) -> Tuple[int, int]:
    """The largest (H, W) of ``sizes``, each rounded up to a multiple of ``size_divisibility``."""
    h = max(s[0] for s in sizes)
    w = max(s[1] for s in sizes)
    d = size_divisibility
    if d > 1:
        h, w = (h + d - 1) // d * d, (w + d - 1) // d * d
    return h, w


def pad_to(x: Tensor, size: Tuple[int, int], *, value: Union[int, float, bool] = 0) -> Tensor:
    """Pad (..., h, w) at the bottom and right to (..., H, W) with ``value``.

    Returns ``x`` itself when it has that size already (do not write into the result).
    """
    h, w = x.shape[-2:]
    if (h, w) == tuple(size):
        return x
    if h > size[0] or w > size[1]:
        raise ValueError(f"cannot pad {(h, w)} to the smaller {tuple(size)}")
    out = x.new_full(tuple(x.shape[:-2]) + tuple(size), value)
    out[..., :h, :w] = x
    return out


def batch_inputs(
    batched_inputs: Sequence[dict],
    *,
    pixel_mean: Tensor,
    pixel_std: Tensor,
    size_divisibility: int = 1,
    use_xyz: Optional[bool] = True,
    where: str = "model",
) -> ImageBatch:
    """Check (:func:`check_inputs`), normalise and zero-pad a batch of input dicts.

    images[i] = (image - pixel_mean) / pixel_std in float32; xyz[i] = :func:`clean_xyz` of the
    input's XYZ; both zero-padded at the bottom/right to :func:`padded_size` of the images'
    sizes. An input with "image_size" (h, w) keeps only that top-left region: the rest is
    padding too (0 after normalisation, i.e. the mean colour, and no depth), and
    ``image_sizes[i]`` is (h, w), so the models crop their outputs to it
    (:func:`content_size`). The result is on ``pixel_mean``'s device.

    Args:
        pixel_mean, pixel_std: (3, 1, 1) float32 per-channel statistics, 0..255 units, in
            the image's BGR order.
        size_divisibility: pad H and W up to a multiple of it.
        use_xyz, where: as in :func:`check_inputs`.
    """
    has_xyz = check_inputs(batched_inputs, use_xyz=use_xyz, where=where)
    device = pixel_mean.device
    sizes = [content_size(d) for d in batched_inputs]
    size = padded_size([tuple(d["image"].shape[-2:]) for d in batched_inputs], size_divisibility)
    # [..., :h, :w] is the whole image unless "image_size" marks padding (then padded again, with zeros)
    images = torch.stack([
        pad_to((d["image"][..., :h, :w].to(device, torch.float32) - pixel_mean) / pixel_std, size)
        for d, (h, w) in zip(batched_inputs, sizes)
    ])
    xyz = None
    if has_xyz:
        xyz = torch.stack([pad_to(clean_xyz(d["xyz"][..., :h, :w].to(device, torch.float32)), size)
                           for d, (h, w) in zip(batched_inputs, sizes)])
    return ImageBatch(images, xyz, sizes)
