"""LazyCall and LazyConfig: configs are Python files (or YAML) that record calls."""
import builtins
import copy
import difflib
import os
import types
import uuid
from collections import abc
from contextlib import contextmanager
from typing import Any, Iterable, List, Optional

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf

from ..utils.errors import UserFacingError
from .instantiate import _target_name

__all__ = ["ConfigFileError", "ConfigKeyError", "ConfigOverrideError", "LazyCall", "LazyConfig", "YAML_TARGETS"]

# Config files are executed as modules of this fake package, so relative imports between
# them can be recognised and resolved to files instead of Python packages.
_CFG_PACKAGE = "msm_plugin._cfg_loader"


class LazyCall:
    """Record a call: ``LazyCall(torch.nn.Linear)(in_features=2, out_features=3)``.

    Returns a DictConfig ``{"_target_": torch.nn.Linear, "in_features": 2, ...}`` that
    ``instantiate`` turns into the object. Any value can be overridden before that.
    """

    def __init__(self, target: Any):
        if not (callable(target) or isinstance(target, str)):
            raise TypeError(f"LazyCall target must be a callable or a dotted name, got {target!r}")
        self._target = target

    def __call__(self, **kwargs: Any) -> DictConfig:
        return DictConfig(content={"_target_": self._target, **kwargs}, flags={"allow_objects": True})


def _as_config(obj: Any) -> Any:
    """Turn nested plain dicts/lists into omegaconf containers, keeping LazyCalls."""
    if isinstance(obj, (DictConfig, ListConfig)):
        return obj
    if isinstance(obj, abc.Mapping):
        return DictConfig({k: _as_config(v) for k, v in obj.items()}, flags={"allow_objects": True})
    if isinstance(obj, list):
        return ListConfig([_as_config(v) for v in obj], flags={"allow_objects": True})
    return obj


def _config_file(base_dir: str, relative_module: str, level: int) -> str:
    d = base_dir
    for _ in range(level - 1):
        d = os.path.dirname(d)
    parts = [p for p in relative_module.split(".") if p]
    path = os.path.join(d, *parts)
    if os.path.isfile(path + ".py"):
        return path + ".py"
    if os.path.isdir(path):
        return path
    raise ImportError(
        f"Relative import {'.' * level}{relative_module} from config folder {base_dir}: "
        f"no file {path}.py"
    )


@contextmanager
def _patched_import():
    """Let ``from ..common.train import train`` inside a config file load that file."""
    original = builtins.__import__

    def new_import(name, globals=None, locals=None, fromlist=(), level=0):
        pkg = (globals or {}).get("__package__") or ""
        if level == 0 or not pkg.startswith(_CFG_PACKAGE):
            return original(name, globals, locals, fromlist, level)
        here = os.path.dirname(globals["__file__"])
        target = _config_file(here, name, level)
        if os.path.isdir(target):
            # "from . import other_config": load each named file as a module.
            module = types.ModuleType(f"{_CFG_PACKAGE}.{os.path.basename(target)}")
            for item in fromlist or ():
                setattr(module, item, _load_module(_config_file(target, item, 1)))
            return module
        return _load_module(target)

    builtins.__import__ = new_import
    try:
        yield
    finally:
        builtins.__import__ = original


def _load_module(filename: str) -> types.ModuleType:
    with open(filename) as f:
        source = f.read()
    module_name = f"{_CFG_PACKAGE}.{uuid.uuid4().hex[:8]}_{os.path.basename(filename)[:-3]}"
    module = types.ModuleType(module_name)
    module.__file__ = filename
    module.__package__ = _CFG_PACKAGE
    namespace = module.__dict__
    # Compiled with its file name, so a traceback points into the config file.
    exec(compile(source, filename, "exec"), namespace)
    for key, value in list(namespace.items()):
        if not key.startswith("_") and isinstance(value, (dict, list)):
            namespace[key] = _as_config(value)
    return module


class LazyConfig:
    """Load, save and override configs. A config is a DictConfig of top-level names."""

    @staticmethod
    def load(filename: str, keys: Optional[Iterable[str]] = None) -> DictConfig:
        """Load a ``.py`` or ``.yaml`` config. With ``keys``, return only those entries.

        A config is code: loading a ``.py`` config runs it, and ``instantiate`` calls every
        ``_target_`` it names. A YAML config (the kind that travels with weights: the model
        zoo, a run's ``config.yaml``) may name only the targets of ``YAML_TARGETS`` (the
        package's models, data, evaluators and solvers, torch.nn, torch.optim, fvcore's
        schedules), checked here, unless the environment sets ``MSM_TRUST_CONFIG=1``.

        Raises:
            FileNotFoundError: no such file.
            ConfigFileError: not .py/.yaml, malformed YAML, a YAML target outside the list.
        """
        filename = os.path.abspath(os.path.expanduser(filename))
        if not os.path.isfile(filename):
            raise FileNotFoundError(f"Config file {filename} does not exist.")
        if filename.endswith(".py"):
            try:
                with _patched_import():
                    module = _load_module(filename)
            except (SyntaxError, NameError, ImportError) as e:
                raise _config_code_error(filename, e) from e
            content = {
                k: v
                for k, v in module.__dict__.items()
                if not k.startswith("_") and isinstance(v, (DictConfig, ListConfig))
            }
            cfg = DictConfig(content, flags={"allow_objects": True})
        elif filename.endswith((".yaml", ".yml")):
            cfg = _load_yaml(filename)
        else:
            raise ConfigFileError(f"Config file {filename} must end in .py, .yaml or .yml.")
        if keys is not None:
            keys = list(keys)
            missing = [k for k in keys if k not in cfg]
            if missing:
                raise ConfigFileError(f"Config file {filename} has no entries {missing}.")
            return DictConfig({k: cfg[k] for k in keys}, flags={"allow_objects": True})
        return cfg

    @staticmethod
    def save(cfg: DictConfig, filename: str) -> None:
        """Write ``cfg`` as YAML. Callables (``_target_`` and other values) become dotted names.

        The file is written with ``utils.file_io.atomic_write`` (a temporary of unpredictable
        name, then a rename that replaces a link at ``filename`` rather than following it), so a
        failed write never leaves a half-written config behind; it raises ``OutputWriteError``
        naming the file.
        """
        from ..utils.file_io import write_text

        container = LazyConfig.to_container(cfg)
        text = yaml.safe_dump(container, default_flow_style=None, sort_keys=False, width=100)
        write_text(filename, text)

    @staticmethod
    def to_container(cfg: Any) -> Any:
        """A plain, YAML-safe copy of ``cfg``: callables as dotted names, interpolations kept."""
        if isinstance(cfg, (DictConfig, ListConfig)):
            cfg = OmegaConf.to_container(cfg, resolve=False)
        return _serialisable(copy.deepcopy(cfg) if not callable(cfg) else cfg)

    @staticmethod
    def apply_overrides(cfg: DictConfig, overrides: List[str]) -> DictConfig:
        """Apply command-line overrides ``a.b=value`` (values parsed like omegaconf dot-lists:
        ``cpu`` is a string, ``1e-4`` a float, ``[1,2]`` a list, ``null`` None).

        Overriding a key that does not exist is an error naming it; ``+a.b=value`` adds it.
        The value must suit the key's current one (``ConfigOverrideError`` otherwise): a
        number for a number (an int is taken as a float, an integral float as an int), a
        bool (true/false) for a bool, a list for a list (or a string for a list of strings),
        a mapping for a mapping. A string
        key takes anything (numbers are kept as the text given); ``null`` and ``${...}``
        interpolations are always accepted, and so is any value for a key that is None now.
        """
        for override in overrides:
            if "=" not in override:
                raise ConfigOverrideError(f"Override {override!r} is not of the form key=value.")
            key, text = override.split("=", 1)
            key = key.strip()
            add = key.startswith("+")
            if add:
                key = key[1:]
            value = _parse_value(text)
            if not add:
                node = _check_key_exists(cfg, key)
                value = _check_value_type(cfg, key, node, text, value)
            OmegaConf.update(cfg, key, value, merge=False, force_add=add)
        return cfg


# What a YAML config may call unless MSM_TRUST_CONFIG=1: the name (and the module of what it
# names, so that "msm_plugin.modeling.x.os.system" is refused) must start with one of these:
# the package's model, data, evaluation and solver parts, torch's layers and optimisers,
# fvcore's schedules. Not msm_plugin.utils, .config, .engine or .cli (file writers, the
# config loader, the training loop, the CLIs).
YAML_TARGETS = (
    "msm_plugin.baselines.",
    "msm_plugin.checkpoint.pretrained.",
    "msm_plugin.data.",
    "msm_plugin.evaluation.",
    "msm_plugin.geometry.",
    "msm_plugin.inference.",
    "msm_plugin.modeling.",
    "msm_plugin.registry.",
    "msm_plugin.scenegen.",
    "msm_plugin.solver.",
    "msm_plugin.structures.",
    "torch.nn.",
    "torch.optim.",
    "fvcore.common.param_scheduler.",
)
TRUST_ENV = "MSM_TRUST_CONFIG"


class ConfigFileError(UserFacingError, ValueError):
    """A config file cannot be used: not a config, malformed, or naming a forbidden target."""


def _config_code_error(filename: str, e: BaseException) -> "ConfigFileError":
    """A SyntaxError, NameError or ImportError of a .py config, placed at its line in the
    innermost config file (a relative import of a missing config names the file it wanted)."""
    if isinstance(e, SyntaxError) and e.filename:
        where = f"{e.filename}:{e.lineno}"
        what = f"SyntaxError: {e.msg}"
    else:
        where = filename
        tb = e.__traceback__
        while tb is not None:  # the innermost frame that runs a config file
            if tb.tb_frame.f_globals.get("__package__") == _CFG_PACKAGE:
                where = f"{tb.tb_frame.f_code.co_filename}:{tb.tb_lineno}"
            tb = tb.tb_next
        what = f"{type(e).__name__}: {e}"
    return ConfigFileError(f"{where}: {what}; fix the config (a .py config runs as Python code)")


def _trusted() -> bool:
    return os.environ.get(TRUST_ENV, "") not in ("", "0")


def _targets(node: Any, prefix: str = "") -> List[tuple]:
    """(key, value) of every ``_target_`` in a plain tree."""
    found = []
    if isinstance(node, dict):
        for k, v in node.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if k == "_target_":
                found.append((key, v))
            else:
                found.extend(_targets(v, key))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            found.extend(_targets(v, f"{prefix}.{i}" if prefix else str(i)))
    return found


def _allowed(name: Any) -> bool:
    from .instantiate import locate

    if not isinstance(name, str) or "${" in name or not name.startswith(YAML_TARGETS):
        return False
    try:
        obj = locate(name)
    except Exception:  # noqa: BLE001 - not importable: instantiate will name it
        return True
    module = getattr(obj, "__module__", None) or getattr(obj, "__name__", "")
    return isinstance(module, str) and f"{module}.".startswith(YAML_TARGETS)


def _load_yaml(filename: str) -> DictConfig:
    try:
        with open(filename) as f:
            data = yaml.safe_load(f) or {}
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{filename}:{mark.line + 1}:{mark.column + 1}" if mark is not None else filename
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigFileError(f"{where}: malformed YAML ({problem}); fix the file") from None
    if not isinstance(data, dict):
        raise ConfigFileError(f"{filename}: a config is a mapping of names, got a YAML {type(data).__name__}")
    if not _trusted():
        for key, name in _targets(data):
            if not _allowed(name):
                raise ConfigFileError(
                    f"{filename}: {key}={name!r} is not allowed in a YAML config, which may only build the "
                    "package's models, data, evaluators and solvers, torch.nn, torch.optim and fvcore schedules "
                    f"(msm_plugin.config.YAML_TARGETS; a config is code: it calls what it names); if you trust "
                    f"this file, run with {TRUST_ENV}=1"
                )
    return OmegaConf.create(data, flags={"allow_objects": True})


class ConfigKeyError(UserFacingError, KeyError):
    """An override names a key the config does not have."""

    def __str__(self) -> str:  # KeyError's str() would quote the whole message
        return Exception.__str__(self)


class ConfigOverrideError(UserFacingError, ValueError, TypeError):
    """An override is malformed, or its value does not suit the key's current value."""


def _parse_value(text: str) -> Any:
    # The same YAML grammar omegaconf's from_dotlist uses (1e-4 is a float there).
    parsed = OmegaConf.from_dotlist([f"v={text}"])
    value = parsed._get_node("v")._value()
    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value)
    return value


def _all_keys(node: Any, prefix: str = "") -> List[str]:
    out = []
    if isinstance(node, DictConfig):
        for k in node.keys():
            full = f"{prefix}{k}"
            out.append(full)
            child = node._get_node(k)
            if isinstance(child, (DictConfig, ListConfig)):
                out.extend(_all_keys(child, full + "."))
    elif isinstance(node, ListConfig):
        for i in range(len(node)):
            full = f"{prefix}{i}"
            out.append(full)
            child = node._get_node(i)
            if isinstance(child, (DictConfig, ListConfig)):
                out.extend(_all_keys(child, full + "."))
    return out


def _check_key_exists(cfg: DictConfig, key: str) -> Any:
    """The node of ``key`` (a container or a value node); raises ConfigKeyError if absent."""
    node: Any = cfg
    for part in key.split("."):
        if isinstance(node, DictConfig) and part in node:
            node = node._get_node(part)
        elif isinstance(node, ListConfig) and part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node):
            node = node._get_node(int(part))
        else:
            known = _all_keys(cfg)
            close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
            hint = f" Did you mean: {', '.join(close)}?" if close else ""
            raise ConfigKeyError(
                f"Override key {key!r} does not exist in the config.{hint} "
                f"(Use +{key}=... to add a new key.)"
            )
    return node


def _describe(value: Any) -> str:
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, (list, ListConfig)):
        return f"the list {value!r}" if isinstance(value, list) else "a list"
    if isinstance(value, (dict, DictConfig)):
        return "a mapping"
    return f"the {type(value).__name__} {value!r}"


def _current_value(cfg: DictConfig, key: str, node: Any) -> Any:
    """The key's value now, interpolations resolved where they can be (raw otherwise)."""
    if isinstance(node, (DictConfig, ListConfig)):
        if node._is_none() or node._is_missing():
            return None
        if not node._is_interpolation():
            return node
    else:
        raw = node._value()
        if not (isinstance(raw, str) and "${" in raw):
            return None if raw == "???" else raw
    try:
        return OmegaConf.select(cfg, key, throw_on_resolution_failure=True)
    except Exception:  # noqa: BLE001 - an interpolation that cannot be resolved yet: no check
        return None


def _check_value_type(cfg: DictConfig, key: str, node: Any, text: str, value: Any) -> Any:
    """``value`` (parsed from ``text``), converted to suit the key's current value, or raise."""
    if value is None or (isinstance(value, str) and "${" in value):
        return value
    current = _current_value(cfg, key, node)
    if current is None:
        return value
    expected = None
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        expected = "a bool (true or false)"
    elif isinstance(current, (int, float)):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if isinstance(current, float):
                return float(value)
            # train.max_iter=1e4 parses as a float: keep an int key an int
            return int(value) if isinstance(value, float) and value.is_integer() else value
        expected = "a number" if isinstance(current, float) else "an integer"
    elif isinstance(current, str):
        # a string key: numbers and bools stay the text given (train.output_dir=2024)
        return text.strip() if isinstance(value, (bool, int, float)) else value
    elif isinstance(current, (list, tuple, ListConfig)):
        # a string may replace a list of strings (names, paths), never a list of numbers
        if isinstance(value, list) or (isinstance(value, str) and all(isinstance(v, str) for v in current)):
            return value
        expected = "a list, e.g. [1,2]"
    elif isinstance(current, (dict, DictConfig)):
        if isinstance(value, dict):
            return value
        expected = "a mapping, e.g. {a: 1}, or null"
    else:  # a callable or another object (e.g. a _target_): any value may replace it
        return value
    now = "a list" if isinstance(current, (list, ListConfig)) else (
        "a mapping" if isinstance(current, (dict, DictConfig)) else repr(current))
    raise ConfigOverrideError(
        f"Override {key}={text}: expected {expected} (the config has {now}), got {_describe(value)}."
    )


def _serialisable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _serialisable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_serialisable(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if callable(obj):
        return _target_name(obj)
    raise TypeError(
        f"Cannot save a value of type {type(obj).__name__} ({obj!r}) in a YAML config; "
        "use plain values or LazyCall."
    )
