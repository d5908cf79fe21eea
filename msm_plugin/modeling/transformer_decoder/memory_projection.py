"""Cross-attention keys and values straight from the backbone features (exact identities).

The decoder's memory is ``input_proj(F) + level_embed`` and its keys add the sine position
encoding ``P``, so per pixel (row vectors)

    K = F (W_k W_in)^T + P W_k^T + (W_k (b_in + l) + b_k)
    V = F (W_v W_in)^T +           (W_v (b_in + l) + b_v)

Folding ``input_proj`` (W_in: C x C_in) into the projections costs M x C_in x C per
projection instead of M x C x C, and never builds the (B, M, C) memory or position maps.
``P`` is separable, ``[pos_y(y), pos_x(x)]``, so ``P W_k^T = A[y] + B[x]`` with A (H, C) and
B (W, C): (H + W) x C/2 x C multiply-adds instead of M x C x C. Both terms are recomputed
from the current weights on every call, so there is no weight-dependent cache to go stale.
"""
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..position_encoding import PositionEmbeddingSine
from .sparse_attention import tiled_features


def separable_position_tables(
    pe_layer: PositionEmbeddingSine, size: Tuple[int, int], device: torch.device
) -> Tuple[torch.Tensor, torch.Tensor]:
    """The y and x halves of ``pe_layer``'s encoding of an (H, W) map without padding.

    Returns pos_y (H, C/2) and pos_x (W, C/2), equal to ``pe_layer(x)[0, :C/2, :, 0].T``
    and ``pe_layer(x)[0, C/2:, 0, :].T`` (the same arithmetic, on H x 1 and 1 x W maps).
    """
    h, w = size
    half = pe_layer.num_pos_feats
    pos_y = pe_layer(torch.empty((1, 1, h, 1), device=device))[0, :half, :, 0].t()
    pos_x = pe_layer(torch.empty((1, 1, 1, w), device=device))[0, half:, 0, :].t()
    return pos_y, pos_x


def _input_proj_params(input_proj: nn.Module, in_channels: int, embed_dim: int):
    """(W_in (C, C_in), b_in (C,)) of a 1x1 conv, or (None, None) for the identity."""
    if isinstance(input_proj, nn.Identity):
        if in_channels != embed_dim:
            raise ValueError(f"folded_key_value: identity input_proj needs {embed_dim} channels, got {in_channels}")
        return None, None
    if not isinstance(input_proj, nn.Conv2d) or input_proj.kernel_size != (1, 1) or input_proj.groups != 1:
        raise TypeError(f"folded_key_value: input_proj must be a 1x1 nn.Conv2d or nn.Identity, got {input_proj}")
    bias = input_proj.bias if input_proj.bias is not None else torch.zeros_like(input_proj.weight[:, 0, 0, 0])
    return input_proj.weight[:, :, 0, 0], bias


def folded_projections(
    *, input_proj: nn.Module, level_embed: torch.Tensor, in_channels: int, in_proj_weight: torch.Tensor,
    in_proj_bias: torch.Tensor,
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The key and value projections of the features before input_proj.

    Returns w_k (C, C_in) = W_k W_in, bias_k (C,) = W_k (b_in + l) + b_k, and w_v, bias_v
    likewise: ``K = F w_k^T + bias_k + P W_k^T`` and ``V = F w_v^T + bias_v`` per pixel.
    """
    embed_dim = in_proj_weight.shape[1]
    w_in, b_in = _input_proj_params(input_proj, in_channels, embed_dim)
    _, w_k, w_v = in_proj_weight.chunk(3)
    _, b_k, b_v = in_proj_bias.chunk(3)
    offset = level_embed if b_in is None else b_in + level_embed
    bias_k = torch.addmv(b_k, w_k, offset)
    bias_v = torch.addmv(b_v, w_v, offset)
    if w_in is not None:
        return w_k @ w_in, bias_k, w_v @ w_in, bias_v
    return w_k, bias_k, w_v, bias_v


def position_terms(
    pos_y: torch.Tensor, pos_x: torch.Tensor, in_proj_weight: torch.Tensor, dtype: torch.dtype
) -> Tuple[torch.Tensor, torch.Tensor]:
    """``P W_k^T = A[y] + B[x]``: A = pos_y W_k[:, :C/2]^T (H, C), B = pos_x W_k[:, C/2:]^T (W, C)."""
    embed_dim = in_proj_weight.shape[1]
    half = embed_dim // 2
    w_k = in_proj_weight[embed_dim:2 * embed_dim].to(dtype)
    return pos_y.to(dtype) @ w_k[:, :half].t(), pos_x.to(dtype) @ w_k[:, half:].t()


def folded_key_value(
    *,
    feats: torch.Tensor,
    input_proj: nn.Module,
    level_embed: torch.Tensor,
    pos_y: torch.Tensor,
    pos_x: torch.Tensor,
    in_proj_weight: torch.Tensor,
    in_proj_bias: torch.Tensor,
    compute_dtype: Optional[torch.dtype] = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Keys and values of a cross-attention over one feature level.

    Equal (up to float rounding) to ``F.linear(memory + pos, W_k, b_k)`` and
    ``F.linear(memory, W_v, b_v)`` with ``memory = input_proj(feats) + level_embed`` and
    ``pos`` the sine encoding, both flattened to (B, H*W, C).

    Args:
        feats: (B, C_in, H, W) features before input_proj.
        input_proj: 1x1 ``nn.Conv2d`` (C_in -> C) or ``nn.Identity``.
        level_embed: (C,) this level's embedding.
        pos_y, pos_x: (H, C/2), (W, C/2) from ``separable_position_tables``.
        in_proj_weight: (3C, C) packed q/k/v projection (nn.MultiheadAttention layout).
        in_proj_bias: (3C,).
        compute_dtype: the dtype of the projections and of k, v (None: the features').

    Returns:
        k, v: (B, H*W, C) each.
    """
    b, c_in, h, w = feats.shape
    embed_dim = in_proj_weight.shape[1]
    half = embed_dim // 2
    if pos_y.shape != (h, half) or pos_x.shape != (w, half):
        raise ValueError(
            f"folded_key_value: position tables {tuple(pos_y.shape)}, {tuple(pos_x.shape)} do not fit a "
            f"{h}x{w} map of width {embed_dim}"
        )
    w_k_in, bias_k, w_v_in, bias_v = folded_projections(
        input_proj=input_proj, level_embed=level_embed, in_channels=c_in, in_proj_weight=in_proj_weight,
        in_proj_bias=in_proj_bias,
    )
    flat = feats.flatten(2).transpose(1, 2)  # (B, M, C_in), a view
    if compute_dtype is not None and compute_dtype != flat.dtype:
        flat, w_k_in, bias_k = flat.to(compute_dtype), w_k_in.to(compute_dtype), bias_k.to(compute_dtype)
        w_v_in, bias_v = w_v_in.to(compute_dtype), bias_v.to(compute_dtype)
    k = F.linear(flat, w_k_in, bias_k)
    v = F.linear(flat, w_v_in, bias_v)
    pos_y_term, pos_x_term = position_terms(pos_y, pos_x, in_proj_weight, k.dtype)
    grid = k.view(b, h, w, embed_dim)
    grid.add_(pos_y_term[:, None, :]).add_(pos_x_term[None, :, :])
    return k, v


@dataclass
class PixelMemory:
    """One feature level as the cross-attention memory, before any projection.

    The memory is ``input_proj(feats) + level_embed`` and its keys add the sine encoding
    ``pe_layer`` of the (H, W) grid. A ``CrossAttentionLayer`` decides how to turn it into
    keys and values (straightforwardly, folded, or tile by tile); what it derives is cached
    here for the other layers over the same level in the same forward pass.

    Args:
        feats: (B, C_in, H, W) features of the level.
        input_proj: the level's 1x1 conv (or identity) to the model width.
        level_embed: (C,) the level's embedding.
        pe_layer: the position encoding.
    """

    feats: torch.Tensor
    input_proj: nn.Module
    level_embed: torch.Tensor
    pe_layer: PositionEmbeddingSine
    cache: Dict[object, object] = field(default_factory=dict, repr=False)

    @property
    def size(self) -> Tuple[int, int]:
        return tuple(self.feats.shape[-2:])

    def _cached(self, key, make):
        if key not in self.cache:
            self.cache[key] = make()
        return self.cache[key]

    def memory_and_pos(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """The straightforward (B, H*W, C) memory and position maps."""

        def make():
            pos = self.pe_layer(self.feats).to(self.feats.dtype).flatten(2).transpose(1, 2)
            proj = self.input_proj(self.feats).flatten(2) + self.level_embed[None, :, None]
            return proj.transpose(1, 2), pos

        return self._cached("memory_and_pos", make)

    def position_tables(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """pos_y (H, C/2), pos_x (W, C/2) (see ``separable_position_tables``)."""
        return self._cached("tables", lambda: separable_position_tables(self.pe_layer, self.size, self.feats.device))

    def folded_key_value(self, in_proj_weight: torch.Tensor, in_proj_bias: torch.Tensor,
                         compute_dtype: Optional[torch.dtype] = None):
        """(B, H*W, C) keys and values by ``folded_key_value`` (not cached: per layer), in
        ``compute_dtype`` (None: the features' dtype)."""
        pos_y, pos_x = self.position_tables()
        return folded_key_value(
            feats=self.feats, input_proj=self.input_proj, level_embed=self.level_embed, pos_y=pos_y, pos_x=pos_x,
            in_proj_weight=in_proj_weight, in_proj_bias=in_proj_bias, compute_dtype=compute_dtype,
        )

    def tiles(self, tile: Tuple[int, int], dtype: Optional[torch.dtype] = None) -> torch.Tensor:
        """The features cut into tiles (see ``sparse_attention.tiled_features``), in
        ``dtype`` (None: the features' dtype); each dtype is made once per forward pass."""
        if dtype is None or dtype == self.feats.dtype:
            return self._cached(("tiles", tile), lambda: tiled_features(self.feats, tile))
        return self._cached(("tiles", tile, dtype), lambda: self.tiles(tile).to(dtype))
