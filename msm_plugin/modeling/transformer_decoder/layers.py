"""Per-layer blocks shared by the MS decoder and the masked-attention decoder.

All blocks are post-norm (residual, then LayerNorm), batch-first, dropout-free (the
published models use dropout 0). Attribute names follow the published checkpoints:
``meanshift_attn`` (hypersphere cross-attention) / ``multihead_attn`` (standard, as in
Mask2Former), ``self_attn``, ``norm``, ``linear1``, ``linear2``, ``layers``.
"""
from typing import Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from .hypersphere_attention import DEFAULT_IMPL, AttentionImpl, MeanShiftAttention, get_attention_impl
from .memory_projection import PixelMemory, folded_projections, position_terms
from .sparse_attention import TILE_SHAPE, sparse_cross_attention


def _with_pos(x: torch.Tensor, pos: Optional[torch.Tensor]) -> torch.Tensor:
    return x if pos is None else x + pos


def _xavier_(module: nn.Module) -> None:
    for p in module.parameters():
        if p.dim() > 1:
            nn.init.xavier_uniform_(p)


def _make_attention(d_model: int, nhead: int, hypersphere: bool, kappa: float, impl: AttentionImpl) -> nn.Module:
    if hypersphere:
        return MeanShiftAttention(embed_dim=d_model, num_heads=nhead, kappa=kappa, impl=impl)
    return nn.MultiheadAttention(d_model, nhead, dropout=0.0, batch_first=True)


def _attend(attn: nn.Module, q, k, v, mask: Optional[torch.Tensor]) -> torch.Tensor:
    """Batch-first call of either attention; ``mask``: bool (B, Q, K), True = masked."""
    if isinstance(attn, MeanShiftAttention):
        return attn(q, k, v, attn_mask=mask)
    if mask is not None:
        # nn.MultiheadAttention wants (B * heads, Q, K), batch-major.
        mask = mask.repeat_interleave(attn.num_heads, dim=0)
    return attn(q, k, v, attn_mask=mask, need_weights=False)[0]


def hidden_from_logits(mask_logits: torch.Tensor, straightforward: bool) -> torch.Tensor:
    """(B, Q, H, W) mask logits -> (B, Q, H, W) bool, True = hidden: sigmoid < 0.5 (the
    published form) or, equivalently, logit < 0; a query hiding every key hides none."""
    logits = mask_logits.detach()
    hidden = logits.sigmoid() < 0.5 if straightforward else logits < 0
    # & ~all rather than masked_fill(..., False): the ONNX tracer has no bool-valued masked_fill
    return hidden & ~hidden.flatten(2).all(-1)[:, :, None, None]


class CrossAttentionLayer(nn.Module):
    """Queries attend to the memory (pixel features): ``norm(tgt + attn(tgt + qpos, mem + pos, mem))``,
    masked by the previous prediction.

    The attention implementation decides how to turn the memory (the features before
    ``input_proj``, see ``PixelMemory``) into keys and values
    (``AttentionImpl.memory_projection``); every way gives the same result up to float
    rounding (``projection_for`` names the one taken):
      - "straightforward": build ``mem = input_proj(F) + level_embed`` and ``pos``, project
        both (standard attention, ``attention_impl="reference"``);
      - "folded": keys and values from ``F`` with input_proj and the position term folded
        into the projections (``folded_key_value``), then fused or chunked attention
        ("sdpa", "chunked"; "sparse" when autograd records);
      - "tiled": "sparse" at inference: tile by tile from ``F``, skipping the keys a query
        cannot see and the tiles no query sees (``sparse_cross_attention``).

    Args:
        d_model: width C.
        nhead: heads.
        hypersphere: hypersphere (mean-shift) attention, stored as ``meanshift_attn``;
            else standard attention, stored as ``multihead_attn``.
        kappa: hypersphere concentration.
        attention_impl: the hypersphere attention's ``AttentionImpl`` or its name.
    """

    def __init__(self, *, d_model: int, nhead: int, hypersphere: bool = True, kappa: float = 30.0,
                 attention_impl: Union[str, AttentionImpl] = DEFAULT_IMPL):
        super().__init__()
        attn = _make_attention(d_model, nhead, hypersphere, kappa, get_attention_impl(attention_impl))
        if hypersphere:
            self.meanshift_attn = attn
        else:
            self.multihead_attn = attn
        self.norm = nn.LayerNorm(d_model)
        _xavier_(self)

    def projection_for(self, memory: PixelMemory) -> str:
        """"straightforward", "folded" or "tiled": how ``forward`` projects ``memory`` now."""
        if not hasattr(self, "meanshift_attn"):
            return "straightforward"
        attn = self.meanshift_attn
        records = torch.is_grad_enabled() and (
            memory.feats.requires_grad or any(p.requires_grad for p in self.parameters())
            or memory.level_embed.requires_grad or any(p.requires_grad for p in memory.input_proj.parameters())
        )
        return attn.impl.memory_projection(kappa=attn.kappa, dtype=memory.feats.dtype, records=records)

    def forward(
        self,
        tgt: torch.Tensor,
        memory: PixelMemory,
        mask_logits: Optional[torch.Tensor] = None,
        query_pos: Optional[torch.Tensor] = None,
        compute_dtype: Optional[torch.dtype] = None,
    ) -> torch.Tensor:
        """tgt, query_pos: (B, Q, C); memory: the level's features (B, C_in, H, W) and how
        they become the memory; mask_logits: (B, Q, H, W), the previous prediction at this
        level, or None (no mask): a key is hidden from a query where its logit is negative
        (sigmoid < 0.5), and a query that would see no key sees them all (Mask2Former);
        compute_dtype: the dtype of the pixel-sized work (key and value projections, scores,
        weighted sums), e.g. bfloat16; None: the inputs' dtype. The query-sized math (query
        projection, output projection, LayerNorm) stays in the inputs' dtype, and so does
        the result. The straightforward path ignores it. Returns (B, Q, C)."""
        query = _with_pos(tgt, query_pos)
        path = self.projection_for(memory)
        if path == "tiled":
            attn = self.meanshift_attn
            out = self._tiled(attn.project_query(query), memory, mask_logits, compute_dtype)
            return self.norm(tgt + attn.merge_heads(out))
        hidden = None if mask_logits is None else hidden_from_logits(mask_logits, path == "straightforward")
        if path == "straightforward":
            attn = self.meanshift_attn if hasattr(self, "meanshift_attn") else self.multihead_attn
            src, pos = memory.memory_and_pos()
            out = _attend(attn, query, src + pos, src, None if hidden is None else hidden.flatten(2))
            return self.norm(tgt + out)
        attn = self.meanshift_attn
        q = attn.project_query(query)
        key, value = memory.folded_key_value(attn.in_proj_weight, attn.in_proj_bias, compute_dtype)
        k = attn.split_heads(key)
        unit_keys = not (torch.is_grad_enabled() and k.requires_grad)
        if unit_keys:
            # inference: normalise the (large) keys in place instead of in a copy
            k.div_(torch.linalg.vector_norm(k, dim=-1, keepdim=True).clamp_min_(1e-12))
        mask = None if hidden is None else hidden.flatten(2)
        out = attn.attend(q.to(k.dtype), k, attn.split_heads(value), mask, unit_keys=unit_keys, out_dtype=q.dtype)
        return self.norm(tgt + out)

    def _tiled(self, q: torch.Tensor, memory: PixelMemory, mask_logits: Optional[torch.Tensor],
               compute_dtype: Optional[torch.dtype] = None) -> torch.Tensor:
        attn = self.meanshift_attn
        feats = memory.feats
        b, c_in, h, w = feats.shape
        tile = (min(TILE_SHAPE[0], h), min(TILE_SHAPE[1], w))
        w_k, bias_k, w_v, bias_v = folded_projections(
            input_proj=memory.input_proj, level_embed=memory.level_embed, in_channels=c_in,
            in_proj_weight=attn.in_proj_weight, in_proj_bias=attn.in_proj_bias,
        )
        pos_y, pos_x = memory.position_tables()
        pos_y_term, pos_x_term = position_terms(pos_y, pos_x, attn.in_proj_weight, feats.dtype)
        return sparse_cross_attention(
            qs=F.normalize(q, p=2.0, dim=-1) * attn.kappa, tiles=memory.tiles(tile, compute_dtype), size=(h, w),
            mask_logits=mask_logits, kappa=attn.kappa, w_k=w_k, pos_y_term=pos_y_term + bias_k,
            pos_x_term=pos_x_term, w_v=w_v, bias_v=bias_v, tile=tile, compute_dtype=compute_dtype,
        )


class SelfAttentionLayer(nn.Module):
    """Queries attend to each other: ``norm(tgt + attn(tgt + qpos, tgt + qpos, tgt))``.

    Args:
        d_model: width C.
        nhead: heads.
        hypersphere: hypersphere (mean-shift) attention instead of the standard one;
            either way stored as ``self_attn``.
        kappa: hypersphere concentration.
        attention_impl: the hypersphere attention's ``AttentionImpl`` or its name.
    """

    def __init__(self, *, d_model: int, nhead: int, hypersphere: bool = True, kappa: float = 30.0,
                 attention_impl: Union[str, AttentionImpl] = DEFAULT_IMPL):
        super().__init__()
        self.self_attn = _make_attention(d_model, nhead, hypersphere, kappa, get_attention_impl(attention_impl))
        self.norm = nn.LayerNorm(d_model)
        _xavier_(self)

    def forward(self, tgt: torch.Tensor, query_pos: Optional[torch.Tensor] = None) -> torch.Tensor:
        """tgt, query_pos: (B, Q, C). Returns (B, Q, C)."""
        q = k = _with_pos(tgt, query_pos)
        return self.norm(tgt + _attend(self.self_attn, q, k, tgt, None))


class FFNLayer(nn.Module):
    """``norm(x + linear2(relu(linear1(x))))``.

    Args:
        d_model: width C.
        dim_feedforward: hidden width.
    """

    def __init__(self, *, d_model: int, dim_feedforward: int = 2048):
        super().__init__()
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm = nn.LayerNorm(d_model)
        _xavier_(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, Q, C). Returns (B, Q, C)."""
        return self.norm(x + self.linear2(F.relu(self.linear1(x))))


class MLP(nn.Module):
    """``num_layers`` linear layers with ReLU between them (none after the last).

    Args:
        input_dim, hidden_dim, output_dim: widths.
        num_layers: number of linear layers (stored as ``layers.0`` ...).
    """

    def __init__(self, *, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int):
        super().__init__()
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        dims_out = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(dims_in, dims_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., input_dim). Returns (..., output_dim)."""
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x
