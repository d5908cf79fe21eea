"""Point sampling, Hungarian matcher and the set criterion."""
import pytest
import torch

from msm_plugin.modeling.criterion import SetCriterion, dice_loss, sigmoid_ce_loss
from msm_plugin.modeling.matcher import HungarianMatcher
from msm_plugin.modeling.point_sampling import (
    calculate_uncertainty,
    get_uncertain_point_coords_with_randomness,
    point_sample,
)
from helpers.tolerance import assert_close_scaled


def test_point_sample_reads_pixel_centres():
    x = torch.arange(12.0).view(1, 1, 3, 4)
    # centre of pixel (row 1, col 2) is ((2 + 0.5) / 4, (1 + 0.5) / 3)
    coords = torch.tensor([[[2.5 / 4, 1.5 / 3], [0.5 / 4, 0.5 / 3]]])
    assert_close_scaled(point_sample(x, coords), torch.tensor([[[6.0, 0.0]]]), 1e-5)


def test_importance_sampling_prefers_uncertain_points():
    torch.manual_seed(0)
    logits = torch.full((1, 1, 8, 8), 10.0)
    logits[..., :, 4:] = -10.0
    logits[..., :, 3:5] = 0.0  # the uncertain band: x in [3/8, 5/8)
    coords = get_uncertain_point_coords_with_randomness(logits, calculate_uncertainty, 40, 3.0, 0.75)
    assert coords.shape == (1, 40, 2)
    assert ((coords >= 0) & (coords <= 1)).all()
    band = (coords[0, :30, 0] > 2.5 / 8) & (coords[0, :30, 0] < 5.5 / 8)
    assert band.float().mean() > 0.9


def _outputs_for(masks, classes_logits):
    return {"pred_logits": classes_logits[None], "pred_masks": masks[None]}


def test_matcher_recovers_a_known_permutation():
    torch.manual_seed(0)
    h = w = 16
    targets = torch.zeros(4, h, w, dtype=torch.bool)
    targets[0, :8, :8] = True
    targets[1, :8, 8:] = True
    targets[2, 8:, :8] = True
    targets[3, 8:, 8:] = True
    perm = torch.tensor([2, 0, 3, 1])  # query i predicts target perm[i]
    pred = torch.where(targets[perm], 8.0, -8.0)
    logits = torch.tensor([[0.0, 5.0, 0.0]]).repeat(4, 1)
    matcher = HungarianMatcher(num_points=200)
    (rows, cols), = matcher(_outputs_for(pred, logits), [{"labels": torch.ones(4, dtype=torch.long), "masks": targets}])
    assert torch.equal(cols[torch.argsort(rows)], perm)


def test_matcher_handles_no_targets_and_many_to_one():
    pred = torch.randn(5, 8, 8)
    logits = torch.randn(5, 3)
    empty = {"labels": torch.zeros(0, dtype=torch.long), "masks": torch.zeros(0, 8, 8, dtype=torch.bool)}
    (rows, cols), = HungarianMatcher(num_points=50)(_outputs_for(pred, logits), [empty])
    assert rows.numel() == 0 and cols.numel() == 0
    two = {"labels": torch.ones(2, dtype=torch.long), "masks": torch.rand(2, 8, 8) > 0.5}
    (rows, cols), = HungarianMatcher(num_points=50, many_to_one=True)(_outputs_for(pred, logits), [two])
    assert sorted(rows.tolist()) == [0, 1, 2, 3, 4]
    assert set(cols.tolist()) == {0, 1}


def _criterion(num_points=64):
    return SetCriterion(matcher=HungarianMatcher(num_points=num_points), num_points=num_points)


def _outputs(b=2, q=4, h=8, w=8, aux=2, requires_grad=True):
    torch.manual_seed(0)
    logits = torch.randn(b, q, 3, requires_grad=requires_grad)
    masks = torch.randn(b, q, h, w, requires_grad=requires_grad)
    return {
        "pred_logits": logits,
        "pred_masks": masks,
        "aux_outputs": [{"pred_logits": logits * 0.5, "pred_masks": masks * 0.5} for _ in range(aux)],
    }, logits, masks


def test_empty_weight_buffer_and_loss_keys():
    crit = _criterion()
    assert torch.equal(crit.empty_weight, torch.tensor([1.0, 1.0, 0.1]))
    assert "empty_weight" in crit.state_dict()
    out, _, _ = _outputs()
    targets = [{"labels": torch.ones(1, dtype=torch.long), "masks": torch.rand(1, 8, 8) > 0.5}] * 2
    losses = crit(out, targets)
    assert set(losses) == {f"loss_{n}{s}" for n in ("ce", "mask", "dice") for s in ("", "_0", "_1")}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())


def test_loss_is_safe_to_backpropagate_with_no_targets():
    crit = _criterion()
    out, logits, masks = _outputs()
    empty = {"labels": torch.zeros(0, dtype=torch.long), "masks": torch.zeros(0, 8, 8, dtype=torch.bool)}
    losses = crit(out, [empty, empty])
    total = sum(losses.values())
    total.backward()
    assert torch.isfinite(total)
    assert losses["loss_mask"] == 0 and losses["loss_dice"] == 0
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    assert masks.grad is not None and torch.isfinite(masks.grad).all()


def test_class_loss_is_weighted_cross_entropy_with_no_object_weight():
    crit = _criterion()
    out, logits, _ = _outputs(aux=0)
    empty = {"labels": torch.zeros(0, dtype=torch.long), "masks": torch.zeros(0, 8, 8, dtype=torch.bool)}
    losses = crit(out, [empty, empty])
    # every query targets "no object" (class 2): weighted mean = plain mean; times weight 2
    expected = torch.nn.functional.cross_entropy(logits.detach().reshape(-1, 3), torch.full((8,), 2))
    assert_close_scaled(losses["loss_ce"], 2.0 * expected, 1e-5)


def test_mask_losses_on_known_points():
    inputs = torch.tensor([[10.0, -10.0, 10.0, -10.0]])
    targets = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    assert sigmoid_ce_loss(inputs, targets, 1.0) < 1e-3
    assert dice_loss(inputs, targets, 1.0) < 1e-3
    assert dice_loss(-inputs, targets, 2.0) == pytest.approx((1 - 1 / 5) / 2, rel=1e-3)
