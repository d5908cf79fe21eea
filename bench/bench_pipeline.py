#!/usr/bin/env python
"""msm-segment's default pipeline, stage by stage, per frame size: where a frame's time goes.

    python bench/bench_pipeline.py                                   # the suite's sets below
    python bench/bench_pipeline.py --sets d435_far,azure_arm --frames 4
    python bench/bench_pipeline.py --input-dir FRAMES                # a folder of frames as well

Frames: the first ``--frames`` views of each validation-suite set named by ``--sets``
(msm_plugin.scenegen.suite, generated and cached on first use), and with ``--input-dir`` the
frames of a folder in msm-segment's layout. Each is run through the shipped pipeline
(msm_plugin.inference.Predictor: the first stage at 240 x 320, its zoom-in network per
object, the edge, table and final edge refiners at the frame's resolution), once to warm up,
then ``--repeats`` times; the median per frame is reported. The stages are timed by wrapping
their calls: "first stage" and "zoom-in" are the two networks' forward passes (their input
resizing, crops and pasting are in "rest"), "table fit" the table refiner's plane fit,
"table refine" the rest of that stage; "rest" is the frame checks, resizing, the zoom-in's
crop-and-paste and the masks' upsampling. The table prints the mean of the per-frame medians
for each (set, size), seconds, with the CPU's name and the thread count.
"""
import argparse
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from bench_deploy import cpu_name  # noqa: E402

DEFAULT_SETS = "d435_far,d435_hd_clutter,azure_arm"
STAGES = ("first stage", "zoom-in", "edges", "table fit", "table refine", "final edges", "rest")


class StageClock:
    """Seconds spent in each wrapped call since the last ``reset``."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)

    def reset(self):
        self.seconds.clear()
        self.calls.clear()

    def wrap(self, obj, attr: str, name: str):
        inner = getattr(obj, attr)

        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t
                # a network's call takes a batch (the zoom-in: every crop of the frame at once)
                self.calls[name] += len(args[0]) if args and isinstance(args[0], list) else 1

        setattr(obj, attr, timed)


def _instrument(predictor, clock: StageClock) -> None:
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    wrapper = predictor.model
    inner = wrapper.model
    if isinstance(inner, ZoomInRefiner):
        clock.wrap(inner.first_stage, "forward", "first stage")
        clock.wrap(inner.second_stage, "forward", "zoom-in")
    else:
        clock.wrap(inner, "forward", "first stage")
    for attr, name in (("edge_refiner", "edges"), ("final_edge_refiner", "final edges")):
        if getattr(wrapper, attr) is not None:  # a plain attribute, called as refiner(label, bgr, xyz)
            clock.wrap(wrapper, attr, name)
    if wrapper.table_refiner is not None:
        clock.wrap(wrapper.table_refiner, "fit_plane", "table fit")
        clock.wrap(wrapper.table_refiner, "refine", "table refine (all)")


def _suite_frames(names, count: int):
    from msm_plugin.data.datasets import load_tabletop
    from msm_plugin.data.mapper import RGBDDatasetMapper
    from msm_plugin.scenegen.suite import ensure_suite, select_sets

    mapper = RGBDDatasetMapper(is_train=False)
    for s, folder in ensure_suite(select_sets(names)):
        for d in load_tabletop(folder, split=s.spec.split, views=s.views)[:count]:
            bgr, xyz, _ = mapper.read(d)
            yield s.name, bgr, xyz


def _folder_frames(folder: str, count: int):
    import json

    from msm_plugin.data.frame import find_frames, load_frame

    with open(os.path.join(folder, "camera_params.json")) as f:
        camera = json.load(f)
    for job in find_frames(folder)[:count]:
        frame = load_frame(camera=None if "pcd" in job else camera, **job)
        yield "input-dir", frame.bgr, frame.xyz


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", default=DEFAULT_SETS, help=f"suite sets, comma-separated (default {DEFAULT_SETS}; "
                                                         "'' for none)")
    p.add_argument("--frames", type=int, default=4, help="views per set (default 4)")
    p.add_argument("--input-dir", help="a folder of frames as well (msm-segment's layout)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)

    import torch

    from msm_plugin.inference import Predictor

    torch.set_num_threads(args.threads)
    predictor = Predictor()
    clock = StageClock()
    _instrument(predictor, clock)

    frames = list(_suite_frames([n for n in args.sets.split(",") if n], args.frames)) if args.sets else []
    if args.input_dir:
        frames += list(_folder_frames(args.input_dir, args.frames))
    rows = defaultdict(lambda: defaultdict(list))  # (set, size) -> stage -> per-frame medians
    for name, bgr, xyz in frames:
        key = (name, f"{bgr.shape[1]} x {bgr.shape[0]}")
        predictor.predict(bgr, xyz)  # warm-up
        runs = []
        for _ in range(args.repeats):
            clock.reset()
            t = time.perf_counter()
            pred = predictor.predict(bgr, xyz)
            total = time.perf_counter() - t
            s = dict(clock.seconds)
            s["table refine"] = s.pop("table refine (all)", 0.0) - s.get("table fit", 0.0)
            s["rest"] = total - sum(s.get(k, 0.0) for k in STAGES if k != "rest")
            s["total"] = total
            s["objects"] = float(clock.calls.get("zoom-in", 0))  # the crops: one per first-stage object
            runs.append(s)
        for k in STAGES + ("total", "objects"):
            rows[key][k].append(statistics.median(r.get(k, 0.0) for r in runs))
        del pred

    print(f"CPU: {cpu_name()}; {args.threads} threads; torch {torch.__version__}; median of {args.repeats} runs "
          f"per frame, mean over the frames (s)")
    head = ["set", "size", "frames", "objects"] + list(STAGES) + ["total"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for (name, size), st in rows.items():
        n = len(st["total"])
        cells = [name, size, str(n), f"{statistics.mean(st['objects']):.1f}"]
        cells += [f"{statistics.mean(st[k]):.2f}" for k in STAGES] + [f"**{statistics.mean(st['total']):.2f}**"]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
