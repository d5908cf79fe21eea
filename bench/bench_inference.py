#!/usr/bin/env python
"""Inference latency and peak memory of MSMFormer, fast vs straightforward attention.

    python bench/bench_inference.py                      # 480x640, 1 warm-up + 2 repeats
    python bench/bench_inference.py --quick              # 240x320, 1 + 1, a minute or two
    python bench/bench_inference.py --models first_stage --impls sparse,sdpa,reference --json out.json
    python bench/bench_inference.py --models first_stage --weights zoo   # the shipped trained model
    python bench/bench_inference.py --precision fp32,bf16 # bfloat16 against float32, side by side

Models (batch 1, seeded random weights, the same for every implementation, unless
--weights gives a checkpoint; --weights zoo = the shipped model with its own config):
  first_stage  configs/tabletop/msmformer_rgbd.py at --size (RGB-D, 6 decoder layers)
  zoom_in      configs/tabletop/msmformer_rgbd_zoomin.py on one --crop x --crop ROI (8 layers)
  rgb          configs/tabletop/msmformer_rgb.py at --size (ResNet-50, 9 layers)

Input (--input): "scene" (default), a synthetic tabletop scene rendered by
msm_plugin.scenegen (objects on a table, so a trained model's queries each find an
object), or "random" (noise colours on a tilted plane). The masks a model predicts decide
how many keys the sparse attention skips: "scored" is the fraction of (query, key) pairs
it scored against the dense count, in the first repeat.

Each (model, device, implementation) runs in a fresh subprocess, so peak memory does not
mix: peak RSS (ru_maxrss) on CPU, max allocated on CUDA. Times are medians over the
repeats after the warm-up, per component (preprocess, backbone, pixel decoder, transformer
decoder, post-processing) and in total; "cpu_s" is the process CPU time per image, a
check against other jobs sharing the machine. The straightforward implementation is
``attention_impl=reference`` (same weights); the table gives the speed-up and memory ratio
against it and the largest absolute difference of pred_logits / pred_masks.

``--precision fp32,bf16`` runs each model in both precisions (``model.precision``: bf16 is
the backbone and pixel decoder under bfloat16 autocast and the decoder's pixel-sized
products in bfloat16) and compares bf16 with fp32 of the same implementation instead; the
header names the CPU and whether its bf16 is native, and the last lines check the bf16
goals of docs/BENCHMARKS.md (first stage at 480 x 640 <= 2.0 s, zoom-in ROI <= 0.4 s).
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional

PRECISIONS = ("fp32", "bf16", "auto")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "first_stage": "configs/tabletop/msmformer_rgbd.py",
    "zoom_in": "configs/tabletop/msmformer_rgbd_zoomin.py",
    "rgb": "configs/tabletop/msmformer_rgb.py",
}
# the authors' implementation, measured once on the 2-core benchmark machine (not re-run)
AUTHORS_S = {"first_stage": "41-46 s, 7.1 GB", "zoom_in": "5.5 s", "rgb": "1.1 s"}
COMPONENTS = ("preprocess", "backbone", "pixel_decoder", "transformer_decoder", "postprocess")


# ---------------------------------------------------------------------------- child
def _forward_features_module(pixel_decoder):
    """The pixel decoder's forward_features as a module's forward (for torch.compile)."""
    import torch

    class ForwardFeatures(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, features):
            return self.inner.forward_features(features)

    return ForwardFeatures(pixel_decoder)


def _rss_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _make_input(model_name: str, size, seed: int, kind: str = "random") -> List[dict]:
    import torch

    g = torch.Generator().manual_seed(seed)
    h, w = size
    if kind == "scene":
        import numpy as np

        from msm_plugin.scenegen import depth_to_pcd_xyz, tabletop_camera
        from msm_plugin.scenegen.raycast import render_view, sample_pose, sample_scene

        intr = tabletop_camera(height=h, width=w)
        rng = np.random.default_rng(seed)
        scene = sample_scene(rng, max_objects=8)
        view = render_view(scene, intr, sample_pose(rng, scene.focus, azimuth=scene.azimuth), rng=rng)
        d = {"image": torch.from_numpy(np.ascontiguousarray(view.rgb[..., ::-1])).permute(2, 0, 1).contiguous()}
        if model_name != "rgb":
            d["xyz"] = torch.from_numpy(depth_to_pcd_xyz(view.depth_mm, intr)).permute(2, 0, 1).contiguous()
        return [d]
    image = torch.randint(0, 256, (3, h, w), dtype=torch.uint8, generator=g)
    d = {"image": image}
    if model_name != "rgb":
        # a tilted table 0.6-1.2 m away, with noise
        ys, xs = torch.meshgrid(torch.linspace(-0.3, 0.3, h), torch.linspace(-0.4, 0.4, w), indexing="ij")
        z = 0.6 + 0.6 * (ys + 0.3) + 0.01 * torch.rand((h, w), generator=g)
        d["xyz"] = torch.stack([xs * z, ys * z, z])
    return [d]


def run_child(spec: dict) -> dict:
    """One configuration: build, warm up, time. Returns the result dict."""
    import torch

    torch.set_num_threads(spec["threads"])
    from msm_plugin.config import LazyConfig, instantiate

    device = torch.device(spec["device"])
    cuda = device.type == "cuda"
    cfg = LazyConfig.load(spec.get("config") or str(ROOT / CONFIGS[spec["model"]]))
    if "TestTimeWrapper" in str(cfg.model.get("_target_", "")):
        # the first stage alone: its test-time input size and table refiner are not timed here
        # (the wrapper's state dict is the wrapped model's, so the weights load into it)
        cfg.model = cfg.model.model
    cfg.model.transformer_decoder.attention_impl = spec["impl"]
    channels_last = spec["channels_last"]
    if channels_last is None:  # as the config says (None there: at inference, i.e. here)
        configured = cfg.model.get("channels_last", None)
        channels_last = True if configured is None else bool(configured)
    spec = dict(spec, channels_last=channels_last)
    if "channels_last" in cfg.model:
        cfg.model.channels_last = False  # the bench sets the memory format itself, below
    torch.manual_seed(0)
    model = instantiate(cfg.model)
    if spec.get("weights"):
        from msm_plugin.checkpoint.checkpointer import Checkpointer

        Checkpointer(model).load(spec["weights"])
    model = model.eval().to(device)
    inputs = _make_input(spec["model"], spec["size"], seed=1, kind=spec.get("input", "random"))

    from msm_plugin.utils.precision import resolve_precision

    resolved = resolve_precision(spec.get("precision", "fp32"), device, where="--precision")
    amp_dtype = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}[spec["amp"]]
    if resolved.is_bf16:
        amp_dtype = torch.bfloat16  # what MSMFormer(precision="bf16") runs
    memory_format = torch.channels_last if spec["channels_last"] else torch.contiguous_format
    if spec["channels_last"]:
        model.backbone.to(memory_format=memory_format)
        model.sem_seg_head.pixel_decoder.to(memory_format=memory_format)
    backbone, pixel_decoder, predictor = model.backbone, model.sem_seg_head.pixel_decoder, model.sem_seg_head.predictor
    compiled = []
    if spec["compile"]:  # eager, silently, where compiling fails (reported in compile_error)
        from msm_plugin.utils.compile import CompiledForward

        backbone = CompiledForward(module=backbone, name="backbone")
        predictor = CompiledForward(module=predictor, name="transformer decoder")
        compiled = [backbone, predictor]
        # the pixel decoder is called through its forward_features method
        pixel_decoder_fn = CompiledForward(module=_forward_features_module(pixel_decoder), name="pixel decoder")
        compiled.append(pixel_decoder_fn)
    else:
        pixel_decoder_fn = pixel_decoder.forward_features

    def sync():
        if cuda:
            torch.cuda.synchronize(device)

    def autocast():
        if amp_dtype is None:
            return torch.autocast(device.type, enabled=False)
        return torch.autocast(device.type, dtype=amp_dtype)

    def once():
        times = {}
        t0 = time.perf_counter()
        images, xyz, sizes = model.preprocess(inputs)
        images = images.contiguous(memory_format=memory_format)
        xyz = None if xyz is None else xyz.contiguous(memory_format=memory_format)
        sync()
        t1 = time.perf_counter()
        with autocast():
            feats = backbone(images, xyz) if xyz is not None else backbone(images)
            sync()
            t2 = time.perf_counter()
            mask_features, multi_scale = pixel_decoder_fn(feats)
            sync()
            t3 = time.perf_counter()
            out = predictor(multi_scale, mask_features)
            sync()
            t4 = time.perf_counter()
        post = model.postprocess(out["pred_logits"][0], out["pred_masks"][0], tuple(images.shape[-2:]), sizes[0], sizes[0])
        sync()
        t5 = time.perf_counter()
        times.update(preprocess=t1 - t0, backbone=t2 - t1, pixel_decoder=t3 - t2, transformer_decoder=t4 - t3,
                     postprocess=t5 - t4, total=t5 - t0)
        return times, out, post

    from msm_plugin.modeling.transformer_decoder.sparse_attention import ScoreCounter

    rss_before = _rss_mb("VmRSS")
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    runs, cpu = [], []
    counter = ScoreCounter()
    with torch.no_grad():
        out = post = None
        for i in range(spec["warmup"] + spec["repeats"]):
            del out, post  # the last run's outputs must not add to this run's peak
            c0 = time.process_time()
            if i == 0:
                with counter:
                    times, out, post = once()
            else:
                times, out, post = once()
            if i >= spec["warmup"]:
                runs.append(times)
                cpu.append(time.process_time() - c0)
    result = dict(spec)  # channels_last resolved
    result["precision_ran"], result["precision_reason"] = resolved.name, resolved.reason
    result["median_s"] = {k: statistics.median(r[k] for r in runs) for k in COMPONENTS + ("total",)}
    result["all_total_s"] = [r["total"] for r in runs]
    result["cpu_s"] = statistics.median(cpu)
    result["rss_before_mb"] = rss_before
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if cuda:
        result["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        result["device_name"] = torch.cuda.get_device_name(device)
    result["compile_error"] = "; ".join(f"{c.name}: {c.failed}" for c in compiled if c.failed) or None
    result["scored_fraction"] = counter.scored / counter.dense if counter.dense else None
    result["projected_fraction"] = counter.projected_keys / counter.total_keys if counter.total_keys else None
    result["num_instances"] = int(post["instances"]["scores"].numel())
    if spec.get("save"):
        torch.save({"pred_logits": out["pred_logits"].float().cpu(), "pred_masks": out["pred_masks"].float().cpu()},
                   spec["save"])
    return result


# ---------------------------------------------------------------------------- parent
def _parse_size(text: str):
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must look like 480x640, got {text!r}") from None
    return h, w


def _run_config(spec: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)]
    env = dict(os.environ, OMP_NUM_THREADS=str(spec["threads"]), MKL_NUM_THREADS=str(spec["threads"]))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT))
    for line in proc.stdout.splitlines()[::-1]:
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    return dict(spec, error=(proc.stderr or proc.stdout)[-2000:])


def _max_abs_diff(a_path: str, b_path: str) -> Dict[str, float]:
    import torch

    a, b = torch.load(a_path), torch.load(b_path)
    return {k: float((a[k] - b[k]).abs().max()) for k in ("pred_logits", "pred_masks")}


def _baseline_of(r: dict, group: List[dict], by_precision: bool) -> Optional[dict]:
    """The row ``r`` is compared with: fp32 of the same implementation when precisions are
    compared, else the reference implementation in the same precision."""
    for b in group:
        if "error" in b:
            continue
        if by_precision and b["impl"] == r["impl"] and b["precision"] == "fp32":
            return b
        if not by_precision and b["impl"] == "reference" and b["precision"] == r["precision"]:
            return b
    return None


def _print_goals(results: List[dict]) -> None:
    """The bf16 goals (docs/BENCHMARKS.md: the published models' configs, seeded weights),
    checked on this run's rows."""
    for model, size, goal in (("first_stage", [480, 640], 2.0), ("zoom_in", [224, 224], 0.4)):
        for r in results:
            if (r["model"] == model and r["precision"] == "bf16" and r["impl"] == "sparse" and "error" not in r
                    and list(r["size"]) == size and r["device"] == "cpu" and not r.get("weights")
                    and not r.get("config")):
                total = r["median_s"]["total"]
                fp32 = r.get("speedup_vs_reference")
                print(f"goal: {model} {'x'.join(map(str, size))} bf16 <= {goal:.1f} s: {total:.2f} s "
                      f"({'met' if total <= goal else 'NOT met'}; "
                      f"{'' if fp32 is None else f'{fp32:.2f}x fp32'}; {r['precision_reason']})")


def _print_table(results: List[dict]) -> None:
    head = (f"{'model':<12} {'device':<6} {'impl':<10} {'prec':<4} {'size':<8} {'thr':>3} {'total s':>8} {'cpu s':>7} "
            f"{'bbone':>6} {'pixdec':>6} {'decod':>6} {'post':>5} {'peak MB':>8} {'speedup':>7} {'cpu x':>6} "
            f"{'mem x':>6} {'scored':>6} {'|d logits|':>10} {'|d masks|':>9}")
    print(head)
    print("-" * len(head))
    for r in results:
        size = "x".join(str(v) for v in r["size"])
        if "error" in r:
            print(f"{r['model']:<12} {r['device']:<6} {r['impl']:<10} {r['precision']:<4} {size:<8} "
                  f"ERROR: {r['error'].splitlines()[-1]}")
            continue
        m = r["median_s"]
        peak = r.get("cuda_max_allocated_mb", r["peak_rss_mb"])
        ratio = r.get("speedup_vs_reference")
        cpu_ratio = r.get("cpu_speedup_vs_reference")
        mem = r.get("memory_ratio_vs_reference")
        scored = r.get("scored_fraction")
        diff = r.get("max_abs_diff_vs_reference", {})
        print(f"{r['model']:<12} {r['device']:<6} {r['impl']:<10} {r['precision_ran']:<4} {size:<8} {r['threads']:>3} "
              f"{m['total']:>8.2f} "
              f"{r['cpu_s']:>7.1f} {m['backbone']:>6.2f} {m['pixel_decoder']:>6.2f} {m['transformer_decoder']:>6.2f} "
              f"{m['postprocess']:>5.2f} {peak:>8.0f} {'' if ratio is None else f'{ratio:.2f}x':>7} "
              f"{'' if cpu_ratio is None else f'{cpu_ratio:.2f}x':>6} "
              f"{'' if mem is None else f'{mem:.2f}x':>6} {'' if scored is None else f'{scored:.3f}':>6} "
              f"{diff.get('pred_logits', float('nan')):>10.2e} {diff.get('pred_masks', float('nan')):>9.2e}")
    for r in results:
        if r.get("compile") and "error" not in r:
            print(f"{r['model']} {r['impl']}: " + (f"compiled parts ran eagerly ({r['compile_error']})"
                                                    if r.get("compile_error") else "compiled (torch.compile)"))
    print("peak MB: peak RSS of the process on CPU (model and runtime included), max allocated on CUDA; "
          "speedup / cpu x / |d ...|: against the reference implementation, or against fp32 of the same "
          "implementation when precisions are compared, in this run; scored: fraction of "
          "(query, key) pairs the sparse attention scored")
    print(f"stored figure for the authors' implementation on this kind of machine (2 threads): "
          f"first stage 480x640 {AUTHORS_S['first_stage']}, zoom-in ROI {AUTHORS_S['zoom_in']}, "
          f"RGB {AUTHORS_S['rgb']} (not re-run here)")


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="first_stage,zoom_in,rgb", help="comma list of: " + ",".join(CONFIGS))
    p.add_argument("--impls", default=None,
                   help="attention_impl values to compare (default sparse,reference; sparse with --precision A,B)")
    p.add_argument("--precision", default="fp32",
                   help="comma list of fp32, bf16, auto (model.precision); two or more: compared with fp32")
    p.add_argument("--weights", default=None,
                   help="checkpoint to load (all models given); 'zoo' = the shipped pipeline's first stage with "
                        "its config")
    p.add_argument("--config", default=None, help="model config file instead of the model's tabletop config")
    p.add_argument("--input", choices=("scene", "random"), default="scene", help="synthetic scene or noise")
    p.add_argument("--devices", default=None, help="comma list; default cpu, plus cuda when available")
    p.add_argument("--size", type=_parse_size, default=(480, 640), help="first-stage / RGB input HxW")
    p.add_argument("--crop", type=int, default=224, help="zoom-in ROI side")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="CPU threads (torch.set_num_threads)")
    p.add_argument("--quick", action="store_true", help="240x320, 1 warm-up + 1 repeat")
    p.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none",
                   help="autocast dtype around the whole forward (CUDA float16; on CPU use --precision)")
    p.add_argument("--channels-last", dest="channels_last", action="store_true", default=None,
                   help="channels_last backbone and pixel decoder (default: as the model's config says)")
    p.add_argument("--no-channels-last", dest="channels_last", action="store_false")
    p.add_argument("--compile", action="store_true", help="torch.compile backbone, pixel decoder, decoder")
    p.add_argument("--json", default=None, help="write all results to this file")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.child is not None:
        print("RESULT " + json.dumps(run_child(json.loads(args.child))), flush=True)
        return
    if args.quick:
        args.size, args.warmup, args.repeats = (240, 320), 1, 1
    models = [m for m in args.models.split(",") if m]
    for m in models:
        if m not in CONFIGS:
            p.error(f"--models: unknown model {m!r}; known: {', '.join(CONFIGS)}")
    if args.impls is None:
        args.impls = "sparse" if "," in args.precision else "sparse,reference"
    impls = [i for i in args.impls.split(",") if i]
    if args.weights == "zoo":  # the shipped pipeline's first stage (its own config's network)
        from msm_plugin.model_zoo import FIRST_STAGE_WEIGHTS

        args.weights = FIRST_STAGE_WEIGHTS
        args.config = args.config or str(ROOT / "configs" / "synthetic" / "msmformer_rgbd_real.py")
    if args.devices is None:
        import torch

        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    else:
        devices = [d for d in args.devices.split(",") if d]
    if args.amp != "none" and "cpu" in devices:
        print("note: --amp applies to CPU too (bfloat16 autocast on CPU is slow and not exact)", file=sys.stderr)

    precisions = [x for x in args.precision.split(",") if x]
    for x in precisions:
        if x not in PRECISIONS:
            p.error(f"--precision: unknown precision {x!r}; known: {', '.join(PRECISIONS)}")
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_inference_") as tmp:
        for model in models:
            size = (args.crop, args.crop) if model == "zoom_in" else args.size
            for device in devices:
                group = []
                for impl in impls:
                    for precision in precisions:
                        spec = dict(model=model, device=device, impl=impl, size=list(size), threads=args.threads,
                                    warmup=args.warmup, repeats=args.repeats, amp=args.amp, precision=precision,
                                    channels_last=args.channels_last, compile=args.compile, input=args.input,
                                    weights=args.weights, config=args.config,
                                    save=os.path.join(tmp, f"{model}_{device}_{impl}_{precision}.pt"))
                        print(f"running {model} on {device} with attention_impl={impl}, precision={precision} "
                              f"at {size} ...", file=sys.stderr, flush=True)
                        group.append(_run_config(spec))
                for r in group:
                    ref = _baseline_of(r, group, by_precision=len(precisions) > 1)
                    if ref is not None and "error" not in r:
                        r["baseline"] = f"{ref['impl']} {ref['precision']}"
                        r["speedup_vs_reference"] = ref["median_s"]["total"] / r["median_s"]["total"]
                        r["cpu_speedup_vs_reference"] = ref["cpu_s"] / r["cpu_s"]
                        peak_key = "cuda_max_allocated_mb" if device == "cuda" else "peak_rss_mb"
                        r["memory_ratio_vs_reference"] = ref[peak_key] / r[peak_key]
                        r["max_abs_diff_vs_reference"] = _max_abs_diff(r["save"], ref["save"])
                for r in group:
                    r.pop("save", None)
                results.extend(group)
    from msm_plugin.utils.precision import describe_cpu

    print(describe_cpu())
    _print_table(results)
    if "bf16" in precisions:
        _print_goals(results)
    if args.json:
        import platform

        import torch

        meta = {"torch": torch.__version__, "cpu_count": os.cpu_count(), "platform": platform.platform(),
                "cpu_capability": torch.backends.cpu.get_cpu_capability(), "args": {k: v for k, v in vars(args).items() if k != "child"}}
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
