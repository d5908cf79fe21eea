#!/usr/bin/env python
"""Training throughput: iterations per second and peak memory, per attention implementation.

    python bench/bench_train.py                               # synthetic config, 2 warm-up + 5 timed
    python bench/bench_train.py --config configs/tabletop/msmformer_rgbd.py --size 120x160 --batch 1
    python bench/bench_train.py --impls sdpa,chunked,reference --json train.json
    python bench/bench_train.py --impls sdpa --variants "model.backbone.output_stride=8 model.pixel_decoder.memory_stride=1;"
    python bench/bench_train.py --precision fp32,bf16         # bf16 autocast against fp32, side by side
    python bench/bench_train.py --profile --threads 1          # CPU seconds per part of the step

One training step = forward, losses, backward, optimizer step (the config's optimizer and
gradient clipping if enabled), as tools/train_net.py runs it. Batches are random RGB-D
scenes (box-shaped objects on a plane) at the config's training resolution, built once, so
the loader is not timed; ``--data config`` times the config's own loader too. Each
implementation runs in a fresh subprocess (peak RSS / CUDA max allocated do not mix).
``--variants "A;B;..."`` times each set of extra overrides (space-separated key=value; an
empty set is the config as it is) with each implementation, and gives the ratios against
the first variant instead of against the reference implementation.

``--precision fp32,bf16`` runs each implementation in both precisions (``train.amp``: the
forward under bfloat16 autocast, the losses, matcher and optimizer in float32, as
tools/train_net.py runs it) and gives bf16's ratios against fp32; the header names the CPU
and whether its bf16 is native. ``--profile`` adds the CPU seconds per part of a step
(data, backbone, decoder = pixel decoder + transformer decoder, criterion with the matcher
and point sampling, backward, optimizer = clipping + step), medians over the
timed steps; with ``--threads 1`` CPU seconds are the work itself.
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import List, Optional

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = "configs/synthetic/msmformer_rgbd.py"
FALLBACK_CONFIG = "configs/tabletop/msmformer_rgbd.py"


def _random_batch(batch: int, size, seed: int) -> List[dict]:
    import torch

    g = torch.Generator().manual_seed(seed)
    h, w = size
    out = []
    for _ in range(batch):
        label = torch.zeros((h, w), dtype=torch.int64)
        for j in range(1, 4):
            y0, x0 = int(torch.randint(0, h // 2, (1,), generator=g)), int(torch.randint(0, w // 2, (1,), generator=g))
            label[y0 : y0 + h // 4, x0 : x0 + w // 4] = j
        ids = [j for j in range(1, 4) if (label == j).any()]
        masks = torch.stack([label == j for j in ids])
        z = 0.8 + 0.05 * torch.rand((h, w), generator=g) - 0.05 * (label > 0).float()
        ys, xs = torch.meshgrid(torch.linspace(-0.3, 0.3, h), torch.linspace(-0.4, 0.4, w), indexing="ij")
        out.append({
            "image": torch.randint(0, 256, (3, h, w), dtype=torch.uint8, generator=g),
            "xyz": torch.stack([xs * z, ys * z, z]),
            "instances": {"masks": masks, "classes": torch.ones(len(ids), dtype=torch.int64)},
        })
    return out


class _PartClock:
    """CPU seconds of named submodules' forwards (hooks), and of code blocks (``part``)."""

    def __init__(self):
        self.seconds = {}
        self._start = {}

    def add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds

    def hook(self, module, name: str) -> None:
        module.register_forward_pre_hook(lambda *_: self._start.__setitem__(name, time.process_time()))
        module.register_forward_hook(lambda *_: self.add(name, time.process_time() - self._start.pop(name)))


def run_child(spec: dict) -> dict:
    import contextlib

    import torch

    torch.set_num_threads(spec["threads"])
    from msm_plugin.config import LazyConfig, instantiate
    from msm_plugin.utils.precision import resolve_train_amp

    device = torch.device(spec["device"])
    cfg = LazyConfig.load(str(ROOT / spec["config"]))
    cfg = LazyConfig.apply_overrides(cfg, spec["overrides"])
    if "TestTimeWrapper" in str(cfg.model.get("_target_", "")):
        cfg.model = cfg.model.model  # the network the wrapper trains (its test-time stages do not train)
    cfg.model.transformer_decoder.attention_impl = spec["impl"]
    torch.manual_seed(0)
    model = instantiate(cfg.model).to(device).train()
    cfg.optimizer.params.model = model
    optimizer = instantiate(cfg.optimizer)
    clip = cfg.train.get("clip_grad", {}) if "train" in cfg else {}
    amp = resolve_train_amp(spec.get("precision", "fp32"), device)

    def autocast():
        if amp.name == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=amp.dtype)

    clock = _PartClock()
    parts = {"backbone": getattr(model, "backbone", None), "decoder": getattr(model, "sem_seg_head", None),
             "criterion": getattr(model, "criterion", None)}
    matcher = getattr(parts["criterion"], "matcher", None)
    if spec.get("profile"):
        for name, module in parts.items():
            if module is not None:
                clock.hook(module, name)
        if matcher is not None:
            clock.hook(matcher, "matcher")
    batch_size = spec["batch"] or int(cfg.dataloader.train.get("total_batch_size", 1))

    size = spec["size"]
    if spec["data"] == "config":
        loader = iter(instantiate(cfg.dataloader.train))
        next_batch = lambda: next(loader)  # noqa: E731
    else:
        if size is None:
            ds = cfg.dataloader.train.get("dataset", {})
            size = [int(ds.get("height", 120)), int(ds.get("width", 160))]
        batches = [_random_batch(batch_size, size, seed=i) for i in range(2)]
        next_batch = lambda it=iter(range(10**9)): batches[next(it) % 2]  # noqa: E731
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    times, profiles = [], []
    for i in range(spec["warmup"] + spec["iters"]):
        clock.seconds = {}
        t0, c0 = time.perf_counter(), time.process_time()
        data = next_batch()
        c1 = time.process_time()
        with autocast():
            losses = model(data)
        loss = sum(v.float() for v in losses.values())
        c2 = time.process_time()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        c3 = time.process_time()
        if clip.get("enabled", False):
            torch.nn.utils.clip_grad_norm_(model.parameters(), float(clip.get("max_norm", 1.0)))
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        c4 = time.process_time()
        if i >= spec["warmup"]:
            times.append(time.perf_counter() - t0)
            forward = c2 - c1
            hooked = sum(clock.seconds.get(k, 0.0) for k in parts)
            profiles.append(dict(data=c1 - c0, **{k: clock.seconds.get(k, 0.0) for k in parts},
                                 matcher=clock.seconds.get("matcher", 0.0), other_forward=max(0.0, forward - hooked),
                                 backward=c3 - c2, optimizer=(c4 - c3), total=c4 - c0))
    med = statistics.median(times)
    result = dict(spec, batch=batch_size, size=size, median_iter_s=med, iters_per_s=1.0 / med, images_per_s=batch_size / med,
                  final_loss=float(loss), peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  precision_ran=amp.name, precision_reason=amp.reason)
    if spec.get("profile"):
        result["profile_cpu_s"] = {k: statistics.median(p[k] for p in profiles) for k in profiles[0]}
    if device.type == "cuda":
        result["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return result


PARTS = ("data", "backbone", "decoder", "criterion", "matcher", "other_forward", "backward", "optimizer", "total")


def _print_profile(results: List[dict]) -> None:
    """CPU seconds per part of a step (the matcher is inside the criterion)."""
    print("CPU s per step (median):")
    print(f"{'impl':<10} {'prec':<4} " + " ".join(f"{k:>9}" for k in PARTS))
    for r in results:
        prof = r["profile_cpu_s"]
        print(f"{r['impl']:<10} {r['precision_ran']:<4} " + " ".join(f"{prof[k]:>9.3f}" for k in PARTS))
    print("decoder: pixel decoder + transformer decoder; criterion includes matcher (Hungarian matching and its "
          "point sampling) and the losses' point sampling; optimizer: gradient clipping + step")


def _parse_size(text: str):
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must look like 120x160, got {text!r}") from None
    return [h, w]


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help=f"default {DEFAULT_CONFIG} ({FALLBACK_CONFIG} if absent)")
    p.add_argument("--impls", default=None, help="attention_impl values (default sdpa,reference; sdpa with --precision A,B)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--batch", type=int, default=0, help="0: the config's total_batch_size")
    p.add_argument("--size", type=_parse_size, default=None, help="HxW of the random batches (default: the config's)")
    p.add_argument("--data", choices=("random", "config"), default="random")
    p.add_argument("--json", default=None)
    p.add_argument("--variants", default=None,
                   help="';'-separated sets of extra overrides to compare (ratios vs the first set)")
    p.add_argument("--precision", default="fp32",
                   help="comma list of fp32, bf16, auto (train.amp); two or more: ratios against fp32")
    p.add_argument("--profile", action="store_true", help="CPU seconds per part of the step")
    p.add_argument("overrides", nargs="*", help="config overrides, key=value")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is not None:
        print("RESULT " + json.dumps(run_child(json.loads(args.child))), flush=True)
        return

    if args.impls is None:
        args.impls = "sdpa" if "," in args.precision else "sdpa,reference"
    config, overrides = args.config, list(args.overrides)
    if config is None:
        config = DEFAULT_CONFIG if (ROOT / DEFAULT_CONFIG).is_file() else FALLBACK_CONFIG
        if config == FALLBACK_CONFIG and args.size is None:
            args.size = [120, 160]  # the published model at a CPU-sized input
    if not (ROOT / config).is_file() and not Path(config).is_file():
        p.error(f"--config: no such file {config!r}")
    variants = [v.split() for v in args.variants.split(";")] if args.variants is not None else [[]]
    precisions = [x for x in args.precision.split(",") if x]
    for x in precisions:
        if x not in ("fp32", "bf16", "auto"):
            p.error(f"--precision: unknown precision {x!r}; known: fp32, bf16, auto")
    results = []
    for k, extra in enumerate(variants):
        for impl in [i for i in args.impls.split(",") if i]:
            for precision in precisions:
                spec = dict(config=config, overrides=overrides + extra, impl=impl, device=args.device,
                            threads=args.threads, warmup=args.warmup, iters=args.iters, batch=args.batch,
                            size=args.size, data=args.data, variant=k, precision=precision, profile=args.profile,
                            variant_overrides=" ".join(extra) or "(as configured)")
                print(f"training {config} {' '.join(extra)} with attention_impl={impl}, precision={precision} ...",
                      file=sys.stderr, flush=True)
                env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
                proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)],
                                      capture_output=True, text=True, env=env, cwd=str(ROOT))
                line = next((ln for ln in proc.stdout.splitlines()[::-1] if ln.startswith("RESULT ")), None)
                results.append(json.loads(line[7:]) if line else dict(spec, error=(proc.stderr or proc.stdout)[-2000:]))

    def baseline(r):
        """The row ``r`` is compared with: fp32 of the same impl and variant when precisions are
        compared, else the first variant (same impl), else the reference impl."""
        ok = [b for b in results if "error" not in b]
        if len(precisions) > 1:
            return next((b for b in ok if b["precision"] == "fp32" and b["impl"] == r["impl"]
                         and b["variant"] == r["variant"]), None)
        if len(variants) > 1:
            return next((b for b in ok if b["variant"] == 0 and b["impl"] == r["impl"]), None)
        return next((b for b in ok if b["impl"] == "reference"), None)

    from msm_plugin.utils.precision import describe_cpu

    print(describe_cpu())
    vs = "fp32" if len(precisions) > 1 else "1st variant" if len(variants) > 1 else "reference"
    print(f"{'impl':<10} {'prec':<4} {'batch':>5} {'size':<9} {'s/iter':>7} {'iter/s':>7} {'img/s':>6} {'peak MB':>8} "
          f"{'speedup':>7} {'mem x':>6}  (ratios vs the {vs})")
    for r in results:
        if "error" in r:
            print(f"{r['impl']:<10} {r['precision']:<4} ERROR: {r['error'].splitlines()[-1] if r['error'] else '?'}")
            continue
        peak_key = "cuda_max_allocated_mb" if "cuda_max_allocated_mb" in r else "peak_rss_mb"
        ref = baseline(r)
        if ref is not None:
            r["speedup_vs_baseline"] = ref["median_iter_s"] / r["median_iter_s"]
            r["memory_ratio_vs_baseline"] = ref[peak_key] / r[peak_key]
        size = "x".join(map(str, r["size"])) if r["size"] else "config"
        sp, mem = r.get("speedup_vs_baseline"), r.get("memory_ratio_vs_baseline")
        print(f"{r['impl']:<10} {r['precision_ran']:<4} {r['batch']:>5} {size:<9} {r['median_iter_s']:>7.2f} "
              f"{r['iters_per_s']:>7.3f} "
              f"{r['images_per_s']:>6.2f} {r[peak_key]:>8.0f} {'' if sp is None else f'{sp:.2f}x':>7} "
              f"{'' if mem is None else f'{mem:.2f}x':>6}" + (f"  {r['variant_overrides']}" if len(variants) > 1 else ""))
    if args.profile:
        _print_profile([r for r in results if "error" not in r])
    if len(precisions) > 1:
        for r in results:
            if r.get("precision_ran") == "bf16" and r.get("speedup_vs_baseline") is not None:
                sp = r["speedup_vs_baseline"]
                print(f"goal: training bf16 >= 2x fewer s/iter than fp32 ({r['impl']}, {r['variant_overrides']}): "
                      f"{sp:.2f}x ({'met' if sp >= 2.0 else 'NOT met'}; {r['precision_reason']})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": config, "threads": args.threads, "results": results}, f, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
