"""Tests that fail on wrong changes the rest of the suite let pass: the matcher's dice cost,
the published full schedule's cosine end value, and the aux losses in the total that is
backpropagated."""
from pathlib import Path

import pytest
import torch
from torch import nn

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import SimpleTrainer
from msm_plugin.modeling.matcher import HungarianMatcher

ROOT = Path(__file__).resolve().parents[1]


def test_the_dice_cost_alone_decides_a_match():
    """Two queries whose masks are the two halves of the image, the targets in the other
    order: only the dice cost (class and BCE weights 0) can tell the right match."""
    left = torch.zeros(8, 8)
    left[:, :4] = 1
    targets = [{"labels": torch.tensor([0, 0]), "masks": torch.stack([left, 1 - left])}]
    pred_masks = torch.stack([1 - left, left])[None] * 20 - 10  # query 0 = right half, query 1 = left half
    outputs = {"pred_logits": torch.zeros(1, 2, 2), "pred_masks": pred_masks}
    torch.manual_seed(0)
    rows, cols = HungarianMatcher(cost_class=0.0, cost_mask=0.0, cost_dice=1.0, num_points=64)(outputs, targets)[0]
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 1, 1: 0}


def test_the_full_config_keeps_the_published_schedule():
    """configs/synthetic/msmformer_rgbd_full.py (and the main job that inherits it): a linear
    warmup over the first 2 %, then a cosine from 1.0 down to 0.02 of the base rate (not 0)."""
    for name in ("msmformer_rgbd_full.py", "msmformer_rgbd.py"):
        cfg = LazyConfig.load(str(ROOT / "configs" / "synthetic" / name))
        schedule = instantiate(cfg.lr_multiplier)
        assert schedule(0.02) == pytest.approx(1.0, abs=1e-3)  # warmup ends at the cosine's start
        assert schedule(0.999999) == pytest.approx(0.02, abs=1e-4)
        assert schedule(0.5) == pytest.approx(0.02 + 0.98 * 0.5, abs=1e-3)  # the cosine at half-way


class _AuxModel(nn.Module):
    """The final loss depends on ``final`` only, the aux loss (``loss_mask_0``) on ``aux`` only."""

    def __init__(self):
        super().__init__()
        self.final = nn.Parameter(torch.ones(1))
        self.aux = nn.Parameter(torch.ones(1))

    def forward(self, batch):
        return {"loss_mask": (self.final ** 2).sum(), "loss_mask_0": (self.aux ** 2).sum()}


def test_the_train_loop_backpropagates_the_aux_losses():
    model = _AuxModel()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    SimpleTrainer(model, [[{}]] * 4, optimizer).train(0, 1)  # one SGD step on the total loss
    assert model.final.item() == pytest.approx(0.8) and model.aux.item() == pytest.approx(0.8)
