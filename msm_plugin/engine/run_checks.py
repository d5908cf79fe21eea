"""Checks made before a run starts, so that a mistake stops it with one line saying what to
do, instead of overwriting a finished run or evaluating a randomly initialised model."""
import os
from collections import abc
from typing import Any, Dict

import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ..checkpoint import list_checkpoints
from ..checkpoint.pretrained import own_weights
from ..config import LazyConfig
from ..utils.errors import UserInputError
from ..utils.file_io import check_writable_dir

__all__ = ["check_eval_weights", "check_output_dir", "check_train_config"]


def _positive_int(value: Any, key: str, *, zero_ok: bool = False) -> None:
    ok = isinstance(value, int) and not isinstance(value, bool) and (value >= 0 if zero_ok else value > 0)
    if not ok:
        need = "an integer >= 0" if zero_ok else "a positive integer"
        raise UserInputError(f"{key}={value!r}: must be {need}; set {key}=...")


def _check_device(device: Any) -> None:
    try:
        parsed = torch.device(str(device))
    except (RuntimeError, ValueError, TypeError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda"):
        raise UserInputError(f"train.device={device!r}: not a device of this package; use train.device=cpu or cuda")
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise UserInputError(f"train.device={device!r}: CUDA is not available on this machine; use train.device=cpu")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise UserInputError(
            f"train.device={device!r}: only {torch.cuda.device_count()} GPU(s) are visible; use train.device=cuda"
        )


def check_train_config(cfg: Any, *, config_file: str = "the config", eval_only: bool = False) -> None:
    """Refuse, in one line naming the key, a config that cannot run: no ``train`` or ``model``
    entry, an interpolation that cannot be resolved, a ``train.max_iter`` or
    ``train.checkpointer.period`` that is not a positive integer, a device this machine does
    not have, an empty or unwritable ``train.output_dir``."""
    for name in ("model", "train"):
        if name not in cfg or cfg.get(name) is None:
            raise UserInputError(f"{config_file} has no {name!r} entry (or it is null); a training config needs "
                                 "model, train, optimizer, lr_multiplier and dataloader")
    if not isinstance(cfg.train, (DictConfig, abc.Mapping)):
        raise UserInputError(f"{config_file}: 'train' must be a mapping, got {type(cfg.train).__name__}")
    try:
        OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        reason = str(e).splitlines()[0]
        raise UserInputError(f"{config_file}: {key}: {reason}; fix the ${{...}} reference") from None
    train = cfg.train
    if not eval_only:
        _positive_int(train.get("max_iter", None), "train.max_iter")
        checkpointer = train.get("checkpointer", None)
        if checkpointer is not None and "period" in checkpointer:
            _positive_int(checkpointer.period, "train.checkpointer.period")
        if "eval_period" in train:  # 0: only after training
            _positive_int(train.eval_period, "train.eval_period", zero_ok=True)
        if "log_period" in train:
            _positive_int(train.log_period, "train.log_period")
        if not str(train.get("output_dir", "") or "").strip():
            raise UserInputError("train.output_dir is empty: give a folder for the checkpoints and logs "
                                 "(train.output_dir=PATH)")
    _check_device(train.get("device", "cuda"))
    output_dir = train.get("output_dir", "")
    if output_dir:
        check_writable_dir(str(output_dir))  # a file, or a read-only folder: OutputWriteError naming it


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


def check_eval_weights(cfg: Any) -> None:
    """Refuse ``--eval-only`` without trained weights: ``train.init_checkpoint`` (``--weights``)
    must be set, unless the model loads its own (``with_weights`` calls, e.g. both stages of
    the zoom-in config), and then each of those must name a file."""
    if cfg.train.get("init_checkpoint", None):
        return
    own = own_weights(LazyConfig.to_container(cfg.model), "model")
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
