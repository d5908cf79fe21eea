"""The pieces every training script shares: command line, output-folder setup, writers, DDP."""
import argparse
import logging
import os
import sys
from typing import Any, List, Optional

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from ..utils import comm
from ..utils.env import collect_env_info, seed_all_rng
from ..utils.events import CommonMetricPrinter, EventWriter, JSONWriter, TensorboardXWriter, tensorboard_available
from ..utils.file_io import OutputWriteError, write_text
from ..utils.folder_lock import hold_folder_lock
from ..utils.logger import setup_logger
from ..utils.precision import resolve_train_amp

__all__ = ["default_argument_parser", "default_setup", "default_writers", "create_ddp_model"]


def default_argument_parser(epilog: Optional[str] = None) -> argparse.ArgumentParser:
    """detectron2's training command line, plus ``--weights``.

    Trailing ``KEY=VALUE`` words override config entries (``train.max_iter=100``).
    """
    parser = argparse.ArgumentParser(
        epilog=epilog
        or (
            "Examples:\n"
            "  Train on 1 GPU:  train_net.py --config-file cfg.py\n"
            "  Override:        train_net.py --config-file cfg.py train.max_iter=100 train.device=cpu\n"
            "  Resume:          train_net.py --config-file cfg.py --resume\n"
            "  Evaluate:        train_net.py --config-file cfg.py --eval-only --weights model_final.pth\n"
            "  2 CPU workers:   train_net.py --config-file cfg.py --num-gpus 2  (gloo without GPUs)\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config-file", default="", metavar="FILE", help="path to the config file")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="resume from the checkpoint named by OUTPUT_DIR/last_checkpoint (model, optimizer, "
        "schedule and iteration); without it, train.init_checkpoint is loaded as weights only",
    )
    parser.add_argument("--eval-only", action="store_true", help="only evaluate train.init_checkpoint")
    parser.add_argument("--weights", default=None, metavar="PATH", help="shorthand for train.init_checkpoint=PATH")
    parser.add_argument(
        "--weights-non-strict",
        action="store_true",
        help="load the initial weights even where they do not fit the model (fine-tuning with a new "
        "head): the tensors that fit are loaded, the others stay at initialisation; shorthand for "
        "train.init_strict=False. Without it a checkpoint must fit exactly.",
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the Python traceback of an error in the input (config, files)"
    )
    parser.add_argument(
        "--num-gpus", type=int, default=1,
        help="workers per machine; on a machine without GPUs, CPU workers on the gloo backend",
    )
    parser.add_argument("--num-machines", type=int, default=1, help="total number of machines")
    parser.add_argument("--machine-rank", type=int, default=0, help="the rank of this machine (unique per machine)")
    parser.add_argument(
        "--dist-url", default="auto",
        help="initialisation URL for torch.distributed, e.g. tcp://host:port; 'auto' picks a free local port. "
        "Ignored under torchrun, whose environment variables are used instead.",
    )
    parser.add_argument(
        "opts",
        help="KEY=VALUE config overrides at the end of the command, e.g. train.max_iter=100",
        default=None,
        nargs=argparse.REMAINDER,
    )
    return parser


def default_setup(cfg: Any, args: argparse.Namespace) -> None:
    """Create and lock the output folder, set up logging, record config/environment, seed the RNGs.

    The main process locks ``cfg.train.output_dir`` until it ends (utils.folder_lock): a
    second run into the same folder, training or ``--eval-only``, raises FolderInUseError
    (one line naming the folder and the holder's pid) before it writes anything there.

    Writes ``log.txt`` (``log.txt.rank<r>`` for other ranks), ``config.yaml`` and ``env.txt``
    to ``cfg.train.output_dir``; with ``args.eval_only``, ``config_eval.yaml`` and
    ``env_eval.txt`` instead, so that evaluating a finished run keeps the config it was
    trained with. Seeds with ``cfg.train.seed + rank`` (a negative or missing seed draws one
    at random).
    """
    from ..config import LazyConfig

    output_dir = cfg.train.output_dir
    rank = comm.get_rank()
    if comm.is_main_process() and output_dir:
        os.makedirs(output_dir, exist_ok=True)
        # one run per output folder until this process ends (--eval-only too: it writes its logs
        # and results there); a second run into it stops here: FolderInUseError names the holder
        hold_folder_lock(output_dir, program=os.path.basename(sys.argv[0] or "") or "a training run",
                         label=f"train.output_dir={output_dir}")
    comm.synchronize()
    setup_logger(output_dir, distributed_rank=rank, name="fvcore")
    logger = setup_logger(output_dir, distributed_rank=rank, name="msm_plugin")

    env_info = collect_env_info()
    if not getattr(args, "eval_only", False) and "train" in cfg:
        amp = resolve_train_amp(cfg.train.get("amp", "fp32"), cfg.train.get("device", "cpu"))
        env_info += f"\ntraining precision  {amp.name}: {amp.reason} (train.amp={cfg.train.get('amp', 'fp32')})"
    logger.info(f"Rank of current process: {rank}. World size: {comm.get_world_size()}")
    logger.info("Environment info:\n" + env_info)
    logger.info("Command line arguments: " + str(args))
    if getattr(args, "config_file", ""):
        with open(args.config_file) as f:
            logger.info(f"Contents of args.config_file={args.config_file}:\n{f.read()}")

    if comm.is_main_process() and output_dir:
        suffix = "_eval" if getattr(args, "eval_only", False) else ""
        write_text(os.path.join(output_dir, f"env{suffix}.txt"), env_info + "\n")  # atomic, never through a link
        path = os.path.join(output_dir, f"config{suffix}.yaml")
        try:
            LazyConfig.save(cfg, path)
            logger.info(f"Full config saved to {path}")
        except OutputWriteError:  # a full disk or an unwritable folder: stop, naming the file
            raise
        except Exception as e:  # noqa: BLE001 - an unserialisable value must not stop training
            logger.warning(f"Could not save the config to {path}: {e}")

    seed = cfg.train.get("seed", -1)
    seed = seed_all_rng(None if seed is None or seed < 0 else seed + rank)
    logger.info(f"Seeded all RNGs with {seed}")
    if not getattr(args, "eval_only", False):
        torch.backends.cudnn.benchmark = bool(cfg.train.get("cudnn_benchmark", False))


def default_writers(output_dir: str, max_iter: Optional[int] = None) -> List[EventWriter]:
    """Console printer, ``metrics.json`` and (if tensorboard is installed) TensorBoard."""
    os.makedirs(output_dir, exist_ok=True)
    writers: List[EventWriter] = [
        CommonMetricPrinter(max_iter),
        JSONWriter(os.path.join(output_dir, "metrics.json")),
    ]
    if tensorboard_available():
        writers.append(TensorboardXWriter(output_dir))
    else:
        logging.getLogger(__name__).info("tensorboard is not installed: no TensorBoard writer")
    return writers


def create_ddp_model(model: nn.Module, **kwargs: Any) -> nn.Module:
    """Wrap ``model`` in DistributedDataParallel when there are several workers.

    Args:
        model: the model, already on its device.
        kwargs: DistributedDataParallel arguments, e.g. find_unused_parameters.
    """
    if comm.get_world_size() == 1:
        return model
    if next(model.parameters()).device.type == "cuda":
        kwargs.setdefault("device_ids", [comm.get_local_rank()])
        kwargs.setdefault("output_device", comm.get_local_rank())
    return DistributedDataParallel(model, **kwargs)
