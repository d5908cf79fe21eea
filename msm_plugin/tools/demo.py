"""msm-segment: segment unseen objects in RGB-D frames with a trained MSMFormer.

    msm-segment --color 000000-color.png --depth 000000-depth.png --camera camera_params.json --output out/
    msm-segment --input-dir data/demo --output out/            # NNNNNN-color/-depth.png, rgb/ + depth/, *.pcd
    msm-segment --pcd cloud.pcd --output out/
    msm-segment ... --config-file cfg.py --weights model_final.pth [--refine --refine-config-file ... --refine-weights ...]

Depth images are uint16 millimetres (PNG) or floating-point metres (float32 TIFF; EXR where
OpenCV reads it); .pcd points are metres. Without --config-file/--weights the shipped
model for real frames (msm_plugin/model_zoo: 240 x 320, masks refined with the table plane) is used.
Per frame it writes <stem>-label.png (uint16 ids, 0 background), <stem>-overlay.png,
<stem>-confidence.png (heat map) and <stem>-instances.json (score, bbox [x, y, w, h], area,
COCO RLE with ascii counts, for every id of the label map). Errors are one line (exit 2);
--debug shows the traceback.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import warnings
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from msm_plugin.data.camera import check_intrinsics, read_camera_json
from msm_plugin.data.frame import read_rgbd_frame
from msm_plugin.data.io import DepthUnitWarning, check_depth_units
from msm_plugin.data.transforms import resize_rgbd
from msm_plugin.model_zoo import DEFAULT_CONFIG, DEFAULT_WEIGHTS
from msm_plugin.utils.file_io import check_writable_dir, write_image, write_json

__all__ = ["Frame", "DepthUnitWarning", "find_frames", "load_frame", "check_depth_units", "build_predictor",
           "segment_frame", "write_outputs", "main"]

logger = logging.getLogger("msm_plugin.demo")

COLOR_EXTS = (".png", ".jpg", ".jpeg")
DEPTH_EXTS = (".png", ".tif", ".tiff", ".exr")


@dataclass
class Frame:
    """One input: BGR image (H, W, 3) uint8, XYZ (H, W, 3) float32 metres (0 = no depth)."""

    name: str
    bgr: np.ndarray
    xyz: np.ndarray


# ------------------------------------------------------------------ inputs
def resolve_camera(args: argparse.Namespace, search_dirs: Sequence[str]) -> Optional[dict]:
    """Intrinsics from --fx/--fy/--cx/--cy, else --camera, else camera_params.json in ``search_dirs``."""
    given = [args.fx, args.fy, args.cx, args.cy]
    if any(v is not None for v in given):
        if any(v is None for v in given):
            raise ValueError("--fx, --fy, --cx and --cy must be given together")
        camera = {"fx": args.fx, "fy": args.fy, "cx": args.cx, "cy": args.cy}
        check_intrinsics(camera, "--fx/--fy/--cx/--cy")
        return camera
    if args.camera:
        return read_camera_json(args.camera)
    for d in search_dirs:
        path = os.path.join(d, "camera_params.json")
        if os.path.isfile(path):
            return read_camera_json(path)
    return None


def load_frame(*, color: Optional[str] = None, depth: Optional[str] = None, pcd: Optional[str] = None,
               camera: Optional[dict] = None, allow_missing_depth: bool = False) -> Frame:
    """Read one frame from a colour image + depth image (uint16 mm or float metres) + intrinsics,
    or from an organised .pcd (with its rgb field, or ``color``); see data.read_rgbd_frame."""
    bgr, xyz = read_rgbd_frame(color=color, depth=depth, pcd=pcd, camera=camera,
                               allow_missing_depth=allow_missing_depth)
    if pcd is not None:
        return Frame(os.path.splitext(os.path.basename(pcd))[0], bgr, xyz)
    stem = os.path.splitext(os.path.basename(color))[0]
    for suffix in ("-color", "_color", "-rgb", "_rgb"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    return Frame(stem, bgr, xyz)


def _by_stem(paths: Sequence[str], suffix: str, exts: Sequence[str]) -> Tuple[dict, List[str]]:
    """{stem: path} of the files named <stem><suffix><ext> (the first of ``exts`` wins), and the
    files of the same stem with a later extension."""
    found, extra = {}, []
    for ext in exts:
        for p in paths:
            name = os.path.basename(p)
            if name.lower().endswith(suffix + ext):
                stem = name[: len(name) - len(suffix + ext)]
                if stem in found:
                    extra.append(p)
                else:
                    found[stem] = p
    return found, extra


def _pair(colors: dict, depths: dict) -> Tuple[List[dict], List[str]]:
    frames = [{"color": colors[s], "depth": depths[s]} for s in sorted(colors.keys() & depths.keys())]
    unmatched = sorted([colors[s] for s in colors.keys() - depths.keys()] +
                       [depths[s] for s in depths.keys() - colors.keys()])
    return frames, unmatched


def _listing(folder: str, sub: str = "") -> List[str]:
    d = os.path.join(folder, sub)
    if not os.path.isdir(d):
        return []
    return [os.path.join(d, f) for f in sorted(os.listdir(d)) if not f.startswith(".")]


def _names(paths: Sequence[str], root: str, limit: int = 10) -> str:
    names = [os.path.relpath(p, root) for p in paths]
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def find_frames(input_dir: str) -> List[dict]:
    """The frames of a folder as load_frame keyword dicts: NNNNNN-color.png + NNNNNN-depth.png
    (depth also .tif/.tiff/.exr) pairs, else rgb/ + depth/ subfolders with matching names, else
    *.pcd files. Colour or depth files without a partner are skipped with a UserWarning that
    lists them; a folder with no frame raises FileNotFoundError."""
    if not os.path.isdir(input_dir):
        raise FileNotFoundError(f"input folder not found: {input_dir!r}")
    top = _listing(input_dir)
    colors, extra_c = _by_stem(top, "-color", COLOR_EXTS)
    depths, extra_d = _by_stem(top, "-depth", DEPTH_EXTS)
    pairs, unmatched = _pair(colors, depths)
    unmatched += extra_c + extra_d
    layouts = [("NNNNNN-color/-depth pairs", pairs)]
    if os.path.isdir(os.path.join(input_dir, "rgb")) or os.path.isdir(os.path.join(input_dir, "depth")):
        colors, extra_c = _by_stem(_listing(input_dir, "rgb"), "", COLOR_EXTS)
        depths, extra_d = _by_stem(_listing(input_dir, "depth"), "", DEPTH_EXTS)
        sub, sub_unmatched = _pair(colors, depths)
        unmatched += sub_unmatched + extra_c + extra_d
        layouts.append(("rgb/ + depth/ subfolders", sub))
    layouts.append((".pcd files", [{"pcd": p} for p in top if p.lower().endswith(".pcd")]))
    if unmatched:
        warnings.warn(f"{input_dir}: skipped {len(unmatched)} colour/depth file(s) without a partner of the same "
                      f"name: {_names(unmatched, input_dir)}", UserWarning, stacklevel=2)
    used = [(name, frames) for name, frames in layouts if frames]
    if not used:
        raise FileNotFoundError(f"no frames in {input_dir!r}: expected NNNNNN-color.png + NNNNNN-depth.png, "
                                "rgb/ + depth/ subfolders, or *.pcd files"
                                + (f" (unmatched: {_names(unmatched, input_dir)})" if unmatched else ""))
    if len(used) > 1:
        warnings.warn(f"{input_dir}: reading its {used[0][0]}; ignoring its "
                      + ", ".join(f"{len(frames)} {name}" for name, frames in used[1:]), UserWarning, stacklevel=2)
    return used[0][1]


# ------------------------------------------------------------------ model
def _load_model(config_file: str, weights: str, device: str, score_threshold: Optional[float],
                compile_backbone: bool = False):
    import msm_plugin.modeling  # noqa: F401 - registers the model components (a YAML config names them)
    from msm_plugin.checkpoint import Checkpointer
    from msm_plugin.config import LazyConfig, instantiate

    if not os.path.isfile(config_file):
        raise FileNotFoundError(f"config file not found: {config_file!r}")
    if not os.path.isfile(weights):
        raise FileNotFoundError(f"weights not found: {weights!r}")
    cfg = LazyConfig.load(config_file)
    if compile_backbone:
        cfg.model.compile_backbone = True
    model = instantiate(cfg.model)
    Checkpointer(model).load(weights)
    if score_threshold is not None and hasattr(model, "score_threshold"):
        model.score_threshold = float(score_threshold)
    size = cfg.get("demo", {}).get("input_size") if "demo" in cfg else None
    return model.to(device).eval(), (tuple(int(s) for s in size) if size else None)


def build_predictor(args: argparse.Namespace):
    """(model, input size (h, w) or None) from the command line (first stage, or the
    ZoomInRefiner of both stages with --refine)."""
    config = args.config_file or DEFAULT_CONFIG
    weights = args.weights or (DEFAULT_WEIGHTS if not args.config_file else None)
    if weights is None:
        raise ValueError("--config-file needs --weights")
    if not args.config_file and not (os.path.isfile(DEFAULT_CONFIG) and os.path.isfile(DEFAULT_WEIGHTS)):
        raise FileNotFoundError(f"no shipped model in {os.path.dirname(DEFAULT_CONFIG)!r}: give --config-file "
                                "and --weights (e.g. output/synthetic_msmformer_rgbd/model_final.pth)")
    compile_backbone = bool(getattr(args, "compile", False))
    model, size = _load_model(config, weights, args.device, args.score_threshold, compile_backbone)
    if args.refine:
        if not args.refine_config_file or not args.refine_weights:
            raise ValueError("--refine needs --refine-config-file and --refine-weights (the zoom-in network)")
        from msm_plugin.modeling.zoom_in import ZoomInRefiner

        second, _ = _load_model(args.refine_config_file, args.refine_weights, args.device, args.score_threshold,
                                compile_backbone)
        model = ZoomInRefiner(first_stage=model, second_stage=second).to(args.device).eval()
    return model, size


def build_table_refiner(args: argparse.Namespace):
    """The TableRefiner of the config's ``demo.table_refine`` (the shipped model has one), or
    None: with ``--no-table-refine``, or when the config has none."""
    if getattr(args, "no_table_refine", False):
        return None
    from msm_plugin.config import LazyConfig, instantiate

    config = args.config_file or DEFAULT_CONFIG
    if not os.path.isfile(config):
        return None
    demo = LazyConfig.load(config, keys=["demo"]).get("demo", None) or {}
    spec = demo.get("table_refine", None)
    return instantiate(spec) if spec else None


def segment_frame(model, frame: Frame, *, device: str = "cpu",
                  input_size: Optional[Tuple[int, int]] = None, refiner=None) -> dict:
    """Run the model on one frame; outputs at the frame's size: {"label_map" (H, W) int64
    numpy, "confidence" (H, W) float32, "scores": {id: score}}. With a ``refiner``
    (msm_plugin.geometry.TableRefiner) the label map is refined with the frame's table plane
    at full resolution, and the model's own is kept as "model_label_map"."""
    h, w = frame.bgr.shape[:2]
    bgr, xyz = frame.bgr, frame.xyz
    if input_size is not None and tuple(input_size) != (h, w):
        bgr, xyz = resize_rgbd(bgr, xyz, tuple(input_size))  # as the mapper resizes training samples
    inp = {"image": torch.from_numpy(np.ascontiguousarray(bgr.transpose(2, 0, 1))).to(device),
           "xyz": torch.from_numpy(np.ascontiguousarray(xyz.transpose(2, 0, 1))).to(device),
           "height": h, "width": w}
    with torch.no_grad():
        (out,) = model([inp])
    if out.get("refined_label_map") is not None:
        label = out["refined_label_map"]
        ids = [int(i) for i in torch.unique(label) if i > 0]
        scores = {i: 1.0 for i in ids}
    else:
        label = out["label_map"]
        s = out["instances"]["scores"].detach().cpu().tolist()
        scores = {j + 1: float(v) for j, v in enumerate(s)}  # id j+1 is the j-th most confident
    label = label.detach().cpu().numpy().astype(np.int64)
    conf = out.get("confidence")
    conf = np.zeros((h, w), np.float32) if conf is None else conf.detach().cpu().float().numpy()
    if conf.shape != (h, w):
        conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_LINEAR)
    result = {"label_map": label, "confidence": conf, "scores": scores}
    if refiner is not None:
        result["model_label_map"] = label
        result["label_map"], result["scores"] = refiner(label, frame.xyz, scores)
    return result


def instances_json(label_map: np.ndarray, scores: dict) -> List[dict]:
    """One entry per id present in ``label_map``: id, score, bbox [x, y, w, h], area, COCO RLE."""
    from pycocotools import mask as mask_utils

    out = []
    for i in np.unique(label_map):
        if i <= 0:
            continue
        rle = mask_utils.encode(np.asfortranarray((label_map == i).astype(np.uint8)))
        rle["counts"] = rle["counts"].decode("ascii")
        out.append({"id": int(i), "score": float(scores.get(int(i), 0.0)),
                     "bbox": [float(v) for v in mask_utils.toBbox(rle)], "area": int(mask_utils.area(rle)),
                     "segmentation": {"size": [int(s) for s in rle["size"]], "counts": rle["counts"]}})
    return out


def write_outputs(output_dir: str, frame: Frame, result: dict) -> dict:
    """Write the four files of a frame, each atomically (OutputWriteError names a file that
    could not be written); returns their paths."""
    from msm_plugin.utils.visualize import confidence_heatmap, overlay

    check_writable_dir(output_dir)
    label = result["label_map"]
    if label.max(initial=0) > 65535:
        raise ValueError(f"{frame.name}: more than 65535 objects do not fit a uint16 label PNG")
    paths = {k: os.path.join(output_dir, f"{frame.name}-{k}.{ext}")
             for k, ext in (("label", "png"), ("overlay", "png"), ("confidence", "png"), ("instances", "json"))}
    write_image(paths["label"], label.astype(np.uint16))
    write_image(paths["overlay"], overlay(label, frame.bgr))
    write_image(paths["confidence"], confidence_heatmap(result["confidence"]))
    write_json(paths["instances"], instances_json(label, result["scores"]))
    return paths


# ------------------------------------------------------------------ command line
def argument_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msm-segment", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--config-file", help="model config (.py or .yaml); default: the shipped model for real frames")
    p.add_argument("--weights", help="checkpoint (.pth)")
    src = p.add_argument_group("input (one of)")
    src.add_argument("--color", help="colour PNG (with --depth)")
    src.add_argument("--depth", help="depth image: uint16 millimetres (PNG) or float32 metres (TIFF)")
    src.add_argument("--pcd", help="organised .pcd point cloud (metres)")
    src.add_argument("--input-dir", help="folder of frames")
    cam = p.add_argument_group("camera (for depth images)")
    cam.add_argument("--camera", help="JSON with fx, fy, x_offset (cx), y_offset (cy)[, img_width, img_height]")
    for k in ("fx", "fy", "cx", "cy"):
        cam.add_argument(f"--{k}", type=float)
    p.add_argument("--output", required=True, help="output folder")
    p.add_argument("--refine", action="store_true", help="zoom-in refinement with a second network")
    p.add_argument("--refine-config-file")
    p.add_argument("--refine-weights")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the backbone (first frame compiles; eager where compiling fails)")
    p.add_argument("--score-threshold", type=float, help="keep instances scoring above it (config default)")
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"),
                   help="resize frames to this size for the model (default: the config's demo.input_size)")
    p.add_argument("--no-table-refine", action="store_true",
                   help="keep the model's masks as they are (default: refine them with the table plane "
                        "when the config's demo.table_refine says so, as the shipped model's does)")
    p.add_argument("--allow-missing-depth", action="store_true",
                   help="segment a frame without any valid depth from colour alone (refused by default)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def run(args: argparse.Namespace) -> List[dict]:
    """Segment every frame the arguments name; returns the written paths per frame."""
    if args.device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda, but CUDA is not available")
    if args.input_dir:
        if args.color or args.depth or args.pcd:
            raise ValueError("give --input-dir or --color/--depth/--pcd, not both")
        jobs = find_frames(args.input_dir)
        camera = resolve_camera(args, [args.input_dir])
    elif args.pcd:
        jobs, camera = [{"pcd": args.pcd, "color": args.color}], None
    elif args.color and args.depth:
        jobs = [{"color": args.color, "depth": args.depth}]
        camera = resolve_camera(args, [os.path.dirname(os.path.abspath(args.color))])
    else:
        raise ValueError("no input: give --color and --depth, --pcd, or --input-dir")
    for job in jobs:  # fail on a missing file before loading the model
        for key in ("color", "depth", "pcd"):
            if job.get(key) and not os.path.isfile(job[key]):
                raise FileNotFoundError(f"{key} file not found: {job[key]!r}")
    check_writable_dir(args.output)

    def load(job):
        return load_frame(camera=camera if "pcd" not in job else None, allow_missing_depth=args.allow_missing_depth,
                          **job)

    first = load(jobs[0])  # a bad frame, depth or camera fails before the model is built
    model, size = build_predictor(args)
    refiner = build_table_refiner(args)
    if args.input_size:
        size = tuple(args.input_size)
    from tqdm import tqdm

    written = []
    for k, job in enumerate(tqdm(jobs, desc="msm-segment", disable=len(jobs) < 2)):
        frame = first if k == 0 else load(job)
        if not (frame.xyz[..., 2] > 0).any():
            logger.warning("msm-segment: %s has no valid depth; its result is from colour alone "
                           "(--allow-missing-depth)", frame.name)
        result = segment_frame(model, frame, device=args.device, input_size=size, refiner=refiner)
        written.append(write_outputs(args.output, frame, result))
    return written


def _one_line(e: BaseException) -> str:
    text = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
    return text or type(e).__name__


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"msm-segment: warning: {_one_line(message)}", file=sys.stderr)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = argument_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    with warnings.catch_warnings():
        if not args.debug:  # one line per warning, without the source location
            warnings.showwarning = _show_warning
        try:
            written = run(args)
        except (OSError, ValueError, RuntimeError) as e:  # a user's input or environment; --debug for the traceback
            if args.debug:
                raise
            print(f"msm-segment: error: {_one_line(e)}", file=sys.stderr)
            return 2
    print(f"msm-segment: wrote {len(written)} frame(s) to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
