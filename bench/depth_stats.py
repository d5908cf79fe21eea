#!/usr/bin/env python
"""Statistics of depth images, to compare generated depth with a real sensor's:

    python bench/depth_stats.py FOLDER [FOLDER ...] [--max-frames 50]

FOLDER holds real frames (NNNNNN-depth.png, uint16 mm, with camera_params.json: fx, fy,
x_offset, y_offset) or a Tabletop-layout set (scene_*/depth_%05d.png, views 2-6, camera from
scene_description.txt). Per folder it prints the mean over frames of
- invalid: the fraction of pixels without a reading (0);
- left band: the leading columns more than half invalid (likewise right band, top band);
- plane RMS: a RANSAC plane fit to the points (the table, the largest plane), the RMS of
  the residuals within 10 mm of it, in mm, and the median depth of those points;
- shadow runs: runs of invalid pixels along a row between two readings more than 2 cm apart,
  per 1000 rows, split by the side of the nearer reading (left of a foreground object: the
  nearer reading is on the right), with their mean width in pixels at 640 px.
"""
import argparse
import glob
import json
import os
import sys

import cv2
import numpy as np

TOD_CAMERA = {"fx": 579.411, "fy": 579.411, "cx": 320.0, "cy": 240.0}


def find_frames(folder: str) -> list:
    """[(depth path, camera dict {fx, fy, cx, cy})] of a folder."""
    frames = []
    real = sorted(glob.glob(os.path.join(folder, "*-depth.png")))
    if real:
        cam = dict(TOD_CAMERA)
        params = os.path.join(folder, "camera_params.json")
        if os.path.isfile(params):
            with open(params) as fh:
                p = json.load(fh)
            cam = {"fx": p["fx"], "fy": p["fy"], "cx": p["x_offset"], "cy": p["y_offset"]}
        return [(f, cam) for f in real]
    for desc_path in sorted(glob.glob(os.path.join(folder, "**", "scene_description.txt"), recursive=True)):
        with open(desc_path) as fh:
            intr = json.load(fh).get("camera_intrinsics") or TOD_CAMERA
        cam = {k: float(intr[k]) for k in ("fx", "fy", "cx", "cy")}
        d = os.path.dirname(desc_path)
        frames += [(os.path.join(d, f"depth_{v:05d}.png"), cam) for v in range(2, 7)
                   if os.path.isfile(os.path.join(d, f"depth_{v:05d}.png"))]
    if not frames:
        raise SystemExit(f"no depth frames (*-depth.png or scene_*/depth_*.png) in {folder!r}")
    return frames


def band(invalid: np.ndarray) -> int:
    """Leading entries of a 1-D invalid fraction profile above one half."""
    above = invalid > 0.5
    return int(np.argmin(above)) if not above.all() else len(above)


def plane_rms(depth_mm: np.ndarray, cam: dict, rng: np.random.Generator, iters: int = 300) -> tuple:
    """(residual RMS in mm within 10 mm of the RANSAC plane, median depth in m of those points)."""
    v, u = np.nonzero(depth_mm > 0)
    if len(v) < 100:
        return np.nan, np.nan
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    pts = np.stack([(u - cam["cx"]) * z / cam["fx"], (v - cam["cy"]) * z / cam["fy"], z], 1)
    sub = pts[rng.choice(len(pts), min(len(pts), 20000), replace=False)]
    best, best_n = None, -1
    for _ in range(iters):
        a, b, c = sub[rng.choice(len(sub), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs((sub - a) @ n) < 0.01).sum())
        if count > best_n:
            best, best_n = (n, a), count
    n, a = best
    for _ in range(2):  # least-squares refit on the inliers
        inl = sub[np.abs((sub - a) @ n) < 0.01]
        a = inl.mean(0)
        n = np.linalg.svd(inl - a, full_matrices=False)[2][-1]
    r = (pts - a) @ n
    inl = np.abs(r) < 0.01
    return float(np.sqrt(np.mean(r[inl] ** 2)) * 1000.0), float(np.median(pts[inl, 2]))


def shadow_runs(depth_mm: np.ndarray) -> tuple:
    """(runs with the nearer reading on the right, on the left, mean width of each) per row scan."""
    h, w = depth_mm.shape
    left, right = [], []
    for row in depth_mm.astype(np.int64):
        valid = np.flatnonzero(row > 0)
        if len(valid) < 2:
            continue
        gaps = np.flatnonzero(np.diff(valid) > 1)
        for g in gaps:
            a, b = valid[g], valid[g + 1]
            za, zb = row[a], row[b]
            if abs(za - zb) < 20:
                continue
            width = (b - a - 1) * 640.0 / w
            (left if zb < za else right).append(width)  # nearer on the right: a shadow left of an object
    return left, right


def stats(folder: str, max_frames: int) -> dict:
    frames = find_frames(folder)[:max_frames]
    rng = np.random.default_rng(0)
    rows = {k: [] for k in ("invalid", "left", "right", "top", "rms", "z")}
    runs_l, runs_r, nrows = [], [], 0
    for path, cam in frames:
        d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16 or d.ndim != 2:
            raise SystemExit(f"{path!r} is not a single-channel uint16 depth PNG")
        inv = d == 0
        sx = 640.0 / d.shape[1]
        rows["invalid"].append(inv.mean())
        rows["left"].append(band(inv.mean(0)) * sx)
        rows["right"].append(band(inv.mean(0)[::-1]) * sx)
        rows["top"].append(band(inv.mean(1)) * 480.0 / d.shape[0])
        rms, z = plane_rms(d, cam, rng)
        rows["rms"].append(rms)
        rows["z"].append(z)
        a, b = shadow_runs(d)
        runs_l += a
        runs_r += b
        nrows += d.shape[0]
    out = {k: float(np.nanmean(v)) for k, v in rows.items()}
    out.update(frames=len(frames), runs_left=1000.0 * len(runs_l) / nrows, runs_right=1000.0 * len(runs_r) / nrows,
               width_left=float(np.mean(runs_l)) if runs_l else 0.0,
               width_right=float(np.mean(runs_r)) if runs_r else 0.0)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+")
    p.add_argument("--max-frames", type=int, default=50)
    a = p.parse_args(argv)
    print(f"{'folder':>28} | {'frames':>6} | {'invalid':>7} | {'left band':>9} | {'right':>5} | {'top':>4} | "
          f"{'plane RMS mm':>12} | {'at z m':>6} | {'shadow runs L/R per 1000 rows':>29} | {'width L/R px':>12}")
    print("-" * 150)
    for f in a.folders:
        s = stats(f, a.max_frames)
        name = os.path.basename(os.path.normpath(f))[-28:]
        print(f"{name:>28} | {s['frames']:6d} | {s['invalid']:7.3f} | {s['left']:9.1f} | {s['right']:5.1f} | "
              f"{s['top']:4.1f} | {s['rms']:12.2f} | {s['z']:6.2f} | "
              f"{s['runs_left']:14.0f} / {s['runs_right']:<12.0f} | {s['width_left']:5.1f} / {s['width_right']:<5.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
