"""LazyConfig: load/save/reload, overrides, unknown keys, relative imports, instantiate."""
import textwrap

import pytest
import torch
from omegaconf import DictConfig

from msm_plugin.config import LazyCall as L
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.config.lazy import ConfigOverrideError
from msm_plugin.utils.errors import UserFacingError


def _write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def config_tree(tmp_path):
    _write(
        tmp_path / "common" / "train.py",
        """
        train = dict(output_dir="./output", max_iter=100, device="cpu", lr=1e-4, sizes=[1, 2])
        """,
    )
    _write(
        tmp_path / "common" / "model.py",
        """
        import torch
        from msm_plugin.config import LazyCall as L
        linear = L(torch.nn.Linear)(in_features=4, out_features=2, bias=True)
        """,
    )
    return _write(
        tmp_path / "tabletop" / "exp.py",
        """
        import torch
        from msm_plugin.config import LazyCall as L
        from ..common.train import train
        from ..common import model as model_cfg

        train.max_iter = 5
        linear = model_cfg.linear
        opt = L(torch.optim.SGD)(params=[], lr=0.1)
        nested = dict(a=dict(b=L(torch.nn.ReLU)()), c=[L(torch.nn.Identity)(), 3])
        _private = 1
        """,
    )


def test_relative_imports_and_values(config_tree):
    cfg = LazyConfig.load(str(config_tree))
    assert set(cfg.keys()) == {"train", "linear", "opt", "nested"}
    assert cfg.train.max_iter == 5 and cfg.train.output_dir == "./output"
    assert cfg.linear._target_ is torch.nn.Linear


def test_instantiate_recurses_into_dicts_and_lists(config_tree):
    cfg = LazyConfig.load(str(config_tree))
    nested = instantiate(cfg.nested)
    assert isinstance(nested["a"]["b"], torch.nn.ReLU)
    assert isinstance(nested["c"][0], torch.nn.Identity) and nested["c"][1] == 3
    linear = instantiate(cfg.linear)
    assert isinstance(linear, torch.nn.Linear) and linear.out_features == 2


def test_dotted_name_target():
    lin = instantiate({"_target_": "torch.nn.Linear", "in_features": 3, "out_features": 1})
    assert isinstance(lin, torch.nn.Linear)


def test_save_reload_round_trip(config_tree, tmp_path):
    cfg = LazyConfig.load(str(config_tree))
    out = tmp_path / "saved.yaml"
    LazyConfig.save(cfg, str(out))
    again = LazyConfig.load(str(out))
    assert again.linear._target_ == "torch.nn.modules.linear.Linear"
    assert LazyConfig.to_container(again) == LazyConfig.to_container(cfg)
    # The reloaded YAML still builds the same objects.
    assert isinstance(instantiate(again.linear), torch.nn.Linear)
    out2 = tmp_path / "saved2.yaml"
    LazyConfig.save(again, str(out2))
    assert out.read_text() == out2.read_text()


@pytest.mark.parametrize(
    "override, key, expected",
    [
        ("train.device=cuda", "device", "cuda"),
        ("train.lr=1e-4", "lr", 1e-4),
        ("train.max_iter=7", "max_iter", 7),
        ("train.sizes=[3,4,5]", "sizes", [3, 4, 5]),
        ("train.output_dir=null", "output_dir", None),
        ("train.device=true", "device", "true"),  # a string key keeps the text
        ("train.output_dir=2024", "output_dir", "2024"),
        ("train.lr=0.5", "lr", 0.5),
        ("train.lr=1", "lr", 1.0),  # an int where a float is expected
        ("train.max_iter=1e4", "max_iter", 10000),  # an integral float for an int
        ("+train.flag=true", "flag", True),
    ],
)
def test_override_types(config_tree, override, key, expected):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(config_tree)), [override])
    value = cfg.train[key]
    if isinstance(expected, list):
        assert list(value) == expected
    else:
        assert value == expected and type(value) is type(expected)


def test_override_inside_lazycall_and_list(config_tree):
    cfg = LazyConfig.apply_overrides(
        LazyConfig.load(str(config_tree)), ["linear.out_features=9", "nested.c.1=4"]
    )
    assert instantiate(cfg.linear).out_features == 9
    assert cfg.nested.c[1] == 4


def test_unknown_key_names_it_and_suggests(config_tree):
    cfg = LazyConfig.load(str(config_tree))
    with pytest.raises(KeyError) as e:
        LazyConfig.apply_overrides(cfg, ["train.max_iters=3"])
    assert "train.max_iters" in str(e.value) and "train.max_iter" in str(e.value)
    LazyConfig.apply_overrides(cfg, ["+train.new_key=3"])
    assert cfg.train.new_key == 3


@pytest.mark.parametrize(
    "override, expected",
    [
        ("train.max_iter=abc", "train.max_iter=abc: expected an integer (the config has 5), got the string 'abc'"),
        ("train.lr=abc", "train.lr=abc: expected a number (the config has 0.0001), got the string 'abc'"),
        ("train.sizes=3", "train.sizes=3: expected a list"),
        ("train.max_iter=[1,2]", "train.max_iter=[1,2]: expected an integer"),
        ("train.flag=1", "train.flag=1: expected a bool (true or false) (the config has True), got the int 1"),
        ("train.opts=two", "train.opts=two: expected a mapping"),
        ("train.alias=abc", "train.alias=abc: expected an integer (the config has 5)"),  # ${train.max_iter}
    ],
)
def test_a_wrong_typed_override_names_key_value_and_type(config_tree, override, expected):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(config_tree)), [
        "+train.flag=true", "+train.opts={a: 1}", "+train.alias=${train.max_iter}", "+train.none=null"])
    with pytest.raises(ConfigOverrideError) as e:
        LazyConfig.apply_overrides(cfg, [override])
    assert expected in str(e.value)
    assert isinstance(e.value, TypeError) and isinstance(e.value, UserFacingError)


def test_null_interpolations_and_none_keys_are_accepted(config_tree):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(config_tree)), ["+train.none=null", "+train.alias=${train.max_iter}"])
    cfg = LazyConfig.apply_overrides(cfg, [
        "train.max_iter=null", "train.none=abc", "train.alias=7", "train.lr=${train.alias}", "linear._target_=torch.nn.Identity"])
    assert cfg.train.max_iter is None and cfg.train.none == "abc" and cfg.train.lr == 7
    assert cfg.linear._target_ == "torch.nn.Identity"


def test_bad_override_form(config_tree):
    with pytest.raises(ValueError, match="key=value"):
        LazyConfig.apply_overrides(LazyConfig.load(str(config_tree)), ["train.max_iter"])


def test_yaml_load_and_missing_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("model:\n  _target_: torch.nn.Linear\n  in_features: 2\n  out_features: 2\n")
    cfg = LazyConfig.load(str(p))
    assert isinstance(cfg, DictConfig)
    assert isinstance(instantiate(cfg.model), torch.nn.Linear)
    with pytest.raises(FileNotFoundError, match="nope.py"):
        LazyConfig.load(str(tmp_path / "nope.py"))


def test_lazycall_rejects_non_callable():
    with pytest.raises(TypeError):
        L(3)


def test_instantiate_error_names_target():
    with pytest.raises(TypeError, match="Linear"):
        instantiate(L(torch.nn.Linear)(in_features=2, wrong=1))
