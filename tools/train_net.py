#!/usr/bin/env python
"""Train or evaluate a model from a LazyConfig file, with detectron2's command line.

    python tools/train_net.py --config-file configs/tabletop/msmformer_rgbd.py [KEY=VALUE ...]
    python tools/train_net.py --config-file ... --resume
    python tools/train_net.py --config-file ... --eval-only --weights model_final.pth
    python tools/train_net.py --config-file ... --num-gpus 2   # 2 GPUs, or 2 gloo CPU workers

The config provides ``model``, ``dataloader.train``, ``dataloader.test`` (name -> loader),
``dataloader.evaluator``, ``optimizer``, ``lr_multiplier`` and ``train``; the stages live in
msm_plugin.engine. A mistake in the input stops it with status 2 and one line saying what
to do (``--debug`` or ``MSM_DEBUG=1`` shows the traceback); Ctrl-C stops it with status 130.
"""
import argparse
import logging
import math
from datetime import timedelta
from typing import Any

# Importing these registers the built-in datasets, mappers, models and evaluators.
import msm_plugin.data  # noqa: F401
import msm_plugin.evaluation  # noqa: F401
import msm_plugin.modeling  # noqa: F401
from msm_plugin.checkpoint import Checkpointer
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import (
    check_eval_weights,
    check_output_dir,
    check_train_config,
    default_argument_parser,
    default_setup,
    do_test,
    do_train,
    launch,
    pretrain_if_needed,
)
from msm_plugin.engine.launch import DEFAULT_RENDEZVOUS_TIMEOUT
from msm_plugin.modeling.test_time import trained_model
from msm_plugin.modeling.zoom_in import ZoomInRefiner
from msm_plugin.utils.errors import UserInputError, report_user_errors

logger = logging.getLogger("msm_plugin.train_net")


def main(args) -> Any:
    cfg = LazyConfig.load(args.config_file)
    if "train" not in cfg or "model" not in cfg:
        check_train_config(cfg, config_file=args.config_file)  # names what is missing
    cfg = LazyConfig.apply_overrides(cfg, args.opts or [])
    if args.weights is not None:
        cfg.train.init_checkpoint = args.weights
    if args.weights_non_strict:
        cfg.train.init_strict = False
    check_train_config(cfg, config_file=args.config_file, eval_only=args.eval_only)
    if args.eval_only:
        check_eval_weights(cfg)
    else:
        check_output_dir(cfg.train.output_dir, resume=args.resume)
    default_setup(cfg, args)

    model = instantiate(cfg.model)
    model.to(cfg.train.device)
    logger.info(f"Model:\n{model}")
    if args.eval_only:
        Checkpointer(model, strict=cfg.train.get("init_strict", True)).load(cfg.train.init_checkpoint)
        return do_test(cfg, model)
    model = trained_model(model)  # a TestTimeWrapper's segmenter (the wrapper has no tensors of its own)
    if isinstance(model, ZoomInRefiner):
        raise UserInputError(f"{args.config_file}: its model is a ZoomInRefiner of two trained networks, for "
                             "--eval-only; train each network with its own config (the pipeline's docstring "
                             "names them)")
    from_stage_1 = pretrain_if_needed(cfg, model, resume=args.resume)  # a two-stage config
    do_train(cfg, model, resume=args.resume, init_backbone_only=from_stage_1)
    return None


def run(args) -> Any:
    """``main`` in each worker; a mistake in the input is reported in one line (status 2)."""
    with report_user_errors("train_net.py", debug=args.debug):
        return main(args)


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number of seconds")
    return value


def invoke_main() -> None:
    parser = default_argument_parser()
    parser.add_argument(
        "--dist-timeout", type=_seconds, default=DEFAULT_RENDEZVOUS_TIMEOUT.total_seconds(), metavar="SECONDS",
        help="with several workers: how long they wait for each other at --dist-url (an address that cannot be "
        "reached, a machine not started) before stopping with an error (default: %(default)g)",
    )
    args = parser.parse_args()
    if not args.config_file:
        parser.error("--config-file is required")  # status 2
    with report_user_errors("train_net.py", debug=args.debug):  # workers that stopped on one
        launch(run, args.num_gpus, num_machines=args.num_machines, machine_rank=args.machine_rank,
               dist_url=args.dist_url, args=(args,), rendezvous_timeout=timedelta(seconds=args.dist_timeout))


if __name__ == "__main__":
    invoke_main()
