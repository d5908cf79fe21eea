"""Event storage, the writers, single-process comm, seeding, env info, logger."""
import json
import logging
import random

import numpy as np
import pytest
import torch

from msm_plugin.utils import (
    CommonMetricPrinter,
    EventStorage,
    JSONWriter,
    TensorboardXWriter,
    collect_env_info,
    comm,
    get_event_storage,
    seed_all_rng,
    setup_logger,
    tensorboard_available,
)


def test_event_storage_history_and_smoothing():
    with pytest.raises(RuntimeError, match="EventStorage"):
        get_event_storage()
    with EventStorage(start_iter=5) as storage:
        assert get_event_storage() is storage
        for v in [1.0, 100.0, 2.0]:
            storage.put_scalar("loss", torch.tensor(v))
            storage.put_scalar("lr", v, smoothing_hint=False)
            storage.step()
        assert storage.latest()["loss"] == (2.0, 7)
        smoothed = storage.latest_with_smoothing_hint(window_size=3)
        assert smoothed["loss"][0] == 2.0  # median, not the outlier
        assert smoothed["lr"][0] == 2.0
        with pytest.raises(ValueError, match="smoothing"):
            storage.put_scalar("lr", 1.0, smoothing_hint=True)


def test_json_writer_one_object_per_line(tmp_path):
    path = tmp_path / "metrics.json"
    writer = JSONWriter(str(path))
    with EventStorage(0) as storage:
        for it in range(4):
            storage.iter = it
            storage.put_scalars(loss_mask=1.0 / (it + 1), time=0.1)
            if it % 2 == 1:
                writer.write()
        writer.write()  # nothing new: no duplicate line
    writer.close()
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 3]
    assert set(rows[0]) == {"iteration", "loss_mask", "time"}


def test_common_metric_printer_line(caplog):
    printer = CommonMetricPrinter(max_iter=100)
    with EventStorage(0) as storage, caplog.at_level(logging.INFO, logger="msm_plugin.utils.events"):
        storage.iter = 9
        storage.put_scalars(loss_ce=0.5, loss_dice=0.25, time=0.2, data_time=0.01)
        storage.put_scalar("lr", 1e-4, smoothing_hint=False)
        printer.write()
    line = caplog.records[-1].getMessage()
    for piece in ["iter: 9/100", "loss_ce: 0.5", "loss_dice: 0.25", "lr: 0.0001", "time: 0.2000 s/it", "eta: 0:00:18"]:
        assert piece in line, (piece, line)


def test_tensorboard_writer_only_when_installed(tmp_path):
    if tensorboard_available():
        TensorboardXWriter(str(tmp_path)).close()
    else:
        with pytest.raises(ImportError, match="tensorboard"):
            TensorboardXWriter(str(tmp_path))


def test_comm_single_process():
    assert comm.get_world_size() == 1 and comm.get_rank() == 0 and comm.get_local_rank() == 0
    assert comm.is_main_process()
    comm.synchronize()
    assert comm.all_gather({"a": 1}) == [{"a": 1}]
    t = torch.tensor([1.0, 2.0])
    assert comm.all_reduce(t, op="mean") is t
    with pytest.raises(ValueError, match="op"):
        comm.all_reduce(t, op="max")
    assert comm.reduce_dict({"x": torch.tensor(3.0)}) == {"x": torch.tensor(3.0)}


def test_seed_all_rng_is_reproducible():
    assert seed_all_rng(123) == 123
    a = (random.random(), np.random.rand(), torch.rand(1).item())
    seed_all_rng(123)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == a
    assert isinstance(seed_all_rng(None), int)


def test_env_info_and_logger(tmp_path):
    info = collect_env_info()
    assert "torch" in info and torch.__version__ in info and "CUDA available" in info
    logger = setup_logger(str(tmp_path), distributed_rank=1, name="msm_plugin_test_logger")
    logger.info("hello from rank 1")
    for h in logger.handlers:
        h.flush()
    assert "hello from rank 1" in (tmp_path / "log.txt.rank1").read_text()
    assert not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler) for h in logger.handlers)


def test_eval_only_setup_keeps_the_runs_config(tmp_path, monkeypatch):
    import argparse

    from msm_plugin.config import LazyConfig
    from msm_plugin.engine import defaults
    from msm_plugin.engine.defaults import default_setup
    from omegaconf import OmegaConf

    # the package loggers stay as they are (setup_logger is cached and stops propagation)
    monkeypatch.setattr(defaults, "setup_logger", lambda *a, name="", **k: logging.getLogger("msm_setup_test." + name))

    cfg = OmegaConf.create({"train": {"output_dir": str(tmp_path), "seed": 1}, "model": {"width": 16}})
    default_setup(cfg, argparse.Namespace(config_file="", eval_only=False))
    trained = (tmp_path / "config.yaml").read_text()
    cfg.model.width = 99  # evaluated with other settings: the training run's record stays
    default_setup(cfg, argparse.Namespace(config_file="", eval_only=True))
    assert (tmp_path / "config.yaml").read_text() == trained
    assert LazyConfig.load(str(tmp_path / "config_eval.yaml")).model.width == 99
    assert (tmp_path / "env_eval.txt").is_file() and (tmp_path / "env.txt").is_file()
