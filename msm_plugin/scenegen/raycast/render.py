"""Ray-cast rendering of a Scene: exact depth, z-buffered instance labels, shaded RGB.

Each surface is intersected only over the pixel box its bounding sphere projects to; the
nearest hit per pixel wins (z-buffer), so occlusion and labels are exact.
"""
from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

from ...structures import Camera
from ..appearance import pattern_albedo
from ..cameras import CameraPose, cached_rays, project_sphere_bbox
from ..shading import lambert_shade, normals_from_depth, specular
from ..source import RenderedView
from .primitives import INF, intersect_box, intersect_bowl, INTERSECTORS
from .scene import Scene

_FAR = 8.0  # metres; nothing further is seen (no reading)
SPECULAR_EXPONENT = 40


class _ZBuffer:
    def __init__(self, h: int, w: int):
        self.t = np.full((h, w), INF, dtype=np.float32)
        self.sid = np.zeros((h, w), dtype=np.int16)

    def add(self, box, t: np.ndarray, sid: int) -> None:
        v0, v1, u0, u1 = box
        cur = self.t[v0:v1, u0:u1]
        closer = t < cur
        cur[closer] = t[closer]
        self.sid[v0:v1, u0:u1][closer] = sid


def _local_ray(pose: CameraPose, center, rotation, scale, dirs_world):
    """Origin (3 floats) and directions of the camera rays in a primitive's canonical frame."""
    rs = (rotation / scale[None, :]).astype(np.float32)  # q = R^T (p - c) / s
    o = (rotation.T @ (pose.position - center)) / scale
    return [float(x) for x in o], dirs_world @ rs


def _degrade(depth: np.ndarray, albedo_lum: np.ndarray, spec: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sensor-like depth: axial noise growing with distance, holes at depth edges, on dark and on
    specular surfaces."""
    valid = depth > 0
    z = depth.copy()
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    z = z + rng.standard_normal(z.shape).astype(np.float32) * sigma.astype(np.float32)
    zz = np.where(valid, depth, _FAR)
    jump = np.zeros_like(valid)
    jump[:, 1:] |= np.abs(np.diff(zz, axis=1)) > 0.03
    jump[1:, :] |= np.abs(np.diff(zz, axis=0)) > 0.03
    k = max(1, int(round(3 * z.shape[1] / 640)))  # edge holes about 3 px wide at 640 x 480
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    holes = jump & (rng.uniform(size=z.shape) < 0.6)
    blotch = cv2.resize(rng.uniform(size=(max(z.shape[0] // 16, 2), max(z.shape[1] // 16, 2))).astype(np.float32),
                        (z.shape[1], z.shape[0]), interpolation=cv2.INTER_LINEAR)
    holes |= (albedo_lum < 35) & (blotch < 0.7)
    holes |= (spec > 0.45) & (blotch < 0.8)
    z[holes | ~valid] = 0
    return np.maximum(z, 0).astype(np.float32)


def render_view(
    scene: Scene,
    intr: Camera,
    pose: CameraPose,
    *,
    show_background: bool = True,
    show_table: bool = True,
    objects: Optional[Sequence[int]] = None,
    degrade: bool = False,
    rng: Optional[np.random.Generator] = None,
) -> RenderedView:
    """Render one view.

    Args:
        show_background: the floor and the wall.
        show_table: the table (ignored in floor scenes).
        objects: indices into scene.objects to show; None = all, [] = none.
        degrade: add sensor-like noise and holes to the depth (needs ``rng``).
    """
    h, w = intr.height, intr.width
    rays = cached_rays(intr)
    dirs = rays @ pose.rotation.T.astype(np.float32)  # world directions, camera z component 1
    zb = _ZBuffer(h, w)
    full = (0, h, 0, w)
    o = pose.position.astype(np.float32)
    ox, oy, oz = (float(x) for x in pose.position)
    surfaces = [None]  # sid -> (kind, payload)
    if show_background:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (scene.floor_z - oz) / dirs[..., 2]
        t = np.where((t > 0) & (t < _FAR), t, INF).astype(np.float32)
        surfaces.append(("floor", None, full))
        zb.add(full, t, len(surfaces) - 1)
        if scene.wall is not None:
            n, off = scene.wall["normal"].astype(np.float32), scene.wall["offset"]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (off - float(scene.wall["normal"] @ pose.position)) / (dirs @ n)
            zhit = oz + t * dirs[..., 2]
            t = np.where((t > 0) & (t < _FAR) & (zhit < scene.floor_z + 2.5), t, INF).astype(np.float32)
            surfaces.append(("wall", None, full))
            zb.add(full, t, len(surfaces) - 1)
    table = scene.table
    if show_table and table is not None:
        hx, hy = table.half_size
        parts = [(np.array([0.0, 0.0, -table.thickness / 2]), np.array([hx, hy, table.thickness / 2]))]
        leg = 0.025
        leg_h = (table.height - table.thickness) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append((np.array([sx * (hx - 0.06), sy * (hy - 0.06), -table.thickness - leg_h]),
                              np.array([leg, leg, leg_h])))
        surfaces.append(("table", None, full))  # top and legs share one surface id
        for center, half in parts:
            box = project_sphere_bbox(intr, pose, center, float(np.linalg.norm(half)))
            if box is None:
                continue
            v0, v1, u0, u1 = box
            oc, dl = _local_ray(pose, center, np.eye(3), half, dirs[v0:v1, u0:u1])
            zb.add(box, intersect_box(oc, dl), len(surfaces) - 1)
    shown = range(len(scene.objects)) if objects is None else objects
    for k in shown:
        ob = scene.objects[k]
        box = project_sphere_bbox(intr, pose, ob.center, ob.bounding_radius())
        if box is None:
            continue
        v0, v1, u0, u1 = box
        oc, dl = _local_ray(pose, ob.center, ob.rotation, ob.scale, dirs[v0:v1, u0:u1])
        if ob.family == "bowl":
            t = intersect_bowl(oc, dl, ob.inner)
        else:
            t = INTERSECTORS[ob.family](oc, dl)
        surfaces.append(("object", k, box))
        zb.add(box, t, len(surfaces) - 1)

    hit = np.isfinite(zb.t)
    depth = np.where(hit, zb.t, 0).astype(np.float32)
    label = np.zeros((h, w), dtype=np.int32)
    albedo = np.zeros((h, w, 3), dtype=np.float32)
    gloss = np.zeros((h, w), dtype=np.float32)
    for sid in np.unique(zb.sid[hit]):
        kind, k, (v0, v1, u0, u1) = surfaces[sid]
        win = (slice(v0, v1), slice(u0, u1))
        m = zb.sid[win] == sid
        p = o[None, :] + dirs[win][m] * zb.t[win][m][:, None]
        if kind == "floor":
            label[win][m] = 1
            app, a, b = scene.floor, p[:, 0], p[:, 1]
        elif kind == "wall":
            n = scene.wall["normal"]
            app, a, b = scene.wall["appearance"], p[:, 0] * n[1] - p[:, 1] * n[0], p[:, 2]
        elif kind == "table":
            label[win][m] = 2
            app, a, b = table.appearance, p[:, 0], p[:, 1]
        else:
            ob = scene.objects[k]
            label[win][m] = 3 + k
            q = ((p - ob.center[None, :].astype(np.float32)) @ ob.rotation.astype(np.float32))
            app, a, b = ob.appearance, q[:, 0] + q[:, 2], q[:, 1] + 0.5 * q[:, 2]
        albedo[win][m] = pattern_albedo(app, a, b, scene.noise_texture)
        if app.gloss:
            gloss[win][m] = app.gloss

    normals = normals_from_depth(depth, intr)
    light = (pose.rotation.T @ scene.light_dir).astype(np.float32)
    spec = specular(normals, rays, light, gloss, SPECULAR_EXPONENT)
    shiny = gloss > 0
    shade = lambert_shade(normals, light, scene.ambient)
    rgb = np.multiply(albedo, shade[..., None], out=albedo)
    if shiny.any():
        rgb[shiny] += 255.0 * spec[shiny][:, None]
    rgb[~hit] = 0
    if rng is not None:  # sensor noise, uniform with a standard deviation of about 2 levels
        rgb += 7.0 * (rng.random((h, w, 1), dtype=np.float32) - 0.5)
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)

    if degrade:
        if rng is None:
            raise ValueError("render_view: degrade=True needs an rng")
        lum = albedo @ np.array([0.299, 0.587, 0.114], dtype=np.float32) * shade
        depth = _degrade(depth, lum, spec, rng)
    depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
    return RenderedView(rgb=rgb, depth=depth, depth_mm=depth_mm, label=label)
