"""Pixel decoders: simple (RGB-D), multi-scale deformable attention (RGB), and the
pure-PyTorch deformable-attention core against an explicit bilinear-sampling loop."""
import math

import pytest
import torch

from msm_plugin.modeling.pixel_decoder import (
    MSDeformAttn,
    MSDeformAttnPixelDecoder,
    SimplePixelDecoder,
    multi_scale_deformable_attention,
)
from msm_plugin.modeling.pixel_decoder.deformable_pixel_decoder import MSDeformAttnEncoder
from msm_plugin.registry import PIXEL_DECODER_REGISTRY, build_pixel_decoder
from helpers.shared_data import fake_state_dict, published_shapes
from helpers.tolerance import assert_close_scaled

PREFIX = "sem_seg_head.pixel_decoder."


def _shapes(module):
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def _resnet_features(b, h, w, channels=(256, 512, 1024, 2048)):
    return {
        f"res{i + 2}": torch.randn(b, c, h // s, w // s)
        for i, (c, s) in enumerate(zip(channels, (4, 8, 16, 32)))
    }


# --------------------------------------------------------------- deformable attention core
def _bilinear_zero_pad(img, x, y):
    """img (D, H, W); x, y in pixel units with centres at integers. Zero outside."""
    d, h, w = img.shape
    x0, y0 = math.floor(x), math.floor(y)
    out = torch.zeros(d, dtype=img.dtype)
    for yy, xx in ((y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)):
        if 0 <= yy < h and 0 <= xx < w:
            out += (1 - abs(x - xx)) * (1 - abs(y - yy)) * img[:, yy, xx]
    return out


def _slow_reference(value, shapes, locations, weights):
    n, s, m, d = value.shape
    _, lq, _, num_levels, num_points, _ = locations.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(n, lq, m, d, dtype=value.dtype)
    for b in range(n):
        for q in range(lq):
            for head in range(m):
                for lvl, (h, w) in enumerate(shapes):
                    img = value[b, starts[lvl]:starts[lvl + 1], head].T.reshape(d, h, w)
                    for p in range(num_points):
                        x = locations[b, q, head, lvl, p, 0].item() * w - 0.5
                        y = locations[b, q, head, lvl, p, 1].item() * h - 0.5
                        out[b, q, head] += weights[b, q, head, lvl, p] * _bilinear_zero_pad(img, x, y)
    return out.reshape(n, lq, m * d)


def test_core_equals_explicit_bilinear_loop():
    torch.manual_seed(0)
    shapes = [(3, 4), (2, 2), (1, 3)]
    n, m, d, lq, p = 2, 2, 3, 5, 3
    s = sum(h * w for h, w in shapes)
    value = torch.randn(n, s, m, d, dtype=torch.float64)
    # includes locations outside [0, 1] (zero padding) and on the borders
    locations = torch.rand(n, lq, m, len(shapes), p, 2, dtype=torch.float64) * 1.4 - 0.2
    locations[0, 0, 0, 0, 0] = torch.tensor([0.0, 1.0])
    weights = torch.rand(n, lq, m, len(shapes), p, dtype=torch.float64)
    ours = multi_scale_deformable_attention(value, torch.tensor(shapes), locations, weights)
    assert ours.shape == (n, lq, m * d)
    assert_close_scaled(ours, _slow_reference(value, shapes, locations, weights), 1e-12)  # float64
    # spatial shapes as a plain list work too
    assert torch.equal(multi_scale_deformable_attention(value, shapes, locations, weights), ours)


def test_core_at_pixel_centres_reads_the_pixel():
    torch.manual_seed(0)
    h, w = 3, 5
    value = torch.randn(1, h * w, 1, 2)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    loc = torch.stack(((xs.flatten() + 0.5) / w, (ys.flatten() + 0.5) / h), -1).float()
    locations = loc.view(1, h * w, 1, 1, 1, 2)
    out = multi_scale_deformable_attention(value, [(h, w)], locations, torch.ones(1, h * w, 1, 1, 1))
    assert_close_scaled(out, value.reshape(1, h * w, 2), 1e-5)


def test_core_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="cover"):
        multi_scale_deformable_attention(
            torch.randn(1, 10, 2, 4), [(3, 3)], torch.rand(1, 2, 2, 1, 1, 2), torch.rand(1, 2, 2, 1, 1)
        )


def test_msdeform_attn_init_and_reference_points():
    attn = MSDeformAttn(d_model=16, n_levels=2, n_heads=4, n_points=2)
    bias = attn.sampling_offsets.bias.view(4, 2, 2, 2)
    # head 0 points along +x at distances 1, 2 (pixels), the same on every level
    assert_close_scaled(bias[0, :, :, :], torch.tensor([[[1.0, 0.0], [2.0, 0.0]]] * 2), 1e-5)
    assert torch.count_nonzero(attn.attention_weights.weight) == 0
    ref = MSDeformAttnEncoder.reference_points([(2, 4), (1, 2)], 3, 2, torch.device("cpu"))
    assert ref.shape == (3, 10, 2, 2)
    assert_close_scaled(ref[0, 0, 0], torch.tensor([0.125, 0.25]), 1e-5)
    assert_close_scaled(ref[0, 8, 1], torch.tensor([0.25, 0.5]), 1e-5)


# ---------------------------------------------------------------------- deformable decoder
def test_registered():
    assert PIXEL_DECODER_REGISTRY.get("MSDeformAttnPixelDecoder") is MSDeformAttnPixelDecoder
    assert PIXEL_DECODER_REGISTRY.get("SimplePixelDecoder") is SimplePixelDecoder
    assert isinstance(build_pixel_decoder("SimplePixelDecoder", in_channels=8, mask_dim=16), SimplePixelDecoder)


def test_msdeform_decoder_shapes_on_padded_odd_image():
    torch.manual_seed(0)
    dec = MSDeformAttnPixelDecoder().eval()
    feats = _resnet_features(2, 128, 160)  # 97 x 131 padded to 128 x 160
    with torch.no_grad():
        mask_features, multi_scale = dec.forward_features(feats)
    assert mask_features.shape == (2, 256, 32, 40)
    assert [tuple(x.shape) for x in multi_scale] == [(2, 64, 4, 5), (2, 64, 8, 10), (2, 64, 16, 20)]
    assert all(torch.isfinite(x).all() for x in [mask_features, *multi_scale])


def test_msdeform_decoder_keys_and_params_match_published():
    ref = published_shapes("official_rgb_resnet50.keys", PREFIX)
    dec = MSDeformAttnPixelDecoder()
    assert _shapes(dec) == ref
    assert sum(p.numel() for p in dec.parameters()) == 1_257_024
    dec.load_state_dict(fake_state_dict("official_rgb_resnet50.keys", PREFIX), strict=True)


def test_msdeform_decoder_is_float32_under_autocast_and_batch_independent():
    torch.manual_seed(0)
    dec = MSDeformAttnPixelDecoder(conv_dim=32, mask_dim=16, transformer_enc_layers=2,
                                   transformer_dim_feedforward=64).eval()
    feats = _resnet_features(2, 64, 96)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        mask_features, multi_scale = dec(feats)
    assert mask_features.dtype == torch.float32 and all(x.dtype == torch.float32 for x in multi_scale)
    with torch.no_grad():
        single, _ = dec({k: v[1:] for k, v in feats.items()})
    assert_close_scaled(mask_features[1:], single, 1e-5)


def test_msdeform_decoder_custom_input_shape_and_errors():
    dec = MSDeformAttnPixelDecoder(
        input_shape={"res2": [32, 4], "res3": {"channels": 64, "stride": 8}, "res4": (64, 16), "res5": (64, 32)},
        conv_dim=32, mask_dim=8, transformer_enc_layers=1, transformer_dim_feedforward=32,
    )
    mask_features, ms = dec(_resnet_features(1, 64, 64, channels=(32, 64, 64, 64)))
    assert mask_features.shape == (1, 8, 16, 16) and len(ms) == 3
    with pytest.raises(KeyError, match="res2"):
        dec({"res3": torch.randn(1, 64, 8, 8)})
    with pytest.raises(ValueError, match="conv_dim"):
        MSDeformAttnPixelDecoder(conv_dim=48)
    with pytest.raises(ValueError, match="input_shape"):
        MSDeformAttnPixelDecoder(input_shape={"res2": (256,), "res3": (512, 8), "res4": (1024, 16), "res5": (2048, 32)})


def test_msdeform_decoder_gradients_reach_all_parameters():
    torch.manual_seed(0)
    dec = MSDeformAttnPixelDecoder(conv_dim=32, mask_dim=8, transformer_enc_layers=1, transformer_dim_feedforward=32)
    with torch.no_grad():  # non-zero attention logits so every parameter matters
        dec.transformer.encoder.layers[0].self_attn.attention_weights.weight.normal_()
    mask_features, ms = dec(_resnet_features(1, 64, 64))
    (mask_features.square().mean() + sum(x.square().mean() for x in ms)).backward()
    no_grad = [n for n, p in dec.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert no_grad == []


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_msdeform_decoder_cuda_matches_cpu():
    torch.manual_seed(0)
    dec = MSDeformAttnPixelDecoder().eval()
    feats = _resnet_features(1, 128, 160)
    with torch.no_grad():
        cpu_mask, cpu_ms = dec(feats)
        gpu_mask, gpu_ms = dec.cuda()({k: v.cuda() for k, v in feats.items()})
    # CUDA's TF32 / other kernels: ~1e-4 of the magnitude
    assert_close_scaled(gpu_mask.cpu(), cpu_mask, 1e-3)
    for a, b in zip(gpu_ms, cpu_ms):
        assert_close_scaled(a.cpu(), b, 1e-3)


# -------------------------------------------------------------------------- simple decoder
def test_simple_decoder_shapes_and_identity_scale():
    dec = SimplePixelDecoder()
    x = torch.randn(2, 64, 37, 45)
    mask_features, ms = dec.forward_features({"res_embed": x})
    assert mask_features.shape == (2, 256, 37, 45)
    assert len(ms) == 1 and ms[0] is x
    conv = dec.mask_features
    assert conv.kernel_size == (3, 3) and conv.bias is not None and conv.norm is None
    with pytest.raises(KeyError, match="res_embed"):
        dec({"res5": x})


def test_simple_decoder_keys_and_params_match_published():
    ref = published_shapes("official_rgbd_first_stage.keys", PREFIX)
    dec = SimplePixelDecoder()
    assert _shapes(dec) == ref
    assert sum(p.numel() for p in dec.parameters()) == 147_712
    dec.load_state_dict(fake_state_dict("official_rgbd_first_stage.keys", PREFIX), strict=True)


def test_simple_decoder_memory_stride_pools_the_memory_only():
    torch.manual_seed(0)
    x = torch.randn(2, 8, 24, 33)
    full = SimplePixelDecoder(in_channels=8, mask_dim=16)
    pooled = SimplePixelDecoder(in_channels=8, mask_dim=16, memory_stride=2)
    pooled.load_state_dict(full.state_dict())  # same parameters
    mask_full, (mem_full,) = full.forward_features({"res_embed": x})
    mask_pooled, (mem_pooled,) = pooled.forward_features({"res_embed": x})
    assert torch.equal(mem_full, x)
    assert torch.equal(mask_full, mask_pooled) and tuple(mask_pooled.shape) == (2, 16, 24, 33)
    assert tuple(mem_pooled.shape) == (2, 8, 12, 17)  # rounded up
    assert_close_scaled(mem_pooled[:, :, 3, 5], x[:, :, 6:8, 10:12].mean(dim=(-2, -1)), 1e-5)
    assert_close_scaled(mem_pooled[:, :, 0, 16], x[:, :, 0:2, 32].mean(dim=-1), 1e-5)  # edge: no padding
    with pytest.raises(ValueError, match="memory_stride must be a positive int, got 0"):
        SimplePixelDecoder(in_channels=8, mask_dim=16, memory_stride=0)
