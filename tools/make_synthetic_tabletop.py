#!/usr/bin/env python
"""Generate synthetic RGB-D tabletop scenes in a dataset's on-disk layout.

    python tools/make_synthetic_tabletop.py --out datasets/synthetic --format tod --scenes 200 --seed 0 \
        --height 240 --width 320

--out is the dataset root: tod writes <out>/training_set (or test_set with --split test),
ocid writes <out>/ARID20/..., osd writes <out>/{image_color,annotation,disparity,pcd},
coco writes <out>/annotations/coco_anns_synthetic_<split>.json and images beside it.
The Tabletop camera (fx = fy = 579.411 at 640 x 480) is scaled to --height/--width unless
--fx/--fy/--cx/--cy are given.

The ray caster (the default) draws 1-20 objects per scene; --generator pybullet takes
--objects MIN MAX with MAX at most 20 (MAX_OBJECTS). OCID scenes hold at most 12 objects and
OSD scenes 15, as the real sets. --generator pybullet uses the physics generator (YCB meshes, primitives and random meshes
dropped on a table with pybullet, RealSense / Kinect v1 cameras, a depth-sensor model; needs
the "sim" extra), e.g. a 240 x 320 training set on 2 processes:

    python tools/make_synthetic_tabletop.py --out datasets/synthetic_sim --format tod --scenes 2000 \
        --generator pybullet --height 240 --width 320 --workers 2
"""
import argparse
import math
import os
import sys
import time

from msm_plugin.scenegen import (FORMATS, GENERATORS, MAX_FRAMES_PER_SEQUENCE, MAX_OBJECTS, Camera, check_objects,
                                 generate_dataset, tabletop_camera)
from msm_plugin.scenegen.physics import CAMERA_CHOICES
from msm_plugin.utils.errors import UserInputError, report_user_errors


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="dataset root folder to write")
    p.add_argument("--format", choices=FORMATS, required=True)
    p.add_argument("--scenes", type=int, required=True, help="number of scenes (OCID: sequences)")
    p.add_argument("--seed", type=int, default=0, help="scene i is drawn from default_rng([seed, i]); >= 0")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--fx", type=float)
    p.add_argument("--fy", type=float)
    p.add_argument("--cx", type=float)
    p.add_argument("--cy", type=float)
    p.add_argument("--split", default=None, help="tod: train|test (default train); coco: json name (default train)")
    p.add_argument("--frames-per-sequence", type=int, default=3,
                   help=f"OCID frames per sequence (1-{MAX_FRAMES_PER_SEQUENCE}): objects are added group by group; "
                   "more frames than objects repeat a view with new sensor noise")
    p.add_argument("--pcd-data", choices=("ascii", "binary", "binary_compressed"), default="binary")
    deg = p.add_mutually_exclusive_group()
    deg.add_argument("--degrade", dest="degrade", action="store_true", default=None,
                     help="sensor-like depth noise and holes (default for ocid, osd)")
    deg.add_argument("--no-degrade", dest="degrade", action="store_false",
                     help="pybullet: turns its sensor model off (on by default)")
    p.add_argument("--generator", choices=GENERATORS, default="raycast")
    p.add_argument("--objects", type=int, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help=f"pybullet: objects dropped per scene (default 1 20; MAX at most {MAX_OBJECTS}; ocid scenes "
                   "hold at most 12, osd 15); the raycast generator draws 1-20 itself")
    p.add_argument("--camera", choices=CAMERA_CHOICES, default=None,
                   help="pybullet: camera model (default mixed: RealSense or Kinect v1 per scene)")
    p.add_argument("--focal-scale", type=float, default=1.0,
                   help="multiplies the camera's focal length (2: the central half of the view)")
    p.add_argument("--workers", type=int, default=1, help="processes writing scenes (same output)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    a = p.parse_args(argv)
    if a.scenes < 1 or a.height < 8 or a.width < 8:
        p.error("--scenes must be >= 1 and --height/--width >= 8")
    if a.seed < 0:
        p.error(f"--seed {a.seed} must be >= 0 (scene i is drawn from numpy.random.default_rng([seed, i]))")
    if a.frames_per_sequence < 1:
        p.error(f"--frames-per-sequence {a.frames_per_sequence} must be >= 1")
    if a.frames_per_sequence > MAX_FRAMES_PER_SEQUENCE:
        p.error(f"--frames-per-sequence {a.frames_per_sequence}: at most {MAX_FRAMES_PER_SEQUENCE} (an OCID frame's "
                "name holds its minute and second in the sequence)")
    if a.objects is not None:
        if not 1 <= a.objects[0] <= a.objects[1]:
            p.error(f"--objects {a.objects[0]} {a.objects[1]}: need 1 <= MIN <= MAX")
        try:
            check_objects(a.objects, "--objects")
        except UserInputError as e:
            p.error(str(e))
    if a.generator == "raycast" and (a.objects is not None or a.camera is not None):
        flag = "--objects" if a.objects is not None else "--camera"
        p.error(f"{flag} is an option of --generator pybullet; the raycast generator draws 1-{MAX_OBJECTS} objects "
                "per scene (ocid 1-12, osd 1-15) and uses the Tabletop camera")
    if not (math.isfinite(a.focal_scale) and a.focal_scale > 0):
        p.error(f"--focal-scale {a.focal_scale:g} must be > 0")
    if a.workers < 1:
        p.error(f"--workers {a.workers} must be >= 1")
    if os.path.exists(a.out) and not os.path.isdir(a.out):
        p.error(f"--out {a.out!r} is a file; give a folder (the dataset root to write)")
    given = any(v is not None for v in (a.fx, a.fy, a.cx, a.cy))
    options = None
    if a.generator == "pybullet":
        options = {"camera": a.camera or "mixed", "focal_scale": a.focal_scale}
        if a.objects is not None:
            options["objects"] = tuple(a.objects)
    with report_user_errors("make_synthetic_tabletop", debug=a.debug):
        intr = None
        if a.generator == "raycast" or given:
            base = tabletop_camera(height=a.height, width=a.width).as_dict()
            given_values = {k: v for k, v in (("fx", a.fx), ("fy", a.fy), ("cx", a.cx), ("cy", a.cy)) if v is not None}
            where = "--fx/--fy/--cx/--cy"
            intr = Camera.from_dict({**base, **given_values, "height": a.height, "width": a.width}, where)
            if a.focal_scale != 1.0:  # the pybullet camera models apply it themselves, fixed intrinsics not
                intr = intr.zoomed(a.focal_scale)
                where = f"{where} with --focal-scale" if given else "--focal-scale"
                if options is not None:
                    options["focal_scale"] = 1.0
            # check_dataset's rule (the mapper's), before anything is written
            intr.check_image(a.height, a.width, where)
        t0 = time.time()
        n = generate_dataset(a.out, fmt=a.format, num_scenes=a.scenes, seed=a.seed, intrinsics=intr,
                             height=a.height, width=a.width, degrade=a.degrade, split=a.split or "train",
                             frames_per_sequence=a.frames_per_sequence, pcd_data=a.pcd_data, progress=True,
                             generator=a.generator, generator_options=options, num_workers=a.workers)
    print(f"wrote {n} images ({a.format}, {a.scenes} scenes, {a.height}x{a.width}) to {a.out} "
          f"in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
