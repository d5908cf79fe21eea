"""Multi-scale deformable attention core (Deformable DETR), in pure PyTorch.

Runs on CPU and CUDA through ``F.grid_sample``; no compiled op is needed. Numerically it
is the reference formulation the compiled CUDA kernel implements (bilinear sampling with
zero padding, pixel centres at (i + 0.5) / size in normalised coordinates).
"""
from typing import List, Sequence, Tuple, Union

import torch
from torch.nn import functional as F

__all__ = ["multi_scale_deformable_attention"]

SpatialShapes = Union[torch.Tensor, Sequence[Tuple[int, int]]]


def _as_shape_list(spatial_shapes: SpatialShapes) -> List[Tuple[int, int]]:
    if isinstance(spatial_shapes, torch.Tensor):
        return [(int(h), int(w)) for h, w in spatial_shapes.tolist()]
    return [(int(h), int(w)) for h, w in spatial_shapes]


def multi_scale_deformable_attention(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Attention-weighted sum of values bilinearly sampled at learned locations.

    Args:
        value: (N, S, M, D) values of all levels, flattened and concatenated
            (S = sum of H_l * W_l; M heads of D channels).
        spatial_shapes: (L, 2) (H_l, W_l) per level, as a LongTensor or a list.
        sampling_locations: (N, Lq, M, L, P, 2) (x, y) in [0, 1] relative to each level
            (0 and 1 are the outer edges of the map).
        attention_weights: (N, Lq, M, L, P), normally softmax-ed over (L, P).

    Returns:
        (N, Lq, M * D).
    """
    shapes = _as_shape_list(spatial_shapes)
    n, s, m, d = value.shape
    _, lq, m2, num_levels, num_points, _ = sampling_locations.shape
    if m2 != m or num_levels != len(shapes):
        raise ValueError(
            f"multi_scale_deformable_attention: sampling_locations {tuple(sampling_locations.shape)} "
            f"does not match value {tuple(value.shape)} with {len(shapes)} levels"
        )
    if sum(h * w for h, w in shapes) != s:
        raise ValueError(
            f"multi_scale_deformable_attention: spatial_shapes {shapes} cover "
            f"{sum(h * w for h, w in shapes)} positions, value has {s}"
        )
    value_per_level = value.split([h * w for h, w in shapes], dim=1)
    grids = 2 * sampling_locations - 1  # grid_sample wants [-1, 1]
    sampled = []
    for level, (h, w) in enumerate(shapes):
        # (N, H*W, M, D) -> (N*M, D, H, W)
        value_l = value_per_level[level].flatten(2).transpose(1, 2).reshape(n * m, d, h, w)
        # (N, Lq, M, P, 2) -> (N*M, Lq, P, 2)
        grid_l = grids[:, :, :, level].transpose(1, 2).flatten(0, 1)
        sampled.append(
            F.grid_sample(value_l, grid_l.to(value_l.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
        )  # (N*M, D, Lq, P)
    # (N, Lq, M, L, P) -> (N*M, 1, Lq, L*P)
    weights = attention_weights.transpose(1, 2).reshape(n * m, 1, lq, num_levels * num_points)
    out = (torch.stack(sampled, dim=-2).flatten(-2) * weights.to(value.dtype)).sum(-1)
    return out.view(n, m * d, lq).transpose(1, 2).contiguous()
