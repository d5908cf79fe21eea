"""msm-segment: segment unseen objects in RGB-D frames with a trained MSMFormer.

    msm-segment --color 000000-color.png --depth 000000-depth.png --camera camera_params.json --output out/
    msm-segment --input-dir data/demo --output out/            # NNNNNN-color/-depth.png, rgb/ + depth/, *.pcd
    msm-segment --pcd cloud.pcd --output out/
    msm-segment ... --config-file cfg.py --weights model_final.pth [--refine --refine-config-file ... --refine-weights ...]
    msm-segment ... --backend onnxruntime --onnx model.onnx   # tools/export_onnx.py's graphs (model.zoom_in.onnx beside it)

Depth images are uint16 millimetres (PNG) or floating-point metres (float32 TIFF; EXR where
OpenCV reads it); .pcd points are metres. Without --config-file/--weights the shipped
model for real frames (msm_plugin/model_zoo: 240 x 320, masks refined with the table plane) is used.
Per frame it writes <stem>-label.png (uint16 ids, 0 background), <stem>-overlay.png,
<stem>-confidence.png (heat map) and <stem>-instances.json ({"frame", "notes", "instances"}:
per id of the label map its score, bbox [x, y, w, h], area and COCO RLE with ascii counts;
score 0.0: an object the table refiner found from depth alone, left out under
--score-threshold; a note, also printed as one warning line, per test-time stage that found
no table plane or dropped more than half of the objects it received). The four files of a frame
change together: after an error, Ctrl-C or SIGTERM a frame's files are all of this run or all
as before. Errors are one line (exit 2); Ctrl-C exits 130, SIGTERM 143; --debug shows the
traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import secrets
import sys
import warnings
from typing import Iterator, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from msm_plugin.data.camera import check_intrinsics, read_camera_json
from msm_plugin.data.frame import Frame, find_frames, frame_name, label_path, load_frame
from msm_plugin.data.frame_check import FrameWarning, check_frame
from msm_plugin.inference import Prediction, Predictor, check_input_size, check_score_threshold
from msm_plugin.utils.errors import UserInputError, report_user_errors, sigterm_as_interrupt
from msm_plugin.utils.file_io import (OutputWriteError, atomic_write_group, check_writable_dir, finish_group_write,
                                     group_journal_renames)
from msm_plugin.utils.folder_lock import FolderLock
from msm_plugin.utils.precision import PRECISIONS

__all__ = ["finish_interrupted_writes", "instance_entries", "instances_json", "main", "output_paths", "write_outputs"]

logger = logging.getLogger("msm_plugin.segment")


# ------------------------------------------------------------------ inputs
def resolve_camera(args: argparse.Namespace, search_dirs: Sequence[str]) -> Optional[dict]:
    """Intrinsics from --fx/--fy/--cx/--cy, else --camera, else camera_params.json in ``search_dirs``."""
    given = [args.fx, args.fy, args.cx, args.cy]
    if any(v is not None for v in given):
        if any(v is None for v in given):
            raise UserInputError("--fx, --fy, --cx and --cy must be given together")
        if args.camera:
            raise UserInputError(f"give the intrinsics once: --camera {args.camera} or --fx/--fy/--cx/--cy, not both")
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


# ------------------------------------------------------------------ outputs
def instances_json(name: str, pred: Prediction) -> dict:
    """The content of frame ``name``'s <stem>-instances.json: ``{"frame": name, "notes": [...],
    "instances": [...]}``; the notes are the prediction's (the test-time stages that found no
    table plane or dropped most of the objects they received: {"stage", "reason", "message"}),
    the instances :func:`instance_entries` of its label map."""
    return {"frame": name, "notes": [dict(note) for note in pred.notes],
            "instances": instance_entries(pred.label_map, pred.scores)}


def instance_entries(label_map: np.ndarray, scores: dict) -> List[dict]:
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


OUTPUTS = (("label", "png"), ("overlay", "png"), ("confidence", "png"), ("instances", "json"))
# One journal per frame written, named by a random token, never by the frame's name (which may
# hold any character, a newline too): two runs writing one frame never share a journal.
_JOURNAL = ".msm-segment-journal.{token}"
_JOURNAL_RE = re.compile(r"\.msm-segment-journal\.[0-9a-f]{16}")
_OLD_JOURNAL_RE = re.compile(r"\.(?P<name>.+)\.msm-segment-journal", re.DOTALL)  # left by earlier versions
# the temporaries of the four outputs and of a journal (utils.file_io: .<final name>.XXXXXXXX.tmp);
# always fullmatch with re.DOTALL: "." and "$" must not stop at a newline in a frame's name
_TEMPORARY_RE = re.compile(r"\..+-(?:(?:label|overlay|confidence)\.png|instances\.json)\.[a-z0-9_]{8}\.tmp|"
                           r"\.\.msm-segment-journal\.[0-9a-f]{16}\.[a-z0-9_]{8}\.tmp", re.DOTALL)


def output_paths(output_dir: str, name: str) -> dict:
    """{"label", "overlay", "confidence", "instances"}: the paths of frame ``name``'s outputs."""
    return {k: os.path.join(output_dir, f"{name}-{k}.{ext}") for k, ext in OUTPUTS}


def _encoded(path: str, image: np.ndarray) -> bytes:
    """``image`` encoded by the extension of ``path``, as utils.file_io.write_image encodes it."""
    try:
        ok, buf = cv2.imencode(os.path.splitext(path)[1], image)
    except cv2.error as e:
        raise OutputWriteError(f"cannot encode {path!r}: {e.err}") from e
    if not ok:
        raise OutputWriteError(f"cannot encode {path!r}")
    return buf.tobytes()


def write_outputs(output_dir: str, frame: Frame, pred: Prediction) -> dict:
    """Write the four files of a frame together (utils.file_io.atomic_write_group): afterwards
    all four are this run's, or, after an error, Ctrl-C or SIGTERM, all four are as before
    (OutputWriteError names a file that could not be written); returns their paths."""
    from msm_plugin.utils.visualize import confidence_heatmap, overlay

    check_writable_dir(output_dir)
    label = pred.label_map
    if label.max(initial=0) > 65535:
        raise ValueError(f"{frame.name}: more than 65535 objects do not fit a uint16 label PNG")
    paths = output_paths(output_dir, frame.name)
    content = {"label": _encoded(paths["label"], label.astype(np.uint16)),
               "overlay": _encoded(paths["overlay"], overlay(label, frame.bgr)),
               "confidence": _encoded(paths["confidence"], confidence_heatmap(pred.confidence)),
               "instances": json.dumps(instances_json(frame.name, pred)).encode("utf-8")}
    atomic_write_group([(paths[k], (lambda fh, data=content[k]: fh.write(data))) for k, _ in OUTPUTS],
                       journal=os.path.join(output_dir, _JOURNAL.format(token=secrets.token_hex(8))))
    return paths


def _printable(name: str) -> str:
    return name if name.isprintable() else ascii(name)


def _journal_frame(journal: str) -> str:
    """The name of the frame whose outputs ``journal`` renames."""
    suffix = "-instances.json"
    for _, final in group_journal_renames(journal):
        if final.endswith(suffix):
            return final[: -len(suffix)]
    raise OutputWriteError(f"{journal}: lists no {suffix}, so it is not a journal of msm-segment; remove it")


def finish_interrupted_writes(output_dir: str) -> List[str]:
    """Complete the frames whose outputs a hard kill (SIGKILL, a power cut) left half renamed
    in ``output_dir`` (their journals), and remove the temporaries a kill left while a frame
    was being written; returns the frame names completed. Call it before writing into the
    folder, with no other msm-segment writing there."""
    done = []
    if not os.path.isdir(output_dir):
        return done
    for entry in sorted(os.listdir(output_dir)):
        old = _OLD_JOURNAL_RE.fullmatch(entry)
        if old or _JOURNAL_RE.fullmatch(entry):
            journal = os.path.join(output_dir, entry)
            name = old.group("name") if old else _journal_frame(journal)
            finish_group_write(journal)
            done.append(name)
    for entry in sorted(os.listdir(output_dir)):
        path = os.path.join(output_dir, entry)
        if _TEMPORARY_RE.fullmatch(entry) and os.path.isfile(path) and not os.path.islink(path):
            os.remove(path)
    if done:
        logger.warning(f"msm-segment: completed the outputs of {len(done)} frame(s) in {output_dir} that an earlier "
                       f"run was killed while writing: {', '.join(map(_printable, done))}")
    return done


def _entry(path: str) -> Optional[tuple]:
    """(device, inode of the folder, name): one directory entry however the path is spelt; None
    when the folder does not exist."""
    try:
        st = os.stat(os.path.dirname(os.path.abspath(path)))
    except OSError:
        return None
    return st.st_dev, st.st_ino, os.path.basename(path)


def check_outputs_spare_inputs(output_dir: str, jobs: Sequence[dict], others: Sequence[Tuple[str, str]] = ()) -> None:
    """Refuse a run, before anything is written, whose outputs would replace one of its inputs:
    a frame's files, the hand-made ground-truth label score_frames reads beside it (that name
    is msm-segment's label output when --output is the input folder), or ``others`` ((path,
    what it is): the camera JSON, the model files). UserInputError names the file."""
    if not os.path.isdir(output_dir):
        return
    outputs = {_entry(p) for job in jobs for p in output_paths(output_dir, frame_name(**job)).values()}
    inputs = [(job[k], f"the input {job[k]}") for job in jobs for k in ("color", "depth", "pcd") if job.get(k)]
    for job in jobs:
        label = label_path(job)
        if os.path.lexists(label):
            inputs.append((label, f"the ground-truth label of {job.get('color') or job['pcd']} that "
                                  "tools/score_frames.py reads (msm-segment cannot tell it from an earlier run's "
                                  "output written into the input folder)"))
    for path, what in [*inputs, *others]:
        if _entry(path) in outputs:
            raise UserInputError(f"--output {output_dir}: would write over {path}, {what}; choose an --output "
                                 "folder apart from the inputs")


def _named_files(args: argparse.Namespace, jobs: Sequence[dict]) -> List[Tuple[str, str]]:
    """(path, what it is) of the files the command line names besides the frames."""
    named = [(getattr(args, k), f"the file given as --{k.replace('_', '-')}")
             for k in ("camera", "config_file", "weights", "refine_config_file", "refine_weights", "onnx",
                       "zoom_in_onnx") if getattr(args, k, None)]
    folders = {args.input_dir} if args.input_dir else {os.path.dirname(os.path.abspath(j["color"])) for j in jobs
                                                        if j.get("color")}
    named += [(os.path.join(d, "camera_params.json"), "the camera JSON") for d in folders]
    return named


@contextlib.contextmanager
def claimed_output_folder(args: argparse.Namespace, jobs: Sequence[dict]) -> Iterator[None]:
    """The output folder, checked and locked for this run: refused when the outputs would
    replace an input (check_outputs_spare_inputs), created, locked against a second run
    writing into it (utils.folder_lock: FolderInUseError names the holder), and with the
    frames an earlier run was killed while writing completed (finish_interrupted_writes)."""
    check_outputs_spare_inputs(args.output, jobs, _named_files(args, jobs))
    check_writable_dir(args.output)
    with FolderLock(args.output, program="msm-segment", label=f"--output {args.output}"):
        finish_interrupted_writes(args.output)
        yield


# ------------------------------------------------------------------ command line
def argument_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msm-segment", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--config-file", help="model config (.py or .yaml); default: the shipped model for real frames")
    p.add_argument("--weights", help="checkpoint (.pth) of --config-file's model; not needed for a config whose "
                   "networks name their own weights (an exported pipeline YAML)")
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
    p.add_argument("--refine", action="store_true",
                   help="zoom-in refinement with a zoom-in network of your own (--refine-config-file, "
                        "--refine-weights); the shipped model runs the shipped one without it")
    p.add_argument("--no-zoom-in", action="store_true",
                   help="leave out the shipped zoom-in network (the first stage's masks go to the refiners)")
    p.add_argument("--refine-config-file")
    p.add_argument("--refine-weights")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--backend", default="torch", choices=("torch", "onnxruntime"),
                   help="run the model in torch (default) or an exported graph (--onnx) in onnxruntime (CPU)")
    p.add_argument("--onnx", help="the graph tools/export_onnx.py wrote (with --backend onnxruntime)")
    p.add_argument("--zoom-in-onnx", help="with --backend onnxruntime: the zoom-in graph the --onnx pipeline runs "
                                          "on a crop of each object, when not beside it (NAME.zoom_in.onnx, "
                                          "as tools/export_onnx.py writes it)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the backbone (first frame compiles; eager where compiling fails)")
    p.add_argument("--precision", choices=PRECISIONS,
                   help="the networks' arithmetic: fp32, bf16 (bfloat16 where it pays; emulated and slow on a "
                        "CPU without native bf16) or auto (bf16 where native); default: the config's (fp32)")
    p.add_argument("--score-threshold", type=float,
                   help="keep instances scoring above it (config default); also leaves out the objects the table "
                        "refiner adds from depth alone (score 0.0)")
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"),
                   help="resize frames to this size for the model, each side 32-4096 (default: the config's input "
                        "size)")
    p.add_argument("--no-table-refine", action="store_true",
                   help="do not refine the masks with the table plane (default: refine them when the config "
                        "has a table refiner, as the shipped model's does); the config's edge refiners, which "
                        "snap the outlines to colour and depth edges, still run")
    p.add_argument("--allow-missing-depth", action="store_true",
                   help="segment a frame without any valid depth from colour alone (refused by default)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def _camera_flags(args: argparse.Namespace) -> List[str]:
    return (["--camera"] if args.camera else []) + [f"--{k}" for k in ("fx", "fy", "cx", "cy")
                                                     if getattr(args, k) is not None]


def _jobs(args: argparse.Namespace):
    """(load_frame keyword dicts, camera or None) of the input arguments."""
    if args.input_dir:
        if args.color or args.depth or args.pcd:
            raise UserInputError("give --input-dir or --color/--depth/--pcd, not both")
        jobs = find_frames(args.input_dir)
        if all("pcd" in job for job in jobs) and _camera_flags(args):
            raise UserInputError(f"{' '.join(_camera_flags(args))}: the frames of {args.input_dir} are .pcd clouds, "
                                 "which hold their own XYZ; drop the intrinsics")
        return jobs, resolve_camera(args, [args.input_dir])
    if args.pcd:
        if args.depth:
            raise UserInputError(f"give --pcd {args.pcd} or --depth {args.depth}, not both (the .pcd holds the depth)")
        if _camera_flags(args):
            raise UserInputError(f"{' '.join(_camera_flags(args))}: --pcd {args.pcd} holds its own XYZ; drop the "
                                 "intrinsics (they apply to a --depth image)")
        return [{"pcd": args.pcd, "color": args.color}], None
    if args.color and args.depth:
        return [{"color": args.color, "depth": args.depth}], resolve_camera(
            args, [os.path.dirname(os.path.abspath(args.color))])
    raise UserInputError("no input: give --color and --depth, --pcd, or --input-dir")


def _onnx_predictor(args: argparse.Namespace) -> Predictor:
    """The exported pipeline in onnxruntime: the first stage's graph with the test-time stages
    its metadata records, and the zoom-in graph its metadata names (beside it, or
    --zoom-in-onnx; refused when missing, unless --no-zoom-in)."""
    if not args.onnx:
        raise UserInputError("--backend onnxruntime needs --onnx (a graph from tools/export_onnx.py)")
    for flag, given in (("--config-file", args.config_file), ("--weights", args.weights), ("--refine", args.refine),
                        ("--compile", args.compile), ("--precision", args.precision)):
        if given:
            raise UserInputError(f"{flag} does not apply to --backend onnxruntime (the graph is the model)")
    if args.device != "cpu":
        raise UserInputError("--backend onnxruntime runs on the CPU: drop --device cuda")
    from msm_plugin.export import build_onnxruntime_predictor

    return build_onnxruntime_predictor(args.onnx, score_threshold=args.score_threshold, input_size=args.input_size,
                                       table_refine=not args.no_table_refine, zoom_in_onnx=args.zoom_in_onnx,
                                       zoom_in=not args.no_zoom_in)


def _predictor(args: argparse.Namespace) -> Predictor:
    if args.backend == "onnxruntime":
        return _onnx_predictor(args)
    if args.onnx or args.zoom_in_onnx:
        raise UserInputError(f"{'--onnx' if args.onnx else '--zoom-in-onnx'} needs --backend onnxruntime")
    # --config-file alone: a config whose networks name their weights (an exported pipeline);
    # build_model says so when they do not
    if args.weights and not args.config_file:
        raise UserInputError("--weights needs its --config-file")
    if args.refine and not (args.refine_config_file and args.refine_weights):
        raise UserInputError("--refine needs --refine-config-file and --refine-weights (the zoom-in network)")
    return Predictor(args.config_file, args.weights, device=args.device, score_threshold=args.score_threshold,
                     input_size=args.input_size, table_refine=False if args.no_table_refine else None,
                     zoom_in_config_file=args.refine_config_file if args.refine else None,
                     zoom_in_weights=args.refine_weights if args.refine else None,
                     zoom_in=False if args.no_zoom_in else None, compile_backbone=args.compile,
                     precision=args.precision)


def _check_options(args: argparse.Namespace) -> None:
    """The numbers of the command line, before anything is read."""
    args.input_size = check_input_size(args.input_size, "--input-size")
    args.score_threshold = check_score_threshold(args.score_threshold, "--score-threshold")


def run(args: argparse.Namespace) -> List[dict]:
    """Segment every frame the arguments name; returns the written paths per frame."""
    _check_options(args)
    jobs, camera = _jobs(args)
    for job in jobs:  # fail on a missing file before loading the model
        for key in ("color", "depth", "pcd"):
            if job.get(key) and not os.path.isfile(job[key]):
                raise FileNotFoundError(f"{key} file not found: {job[key]!r}")

    def load(job):
        return load_frame(camera=camera if "pcd" not in job else None, allow_missing_depth=args.allow_missing_depth,
                          **job)

    with claimed_output_folder(args, jobs):  # checked, locked and repaired until the last frame is written
        first = load(jobs[0])  # a bad frame, depth or camera fails before the model is built
        predictor = _predictor(args)
        from tqdm import tqdm

        written = []
        for k, job in enumerate(tqdm(jobs, desc="msm-segment", disable=len(jobs) < 2)):
            frame = first if k == 0 else load(job)
            # the check every front end runs (load_frame ran it too, raising its errors); its
            # warnings once per frame, naming it (e.g. no valid depth, allowed; 0.1 mm units?)
            for note in check_frame(frame.bgr, frame.xyz, where=frame.name,
                                    allow_missing_depth=args.allow_missing_depth):
                logger.warning("msm-segment: %s", note)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FrameWarning)  # the Predictor's copies of the lines above
                pred = predictor.predict(frame.bgr, frame.xyz, allow_missing_depth=args.allow_missing_depth)
            for note in pred.notes:  # a stage found no table plane, or dropped most objects: say so
                tqdm.write(f"msm-segment: warning: {frame.name}: {note['message']}", file=sys.stderr)  # above the bar
            written.append(write_outputs(args.output, frame, pred))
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
            with report_user_errors("msm-segment", debug=args.debug), sigterm_as_interrupt():
                written = run(args)
        except SystemExit as e:
            return int(e.code or 0)
    print(f"msm-segment: wrote {len(written)} frame(s) to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
