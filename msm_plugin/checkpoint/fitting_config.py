"""Which config may describe a checkpoint that does not fit the model: the config recorded in
its ``__meta__`` (written by tools/convert_checkpoint.py) or the ``config.yaml`` that a
training run saved beside its checkpoints.

They are only *named*, never loaded or built: a config is code (a ``.py`` config runs when
loaded, and any config calls the ``_target_`` callables it names when built), and a file
lying beside a downloaded checkpoint, or named inside it, is not one the user chose to run.
"""
import os
from typing import Any, List, Mapping

__all__ = ["candidate_configs", "config_hint"]


def candidate_configs(path: str, meta: Any = None) -> List[str]:
    """The config files that may describe the checkpoint ``path`` (existing ones only): the
    one named in ``meta["config"]``, then ``config.yaml`` beside ``path``. Nothing is read."""
    found = []
    if isinstance(meta, Mapping) and isinstance(meta.get("config"), str) and meta["config"]:
        found.append(meta["config"])
    if path and "://" not in path:
        found.append(os.path.join(os.path.dirname(os.path.abspath(path)), "config.yaml"))
    return [c for c in dict.fromkeys(found) if os.path.isfile(c)]


def config_hint(path: str, meta: Any = None) -> str:
    """A hint naming the configs that may describe ``path`` ("" when there is none)."""
    found = candidate_configs(path, meta)
    if not found:
        return ""
    return (
        f"Its run's config may be {' or '.join(found)} (not loaded: a config is code, so read it first); "
        f"if you trust it, use it with --config-file {found[0]}."
    )
