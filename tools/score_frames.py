#!/usr/bin/env python
"""Score segmenters side by side on a folder of labelled RGB-D frames with the UOIS metrics.

    python tools/score_frames.py --input-dir FOLDER --output out/
    python tools/score_frames.py --input-dir FOLDER --output out/ --methods baseline,model --table-filter
    python tools/score_frames.py --input-dir FOLDER --output out/ --config-file C --weights W --input-size 192 256
    python tools/score_frames.py --tabletop ROOT --output out/     # a Tabletop (TOD) layout, e.g. generated scenes

A folder holds STEM-color.png + STEM-depth.png (uint16 mm) pairs (or rgb/ + depth/, or *.pcd),
camera_params.json (fx, fy, x_offset, y_offset) and, for the scored frames, STEM-label.png
(uint16 ids, 0 background including the table; label/STEM.png for rgb/ + depth/). Frames
without a label are segmented and drawn, but not scored. ``--tabletop ROOT`` scores the object
views of a dataset in the Tabletop Object Dataset layout instead (each scene with its own
camera, as ``tools/make_synthetic_tabletop.py --format tod`` writes it; table and background
labels are background).

Methods: ``baseline`` (RANSAC table plane + 3-D connected components, depth only) and
``model`` (an MSMFormer; default: the shipped model of msm_plugin/model_zoo). Beside the
model's own masks (``model``) come its test-time stages, each scored: ``model+zoom-in`` (each
object segmented again on a zoomed crop: the shipped model's zoom-in network, or
``--zoom-in-config-file`` / ``--zoom-in-weights``), ``model+edges`` (outlines snapped to
colour and depth edges, no table refiner: what ``msm-segment --no-table-refine`` writes) and
``model+refine`` (with the table refiner: what msm-segment writes). With ``--table-filter``
the model is also scored with its masks off the table dropped (``model+table``). Writes
scores.json (per frame and mean; metric values are fractions), scores.csv, overlays/STEM.png
(image | ground truth | each method) and labels/STEM-METHOD.png.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import time
from typing import Dict, List, Optional, Sequence

import cv2
import numpy as np

from msm_plugin.baselines import PlaneComponents
from msm_plugin.data import read_camera_json
from msm_plugin.data.datasets.tabletop import load_tabletop
from msm_plugin.data.frame import Frame, find_frames, label_path, load_frame
from msm_plugin.data.io import read_label
from msm_plugin.evaluation import METRIC_KEYS, summarise_uois, uois_metrics
from msm_plugin.geometry import filter_label_map_off_table
from msm_plugin.inference import Predictor, check_input_size, check_score_threshold
from msm_plugin.modeling.test_time import TestTimeWrapper
from msm_plugin.modeling.zoom_in import ZoomInRefiner
from msm_plugin.structures import contiguous_labels
from msm_plugin.utils.errors import UserInputError, report_user_errors, sigterm_as_interrupt
from msm_plugin.utils.file_io import atomic_write, check_writable_dir
from msm_plugin.utils.precision import PRECISIONS
from msm_plugin.utils.visualize import overlay, side_by_side

METHODS = ("baseline", "model")
FILTERED = "model+table"
REFINED = "model+refine"  # the model refined with the table plane (msm-segment's output when the config has a refiner)
ZOOMED = "model+zoom-in"  # the first stage's objects segmented again on zoomed crops (ZoomInRefiner)
EDGED = "model+edges"  # the model's masks snapped to the edges, no table refiner (msm-segment --no-table-refine)
COLUMNS = {"overlap_p": "Ov P", "overlap_r": "Ov R", "overlap_f": "Ov F", "boundary_p": "Bd P",
           "boundary_r": "Bd R", "boundary_f": "Bd F", "percent_75": "%75", "miou": "mIoU"}


# ------------------------------------------------------------------ files
def _write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` atomically (msm_plugin.utils.file_io), making the folder first."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_write(path, lambda fh: fh.write(data))


def _write_png(path: str, image: np.ndarray) -> None:
    # an explicit zlib level: OpenCV's default PNG encoding makes files about twice as large
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise ValueError(f"cannot encode {path!r} as PNG")
    _write_bytes(path, buf.tobytes())


def read_camera(path: str) -> dict:
    """{"fx", "fy", "cx", "cy"} from a camera JSON (fx, fy, x_offset or cx, y_offset or cy),
    checked as msm-segment checks it (msm_plugin.data.read_camera_json)."""
    camera = read_camera_json(path)
    return {k: camera[k] for k in ("fx", "fy", "cx", "cy")}


# ------------------------------------------------------------------ drawing
def _panel(bgr: np.ndarray, title: str, width: Optional[int]) -> np.ndarray:
    if width and width != bgr.shape[1]:
        bgr = cv2.resize(bgr, (width, round(bgr.shape[0] * width / bgr.shape[1])), interpolation=cv2.INTER_AREA)
    out = bgr.copy()
    scale = max(0.35, out.shape[1] / 900)
    (tw, th), base = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (tw + 6, th + base + 6), (0, 0, 0), -1)
    cv2.putText(out, title, (3, th + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def draw_frame(bgr: np.ndarray, gt: Optional[np.ndarray], labels: Dict[str, np.ndarray],
               scores: Dict[str, dict], width: Optional[int] = None) -> np.ndarray:
    """(h, W_total, 3) BGR: image | ground truth | each method, titled (with overlap F)."""
    panels = [_panel(bgr, "image", width)]
    if gt is not None:
        panels.append(_panel(overlay(gt, bgr), "ground truth", width))
    for name, lab in labels.items():
        title = name if name not in scores else f"{name} F={100 * scores[name]['overlap_f']:.1f}"
        panels.append(_panel(overlay(lab, bgr), title, width))
    return side_by_side(*panels)


# ------------------------------------------------------------------ scoring
def _mean(rows: List[dict]) -> dict:
    """The evaluator's summary of the frames' scores, in fractions, with its count as n_frames."""
    out = summarise_uois(rows, scale=1.0)
    out["n_frames"] = out.pop("n_images")
    return out


def format_table(frames: List[dict], mean: Dict[str, dict], methods: Sequence[str]) -> str:
    """A plain-text table: one row per (frame, method) and per method's mean, values x100."""
    header = ["frame", "method", *COLUMNS.values(), "#pred", "#gt", "s"]
    rows = []
    for fr in frames:
        for m in methods:
            if m in fr["scores"]:
                s = fr["scores"][m]
                rows.append([fr["name"], m, *(f"{100 * s[k]:.1f}" for k in COLUMNS), str(s["n_pred"]),
                             str(s["n_gt"]), f"{fr['time_s'][m]:.2f}"])
    for m in methods:
        if m in mean:
            s = mean[m]
            rows.append([f"mean ({s['n_frames']})", m, *(f"{100 * s[k]:.1f}" for k in COLUMNS),
                         str(s["n_pred"]), str(s["n_gt"]), ""])
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row):  # names left-aligned, numbers right-aligned
        return "  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)])


def _csv_text(frames: List[dict], mean: Dict[str, dict], methods: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "method", *METRIC_KEYS, "n_gt", "n_pred", "n_matched", "time_s"])
    for fr in frames:
        for m in methods:
            if m in fr["scores"]:
                s = fr["scores"][m]
                w.writerow([fr["name"], m, *(f"{s[k]:.6f}" for k in METRIC_KEYS), s["n_gt"], s["n_pred"],
                            s["n_matched"], f"{fr['time_s'][m]:.4f}"])
    for m in methods:
        if m in mean:
            s = mean[m]
            w.writerow(["mean", m, *(f"{s[k]:.6f}" for k in METRIC_KEYS), s["n_gt"], s["n_pred"], s["n_matched"], ""])
    return buf.getvalue()


def _parse_methods(text: str, table_filter: bool) -> List[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise UserInputError(f"--methods: unknown {bad or text!r}; choose from {', '.join(METHODS)}")
    if table_filter:
        if "model" not in methods:
            raise UserInputError("--table-filter filters the model's masks: add 'model' to --methods")
        methods.insert(methods.index("model") + 1, FILTERED)
    return list(dict.fromkeys(methods))


def _test_time_stages(wrapper) -> tuple:
    """(zoom-in, edge refiners): which of these stages the predictor's model runs."""
    if not isinstance(wrapper, TestTimeWrapper):
        return False, False
    return (isinstance(wrapper.model, ZoomInRefiner),
            wrapper.edge_refiner is not None or wrapper.final_edge_refiner is not None)


def _without_table(pred, wrapper, frame: Frame) -> np.ndarray:
    """What msm-segment --no-table-refine writes for ``frame``, from its prediction by the whole
    pipeline: the edge-snapped model masks, then the final edge pass on them (no table refiner
    between)."""
    label = pred.stage_label_maps.get("edges", pred.stage_label_maps["model"])
    if wrapper.final_edge_refiner is None:
        return label
    return wrapper.final_edge_refiner(label, frame.bgr, frame.xyz)


def _labelled_frames(args: argparse.Namespace, jobs: List[dict], camera: Optional[dict]):
    """(Frame, ground truth (H, W) int64 or None) per job: a frame folder's jobs (find_frames)
    or a Tabletop layout's records (load_tabletop: own camera, background labels set to 0)."""
    for job in jobs:
        if args.tabletop:
            frame = load_frame(color=job["file_name"], depth=job["depth_file_name"], camera=job["camera"])
            scene = os.path.basename(os.path.dirname(job["file_name"]))
            frame = Frame(f"{scene}-{frame.name}", frame.bgr, frame.xyz)
            gt = contiguous_labels(read_label(job["label_file_name"]), job.get("background_labels", ()))
            lpath = job["label_file_name"]
        else:
            frame = load_frame(camera=None if "pcd" in job else camera, **job)
            lpath = label_path(job)
            gt = read_label(lpath) if os.path.isfile(lpath) else None
        if gt is not None and gt.shape != frame.bgr.shape[:2]:
            raise UserInputError(f"label {lpath!r} is {gt.shape[1]}x{gt.shape[0]}, the frame "
                             f"{frame.bgr.shape[1]}x{frame.bgr.shape[0]}")
        yield frame, gt


OVERLAY_WIDTH_RANGE = (16, 8192)  # pixels of one panel of an overlay


def _check_options(args: argparse.Namespace) -> None:
    """The numbers and the output folder of the command line, before any frame is read or
    scored: a bad one fails at once, not after all the scoring."""
    lo, hi = OVERLAY_WIDTH_RANGE
    if args.overlay_width is not None and not lo <= args.overlay_width <= hi:
        raise UserInputError(f"--overlay-width {args.overlay_width}: give the width of one overlay panel in pixels, "
                             f"between {lo} and {hi} (default: the frame's)")
    args.input_size = check_input_size(args.input_size, "--input-size")
    args.score_threshold = check_score_threshold(args.score_threshold, "--score-threshold")
    check_writable_dir(args.output)
    for sub in ("labels", "overlays"):
        check_writable_dir(os.path.join(args.output, sub))
    for name in ("scores.json", "scores.csv"):
        path = os.path.join(args.output, name)
        if os.path.isdir(path) and not os.path.islink(path):
            raise UserInputError(f"{path} is a folder, where the scores are written: remove it or choose another "
                                 "--output")


def run(args: argparse.Namespace) -> dict:
    """Segment and score every frame; write the outputs; returns the scores.json content."""
    _check_options(args)
    methods = _parse_methods(args.methods, args.table_filter)
    if args.tabletop:
        jobs, camera = load_tabletop(args.tabletop, split=args.split), None
        if not jobs:
            raise FileNotFoundError(f"no Tabletop scenes in {args.tabletop!r} (split {args.split!r})")
    else:
        jobs = find_frames(args.input_dir)
        camera = read_camera(args.camera or os.path.join(args.input_dir, "camera_params.json")) \
            if any("pcd" not in j for j in jobs) else None
    baseline = PlaneComponents(min_height=args.min_height, neighbour_gap=args.neighbour_gap,
                               min_area=args.min_area, seed=args.seed)
    predictor = refiner = None
    if "model" in methods:
        if args.config_file and not args.weights:
            raise UserInputError("--config-file needs --weights")
        predictor = Predictor(args.config_file, args.weights, device=args.device,
                              score_threshold=args.score_threshold, input_size=args.input_size,
                              table_refine=False if args.no_table_refine else None,
                              zoom_in_config_file=args.zoom_in_config_file, zoom_in_weights=args.zoom_in_weights,
                              zoom_in=False if args.no_zoom_in else None, precision=args.precision)
        refiner = predictor.table_refiner
        wrapper = predictor.model
        zoomed, edged = _test_time_stages(wrapper)
        # each stage msm-segment runs, beside the model's own masks, in the order they run
        stages = [m for m, on in ((ZOOMED, zoomed), (EDGED, edged), (REFINED, refiner is not None)) if on]
        methods[methods.index("model") + 1:methods.index("model") + 1] = stages
    size = predictor.input_size if predictor is not None else None
    filter_kw = dict(min_above=args.filter_min_above, min_fraction_on_table=args.filter_min_fraction,
                     min_valid_fraction=args.filter_min_valid)
    frames, unlabelled = [], []
    for frame, gt in _labelled_frames(args, jobs, camera):
        if gt is None:
            unlabelled.append(frame.name)
        labels, times = {}, {}
        plane, plane_time = None, 0.0
        if predictor is not None:
            t0 = time.perf_counter()
            pred = predictor(frame)
            labels["model"] = pred.model_label_map
            times["model"] = time.perf_counter() - t0  # with the refinement, when it ran
            if zoomed:
                labels[ZOOMED] = pred.stage_label_maps.get("model", pred.label_map)
            if edged:
                labels[EDGED] = _without_table(pred, wrapper, frame) if refiner is not None else pred.label_map
            if refiner is not None:
                labels[REFINED] = pred.label_map
            for m in (ZOOMED, EDGED, REFINED):
                if m in labels:
                    times[m] = times["model"]
            plane = pred.table_plane  # the pipeline's plane (chosen with the model's masks), for the filter
        if "baseline" in methods:
            # the baseline fits its own plane: depth alone, no model's masks
            t0 = time.perf_counter()
            labels["baseline"] = baseline(frame.xyz)
            times["baseline"] = time.perf_counter() - t0
        if plane is None and FILTERED in methods:
            t0 = time.perf_counter()
            plane = baseline.fit_plane(frame.xyz)
            plane_time = time.perf_counter() - t0
        if FILTERED in methods:
            t0 = time.perf_counter()
            # scored by its masks alone: the filtered map does not depend on the scores
            labels[FILTERED], _ = filter_label_map_off_table(pred.model_label_map, {}, frame.xyz, plane, **filter_kw)
            times[FILTERED] = times["model"] + plane_time + time.perf_counter() - t0
        labels = {m: labels[m] for m in methods if m in labels}  # drawn and written in the methods' order
        scores = {m: uois_metrics(lab, gt) for m, lab in labels.items()} if gt is not None else {}
        frames.append({"name": frame.name, "labelled": gt is not None, "scores": scores, "time_s": times})
        for m, lab in labels.items():
            if lab.max(initial=0) > 65535:
                raise ValueError(f"{frame.name}: {m} has more than 65535 objects (no uint16 label PNG)")
            _write_png(os.path.join(args.output, "labels", f"{frame.name}-{m}.png"), lab.astype(np.uint16))
        _write_png(os.path.join(args.output, "overlays", f"{frame.name}.png"),
                   draw_frame(frame.bgr, gt, labels, scores, args.overlay_width))
    scored = [f for f in frames if f["labelled"]]
    mean = {m: _mean([f["scores"][m] for f in scored]) for m in methods} if scored else {}
    report = {
        "input_dir": args.input_dir or args.tabletop, "methods": methods, "metric_values": "fractions in [0, 1]",
        "settings": {"baseline": {"min_height": baseline.min_height, "neighbour_gap": baseline.neighbour_gap,
                                  "min_area": baseline.min_area, "seed": baseline.seed},
                     "model": None if predictor is None else {"config_file": args.config_file or "model_zoo default",
                                                          "weights": args.weights or "model_zoo default",
                                                          "input_size": list(size) if size else None},
                     "table_filter": filter_kw if args.table_filter else None,
                     "table_refine": None if refiner is None else vars(refiner).copy()},
        "frames": frames, "mean": mean, "unlabelled": unlabelled,
    }
    _write_bytes(os.path.join(args.output, "scores.json"), json.dumps(report, indent=1).encode())
    _write_bytes(os.path.join(args.output, "scores.csv"), _csv_text(frames, mean, methods).encode())
    return report


def argument_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--input-dir", help="folder of frames (see above)")
    src.add_argument("--tabletop", metavar="ROOT", help="a dataset in the Tabletop (TOD) layout (see above)")
    p.add_argument("--split", default="train", help="with --tabletop: train (training_set) or test (test_set)")
    p.add_argument("--output", required=True, help="output folder")
    p.add_argument("--methods", default="baseline,model", help="comma-separated: baseline, model")
    p.add_argument("--camera", help="camera JSON (default: INPUT_DIR/camera_params.json)")
    g = p.add_argument_group("model")
    g.add_argument("--config-file", help="model config (.py or .yaml); default: the shipped model")
    g.add_argument("--weights", help="checkpoint (.pth)")
    g.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"),
                   help="resize frames to this size for the model (default: the config's input size)")
    g.add_argument("--score-threshold", type=float, help="keep instances scoring above it (config default)")
    g.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    g.add_argument("--precision", choices=PRECISIONS,
                   help="the networks' arithmetic (as msm-segment --precision; default: the config's, fp32)")
    g.add_argument("--zoom-in-config-file", help="a zoom-in network's config (default: the shipped model's own)")
    g.add_argument("--zoom-in-weights", help="the zoom-in network's checkpoint (.pth)")
    g.add_argument("--no-zoom-in", action="store_true", help="leave out the shipped model's zoom-in network")
    g.add_argument("--no-table-refine", action="store_true",
                   help="do not score the model's masks refined with the table plane (model+refine, what "
                        "msm-segment writes when the config has a table refiner)")
    f = p.add_argument_group("table filter (model+table)")
    f.add_argument("--table-filter", action="store_true", help="also score the model with masks off the table dropped")
    f.add_argument("--filter-min-above", type=float, default=0.01, help="metres above the table plane")
    f.add_argument("--filter-min-fraction", type=float, default=0.5, help="on-table share of a mask's valid pixels")
    f.add_argument("--filter-min-valid", type=float, default=0.5, help="share of a mask's pixels with depth")
    b = p.add_argument_group("baseline")
    b.add_argument("--min-height", type=float, default=0.01, help="metres above the table plane")
    b.add_argument("--neighbour-gap", type=float, default=0.015, help="metres between neighbouring points")
    b.add_argument("--min-area", type=int, default=300, help="smallest object, pixels at 640 x 480")
    b.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    p.add_argument("--overlay-width", type=int, help="width of each overlay panel, 16-8192 pixels (default: the frame's)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = argument_parser().parse_args(argv)
    try:
        with report_user_errors("score_frames", debug=args.debug), sigterm_as_interrupt():
            report = run(args)
    except SystemExit as e:
        return int(e.code or 0)
    print(format_table(report["frames"], report["mean"], report["methods"]))
    if report["unlabelled"]:
        print(f"not scored (no label): {', '.join(report['unlabelled'])}")
    if not report["mean"]:
        print("no labelled frame: nothing scored")
    print(f"score_frames: wrote {len(report['frames'])} frame(s) to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
