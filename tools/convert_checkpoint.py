#!/usr/bin/env python
"""Convert one of the authors' published checkpoints into ours, strictly.

    python tools/convert_checkpoint.py SRC DST --config-file configs/tabletop/msmformer_rgbd.py
    python tools/convert_checkpoint.py crop_RGBD_pretrained.pth zoomin.pth \\
        --config-file configs/tabletop/msmformer_rgbd_zoomin.py
    python tools/convert_checkpoint.py seg_resnet34_8s_..._epoch_16.checkpoint.pth init.pth \\
        --config-file configs/tabletop/msmformer_rgbd.py --backbone-only

SRC: an MSMFormer detectron2 checkpoint (first stage or zoom-in, RGB-D or RGB), a UCN
backbone checkpoint, or one of ours. The model built from CONFIG (after the KEY=VALUE
overrides) defines the keys and shapes every tensor must fit; on any mismatch the tool lists
the problems, writes nothing and exits with status 1. An unreadable SRC (truncated, or holding
pickled objects that weights_only loading refuses), a bad override or a DST that cannot be
written exits with status 2 and a one-line message (``--debug`` or ``MSM_DEBUG=1`` shows the
traceback). DST holds {"model": state_dict,
"__meta__": {"converted_from", ...}} and loads with ``train_net.py --weights DST``.
"""
import argparse
import os
import sys

import msm_plugin  # noqa: F401 - registers the built-in components
from msm_plugin.checkpoint import CheckpointMismatchError, convert_checkpoint, load_checkpoint_file, save_converted
from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.utils.errors import UserInputError, report_user_errors


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", metavar="SRC", help="the published checkpoint (.pth)")
    parser.add_argument("dst", metavar="DST", help="where to write ours (.pth)")
    parser.add_argument("--config-file", required=True, metavar="FILE", help="the config whose model receives the weights")
    parser.add_argument(
        "--backbone-only",
        action="store_true",
        help="take only the backbone from SRC (e.g. a UCN backbone checkpoint into an MSMFormer "
        "config); every other model tensor is reported and left at initialisation",
    )
    parser.add_argument(
        "--unsafe-pickle",
        action="store_true",
        help="read SRC with torch.load(weights_only=False): only for files you trust",
    )
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error in the input")
    parser.add_argument("opts", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. model.transformer_decoder.num_layers=9")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_intermixed_args(argv)
    # an unreadable or refused SRC, a missing file or a bad override: one line, status 2
    with report_user_errors("convert_checkpoint.py", debug=args.debug):
        return convert(args)


def check_destination(dst: str) -> None:
    """Refuse, before any work, a DST that is a folder or lies in a missing folder (a
    read-only folder shows when writing: OutputWriteError names DST)."""
    folder = os.path.dirname(os.path.abspath(dst))
    if os.path.isdir(dst):
        raise UserInputError(f"DST {dst} is a folder: give a file name, e.g. {os.path.join(dst, 'converted.pth')}")
    if not os.path.isdir(folder):
        raise UserInputError(f"DST {dst}: its folder {folder} does not exist; create it or write elsewhere")
    if not os.access(folder, os.W_OK):
        raise UserInputError(f"DST {dst}: its folder {folder} is not writable; write elsewhere")


def convert(args: argparse.Namespace) -> int:
    check_destination(args.dst)
    cfg = LazyConfig.apply_overrides(LazyConfig.load(args.config_file), args.opts)
    if cfg.get("model", None) is None:
        raise UserInputError(f"{args.config_file} has no 'model' entry (or it is null): give a model config")
    model = instantiate(cfg.model)
    checkpoint = load_checkpoint_file(args.src, weights_only=not args.unsafe_pickle)
    try:
        conversion = convert_checkpoint(checkpoint["model"], model, backbone_only=args.backbone_only, source=args.src)
    except CheckpointMismatchError as e:
        print(f"convert_checkpoint: refused, {args.dst} not written.\n{e}", file=sys.stderr)
        return 1
    save_converted(conversion, args.dst, source=args.src, config=args.config_file)
    print(f"Read {args.src}: layout {conversion.layout!r}, {len(conversion.state_dict)} tensors mapped onto {args.config_file}")
    if conversion.filled:
        print(f"{len(conversion.filled)} BatchNorm num_batches_tracked counters absent from SRC were set to 0")
    if conversion.ignored:
        print(f"In SRC but outside the backbone, not used ({len(conversion.ignored)}):")
        print("\n".join(f"  {k}" for k in conversion.ignored))
    if conversion.left_at_init:
        print(f"Not in checkpoint, left at initialisation ({len(conversion.left_at_init)}):")
        print("\n".join(f"  {k}" for k in conversion.left_at_init))
    print(f"Wrote {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
