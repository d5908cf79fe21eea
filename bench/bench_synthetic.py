#!/usr/bin/env python
"""Synthetic generator throughput: views per second on one CPU thread, printed as a table.

    python bench/bench_synthetic.py [--views 30] [--height 480 --width 640] [--generator both]

raycast (the default generator): at least 10 views/s at 640 x 480 on one core (render only;
scene sampling included, file writing not). pybullet (the physics generator): at least 2
views/s at 640 x 480, physics included, amortised as in the Tabletop layout (one scene, 7
views), file writing not. Rates per CPU second of this single-threaded process are printed
beside wall-clock rates, so a machine shared with other jobs still gives a meaningful number.
"""
import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from msm_plugin.data.synthetic import Intrinsics, render_view, sample_pose, sample_scene  # noqa: E402


def run(num_views: int, height: int, width: int, *, degrade: bool, max_objects: int) -> tuple:
    """Ray casting: (views per wall-clock second, views per CPU second of this process)."""
    intr = Intrinsics.tabletop(height=height, width=width)
    rng = np.random.default_rng(0)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(num_views):
        scene = sample_scene(rng, max_objects=max_objects)
        pose = sample_pose(rng, scene.focus, azimuth=scene.azimuth)
        render_view(scene, intr, pose, degrade=degrade, rng=rng)
    return num_views / (time.perf_counter() - t0), num_views / (time.process_time() - c0)


def run_physics(num_views: int, height: int, width: int, *, degrade: bool, max_objects: int,
                views_per_scene: int = 7) -> tuple:
    """The physics generator, ``views_per_scene`` views of each settled scene."""
    from msm_plugin.data.sim import PhysicsSource

    source = PhysicsSource(objects=(1, max_objects))
    base = Intrinsics.tabletop(height=height, width=width)
    rng = np.random.default_rng(0)
    done = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while done < num_views:
        scene = source.scene(rng)
        intr = source.intrinsics(scene, base)
        for _ in range(min(views_per_scene, num_views - done)):
            source.render(scene, intr, source.pose(rng, scene), degrade=degrade, rng=rng)
            done += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    source.close()
    return num_views / wall, num_views / cpu


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--views", type=int, default=30)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--generator", choices=("raycast", "pybullet", "both"), default="both")
    a = p.parse_args()
    cv2.setNumThreads(1)
    rows = []
    if a.generator in ("raycast", "both"):
        run(2, a.height, a.width, degrade=False, max_objects=5)  # warm-up
        for degrade in (False, True):
            for max_obj in (5, 20):
                wall, cpu = run(a.views, a.height, a.width, degrade=degrade, max_objects=max_obj)
                rows.append(("raycast", f"{a.height}x{a.width}", f"1..{max_obj}", "yes" if degrade else "no",
                             wall, cpu))
    if a.generator in ("pybullet", "both"):
        from msm_plugin.data.sim import assets

        for name in assets.ycb_names():  # warm-up: each process simplifies the meshes once
            assets.ycb_mesh(name)
        for degrade, max_obj in ((True, 5), (True, 20), (False, 20)):
            wall, cpu = run_physics(a.views, a.height, a.width, degrade=degrade, max_objects=max_obj)
            rows.append(("pybullet", f"{a.height}x{a.width}", f"1..{max_obj}", "yes" if degrade else "no", wall, cpu))
    # CPU-second rates are what one dedicated core gives; wall rates also count other load.
    print(f"{'generator':>9} | {'size':>9} | {'objects':>7} | {'degrade':>7} | {'views/s (wall)':>14} | "
          f"{'views/s (CPU)':>13}")
    print("-" * 76)
    for gen, size, obj, deg, wall, cpu in rows:
        print(f"{gen:>9} | {size:>9} | {obj:>7} | {deg:>7} | {wall:14.1f} | {cpu:13.1f}")


if __name__ == "__main__":
    main()
