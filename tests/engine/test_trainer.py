"""Trainer and hooks on a tiny model: the loss goes down, NaN stops training, resume is exact."""
import importlib.util
from pathlib import Path

import pytest
import torch
from fvcore.common.param_scheduler import ConstantParamScheduler

from msm_plugin.checkpoint import Checkpointer
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import (
    EvalHook,
    HookBase,
    IterationTimer,
    LRScheduler,
    PeriodicCheckpointer,
    PeriodicWriter,
    SimpleTrainer,
    do_train,
)
from msm_plugin.solver import WarmupParamScheduler
from msm_plugin.utils import seed_all_rng
from msm_plugin.utils.events import EventWriter, get_event_storage

ROOT = Path(__file__).resolve().parents[2]
TINY_CONFIG = ROOT / "tests" / "configs" / "engine_tiny.py"


def _load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


toy = _load("engine_toy", ROOT / "tests" / "configs" / "toy_engine.py")


def _trainer(max_norm=None, seed=0, **loader_kwargs):
    seed_all_rng(0)
    model = toy.ToyRegressor(in_dim=4, hidden=8)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.05)
    loader = toy.ToyLoader(batch_size=8, seed=0, **loader_kwargs)
    return SimpleTrainer(model, loader, optimizer, clip_grad_norm=max_norm, seed=seed)


class _Recorder(EventWriter):
    def __init__(self):
        self.rows = []

    def write(self):
        self.rows.append({k: v for k, (v, _) in get_event_storage().latest().items()})


def test_loss_goes_down():
    trainer = _trainer(max_norm=1.0)
    recorder = _Recorder()
    trainer.register_hooks([IterationTimer(), PeriodicWriter(writers=[recorder], period=1)])
    trainer.train(0, 60)
    losses = [r["loss_mse"] for r in recorder.rows]
    assert len(losses) >= 60
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.3 * first, (first, last)
    assert all(r["time"] >= 0 for r in recorder.rows)
    assert "grad_norm" in recorder.rows[0] and "total_loss" in recorder.rows[0]


def test_hooks_called_in_order():
    calls = []

    class Spy(HookBase):
        def before_train(self):
            calls.append(("before_train", self.trainer.iter))

        def before_step(self):
            calls.append(("before_step", self.trainer.iter))

        def after_step(self):
            calls.append(("after_step", self.trainer.iter))

        def after_train(self):
            calls.append(("after_train", self.trainer.iter))

    trainer = _trainer()
    trainer.register_hooks([Spy(), None])
    trainer.train(3, 5)
    assert calls == [
        ("before_train", 3),
        ("before_step", 3), ("after_step", 3),
        ("before_step", 4), ("after_step", 4),
        ("after_train", 5),
    ]


def test_nan_loss_names_iteration_and_term():
    trainer = _trainer(nan_at=7)
    with pytest.raises(FloatingPointError, match=r"iteration=7.*loss_mse=nan"):
        trainer.train(0, 20)
    assert trainer.iter == 7


def test_gradient_clipping_bounds_the_update_norm():
    trainer = _trainer(max_norm=1e-3)
    trainer.register_hooks([])
    trainer.train(0, 1)
    assert float(trainer.storage.history("grad_norm").latest()) > 1e-3  # measured before clipping
    grads = [p.grad for p in trainer.model.parameters() if p.grad is not None]
    total = torch.norm(torch.stack([g.norm() for g in grads]))
    assert total <= 1e-3 * 1.01


def test_amp_bfloat16_on_cpu_runs():
    seed_all_rng(0)
    model = toy.ToyRegressor(in_dim=4, hidden=8)
    trainer = SimpleTrainer(
        model, toy.ToyLoader(batch_size=4), torch.optim.AdamW(model.parameters(), lr=1e-2), amp=True
    )
    assert trainer.amp_dtype == torch.bfloat16 and trainer.grad_scaler is None
    trainer.train(0, 3)
    assert all(p.dtype == torch.float32 for p in model.parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_amp_float16_on_cuda_uses_grad_scaler():
    seed_all_rng(0)
    model = toy.ToyRegressor(in_dim=4, hidden=8).cuda()
    trainer = SimpleTrainer(
        model, toy.ToyLoader(batch_size=4), torch.optim.AdamW(model.parameters(), lr=1e-2),
        amp=True, clip_grad_norm=0.01,
    )
    assert trainer.grad_scaler is not None
    trainer.train(0, 5)
    assert "grad_scaler" in trainer.state_dict()
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_lr_scheduler_hook_warmup_and_logged_lr():
    trainer = _trainer()
    sched = WarmupParamScheduler(
        scheduler=ConstantParamScheduler(1.0), warmup_length=0.5, warmup_factor=0.0
    )
    recorder = _Recorder()
    trainer.register_hooks([LRScheduler(scheduler=sched), PeriodicWriter(writers=[recorder], period=1)])
    trainer.train(0, 10)
    lrs = [r["lr"] for r in recorder.rows[:10]]
    assert lrs == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.05, 0.05, 0.05, 0.05])


def test_eval_hook_period_and_final(tmp_path):
    results = []

    def evaluate():
        results.append(trainer.iter)
        return {"test": {"AP": 0.5, "n": 3}}

    trainer = _trainer()
    recorder = _Recorder()
    trainer.register_hooks([EvalHook(eval_period=4, eval_function=evaluate), PeriodicWriter(writers=[recorder], period=100)])
    trainer.train(0, 10)
    assert results == [3, 7, 10]  # after iterations 4 and 8, then after training
    assert trainer.storage.history("test/AP").latest() == 0.5
    assert trainer.model.training


def test_periodic_checkpointer_keeps_last_n(tmp_path):
    trainer = _trainer()
    ckpt = Checkpointer(trainer.model, str(tmp_path), trainer=trainer, optimizer=trainer.optimizer)
    trainer.register_hooks([PeriodicCheckpointer(checkpointer=ckpt, period=2, max_to_keep=2)])
    trainer.train(0, 9)
    names = sorted(p.name for p in tmp_path.glob("*.pth"))
    assert names == ["model_0000005.pth", "model_0000007.pth", "model_final.pth"]
    assert (tmp_path / "last_checkpoint").read_text() == "model_final.pth"
    state = torch.load(tmp_path / "model_0000007.pth", weights_only=True)
    assert state["iteration"] == 7 and state["trainer"]["iteration"] == 7
    assert "state" in state["optimizer"]


def _run_do_train(output_dir, *overrides, resume=False):
    cfg = LazyConfig.load(str(TINY_CONFIG))
    cfg = LazyConfig.apply_overrides(cfg, [f"train.output_dir={output_dir}", *overrides])
    seed_all_rng(cfg.train.seed)
    model = instantiate(cfg.model).to(cfg.train.device)
    do_train(cfg, model, resume=resume)
    return model


def test_resume_is_bit_identical_to_uninterrupted_run(tmp_path):
    whole = _run_do_train(tmp_path / "whole")

    # Crash at iteration 12 (NaN input); the last checkpoint is model_0000009.
    with pytest.raises(FloatingPointError, match="iteration=12"):
        _run_do_train(tmp_path / "parts", "dataloader.train.nan_at=12")
    assert (tmp_path / "parts" / "last_checkpoint").read_text() == "model_0000009.pth"
    resumed = _run_do_train(tmp_path / "parts", resume=True)

    a = torch.load(tmp_path / "whole" / "model_final.pth", weights_only=True)
    b = torch.load(tmp_path / "parts" / "model_final.pth", weights_only=True)
    assert a["iteration"] == b["iteration"] == 19
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for p, q in zip(whole.parameters(), resumed.parameters()):
        assert torch.equal(p, q)
    # the optimizer state matches too (Adam moments and step counts)
    for s, t in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        for key in s:
            assert torch.equal(torch.as_tensor(s[key]), torch.as_tensor(t[key])), key


def test_resume_without_checkpoint_starts_from_scratch(tmp_path):
    _run_do_train(tmp_path / "fresh", "train.max_iter=3", resume=True)
    state = torch.load(tmp_path / "fresh" / "model_final.pth", weights_only=True)
    assert state["iteration"] == 2


def test_train_from_max_iter_runs_no_step():
    trainer = _trainer()
    trainer.train(5, 5)
    assert trainer.iter == 5
