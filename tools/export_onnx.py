#!/usr/bin/env python
"""Export a model's networks (backbone, pixel decoder, transformer decoder) to ONNX.

    python tools/export_onnx.py --output model.onnx                 # the shipped pipeline, 240 x 320
    python tools/export_onnx.py --output model.onnx --dynamic       # any height and width
    python tools/export_onnx.py --config-file configs/tabletop/msmformer_rgbd.py \\
        --weights rgbd.pth --output rgbd.onnx --height 480 --width 640

A config whose model has a zoom-in (the shipped pipeline: a ZoomInRefiner of two networks)
exports both: the first stage to --output (model.onnx) and the zoom-in network beside it
(model.zoom_in.onnx, at its crop size); the first stage's metadata names that file and the
zoom-in's paste rule, so ``msm-segment --backend onnxruntime --onnx model.onnx`` runs the
whole pipeline (keep the two files together). The graphs' inputs are "image" (B, 3, H, W)
normalised and "xyz" (B, 3, H, W) metres (RGB-D models), zero-padded to the model's size
divisibility; their outputs are "pred_logits" and "pred_masks". The preprocessing, the
instance post-processing and the test-time stages stay in Python (msm_plugin.export).
--height/--width: the size the frames are resized to (the metadata's input size) and the
graph is traced at (default: the config's input size); --dynamic frees the graphs' height
and width (checked by onnxruntime at a second size; a model whose graph keeps the traced
size is refused). Needs the ``onnx`` extra (pip install -e ".[onnx]").
"""
import argparse
import os
import sys
from typing import List, Optional, Sequence, Tuple

from msm_plugin.utils.errors import UserInputError, report_user_errors


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config-file", help="model config (.py or .yaml); default: the shipped pipeline for real frames")
    p.add_argument("--weights", help="checkpoint (.pth) of the whole model; default: the weights the config's "
                                     "networks name (the shipped pipeline's)")
    p.add_argument("--output", required=True, help="the .onnx file to write (the first stage); a zoom-in network "
                                                   "goes beside it as NAME.zoom_in.onnx")
    p.add_argument("--height", type=int, help="input height (default: the config's input size)")
    p.add_argument("--width", type=int, help="input width (default: the config's input size)")
    p.add_argument("--dynamic", action="store_true", help="free input height and width")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: msm_plugin.export.ONNX_OPSET)")
    p.add_argument("opts", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. model.score_threshold=0.6")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def run(args: argparse.Namespace) -> List[Tuple[str, dict]]:
    from msm_plugin.export import ONNX_OPSET, check_export_size, check_opset, export_model_files
    from msm_plugin.model_zoo import DEFAULT_CONFIG

    # the numbers first, before anything is loaded
    if (args.height is None) != (args.width is None):
        raise UserInputError("give both --height and --width, or neither")
    if args.height is not None:
        check_export_size(args.height, args.width, "--height/--width")
    opset = check_opset(ONNX_OPSET if args.opset is None else args.opset, "--opset")
    if args.config_file is None and args.weights is not None:
        raise UserInputError("--weights needs its --config-file")
    if os.path.isdir(args.output):
        raise UserInputError(f"--output {args.output!r} is a folder: name the .onnx file to write")
    config = args.config_file or DEFAULT_CONFIG
    written = export_model_files(config, args.weights, args.output, height=args.height, width=args.width,
                                 dynamic=args.dynamic, opset=opset, overrides=args.opts)
    for path, meta in written:
        shape = "dynamic height and width" if meta["fixed_size"] is None else "x".join(map(str, meta["fixed_size"]))
        what = "first stage" if meta["graph"] == "first_stage" else "zoom-in network"
        zoom = f"; runs the zoom-in graph {meta['zoom_in']['onnx']}" if meta.get("zoom_in") else ""
        print(f"Wrote {path}: {what}, {meta['input_format']} ({shape}){zoom}")
    return written


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_intermixed_args(argv)
    with report_user_errors("export_onnx.py", debug=args.debug):
        run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
