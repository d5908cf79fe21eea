"""Every user error of train_net.py, model_info.py and convert_checkpoint.py ends in exit
status 2 and one line naming the file, key or value; none runs code it was not asked to.
The cases run as command lines, batched in one subprocess (tests/cli_batch.py)."""
import os
import re
import shutil
from pathlib import Path

import pytest
import torch

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import do_train
from msm_plugin.utils import seed_all_rng
from helpers.cli_batch import one_line, run_batch

ROOT = Path(__file__).resolve().parents[2]
TRAIN_NET, MODEL_INFO, CONVERT = (ROOT / "tools" / n for n in ("train_net.py", "model_info.py", "convert_checkpoint.py"))
TINY = ROOT / "tests" / "configs" / "engine_tiny.py"
MAIN = ROOT / "configs" / "tabletop" / "msmformer_rgbd.py"


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """(name -> result, work folder) for every case, run in one subprocess."""
    work = tmp_path_factory.mktemp("cli")
    # a finished tiny run (AdamW), with a planted config.yaml beside its weights that would make a folder
    run = work / "run"
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(TINY)), [f"train.output_dir={run}", "train.max_iter=6"])
    seed_all_rng(0)
    do_train(cfg, instantiate(cfg.model), resume=False)
    (run / "config.yaml").write_text(f"model:\n  _target_: os.makedirs\n  name: {work / 'marker_yaml'}\n")
    shutil.copytree(run, work / "run_sgd")
    shutil.copytree(run, work / "run_untagged")
    (work / "run_untagged" / "last_checkpoint").unlink()
    files = {
        "syntax.py": "x = dict(a=1\n",
        "name.py": "x = dict(a=undefined_name)\n",
        "import.py": "import no_such_module_h7\n",
        "relative.py": "from .no_such_config import train\n",
        "notaconfig.txt": "x",
        "bad.yaml": "model: [1\n",
        "notrain.yaml": "model:\n  _target_: torch.nn.Linear\n  in_features: 2\n  out_features: 3\n",
        "evil.yaml": f"model:\n  _target_: os.makedirs\n  name: {work / 'marker_evil'}\n",
        "sgd.py": (f"import torch\nfrom msm_plugin.config import LazyCall as L, LazyConfig\n"
                   f"_c = LazyConfig.load({str(TINY)!r})\nmodel, train, dataloader, lr_multiplier = _c.model, _c.train, "
                   "_c.dataloader, _c.lr_multiplier\noptimizer = L(torch.optim.SGD)(params=_c.optimizer.params, lr=0.01, "
                   "momentum=0.9)\n"),
        "a_file": "x",
        "bad_sample.py": ("import torch\nfrom msm_plugin.utils.errors import UserInputError\n"
                          "class BadSample(torch.utils.data.Dataset):\n    def __len__(self):\n        return 4\n"
                          "    def __getitem__(self, i):\n        raise UserInputError(f'sample {i}.png: unreadable; "
                          "fix or remove it')\n"),
        "worker.py": (f"import torch\nfrom msm_plugin.config import LazyCall as L, LazyConfig\nfrom .bad_sample import "
                      f"BadSample\n_c = LazyConfig.load({str(TINY)!r})\nmodel, train, optimizer, lr_multiplier = _c.model, "
                      "_c.train, _c.optimizer, _c.lr_multiplier\ndataloader = dict(train=L(torch.utils.data.DataLoader)("
                      "dataset=L(BadSample)(), batch_size=1, num_workers=1, collate_fn=list))\n"),
    }
    for name, text in files.items():
        (work / name).write_text(text)
    (work / "planted").mkdir()
    (work / "victim.txt").write_text("victim")
    os.symlink(work / "victim.txt", work / "planted" / "log.txt")
    out = f"train.output_dir={work / 'out'}"
    t = [TRAIN_NET, "--config-file"]
    cases = {
        "syntax": [*t, work / "syntax.py"],
        "name": [*t, work / "name.py"],
        "import": [*t, work / "import.py"],
        "relative": [*t, work / "relative.py"],
        "txt": [*t, work / "notaconfig.txt"],
        "yaml": [*t, work / "bad.yaml"],
        "notrain": [*t, work / "notrain.yaml"],
        "evil_yaml": [*t, work / "evil.yaml"],
        "keyword": [*t, TINY, out, "+model.no_such_argument=3"],
        "model_null": [*t, TINY, out, "model=null"],
        "max_iter_0": [*t, TINY, out, "train.max_iter=0"],
        "max_iter_neg": [*t, TINY, out, "train.max_iter=-5"],
        "period_0": [*t, TINY, out, "train.checkpointer.period=0"],
        "tpu": [*t, TINY, out, "train.device=tpu"],
        "interp": [*t, TINY, out, "train.max_iter=${no.such.key}"],
        "empty_out": [*t, TINY, "train.output_dir="],
        "file_out": [*t, TINY, f"train.output_dir={work / 'a_file'}"],
        "gpus_0": [*t, TINY, "--num-gpus", "0", out],
        "dist_url": [*t, TINY, "--num-gpus", "2", "--dist-url", "notaurl", out],
        "pixel_mean": [*t, MAIN, out, "model.pixel_mean=abc"],
        "planted_log": [*t, TINY, f"train.output_dir={work / 'planted'}", "train.max_iter=2"],
        "eval_planted_config": [*t, TINY, "--eval-only", "--weights", run / "model_final.pth", "model.hidden=16",
                                f"train.output_dir={work / 'eval'}"],
        "worker": [*t, work / "worker.py", f"train.output_dir={work / 'worker_out'}"],
        "resume_sgd": [*t, work / "sgd.py", "--resume", f"train.output_dir={work / 'run_sgd'}", "train.max_iter=8"],
        "info_missing": [MODEL_INFO, work / "missing.py"],
        "info_key": [MODEL_INFO, TINY, "model.hiddn=3"],
        "info_type": [MODEL_INFO, TINY, "model.hidden=abc"],
        "info_nomodel": [MODEL_INFO, TINY, "model=null"],
        "convert_folder": [CONVERT, run / "model_final.pth", work, "--config-file", TINY],
        "convert_missing": [CONVERT, run / "model_final.pth", work / "no" / "x.pth", "--config-file", TINY],
    }
    if not torch.cuda.is_available():
        cases["cuda"] = [*t, TINY, out, "train.device=cuda"]
    runs = [{"argv": a} for a in cases.values()]
    cases["resume_untagged"] = [*t, TINY, "--resume", f"train.output_dir={work / 'run_untagged'}", "train.max_iter=6"]
    cases["debug_env"] = [*t, TINY, "model=null"]
    cases["no_config"] = [TRAIN_NET]
    runs += [{"argv": cases["resume_untagged"]}, {"argv": cases["debug_env"], "env": {"MSM_DEBUG": "1"}},
             {"argv": cases["no_config"]}]
    found = run_batch(runs, work)
    return dict(zip(cases, found)), work


@pytest.mark.parametrize(
    "case, expected",
    [
        ("syntax", r"syntax\.py:1: SyntaxError: '\(' was never closed; fix the config"),
        ("name", r"name\.py:1: NameError: name 'undefined_name' is not defined"),
        ("import", r"import\.py:1: ModuleNotFoundError: No module named 'no_such_module_h7'"),
        ("relative", r"relative\.py:1: ImportError: Relative import \.no_such_config"),
        ("txt", r"notaconfig\.txt must end in \.py, \.yaml or \.yml"),
        ("yaml", r"bad\.yaml:2:1: malformed YAML"),
        ("notrain", r"notrain\.yaml has no 'train' entry"),
        ("evil_yaml", r"evil\.yaml: model\._target_='os\.makedirs' is not allowed in a YAML config.*MSM_TRUST_CONFIG=1"),
        ("keyword", r"model: .*ToyRegressor does not take these arguments \(got an unexpected keyword argument 'no_such_argument'\)"),
        ("model_null", r"has no 'model' entry \(or it is null\)"),
        ("max_iter_0", r"train\.max_iter=0: must be a positive integer"),
        ("max_iter_neg", r"train\.max_iter=-5: must be a positive integer"),
        ("period_0", r"train\.checkpointer\.period=0: must be a positive integer"),
        ("tpu", r"train\.device='tpu': not a device of this package; use train\.device=cpu or cuda"),
        ("cuda", r"train\.device='cuda': CUDA is not available on this machine; use train\.device=cpu"),
        ("interp", r"train\.max_iter: Interpolation key 'no\.such\.key' not found"),
        ("empty_out", r"train\.output_dir is empty"),
        ("file_out", r"output folder '.*a_file' is a file; choose another folder"),
        ("gpus_0", r"--num-gpus \(0\) and --num-machines \(1\) must be >= 1"),
        ("dist_url", r"--dist-url 'notaurl' is not a URL"),
        ("pixel_mean", r"Override model\.pixel_mean=abc: expected a list"),
        ("planted_log", r"cannot append to .*planted/log\.txt: it is a symbolic link"),
        ("eval_planted_config", r"does not fit the model.*Its run's config may be .*run/config\.yaml \(not loaded"),
        ("worker", r"^train_net\.py: error: sample 0\.png: unreadable; fix or remove it$"),
        ("resume_sgd", r"run_sgd/model_final\.pth: its 'optimizer' state does not fit this run's SGD \(its parameter groups lack .*momentum"),
    ],
)
def test_train_net_user_errors_end_in_one_line(results, case, expected):
    found, work = results
    if case not in found:
        pytest.skip("CUDA is available here")
    line = one_line(found[case], "train_net.py")
    assert re.search(expected, line), line


def test_resume_without_last_checkpoint_continues_and_msm_debug_shows_the_traceback(results):
    found, work = results
    resumed = found["resume_untagged"]
    assert resumed["rc"] == 0, resumed["stderr"][-3000:]
    assert "last_checkpoint is missing: resuming from the newest checkpoint" in resumed["stdout"] + resumed["stderr"]
    debug = found["debug_env"]
    assert debug["rc"] == 1 and "Traceback" in debug["stderr"] and "UserInputError" in debug["stderr"]
    assert found["no_config"]["rc"] == 2 and "--config-file is required" in found["no_config"]["stderr"]


def test_no_planted_file_was_run_or_written_through(results):
    found, work = results
    assert not (work / "marker_yaml").exists() and not (work / "marker_evil").exists()
    assert (work / "victim.txt").read_text() == "victim"
    assert not (work / "out").exists() or not any((work / "out").glob("*.pth"))  # max_iter=-5 trained nothing


@pytest.mark.parametrize(
    "case, prog, expected",
    [
        ("info_missing", "model_info.py", r"Config file .*missing\.py does not exist"),
        ("info_key", "model_info.py", r"Override key 'model\.hiddn' does not exist in the config\. Did you mean: model\.hidden"),
        ("info_type", "model_info.py", r"Override model\.hidden=abc: expected an integer"),
        ("info_nomodel", "model_info.py", r"has no 'model' entry"),
        ("convert_folder", "convert_checkpoint.py", r"DST .* is a folder: give a file name"),
        ("convert_missing", "convert_checkpoint.py", r"DST .*no/x\.pth: its folder .*/no does not exist"),
    ],
)
def test_model_info_and_convert_checkpoint_user_errors(results, case, prog, expected):
    line = one_line(results[0][case], prog)
    assert re.search(expected, line), line
