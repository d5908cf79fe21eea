"""The decoder's exact rewrites (folded projections, separable position term, logit
thresholds) equal the straightforward form, with gradients, and nothing goes stale."""
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.modeling.position_encoding import PositionEmbeddingSine
from msm_plugin.modeling.transformer_decoder import MaskedDecoder, MSDecoder
from msm_plugin.modeling.transformer_decoder.memory_projection import (
    PixelMemory,
    folded_key_value,
    separable_position_tables,
)
from helpers.tolerance import assert_close_scaled

C = 16
ROOT = Path(__file__).resolve().parents[3]


def _straightforward_kv(feats, input_proj, level_embed, pe_layer, w, b):
    memory = (input_proj(feats).flatten(2) + level_embed[None, :, None]).transpose(1, 2)
    pos = pe_layer(feats).flatten(2).transpose(1, 2)
    _, w_k, w_v = w.chunk(3)
    _, b_k, b_v = b.chunk(3)
    return F.linear(memory + pos, w_k, b_k), F.linear(memory, w_v, b_v)


def test_separable_position_tables_equal_the_encoding():
    pe = PositionEmbeddingSine(C // 2, normalize=True)
    full = pe(torch.empty(1, 3, 5, 7))[0]
    pos_y, pos_x = separable_position_tables(pe, (5, 7), torch.device("cpu"))
    rebuilt = torch.cat([pos_y[:, None, :].expand(5, 7, C // 2), pos_x[None, :, :].expand(5, 7, C // 2)], dim=-1)
    assert torch.equal(rebuilt.permute(2, 0, 1), full)


@pytest.mark.parametrize("in_channels", [6, C])
def test_folded_projections_equal_the_straightforward_ones(in_channels):
    torch.manual_seed(0)
    pe = PositionEmbeddingSine(C // 2, normalize=True)
    input_proj = nn.Conv2d(in_channels, C, 1) if in_channels != C else nn.Identity()
    level_embed = torch.randn(C, requires_grad=True)
    w = torch.randn(3 * C, C, requires_grad=True)
    b = torch.randn(3 * C, requires_grad=True)
    feats = torch.randn(2, in_channels, 5, 7, requires_grad=True)
    pos_y, pos_x = separable_position_tables(pe, (5, 7), feats.device)
    k, v = folded_key_value(feats=feats, input_proj=input_proj, level_embed=level_embed, pos_y=pos_y, pos_x=pos_x,
                            in_proj_weight=w, in_proj_bias=b)
    k_ref, v_ref = _straightforward_kv(feats, input_proj, level_embed, pe, w, b)
    assert k.shape == v.shape == (2, 35, C)
    assert_close_scaled(k, k_ref, 1e-5)
    assert_close_scaled(v, v_ref, 1e-5)

    leaves = [feats, level_embed, w, b] + list(input_proj.parameters())
    probe = torch.randn_like(k)
    g_fast = torch.autograd.grad((k * probe).sum() + (v * probe).sum(), leaves)
    g_ref = torch.autograd.grad((k_ref * probe).sum() + (v_ref * probe).sum(), leaves)
    for a, r in zip(g_fast, g_ref):
        assert_close_scaled(a, r, 1e-5)


def test_folded_projections_reject_bad_input_proj():
    pe = PositionEmbeddingSine(C // 2)
    pos_y, pos_x = separable_position_tables(pe, (2, 2), torch.device("cpu"))
    with pytest.raises(TypeError, match="1x1"):
        folded_key_value(feats=torch.randn(1, 4, 2, 2), input_proj=nn.Conv2d(4, C, 3, padding=1),
                         level_embed=torch.zeros(C), pos_y=pos_y, pos_x=pos_x,
                         in_proj_weight=torch.randn(3 * C, C), in_proj_bias=torch.zeros(3 * C))


def _pair(impl, **kwargs):
    args = dict(in_channels=6, hidden_dim=C, num_queries=7, nheads=4, dim_feedforward=24, num_layers=3, mask_dim=12)
    args.update(kwargs)
    torch.manual_seed(0)
    fast = MSDecoder(attention_impl=impl, **args)
    ref = MSDecoder(attention_impl="reference", **args)
    ref.load_state_dict(fast.state_dict())
    return fast, ref


def _inputs(levels=1, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    sizes = [(6, 8), (3, 4), (5, 5)][:levels]
    x = [torch.randn(2, 6, h, w, generator=g, dtype=dtype) for h, w in sizes]
    return x, torch.randn(2, 12, 6, 8, generator=g, dtype=dtype)


# float64 (the rewrites are exact: only rounding remains) leaves ~1e-15; float32 with kappa
# 30 amplifies 1e-7 roundings to ~1e-5 of the outputs' magnitude on some CPUs
RTOL_F64 = 1e-10
RTOL_F32 = 1e-4


def _assert_outputs_close(out, ref, rtol=RTOL_F64):
    assert_close_scaled(out["pred_logits"], ref["pred_logits"], rtol, msg="pred_logits")
    assert_close_scaled(out["pred_masks"], ref["pred_masks"], rtol, msg="pred_masks")
    assert len(out["aux_outputs"]) == len(ref["aux_outputs"])
    for i, (a, r) in enumerate(zip(out["aux_outputs"], ref["aux_outputs"])):
        assert_close_scaled(a["pred_logits"], r["pred_logits"], rtol, msg=f"aux {i} pred_logits")
        assert_close_scaled(a["pred_masks"], r["pred_masks"], rtol, msg=f"aux {i} pred_masks")


def _paths(decoder, x):
    memory = PixelMemory(feats=x[0], input_proj=decoder.input_proj[0], level_embed=decoder.level_embed.weight[0],
                         pe_layer=decoder.pe_layer)
    return {layer.projection_for(memory) for layer in decoder.transformer_cross_attention_layers}


@pytest.mark.parametrize("impl", ["sparse", "sdpa", "chunked"])
@pytest.mark.parametrize("levels", [1, 3])
def test_decoder_default_path_equals_reference(impl, levels):
    # float64: the rewrites are exact, so only rounding remains (in float32 a tiny random
    # model with kappa 30 amplifies 1e-7 roundings to ~1e-4 over a few layers)
    fast, ref = _pair(impl, num_feature_levels=levels)
    x, mf = _inputs(levels)
    with torch.no_grad():
        assert _paths(fast.double(), x) == {"tiled" if impl == "sparse" else "folded"}
        assert _paths(ref.double(), x) == {"straightforward"}
        _assert_outputs_close(fast.double().eval()(x, mf), ref.double().eval()(x, mf))
        # and float32 on one level, as the RGB-D model runs
        if levels == 1:
            x, mf = [t.float() for t in x], mf.float()
            _assert_outputs_close(fast.float()(x, mf), ref.float()(x, mf), rtol=RTOL_F32)


def test_decoder_default_is_the_fast_path():
    x, _ = _inputs(dtype=torch.float32)
    decoder = MSDecoder(in_channels=6, hidden_dim=C, nheads=4, num_queries=3, mask_dim=12)
    assert decoder.attention_impl == "sparse"
    with torch.no_grad():
        assert _paths(decoder, x) == {"tiled"}
    # training records a graph: the folded projections and the fused kernel
    assert _paths(decoder, x) == {"folded"}
    # the masked decoder has no hypersphere cross-attention: straightforward form
    with torch.no_grad():
        assert _paths(MaskedDecoder(in_channels=6, hidden_dim=C, nheads=4, num_queries=3, mask_dim=12), x) == {
            "straightforward"}


@pytest.mark.parametrize("impl", ["sparse", "sdpa"])
def test_decoder_gradients_agree(impl):
    # float64, where float32 rounding amplified by kappa does not blur the comparison
    fast, ref = _pair(impl)
    fast.double()
    ref.double()
    x, mf = _inputs()
    grads = []
    for dec in (fast, ref):
        dec.train()
        out = dec(x, mf)
        loss = out["pred_logits"].square().sum() + out["pred_masks"].sigmoid().sum()
        loss = loss + sum(a["pred_masks"].sigmoid().sum() for a in out["aux_outputs"])
        dec.zero_grad()
        loss.backward()
        grads.append({n: p.grad for n, p in dec.named_parameters()})
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[1].items():
        assert grads[0][name] is not None, name
        assert_close_scaled(grads[0][name], g, RTOL_F64, msg=name)


@pytest.mark.parametrize("impl", ["sparse", "sdpa"])
def test_nothing_is_stale_after_a_weight_change_or_a_new_resolution(impl):
    # float64, so that a stale term (an O(1) error) is the only thing that could fail it
    fast, ref = (d.double() for d in _pair(impl))
    x, mf = _inputs()
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        fast(x, mf)
        for dec in (fast, ref):
            dec.input_proj[0].weight.mul_(1.5)
            dec.level_embed.weight.add_(0.3)
            dec.transformer_cross_attention_layers[0].meanshift_attn.in_proj_weight.mul_(-0.8)
        _assert_outputs_close(fast(x, mf), ref(x, mf))
        x2 = [torch.randn(2, 6, 4, 9, generator=g, dtype=torch.float64)]
        mf2 = torch.randn(2, 12, 4, 9, generator=g, dtype=torch.float64)
        _assert_outputs_close(fast(x2, mf2), ref(x2, mf2))


def test_unknown_attention_impl_is_rejected():
    with pytest.raises(ValueError, match="unknown attention_impl .flash.; valid: .chunked., .reference., .sdpa., .sparse."):
        MSDecoder(in_channels=6, hidden_dim=C, nheads=4, attention_impl="flash")


def test_channels_last_option_keeps_outputs():
    # MSMFormer(channels_last=True), on a tiny RGB-D model
    cfg = LazyConfig.load(str(ROOT / "configs" / "tabletop" / "msmformer_rgbd.py"))
    for key, value in (("width", 8), ("embedding_dim", 16)):
        setattr(cfg.model.backbone, key, value)
    cfg.model.pixel_decoder.in_channels = 16
    cfg.model.pixel_decoder.mask_dim = C
    td = cfg.model.transformer_decoder
    td.in_channels, td.hidden_dim, td.mask_dim, td.nheads, td.num_queries = 16, C, C, 4, 5
    td.dim_feedforward, td.num_layers = 24, 2
    cfg.model.num_queries, cfg.model.topk = 5, 5
    torch.manual_seed(0)
    model = instantiate(cfg.model).eval()
    inputs = [{"image": torch.randint(0, 256, (3, 32, 32), dtype=torch.uint8), "xyz": torch.rand(3, 32, 32)}]
    assert model.channels_last is None  # the default: NHWC at inference only
    with torch.no_grad():
        model.channels_last = False
        plain = model.raw_outputs(inputs)
        model.channels_last = None
        nhwc = model.raw_outputs(inputs)
    # float32 convolutions in another memory layout: another summation order
    assert_close_scaled(nhwc["pred_logits"], plain["pred_logits"], RTOL_F32)
    assert_close_scaled(nhwc["pred_masks"], plain["pred_masks"], RTOL_F32)
