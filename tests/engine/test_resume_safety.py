"""--resume never restarts from iteration 0 in a folder that holds checkpoints, and a resumed
run's metrics.json holds each iteration once."""
import json
import shutil
from pathlib import Path

import pytest

from msm_plugin.checkpoint import CheckpointReadError
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import do_train
from msm_plugin.utils import seed_all_rng

TINY = Path(__file__).resolve().parents[2] / "tests" / "configs" / "engine_tiny.py"


def _train(out, resume):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(TINY)), [f"train.output_dir={out}", "train.max_iter=12"])
    seed_all_rng(0)
    do_train(cfg, instantiate(cfg.model), resume=resume)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "run"
    _train(out, resume=False)
    return out


@pytest.mark.parametrize("tag", ["missing", "empty", "deleted"])
def test_resume_without_a_usable_last_checkpoint_takes_the_newest_checkpoint(finished, tmp_path, tag, caplog):
    run = Path(shutil.copytree(finished, tmp_path / "run"))
    (run / "model_final.pth").unlink()  # killed after model_0000009 and after metrics of iteration 11
    if tag == "missing":
        (run / "last_checkpoint").unlink()
    elif tag == "empty":
        (run / "last_checkpoint").write_text("")
    else:
        (run / "last_checkpoint").write_text("model_final.pth")
    early = (run / "model_0000004.pth").read_bytes()
    with caplog.at_level("WARNING"):
        _train(run, resume=True)
    assert any("resuming from the newest checkpoint" in r.getMessage() and "model_0000009.pth" in r.getMessage()
               for r in caplog.records)
    assert (run / "model_0000004.pth").read_bytes() == early  # not retrained from 0 over it
    iterations = [json.loads(line)["iteration"] for line in (run / "metrics.json").read_text().splitlines()]
    assert iterations == sorted(set(iterations)) and iterations[-1] == 11  # each once, in order


def test_resume_refuses_when_no_checkpoint_there_can_be_read(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model_0000004.pth").write_bytes(b"cut short")
    with pytest.raises(CheckpointReadError, match=f"Cannot resume: no intact checkpoint in {run}"):
        _train(run, resume=True)
