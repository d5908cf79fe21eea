"""Hypersphere attention and the MS / masked transformer decoders."""
import math

import pytest
import torch
import torch.nn.functional as F

from msm_plugin.modeling.transformer_decoder import (
    ATTENTION_IMPLS,
    MaskedDecoder,
    MeanShiftAttention,
    MSDecoder,
    hypersphere_attention,
)
from msm_plugin.modeling.transformer_decoder.layers import hidden_from_logits
from msm_plugin.registry import build_transformer_decoder
from helpers.tolerance import assert_close_scaled, scaled_error


SMALL = dict(in_channels=8, hidden_dim=16, num_queries=5, nheads=2, dim_feedforward=32, num_layers=3, mask_dim=12)


def _decoder(cls=MSDecoder, **kw):
    torch.manual_seed(0)
    return cls(**{**SMALL, **kw}).eval()


# ------------------------------------------------------------------ hypersphere attention
def test_hypersphere_attention_matches_formula_on_hand_made_vectors():
    # one batch, one head, d = 2; the query points along x
    q = torch.tensor([[[[2.0, 0.0]]]])
    k = torch.tensor([[[[1.0, 0.0], [0.0, 3.0], [-1.0, 1.0]]]])
    v = torch.tensor([[[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]]])
    kappa = 2.0
    cos = torch.tensor([1.0, 0.0, -1 / math.sqrt(2)])
    w = torch.exp(kappa * cos) / torch.exp(kappa * cos).sum()
    mean = (w[:, None] * v[0, 0]).sum(0)
    expected = mean / mean.norm()
    out = hypersphere_attention(q, k, v, kappa)
    assert out.shape == (1, 1, 1, 2)
    assert_close_scaled(out[0, 0, 0], expected, 1e-5)


def test_hypersphere_attention_output_is_unit_norm_per_head():
    torch.manual_seed(0)
    q, k, v = torch.randn(2, 3, 4, 5), torch.randn(2, 3, 7, 5), torch.randn(2, 3, 7, 5) * 10
    out = hypersphere_attention(q, k, v, 30.0)
    assert_close_scaled(out.norm(dim=-1), torch.ones(2, 3, 4), 1e-5)


def test_kappa_scales_the_logits_and_not_the_norms_of_q_k():
    torch.manual_seed(0)
    q, k = torch.randn(1, 1, 1, 4), torch.randn(1, 1, 6, 4)
    v = torch.eye(6)[None, None]  # one-hot values: the output is the normalised weights
    cos = F.normalize(q, dim=-1) @ F.normalize(k, dim=-1).transpose(-2, -1)
    for kappa in (1.0, 5.0, 30.0):
        out = hypersphere_attention(q * 7.0, k * 0.1, v, kappa)  # scales of q, k do not matter
        expected = F.normalize(torch.softmax(kappa * cos, dim=-1), dim=-1)
        assert_close_scaled(out, expected, 1e-5)  # kappa 30 logits: 30 x float32 rounding


def test_masked_entries_get_zero_weight():
    torch.manual_seed(0)
    q, k = torch.randn(1, 1, 2, 3), torch.randn(1, 1, 4, 3)
    v = torch.eye(4)[None, None]
    mask = torch.tensor([[False, True, False, True], [True, True, True, False]])[None, None]
    out = hypersphere_attention(q, k, v, 30.0, attn_mask=mask)
    assert torch.all(out[0, 0][mask[0, 0]] == 0)
    assert torch.all(out[0, 0][~mask[0, 0]] > 0)
    assert_close_scaled(out[0, 0, 1], torch.tensor([0.0, 0.0, 0.0, 1.0]), 1e-5)


def test_attention_rejects_bad_arguments():
    x = torch.randn(1, 1, 2, 3)
    with pytest.raises(ValueError, match="unknown attention_impl .nope."):
        hypersphere_attention(x, x, x, 1.0, impl="nope")
    with pytest.raises(TypeError, match="bool"):
        hypersphere_attention(x, x, x, 1.0, attn_mask=torch.zeros(1, 1, 2, 2))
    with pytest.raises(ValueError, match="4-D"):
        hypersphere_attention(x[0], x[0], x[0], 1.0)
    assert "reference" in ATTENTION_IMPLS


def test_mean_shift_attention_module_has_multihead_attention_parameters():
    torch.manual_seed(0)
    msa = MeanShiftAttention(embed_dim=8, num_heads=2, kappa=30.0)
    mha = torch.nn.MultiheadAttention(8, 2)
    assert {k: v.shape for k, v in msa.state_dict().items()} == {k: v.shape for k, v in mha.state_dict().items()}
    # per-head computation by hand
    q, kv = torch.randn(3, 4, 8), torch.randn(3, 6, 8)
    wq, wk, wv = msa.in_proj_weight.chunk(3)
    bq, bk, bv = msa.in_proj_bias.chunk(3)
    heads = []
    for h in range(2):
        s = slice(4 * h, 4 * h + 4)
        qh = F.linear(q, wq[s], bq[s])
        kh = F.linear(kv, wk[s], bk[s])
        vh = F.linear(kv, wv[s], bv[s])
        w = torch.softmax(30.0 * F.normalize(qh, dim=-1) @ F.normalize(kh, dim=-1).transpose(1, 2), dim=-1)
        heads.append(F.normalize(w @ vh, dim=-1))
    expected = msa.out_proj(torch.cat(heads, dim=-1))
    assert_close_scaled(msa(q, kv, kv), expected, 1e-5)


# ------------------------------------------------------------------ decoders
@pytest.mark.parametrize("name", ["MSDecoder", "MaskedDecoder"])
def test_decoder_output_shapes(name):
    torch.manual_seed(0)
    dec = build_transformer_decoder(name=name, **SMALL, num_feature_levels=1).eval()
    out = dec([torch.randn(2, 8, 6, 7)], torch.randn(2, 12, 6, 7))
    assert out["pred_logits"].shape == (2, 5, 3)
    assert out["pred_masks"].shape == (2, 5, 6, 7)
    assert len(out["aux_outputs"]) == 3  # M0 + layers 1..2
    for aux in out["aux_outputs"]:
        assert aux["pred_logits"].shape == (2, 5, 3) and aux["pred_masks"].shape == (2, 5, 6, 7)
    assert all(torch.isfinite(t).all() for t in (out["pred_logits"], out["pred_masks"]))


def _queries_seen_by_heads(dec, x, mask_features):
    seen = []
    hook = dec.decoder_norm.register_forward_pre_hook(lambda m, inp: seen.append(inp[0].detach()))
    dec(x, mask_features)
    hook.remove()
    return seen  # M0 queries, then the queries after each layer


def test_ms_decoder_queries_are_unit_vectors_after_each_layer():
    dec = _decoder()
    seen = _queries_seen_by_heads(dec, [torch.randn(1, 8, 5, 5)], torch.randn(1, 12, 5, 5))
    assert len(seen) == 4
    for q in seen[1:]:
        assert_close_scaled(q.norm(dim=-1), torch.ones(1, 5), 1e-5)
    masked = _decoder(MaskedDecoder)
    seen = _queries_seen_by_heads(masked, [torch.randn(1, 8, 5, 5)], torch.randn(1, 12, 5, 5))
    assert scaled_error(seen[-1].norm(dim=-1), torch.ones(1, 5)) > 1e-2


def test_ms_decoder_uses_hypersphere_attention_and_masked_decoder_does_not():
    ms, masked = _decoder(), _decoder(MaskedDecoder)
    assert isinstance(ms.transformer_cross_attention_layers[0].meanshift_attn, MeanShiftAttention)
    assert isinstance(ms.transformer_self_attention_layers[0].self_attn, MeanShiftAttention)
    assert isinstance(masked.transformer_cross_attention_layers[0].multihead_attn, torch.nn.MultiheadAttention)
    assert isinstance(masked.transformer_self_attention_layers[0].self_attn, torch.nn.MultiheadAttention)
    with pytest.raises(TypeError, match="fixed to False"):
        MaskedDecoder(**SMALL, block_norm=True)


def _all_masked(dec):
    # mask logits = -1 everywhere: every attention row would be fully masked
    with torch.no_grad():
        dec.mask_embed.layers[2].weight.zero_()
        dec.mask_embed.layers[2].bias.fill_(-1.0 / 12)
    return dec


@pytest.mark.parametrize("cls", [MSDecoder, MaskedDecoder])
def test_fully_masked_rows_are_unmasked(cls):
    x, mf = [torch.randn(1, 8, 4, 4)], torch.ones(1, 12, 4, 4)
    masked = _all_masked(_decoder(cls))
    free = _all_masked(_decoder(cls, use_attention_mask=False))
    out, ref = masked(x, mf), free(x, mf)
    assert torch.isfinite(out["pred_logits"]).all()
    assert_close_scaled(out["pred_logits"], ref["pred_logits"], 1e-5)


def test_attention_mask_comes_from_the_previous_prediction():
    dec = _decoder(num_layers=1)
    x, mf = [torch.randn(1, 8, 4, 4)], torch.randn(1, 12, 8, 8)
    seen = {}
    layer = dec.transformer_cross_attention_layers[0]
    hook = layer.register_forward_pre_hook(lambda m, a, kw: seen.update(kw), with_kwargs=True)
    out = dec(x, mf)
    hook.remove()
    m0 = out["aux_outputs"][0]["pred_masks"]
    resized = F.interpolate(m0, size=(4, 4), mode="bilinear", align_corners=False)
    assert torch.equal(seen["mask_logits"], resized)
    # the layer hides keys where sigmoid < 0.5 (or logit < 0), none from a query hiding all
    expected = resized.sigmoid() < 0.5
    expected[expected.flatten(2).all(-1)] = False
    for straightforward in (True, False):
        assert torch.equal(hidden_from_logits(resized, straightforward), expected)


def test_round_robin_over_feature_levels():
    dec = _decoder(num_layers=5, num_feature_levels=3)
    sizes = [(2, 3), (4, 5), (6, 7)]
    x = [torch.randn(1, 8, h, w) for h, w in sizes]
    seen = []
    hooks = [
        layer.register_forward_pre_hook(lambda m, a: seen.append(a[1].feats.shape[-2:].numel()))
        for layer in dec.transformer_cross_attention_layers
    ]
    out = dec(x, torch.randn(1, 12, 12, 14))
    for h in hooks:
        h.remove()
    assert seen == [6, 20, 42, 6, 20]
    assert out["pred_masks"].shape == (1, 5, 12, 14)
    with pytest.raises(ValueError, match="3 feature level"):
        dec(x[:2], torch.randn(1, 12, 12, 14))


def test_decoder_parameter_names_follow_the_published_layout():
    keys = set(_decoder(num_feature_levels=3).state_dict())
    for k in [
        "transformer_cross_attention_layers.2.meanshift_attn.in_proj_weight",
        "transformer_cross_attention_layers.0.meanshift_attn.out_proj.bias",
        "transformer_self_attention_layers.1.self_attn.in_proj_bias",
        "transformer_ffn_layers.0.linear1.weight", "transformer_ffn_layers.0.norm.bias",
        "decoder_norm.weight", "query_feat.weight", "query_embed.weight", "level_embed.weight",
        "input_proj.2.weight", "class_embed.bias", "mask_embed.layers.2.weight",
    ]:
        assert k in keys, k
