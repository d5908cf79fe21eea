"""tools/train_net.py: the command line, CPU DDP on gloo, evaluation during and after training."""
import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import do_test, do_train
from msm_plugin.utils import seed_all_rng
from helpers.cli_env import cli_env

ROOT = Path(__file__).resolve().parents[2]
TRAIN_NET = ROOT / "tools" / "train_net.py"
TINY = ROOT / "tests" / "configs" / "engine_tiny.py"
TINY_EVAL = ROOT / "tests" / "configs" / "engine_tiny_eval.py"


def test_help_lists_every_flag():
    out = subprocess.run(
        [sys.executable, str(TRAIN_NET), "--help"], capture_output=True, text=True, env=cli_env(), timeout=120
    )
    assert out.returncode == 0, out.stderr
    for flag in ["--config-file", "--resume", "--eval-only", "--num-gpus", "--num-machines",
                 "--machine-rank", "--dist-url", "--weights", "--weights-non-strict", "--debug", "KEY=VALUE"]:
        assert flag in out.stdout, flag


def test_two_gloo_workers_keep_parameters_identical(tmp_path):
    out_dir = tmp_path / "ddp"
    cmd = [sys.executable, str(TRAIN_NET), "--num-gpus", "2", "--config-file", str(TINY),
           f"train.output_dir={out_dir}", "train.max_iter=6", "train.device=cpu"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(), timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]

    fingerprints = {}
    for rank, name in [(0, "log.txt"), (1, "log.txt.rank1")]:
        text = (out_dir / name).read_text()
        assert "World size: 2" in text
        fingerprints[rank] = re.search(rf"Rank {rank} parameter fingerprint: (\w+)", text).group(1)
    assert fingerprints[0] == fingerprints[1]
    assert "Parameters identical on all 2 workers" in (out_dir / "log.txt").read_text()

    # the output folder of a run: config, environment, metrics, checkpoints
    assert "max_iter: 6" in (out_dir / "config.yaml").read_text()
    assert "torch" in (out_dir / "env.txt").read_text()
    rows = [json.loads(line) for line in (out_dir / "metrics.json").read_text().splitlines()]
    assert rows[-1]["iteration"] == 5 and "loss_mse" in rows[-1] and "lr" in rows[-1]
    assert (out_dir / "last_checkpoint").read_text() == "model_final.pth"
    ckpt = torch.load(out_dir / "model_final.pth", weights_only=True)
    assert not any(k.startswith("module.") for k in ckpt["model"])  # saved unwrapped


def _cfg(path, out_dir, *overrides):
    cfg = LazyConfig.load(str(path))
    return LazyConfig.apply_overrides(cfg, [f"train.output_dir={out_dir}", *overrides])


def test_periodic_and_final_evaluation_reach_metrics_json(tmp_path):
    cfg = _cfg(TINY_EVAL, tmp_path, "train.max_iter=12")
    seed_all_rng(0)
    model = instantiate(cfg.model)
    do_train(cfg, model, resume=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.json").read_text().splitlines()]
    evaluated = [r["iteration"] for r in rows if "toy/mse" in r]
    assert evaluated == [4, 9, 12]  # every 5 iterations, then after training
    assert all(r["toy/count"] == 12.0 for r in rows if "toy/count" in r)
    assert model.training


def test_eval_only_loads_weights(tmp_path):
    cfg = _cfg(TINY_EVAL, tmp_path / "train", "train.max_iter=8", "train.eval_period=0")
    seed_all_rng(0)
    model = instantiate(cfg.model)
    do_train(cfg, model, resume=False)
    expected = do_test(cfg, model)["toy"]["mse"]

    cmd = [sys.executable, str(TRAIN_NET), "--config-file", str(TINY_EVAL), "--eval-only",
           "--weights", str(tmp_path / "train" / "model_final.pth"), f"train.output_dir={tmp_path / 'eval'}", "train.seed=7"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(), timeout=120, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    log = (tmp_path / "eval" / "log.txt").read_text()
    results = ast.literal_eval(re.search(r"Results on toy: (\{.*\})", log).group(1))
    assert results["mse"] == pytest.approx(expected, rel=1e-6)
    # the evaluation records its config beside a training run's, never over it
    assert "model_final.pth" in (tmp_path / "eval" / "config_eval.yaml").read_text()
    assert not (tmp_path / "eval" / "config.yaml").exists()


def test_do_test_without_test_set_returns_empty(tmp_path):
    cfg = _cfg(TINY, tmp_path)
    assert do_test(cfg, instantiate(cfg.model)) == {}


def test_bad_override_names_the_key(tmp_path):
    with pytest.raises(KeyError, match="train.max_itr"):
        _cfg(TINY, tmp_path, "train.max_itr=3")


def test_bf16_training_says_which_precision_ran_and_why(tmp_path):
    """train.amp=bf16 on a CPU without native bf16 (simulated): it trains, warns once, and
    log.txt and env.txt name the precision and the reason."""
    out_dir = tmp_path / "bf16"
    cmd = [sys.executable, str(TRAIN_NET), "--config-file", str(TINY), f"train.output_dir={out_dir}",
           "train.max_iter=2", "train.amp=bf16"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(MSM_BF16_NATIVE="0"), timeout=120,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    log = (out_dir / "log.txt").read_text()
    assert "Training precision: bf16 (bf16 as requested, emulated (MSM_BF16_NATIVE=0))" in log
    assert log.count("has no native bf16") == 1 and "slower than fp32" in log
    env = (out_dir / "env.txt").read_text()
    assert "training precision  bf16: bf16 as requested, emulated" in env and "train.amp=bf16" in env
    bad = subprocess.run(cmd[:4] + [f"train.output_dir={tmp_path / 'bad'}", "train.max_iter=2", "train.amp=half"],
                         capture_output=True, text=True, env=cli_env(), timeout=120, cwd=tmp_path)
    assert bad.returncode != 0 and "train.amp='half': expected one of fp32, bf16, fp16, auto" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_launch_and_data_mistakes_end_in_one_line_before_any_iteration(tmp_path):
    """--dist-url with port 0 (the first worker would listen on a port the others never
    learn: a 30-minute hang) or without a port, a bad --dist-timeout, and a dataset without
    samples each stop with one line; the empty dataset before any iteration."""
    from helpers.cli_batch import one_line, run_batch

    empty_root = tmp_path / "datasets"
    (empty_root / "tabletop" / "training_set").mkdir(parents=True)
    model_cfg = ROOT / "configs" / "tabletop" / "msmformer_rgbd.py"
    two, out = [TRAIN_NET, "--config-file", TINY, "--num-gpus", "2"], f"train.output_dir={tmp_path / 'ddp'}"
    cases = {  # KEY=VALUE overrides come last: every word after the first is an override
        "port0": [*two, "--dist-url", "tcp://127.0.0.1:0", out],
        "no_port": [*two, "--dist-url", "tcp://127.0.0.1", out],
        "timeout0": [*two, "--dist-timeout", "0", out],
        "empty": [TRAIN_NET, "--config-file", model_cfg, f"train.output_dir={tmp_path / 'empty'}", "train.device=cpu"],
        "no_dicts": [TRAIN_NET, "--config-file", model_cfg, f"train.output_dir={tmp_path / 'none'}",
                     "train.device=cpu", "dataloader.train.dataset=[]"],
    }
    found = dict(zip(cases, run_batch([{"argv": argv, "env": {"MSM_DATASETS": str(empty_root)}}
                                       for argv in cases.values()], tmp_path)))
    assert re.search(r"--dist-url 'tcp://127\.0\.0\.1:0' has port 0.*free port in 1-65535.*--dist-url auto",
                     one_line(found["port0"], "train_net.py"))
    assert re.search(r"--dist-url 'tcp://127\.0\.0\.1' has no port", one_line(found["no_port"], "train_net.py"))
    assert re.search(r"--dist-timeout: '0' must be a positive number of seconds",
                     one_line(found["timeout0"], "train_net.py"))
    line = one_line(found["empty"], "train_net.py")
    assert re.search(r"dataset 'tabletop_train' has no samples in '.*datasets/tabletop'.*\$MSM_DATASETS", line), line
    assert re.search(r"dataset is an empty list of dicts", one_line(found["no_dicts"], "train_net.py"))
    for name in ("empty", "none"):
        assert not (tmp_path / name / "metrics.json").exists() and not list((tmp_path / name).glob("model_*.pth"))


def test_an_unreachable_dist_url_times_out_in_seconds(tmp_path):
    """Two workers at an address no machine answers (192.0.2.1, TEST-NET-1) give up after
    --dist-timeout with one line, instead of torch's 30-minute store timeout."""
    import time

    from msm_plugin.engine.launch import find_free_port

    url = f"tcp://192.0.2.1:{find_free_port()}"
    cmd = [sys.executable, str(TRAIN_NET), "--config-file", str(TINY), "--num-gpus", "2", "--dist-url", url,
           "--dist-timeout", "1", f"train.output_dir={tmp_path / 'out'}"]
    t0 = time.monotonic()
    run = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(), timeout=240, cwd=tmp_path)
    elapsed = time.monotonic() - t0
    text = run.stdout[-2000:] + run.stderr[-3000:]
    assert run.returncode == 2 and "Traceback" not in run.stderr, text
    last = run.stderr.strip().splitlines()[-1]
    assert re.fullmatch(rf"train_net\.py: error: launch: the 2 workers did not meet at --dist-url {re.escape(url)} "
                        r"within 1 s \(--dist-timeout\): .*check the address and port.*", last), text
    assert elapsed < 60, f"{elapsed:.0f} s"  # spawning two workers, then 1 s of waiting
