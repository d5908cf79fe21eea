"""The fast hypersphere attention implementations equal the reference formula."""
import importlib

import pytest
import torch

from msm_plugin.modeling.transformer_decoder import ATTENTION_IMPLS, MeanShiftAttention, hypersphere_attention
from helpers.tolerance import assert_close_scaled

# the module (the package re-exports a function of the same name)
ha = importlib.import_module("msm_plugin.modeling.transformer_decoder.hypersphere_attention")

FAST = [name for name in ATTENTION_IMPLS if name != "reference"]
# kappa 30 logits amplify the dtype's rounding ~30x
RTOL = {torch.float32: 1e-5, torch.float64: 1e-12}


def _inputs(b=2, heads=4, q=5, k=37, d=8, seed=0, masked=True):
    g = torch.Generator().manual_seed(seed)
    qt = torch.randn(b, heads, q, d, generator=g, dtype=torch.float64)
    kt = torch.randn(b, heads, k, d, generator=g, dtype=torch.float64)
    vt = torch.randn(b, heads, k, d, generator=g, dtype=torch.float64)
    mask = None
    if masked:
        mask = torch.rand(b, 1, q, k, generator=g) < 0.6
        mask[0, 0, 1] = True  # a fully masked row, unmasked the way the decoder does it
        mask = mask.masked_fill(mask.all(dim=-1, keepdim=True), False)
        mask[1, 0, 2, :-1], mask[1, 0, 2, -1] = True, False  # one key only, in the last chunk
    return qt, kt, vt, mask


def test_default_is_a_fast_impl():
    assert ha.DEFAULT_IMPL in FAST
    assert MeanShiftAttention(embed_dim=8, num_heads=2).impl is ha.ATTENTION_IMPLS[ha.DEFAULT_IMPL]


@pytest.mark.parametrize("impl", FAST)
@pytest.mark.parametrize("masked", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_impl_equals_reference(impl, masked, dtype, monkeypatch):
    monkeypatch.setattr(ha, "CHUNK_KEYS", 8)  # several chunks, the last one short
    q, k, v, mask = (t if t is None or t.dtype == torch.bool else t.to(dtype) for t in _inputs(masked=masked))
    ref = hypersphere_attention(q, k, v, 30.0, mask, impl="reference")
    out = hypersphere_attention(q, k, v, 30.0, mask, impl=impl)
    assert out.shape == ref.shape and out.dtype == ref.dtype
    assert_close_scaled(out, ref, RTOL[dtype])
    assert_close_scaled(out.norm(dim=-1), torch.ones(out.shape[:-1], dtype=dtype), RTOL[dtype])


@pytest.mark.parametrize("impl", FAST)
def test_impl_gradients_equal_reference(impl, monkeypatch):
    monkeypatch.setattr(ha, "CHUNK_KEYS", 8)
    q, k, v, mask = _inputs(k=29)
    grads = {}
    for name in ("reference", impl):
        leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
        out = hypersphere_attention(*leaves, 30.0, mask, impl=name)
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        grads[name] = [t.grad for t in leaves]
    for g_ref, g_fast in zip(grads["reference"], grads[impl]):
        assert_close_scaled(g_fast, g_ref, RTOL[torch.float64])


def test_sdpa_mask_polarity():
    # our True = masked; a key masked for a query must not move it
    q, k, v, _ = _inputs(b=1, heads=1, q=1, k=3, d=4, masked=False)
    mask = torch.tensor([[[[False, True, True]]]])
    out = hypersphere_attention(q, k, v, 30.0, mask, impl="sdpa")
    assert_close_scaled(out[0, 0, 0], torch.nn.functional.normalize(v[0, 0, 0], dim=-1), RTOL[torch.float64])


@pytest.mark.parametrize("impl", FAST)
def test_module_impls_agree(impl):
    torch.manual_seed(0)
    fast = MeanShiftAttention(embed_dim=16, num_heads=4, impl=impl)
    ref = MeanShiftAttention(embed_dim=16, num_heads=4, impl="reference")
    ref.load_state_dict(fast.state_dict())
    query, memory = torch.randn(2, 6, 16), torch.randn(2, 40, 16)
    mask = torch.rand(2, 6, 40) < 0.5
    mask = mask.masked_fill(mask.all(-1, keepdim=True), False)
    assert_close_scaled(fast(query, memory, memory, mask), ref(query, memory, memory, mask), RTOL[torch.float32])


def test_unknown_impl_is_rejected():
    with pytest.raises(ValueError, match="unknown attention_impl 'fast'"):
        MeanShiftAttention(embed_dim=8, num_heads=2, impl="fast")
