"""Hypersphere (von Mises-Fisher mean-shift) attention, the MS decoder's attention.

Per head: ``out = g(softmax(kappa * g(q) g(k)^T + mask) v)`` with ``g`` the L2
normalisation over the head's channels. One step of it moves each query (a cluster
centre) to the kernel-weighted mean of the keys it attends to, projected back onto
the unit sphere.
"""
from typing import Dict, Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from msm_plugin.utils.errors import UserInputError

from .sparse_attention import fixed_shift_ok, sparse_hypersphere_attention

CHUNK_KEYS = 16384  # keys per step of the chunked implementation


class AttentionImpl:
    """One implementation of hypersphere attention.

    ``__call__(q, k, v, kappa, attn_mask, unit_keys)`` computes the per-head sum (the
    arguments of ``hypersphere_attention``) and returns the per-head L2-normalised output;
    ``memory_projection`` says how the decoder's cross-attention turns the pixel memory into
    keys and values for it (see ``CrossAttentionLayer``). Every implementation gives the
    reference formula's result up to float rounding. Get one by name with
    ``get_attention_impl``.
    """

    name = ""

    def __call__(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, kappa: float, attn_mask: Optional[torch.Tensor],
        unit_keys: bool = False,
    ) -> torch.Tensor:
        raise NotImplementedError

    def memory_projection(self, *, kappa: float, dtype: torch.dtype, records: bool) -> str:
        """"straightforward", "folded" or "tiled" (``CrossAttentionLayer``); ``records``:
        autograd records the memory or the layer's parameters."""
        return "folded"

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class ReferenceAttention(AttentionImpl):
    """The plain formula: materialises the (B, heads, Q, K) weights; the cross-attention
    builds the memory and its position term the straightforward way."""

    name = "reference"

    def __call__(self, q, k, v, kappa, attn_mask, unit_keys=False):
        q = F.normalize(q, p=2.0, dim=-1)
        k = k if unit_keys else F.normalize(k, p=2.0, dim=-1)
        logits = kappa * torch.matmul(q, k.transpose(-2, -1))
        if attn_mask is not None:
            logits = logits.masked_fill(attn_mask, float("-inf"))
        weights = logits.softmax(dim=-1)
        return F.normalize(torch.matmul(weights, v), p=2.0, dim=-1)

    def memory_projection(self, *, kappa, dtype, records):
        return "straightforward"


class SDPAAttention(AttentionImpl):
    """softmax(kappa * g(q) g(k)^T) v is SDPA on the normalised q, k with scale=kappa; the
    fused kernels never hold the (B, heads, Q, K) weights."""

    name = "sdpa"

    def __call__(self, q, k, v, kappa, attn_mask, unit_keys=False):
        q = F.normalize(q, p=2.0, dim=-1)
        k = k if unit_keys else F.normalize(k, p=2.0, dim=-1)
        # SDPA's bool mask is True = attend, the opposite of ours
        keep = None if attn_mask is None else ~attn_mask
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=keep, scale=float(kappa))
        return F.normalize(out, p=2.0, dim=-1)


class ChunkedAttention(AttentionImpl):
    """Online softmax over key chunks: holds (B, heads, Q, CHUNK_KEYS) logits at a time."""

    name = "chunked"

    def __call__(self, q, k, v, kappa, attn_mask, unit_keys=False):
        q = F.normalize(q, p=2.0, dim=-1) * kappa
        n_keys = k.shape[-2]
        run_max = run_shift = run_sum = acc = None
        for start in range(0, n_keys, CHUNK_KEYS):
            stop = min(start + CHUNK_KEYS, n_keys)
            kc = k[..., start:stop, :]
            kc = kc if unit_keys else F.normalize(kc, p=2.0, dim=-1)
            logits = torch.matmul(q, kc.transpose(-2, -1))
            if attn_mask is not None:
                logits = logits.masked_fill(attn_mask[..., start:stop], float("-inf"))
            chunk_max = logits.amax(dim=-1, keepdim=True)
            new_max = chunk_max if run_max is None else torch.maximum(run_max, chunk_max)
            # a row masked in every chunk so far has max -inf: shift by 0 instead (its weights are 0)
            shift = torch.where(torch.isinf(new_max), torch.zeros_like(new_max), new_max)
            weights = torch.exp(logits - shift)
            part = torch.matmul(weights, v[..., start:stop, :])
            if acc is None:
                run_sum, acc = weights.sum(dim=-1, keepdim=True), part
            else:
                decay = torch.exp(run_shift - shift)
                run_sum = run_sum * decay + weights.sum(dim=-1, keepdim=True)
                acc = acc * decay + part
            run_max, run_shift = new_max, shift
        # the division by run_sum is a positive per-row scale: the L2 normalisation removes it,
        # except for a row with no key at all (NaN), which the decoder never passes
        return F.normalize(acc / run_sum, p=2.0, dim=-1)


class SparseAttention(SDPAAttention):
    """Skips hidden keys (sparse_attention.py) when there are some and nothing needs a
    graph; otherwise (no mask, a mask per head, autograd, a dtype or kappa the fixed shift
    does not fit) the fused kernel does the same sum. At inference the cross-attention runs
    tile by tile from the pixel features ("tiled")."""

    name = "sparse"

    def __call__(self, q, k, v, kappa, attn_mask, unit_keys=False):
        records = torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad)
        if attn_mask is None or attn_mask.shape[1] != 1 or records or not fixed_shift_ok(kappa, q.dtype):
            return super().__call__(q, k, v, kappa, attn_mask, unit_keys)
        hidden = attn_mask.expand(q.shape[0], 1, q.shape[2], k.shape[2])
        return sparse_hypersphere_attention(q, k, v, kappa, hidden, unit_keys)

    def memory_projection(self, *, kappa, dtype, records):
        return "tiled" if not records and fixed_shift_ok(kappa, dtype) else "folded"


# name -> implementation: the values of ``attention_impl`` / ``impl``. "sparse" is the
# default of the decoders.
ATTENTION_IMPLS: Dict[str, AttentionImpl] = {
    impl.name: impl for impl in (ReferenceAttention(), SDPAAttention(), ChunkedAttention(), SparseAttention())
}
DEFAULT_IMPL = "sparse"


def get_attention_impl(impl: Union[str, AttentionImpl]) -> AttentionImpl:
    """The implementation named ``impl`` (a key of ``ATTENTION_IMPLS``; an ``AttentionImpl``
    is returned as is). The one place an implementation name is checked."""
    if isinstance(impl, AttentionImpl):
        return impl
    try:
        return ATTENTION_IMPLS[impl]
    except (KeyError, TypeError):
        raise UserInputError(
            f"unknown attention_impl {impl!r}; valid: {', '.join(repr(n) for n in sorted(ATTENTION_IMPLS))}"
        ) from None


def hypersphere_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    kappa: float,
    attn_mask: Optional[torch.Tensor] = None,
    impl: Union[str, AttentionImpl] = DEFAULT_IMPL,
    unit_keys: bool = False,
) -> torch.Tensor:
    """Hypersphere attention of per-head queries, keys and values.

    Args:
        q: (B, heads, Q, d) queries.
        k: (B, heads, K, d) keys.
        v: (B, heads, K, d) values.
        kappa: concentration; the logits are ``kappa * cos(q, k)``.
        attn_mask: optional bool mask broadcastable to (B, heads, Q, K); True = masked
            (weight 0). A row must not be fully masked (its softmax would be NaN): the
            decoder unmasks such rows before calling.
        impl: an ``AttentionImpl`` or its name (``ATTENTION_IMPLS``): "sparse" (skips
            hidden keys, the default), "sdpa" (fused), "chunked" (online softmax over key
            chunks) or "reference" (materialises the weights).
        unit_keys: k is already L2-normalised per head (skips a copy of k).

    Returns:
        (B, heads, Q, d), unit L2 norm per head.
    """
    if q.dim() != 4 or k.dim() != 4 or v.dim() != 4:
        raise ValueError(
            f"hypersphere_attention: expected 4-D (B, heads, N, d) q/k/v, got shapes "
            f"{tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}"
        )
    if attn_mask is not None and attn_mask.dtype != torch.bool:
        raise TypeError(f"hypersphere_attention: attn_mask must be bool (True = masked), got {attn_mask.dtype}")
    return get_attention_impl(impl)(q, k, v, kappa, attn_mask, unit_keys)


class MeanShiftAttention(nn.Module):
    """Multi-head hypersphere attention with ``nn.MultiheadAttention``'s parameters.

    The parameter names and shapes (``in_proj_weight`` (3E, E), ``in_proj_bias`` (3E,),
    ``out_proj``) equal nn.MultiheadAttention's, so published checkpoints load as-is.
    Inputs are batch-first.

    Args:
        embed_dim: model width E.
        num_heads: heads; E must be divisible by it.
        kappa: concentration of the vMF kernel (30 in the published models).
        impl: an ``AttentionImpl`` or its name (``ATTENTION_IMPLS``: "sparse" skips hidden
            keys, "sdpa" fused, "chunked", "reference" materialises the weights); stored as
            the ``AttentionImpl``.
    """

    def __init__(self, *, embed_dim: int, num_heads: int, kappa: float = 30.0,
                 impl: Union[str, AttentionImpl] = DEFAULT_IMPL):
        super().__init__()
        if embed_dim % num_heads != 0:
            raise ValueError(f"MeanShiftAttention: embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.kappa = kappa
        self.impl = get_attention_impl(impl)
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def split_heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.embed_dim // self.num_heads).transpose(1, 2)

    def project_query(self, query: torch.Tensor) -> torch.Tensor:
        """query: (B, Q, E) -> per-head projected queries (B, heads, Q, E / heads)."""
        w_q = self.in_proj_weight[: self.embed_dim]
        b_q = self.in_proj_bias[: self.embed_dim]
        return self.split_heads(F.linear(query, w_q, b_q))

    def attend(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, attn_mask: Optional[torch.Tensor] = None,
        unit_keys: bool = False, out_dtype: Optional[torch.dtype] = None,
    ) -> torch.Tensor:
        """Attention of already projected per-head q (B, heads, Q, d), k, v (B, heads, K, d),
        then the output projection. attn_mask: bool (B, Q, K) or (B, heads, Q, K), True =
        masked; unit_keys: k is already L2-normalised per head; out_dtype: the dtype the
        attention's output is cast to before the output projection (None: as it comes).
        Returns (B, Q, E)."""
        if attn_mask is not None and attn_mask.dim() == 3:
            attn_mask = attn_mask[:, None]
        out = hypersphere_attention(q, k, v, self.kappa, attn_mask, impl=self.impl, unit_keys=unit_keys)
        return self.merge_heads(out if out_dtype is None else out.to(out_dtype))

    def merge_heads(self, out: torch.Tensor) -> torch.Tensor:
        """Per-head outputs (B, heads, Q, d) -> output projection of their concatenation (B, Q, E)."""
        b, _, n, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, self.embed_dim))

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        attn_mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """query: (B, Q, E); key, value: (B, K, E); attn_mask: bool (B, Q, K) (same for all
        heads) or (B, heads, Q, K), True = masked. Returns (B, Q, E)."""
        _, w_k, w_v = self.in_proj_weight.chunk(3)
        _, b_k, b_v = self.in_proj_bias.chunk(3)
        k = self.split_heads(F.linear(key, w_k, b_k))
        v = self.split_heads(F.linear(value, w_v, b_v))
        return self.attend(self.project_query(query), k, v, attn_mask)
