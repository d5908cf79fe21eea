"""Things in view that are not objects: a wall with fixtures beside the table, keyboards,
boards and paper sheets lying on it, a robot arm reaching over the objects.

The labelling rule (the same in every scene that has them): a distractor is background
(label 0, like the walls and the furniture). A picking task does not count a keyboard, a
cutting board, a sheet of paper, a radiator or the robot itself among the objects on the
table, and real frames labelled from object poses leave them unlabelled; a segmenter that
finds them loses precision, as it does on those frames. (Scenes with distractors should not
also draw the generator's own labelled paper sheets: SceneOptions.flat_kinds.)

World z is up, the table top is z = 0; ``azimuth`` is the direction the cameras look from.
"""
from __future__ import annotations

from dataclasses import replace
from typing import List, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from . import assets
from .textures import random_appearance

DISTRACTORS = ("wall", "keyboard", "board", "paper", "arm")
# what the arm keeps above the tallest object under it (it has no collision shape)
ARM_CLEARANCE = 0.08


def _yaw(theta: float) -> np.ndarray:
    return Rotation.from_euler("z", theta).as_matrix()


def check_distractors(kinds: Sequence[str]) -> Tuple[str, ...]:
    """``kinds`` as a tuple; ValueError naming a kind not in DISTRACTORS."""
    kinds = tuple(kinds)
    bad = [k for k in kinds if k not in DISTRACTORS]
    if bad:
        raise ValueError(f"unknown distractor {bad[0]!r}; expected some of {DISTRACTORS}")
    return kinds


def _free_spot(rng: np.random.Generator, limit: np.ndarray, half: np.ndarray, focus_xy: np.ndarray,
               keep_out: float, taken: List[tuple]) -> np.ndarray:
    """A centre (2,) on the table for a footprint of ``half`` (2,) half sizes (any yaw: its
    circumradius counts), at least ``keep_out`` from the objects' focus and clear of ``taken``
    (centre, radius) footprints; the farthest candidate of 20 when none is free."""
    r = float(np.linalg.norm(half))
    best, best_score = None, -np.inf
    for _ in range(20):
        room = np.maximum(limit - r * 0.7, 0.0)
        xy = rng.uniform(-1, 1, 2) * room
        score = min([np.linalg.norm(xy - focus_xy) - keep_out - r] +
                    [np.linalg.norm(xy - c) - cr - r for c, cr in taken])
        if score >= 0:
            return xy
        if score > best_score:
            best, best_score = xy, score
    return best


def add_table_distractors(world, rng: np.random.Generator, kinds: Sequence[str], *, limit: np.ndarray,
                          focus_xy: np.ndarray, spread: float) -> Tuple[list, list]:
    """Keyboards, boards and paper sheets lying on the table (static, colliding: objects may
    come to rest on paper); returns (bodies, their world AABBs as (lo (3,), hi (3,))) so that
    objects are dropped above them."""
    bodies, aabbs, taken = [], [], []

    def put(mesh, pos, yaw, app):
        rot = _yaw(yaw)
        b = world.static_body(mesh, label=0, position=pos, rotation=rot, appearance=app)
        ext = np.abs(rot) @ mesh.half_extents
        bodies.append(b)
        aabbs.append((np.asarray(pos) - ext, np.asarray(pos) + ext))
        return b

    if "keyboard" in kinds:
        # a keyboard: a base 2 cm high with 5 rows of keys (1.6 cm, 0.3 cm apart) standing 7 mm
        # above it; away from the objects, roughly facing the cameras
        hx, hy, base_h = rng.uniform(0.2, 0.23), rng.uniform(0.065, 0.08), rng.uniform(0.012, 0.02)
        xy = _free_spot(rng, limit, np.array([hx, hy]), focus_xy, spread + 0.08, taken)
        taken.append((xy, float(np.hypot(hx, hy))))
        yaw = rng.uniform(-0.4, 0.4)
        dark = rng.uniform() < 0.6
        shell = random_appearance(rng, period=(0.05, 0.2), gloss_p=0.1, dark_p=1.0 if dark else 0.0,
                                  kinds=("solid", "noise"))
        put(assets.box(hx, hy, base_h / 2, "keyboard"), (xy[0], xy[1], base_h / 2), yaw, shell)
        keys = random_appearance(rng, period=(0.01, 0.03), gloss_p=0.0, dark_p=0.5 if dark else 0.0,
                                 kinds=("solid", "text"))
        pitch = 0.019  # keys 1.6 cm square, 3 mm apart, in 5 rows across the keyboard's depth
        row = (2 * hy - 0.02) / 5
        key = assets.box(0.008, min(0.008, row / 2 - 0.0015), 0.0035, "keyboard_key")
        rot = _yaw(yaw)
        for r in range(5):
            for c in range(int((2 * hx - 0.02) // pitch)):
                local = np.array([-hx + 0.01 + (c + 0.5) * pitch, -hy + 0.01 + (r + 0.5) * row, 0.0])
                pos = np.r_[xy, base_h + 0.0035] + rot @ local
                bodies.append(world.static_body(key, label=0, position=pos, rotation=rot, appearance=keys))
        aabbs[-1] = (aabbs[-1][0], aabbs[-1][1] + np.array([0, 0, 0.007]))
    if "board" in kinds:
        # a cutting board, clipboard or tray lying flat, 8-20 mm thick
        hx, hy, hz = rng.uniform(0.12, 0.22), rng.uniform(0.09, 0.16), rng.uniform(0.004, 0.01)
        xy = _free_spot(rng, limit, np.array([hx, hy]), focus_xy, spread + 0.05, taken)
        taken.append((xy, float(np.hypot(hx, hy))))
        app = random_appearance(rng, period=(0.1, 0.4), gloss_p=0.2, dark_p=0.1)
        put(assets.box(hx, hy, hz, "board"), (xy[0], xy[1], hz), rng.uniform(0, np.pi), app)
    if "paper" in kinds:
        # 1-3 sheets (A4, letter, notes) 0.4-1 mm thick, near or under the objects
        for _ in range(int(rng.integers(1, 4))):
            if rng.uniform() < 0.7:
                hx, hy = (0.105, 0.1485) if rng.uniform() < 0.7 else (0.108, 0.1397)
            else:
                hx = hy = rng.uniform(0.035, 0.05)
            hz = rng.uniform(0.0002, 0.0005)
            ang = rng.uniform(0, 2 * np.pi)
            xy = np.clip(focus_xy + rng.uniform(0, spread + 0.15) * np.array([np.cos(ang), np.sin(ang)]),
                         -limit + 0.05, limit - 0.05)
            app = random_appearance(rng, period=(0.1, 0.3), gloss_p=0.0, dark_p=0.0, kinds=("text", "solid", "print"))
            put(assets.box(hx, hy, hz, "paper_sheet"), (xy[0], xy[1], hz), rng.uniform(0, np.pi), app)
    return bodies, aabbs


def add_wall(world, rng: np.random.Generator, *, half: np.ndarray, floor_z: float, azimuth: float) -> list:
    """A wall along the table's edge farthest from the cameras (0-8 cm behind it), with
    fixtures: a ribbed radiator whose top is 10 cm below to 25 cm above the table top, beside
    or behind the table, 1-3 sockets or switches, and a shelf or a pipe half of the time."""
    cam = np.array([np.cos(azimuth), np.sin(azimuth)])
    normals = [np.array(n, float) for n in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    n = max(normals, key=lambda v: float(v @ -cam))  # the edge facing away from the cameras
    along = np.array([-n[1], n[0]])
    edge = float(half[0] if n[0] else half[1])
    span = float(half[1] if n[0] else half[0])
    face = edge + rng.uniform(0.0, 0.08)  # the wall's face, from the table's centre along n
    yaw = float(np.arctan2(-n[0], n[1]))  # local y along n, local x along the wall
    rot = _yaw(yaw)
    bodies = []
    wall_app = random_appearance(rng, period=(0.3, 2.0), gloss_p=0.0, dark_p=0.0, kinds=("solid", "noise", "patches"))

    def put(mesh, u, depth_half, z, app, rotation=None):
        """A body whose back touches the wall's face, at ``u`` along it and height z."""
        pos = np.r_[n * (face - depth_half) + along * u, z]
        b = world.static_body(mesh, label=0, position=pos, rotation=rot if rotation is None else rotation,
                              appearance=app)
        bodies.append(b)
        return b

    height = 1.2
    pos = np.r_[n * (face + 0.01), floor_z + height]
    bodies.append(world.static_body(assets.box(max(1.6, span + 1.0), 0.01, height, "wall"), label=0, position=pos,
                                    rotation=rot, appearance=wall_app))
    # a radiator: a back plate and vertical fins, 6-10 cm deep
    rad_w, rad_h = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.35)
    top = rng.uniform(-0.1, 0.25)
    depth = rng.uniform(0.03, 0.05)
    u0 = rng.choice([-1, 1]) * rng.uniform(0.0, span + rad_w * 0.6)
    rad_app = random_appearance(rng, period=(0.2, 0.8), gloss_p=0.4, dark_p=0.0, kinds=("solid",))
    zc = top - rad_h
    put(assets.box(rad_w, 0.008, rad_h, "radiator"), u0, 0.008, zc, rad_app)
    fins = int(rad_w * 2 / 0.05)
    for k in range(fins):
        u = u0 - rad_w + (k + 0.5) * 2 * rad_w / fins
        put(assets.box(0.008, depth, rad_h * 0.95, "radiator_fin"), u, depth + 0.016, zc, rad_app)
    # sockets and switches: 8 x 8 cm plates 1-2 cm deep, 5-30 cm above the table
    sock_app = random_appearance(rng, period=(0.05, 0.2), gloss_p=0.3, dark_p=0.1, kinds=("solid",))
    for _ in range(int(rng.integers(1, 4))):
        d = rng.uniform(0.005, 0.01)
        put(assets.box(0.04, d, 0.04, "socket"), rng.uniform(-span - 0.3, span + 0.3), d, rng.uniform(0.05, 0.3),
            sock_app)
    if rng.uniform() < 0.5:  # a shelf 30-50 cm above the table
        d = rng.uniform(0.07, 0.12)
        put(assets.box(rng.uniform(0.2, 0.4), d, 0.01, "shelf"), rng.uniform(-span, span), d, rng.uniform(0.3, 0.5),
            random_appearance(rng, period=(0.1, 0.5), gloss_p=0.1, dark_p=0.05))
    else:  # a pipe along the wall, 5-40 cm above the table
        r = rng.uniform(0.01, 0.025)
        pipe = assets.lying(assets.cylinder(r, max(1.2, 2 * span + 0.6)), "pipe")  # its axis along local x
        put(pipe, 0.0, r + 0.01, rng.uniform(0.05, 0.4),
            random_appearance(rng, period=(0.1, 0.5), gloss_p=0.5, dark_p=0.05, kinds=("solid",)))
    return bodies


def _link(world, a: np.ndarray, b: np.ndarray, radius: float, app, name: str):
    """A visual-only cylinder from point a to point b."""
    d = b - a
    length = float(np.linalg.norm(d))
    rot, _ = Rotation.align_vectors([d / length], [[0.0, 0.0, 1.0]])
    mesh = replace(assets.cylinder(radius, length, segments=16), name=name)
    return world.static_body(mesh, label=0, position=(a + b) / 2, rotation=rot.as_matrix(), appearance=app,
                             collide=False)


def add_arm(world, rng: np.random.Generator, *, limit: np.ndarray, focus_xy: np.ndarray, azimuth: float,
            top: float) -> list:
    """A robot arm (visual only, no collision) on the table beside the objects: a base, an
    upper arm and a forearm reaching to the edge of the objects (its wrist 10-20 cm from their
    centre, ``ARM_CLEARANCE`` and more above ``top``, the highest object point), and a
    two-finger gripper pointing down."""
    side = rng.choice([-1, 1])
    cam = np.array([np.cos(azimuth), np.sin(azimuth)])
    lateral = np.array([-cam[1], cam[0]]) * side
    base_xy = np.clip(focus_xy + lateral * rng.uniform(0.3, 0.45) - cam * rng.uniform(0.0, 0.15), -limit, limit)
    grey = rng.uniform() < 0.6
    app = random_appearance(rng, period=(0.2, 0.6), gloss_p=0.5, dark_p=0.0 if grey else 0.5, kinds=("solid",))
    base = replace(assets.cylinder(rng.uniform(0.06, 0.08), 0.1), name="arm_base")
    bodies = [world.static_body(base, label=0, position=(base_xy[0], base_xy[1], 0.05), rotation=np.eye(3),
                                appearance=app, collide=False)]
    shoulder = np.r_[base_xy, 0.1 + rng.uniform(0.05, 0.1)]
    # the wrist above the edge of the objects on the base's side, as when it reaches for one
    wrist_xy = focus_xy + lateral * rng.uniform(0.1, 0.2) + rng.uniform(-0.04, 0.04, 2)
    wrist = np.r_[wrist_xy, max(top, 0.0) + ARM_CLEARANCE + rng.uniform(0.06, 0.12)]
    mid = (shoulder + wrist) / 2
    elbow = mid + np.r_[0.0, 0.0, rng.uniform(0.15, 0.3)]
    bodies.append(_link(world, np.r_[base_xy, 0.1], shoulder, 0.05, app, "arm_link"))
    bodies.append(_link(world, shoulder, elbow, rng.uniform(0.04, 0.05), app, "arm_link"))
    bodies.append(_link(world, elbow, wrist, rng.uniform(0.035, 0.045), app, "arm_link"))
    grip = random_appearance(rng, period=(0.05, 0.2), gloss_p=0.3, dark_p=0.3, kinds=("solid",))
    hand_z = wrist[2] - 0.03
    yaw = rng.uniform(0, np.pi)
    rot = _yaw(yaw)
    bodies.append(world.static_body(assets.box(0.045, 0.02, 0.03, "gripper"), label=0,
                                    position=(wrist[0], wrist[1], hand_z), rotation=rot, appearance=grip,
                                    collide=False))
    opening = rng.uniform(0.02, 0.04)
    for s in (-1, 1):
        off = rot @ np.array([s * opening, 0.0, 0.0])
        bodies.append(world.static_body(assets.box(0.006, 0.012, 0.025, "gripper_finger"), label=0,
                                        position=(wrist[0] + off[0], wrist[1] + off[1], hand_z - 0.055),
                                        rotation=rot, appearance=grip, collide=False))
    return bodies
