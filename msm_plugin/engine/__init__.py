"""Training engine: trainer, hooks, distributed launch, script defaults and the training stages."""
from .defaults import create_ddp_model, default_argument_parser, default_setup, default_writers
from .hooks import EvalHook, IterationTimer, LRScheduler, PeriodicCheckpointer, PeriodicWriter
from .launch import launch
from .pretrain import check_backbone_fits, do_pretrain, pretrain_if_needed
from .run_checks import check_eval_weights, check_output_dir, check_train_config
from .train_loop import HookBase, SimpleTrainer, TrainerBase
from .train_stages import do_test, do_train, parameter_fingerprint, unwrap_model

__all__ = [
    "create_ddp_model",
    "default_argument_parser",
    "default_setup",
    "default_writers",
    "EvalHook",
    "IterationTimer",
    "LRScheduler",
    "PeriodicCheckpointer",
    "PeriodicWriter",
    "launch",
    "HookBase",
    "SimpleTrainer",
    "TrainerBase",
    "check_backbone_fits",
    "check_eval_weights",
    "check_output_dir",
    "check_train_config",
    "do_pretrain",
    "do_test",
    "do_train",
    "parameter_fingerprint",
    "pretrain_if_needed",
    "unwrap_model",
]
