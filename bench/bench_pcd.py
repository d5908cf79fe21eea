#!/usr/bin/env python
"""Read time of organised .pcd clouds (DATA binary_compressed, LZF), per LZF backend.

    python bench/bench_pcd.py                 # 640 x 480, 10 reads per backend
    python bench/bench_pcd.py --size 480x640 --repeats 20 --json out.json

The cloud is what a depth camera gives PCL: a smooth tilted surface, NaN holes in runs and
an rgb field, compressed field-major with liblzf's compressor (python-lzf), as PCL's
binary_compressed writer does, so the stream is full of back-references (without
python-lzf it falls back to literal runs, and says so). Each backend ("c" = python-lzf,
"python" = the pure-Python fallback) reads the same file; the table gives the median
milliseconds per cloud and the process CPU milliseconds.
"""
import argparse
import json
import os
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from msm_plugin.data import pcd  # noqa: E402


def make_cloud(h: int, w: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = 0.6 + 0.6 * v / h + 0.002 * rng.standard_normal((h, w)).astype(np.float32)
    xyz = np.stack([(u - w / 2) * z / 615.0, (v - h / 2) * z / 615.0, z], axis=-1).astype(np.float32)
    xyz[h // 3: h // 2, : w // 4] = np.nan  # a hole
    xyz[:, -8:] = np.nan  # the invalid border of a depth camera
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[...] = (120, 110, 90)
    rgb[h // 2:] = rng.integers(0, 256, size=(h - h // 2, w, 3), dtype=np.uint8)
    return xyz, rgb


def write_pcl_style(path: str, xyz: np.ndarray, rgb: np.ndarray) -> dict:
    h, w = xyz.shape[:2]
    c = rgb.reshape(-1, 3).astype(np.uint32)
    packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)
    raw = b"".join(np.ascontiguousarray(col, dtype="<f4").tobytes() for col in (*xyz.reshape(-1, 3).T, packed))
    comp = pcd._clzf.compress(raw, len(raw) + len(raw) // 32 + 16) if pcd._clzf is not None else None
    compressor = "liblzf (python-lzf)"
    if comp is None:
        comp, compressor = pcd.lzf_compress(raw, backend="python"), "literal runs (python-lzf missing)"
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\n"
              f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {h * w}\nDATA binary_compressed\n").encode()
    with open(path, "wb") as f:
        f.write(header + struct.pack("<II", len(comp), len(raw)) + comp)
    return {"compressor": compressor, "raw_bytes": len(raw), "compressed_bytes": len(comp)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="480x640", help="HxW of the cloud")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--backends", default="c,python")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    xyz, rgb = make_cloud(h, w)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_pcd_") as tmp:
        path = os.path.join(tmp, "cloud.pcd")
        info = write_pcl_style(path, xyz, rgb)
        for backend in [b for b in args.backends.split(",") if b]:
            if backend == "c" and pcd._clzf is None:
                results.append({"backend": backend, "error": "python-lzf is not installed"})
                continue
            os.environ[pcd.LZF_ENV] = backend
            cloud = pcd.read_pcd(path)  # warm-up, and a check
            ok = np.array_equal(np.isnan(cloud.xyz), np.isnan(xyz)) and np.array_equal(cloud.rgb, rgb)
            walls, cpus = [], []
            for _ in range(1 if backend == "python" else args.repeats):
                c0, t0 = time.process_time(), time.perf_counter()
                pcd.read_pcd(path)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            results.append({"backend": backend, "ms_per_cloud": 1e3 * statistics.median(walls),
                            "cpu_ms_per_cloud": 1e3 * statistics.median(cpus), "reads": len(walls), "equal": ok})
        os.environ.pop(pcd.LZF_ENV, None)
    print(f"cloud {h}x{w}, x y z rgb, {info['raw_bytes'] / 1e6:.2f} MB raw, "
          f"{info['compressed_bytes'] / 1e6:.2f} MB compressed by {info['compressor']}")
    print(f"{'LZF backend':<12} {'ms/cloud':>9} {'cpu ms':>8} {'reads':>6} {'equal':>6}")
    for r in results:
        if "error" in r:
            print(f"{r['backend']:<12} {r['error']}")
            continue
        print(f"{r['backend']:<12} {r['ms_per_cloud']:>9.1f} {r['cpu_ms_per_cloud']:>8.1f} {r['reads']:>6} "
              f"{str(r['equal']):>6}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cloud": info, "size": [h, w], "results": results}, f, indent=2)
    return results


if __name__ == "__main__":
    main()
