"""The set criterion's and the matcher's values on tiny hand-made cases.

The criterion's expected losses are computed here with plain torch ops (log-sum-exp, the
BCE and dice formulas) on every pixel: the mask losses' point sampler is replaced by one
that returns all pixel centres, where bilinear sampling reads the pixels exactly."""
import math

import pytest
import torch

import msm_plugin.modeling.criterion as criterion_module
from msm_plugin.modeling.criterion import SetCriterion
from msm_plugin.modeling.matcher import HungarianMatcher
from helpers.tolerance import assert_close_scaled

H, W = 4, 5
EOS = 0.1  # "no object" class weight
CLASS_W, MASK_W, DICE_W = 2.0, 5.0, 3.0  # distinct, so swapping two of them shows


def _pixel_centres(coarse_logits, uncertainty_func, num_points, oversample_ratio, importance_sample_ratio):
    """Replaces the importance sampler: every pixel centre, in raster order. (N, H*W, 2)."""
    n, _, h, w = coarse_logits.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    coords = torch.stack(((xs.flatten() + 0.5) / w, (ys.flatten() + 0.5) / h), dim=-1)
    return coords[None].expand(n, -1, -1).to(coarse_logits.device)


@pytest.fixture
def all_pixels(monkeypatch):
    monkeypatch.setattr(criterion_module, "get_uncertain_point_coords_with_randomness", _pixel_centres)


class FixedMatcher(torch.nn.Module):
    """The same (query, target) pairs for every output (final and aux), per image."""

    def __init__(self, pairs):
        super().__init__()
        self.pairs = pairs
        self.calls = 0

    def forward(self, outputs, targets):
        self.calls += 1
        return [(torch.tensor([q for q, _ in p], dtype=torch.long), torch.tensor([t for _, t in p], dtype=torch.long))
                for p in self.pairs]


def _targets():
    t = torch.zeros(2, H, W)
    t[0, :2, :3] = 1  # 6 pixels
    t[1, 1:, 3:] = 1  # 6 pixels
    return [{"labels": torch.tensor([1, 1]), "masks": t.bool()}]


def _layer(seed):
    g = torch.Generator().manual_seed(seed)
    return {"pred_logits": torch.randn(1, 3, 3, generator=g) * 2,
            "pred_masks": torch.randn(1, 3, H, W, generator=g) * 3}


# query 2 -> target 0, query 0 -> target 1; query 1 is unmatched ("no object")
PAIRS = [[(2, 0), (0, 1)]]


def _hand_losses(out, targets, pairs):
    """Weighted losses by hand (no torch.nn.functional), over every pixel."""
    logits = out["pred_logits"][0].double()
    target_class = [2] * logits.shape[0]
    for q, t in pairs:
        target_class[q] = int(targets[0]["labels"][t])
    weight = [EOS if c == 2 else 1.0 for c in target_class]
    nll = [torch.logsumexp(logits[q], 0) - logits[q, c] for q, c in enumerate(target_class)]
    ce = sum(w * l for w, l in zip(weight, nll)) / sum(weight)

    num_masks = len(pairs)
    bce = dice = 0.0
    for q, t in pairs:
        x = out["pred_masks"][0, q].double().flatten()
        y = targets[0]["masks"][t].double().flatten()
        # BCE with logits: log(1 + e^x) - x y, averaged over the pixels
        bce = bce + (torch.log1p(torch.exp(x)) - x * y).mean()
        p = 1 / (1 + torch.exp(-x))
        dice = dice + 1 - (2 * (p * y).sum() + 1) / (p.sum() + y.sum() + 1)
    return {"loss_ce": CLASS_W * ce, "loss_mask": MASK_W * bce / num_masks, "loss_dice": DICE_W * dice / num_masks}


def _criterion(matcher, deep_supervision=True):
    return SetCriterion(matcher=matcher, class_weight=CLASS_W, mask_weight=MASK_W, dice_weight=DICE_W,
                        eos_coef=EOS, num_points=H * W, deep_supervision=deep_supervision)


def test_losses_equal_the_hand_computed_values(all_pixels):
    out = _layer(0)
    targets = _targets()
    losses = _criterion(FixedMatcher(PAIRS), deep_supervision=False)(out, targets)
    expected = _hand_losses(out, targets, PAIRS[0])
    assert set(losses) == set(expected)
    for key, value in expected.items():
        assert_close_scaled(losses[key], value, 1e-5, msg=key)
    # the case is not degenerate: each term is well away from 0
    assert all(v > 0.05 for v in expected.values())


def test_no_object_weight_changes_the_class_loss(all_pixels):
    # with matched and unmatched queries the weighted mean differs from the plain mean
    out = _layer(1)
    targets = _targets()
    losses = _criterion(FixedMatcher(PAIRS), deep_supervision=False)(out, targets)
    logits = out["pred_logits"][0].double()
    target_class = torch.tensor([1, 2, 1])
    nll = torch.logsumexp(logits, 1) - logits[torch.arange(3), target_class]
    plain = CLASS_W * nll.mean()
    weighted = CLASS_W * (nll[0] + EOS * nll[1] + nll[2]) / (2 + EOS)
    assert abs(float(plain - weighted)) > 0.1 * float(weighted)
    assert_close_scaled(losses["loss_ce"], weighted, 1e-5)


def test_each_aux_loss_uses_its_own_layer(all_pixels):
    final, aux1 = _layer(2), _layer(3)
    aux0 = {"pred_logits": final["pred_logits"] * 0.3, "pred_masks": final["pred_masks"] * 0.2 + 0.5}
    out = dict(final, aux_outputs=[aux0, aux1])
    targets = _targets()
    matcher = FixedMatcher(PAIRS)
    losses = _criterion(matcher)(out, targets)
    assert matcher.calls == 3  # matched once per output
    for suffix, layer in (("", final), ("_0", aux0), ("_1", aux1)):
        for key, value in _hand_losses(layer, targets, PAIRS[0]).items():
            assert_close_scaled(losses[key + suffix], value, 1e-5, msg=key + suffix)
    for key in ("loss_ce", "loss_mask", "loss_dice"):  # the layers' losses differ
        assert abs(float(losses[key + "_0"] - losses[key])) > 0.01 * float(losses[key]), key


def test_losses_with_the_hungarian_matcher(all_pixels):
    # pred masks clearly resemble their targets: query 2 ~ target 0, query 0 ~ target 1
    targets = _targets()
    t = targets[0]["masks"].float()
    out = _layer(5)
    clear = torch.stack([t[1] * 8 - 4, torch.full((H, W), -4.0), t[0] * 8 - 4])[None]
    out["pred_masks"] = clear + 0.3 * out["pred_masks"]
    matcher = HungarianMatcher(cost_class=CLASS_W, cost_mask=MASK_W, cost_dice=DICE_W, num_points=64)
    torch.manual_seed(0)
    (rows, cols), = matcher(out, targets)
    assert sorted(zip(rows.tolist(), cols.tolist())) == sorted(PAIRS[0])
    losses = _criterion(matcher, deep_supervision=False)(out, targets)
    for key, value in _hand_losses(out, targets, PAIRS[0]).items():
        assert_close_scaled(losses[key], value, 1e-5, msg=key)


def test_dice_and_bce_functions_on_hand_values():
    x = torch.tensor([[2.0, -1.0, 0.0, 3.0]])
    y = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    p = [1 / (1 + math.exp(-v)) for v in x[0].tolist()]
    dice = 1 - (2 * (p[0] + p[2]) + 1) / (sum(p) + 2 + 1)
    bce = sum(math.log1p(math.exp(v)) - v * t for v, t in zip(x[0].tolist(), y[0].tolist())) / 4
    assert float(criterion_module.dice_loss(x, y, 2.0)) == pytest.approx(dice / 2, rel=1e-6)
    assert float(criterion_module.sigmoid_ce_loss(x, y, 2.0)) == pytest.approx(bce / 2, rel=1e-6)


# ---------------------------------------------------------------------------- matcher
def _same_masks(q, n_targets):
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(1, 1, H, W, generator=g).expand(1, q, H, W).clone()
    tgt = torch.rand(n_targets, H, W, generator=g) > 0.5
    return pred, tgt


def test_class_probability_picks_the_matched_query():
    # all queries predict the same mask: the class cost alone decides which one is matched
    pred, tgt = _same_masks(4, 1)
    logits = torch.tensor([[0.0, -1.0, 0.0], [0.0, 3.0, 0.0], [0.0, 1.0, 0.0], [0.0, -2.0, 0.0]])[None]
    for cost_mask in (0.0, 5.0):
        matcher = HungarianMatcher(cost_class=2.0, cost_mask=cost_mask, cost_dice=cost_mask, num_points=50)
        (rows, cols), = matcher({"pred_logits": logits, "pred_masks": pred},
                                [{"labels": torch.tensor([1]), "masks": tgt}])
        assert rows.tolist() == [1] and cols.tolist() == [0]  # query 1 has the highest p(object)


def test_class_probability_decides_between_targets_of_different_classes():
    pred, tgt = _same_masks(2, 2)
    # query 0 is sure of class 1, query 1 of class 0; targets are class 0 then class 1
    logits = torch.tensor([[-2.0, 3.0, 0.0], [3.0, -2.0, 0.0]])[None]
    (rows, cols), = HungarianMatcher(num_points=50)({"pred_logits": logits, "pred_masks": pred},
                                                    [{"labels": torch.tensor([0, 1]), "masks": tgt}])
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 1, 1: 0}
