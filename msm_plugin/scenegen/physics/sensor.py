"""A depth-sensor model: what a RealSense D4xx, a Kinect v1 / Asus Xtion or an Azure Kinect
does to a clean depth image.

Applied to (H, W) float32 metres (0 = no reading), it returns depth with
- occlusion shadows: pixels the second view (the other imager, the projector, or for a
  time-of-flight camera aligned to colour the depth camera itself) cannot see, found by ray
  geometry along each row, so the band beside a depth step is as wide as the disparity
  difference (on the left of objects when the second view is on the right);
- RealSense's invalid left band (columns the second imager does not see) and fixed borders;
- holes on dark or shiny surfaces (a random fraction, in blobs) and along depth edges;
- flying pixels at depth edges, interpolated between the foreground and background depth (a
  time-of-flight camera's on both sides of the edge);
- noise and quantisation in disparity, so both grow as z^2 (a time-of-flight camera: noise in
  depth, a + b z, no steps); the caller rounds to 1 mm;
- the artefact switches of SensorOptions, off by default: elliptic holes, missing bands of
  rows or columns, a range cut-off and coarse depth steps (8-bit depth).
Widths are defined at the camera model's reference size (640 x 480 for most) and scale with
the image (all geometry uses the actual fx).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from ...structures import Camera
from .depth_cameras import DepthCamera


@dataclass(frozen=True)
class SensorOptions:
    """Probabilities and fractions of the model (per view, the rates are drawn in the ranges),
    and the artefact switches (the last six fields; their defaults leave depth as before)."""

    flying_p: tuple = (0.2, 0.6)  # of the pixels right beside a depth step
    edge_hole_p: tuple = (0.0, 0.2)  # of the pixels within edge_hole_px of a depth step
    left_band_p: float = 0.85  # views with the stereo left band (its width varies by +-15 %)
    edge_hole_px: float = 1.5  # at the reference width
    dark_hole_fraction: tuple = (0.05, 0.6)  # of a dark surface's pixels
    specular_hole: float = 0.6  # specular highlight strength above which depth may be lost
    specular_hole_fraction: tuple = (0.2, 0.8)  # of those pixels
    step: float = 0.02  # metres (plus 3 % of z): a depth step
    noise: bool = True
    quantize: bool = True
    # artefact switches
    quantize_step: float = 0.0  # metres: depth kept in steps of this (8-bit depth over 0-1.275 m: 0.005); 0: off
    max_range: float = 0.0  # metres: farther readings are lost (a range cut-off); 0: the camera's own only
    missing_bands: tuple = (0, 0)  # (min, max) bands of rows or columns without depth, per view
    band_px: tuple = (4.0, 24.0)  # their widths, pixels at the reference width
    holes: tuple = (0, 0)  # (min, max) elliptic holes without depth, per view
    hole_px: tuple = (6.0, 40.0)  # their semi-axes, pixels at the reference width

    def changed(self) -> dict:
        """The fields that differ from the defaults, as plain values (what names a cache)."""
        base = SensorOptions()
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()
                if v != getattr(base, k)}


EIGHT_BIT = dict(quantize_step=0.005, max_range=1.275)  # 8-bit depth in 5 mm steps: 255 levels, 5 mm to 1.275 m


def shadow_mask(depth: np.ndarray, intr: Camera, camera: DepthCamera, band: float = 1.0) -> tuple:
    """(occluded, outside) boolean (H, W): pixels the second view cannot see because a nearer
    surface hides them, and pixels outside its image (the stereo left band; ``band``: the
    fraction of its width f b / z that counts)."""
    h, w = depth.shape
    z = np.where(depth > 0, depth, np.inf)
    disp = intr.fx * camera.baseline / z  # pixels at this resolution; 0 where no reading
    u = np.arange(w, dtype=np.float64)[None, :]
    if camera.second_view_side == "right":
        xr = u - disp  # column in the second view
        # occluded if a pixel further right lands left of it in the second view
        rmin = np.minimum.accumulate(xr[:, ::-1], axis=1)[:, ::-1]
        later = np.concatenate([rmin[:, 1:], np.full((h, 1), np.inf)], axis=1)
        occluded = xr > later + 1e-6
        outside = u - band * disp < -0.5
    else:
        xr = u + disp
        lmax = np.maximum.accumulate(xr, axis=1)
        earlier = np.concatenate([np.full((h, 1), -np.inf), lmax[:, :-1]], axis=1)
        occluded = xr < earlier - 1e-6
        outside = u + band * disp > w - 0.5
    valid = depth > 0
    return occluded & valid, outside & valid


def depth_steps(depth: np.ndarray, step: float) -> tuple:
    """(near side, far side) boolean (H, W): pixels with a 4-neighbour more than ``step`` + 3 %
    of z away, on the nearer and on the farther side of the step."""
    z = np.where(depth > 0, depth, 50.0).astype(np.float32)
    near = np.zeros(z.shape, bool)
    far = np.zeros(z.shape, bool)
    for axis in (0, 1):
        d = np.diff(z, axis=axis)
        thr = step + 0.03 * np.minimum(z[:-1] if axis == 0 else z[:, :-1], z[1:] if axis == 0 else z[:, 1:])
        big = np.abs(d) > thr
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        # d > 0: the first pixel is nearer
        near[tuple(lo)] |= big & (d > 0)
        far[tuple(hi)] |= big & (d > 0)
        far[tuple(lo)] |= big & (d < 0)
        near[tuple(hi)] |= big & (d < 0)
    return near & (depth > 0), far & (depth > 0)


def _blobs(rng: np.random.Generator, h: int, w: int, cells: int = 24) -> np.ndarray:
    g = rng.uniform(0, 1, (max(2, h * cells // max(h, w)), cells)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def _interpolate_edges(z: np.ndarray, depth: np.ndarray, valid: np.ndarray, fly: np.ndarray, near: np.ndarray,
                       rng: np.random.Generator, both_sides: bool) -> None:
    """Flying pixels in place: a pixel of ``fly`` on the far side of a step takes a value between
    its depth and its nearest neighbour's; with ``both_sides``, one on the near side between its
    depth and its farthest neighbour's (a time-of-flight camera's mixed pixels)."""
    zz = np.pad(np.where(valid, z, np.inf), 1, constant_values=np.inf)
    nearest = np.minimum(np.minimum(zz[:-2, 1:-1], zz[2:, 1:-1]), np.minimum(zz[1:-1, :-2], zz[1:-1, 2:]))
    t = rng.uniform(0.15, 0.85, size=z.shape)
    ok = fly & np.isfinite(nearest) & (nearest < z)
    z[ok] = nearest[ok] + t[ok] * (z[ok] - nearest[ok])
    if both_sides:
        d = np.pad(np.where(valid, depth, -np.inf), 1, constant_values=-np.inf).astype(np.float64)
        farthest = np.maximum(np.maximum(d[:-2, 1:-1], d[2:, 1:-1]), np.maximum(d[1:-1, :-2], d[1:-1, 2:]))
        ok = fly & near & ~ok & np.isfinite(farthest) & (farthest > depth)
        z[ok] = depth[ok] + t[ok] * (farthest[ok] - depth[ok])


def _switches(out: np.ndarray, rng: np.random.Generator, o: SensorOptions, sx: float) -> np.ndarray:
    """The artefact switches of ``o`` on (H, W) depth in metres (each draws from ``rng`` only
    when on): elliptic holes, missing bands, the range cut-off, coarse steps."""
    h, w = out.shape
    if max(o.holes) > 0:
        holes = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(o.holes[0], o.holes[1] + 1))):
            centre = (int(rng.integers(w)), int(rng.integers(h)))
            axes = tuple(max(1, int(round(a * sx))) for a in rng.uniform(*o.hole_px, 2))
            cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        out[holes > 0] = 0.0
    if max(o.missing_bands) > 0:
        for _ in range(int(rng.integers(o.missing_bands[0], o.missing_bands[1] + 1))):
            width = max(1, int(round(rng.uniform(*o.band_px) * sx)))
            if rng.uniform() < 0.5:  # rows
                y = int(rng.integers(0, max(1, h - width + 1)))
                out[y:y + width] = 0.0
            else:
                x = int(rng.integers(0, max(1, w - width + 1)))
                out[:, x:x + width] = 0.0
    if o.max_range > 0:
        out[out > o.max_range] = 0.0
    if o.quantize_step > 0:
        out = np.round(out / o.quantize_step) * o.quantize_step
    return out


def apply_sensor(
    depth: np.ndarray,
    *,
    intr: Camera,
    camera: DepthCamera,
    rng: np.random.Generator,
    dark: Optional[np.ndarray] = None,
    specular: Optional[np.ndarray] = None,
    options: SensorOptions = SensorOptions(),
) -> np.ndarray:
    """Sensor-like (H, W) float32 depth in metres (0 = no reading) from clean ``depth``.

    Args:
        dark: (H, W) bool, surfaces dark or shiny enough to lose depth in patches.
        specular: (H, W) float, specular highlight strength.
    """
    h, w = depth.shape
    ref_h, ref_w = camera.size
    sx = w / ref_w
    o = options
    tof = camera.kind == "tof"
    valid = depth > 0
    z = depth.astype(np.float64).copy()
    near, far = depth_steps(depth, o.step)
    # flying pixels: beside a step, interpolated between the two sides (pixels on the far side
    # take a value between their depth and their nearest neighbour's; time of flight: both sides)
    fly = (far | near if tof else far) & (rng.uniform(size=(h, w)) < rng.uniform(*o.flying_p) * min(1.0, sx))
    if fly.any():
        _interpolate_edges(z, depth, valid, fly, near, rng, both_sides=tof)
    holes = np.zeros((h, w), bool)
    # occlusion shadow and the stereo left band
    band = camera.left_band * rng.uniform(0.85, 1.15) if rng.uniform() < o.left_band_p else 0.0
    occluded, outside = shadow_mask(depth, intr, camera, band)
    holes |= occluded
    if band > 0:
        holes |= outside
    # holes along depth edges
    k = max(1, int(round(o.edge_hole_px * sx)))
    edge = cv2.dilate((near | far).astype(np.uint8), np.ones((2 * k - 1, 2 * k - 1), np.uint8)).astype(bool)
    holes |= edge & (rng.uniform(size=(h, w)) < rng.uniform(*o.edge_hole_p))
    # dark and shiny surfaces
    if dark is not None and dark.any():
        holes |= dark & (_blobs(rng, h, w) < rng.uniform(*o.dark_hole_fraction))
    if specular is not None and (specular > o.specular_hole).any():
        holes |= (specular > o.specular_hole) & (_blobs(rng, h, w) < rng.uniform(*o.specular_hole_fraction))
    if tof:
        # time of flight: noise in depth, std a + b z, smooth and per pixel; no steps
        if o.noise:
            smooth = cv2.resize(rng.standard_normal((max(2, h // 8), max(2, w // 8))).astype(np.float32), (w, h),
                                interpolation=cv2.INTER_LINEAR)
            a, b = camera.tof_noise
            z = z + (a + b * z) * (0.6 * smooth + 0.8 * rng.standard_normal((h, w)))
        out = np.where(valid & (z > 0), z, 0.0)
    else:
        # noise and quantisation in disparity, at the reference width: z^2 growth
        f_ref = intr.fx / sx
        disp = np.where(valid, f_ref * camera.baseline / np.where(valid, z, 1.0), 0.0)
        if o.noise:
            smooth = cv2.resize(rng.standard_normal((max(2, h // 8), max(2, w // 8))).astype(np.float32), (w, h),
                                interpolation=cv2.INTER_LINEAR)
            disp = disp + camera.disparity_noise * (0.6 * smooth + 0.8 * rng.standard_normal((h, w)))
        if o.quantize:
            disp = np.round(disp / camera.disparity_step) * camera.disparity_step
        with np.errstate(divide="ignore"):
            out = np.where(valid & (disp > 0), f_ref * camera.baseline / np.maximum(disp, 1e-9), 0.0)
    out[holes] = 0.0
    out[(out < camera.min_depth) | (out > camera.max_depth)] = 0.0
    for side, width in camera.border:
        n = int(round(width * (sx if side in ("left", "right") else h / ref_h)))
        if n <= 0:
            continue
        if side == "left":
            out[:, :n] = 0
        elif side == "right":
            out[:, w - n:] = 0
        elif side == "top":
            out[:n] = 0
        else:
            out[h - n:] = 0
    return _switches(out, rng, o, sx).astype(np.float32)
