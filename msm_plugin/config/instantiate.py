"""Turn recorded calls (dicts with a ``_target_``) into objects."""
import importlib
from collections import abc
from typing import Any

from omegaconf import DictConfig, ListConfig


def locate(name: str) -> Any:
    """Import a dotted name such as ``"torch.optim.AdamW"`` and return the object.

    The longest importable module prefix is imported; the rest is walked as attributes.
    """
    parts = name.split(".")
    module, index = None, 0
    for i in range(len(parts), 0, -1):
        try:
            module = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        index = i
        break
    if module is None:
        raise ImportError(f"Cannot locate {name!r}: no importable module prefix.")
    obj = module
    for attr in parts[index:]:
        try:
            obj = getattr(obj, attr)
        except AttributeError:
            raise ImportError(
                f"Cannot locate {name!r}: {'.'.join(parts[:index])!r} has no attribute {attr!r}."
            ) from None
    return obj


def _target_name(target: Any) -> str:
    if isinstance(target, str):
        return target
    return f"{getattr(target, '__module__', '?')}.{getattr(target, '__qualname__', repr(target))}"


def instantiate(cfg: Any) -> Any:
    """Build objects from a config, depth first.

    - A dict (or DictConfig) with ``_target_`` is called: ``target(**instantiated other keys)``.
      ``_target_`` may be a callable or a dotted name.
    - Other dicts and lists are recursed into and returned as plain ``dict`` / ``list``.
    - Everything else is returned as is.
    """
    if isinstance(cfg, (DictConfig, ListConfig)):
        # Resolve ${...} interpolations against the whole tree before detaching nodes.
        if isinstance(cfg, DictConfig) and "_target_" in cfg:
            items = {k: cfg[k] for k in cfg.keys()}
            return _call(items)
        if isinstance(cfg, ListConfig):
            return [instantiate(x) for x in cfg]
        return {k: instantiate(v) for k, v in cfg.items()}
    if isinstance(cfg, abc.Mapping):
        if "_target_" in cfg:
            return _call(dict(cfg))
        return {k: instantiate(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)) and not isinstance(cfg, str):
        return type(cfg)(instantiate(x) for x in cfg) if isinstance(cfg, tuple) else [
            instantiate(x) for x in cfg
        ]
    return cfg


def _call(items: dict) -> Any:
    target = items.pop("_target_")
    name = _target_name(target)
    if isinstance(target, str):
        target = locate(target)
    if not callable(target):
        raise TypeError(f"_target_ {name!r} is not callable.")
    kwargs = {k: instantiate(v) for k, v in items.items()}
    try:
        return target(**kwargs)
    except TypeError as e:
        raise TypeError(f"Error instantiating {name} with arguments {sorted(kwargs)}: {e}") from e

