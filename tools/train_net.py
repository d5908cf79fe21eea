#!/usr/bin/env python
"""Train or evaluate a model from a LazyConfig file, with detectron2's command line.

    python tools/train_net.py --config-file configs/tabletop/msmformer_rgbd.py [KEY=VALUE ...]
    python tools/train_net.py --config-file ... --resume
    python tools/train_net.py --config-file ... --eval-only --weights model_final.pth
    python tools/train_net.py --config-file ... --num-gpus 2   # 2 GPUs, or 2 gloo CPU workers

The config provides ``model``, ``dataloader.train``, ``dataloader.test`` (name -> loader),
``dataloader.evaluator``, ``optimizer``, ``lr_multiplier`` and ``train``. The stages
(``do_train``, ``do_test``, ``do_pretrain``) live in ``msm_plugin.engine``.
"""
import logging
from typing import Any

# Importing these registers the built-in datasets, mappers, models and evaluators.
import msm_plugin.data  # noqa: F401
import msm_plugin.evaluation  # noqa: F401
import msm_plugin.modeling  # noqa: F401
from msm_plugin.checkpoint import Checkpointer
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import (
    check_backbone_fits,
    default_argument_parser,
    default_setup,
    do_pretrain,
    do_test,
    do_train,
    launch,
)

logger = logging.getLogger("msm_plugin.train_net")


def main(args) -> Any:
    cfg = LazyConfig.load(args.config_file)
    cfg = LazyConfig.apply_overrides(cfg, args.opts or [])
    if args.weights is not None:
        cfg.train.init_checkpoint = args.weights
    default_setup(cfg, args)

    model = instantiate(cfg.model)
    model.to(cfg.train.device)
    logger.info(f"Model:\n{model}")
    if args.eval_only:
        Checkpointer(model).load(cfg.train.init_checkpoint)
        return do_test(cfg, model)
    if cfg.train.get("pretrain", None):
        if cfg.train.get("init_checkpoint", ""):
            logger.info(f"train.init_checkpoint={cfg.train.init_checkpoint} is set: skipping stage 1 (train.pretrain)")
        else:
            cfg.train.init_checkpoint = do_pretrain(cfg, resume=args.resume)
            check_backbone_fits(cfg.train.init_checkpoint, model)
    do_train(cfg, model, resume=args.resume)
    return None


def invoke_main() -> None:
    args = default_argument_parser().parse_args()
    if not args.config_file:
        raise SystemExit("train_net.py: --config-file is required")
    launch(
        main,
        args.num_gpus,
        num_machines=args.num_machines,
        machine_rank=args.machine_rank,
        dist_url=args.dist_url,
        args=(args,),
    )


if __name__ == "__main__":
    invoke_main()
