#!/usr/bin/env python
"""Deployment latency: MSMFormer in torch (eager) against its ONNX export in onnxruntime.

    python bench/bench_deploy.py                   # 480x640, 2 threads, 1 warm-up + 2 repeats
    python bench/bench_deploy.py --quick           # 240x320, 1 + 1
    python bench/bench_deploy.py --models shipped --size 240x320 --json out.json

Models (batch 1, RGB-D):
  shipped    the shipped real-frames model (msm_plugin/model_zoo), its trained weights; torch
             runs its configured attention ("sdpa")
  published  the published-size first stage, configs/tabletop/msmformer_rgbd.py, seeded
             random weights; torch runs the default attention ("sparse")

Both run on the same synthetic tabletop scene (msm_plugin.scenegen) at --size. The
ONNX graph (msm_plugin.export: dense "reference" attention, free height and width, traced
at a small size) is exported in its own subprocess first; then each (model, backend) runs in
a fresh subprocess, so peak memory does not mix. A call is the model's: preprocessing, the
network (torch, or onnxruntime through OnnxRuntimeModel), and the shared post-processing.
"network s" is the preprocessing and the network, "post s" the post-processing; "cpu s" the
process CPU seconds per call (a check against other jobs on the machine). The onnxruntime
row's differences are against torch's outputs: max |d| of pred_logits / pred_masks, and
whether the label maps are equal.
"""
import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional

ROOT = Path(__file__).resolve().parents[1]
PUBLISHED_CONFIG = ROOT / "configs" / "tabletop" / "msmformer_rgbd.py"
MODELS = ("shipped", "published")
BACKENDS = ("torch", "onnxruntime")
TRACE_SIZE = {"shipped": (240, 320), "published": (64, 64)}  # tracing runs a dense forward pass


def cpu_name() -> str:
    """The CPU's model name (lscpu), as the benchmark tables name it."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown CPU"


# ---------------------------------------------------------------------------- children
def _scene_input(size, seed: int = 1) -> List[dict]:
    """One synthetic tabletop scene at ``size`` as a model input (image BGR, xyz metres)."""
    import numpy as np
    import torch

    from msm_plugin.scenegen import depth_to_pcd_xyz, tabletop_camera
    from msm_plugin.scenegen.raycast import render_view, sample_pose, sample_scene

    h, w = size
    intr = tabletop_camera(height=h, width=w)
    rng = np.random.default_rng(seed)
    scene = sample_scene(rng, max_objects=8)
    view = render_view(scene, intr, sample_pose(rng, scene.focus, azimuth=scene.azimuth), rng=rng)
    image = torch.from_numpy(np.ascontiguousarray(view.rgb[..., ::-1])).permute(2, 0, 1).contiguous()
    xyz = torch.from_numpy(depth_to_pcd_xyz(view.depth_mm, intr)).permute(2, 0, 1).contiguous()
    return [{"image": image, "xyz": xyz}]


def _torch_model(name: str):
    import torch

    from msm_plugin.config import LazyConfig, instantiate

    if name == "shipped":
        from msm_plugin.inference.predictor import build_model
        from msm_plugin.model_zoo import DEFAULT_CONFIG

        return build_model(DEFAULT_CONFIG).model.first_stage  # the network the graph exports
    torch.manual_seed(0)
    return instantiate(LazyConfig.load(str(PUBLISHED_CONFIG)).model).eval()


def export_child(spec: dict) -> dict:
    """Export the model's graph to spec["onnx"]."""
    import torch

    from msm_plugin.export import build_first_stage, export_onnx, load_first_stage

    torch.set_num_threads(spec["threads"])
    t0 = time.perf_counter()
    if spec["model"] == "shipped":
        from msm_plugin.model_zoo import DEFAULT_CONFIG

        first_stage, test_time = load_first_stage(DEFAULT_CONFIG)  # the pipeline's first stage, its own weights
    else:
        from msm_plugin.config import LazyConfig

        model = _torch_model("published")  # the seeded weights the torch run builds
        first_stage = build_first_stage(LazyConfig.load(str(PUBLISHED_CONFIG)).model, weights=model.state_dict())
        test_time = None
        del model
    h, w = TRACE_SIZE[spec["model"]]
    export_onnx(first_stage, spec["onnx"], height=h, width=w, dynamic=True, test_time=test_time)
    return {"export_s": time.perf_counter() - t0, "onnx_mb": os.path.getsize(spec["onnx"]) / 2**20}


def run_child(spec: dict) -> dict:
    """One (model, backend): build, warm up, time; saves the last raw outputs and label map."""
    import torch

    from msm_plugin.modeling.meta_arch import batch_instance_inference

    torch.set_num_threads(spec["threads"])
    if spec["backend"] == "torch":
        model = _torch_model(spec["model"])
    else:
        from msm_plugin.export import OnnxRuntimeModel

        model = OnnxRuntimeModel(onnx_file=spec["onnx"], num_threads=spec["threads"])
    inputs = _scene_input(spec["size"])
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    times, cpu, raw, results = [], [], None, None
    for i in range(spec["warmup"] + spec["repeats"]):
        raw = results = None  # free the previous call's outputs first
        c0, t0 = time.process_time(), time.perf_counter()
        with torch.no_grad():
            raw = model.raw_outputs(inputs)
            t1 = time.perf_counter()
            padded = tuple(int(-(-s // model.size_divisibility) * model.size_divisibility) for s in spec["size"])
            results = batch_instance_inference(
                raw["pred_logits"], raw["pred_masks"], inputs, padded=padded, image_sizes=[tuple(spec["size"])],
                score_threshold=model.score_threshold, topk=model.topk, overlap_threshold=model.overlap_threshold)
        t2, c2 = time.perf_counter(), time.process_time()
        if i >= spec["warmup"]:
            times.append({"network": t1 - t0, "post": t2 - t1, "total": t2 - t0})
            cpu.append(c2 - c0)
    torch.save({"pred_logits": raw["pred_logits"], "pred_masks": raw["pred_masks"],
                "label_map": results[0]["label_map"]}, spec["save"])
    return {
        "median_s": {k: statistics.median(t[k] for t in times) for k in ("network", "post", "total")},
        "all_total_s": [t["total"] for t in times],
        "cpu_s": statistics.median(cpu),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "rss_before_mb": rss_before,
        "instances": int(results[0]["instances"]["scores"].numel()),
    }


# ---------------------------------------------------------------------------- parent
def _child(kind: str, spec: dict) -> dict:
    cmd = [sys.executable, __file__, f"--{kind}", json.dumps(spec)]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=str(ROOT), env=env)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return dict(spec, **json.loads(line[len("RESULT "):]))
    return dict(spec, error=(proc.stderr or proc.stdout)[-2000:])


def _compare(onnx_path: str, torch_path: str) -> dict:
    import torch

    a, b = torch.load(onnx_path), torch.load(torch_path)
    return {"max_abs_diff": {k: float((a[k] - b[k]).abs().max()) for k in ("pred_logits", "pred_masks")},
            "label_map_equal": bool(torch.equal(a["label_map"], b["label_map"]))}


def _print_table(results: List[dict], cpu: str) -> None:
    head = (f"{'model':<10} {'backend':<12} {'size':<8} {'thr':>3} {'total s':>8} {'network s':>9} {'post s':>6} "
            f"{'cpu s':>6} {'peak MB':>8} {'vs torch':>8} {'objects':>7} {'|d logits|':>10} {'|d masks|':>9} "
            f"{'labels =':>8}")
    print(f"CPU: {cpu}, {os.cpu_count()} cores")
    print(head)
    print("-" * len(head))
    for r in results:
        size = "x".join(str(v) for v in r["size"])
        if "error" in r:
            print(f"{r['model']:<10} {r['backend']:<12} {size:<8} ERROR: {r['error'].strip().splitlines()[-1]}")
            continue
        m = r["median_s"]
        ratio = r.get("speedup_vs_torch")
        diff = r.get("max_abs_diff", {})
        equal = r.get("label_map_equal")
        print(f"{r['model']:<10} {r['backend']:<12} {size:<8} {r['threads']:>3} {m['total']:>8.2f} {m['network']:>9.2f} "
              f"{m['post']:>6.2f} {r['cpu_s']:>6.1f} {r['peak_rss_mb']:>8.0f} "
              f"{'' if ratio is None else f'{ratio:.2f}x':>8} {r['instances']:>7} "
              f"{diff.get('pred_logits', float('nan')):>10.2e} {diff.get('pred_masks', float('nan')):>9.2e} "
              f"{'' if equal is None else ('yes' if equal else 'no'):>8}")
    for r in results:
        if "export_s" in r:
            print(f"{r['model']}: export {r['export_s']:.1f} s (traced at {'x'.join(map(str, TRACE_SIZE[r['model']]))}, "
                  f"free height and width), {r['onnx_mb']:.0f} MB")
    print("peak MB: peak RSS of the process (model, runtime and torch included); vs torch: torch's total time "
          "over this row's; |d|: onnxruntime's outputs against torch's; labels =: equal label maps")


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default=",".join(MODELS), help="comma list of: " + ",".join(MODELS))
    p.add_argument("--size", default="480x640", help="input HxW")
    p.add_argument("--threads", type=int, default=2, help="torch and onnxruntime intra-op threads")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="240x320, 1 warm-up + 1 repeat")
    p.add_argument("--json", default=None, help="write all results to this file")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--export-child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is not None:
        print("RESULT " + json.dumps(run_child(json.loads(args.child))), flush=True)
        return
    if args.export_child is not None:
        print("RESULT " + json.dumps(export_child(json.loads(args.export_child))), flush=True)
        return
    if args.quick:
        args.size, args.warmup, args.repeats = "240x320", 1, 1
    size = [int(v) for v in args.size.lower().split("x")]
    models = [m for m in args.models.split(",") if m]
    for m in models:
        if m not in MODELS:
            p.error(f"--models: unknown model {m!r}; known: {', '.join(MODELS)}")

    results = []
    with tempfile.TemporaryDirectory(prefix="bench_deploy_") as tmp:
        for model in models:
            onnx_path = os.path.join(tmp, f"{model}.onnx")
            print(f"exporting {model} ...", file=sys.stderr, flush=True)
            exported = _child("export-child", {"model": model, "onnx": onnx_path, "threads": args.threads})
            group = []
            for backend in BACKENDS:
                spec = dict(model=model, backend=backend, size=size, threads=args.threads, warmup=args.warmup,
                            repeats=args.repeats, onnx=onnx_path, save=os.path.join(tmp, f"{model}_{backend}.pt"))
                if backend == "onnxruntime" and "error" in exported:
                    group.append(dict(spec, error="export failed: " + exported["error"]))
                    continue
                print(f"running {model} in {backend} at {args.size} ...", file=sys.stderr, flush=True)
                group.append(_child("child", spec))
            torch_row, onnx_row = group
            if "error" not in exported and "error" not in onnx_row:
                onnx_row.update(export_s=exported["export_s"], onnx_mb=exported["onnx_mb"])
            if "error" not in torch_row and "error" not in onnx_row:
                onnx_row["speedup_vs_torch"] = torch_row["median_s"]["total"] / onnx_row["median_s"]["total"]
                onnx_row.update(_compare(onnx_row["save"], torch_row["save"]))
            for r in group:
                r.pop("save", None)
            results.extend(group)
    cpu = cpu_name()
    _print_table(results, cpu)
    if args.json:
        import onnxruntime
        import torch

        meta = {"cpu": cpu, "cpu_count": os.cpu_count(), "torch": torch.__version__,
                "onnxruntime": onnxruntime.__version__, "platform": platform.platform(),
                "args": {k: v for k, v in vars(args).items() if not k.endswith("child")}}
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
