"""Render a physics scene on the CPU: pybullet's TinyRenderer gives the depth buffer and the
body id per pixel; RGB is shaded here in numpy from the ids, the 3-D points (from depth) and
normals, with each body's procedural texture in its own frame, a random light, soft contact
shadows and illumination gradients; the depth optionally goes through the sensor model."""
from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

from ...structures import Camera
from ..appearance import triplanar_albedo
from ..cameras import CameraPose, cached_rays
from ..shading import lambert_shade, normals_from_depth, specular
from ..source import LABEL_FIRST_OBJECT, RenderedView
from .depth_cameras import CAMERAS, linearize_depth, projection_matrix, view_matrix
from .sensor import SensorOptions, apply_sensor
from .world import PhysicsScene, World

NEAR, FAR = 0.05, 12.0
SPECULAR_EXPONENT = 30
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def render_physics_view(
    world: World,
    scene: PhysicsScene,
    intr: Camera,
    pose: CameraPose,
    *,
    show_background: bool = True,
    show_table: bool = True,
    objects: Optional[Sequence[int]] = None,
    degrade: bool = False,
    rng: Optional[np.random.Generator] = None,
    sensor_options: SensorOptions = SensorOptions(),
) -> RenderedView:
    """Render one view (labels as RenderedView: 0 background, 1 floor, 2 table, 3 + k object k).

    Args:
        show_background: floor, walls and furniture; show_table: the table.
        objects: indices into scene.objects to show; None = all, [] = none.
        degrade: apply the sensor model of scene.camera (needs ``rng``).
    """
    p = world.p
    h, w = intr.height, intr.width
    shown = set(range(len(scene.objects))) if objects is None else set(int(k) for k in objects)
    hidden = [b for k, b in enumerate(scene.objects) if k not in shown]
    hidden += [b for b in scene.background
               if (b.label == 2 and not show_table) or (b.label < 2 and not show_background)]
    world.hide(hidden)
    try:
        _, _, _, buf, seg = p.getCameraImage(w, h, view_matrix(pose), projection_matrix(intr, NEAR, FAR),
                                             renderer=p.ER_TINY_RENDERER, physicsClientId=world.client)
    finally:
        world.show(hidden)
    depth = linearize_depth(np.asarray(buf).reshape(h, w), NEAR, FAR)
    seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
    hit = (seg >= 0) & (depth > 0)
    bodies = {b.uid: b for b in scene.bodies()}
    lut = np.zeros(max(bodies) + 2, dtype=np.int32)
    for uid, b in bodies.items():
        lut[uid] = b.label
    seg = np.where(hit, seg, -1)
    label = np.where(hit, lut[np.clip(seg, 0, None)], 0).astype(np.int32)
    depth = np.where(hit, depth, 0).astype(np.float32)

    # world points and normals
    rays = cached_rays(intr)
    cam = (rays * depth[..., None]).reshape(-1, 3)
    pts = cam @ pose.rotation.T.astype(np.float32) + pose.position.astype(np.float32)
    normals_c = normals_from_depth(depth, intr)
    normals_w = normals_c.reshape(-1, 3) @ pose.rotation.T.astype(np.float32)
    albedo = np.zeros((h * w, 3), dtype=np.float32)
    gloss = np.zeros(h * w, dtype=np.float32)
    dark = np.zeros(h * w, dtype=bool)
    flat = seg.reshape(-1)
    order = np.argsort(flat, kind="stable")  # pixels grouped by body: one pass, not one per body
    uids, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
    for uid, s0, n in zip(uids, starts, counts):
        if uid < 0:
            continue
        b = bodies[int(uid)]
        m = order[s0:s0 + n]
        rot = b.rotation.astype(np.float32)
        local = (pts[m] - b.position.astype(np.float32)) @ rot
        albedo[m] = triplanar_albedo(b.appearance, local, normals_w[m] @ rot)
        gloss[m] = b.appearance.gloss
        dark[m] = b.appearance.dark
    albedo = albedo.reshape(h, w, 3)
    gloss, dark = gloss.reshape(h, w), dark.reshape(h, w)

    light = (pose.rotation.T @ scene.light_dir).astype(np.float32)
    shade = lambert_shade(normals_c, light, scene.ambient)
    # soft contact shadows: the object silhouettes, pushed away from the light and blurred,
    # darken what lies beside them
    obj = (label >= LABEL_FIRST_OBJECT).astype(np.float32)
    if obj.any():
        s = w / 640.0
        off = -light[:2] / max(np.linalg.norm(light[:2]), 1e-3) * 8.0 * s * np.linalg.norm(light[:2])
        mtx = np.float32([[1, 0, off[0]], [0, 1, off[1]]])
        cast = cv2.warpAffine(obj, mtx, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        k = max(3, int(round(10 * s)) | 1)
        cast = cv2.GaussianBlur(cast, (k, k), 0)
        shade = shade * (1.0 - 0.5 * cast * (1.0 - obj))
    spec = specular(normals_c, rays, light, gloss, SPECULAR_EXPONENT)
    rgb = albedo * shade[..., None] + 255.0 * spec[..., None]
    if rng is not None:
        # a light gradient across the image, white balance, sensor noise
        gy, gx = rng.uniform(-0.25, 0.25, 2)
        yy = np.linspace(-0.5, 0.5, h, dtype=np.float32)[:, None]
        xx = np.linspace(-0.5, 0.5, w, dtype=np.float32)[None, :]
        gain = rng.uniform(0.9, 1.1, 3).astype(np.float32) * rng.uniform(0.8, 1.2)
        rgb *= (1.0 + gy * yy + gx * xx)[..., None] * gain
        rgb += rng.normal(0, 2.5, (h, w, 1)).astype(np.float32)
    rgb[~hit] = 0
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    if degrade:
        if rng is None:
            raise ValueError("render_physics_view: degrade=True needs an rng")
        camera = scene.camera or CAMERAS["realsense"]
        lum = (albedo @ _LUMA) * shade
        depth = apply_sensor(depth, intr=intr, camera=camera, rng=rng, dark=dark | (lum < 3),
                             specular=spec, options=sensor_options)
    depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
    return RenderedView(rgb=rgb, depth=depth, depth_mm=depth_mm, label=label)
