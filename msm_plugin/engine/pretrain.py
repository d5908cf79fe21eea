"""Two-stage configs: ``train.pretrain`` names a stage-1 config (e.g. UCN embedding
pre-training) whose checkpoint stage 2 starts from."""
import logging
import os
from typing import Any, Optional

from torch import nn

from ..checkpoint import load_checkpoint_file
from ..config import LazyConfig, instantiate
from ..utils import comm
from ..utils.errors import UserInputError
from ..utils.folder_lock import hold_folder_lock
from .run_checks import check_output_dir
from .train_stages import do_train, unwrap_model

__all__ = ["check_backbone_fits", "do_pretrain", "pretrain_if_needed"]

logger = logging.getLogger("msm_plugin.train_net")


def check_backbone_fits(checkpoint: str, model: nn.Module) -> None:
    """Raise unless ``checkpoint`` holds every ``backbone.*`` tensor of ``model`` with its shape."""
    saved = load_checkpoint_file(checkpoint)["model"]
    wanted = {k: v.shape for k, v in unwrap_model(model).state_dict().items() if k.startswith("backbone.")}
    missing = sorted(k for k in wanted if k not in saved)
    wrong = sorted(k for k in wanted if k in saved and tuple(saved[k].shape) != tuple(wanted[k]))
    if missing or wrong:
        raise UserInputError(
            f"Stage 1 checkpoint {checkpoint} does not fit stage 2's backbone: "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"wrong shape {wrong[:5]}{'...' if len(wrong) > 5 else ''}; remove "
            f"{os.path.dirname(checkpoint)} to train stage 1 again with this backbone"
        )


def do_pretrain(cfg: Any, resume: bool = False) -> Optional[str]:
    """Stage 1 of a two-stage config; returns the checkpoint stage 2 starts from, or None.

    ``cfg.train.pretrain`` = {"config_file": the stage-1 config (e.g. UCN embedding
    pre-training), "max_iter": its iterations (default: its own train.max_iter),
    "overrides": [KEY=VALUE, ...] for it, "output_dir": where it trains (default
    ``<train.output_dir>/pretrain``)}. Stage 1 gets stage 2's ``model.backbone``,
    ``dataloader.train``, ``train.device``, ``train.amp`` and ``train.seed`` (so command-line
    overrides of the backbone, the training data, the precision or the seed apply to both
    stages, and the weights always fit); ``max_iter``
    and then ``overrides`` are applied after that (e.g. a batch size of its own). It trains
    unless its ``model_final.pth`` exists (``resume`` resumes an interrupted stage 1; without
    it, an interrupted stage 1 is refused rather than overwritten) and is not evaluated.
    """
    pre = cfg.train.get("pretrain", None)
    if not pre:
        return None
    if not pre.get("config_file"):
        raise UserInputError("train.pretrain is set but has no config_file: set train.pretrain.config_file")
    pre_cfg = LazyConfig.load(pre.config_file)
    if pre_cfg.train.get("pretrain", None):
        raise UserInputError(f"train.pretrain.config_file={pre.config_file} has a train.pretrain of its own")
    pre_cfg.model.backbone = cfg.model.backbone
    pre_cfg.dataloader.train = cfg.dataloader.train
    pre_cfg.dataloader.test = {}  # not evaluated: `--eval-only` on its config does that
    pre_cfg.train.device = cfg.train.device
    for key in ("amp", "seed"):  # one precision and one seed for the whole run
        if key in cfg.train:
            pre_cfg.train[key] = cfg.train[key]
    pre_cfg.train.output_dir = pre.get("output_dir", None) or os.path.join(cfg.train.output_dir, "pretrain")
    if pre.get("max_iter", None) is not None:
        pre_cfg.train.max_iter = int(pre.max_iter)
    pre_cfg = LazyConfig.apply_overrides(pre_cfg, list(pre.get("overrides", None) or []))
    final = os.path.join(pre_cfg.train.output_dir, "model_final.pth")
    if os.path.isfile(final):
        logger.info(f"Stage 1 ({pre.config_file}): {final} exists, not training it again")
        return final
    check_output_dir(pre_cfg.train.output_dir, resume=resume)  # an interrupted stage 1
    logger.info(f"Stage 1: training {pre.config_file} into {pre_cfg.train.output_dir}")
    if comm.is_main_process():
        os.makedirs(pre_cfg.train.output_dir, exist_ok=True)
        hold_folder_lock(pre_cfg.train.output_dir, program="train_net.py (stage 1)",
                         label=f"train.pretrain.output_dir={pre_cfg.train.output_dir}")
        LazyConfig.save(pre_cfg, os.path.join(pre_cfg.train.output_dir, "config.yaml"))
    model = instantiate(pre_cfg.model)
    model.to(pre_cfg.train.device)
    do_train(pre_cfg, model, resume=resume)
    comm.synchronize()  # rank 0 wrote model_final.pth
    logger.info(f"Stage 1 done: stage 2 starts from {final}")
    return final


def pretrain_if_needed(cfg: Any, model: nn.Module, *, resume: bool = False) -> bool:
    """For a two-stage config without ``train.init_checkpoint`` (``--weights`` skips stage 1):
    run ``do_pretrain``, check that its checkpoint fits ``model``'s backbone and set
    ``train.init_checkpoint`` to it. Returns whether stage 2 starts from stage 1's backbone."""
    if not cfg.train.get("pretrain", None):
        return False
    if cfg.train.get("init_checkpoint", ""):
        logger.info(f"train.init_checkpoint={cfg.train.init_checkpoint} is set: skipping stage 1 (train.pretrain)")
        return False
    cfg.train.init_checkpoint = do_pretrain(cfg, resume=resume)
    check_backbone_fits(cfg.train.init_checkpoint, model)
    return True
