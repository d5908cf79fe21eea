"""Checks made before a run starts, so that a mistake stops it with one line saying what to
do, instead of overwriting a finished run or evaluating a randomly initialised model."""
import os
from typing import Any, Dict

from ..checkpoint import list_checkpoints
from ..config import LazyConfig
from ..utils.errors import UserInputError

__all__ = ["check_eval_weights", "check_output_dir"]


def check_output_dir(output_dir: str, *, resume: bool) -> None:
    """Refuse to train from scratch (``resume`` False) into a folder that holds checkpoints
    (``model_*.pth`` or ``last_checkpoint``) of an earlier run: they would be overwritten."""
    if resume or not output_dir:
        return
    found = [os.path.basename(p) for p in list_checkpoints(output_dir)]
    if not found and not os.path.isfile(os.path.join(output_dir, "last_checkpoint")):
        return
    finished = "a finished run (model_final.pth)" if "model_final.pth" in found else "an earlier run"
    shown = ", ".join(found[:3]) + (", ..." if len(found) > 3 else "") if found else "last_checkpoint"
    raise UserInputError(
        f"train.output_dir={output_dir} already holds the checkpoints of {finished} ({shown}), which "
        "training from scratch would overwrite: rerun with --resume to continue that run, or give a new "
        "train.output_dir=... to start another"
    )


def _own_weights(node: Any, prefix: str) -> Dict[str, str]:
    """``weights`` of every ``with_weights`` call in a (plain) model config: key -> path."""
    found: Dict[str, str] = {}
    if isinstance(node, dict):
        target = node.get("_target_", "")
        if isinstance(target, str) and target.rsplit(".", 1)[-1] == "with_weights":
            found[f"{prefix}.weights"] = node.get("weights") or ""
        for k, v in node.items():
            found.update(_own_weights(v, f"{prefix}.{k}"))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            found.update(_own_weights(v, f"{prefix}.{i}"))
    return found


def check_eval_weights(cfg: Any) -> None:
    """Refuse ``--eval-only`` without trained weights: ``train.init_checkpoint`` (``--weights``)
    must be set, unless the model loads its own (``with_weights`` calls, e.g. both stages of
    the zoom-in config), and then each of those must name a file."""
    if cfg.train.get("init_checkpoint", None):
        return
    own = _own_weights(LazyConfig.to_container(cfg.model), "model")
    empty = [k for k, v in own.items() if not v]
    if own and not empty:
        return
    if empty:
        raise UserInputError(
            f"--eval-only: {', '.join(empty)} {'is' if len(empty) == 1 else 'are'} empty, so that part of the "
            f"model would be evaluated with random weights: set {empty[0]}=FILE.pth (or give --weights with a "
            "checkpoint of the whole model)"
        )
    raise UserInputError(
        "--eval-only needs trained weights, or it would evaluate a randomly initialised model: give "
        "--weights FILE.pth (e.g. <train.output_dir>/model_final.pth) or set train.init_checkpoint in the config"
    )
