"""Which config a checkpoint fits, when that can be told: the config recorded in its
``__meta__`` (written by tools/convert_checkpoint.py) or the ``config.yaml`` that a training
run saved beside its checkpoints, provided the model built from it takes every tensor."""
import logging
import os
from typing import Any, List, Mapping, Optional

import torch

from .convert import convert_checkpoint

__all__ = ["candidate_configs", "config_that_fits"]

logger = logging.getLogger(__name__)

_searching = False  # building a candidate's model may load checkpoints itself: never recurse


def candidate_configs(path: str, meta: Any = None) -> List[str]:
    """The config files that may describe the checkpoint ``path`` (existing ones only)."""
    found = []
    if isinstance(meta, Mapping) and meta.get("config"):
        found.append(str(meta["config"]))
    if path and "://" not in path:
        found.append(os.path.join(os.path.dirname(os.path.abspath(path)), "config.yaml"))
    return [c for c in dict.fromkeys(found) if os.path.isfile(c)]


def _build_model(cfg: Any) -> torch.nn.Module:
    from ..config import instantiate

    try:
        with torch.device("meta"):  # shapes only, no memory
            return instantiate(cfg.model)
    except Exception:  # noqa: BLE001 - some constructors need real tensors
        return instantiate(cfg.model)


def config_that_fits(path: str, state_dict: Mapping[str, Any], meta: Any = None) -> Optional[str]:
    """The first of ``candidate_configs(path, meta)`` whose model ``state_dict`` fits exactly."""
    global _searching
    if _searching:
        return None
    _searching = True
    try:
        from ..config import LazyConfig

        for candidate in candidate_configs(path, meta):
            try:
                import msm_plugin.modeling  # noqa: F401 - registers the components a YAML config names

                cfg = LazyConfig.load(candidate)
                if "model" not in cfg:
                    continue
                convert_checkpoint(state_dict, _build_model(cfg))
                return candidate
            except Exception as e:  # noqa: BLE001 - cannot be built, or does not fit either
                logger.debug(f"{candidate} does not fit {path}: {str(e).splitlines()[0] if str(e) else e!r}")
    finally:
        _searching = False
    return None
