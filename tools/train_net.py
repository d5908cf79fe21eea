#!/usr/bin/env python
"""Train or evaluate a model from a LazyConfig file, with detectron2's command line.

    python tools/train_net.py --config-file configs/tabletop/msmformer_rgbd.py [KEY=VALUE ...]
    python tools/train_net.py --config-file ... --resume
    python tools/train_net.py --config-file ... --eval-only --weights model_final.pth
    python tools/train_net.py --config-file ... --num-gpus 2   # 2 GPUs, or 2 gloo CPU workers

The config provides ``model``, ``dataloader.train``, ``dataloader.test`` (name -> loader),
``dataloader.evaluator``, ``optimizer``, ``lr_multiplier`` and ``train``.
"""
import hashlib
import logging
import os
from typing import Any, Dict, Optional

import torch
from torch import nn

# Importing these registers the built-in datasets, mappers, models and evaluators.
import msm_plugin.data  # noqa: F401
import msm_plugin.evaluation  # noqa: F401
import msm_plugin.modeling  # noqa: F401
from msm_plugin.checkpoint import Checkpointer
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import (
    EvalHook,
    IterationTimer,
    LRScheduler,
    PeriodicCheckpointer,
    PeriodicWriter,
    SimpleTrainer,
    create_ddp_model,
    default_argument_parser,
    default_setup,
    default_writers,
    launch,
)
from msm_plugin.utils import comm

logger = logging.getLogger("msm_plugin.train_net")


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def do_test(cfg: Any, model: nn.Module) -> Dict[str, Any]:
    """Evaluate ``model`` on every entry of ``cfg.dataloader.test``; returns name -> results."""
    dataloader = cfg.get("dataloader", None)
    tests = dataloader.get("test", None) if dataloader is not None else None
    if not tests:
        logger.info("No cfg.dataloader.test: nothing to evaluate")
        return {}
    if "_target_" in tests:  # a single loader instead of a dict name -> loader
        tests = {"test": tests}
    if "evaluator" not in dataloader:
        raise KeyError("cfg.dataloader.test is set but cfg.dataloader.evaluator is missing")
    from msm_plugin.evaluation import inference_on_dataset

    results = {}
    for name, loader_cfg in tests.items():
        logger.info(f"Evaluating on {name}")
        results[name] = inference_on_dataset(
            model, instantiate(loader_cfg), instantiate(dataloader.evaluator)
        )
        if comm.is_main_process():
            logger.info(f"Results on {name}: {results[name]}")
    return results


def parameter_fingerprint(model: nn.Module) -> str:
    """A hash of every parameter's bytes (buffers excluded: BatchNorm statistics are per worker)."""
    digest = hashlib.sha256()
    for name, p in sorted(_unwrap(model).named_parameters()):
        digest.update(name.encode())
        digest.update(p.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def do_train(cfg: Any, model: nn.Module, resume: bool = False) -> None:
    """Train ``model`` (already on its device) as ``cfg`` says; resume from the last checkpoint
    in ``cfg.train.output_dir`` when ``resume`` is set and one exists."""
    model.train()
    cfg.optimizer.params.model = model
    optimizer = instantiate(cfg.optimizer)
    train_loader = instantiate(cfg.dataloader.train)

    model = create_ddp_model(model, **cfg.train.get("ddp", {}))
    clip = cfg.train.get("clip_grad", {})
    seed = cfg.train.get("seed", -1)
    trainer = SimpleTrainer(
        model,
        train_loader,
        optimizer,
        amp=bool(cfg.train.get("amp", {}).get("enabled", False)),
        clip_grad_norm=clip.get("max_norm") if clip.get("enabled", False) else None,
        seed=seed if seed is not None and seed >= 0 else None,
    )
    checkpointer = Checkpointer(model, cfg.train.output_dir, trainer=trainer, optimizer=optimizer)
    ckpt_cfg = cfg.train.get("checkpointer", {})
    trainer.register_hooks(
        [
            IterationTimer(),
            LRScheduler(scheduler=instantiate(cfg.lr_multiplier)),
            PeriodicCheckpointer(
                checkpointer=checkpointer,
                period=ckpt_cfg.get("period", 5000),
                max_to_keep=ckpt_cfg.get("max_to_keep", None),
            )
            if comm.is_main_process()
            else None,
            EvalHook(eval_period=cfg.train.get("eval_period", 0), eval_function=lambda: do_test(cfg, _unwrap(model))),
            PeriodicWriter(
                writers=default_writers(cfg.train.output_dir, cfg.train.max_iter),
                period=cfg.train.get("log_period", 20),
            )
            if comm.is_main_process()
            else None,
        ]
    )
    checkpointer.resume_or_load(cfg.train.init_checkpoint, resume=resume)
    start_iter = trainer.iter + 1 if resume and checkpointer.has_checkpoint() else 0
    trainer.train(start_iter, cfg.train.max_iter)

    if comm.get_world_size() > 1:
        mine = parameter_fingerprint(model)
        logger.info(f"Rank {comm.get_rank()} parameter fingerprint: {mine}")
        everyone = comm.all_gather(mine)
        if len(set(everyone)) != 1:
            raise RuntimeError(f"Parameters differ between workers after training: {everyone}")
        logger.info(f"Parameters identical on all {len(everyone)} workers")


def _check_backbone_fits(checkpoint: str, model: nn.Module) -> None:
    """Raise unless ``checkpoint`` holds every ``backbone.*`` tensor of ``model`` with its shape."""
    from msm_plugin.checkpoint import load_checkpoint_file

    saved = load_checkpoint_file(checkpoint)["model"]
    wanted = {k: v.shape for k, v in _unwrap(model).state_dict().items() if k.startswith("backbone.")}
    missing = sorted(k for k in wanted if k not in saved)
    wrong = sorted(k for k in wanted if k in saved and tuple(saved[k].shape) != tuple(wanted[k]))
    if missing or wrong:
        raise ValueError(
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
    ``dataloader.train`` and ``train.device`` (so command-line overrides of the backbone
    or the training data apply to both stages, and the weights always fit); ``max_iter``
    and then ``overrides`` are applied after that (e.g. a batch size of its own). It trains
    unless its ``model_final.pth`` exists (``resume`` resumes an interrupted stage 1) and is
    not evaluated.
    """
    pre = cfg.train.get("pretrain", None)
    if not pre:
        return None
    if not pre.get("config_file"):
        raise KeyError("train.pretrain is set but has no config_file")
    pre_cfg = LazyConfig.load(pre.config_file)
    if pre_cfg.train.get("pretrain", None):
        raise ValueError(f"train.pretrain.config_file={pre.config_file} has a train.pretrain of its own")
    pre_cfg.model.backbone = cfg.model.backbone
    pre_cfg.dataloader.train = cfg.dataloader.train
    pre_cfg.dataloader.test = {}  # not evaluated: `--eval-only` on its config does that
    pre_cfg.train.device = cfg.train.device
    pre_cfg.train.output_dir = pre.get("output_dir", None) or os.path.join(cfg.train.output_dir, "pretrain")
    if pre.get("max_iter", None) is not None:
        pre_cfg.train.max_iter = int(pre.max_iter)
    pre_cfg = LazyConfig.apply_overrides(pre_cfg, list(pre.get("overrides", None) or []))
    final = os.path.join(pre_cfg.train.output_dir, "model_final.pth")
    if os.path.isfile(final):
        logger.info(f"Stage 1 ({pre.config_file}): {final} exists, not training it again")
        return final
    logger.info(f"Stage 1: training {pre.config_file} into {pre_cfg.train.output_dir}")
    if comm.is_main_process():
        os.makedirs(pre_cfg.train.output_dir, exist_ok=True)
        LazyConfig.save(pre_cfg, os.path.join(pre_cfg.train.output_dir, "config.yaml"))
    model = instantiate(pre_cfg.model)
    model.to(pre_cfg.train.device)
    do_train(pre_cfg, model, resume=resume)
    comm.synchronize()  # rank 0 wrote model_final.pth
    logger.info(f"Stage 1 done: stage 2 starts from {final}")
    return final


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
            _check_backbone_fits(cfg.train.init_checkpoint, model)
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
