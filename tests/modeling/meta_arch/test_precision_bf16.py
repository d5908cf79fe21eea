"""bfloat16 inference and training of MSMFormer on any CPU (emulated where bf16 is not native):
it runs, agrees with float32 within a magnitude-scaled tolerance, keeps float32 where it
must (outputs, losses, matcher, optimizer state), and precision "fp32" / "auto" without
native bf16 stay bit for bit the float32 model."""
import pytest
import torch

from msm_plugin.engine.train_loop import SimpleTrainer
from msm_plugin.modeling.transformer_decoder.hypersphere_attention import get_attention_impl
from msm_plugin.modeling.transformer_decoder.ms_decoder import mask_product
from msm_plugin.modeling.transformer_decoder.sparse_attention import (
    ScoreCounter,
    sparse_cross_attention,
    tiled_features,
)
from msm_plugin.utils import precision as P
from msm_plugin.utils.errors import UserInputError
from helpers.tiny_model import random_input, tiny_msmformer
from tests.helpers.tolerance import assert_close_scaled, scaled_error

# bfloat16 keeps 8 significant bits (resolution 2^-8 = 3.9e-3); the tiny models' outputs
# were seen within 1e-2 of their magnitude (kappa = 30 amplifies the rounding); a wrong term
# (a dropped position or value bias, a stale weight) is several times more.
BF16_RTOL = 5e-2


def _impl(model, name):
    for layer in model.sem_seg_head.predictor.transformer_cross_attention_layers:
        layer.meanshift_attn.impl = get_attention_impl(name)
    return model


@pytest.fixture
def no_native_bf16(monkeypatch):
    monkeypatch.setenv("MSM_BF16_NATIVE", "0")
    monkeypatch.setattr(P, "_warned", set())


@pytest.mark.parametrize("impl", ["sparse", "sdpa"])
def test_bf16_inference_runs_and_agrees_with_fp32(impl, no_native_bf16):
    model = _impl(tiny_msmformer(), impl).eval()
    inputs = [random_input(64, 96, seed=s) for s in range(2)]
    with torch.no_grad():
        fp32 = model.raw_outputs(inputs)
        model.precision = "bf16"
        with ScoreCounter() as counter:
            bf16 = model.raw_outputs(inputs)
        result = model(inputs)
    assert bf16["pred_logits"].dtype == bf16["pred_masks"].dtype == torch.float32
    assert_close_scaled(bf16["pred_logits"], fp32["pred_logits"], BF16_RTOL)
    assert_close_scaled(bf16["pred_masks"], fp32["pred_masks"], BF16_RTOL)
    assert scaled_error(bf16["pred_masks"], fp32["pred_masks"]) > 0  # it did run in bf16
    if impl == "sparse":
        assert counter.scored > 0  # the tile-sparse path ran in bf16, not a fallback
    assert result[0]["label_map"].shape == (64, 96) and result[0]["confidence"].dtype == torch.float32


def test_precision_fp32_and_auto_without_native_bf16_are_the_fp32_model(no_native_bf16):
    model = tiny_msmformer().eval()
    inputs = [random_input(48, 64)]
    with torch.no_grad():
        before = model.raw_outputs(inputs)
        model.precision = "auto"
        assert model.resolved_precision().name == "fp32"
        auto = model.raw_outputs(inputs)
    for key in ("pred_logits", "pred_masks"):
        assert torch.equal(auto[key], before[key])


def test_a_bad_precision_is_a_clear_error():
    with pytest.raises(UserInputError, match="MSMFormer: precision='half'"):
        tiny_msmformer(precision="half")


def _cross_attention_inputs(seed=0, h=24, w=40, heads=2, d=8, c_in=6, nq=5):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(1, heads, nq, d, generator=g), dim=-1) * 30.0
    feats = torch.randn(1, c_in, h, w, generator=g)
    mask_logits = torch.randn(1, nq, h, w, generator=g)
    mask_logits[:, 0] = -1.0  # a query that hides every key sees them all
    return dict(qs=q, tiles=tiled_features(feats, (8, 16)), size=(h, w), mask_logits=mask_logits, kappa=30.0,
                w_k=torch.randn(heads * d, c_in, generator=g), pos_y_term=torch.randn(h, heads * d, generator=g),
                pos_x_term=torch.randn(w, heads * d, generator=g), w_v=torch.randn(heads * d, c_in, generator=g),
                bias_v=torch.randn(heads * d, generator=g), tile=(8, 16))


def test_sparse_cross_attention_in_bf16_accumulates_in_fp32_and_agrees():
    kw = _cross_attention_inputs()
    fp32 = sparse_cross_attention(**kw)
    same = sparse_cross_attention(**kw, compute_dtype=torch.float32)
    bf16 = sparse_cross_attention(**kw, compute_dtype=torch.bfloat16)
    assert torch.equal(same, fp32)  # naming the input dtype changes nothing
    assert bf16.dtype == torch.float32
    assert_close_scaled(bf16, fp32, BF16_RTOL)
    # a wrong value bias is far outside that tolerance
    wrong = sparse_cross_attention(**dict(kw, bias_v=kw["bias_v"] * 0.5), compute_dtype=torch.bfloat16)
    assert scaled_error(wrong, fp32) > 2 * BF16_RTOL


@pytest.mark.parametrize("channels_last", [False, True])
def test_mask_product_equals_einsum_in_either_memory_format(channels_last):
    g = torch.Generator().manual_seed(0)
    embed = torch.randn(2, 5, 16, generator=g)
    feats = torch.randn(2, 16, 12, 20, generator=g)
    if channels_last:
        feats = feats.contiguous(memory_format=torch.channels_last)
    expected = torch.einsum("bqc,bchw->bqhw", embed, feats)
    assert_close_scaled(mask_product(embed, feats), expected, 1e-5)
    low = mask_product(embed.bfloat16(), feats.bfloat16())
    assert low.dtype == torch.bfloat16 and low.shape == (2, 5, 12, 20)
    assert_close_scaled(low, expected, BF16_RTOL)


def _batch(n=2, h=48, w=64):
    out = []
    for s in range(n):
        d = random_input(h, w, seed=s)
        masks = torch.zeros(2, h, w, dtype=torch.bool)
        masks[0, 5:20, 5:25], masks[1, 25:40, 30:60] = True, True
        d["instances"] = {"masks": masks, "classes": torch.ones(2, dtype=torch.int64)}
        out.append(d)
    return out


def test_bf16_training_step_keeps_losses_matcher_and_optimizer_in_fp32(no_native_bf16):
    batch = _batch()
    seen = []
    losses = {}
    for amp in (False, True):
        model = tiny_msmformer().train()
        model.criterion.register_forward_pre_hook(
            lambda m, args: seen.append((args[0]["pred_masks"].dtype, args[0]["aux_outputs"][0]["pred_masks"].dtype))
        )
        model.criterion.matcher.register_forward_pre_hook(lambda m, args: seen.append((args[0]["pred_masks"].dtype,)))
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
        trainer = SimpleTrainer(model, iter(lambda: batch, None), optimizer, amp=amp, seed=0)
        trainer.train(0, 1)
        state = next(iter(optimizer.state.values()))
        assert state["exp_avg"].dtype == torch.float32
        assert all(p.dtype == torch.float32 for p in model.parameters())
        losses[amp] = trainer.storage.history("total_loss").latest()
    assert trainer.amp_dtype == torch.bfloat16
    assert all(dt == torch.float32 for entry in seen for dt in entry)
    assert abs(losses[True] - losses[False]) <= BF16_RTOL * abs(losses[False])
