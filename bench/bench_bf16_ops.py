#!/usr/bin/env python
"""What makes bfloat16 fast on this CPU, op by op: float32 against bfloat16 side by side.

    python bench/bench_bf16_ops.py                 # 2 threads, the published first stage's shapes at 480 x 640
    python bench/bench_bf16_ops.py --threads 1 --repeats 5

Rows (best of --repeats, after one warm-up; ms, and the ratio against the row's float32 form):
  matmul        1024 x 1024 x 1024 (GFLOP/s too)
  conv          a 64-channel 3 x 3 convolution at 240 x 320: NCHW / channels_last, float32 /
                bfloat16 weights and input ("prepacked": cast once) / float32 under bfloat16
                autocast (weights cast on every call) / bfloat16 with oneDNN turned off
  mask product  the decoder's (100 x 256) x (256 x 480*640) mask product: einsum on NCHW and
                channels_last features, and the batched matrix product on a view of them
                (``msm_plugin.modeling.transformer_decoder.ms_decoder.mask_product``)
  sdpa          fused attention, 8 heads x 100 queries x 76,800 keys (d = 32) with a boolean
                mask, float32 against bfloat16
The header names the CPU and whether its bf16 is native (emulated bf16 is slow: the ratios
then say how slow).
"""
import argparse
import time
import warnings
from typing import Callable, List, Optional


def _best_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def rows(repeats: int, quick: bool = False) -> List[tuple]:
    """(group, variant, ms, baseline variant) for every measured form; ``quick``: shapes 4x
    smaller per side (a check that the script runs, not figures to quote)."""
    import torch
    import torch.nn.functional as F

    from msm_plugin.modeling.transformer_decoder.ms_decoder import mask_product

    g = torch.Generator().manual_seed(0)
    out = []
    d = 4 if quick else 1
    n = 1024 // d
    bf16 = torch.bfloat16

    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out.append(("matmul", "fp32", _best_ms(lambda: a @ b, repeats), "fp32"))
    a16, b16 = a.to(bf16), b.to(bf16)
    out.append(("matmul", "bf16", _best_ms(lambda: a16 @ b16, repeats), "fp32"))

    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).eval()
    x = torch.randn(1, 64, 240 // d, 320 // d, generator=g)
    cl = torch.channels_last
    conv_cl = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).eval().to(memory_format=cl)
    conv_cl.load_state_dict(conv.state_dict())
    conv16 = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).eval()
    conv16.load_state_dict(conv.state_dict())
    conv16 = conv16.to(bf16)
    conv16_cl = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).eval()
    conv16_cl.load_state_dict(conv.state_dict())
    conv16_cl = conv16_cl.to(bf16).to(memory_format=cl)
    x_cl, x16, x16_cl = x.contiguous(memory_format=cl), x.to(bf16), x.to(bf16).contiguous(memory_format=cl)

    def autocast(module, inp):
        def run():
            with torch.autocast("cpu", dtype=bf16):
                return module(inp)
        return run

    def no_onednn(module, inp):
        def run():
            with warnings.catch_warnings():  # torch's note on Intel GPUs when the flags change
                warnings.simplefilter("ignore", UserWarning)
                with torch.backends.mkldnn.flags(enabled=False):
                    return module(inp)
        return run

    with torch.no_grad():
        out.append(("conv 64ch 3x3 240x320", "fp32 NCHW", _best_ms(lambda: conv(x), repeats), "fp32 NCHW"))
        out.append(("conv 64ch 3x3 240x320", "fp32 channels_last", _best_ms(lambda: conv_cl(x_cl), repeats), "fp32 NCHW"))
        out.append(("conv 64ch 3x3 240x320", "bf16 autocast NCHW", _best_ms(autocast(conv, x), repeats), "fp32 NCHW"))
        out.append(("conv 64ch 3x3 240x320", "bf16 autocast channels_last", _best_ms(autocast(conv_cl, x_cl), repeats),
                    "fp32 NCHW"))
        out.append(("conv 64ch 3x3 240x320", "bf16 prepacked NCHW", _best_ms(lambda: conv16(x16), repeats), "fp32 NCHW"))
        out.append(("conv 64ch 3x3 240x320", "bf16 prepacked channels_last", _best_ms(lambda: conv16_cl(x16_cl), repeats),
                    "fp32 NCHW"))
        out.append(("conv 64ch 3x3 240x320", "bf16 prepacked channels_last, oneDNN off",
                    _best_ms(no_onednn(conv16_cl, x16_cl), max(1, repeats // 2)), "fp32 NCHW"))

        embed = torch.randn(1, 100, 256, generator=g)
        feats = torch.randn(1, 256, 480 // d, 640 // d, generator=g)
        feats_cl = feats.contiguous(memory_format=cl)
        e16, f16, f16_cl = embed.to(bf16), feats.to(bf16), feats_cl.to(bf16)
        group = "mask product 100x256 @ 256x(480x640)"
        out.append((group, "fp32 einsum NCHW", _best_ms(lambda: torch.einsum("bqc,bchw->bqhw", embed, feats), repeats),
                    "fp32 einsum NCHW"))
        out.append((group, "fp32 einsum channels_last",
                    _best_ms(lambda: torch.einsum("bqc,bchw->bqhw", embed, feats_cl), repeats), "fp32 einsum NCHW"))
        out.append((group, "bf16 einsum NCHW", _best_ms(lambda: torch.einsum("bqc,bchw->bqhw", e16, f16), repeats),
                    "fp32 einsum NCHW"))
        out.append((group, "bf16 einsum channels_last",
                    _best_ms(lambda: torch.einsum("bqc,bchw->bqhw", e16, f16_cl), repeats), "fp32 einsum NCHW"))
        out.append((group, "bf16 bmm on a view, channels_last (mask_product)",
                    _best_ms(lambda: mask_product(e16, f16_cl), repeats), "fp32 einsum NCHW"))
        del feats, feats_cl, f16, f16_cl

        q = F.normalize(torch.randn(1, 8, 100, 32, generator=g), dim=-1)
        keys = 76800 // d // d
        k = F.normalize(torch.randn(1, 8, keys, 32, generator=g), dim=-1)
        v = torch.randn(1, 8, keys, 32, generator=g)
        keep = torch.rand(1, 1, 100, keys, generator=g) < 0.4
        group = "sdpa 8 heads x 100 q x 76,800 keys, bool mask"
        out.append((group, "fp32", _best_ms(lambda: F.scaled_dot_product_attention(q, k, v, attn_mask=keep, scale=30.0),
                                            repeats), "fp32"))
        q16, k16, v16 = q.to(bf16), k.to(bf16), v.to(bf16)
        out.append((group, "bf16", _best_ms(lambda: F.scaled_dot_product_attention(q16, k16, v16, attn_mask=keep,
                                                                                   scale=30.0), repeats), "fp32"))
    return out


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="shapes 4x smaller per side (checks that it runs)")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from msm_plugin.utils.precision import describe_cpu

    print(describe_cpu() + f"; {args.threads} thread(s)")
    results = rows(args.repeats, args.quick)
    if args.quick:
        print("--quick: shapes 4x smaller per side than the labels say")
    print(f"{'op':<46} {'variant':<48} {'ms':>9} {'speed-up':>9}")
    for group, variant, ms, base in results:
        ref = next(r[2] for r in results if r[0] == group and r[1] == base)
        side = 1024 // 4 if args.quick else 1024
        extra = f"  {2 * side ** 3 / (ms / 1e3) / 1e9:.0f} GFLOP/s" if group == "matmul" else ""
        print(f"{group:<46} {variant:<48} {ms:>9.2f} {ref / ms:>8.2f}x{extra}")


if __name__ == "__main__":
    main()
