"""The stages ``tools/train_net.py`` runs: train a model as its config says, evaluate it on
every test set of the config, and check that the workers of a distributed run agree."""
import hashlib
import logging
from typing import Any, Dict

import torch
from torch import nn

from ..checkpoint import CheckpointMismatchError, Checkpointer, list_checkpoints, remove_stale_temporaries
from ..config import instantiate
from ..utils import comm
from ..utils.events import JSONWriter
from ..utils.precision import resolve_train_amp
from .defaults import create_ddp_model, default_writers
from .hooks import EvalHook, IterationTimer, LRScheduler, PeriodicCheckpointer, PeriodicWriter
from .train_loop import SimpleTrainer

__all__ = ["do_test", "do_train", "parameter_fingerprint", "unwrap_model"]

logger = logging.getLogger("msm_plugin.train_net")


def unwrap_model(model: nn.Module) -> nn.Module:
    """The model inside a DistributedDataParallel wrapper (or ``model`` itself)."""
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
    from ..evaluation import inference_on_dataset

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
    for name, p in sorted(unwrap_model(model).named_parameters()):
        digest.update(name.encode())
        digest.update(p.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def do_train(cfg: Any, model: nn.Module, resume: bool = False, *, init_backbone_only: bool = False) -> None:
    """Train ``model`` (already on its device) as ``cfg`` says; resume from the last checkpoint
    in ``cfg.train.output_dir`` when ``resume`` is set and one exists (an unreadable one is
    skipped for the newest intact one), or else start from ``cfg.train.init_checkpoint``.

    That checkpoint must fit the model exactly unless ``cfg.train.init_strict`` is False
    (then the tensors that fit are loaded); ``init_backbone_only`` takes only its backbone
    (strictly), as stage 2 of a two-stage config does. Temporaries that a killed checkpoint
    write left in the output folder are removed first.
    """
    model.train()
    cfg.optimizer.params.model = model
    optimizer = instantiate(cfg.optimizer)
    train_loader = instantiate(cfg.dataloader.train)

    model = create_ddp_model(model, **cfg.train.get("ddp", {}))
    clip = cfg.train.get("clip_grad", {})
    seed = cfg.train.get("seed", -1)
    amp = resolve_train_amp(cfg.train.get("amp", "fp32"), next(unwrap_model(model).parameters()).device)
    logger.info(f"Training precision: {amp.name} ({amp.reason})")
    trainer = SimpleTrainer(
        model,
        train_loader,
        optimizer,
        amp=amp.name != "fp32",
        amp_dtype=amp.dtype if amp.name != "fp32" else None,
        clip_grad_norm=clip.get("max_norm") if clip.get("enabled", False) else None,
        seed=seed if seed is not None and seed >= 0 else None,
    )
    if comm.is_main_process():
        remove_stale_temporaries(cfg.train.output_dir)
    checkpointer = Checkpointer(model, cfg.train.output_dir, trainer=trainer, optimizer=optimizer)
    resuming = resume and (checkpointer.has_checkpoint() or bool(list_checkpoints(cfg.train.output_dir)))
    # a run's own checkpoints always fit: train.init_strict relaxes only the initial weights
    checkpointer.strict = resuming or bool(cfg.train.get("init_strict", True))
    ckpt_cfg = cfg.train.get("checkpointer", {})
    writers = default_writers(cfg.train.output_dir, cfg.train.max_iter) if comm.is_main_process() else []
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
            EvalHook(eval_period=cfg.train.get("eval_period", 0), eval_function=lambda: do_test(cfg, unwrap_model(model))),
            PeriodicWriter(writers=writers, period=cfg.train.get("log_period", 20))
            if comm.is_main_process()
            else None,
        ]
    )
    try:
        checkpointer.resume_or_load(cfg.train.init_checkpoint, resume=resume, backbone_only=init_backbone_only)
    except CheckpointMismatchError as e:
        if resuming:
            e.add_hint(f"The checkpoints in train.output_dir={cfg.train.output_dir} belong to a run of another "
                       "model: resume with that run's config, or give a new train.output_dir.")
        else:
            e.add_hint("To fine-tune from it with a new head, load only the tensors that fit: "
                       "--weights-non-strict (train.init_strict=False).")
        raise
    start_iter = trainer.iter + 1 if resuming else 0
    if resuming:  # the killed run's records past the checkpoint would appear twice
        for writer in writers:
            if isinstance(writer, JSONWriter):
                dropped = writer.drop_records_after(trainer.iter)
                if dropped:
                    logger.info(f"Dropped {dropped} metrics.json record(s) past iteration {trainer.iter}, "
                                "written after that checkpoint by the interrupted run")
    trainer.train(start_iter, cfg.train.max_iter)

    if comm.get_world_size() > 1:
        mine = parameter_fingerprint(model)
        logger.info(f"Rank {comm.get_rank()} parameter fingerprint: {mine}")
        everyone = comm.all_gather(mine)
        if len(set(everyone)) != 1:
            raise RuntimeError(f"Parameters differ between workers after training: {everyone}")
        logger.info(f"Parameters identical on all {len(everyone)} workers")
