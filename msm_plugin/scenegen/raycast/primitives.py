"""Ray intersection with unit-sized primitives, vectorised over rays.

Every function takes a ray origin ``o`` (3 Python floats, shared by all rays: a pinhole
camera) and directions ``d`` (..., 3) float32, both in the primitive's canonical frame, and
returns the first hit parameter t (...), inf on a miss. Canonical shapes:
box |x|,|y|,|z| <= 1; ellipsoid = unit sphere; cylinder x^2 + y^2 <= 1, |z| <= 1;
cone: radius 1 at z = -1 narrowing to its apex at z = 1; bowl: the lower half (z <= 0) of a
unit sphere hollowed by a concentric sphere of radius ``inner`` (concave, open at the top).
Objects are these shapes scaled per axis, rotated and moved; t is unchanged by that map.
"""
from __future__ import annotations

import numpy as np

EPS = 1e-4
INF = np.float32(np.inf)


def _roots(a, b, c):
    disc = b * b - 4.0 * a * c
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0))
    inv = 0.5 / np.where(np.abs(a) > 1e-12, a, 1e-12)
    t0, t1 = (-b - sq) * inv, (-b + sq) * inv
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    return np.where(ok, lo, INF), np.where(ok, hi, INF)


def _keep(t, valid):
    return np.where(valid & (t > EPS), t, INF)


def intersect_box(o, d):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        tmin = np.full(d.shape[:-1], -INF, dtype=np.float32)
        tmax = np.full(d.shape[:-1], INF, dtype=np.float32)
        for k in range(3):
            t1 = (-1.0 - o[k]) * inv[..., k]
            t2 = (1.0 - o[k]) * inv[..., k]
            tmin = np.fmax(tmin, np.minimum(t1, t2))
            tmax = np.fmin(tmax, np.maximum(t1, t2))
    hit = (tmax >= tmin) & (tmin > EPS)
    return np.where(hit, tmin, INF)


def intersect_sphere(o, d, radius=1.0):
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy + dz * dz
    b = 2.0 * (o[0] * dx + o[1] * dy + o[2] * dz)
    c = o[0] ** 2 + o[1] ** 2 + o[2] ** 2 - radius * radius
    t0, t1 = _roots(a, b, c)
    return np.where(t0 > EPS, t0, np.where(t1 > EPS, t1, INF))


def intersect_cylinder(o, d):
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy
    b = 2.0 * (o[0] * dx + o[1] * dy)
    c = o[0] ** 2 + o[1] ** 2 - 1.0
    t0, t1 = _roots(a, b, c)
    best = INF
    for t in (t0, t1):
        best = np.minimum(best, _keep(t, np.abs(o[2] + t * dz) <= 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        for zc in (-1.0, 1.0):
            t = (zc - o[2]) / dz
            x, y = o[0] + t * dx, o[1] + t * dy
            best = np.minimum(best, _keep(t, x * x + y * y <= 1.0))
    return best


def intersect_cone(o, d):
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    w = 1.0 - o[2]
    a = 4.0 * (dx * dx + dy * dy) - dz * dz
    b = 8.0 * (o[0] * dx + o[1] * dy) + 2.0 * w * dz
    c = 4.0 * (o[0] ** 2 + o[1] ** 2) - w * w
    t0, t1 = _roots(a, b, c)
    best = INF
    for t in (t0, t1):
        z = o[2] + t * dz
        best = np.minimum(best, _keep(t, (z >= -1.0) & (z <= 1.0)))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-1.0 - o[2]) / dz
        x, y = o[0] + t * dx, o[1] + t * dy
        best = np.minimum(best, _keep(t, x * x + y * y <= 1.0))
    return best


def intersect_bowl(o, d, inner=0.8):
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy + dz * dz
    b = 2.0 * (o[0] * dx + o[1] * dy + o[2] * dz)
    oo = o[0] ** 2 + o[1] ** 2 + o[2] ** 2
    best = INF
    # The first hit on the solid's boundary: outer and inner spherical caps below the rim, and the rim ring.
    for r in (1.0, inner):
        t0, t1 = _roots(a, b, oo - r * r)
        for t in (t0, t1):
            best = np.minimum(best, _keep(t, o[2] + t * dz <= 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / dz
        x, y = o[0] + t * dx, o[1] + t * dy
        rr = x * x + y * y
        best = np.minimum(best, _keep(t, (rr <= 1.0) & (rr >= inner * inner)))
    return best


INTERSECTORS = {
    "box": intersect_box,
    "ellipsoid": intersect_sphere,
    "cylinder": intersect_cylinder,
    "cone": intersect_cone,
    "bowl": intersect_bowl,
}
FAMILIES = tuple(INTERSECTORS)
