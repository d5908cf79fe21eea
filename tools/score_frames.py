#!/usr/bin/env python
"""Score segmenters side by side on a folder of labelled RGB-D frames with the UOIS metrics.

    python tools/score_frames.py --input-dir FOLDER --output out/
    python tools/score_frames.py --input-dir FOLDER --output out/ --methods baseline,model --table-filter
    python tools/score_frames.py --input-dir FOLDER --output out/ --config-file C --weights W --input-size 192 256
    python tools/score_frames.py --tabletop ROOT --output out/     # a Tabletop (TOD) layout, e.g. generated scenes
    python tools/score_frames.py --suite [--input-dir FOLDER] --output out/   # the validation suite (and a folder)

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

``--suite`` scores every set of the validation suite (msm_plugin.scenegen.suite: physics
scenes of other cameras, viewpoints, arrangements, distractors and depth artefacts,
generated on first use and cached under $MSM_DATASETS, or ``--root``; ``--sets`` picks some)
and, with ``--input-dir``, that folder of labelled frames as one more set ("frames"), each
per stage with one model. It prints and writes suite.md and suite.json (a table per set:
each method's mean over its views; and the summary: overlap F / boundary F / %75 per set
and stage, with the mean over the suite's sets), SET/scores.json and SET/scores.csv (per
view), and worst/SET.png: the overlay of each set's worst view (the lowest overlap F of
the last stage).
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
from msm_plugin.scenegen.suite import SUITE_VERSION, ensure_suite, select_sets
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


def _labelled_frames(tabletop: bool, jobs: List[dict], camera: Optional[dict]):
    """(Frame, ground truth (H, W) int64 or None) per job: a frame folder's jobs (find_frames)
    or, ``tabletop``, a Tabletop layout's records (load_tabletop: own camera, background
    labels set to 0)."""
    for job in jobs:
        if tabletop:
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
    for sub in ("worst",) if args.suite else ("labels", "overlays"):
        check_writable_dir(os.path.join(args.output, sub))
    for name in ("suite.json", "suite.md") if args.suite else ("scores.json", "scores.csv"):
        path = os.path.join(args.output, name)
        if os.path.isdir(path) and not os.path.islink(path):
            raise UserInputError(f"{path} is a folder, where the scores are written: remove it or choose another "
                                 "--output")


class Scorer:
    """The methods of a run and what they need, built once: the baseline, the Predictor (its
    model loaded once for every frame and set) and the stages it runs."""

    def __init__(self, args: argparse.Namespace):
        self.methods = _parse_methods(args.methods, args.table_filter)
        self.baseline = PlaneComponents(min_height=args.min_height, neighbour_gap=args.neighbour_gap,
                                        min_area=args.min_area, seed=args.seed)
        self.predictor = self.refiner = self.wrapper = None
        self.zoomed = self.edged = False
        if "model" in self.methods:
            self.predictor = Predictor(args.config_file, args.weights, device=args.device,
                                       score_threshold=args.score_threshold, input_size=args.input_size,
                                       table_refine=False if args.no_table_refine else None,
                                       zoom_in_config_file=args.zoom_in_config_file,
                                       zoom_in_weights=args.zoom_in_weights,
                                       zoom_in=False if args.no_zoom_in else None, precision=args.precision)
            self.refiner = self.predictor.table_refiner
            self.wrapper = self.predictor.model
            self.zoomed, self.edged = _test_time_stages(self.wrapper)
            # each stage msm-segment runs, beside the model's own masks, in the order they run
            stages = [m for m, on in ((ZOOMED, self.zoomed), (EDGED, self.edged), (REFINED, self.refiner is not None))
                      if on]
            i = self.methods.index("model") + 1
            self.methods[i:i] = stages
        self.filter_kw = dict(min_above=args.filter_min_above, min_fraction_on_table=args.filter_min_fraction,
                              min_valid_fraction=args.filter_min_valid)

    def settings(self, args: argparse.Namespace) -> dict:
        size = self.predictor.input_size if self.predictor is not None else None
        b = self.baseline
        return {"baseline": {"min_height": b.min_height, "neighbour_gap": b.neighbour_gap, "min_area": b.min_area,
                             "seed": b.seed},
                "model": None if self.predictor is None else {"config_file": args.config_file or "model_zoo default",
                                                              "weights": args.weights or "model_zoo default",
                                                              "input_size": list(size) if size else None},
                "table_filter": self.filter_kw if args.table_filter else None,
                "table_refine": None if self.refiner is None else vars(self.refiner).copy()}

    def __call__(self, frame: Frame, gt: Optional[np.ndarray]) -> tuple:
        """(the frame's entry {name, labelled, scores, time_s}, {method: (H, W) label map})."""
        methods = self.methods
        labels, times = {}, {}
        plane, plane_time = None, 0.0
        if self.predictor is not None:
            t0 = time.perf_counter()
            pred = self.predictor(frame)
            labels["model"] = pred.model_label_map
            times["model"] = time.perf_counter() - t0  # with the refinement, when it ran
            if self.zoomed:
                labels[ZOOMED] = pred.stage_label_maps.get("model", pred.label_map)
            if self.edged:
                labels[EDGED] = (_without_table(pred, self.wrapper, frame) if self.refiner is not None
                                 else pred.label_map)
            if self.refiner is not None:
                labels[REFINED] = pred.label_map
            for m in (ZOOMED, EDGED, REFINED):
                if m in labels:
                    times[m] = times["model"]
            plane = pred.table_plane  # the pipeline's plane (chosen with the model's masks), for the filter
        if "baseline" in methods:
            # the baseline fits its own plane: depth alone, no model's masks
            t0 = time.perf_counter()
            labels["baseline"] = self.baseline(frame.xyz)
            times["baseline"] = time.perf_counter() - t0
        if plane is None and FILTERED in methods:
            t0 = time.perf_counter()
            plane = self.baseline.fit_plane(frame.xyz)
            plane_time = time.perf_counter() - t0
        if FILTERED in methods:
            t0 = time.perf_counter()
            # scored by its masks alone: the filtered map does not depend on the scores
            labels[FILTERED], _ = filter_label_map_off_table(pred.model_label_map, {}, frame.xyz, plane,
                                                             **self.filter_kw)
            times[FILTERED] = times["model"] + plane_time + time.perf_counter() - t0
        labels = {m: labels[m] for m in methods if m in labels}  # drawn and written in the methods' order
        scores = {m: uois_metrics(lab, gt) for m, lab in labels.items()} if gt is not None else {}
        for m, lab in labels.items():
            if lab.max(initial=0) > 65535:
                raise ValueError(f"{frame.name}: {m} has more than 65535 objects (no uint16 label PNG)")
        return {"name": frame.name, "labelled": gt is not None, "scores": scores, "time_s": times}, labels

    def mean(self, frames: List[dict]) -> dict:
        scored = [f for f in frames if f["labelled"]]
        return {m: _mean([f["scores"][m] for f in scored]) for m in self.methods} if scored else {}


def _folder_jobs(input_dir: str, camera_file: Optional[str]) -> tuple:
    """(jobs, camera) of a folder of frames: find_frames, and its camera unless every frame is a .pcd."""
    jobs = find_frames(input_dir)
    camera = read_camera(camera_file or os.path.join(input_dir, "camera_params.json")) \
        if any("pcd" not in j for j in jobs) else None
    return jobs, camera


def run(args: argparse.Namespace) -> dict:
    """Segment and score every frame; write the outputs; returns the scores.json content."""
    _check_options(args)
    if args.suite:
        return run_suite(args)
    if args.tabletop:
        jobs, camera = load_tabletop(args.tabletop, split=args.split), None
        if not jobs:
            raise FileNotFoundError(f"no Tabletop scenes in {args.tabletop!r} (split {args.split!r})")
    else:
        jobs, camera = _folder_jobs(args.input_dir, args.camera)
    scorer = Scorer(args)
    frames, unlabelled = [], []
    for frame, gt in _labelled_frames(bool(args.tabletop), jobs, camera):
        if gt is None:
            unlabelled.append(frame.name)
        entry, labels = scorer(frame, gt)
        frames.append(entry)
        for m, lab in labels.items():
            _write_png(os.path.join(args.output, "labels", f"{frame.name}-{m}.png"), lab.astype(np.uint16))
        _write_png(os.path.join(args.output, "overlays", f"{frame.name}.png"),
                   draw_frame(frame.bgr, gt, labels, entry["scores"], args.overlay_width))
    mean = scorer.mean(frames)
    report = {
        "input_dir": args.input_dir or args.tabletop, "methods": scorer.methods,
        "metric_values": "fractions in [0, 1]", "settings": scorer.settings(args),
        "frames": frames, "mean": mean, "unlabelled": unlabelled,
    }
    _write_scores(args.output, report)
    return report


def _write_scores(folder: str, report: dict) -> None:
    _write_bytes(os.path.join(folder, "scores.json"), json.dumps(report, indent=1).encode())
    _write_bytes(os.path.join(folder, "scores.csv"), _csv_text(report["frames"], report["mean"],
                                                               report["methods"]).encode())


# ------------------------------------------------------------------ the validation suite
FRAMES_SET = "frames"  # the --input-dir folder's name among the suite's sets
SUMMARY_KEYS = ("overlap_f", "boundary_f", "percent_75")


def _cell(s: Optional[dict]) -> str:
    """overlap F / boundary F / %75, x100."""
    return "-" if s is None else " / ".join(f"{100 * s[k]:.1f}" for k in SUMMARY_KEYS)


def _set_table(entry: dict, methods: Sequence[str]) -> str:
    """A markdown table of one set: each method's mean over its views."""
    n = entry["n_views"]
    about = f"camera {entry['camera']}, {n} view{'' if n == 1 else 's'}"
    if entry.get("size"):
        about += f" of {entry['size'][1]} x {entry['size'][0]}"
    worst = entry.get("worst")
    about += (f"; worst view {worst['frame']} ({worst['method']} overlap F {100 * worst['overlap_f']:.1f})"
              if worst else "; none labelled")
    lines = [f"### {entry['name']}", "", entry["description"], "", about, "",
             "| method | " + " | ".join(COLUMNS.values()) + " | #pred | #gt |", "|---" * (len(COLUMNS) + 3) + "|"]
    for m in methods:
        s = entry["mean"].get(m)
        if s is not None:
            lines.append(f"| {m} | " + " | ".join(f"{100 * s[k]:.1f}" for k in COLUMNS) +
                         f" | {s['n_pred']} | {s['n_gt']} |")
    return "\n".join(lines)


def summary_table(sets: List[dict], methods: Sequence[str], mean_over_sets: Dict[str, dict]) -> str:
    """The markdown summary: one row per set, overlap F / boundary F / %75 (x100) per method."""
    head = "| set | camera | size | views | " + " | ".join(methods) + " |"
    lines = [head, "|---" * (4 + len(methods)) + "|"]
    for e in sets:
        size = f"{e['size'][1]} x {e['size'][0]}" if e.get("size") else "-"
        lines.append(f"| {e['name']} | {e['camera']} | {size} | {e['n_views']} | " +
                     " | ".join(_cell(e["mean"].get(m)) for m in methods) + " |")
    if mean_over_sets:
        n = sum(1 for e in sets if e["name"] != FRAMES_SET)
        lines.append(f"| **mean over the {n} suite sets** | | | | " +
                     " | ".join(f"**{_cell(mean_over_sets.get(m))}**" for m in methods) + " |")
    return "\n".join(lines)


def _score_set(scorer: Scorer, name: str, frames_iter) -> tuple:
    """(the set's per-view report, its worst view (overlap F, frame, gt, labels, scores) or None)."""
    frames, worst = [], None
    last = scorer.methods[-1]
    for frame, gt in frames_iter:
        entry, labels = scorer(frame, gt)
        frames.append(entry)
        if gt is not None and (worst is None or entry["scores"][last]["overlap_f"] < worst[0]):
            worst = (entry["scores"][last]["overlap_f"], frame, gt, labels, entry["scores"])
    report = {"set": name, "methods": scorer.methods, "metric_values": "fractions in [0, 1]", "frames": frames,
              "mean": scorer.mean(frames), "unlabelled": [f["name"] for f in frames if not f["labelled"]]}
    return report, worst


def run_suite(args: argparse.Namespace) -> dict:
    """Score every set of the validation suite (and the --input-dir folder); write the
    outputs; returns the suite.json content."""
    sets = select_sets([n.strip() for n in args.sets.split(",") if n.strip()] if args.sets else None)
    folder_jobs = _folder_jobs(args.input_dir, args.camera) if args.input_dir else None  # its errors first
    cached = ensure_suite(sets, root=args.root, progress=True, num_workers=args.workers)
    scorer = Scorer(args)
    methods, last = scorer.methods, scorer.methods[-1]
    todo = [(s.name, s.description, s.spec.camera, list(s.size),
             lambda s=s, f=f: _labelled_frames(True, load_tabletop(f, split=s.spec.split, views=s.views), None),
             {"folder": f, "views": list(s.views), "spec": s.spec.params()}) for s, f in cached]
    if folder_jobs is not None:
        jobs, camera = folder_jobs
        todo.append((FRAMES_SET, f"the labelled frames of {os.path.basename(os.path.normpath(args.input_dir))}",
                     "as recorded", None, lambda jobs=jobs, camera=camera: _labelled_frames(False, jobs, camera),
                     {"folder": args.input_dir}))
    entries = []
    for name, description, camera_name, size, frames_iter, extra in todo:
        t0 = time.perf_counter()
        report, worst = _score_set(scorer, name, frames_iter())
        _write_scores(os.path.join(args.output, name), report)
        entry = {"name": name, "description": description, "camera": camera_name,
                 "size": size or (list(worst[2].shape) if worst else None), "n_views": len(report["frames"]),
                 "n_labelled": len(report["frames"]) - len(report["unlabelled"]), "mean": report["mean"],
                 "time_s": round(time.perf_counter() - t0, 1), **extra}
        if worst is not None:
            entry["worst"] = {"frame": worst[1].name, "method": last, "overlap_f": worst[0]}
            _write_png(os.path.join(args.output, "worst", f"{name}.png"),
                       draw_frame(worst[1].bgr, worst[2], worst[3], worst[4], args.overlay_width))
        entries.append(entry)
        print(_set_table(entry, methods) + f"\n\n({entry['time_s']:.0f} s)\n", flush=True)
    suite_entries = [e for e in entries if e["name"] != FRAMES_SET and e["mean"]]
    mean_over_sets = {m: {k: float(np.mean([e["mean"][m][k] for e in suite_entries])) for k in SUMMARY_KEYS}
                      for m in methods} if suite_entries else {}
    report = {"suite_version": SUITE_VERSION, "methods": methods, "metric_values": "fractions in [0, 1]",
              "settings": scorer.settings(args), "sets": entries, "mean_over_sets": mean_over_sets}
    _write_bytes(os.path.join(args.output, "suite.json"), json.dumps(report, indent=1).encode())
    text = (f"# Validation suite (version {SUITE_VERSION})\n\nOverlap F / boundary F / %75, x100, mean over each "
            f"set's views.\n\n{summary_table(entries, methods, mean_over_sets)}\n\n" +
            "\n\n".join(_set_table(e, methods) for e in entries) + "\n")
    _write_bytes(os.path.join(args.output, "suite.md"), text.encode())
    return report


def argument_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--input-dir", help="folder of frames (see above)")
    src.add_argument("--tabletop", metavar="ROOT", help="a dataset in the Tabletop (TOD) layout (see above)")
    s = p.add_argument_group("validation suite")
    s.add_argument("--suite", action="store_true",
                   help="score every set of the validation suite (and --input-dir, if given) per stage (see above)")
    s.add_argument("--sets", help="with --suite: comma-separated names of the sets to score (default: all)")
    s.add_argument("--root", help="with --suite: datasets root of its cache (default $MSM_DATASETS or ./datasets)")
    s.add_argument("--workers", type=int, default=1,
                   help="with --suite: processes generating a set not cached yet (the sets do not depend on it)")
    p.add_argument("--split", default="train", help="with --tabletop: train (training_set) or test (test_set)")
    p.add_argument("--output", required=True, help="output folder")
    p.add_argument("--methods", default="baseline,model", help="comma-separated: baseline, model")
    p.add_argument("--camera", help="camera JSON (default: INPUT_DIR/camera_params.json)")
    g = p.add_argument_group("model")
    g.add_argument("--config-file", help="model config (.py or .yaml); default: the shipped model")
    g.add_argument("--weights", help="checkpoint (.pth) of --config-file's model; not needed for a config whose "
                   "networks name their own weights (an exported pipeline YAML)")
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


def _check_sources(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """One of --input-dir, --tabletop, --suite (--suite takes --input-dir too); the suite's
    options only with --suite."""
    if args.suite and args.tabletop:
        parser.error("--suite scores the suite's sets and, with --input-dir, a folder of frames; not --tabletop")
    if not (args.suite or args.input_dir or args.tabletop):
        parser.error("one of the arguments --input-dir --tabletop --suite is required")
    if not args.suite:
        for flag, value in (("--sets", args.sets), ("--root", args.root)):
            if value is not None:
                parser.error(f"{flag} is an option of --suite")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argument_parser()
    args = parser.parse_args(argv)
    _check_sources(parser, args)
    try:
        with report_user_errors("score_frames", debug=args.debug), sigterm_as_interrupt():
            report = run(args)
    except SystemExit as e:
        return int(e.code or 0)
    if args.suite:
        print(summary_table(report["sets"], report["methods"], report["mean_over_sets"]))
        print(f"score_frames: wrote the suite's tables to {os.path.join(args.output, 'suite.md')} and suite.json")
        return 0
    print(format_table(report["frames"], report["mean"], report["methods"]))
    if report["unlabelled"]:
        print(f"not scored (no label): {', '.join(report['unlabelled'])}")
    if not report["mean"]:
        print("no labelled frame: nothing scored")
    print(f"score_frames: wrote {len(report['frames'])} frame(s) to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
