"""A hand-made depth scene for the geometry tests: a tilted table (a finite rectangle on a plane),
boxes standing on it and, optionally, a floor below, ray-cast exactly through a pinhole camera
with fx != fy and cx != cy."""
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

CAMERA = {"fx": 150.0, "fy": 140.0, "cx": 81.3, "cy": 57.6}


@dataclass
class Scene:
    xyz: np.ndarray     # (H, W, 3) float32 metres, 0 where nothing is hit
    label: np.ndarray   # (H, W) int64: 0 background (table, floor, nothing), 1..K the boxes
    surface: np.ndarray  # (H, W) int64: 0 nothing, 1 table, 2 floor, 3 + k box k
    normal: np.ndarray  # (3,) table normal, towards the camera
    offset: float       # table plane offset: normal . p + offset = 0
    origin: np.ndarray  # (3,) table centre
    axes: np.ndarray    # (2, 3) table in-plane axes


def _frame(tilt_deg: float):
    """Table normal (towards the camera, which looks along +z with y down) and in-plane axes."""
    t = np.deg2rad(tilt_deg)
    normal = np.array([0.0, -np.cos(t), -np.sin(t)])  # up is -y; tilted towards the camera
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(normal, e1)
    return normal, np.stack([e1, e2])


def make_scene(*, height: int = 120, width: int = 160, tilt_deg: float = 50.0, distance: float = 0.9,
               table_half: Tuple[float, float] = (0.35, 0.3),
               boxes: Sequence[Tuple[float, float, float, float, float]] = ((-0.12, 0.0, 0.05, 0.04, 0.08),
                                                                           (0.12, 0.05, 0.04, 0.06, 0.05)),
               floor_drop: Optional[float] = None, noise: float = 0.0, seed: int = 0,
               camera: dict = CAMERA) -> Scene:
    """Ray-cast the scene. ``boxes``: (u, v, half u, half v, height) in table coordinates, metres;
    ``floor_drop``: a floor parallel to the table this far below it (None: no floor);
    ``noise``: Gaussian depth noise, metres (seeded)."""
    normal, axes = _frame(tilt_deg)
    # the table centre lies straight ahead of the camera (along +z)
    origin = np.array([0.0, 0.0, distance])
    offset = -float(normal @ origin)
    u = np.arange(width)[None, :]
    v = np.arange(height)[:, None]
    rays = np.stack(np.broadcast_arrays((u - camera["cx"]) / camera["fx"], (v - camera["cy"]) / camera["fy"],
                                        np.ones((height, width))), axis=-1)  # (H, W, 3), z = 1: t is depth
    # rays in table coordinates: p = t * ray, q = (p - origin) @ [e1, e2, n]
    basis = np.concatenate([axes, normal[None]], axis=0)  # (3, 3)
    o = -origin @ basis.T  # camera position in table coordinates
    d = rays @ basis.T
    best = np.full((height, width), np.inf)
    surface = np.zeros((height, width), np.int64)

    def hit_plane(level, half, kind):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (level - o[2]) / d[..., 2]
        q = o + t[..., None] * d
        inside = (t > 0) & np.isfinite(t)
        if half is not None:
            inside &= (np.abs(q[..., 0]) <= half[0]) & (np.abs(q[..., 1]) <= half[1])
        closer = inside & (t < best)
        best[closer] = t[closer]
        surface[closer] = kind

    hit_plane(0.0, table_half, 1)
    if floor_drop is not None:
        hit_plane(-floor_drop, None, 2)
    for k, (bu, bv, hu, hv, bh) in enumerate(boxes):
        lo = np.array([bu - hu, bv - hv, 0.0])
        hi = np.array([bu + hu, bv + hv, bh])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d
            t2 = (hi - o) / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
        inside = (t_near <= t_far) & (t_near > 0)
        closer = inside & (t_near < best)
        best[closer] = t_near[closer]
        surface[closer] = 3 + k
    depth = np.where(np.isfinite(best), best, 0.0)
    if noise:
        depth = np.where(depth > 0, depth + np.random.default_rng(seed).normal(0, noise, depth.shape), 0.0)
    xyz = (rays * depth[..., None]).astype(np.float32)
    label = np.where(surface >= 3, surface - 2, 0)
    return Scene(xyz=xyz, label=label, surface=surface, normal=normal, offset=offset, origin=origin, axes=axes)


# the pinhole camera of the numpy-drawn frames below (120 x 160)
RAMP_CAMERA = {"fx": 154.0, "fy": 154.0, "cx": 80.0, "cy": 60.0}


def _back_project(z: np.ndarray, camera: dict) -> np.ndarray:
    v, u = np.mgrid[0:z.shape[0], 0:z.shape[1]].astype(np.float64)
    return np.stack([(u - camera["cx"]) * z / camera["fx"], (v - camera["cy"]) * z / camera["fy"], z],
                    -1).astype(np.float32)


def ramp_table_scene(*, height: int = 120, width: int = 160, near: float = 0.6, far: float = 1.6,
                     box_height: float = 0.1, camera: dict = RAMP_CAMERA) -> Tuple[np.ndarray, np.ndarray]:
    """Four boxes on a tilted table drawn with numpy, as a user trying the tools would: the
    table's depth a linear ramp over the rows (``far`` at the top, ``near`` at the bottom),
    each box a rectangle ``box_height`` nearer than the table at its bottom edge, depth in
    whole millimetres. A depth linear in the rows is no plane in 3-D: the table bends, and a
    plane fits one band of it. Returns xyz (H, W, 3) float32 metres (``camera``) and the
    boxes' label map (H, W) int64, ids 1..4."""
    rows = np.arange(height, dtype=np.float64)[:, None]
    z = np.broadcast_to(far + (near - far) * rows / (height - 1), (height, width)).copy()
    label = np.zeros((height, width), np.int64)
    bh, bw = height // 6, 3 * width // 16
    for k, (y0, x0) in enumerate(((height // 4, width // 8), (height // 4, 11 * width // 16),
                                  (5 * height // 8, width // 8), (5 * height // 8, 11 * width // 16)), start=1):
        label[y0:y0 + bh, x0:x0 + bw] = k
        z[y0:y0 + bh, x0:x0 + bw] = z[y0 + bh - 1, x0] - box_height
    return _back_project(np.round(z * 1000) / 1000, camera), label


def face_scene(*, height: int = 120, width: int = 160, distance: float = 0.35,
               camera: dict = RAMP_CAMERA) -> Tuple[np.ndarray, np.ndarray]:
    """A close-up of one box: its flat face, slightly tilted, fills the frame. Returns xyz
    (H, W, 3) float32 metres and the label map (H, W) int64 of the one object (the face)."""
    rows = np.arange(height, dtype=np.float64)[:, None]
    z = np.broadcast_to(distance + 0.0005 * (rows - height / 2), (height, width))
    return _back_project(np.round(z * 1000) / 1000, camera), np.ones((height, width), np.int64)


def fold_scene(*, fold_deg: float = 45.0, height: int = 120, width: int = 160, focal: float = 200.0,
               distance: float = 1.0, base: float = 0.03, half: Tuple[float, float] = (0.1, 0.08)
               ) -> Tuple[np.ndarray, np.ndarray]:
    """A roof-shaped object on a table seen straight from above: two flat faces meeting at a
    ridge along the image's columns, their normals ``fold_deg`` apart, the eaves ``base``
    metres over the table (a plane ``distance`` away, filling the frame). Ray-cast exactly
    (camera: ``focal`` pixels, centred). Returns xyz (H, W, 3) float32 and the label map
    (H, W) int64 with the faces apart: 1 left of the ridge, 2 right of it."""
    k = np.tan(np.radians(fold_deg / 2))  # each face's slope
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    a, b = (u - (width - 1) / 2) / focal, (v - (height - 1) / 2) / focal  # rays (a, b, 1)
    t_roof = (distance - base - k * half[0]) / (1 - k * np.abs(a))
    roof = (np.abs(a * t_roof) <= half[0]) & (np.abs(b * t_roof) <= half[1])
    z = np.where(roof, t_roof, distance)
    xyz = np.stack([a * z, b * z, z], -1).astype(np.float32)
    label = np.where(roof, np.where(a < 0, 1, 2), 0).astype(np.int64)
    return xyz, label
