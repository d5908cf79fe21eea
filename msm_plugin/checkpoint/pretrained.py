"""Give a model built in a config its weights, so one config can hold several trained models
(the two stages of zoom-in refinement each load their own checkpoint)."""
import logging
from typing import Any, Dict

from torch import nn

logger = logging.getLogger(__name__)


def with_weights(*, model: nn.Module, weights: str = "") -> nn.Module:
    """Load ``weights`` (ours, or a published checkpoint the Checkpointer recognises) into
    ``model`` and return it. An empty path keeps the initialisation, with a warning."""
    from .checkpointer import Checkpointer

    if weights:
        Checkpointer(model).load(weights)
    else:
        logger.warning(f"No weights given for {type(model).__name__}: it keeps its initialisation")
    return model


def own_weights(node: Any, prefix: str = "model") -> Dict[str, str]:
    """``weights`` of every ``with_weights`` call in a plain (container) model config:
    config key (``prefix``-rooted, e.g. "model.model.second_stage.weights") -> path ("" unset)."""
    found: Dict[str, str] = {}
    if isinstance(node, dict):
        target = node.get("_target_", "")
        if isinstance(target, str) and target.rsplit(".", 1)[-1] == "with_weights":
            found[f"{prefix}.weights"] = node.get("weights") or ""
        for k, v in node.items():
            found.update(own_weights(v, f"{prefix}.{k}"))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            found.update(own_weights(v, f"{prefix}.{i}"))
    return found
