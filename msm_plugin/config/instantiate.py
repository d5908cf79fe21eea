"""Turn recorded calls (dicts with a ``_target_``) into objects."""
import importlib
import inspect
from collections import abc
from typing import Any

from omegaconf import DictConfig, ListConfig

from ..utils.errors import UserFacingError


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


class InstantiateError(UserFacingError, TypeError):
    """A config names a target that cannot be found or called, or gives it arguments it does
    not take (an unknown keyword, a missing one); the message names the config key."""


def instantiate(cfg: Any, *, _key: str = "") -> Any:
    """Build objects from a config, depth first.

    - A dict (or DictConfig) with ``_target_`` is called: ``target(**instantiated other keys)``.
      ``_target_`` may be a callable or a dotted name.
    - Other dicts and lists are recursed into and returned as plain ``dict`` / ``list``.
    - Everything else is returned as is.

    A target that cannot be imported, or a call whose arguments do not fit its signature,
    raises ``InstantiateError`` naming the key (``model.backbone``); an error raised inside
    the target itself is raised as it is.
    """
    if isinstance(cfg, (DictConfig, ListConfig)):
        if not _key:
            try:  # the node's key in its config ("model"), for the messages
                _key = str(cfg._get_full_key(None) or "")
            except Exception:  # noqa: BLE001 - a detached node
                _key = ""
        # Resolve ${...} interpolations against the whole tree before detaching nodes.
        if isinstance(cfg, DictConfig) and "_target_" in cfg:
            items = {k: cfg[k] for k in cfg.keys()}
            return _call(items, _key)
        if isinstance(cfg, ListConfig):
            return [instantiate(x, _key=_join(_key, i)) for i, x in enumerate(cfg)]
        return {k: instantiate(v, _key=_join(_key, k)) for k, v in cfg.items()}
    if isinstance(cfg, abc.Mapping):
        if "_target_" in cfg:
            return _call(dict(cfg), _key)
        return {k: instantiate(v, _key=_join(_key, k)) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)) and not isinstance(cfg, str):
        built = [instantiate(x, _key=_join(_key, i)) for i, x in enumerate(cfg)]
        return tuple(built) if isinstance(cfg, tuple) else built
    return cfg


def check_arguments(target: Any, kwargs: dict, name: str, *, key: str = "") -> None:
    """Raise ``InstantiateError`` when ``target(**kwargs)`` would not bind to its signature (an
    unknown keyword, a missing argument), naming ``name`` and the config ``key``."""
    try:
        signature = inspect.signature(target)
    except (TypeError, ValueError):  # some builtins have none: let the call tell
        return
    try:
        signature.bind(**kwargs)
    except TypeError as e:
        where = f"{key}: " if key else ""
        raise InstantiateError(
            f"{where}{name} does not take these arguments ({e}); fix the config"
            f"{' at ' + key if key else ''} (given: {', '.join(sorted(kwargs)) or 'none'})"
        ) from None


def _join(key: str, part: Any) -> str:
    return f"{key}.{part}" if key else str(part)


def _call(items: dict, key: str = "") -> Any:
    target = items.pop("_target_")
    name = _target_name(target)
    where = f"{key}: " if key else ""
    if isinstance(target, str):
        try:
            target = locate(target)
        except ImportError as e:
            raise InstantiateError(f"{where}_target_ {e}; fix the name in the config") from None
    if not callable(target):
        raise InstantiateError(f"{where}_target_ {name!r} is not callable; fix the config")
    kwargs = {k: instantiate(v, _key=_join(key, k)) for k, v in items.items()}
    check_arguments(target, kwargs, name, key=key)
    try:
        return target(**kwargs)
    except InstantiateError as e:  # a registry builder's component: place it at this key
        if not key or str(e).startswith(f"{key}"):
            raise
        raise InstantiateError(f"{where}{e}") from None
    except TypeError as e:
        raise TypeError(f"Error instantiating {name} with arguments {sorted(kwargs)}: {e}") from e

