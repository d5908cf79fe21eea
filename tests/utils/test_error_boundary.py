"""The one error boundary (utils.errors.report_user_errors) and the errors it reports: config
files, YAML targets, instantiate arguments, DataLoader workers, Ctrl-C, MSM_DEBUG."""
from pathlib import Path
import glob
import os

import pytest
import torch

from msm_plugin.config import ConfigFileError, LazyConfig, instantiate
from msm_plugin.config.instantiate import InstantiateError
from msm_plugin.utils.errors import UserInputError, report_user_errors

ROOT = str(Path(__file__).resolve().parents[2])


def _reported(capsys, fn, **kwargs):
    with pytest.raises(SystemExit) as e:
        with report_user_errors("tool", **kwargs):
            fn()
    return e.value.code, capsys.readouterr().err


def test_ctrl_c_exits_130_with_one_line_and_msm_debug_shows_tracebacks(capsys, monkeypatch):
    def interrupted():
        raise KeyboardInterrupt

    code, err = _reported(capsys, interrupted)
    assert code == 130 and err.strip() == "tool: interrupted"

    def user_error():
        raise UserInputError("x.yaml: bad value")

    monkeypatch.setenv("MSM_DEBUG", "1")
    with pytest.raises(UserInputError):
        with report_user_errors("tool"):
            user_error()
    monkeypatch.setenv("MSM_DEBUG", "0")
    code, err = _reported(capsys, user_error)
    assert code == 2 and err == "tool: error: x.yaml: bad value\n"


class _BadSample(torch.utils.data.Dataset):
    def __len__(self):
        return 2

    def __getitem__(self, i):
        raise UserInputError(f"sample {i}.png: depth has 3 channels; give a 1-channel depth map")


def test_a_bad_sample_read_in_a_dataloader_worker_shows_its_own_line(capsys):
    loader = torch.utils.data.DataLoader(_BadSample(), batch_size=1, num_workers=1)
    code, err = _reported(capsys, lambda: next(iter(loader)))
    assert code == 2 and err == "tool: error: sample 0.png: depth has 3 channels; give a 1-channel depth map\n"

    class _Bug(_BadSample):
        def __getitem__(self, i):
            return {}["missing"]

    with pytest.raises(KeyError, match="Caught KeyError in DataLoader worker"):  # a bug keeps its traceback
        with report_user_errors("tool"):
            next(iter(torch.utils.data.DataLoader(_Bug(), batch_size=1, num_workers=1)))


def _yaml(tmp_path, target, extra=""):
    path = tmp_path / "downloaded.yaml"
    path.write_text(f"model:\n  _target_: {target}\n{extra}")
    return str(path)


@pytest.mark.parametrize("target", ["os.makedirs", "msm_plugin.modeling.matcher.torch.load", "builtins.exec",
                                    "torch.hub.load", "msm_plugin.utils.file_io.write_text", "'${x}'"])
def test_a_yaml_config_builds_only_allow_listed_targets(tmp_path, monkeypatch, target):
    marker = tmp_path / "marker"
    monkeypatch.delenv("MSM_TRUST_CONFIG", raising=False)
    with pytest.raises(ConfigFileError, match=r"model\._target_=.* is not allowed in a YAML config.*MSM_TRUST_CONFIG=1"):
        LazyConfig.load(_yaml(tmp_path, target, f"  name: {marker}\n"))
    assert not marker.exists()


def test_trusted_yaml_and_the_model_zoo_load(tmp_path, monkeypatch):
    marker = tmp_path / "marker"
    monkeypatch.setenv("MSM_TRUST_CONFIG", "1")  # the documented opt-out: configs are code
    instantiate(LazyConfig.load(_yaml(tmp_path, "os.makedirs", f"  name: {marker}\n")).model)
    assert marker.is_dir()
    monkeypatch.delenv("MSM_TRUST_CONFIG")
    zoo = sorted(glob.glob(os.path.join(ROOT, "msm_plugin", "model_zoo", "*.yaml")))
    assert zoo
    for path in zoo:  # the package's own YAML configs stay within the list
        assert "model" in LazyConfig.load(path)
    for name in ("synthetic/msmformer_rgbd_real.py", "tabletop/msmformer_rgbd_refine.py"):  # and a run's config.yaml
        LazyConfig.save(LazyConfig.load(os.path.join(ROOT, "configs", name)), str(tmp_path / "config.yaml"))
        assert "model" in LazyConfig.load(str(tmp_path / "config.yaml"))
    cfg = LazyConfig.load(_yaml(tmp_path, "torch.nn.Linear", "  in_features: 2\n  out_features: 3\n"))
    assert isinstance(instantiate(cfg.model), torch.nn.Linear)


@pytest.mark.parametrize(
    "source, expected",
    [
        ("x = dict(a=1\n", r"bad\.py:1: SyntaxError: '\(' was never closed"),
        ("x = dict(a=undefined_name)\n", r"bad\.py:1: NameError: name 'undefined_name' is not defined"),
        ("import no_such_module_h7\n", r"bad\.py:1: ModuleNotFoundError: No module named 'no_such_module_h7'"),
        ("from .no_such_config import train\n", r"bad\.py:1: ImportError: Relative import \.no_such_config .*no_such_config\.py"),
    ],
    ids=["syntax", "name", "import", "relative"],
)
def test_a_broken_python_config_is_named_at_its_line(tmp_path, source, expected):
    (tmp_path / "bad.py").write_text(source)
    with pytest.raises(ConfigFileError, match=expected):
        LazyConfig.load(str(tmp_path / "bad.py"))


def test_malformed_yaml_and_unknown_keywords_are_named(tmp_path):
    (tmp_path / "bad.yaml").write_text("model: [1\n")
    with pytest.raises(ConfigFileError, match=r"bad\.yaml:2:1: malformed YAML"):
        LazyConfig.load(str(tmp_path / "bad.yaml"))
    cfg = LazyConfig.load(os.path.join(ROOT, "configs", "tabletop", "msmformer_rgbd.py"))
    cfg.model.backbone.no_such_argument = 3
    with pytest.raises(InstantiateError, match=r"^model\.backbone: BACKBONE '\w+' does not take .*'no_such_argument'"):
        instantiate(cfg.model)
    with pytest.raises(InstantiateError, match=r"^model: _target_ Cannot locate 'torch\.nn\.NoSuch'"):
        instantiate(LazyConfig.load(_yaml(tmp_path, "torch.nn.NoSuch")).model)
