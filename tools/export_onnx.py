#!/usr/bin/env python
"""Export MSMFormer's network (backbone, pixel decoder, transformer decoder) to ONNX.

    python tools/export_onnx.py --output model.onnx                 # the shipped model, 240 x 320
    python tools/export_onnx.py --zoom-in --output zoom.onnx        # its zoom-in network, 96 x 96
    python tools/export_onnx.py --output model.onnx --dynamic       # any height and width
    python tools/export_onnx.py --config-file configs/tabletop/msmformer_rgbd.py \\
        --weights rgbd.pth --output rgbd.onnx --height 480 --width 640

The graph's inputs are "image" (B, 3, H, W) normalised and "xyz" (B, 3, H, W) metres (RGB-D
models), zero-padded to the model's size divisibility; its outputs are "pred_logits" and
"pred_masks". The preprocessing and the instance post-processing stay in Python:
msm_plugin.export.OnnxRuntimeModel runs the file as a model (``msm-segment --backend
onnxruntime --onnx model.onnx``, with ``--zoom-in-onnx zoom.onnx`` for the zoom-in that the
torch backend runs by default). The size defaults to the config's input size; --dynamic
frees it (checked by onnxruntime at a second size; a model whose graph keeps the traced size
is refused). Needs the ``onnx`` extra (pip install -e ".[onnx]").
"""
import argparse
import sys
from typing import Optional, Sequence

from msm_plugin.utils.errors import UserInputError, report_user_errors


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config-file", help="model config (.py or .yaml); default: the shipped model for real frames")
    p.add_argument("--weights", help="checkpoint (.pth); required with --config-file")
    p.add_argument("--zoom-in", action="store_true",
                   help="export the shipped zoom-in network instead of the shipped model (no --config-file)")
    p.add_argument("--output", required=True, help="the .onnx file to write")
    p.add_argument("--height", type=int, help="input height (default: the config's input size)")
    p.add_argument("--width", type=int, help="input width (default: the config's input size)")
    p.add_argument("--dynamic", action="store_true", help="free input height and width")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: msm_plugin.export.ONNX_OPSET)")
    p.add_argument("opts", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. model.score_threshold=0.6")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def run(args: argparse.Namespace) -> dict:
    from msm_plugin.export import ONNX_OPSET, export_onnx, load_first_stage
    from msm_plugin.model_zoo import DEFAULT_CONFIG, DEFAULT_WEIGHTS, DEFAULT_ZOOM_IN_CONFIG, DEFAULT_ZOOM_IN_WEIGHTS

    if args.zoom_in and (args.config_file is not None or args.weights is not None):
        raise UserInputError("--zoom-in exports the shipped zoom-in network: drop --config-file and --weights "
                             "(a zoom-in network of your own is exported like any model, with them)")
    if args.config_file is None:
        if args.weights is not None:
            raise UserInputError("--weights needs its --config-file")
        config, weights = (DEFAULT_ZOOM_IN_CONFIG, DEFAULT_ZOOM_IN_WEIGHTS) if args.zoom_in else (DEFAULT_CONFIG,
                                                                                                  DEFAULT_WEIGHTS)
    elif args.weights is None:
        raise UserInputError("--config-file needs --weights")
    else:
        config, weights = args.config_file, args.weights
    if (args.height is None) != (args.width is None):
        raise UserInputError("give both --height and --width, or neither")
    first_stage, test_time = load_first_stage(config, weights, overrides=args.opts)
    size = (args.height, args.width) if args.height is not None else test_time["input_size"]
    if size is None:
        raise UserInputError(f"{config} names no input size: give --height and --width")
    meta = export_onnx(first_stage, args.output, height=size[0], width=size[1], dynamic=args.dynamic,
                       test_time=test_time, opset=args.opset or ONNX_OPSET)
    shape = "dynamic height and width" if meta["fixed_size"] is None else "x".join(map(str, meta["fixed_size"]))
    print(f"Wrote {args.output}: {meta['input_format']} model, inputs {', '.join(meta['input_names'])} ({shape})")
    return meta


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_intermixed_args(argv)
    with report_user_errors("export_onnx.py", debug=args.debug):
        run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
