"""Optimizer parameter groups and warmup lr schedules."""
from pathlib import Path

import pytest
import torch
from fvcore.common.param_scheduler import ConstantParamScheduler, CosineParamScheduler
from torch import nn

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.solver import LRMultiplier, WarmupParamScheduler, build_optimizer, get_default_optimizer_params

ROOT = Path(__file__).resolve().parents[2]


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
        self.query_embed = nn.Embedding(5, 4)
        self.norm = nn.LayerNorm(4)
        self.head = nn.Linear(4, 2)
        self.frozen = nn.Linear(2, 2)
        self.frozen.requires_grad_(False)


def _group_of(groups, param):
    (g,) = [g for g in groups if any(p is param for p in g["params"])]
    return g


def test_param_groups_weight_decay_and_backbone_multiplier():
    net = _Net()
    groups = get_default_optimizer_params(
        net, base_lr=1e-4, weight_decay=0.05, weight_decay_norm=0.0, weight_decay_embed=0.0, backbone_multiplier=0.1
    )
    conv, bn = net.backbone[0], net.backbone[1]
    assert _group_of(groups, conv.weight) == {"params": _group_of(groups, conv.weight)["params"], "lr": pytest.approx(1e-5), "weight_decay": 0.05}
    assert _group_of(groups, bn.weight)["lr"] == pytest.approx(1e-5)
    assert _group_of(groups, bn.weight)["weight_decay"] == 0.0
    assert _group_of(groups, net.query_embed.weight)["weight_decay"] == 0.0
    assert _group_of(groups, net.query_embed.weight)["lr"] == 1e-4
    assert _group_of(groups, net.norm.weight)["weight_decay"] == 0.0
    assert _group_of(groups, net.head.weight)["weight_decay"] == 0.05
    assert _group_of(groups, net.head.weight)["lr"] == 1e-4
    every = [p for g in groups for p in g["params"]]
    assert len(every) == len({id(p) for p in every}) == 9  # frozen ones excluded, no duplicates
    assert len(groups) == 4  # one per distinct (lr, weight_decay)


def test_build_optimizer_is_adamw():
    opt = build_optimizer(_Net(), base_lr=2e-4)
    assert isinstance(opt, torch.optim.AdamW)
    assert sorted({g["lr"] for g in opt.param_groups}) == pytest.approx([2e-5, 2e-4])


def test_backbone_multiplier_needs_base_lr():
    with pytest.raises(ValueError, match="base_lr"):
        get_default_optimizer_params(_Net(), backbone_multiplier=0.1)


def test_common_optim_config_builds():
    cfg = LazyConfig.load(str(ROOT / "configs" / "common" / "optim.py"))
    cfg = LazyConfig.apply_overrides(cfg, ["AdamW.lr=2e-3"])
    net = _Net()
    cfg.AdamW.params.model = net
    opt = instantiate(cfg.AdamW)
    assert isinstance(opt, torch.optim.AdamW)
    assert _group_of(opt.param_groups, net.head.weight)["lr"] == pytest.approx(2e-3)
    assert _group_of(opt.param_groups, net.backbone[0].weight)["lr"] == pytest.approx(2e-4)
    assert _group_of(opt.param_groups, net.norm.weight)["weight_decay"] == 0.0


def test_common_schedule_config_is_constant_after_warmup():
    cfg = LazyConfig.load(str(ROOT / "configs" / "common" / "schedule.py"))
    sched = instantiate(cfg.lr_multiplier)
    assert sched(0.0) == pytest.approx(0.001)
    assert sched(0.0005) == pytest.approx(0.5, abs=0.01)
    assert sched(0.5) == sched(0.999) == 1.0


@pytest.mark.parametrize("method,expected", [("linear", [0.1, 0.55, 1.0]), ("constant", [0.1, 0.1, 1.0])])
def test_warmup_param_scheduler(method, expected):
    s = WarmupParamScheduler(
        scheduler=ConstantParamScheduler(1.0), warmup_factor=0.1, warmup_length=0.2, warmup_method=method
    )
    assert [s(0.0), s(0.1), s(0.5)] == pytest.approx(expected)


def test_warmup_then_cosine_and_bad_args():
    s = WarmupParamScheduler(scheduler=CosineParamScheduler(1.0, 0.0), warmup_factor=0.0, warmup_length=0.1)
    assert s(0.05) == pytest.approx(0.5 * CosineParamScheduler(1.0, 0.0)(0.1))
    assert s(0.5) == pytest.approx(CosineParamScheduler(1.0, 0.0)(0.5))
    with pytest.raises(ValueError, match="warmup_method"):
        WarmupParamScheduler(scheduler=ConstantParamScheduler(1.0), warmup_method="cubic")
    with pytest.raises(ValueError, match="warmup_length"):
        WarmupParamScheduler(scheduler=ConstantParamScheduler(1.0), warmup_length=1.5)


def test_lr_multiplier_resumed_position_matches():
    def lrs(start, n=10):
        net = nn.Linear(2, 2)
        opt = torch.optim.SGD([{"params": net.weight, "lr": 1.0}, {"params": net.bias, "lr": 0.1}])
        for g in opt.param_groups:
            g.setdefault("initial_lr", g["lr"])
        mult = WarmupParamScheduler(scheduler=ConstantParamScheduler(1.0), warmup_factor=0.0, warmup_length=0.5)
        sched = LRMultiplier(opt, mult, max_iter=n, last_iter=start - 1)
        out = []
        for _ in range(start, n):
            out.append([g["lr"] for g in opt.param_groups])
            opt.step()
            sched.step()  # the step after the last iteration must not fail
        return out

    full = lrs(0)
    assert full[0] == [0.0, 0.0] and full[2] == pytest.approx([0.4, 0.04]) and full[-1] == pytest.approx([1.0, 0.1])
    assert lrs(4) == full[4:]
