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

from msm_plugin.scenegen import make_source, tabletop_camera  # noqa: E402


def run(generator: str, num_views: int, height: int, width: int, *, degrade: bool, max_objects: int,
        views_per_scene: int) -> tuple:
    """(views per wall-clock second, views per CPU second of this process) of a scene source,
    ``views_per_scene`` views of each scene."""
    options = {"objects": (1, max_objects)} if generator == "pybullet" else {}
    source = make_source(generator, **options)
    base = tabletop_camera(height=height, width=width)
    rng = np.random.default_rng(0)
    done = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while done < num_views:
        scene = source.scene(rng, max_objects=max_objects)
        camera = source.camera(scene, base)
        for _ in range(min(views_per_scene, num_views - done)):
            source.render(scene, camera, source.pose(rng, scene), degrade=degrade, rng=rng)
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
        run("raycast", 2, a.height, a.width, degrade=False, max_objects=5, views_per_scene=1)  # warm-up
        for degrade in (False, True):
            for max_obj in (5, 20):
                wall, cpu = run("raycast", a.views, a.height, a.width, degrade=degrade, max_objects=max_obj,
                                views_per_scene=1)
                rows.append(("raycast", f"{a.height}x{a.width}", f"1..{max_obj}", "yes" if degrade else "no",
                             wall, cpu))
    if a.generator in ("pybullet", "both"):
        from msm_plugin.scenegen.physics import assets

        for name in assets.ycb_names():  # warm-up: each process simplifies the meshes once
            assets.ycb_mesh(name)
        for degrade, max_obj in ((True, 5), (True, 20), (False, 20)):
            wall, cpu = run("pybullet", a.views, a.height, a.width, degrade=degrade, max_objects=max_obj,
                            views_per_scene=7)
            rows.append(("pybullet", f"{a.height}x{a.width}", f"1..{max_obj}", "yes" if degrade else "no", wall, cpu))
    # CPU-second rates are what one dedicated core gives; wall rates also count other load.
    print(f"{'generator':>9} | {'size':>9} | {'objects':>7} | {'degrade':>7} | {'views/s (wall)':>14} | "
          f"{'views/s (CPU)':>13}")
    print("-" * 76)
    for gen, size, obj, deg, wall, cpu in rows:
        print(f"{gen:>9} | {size:>9} | {obj:>7} | {deg:>7} | {wall:14.1f} | {cpu:13.1f}")


if __name__ == "__main__":
    main()
