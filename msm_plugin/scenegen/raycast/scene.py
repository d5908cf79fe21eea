"""Random tabletop scenes of the ray caster: a table on a floor (sometimes a wall), 1-20
primitive objects that rest on it, touch, stack and occlude each other. Sampling only;
rendering is in render.py."""
from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from typing import List, Optional

import cv2
import numpy as np

from ..appearance import PATTERNS, Appearance
from .primitives import FAMILIES

TEXTURES = PATTERNS


@dataclass
class SceneObject:
    """A primitive: canonical shape scaled by ``scale`` (3,), rotated by ``rotation`` (3, 3)
    (columns = local axes in world), centred at ``center`` (3,) world metres."""

    family: str
    center: np.ndarray
    rotation: np.ndarray
    scale: np.ndarray
    appearance: Appearance
    inner: float = 0.8  # bowls: inner radius as a fraction of the outer

    def bounding_radius(self) -> float:
        return float(np.linalg.norm(self.scale))

    def describe(self) -> dict:
        return {"family": self.family, "center": self.center.round(5).tolist(),
                "rotation": self.rotation.round(6).tolist(), "scale": self.scale.round(5).tolist(),
                "color": self.appearance.color1.round(1).tolist(), "texture": self.appearance.texture}


@dataclass
class Table:
    half_size: np.ndarray  # (hx, hy) metres; the top is the plane z = 0
    thickness: float
    height: float  # from floor to top
    appearance: Appearance


@dataclass
class Scene:
    """Everything that does not depend on the camera. World z is up; the support (table top,
    or the floor in floor scenes) is the plane z = 0."""

    floor_z: float
    floor: Appearance
    table: Optional[Table]
    wall: Optional[dict]  # {"normal": (3,), "offset": float, "appearance": Appearance}
    objects: List[SceneObject]
    focus: np.ndarray  # (3,) centre of the object cluster
    azimuth: float  # main viewing direction (radians); the wall is on the far side
    light_dir: np.ndarray  # (3,) unit vector towards the light, world
    ambient: float
    noise_texture: np.ndarray = field(repr=False, default=None)

    def describe(self) -> dict:
        return {
            "floor_z": self.floor_z,
            "table": None if self.table is None else {
                "half_size": self.table.half_size.round(4).tolist(), "height": round(self.table.height, 4),
                "color": self.table.appearance.color1.round(1).tolist(), "texture": self.table.appearance.texture},
            "wall": None if self.wall is None else {"normal": np.round(self.wall["normal"], 5).tolist(),
                                                    "offset": round(self.wall["offset"], 4)},
            "object_descriptions": [o.describe() for o in self.objects],
        }


def _rand_color(rng, hue=None, sat=(0.4, 1.0), val=(0.35, 1.0)) -> np.ndarray:
    h = rng.uniform() if hue is None else hue
    return np.array(colorsys.hsv_to_rgb(h % 1.0, rng.uniform(*sat), rng.uniform(*val))) * 255.0


def _appearance(rng, base: np.ndarray, textures=TEXTURES, gloss_p=0.3) -> Appearance:
    tex = textures[rng.integers(len(textures))]
    second = np.clip(base * rng.uniform(0.5, 0.85) + rng.normal(0, 12, 3), 0, 255)
    gloss = rng.uniform(0.3, 1.0) if rng.uniform() < gloss_p else 0.0
    return Appearance(tex, color1=base, color2=second, frequency=float(rng.uniform(4, 30)),
                      gloss=float(gloss))


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_ROT_X90 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _sample_shape(rng, family: str):
    """Returns (scale, tilt rotation, half height when resting, footprint radius, flat top?)."""
    tilt = np.eye(3)
    if family == "box":
        if rng.uniform() < 0.25:  # thin: books, boards
            s = np.array([rng.uniform(0.04, 0.12), rng.uniform(0.03, 0.09), rng.uniform(0.006, 0.015)])
        else:
            s = np.array([rng.uniform(0.02, 0.09), rng.uniform(0.02, 0.07), rng.uniform(0.02, 0.11)])
        return s, tilt, s[2], float(np.hypot(s[0], s[1])), True
    if family == "cylinder":
        if rng.uniform() < 0.2:  # plates and lids
            r = rng.uniform(0.05, 0.11)
            s = np.array([r, r, rng.uniform(0.004, 0.01)])
            return s, tilt, s[2], r, True
        r = rng.uniform(0.02, 0.055)
        s = np.array([r, r, rng.uniform(0.03, 0.11)])
        if rng.uniform() < 0.3:  # lying on its side
            return s, _ROT_X90, r, float(np.hypot(r, s[2])), False
        return s, tilt, s[2], r, True
    if family == "ellipsoid":
        s = np.array([rng.uniform(0.025, 0.07), rng.uniform(0.025, 0.07), rng.uniform(0.02, 0.07)])
        return s, tilt, s[2], float(max(s[0], s[1])), False
    if family == "cone":
        r = rng.uniform(0.03, 0.07)
        s = np.array([r, r, rng.uniform(0.03, 0.09)])
        return s, tilt, s[2], r, False
    r = rng.uniform(0.05, 0.1)  # bowl
    s = np.array([r, r, r * rng.uniform(0.45, 0.8)])
    return s, tilt, s[2], r, False


def sample_scene(
    rng: np.random.Generator,
    *,
    num_objects: Optional[int] = None,
    max_objects: int = 20,
    on_floor: bool = False,
    wall_prob: float = 0.5,
    cluster_radius: float = 0.3,
) -> Scene:
    """Sample a scene. ``on_floor``: no table, objects stand on the floor (OCID "floor" scenes).

    Args:
        num_objects: exact count, or None for uniform in 1..max_objects. Some may be dropped
            when there is no free space (at least one is always placed).
    """
    n = int(num_objects) if num_objects is not None else int(rng.integers(1, max_objects + 1))
    table = None
    if on_floor:
        floor_z = 0.0
    else:
        height = rng.uniform(0.6, 0.8)
        floor_z = -height
        top = _rand_color(rng, sat=(0.0, 0.6), val=(0.3, 0.95))
        table = Table(np.array([rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.8)]), rng.uniform(0.025, 0.05),
                      height, _appearance(rng, top, textures=("solid", "stripes", "noise", "checker"), gloss_p=0.2))
    floor = _appearance(rng, _rand_color(rng, sat=(0.0, 0.5), val=(0.2, 0.8)), gloss_p=0.0)
    azimuth = rng.uniform(0, 2 * np.pi)
    wall = None
    if rng.uniform() < wall_prob:
        normal = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])  # faces the camera side
        wall = {"normal": normal, "offset": -rng.uniform(0.9, 1.8),
                "appearance": _appearance(rng, _rand_color(rng, sat=(0.0, 0.3), val=(0.5, 0.95)),
                                          textures=("solid", "noise"), gloss_p=0.0)}
    limit = np.array([0.9, 0.9]) if table is None else table.half_size - 0.05
    focus_xy = np.clip(rng.uniform(-0.15, 0.15, 2), -limit + cluster_radius * 0.5, limit - cluster_radius * 0.5)
    hue0 = rng.uniform()
    placed: List[SceneObject] = []
    ground: list = []  # (x, y, footprint radius, index, flat top, top z)
    stacked: set = set()
    for k in range(n * 3):
        if len(placed) >= n:
            break
        family = FAMILIES[rng.integers(len(FAMILIES))]
        scale, tilt, half_h, radius, flat = _sample_shape(rng, family)
        yaw = rng.uniform(0, 2 * np.pi)
        rot = _rot_z(yaw) @ tilt
        mode = rng.uniform()
        xy, base = None, 0.0
        supports = [g for g in ground if g[4] and g[3] not in stacked and g[2] > radius * 0.8]
        if mode < 0.2 and supports:
            g = supports[rng.integers(len(supports))]
            xy = np.array(g[:2]) + rng.uniform(-0.3, 0.3, 2) * max(g[2] - radius, 0.0)
            base = g[5]
            stacked.add(g[3])
        else:
            for _ in range(25):
                if mode < 0.6 and ground:
                    g = ground[rng.integers(len(ground))]
                    ang = rng.uniform(0, 2 * np.pi)
                    cand = np.array(g[:2]) + (g[2] + radius + rng.uniform(0.0, 0.01)) * np.array([np.cos(ang), np.sin(ang)])
                else:
                    cand = focus_xy + rng.uniform(-cluster_radius, cluster_radius, 2)
                if np.any(np.abs(cand) > limit):
                    continue
                if all(np.hypot(cand[0] - g[0], cand[1] - g[1]) >= g[2] + radius for g in ground):
                    xy = cand
                    break
        if xy is None:
            continue
        idx = len(placed)
        center = np.array([xy[0], xy[1], base + half_h])
        if family == "bowl":
            center[2] = base + scale[2]  # canonical bowl spans z in [-1, 0]
        hue = hue0 + idx * 0.618034  # golden-ratio hues keep neighbours' colours distinct
        app = _appearance(rng, _rand_color(rng, hue=hue + rng.uniform(-0.04, 0.04)))
        placed.append(SceneObject(family, center, rot, scale, app, inner=float(rng.uniform(0.75, 0.9))))
        if base == 0.0:
            ground.append((xy[0], xy[1], radius, idx, flat, center[2] + half_h if family != "bowl" else 0.0))
    focus = np.array([focus_xy[0], focus_xy[1], 0.0])
    el, az = np.deg2rad(rng.uniform(35, 80)), azimuth + rng.uniform(-1.5, 1.5)
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    noise = cv2.resize(rng.uniform(0, 1, (16, 16)).astype(np.float32), (128, 128), interpolation=cv2.INTER_CUBIC)
    return Scene(floor_z, floor, table, wall, placed, focus, float(azimuth), light,
                 float(rng.uniform(0.25, 0.5)), np.clip(noise, 0, 1))
