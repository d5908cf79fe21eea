"""Print the parameter count of each part of a model config.

Usage: python tools/model_info.py configs/tabletop/msmformer_rgbd.py [key=value ...]

A missing config, a bad key or value exits with status 2 and one line (``--debug`` or
``MSM_DEBUG=1`` shows the traceback).
"""
import argparse
import sys
from typing import List, Tuple

from torch import nn

import msm_plugin  # noqa: F401 - registers the built-in components
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.utils.errors import UserInputError, report_user_errors


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(model: nn.Module) -> List[Tuple[str, int]]:
    """(part, parameters) rows for an MSMFormer-style model, then the total."""
    rows = []
    for label, path in (
        ("backbone", "backbone"),
        ("pixel decoder", "sem_seg_head.pixel_decoder"),
        ("transformer decoder", "sem_seg_head.predictor"),
        ("criterion", "criterion"),
    ):
        module = model
        for attr in path.split("."):
            module = getattr(module, attr, None)
        if module is not None:
            rows.append((label, count(module)))
    rows.append(("total", count(model)))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="a LazyConfig file with a `model` entry")
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. model.transformer_decoder.num_layers=8")
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error in the input")
    args = parser.parse_args(argv)
    with report_user_errors("model_info.py", debug=args.debug):
        return show(args)


def show(args: argparse.Namespace) -> int:
    cfg = LazyConfig.apply_overrides(LazyConfig.load(args.config), args.overrides)
    if cfg.get("model", None) is None:
        raise UserInputError(f"{args.config} has no 'model' entry (or it is null): give a model config")
    model = instantiate(cfg.model)
    rows = parameter_table(model)
    width = max(len(r[0]) for r in rows)
    print(f"{'module':<{width}}  {'parameters':>12}")
    print(f"{'-' * width}  {'-' * 12}")
    for name, n in rows:
        print(f"{name:<{width}}  {n:>12,}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
