"""A mistake in the input of tools/train_net.py, tools/convert_checkpoint.py or msm-segment
ends with status 2 and one line that names the file or key and says what to do; no
traceback. Tiny configs, a few iterations."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from msm_plugin.config import ConfigOverrideError, LazyConfig, instantiate
from msm_plugin.engine import check_eval_weights, do_train
from msm_plugin.utils import seed_all_rng
from helpers.cli_batch import run_batch
from helpers.cli_env import cli_env

ROOT = Path(__file__).resolve().parents[2]
TRAIN_NET = ROOT / "tools" / "train_net.py"
CONVERT = ROOT / "tools" / "convert_checkpoint.py"
TINY = ROOT / "tests" / "configs" / "engine_tiny.py"
TINY_EVAL = ROOT / "tests" / "configs" / "engine_tiny_eval.py"


def _run(*argv, cwd):
    """One command line in its own subprocess, as a batched case's result dict."""
    run = subprocess.run([sys.executable, *map(str, argv)], capture_output=True, text=True, env=cli_env(),
                         timeout=300, cwd=cwd)
    return {"rc": run.returncode, "stdout": run.stdout, "stderr": run.stderr}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A tiny finished run: model_0000004, model_0000009 and model_final (iteration 11)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(TINY)), [f"train.output_dir={out}", "train.max_iter=12"])
    seed_all_rng(0)
    do_train(cfg, instantiate(cfg.model), resume=False)
    assert sorted(p.name for p in out.glob("*.pth")) == ["model_0000004.pth", "model_0000009.pth", "model_final.pth"]
    return out


class _Hostile:
    def __reduce__(self):
        return (os.system, ("echo pwned > hostile_ran.txt",))


@pytest.fixture(scope="module")
def cli(finished_run, tmp_path_factory):
    """The command lines of the tests below, run in one subprocess (helpers.cli_batch: the
    interpreter and torch start once): name -> (result {"rc", "stderr", "stdout"}, the case's
    files). The batch's working directory is ``paths["cwd"]``."""
    work = tmp_path_factory.mktemp("cli")
    paths = {"cwd": work}
    for name in ("rerun", "resume"):  # copies (copy2 keeps the mtimes, so their order)
        paths[name] = Path(shutil.copytree(finished_run, work / name))
    final = paths["resume"] / "model_final.pth"
    final.write_bytes(final.read_bytes()[:1000])  # cut short, e.g. by a full disk
    paths["stale"] = paths["resume"] / ".model_0000009.pth.k2j9x8ab.tmp"  # left by a kill during a write
    paths["stale"].write_bytes(b"partial")
    paths["rerun_final"] = (paths["rerun"] / "model_final.pth").read_bytes()
    paths["cut"] = work / "cut.pth"
    paths["cut"].write_bytes((finished_run / "model_final.pth").read_bytes()[:3000])
    paths["hostile"] = work / "hostile.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "x": _Hostile()}, paths["hostile"])
    cases = {
        # the first case sets up the console log: later cases' logs go to their own stdout too
        "other_weights": [TRAIN_NET, "--config-file", TINY, "--weights", finished_run / "model_final.pth",
                          f"train.output_dir={work / 'new'}", "model.hidden=16", "train.max_iter=1"],
        "rerun": [TRAIN_NET, "--config-file", TINY, f"train.output_dir={paths['rerun']}", "train.max_iter=12"],
        "eval_no_weights": [TRAIN_NET, "--config-file", TINY_EVAL, "--eval-only", f"train.output_dir={work / 'e'}"],
        "bad_override": [TRAIN_NET, "--config-file", TINY, f"train.output_dir={work / 'o'}", "train.max_iter=abc"],
        "resume": [TRAIN_NET, "--config-file", TINY, "--resume", f"train.output_dir={paths['resume']}",
                   "train.max_iter=14"],
        "truncated": [TRAIN_NET, "--config-file", TINY, "--weights", paths["cut"], f"train.output_dir={work / 'o2'}"],
        "hostile": [CONVERT, paths["hostile"], work / "dst.pth", "--config-file", TINY],
    }
    results = run_batch([{"argv": argv} for argv in cases.values()], work)
    return dict(zip(cases, results)), paths


def _line(result, prog="train_net.py"):
    """The one-line message of a case; fails on a traceback or another status than 2."""
    text = result["stdout"][-2000:] + result["stderr"][-3000:]
    assert "Traceback" not in result["stdout"] + result["stderr"], text
    assert result["rc"] == 2, text
    last = result["stderr"].strip().splitlines()[-1]
    assert last.startswith(f"{prog}: error: "), text
    return last


# 1 ------------------------------------------------------------------------------------------
def test_rerun_without_resume_refuses_to_overwrite_a_finished_run(cli):
    results, paths = cli
    run_dir = paths["rerun"]
    line = _line(results["rerun"])
    assert f"train.output_dir={run_dir} already holds the checkpoints of a finished run (model_final.pth" in line
    assert "rerun with --resume" in line and "a new train.output_dir=" in line
    assert (run_dir / "model_final.pth").read_bytes() == paths["rerun_final"]
    assert not (run_dir / "config.yaml").exists()  # stopped before writing anything


# 3 ------------------------------------------------------------------------------------------
def test_weights_of_another_config_are_refused_listing_the_keys(finished_run, cli):
    results, paths = cli
    final = finished_run / "model_final.pth"
    run = results["other_weights"]
    line = _line(run)
    assert f"Checkpoint {final} (layout 'ours') does not fit the model; nothing was loaded." in line
    assert "0 missing, 0 unexpected, 6 shape mismatches" in line
    assert "--weights-non-strict (train.init_strict=False)" in line
    assert "  backbone.0.weight: (8, 4) vs (16, 4)" in run["stderr"]  # the listing, above the line
    assert "Starting training" not in run["stdout"] and "Model:" in run["stdout"]  # its log is captured
    assert "Skip loading" not in run["stdout"] and not (paths["cwd"] / "new" / "model_final.pth").exists()


def test_init_strict_false_starts_from_what_fits(finished_run, tmp_path, caplog):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(TINY)), [
        f"train.output_dir={tmp_path / 'new'}", "model.hidden=16", "train.max_iter=1",
        f"train.init_checkpoint={finished_run / 'model_final.pth'}", "train.init_strict=False"])
    model = instantiate(cfg.model)
    with caplog.at_level("WARNING", logger="msm_plugin.checkpoint.checkpointer"):
        do_train(cfg, model)
    assert "non-strictly: 6 tensors of another shape and 0 missing ones stay at initialisation" in caplog.text
    assert (tmp_path / "new" / "model_final.pth").is_file()  # (which tensors load: tests/test_checkpoint.py)


def test_msm_segment_refuses_weights_of_another_config(tmp_path, capsys):
    from msm_plugin.cli import segment as segment_cli
    from msm_plugin.model_zoo import DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS

    # a checkpoint of the whole shipped pipeline (its two networks), one tensor of another shape
    first = torch.load(FIRST_STAGE_WEIGHTS, weights_only=True)["model"]
    state = {"model": {f"{stage}.{k}": v for stage in ("first_stage", "second_stage") for k, v in first.items()}}
    key = next(k for k, v in state["model"].items() if v.ndim == 4)
    state["model"][key] = torch.zeros(1, 1, 1, 1)
    torch.save(state, tmp_path / "other.pth")
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((24, 32, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "d.png"), np.full((24, 32), 800, np.uint16))
    code = segment_cli.main(["--config-file", DEFAULT_CONFIG, "--weights", str(tmp_path / "other.pth"),
                      "--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.png"),
                      "--fx", "30", "--fy", "30", "--cx", "16", "--cy", "12", "--output", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'other.pth'} (layout 'ours') does not fit the model" in err and key in err


# 4 ------------------------------------------------------------------------------------------
def test_eval_only_without_weights_is_refused(cli):
    line = _line(cli[0]["eval_no_weights"])
    assert "--eval-only needs trained weights" in line and "--weights FILE.pth" in line
    assert "train.init_checkpoint" in line


def test_eval_only_of_the_refine_config_needs_both_stages_weights():
    cfg = LazyConfig.load(str(ROOT / "configs" / "tabletop" / "msmformer_rgbd_refine.py"))
    with pytest.raises(ValueError, match="model.first_stage.weights, model.second_stage.weights are empty"):
        check_eval_weights(cfg)
    cfg.model.first_stage.weights = "first.pth"
    with pytest.raises(ValueError, match="model.second_stage.weights is empty"):
        check_eval_weights(cfg)
    cfg.model.second_stage.weights = "zoomin.pth"
    check_eval_weights(cfg)  # each stage loads its own
    cfg.model.second_stage.weights = ""
    cfg.train.init_checkpoint = "whole.pth"
    check_eval_weights(cfg)  # a checkpoint of the whole model


# 12 -----------------------------------------------------------------------------------------
def test_a_wrong_typed_override_is_named(cli):
    line = _line(cli[0]["bad_override"])
    assert line == ("train_net.py: error: Override train.max_iter=abc: expected an integer (the config has 20), "
                    "got the string 'abc'.")


@pytest.mark.parametrize("override, expected", [
    ("optimizer.lr=abc", "expected a number"),
    ("dataloader.train.total_batch_size=two", "expected an integer"),
    ("train.clip_grad.enabled=yes please", "expected a bool"),
])
def test_wrong_typed_overrides_of_the_main_job(override, expected):
    cfg = LazyConfig.load(str(ROOT / "configs" / "synthetic" / "msmformer_rgbd.py"))
    with pytest.raises(ConfigOverrideError, match=f"Override {override}: {expected}"):
        LazyConfig.apply_overrides(cfg, [override])


# 13, 18 -------------------------------------------------------------------------------------
def test_resume_skips_a_truncated_last_checkpoint_and_removes_stale_temporaries(cli):
    results, paths = cli
    run_dir, stale = paths["resume"], paths["stale"]
    final = run_dir / "model_final.pth"
    run = results["resume"]
    assert run["rc"] == 0, run["stderr"][-3000:]
    log = (run_dir / "log.txt").read_text()
    assert f"Cannot resume from {final}: not a readable PyTorch checkpoint" in log
    assert f"Resumed from {run_dir / 'model_0000009.pth'}, the newest intact checkpoint" in log
    assert "Removed 1 temporary file(s) left by an interrupted checkpoint write" in log and not stale.exists()
    assert torch.load(final, weights_only=True)["iteration"] == 13  # iterations 10..13 were run


# 14 -----------------------------------------------------------------------------------------
def test_a_truncated_weights_file_is_named(cli):
    results, paths = cli
    line = _line(results["truncated"])
    assert line.startswith(f"train_net.py: error: {paths['cut']}: not a readable PyTorch checkpoint (3000 bytes;")
    assert "truncated or corrupted" in line


def test_convert_checkpoint_names_a_hostile_file(cli):
    # a truncated SRC goes through the same load_checkpoint_file (tests/test_checkpoint.py)
    results, paths = cli
    src, expected = paths["hostile"], "holds a pickled Python object (posix.system) that weights_only"
    line = _line(results["hostile"], prog="convert_checkpoint.py")
    assert line.startswith(f"convert_checkpoint.py: error: {src}: {expected}")
    work = paths["cwd"]
    assert not (work / "dst.pth").exists() and not (work / "hostile_ran.txt").exists()


# 17 -----------------------------------------------------------------------------------------
_FULL_DISK = """
import errno, runpy, sys, torch
real_save = torch.save
def save(obj, f, *args, **kwargs):  # the disk fills up at the checkpoint of iteration 9
    if isinstance(obj, dict) and obj.get("iteration") == 9:
        f.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")
    return real_save(obj, f, *args, **kwargs)
torch.save = save
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_a_full_disk_names_the_file_and_keeps_the_previous_checkpoint(tmp_path):
    out = tmp_path / "run"
    line = _line(_run("-c", _FULL_DISK, TRAIN_NET, "--config-file", TINY, f"train.output_dir={out}",
                      "train.max_iter=12", cwd=tmp_path))
    assert line.startswith(f"train_net.py: error: no space left writing {out / 'model_0000009.pth'} (No space left")
    assert f"the last checkpoint, {out / 'model_0000004.pth'}, is intact" in line and "--resume" in line
    assert sorted(p.name for p in out.iterdir() if "pth" in p.name or p.name.endswith(".tmp")) == ["model_0000004.pth"]
    assert (out / "last_checkpoint").read_text() == "model_0000004.pth"
    assert "Training stopped at iteration 9: no space left writing" in (out / "log.txt").read_text()
    assert torch.load(out / "model_0000004.pth", weights_only=True)["iteration"] == 4


# the reporting itself ------------------------------------------------------------------------
def test_report_user_errors_one_line_debug_traceback_and_workers(capsys):
    from torch.multiprocessing import ProcessExitedException

    from msm_plugin.utils.errors import UserInputError, report_user_errors

    with pytest.raises(SystemExit) as e:
        with report_user_errors("tool"):
            raise UserInputError("x.pth: bad\n  detail 1")
    assert e.value.code == 2 and capsys.readouterr().err == "  detail 1\ntool: error: x.pth: bad\n"
    with pytest.raises(UserInputError):  # --debug: the exception itself, with its traceback
        with report_user_errors("tool", debug=True):
            raise UserInputError("x.pth: bad")
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        with report_user_errors("tool"):
            1 / 0
    with pytest.raises(SystemExit) as e:  # a worker that reported its error and exited with 2
        with report_user_errors("tool"):
            raise ProcessExitedException("process 1 terminated with exit code 2", 1, 123, 2)
    assert e.value.code == 2 and capsys.readouterr().err == ""


def test_an_interrupted_stage_1_is_not_overwritten_without_resume(tmp_path):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(ROOT / "configs" / "synthetic" / "msmformer_rgbd.py")),
                                     [f"train.output_dir={tmp_path}"])
    (tmp_path / "pretrain").mkdir()
    (tmp_path / "pretrain" / "model_0000099.pth").write_bytes(b"x")
    from msm_plugin.engine import do_pretrain

    with pytest.raises(ValueError, match=r"pretrain already holds the checkpoints of an earlier run \(model_0000099.pth\)"):
        do_pretrain(cfg, resume=False)
