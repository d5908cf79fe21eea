"""Shading shared by both scene sources: normals from a depth map, Lambert shading under an
ambient term, and a Blinn-Phong specular highlight (each source keeps its own exponent)."""
from __future__ import annotations

import numpy as np

from ..structures import Camera


def depth_slopes(z: np.ndarray, axis: int) -> np.ndarray:
    """dz per pixel along ``axis``: of the two one-sided differences, the one with the smaller
    magnitude, so that depth edges do not bend the normals of the surfaces beside them."""
    d = np.diff(z, axis=axis)
    pad_lo = [(0, 0), (0, 0)]
    pad_lo[axis] = (1, 0)
    pad_hi = [(0, 0), (0, 0)]
    pad_hi[axis] = (0, 1)
    bwd = np.pad(d, pad_lo, mode="edge")
    fwd = np.pad(d, pad_hi, mode="edge")
    return np.where(np.abs(bwd) < np.abs(fwd), bwd, fwd)


def normals_from_depth(depth: np.ndarray, intr: Camera) -> np.ndarray:
    """(H, W, 3) unit camera-frame normals facing the camera. For P = z (x', y', 1) the cross
    product of dP/dv and dP/du is proportional to
    (-fx z_u, -fy z_v, z + (u - cx) z_u + (v - cy) z_v)."""
    zu, zv = depth_slopes(depth, 1), depth_slopes(depth, 0)
    u = np.arange(intr.width, dtype=np.float32)[None, :] - np.float32(intr.cx)
    v = np.arange(intr.height, dtype=np.float32)[:, None] - np.float32(intr.cy)
    n = np.empty(depth.shape + (3,), dtype=np.float32)
    n[..., 0] = -np.float32(intr.fx) * zu
    n[..., 1] = -np.float32(intr.fy) * zv
    n[..., 2] = depth + u * zu + v * zv
    sign = np.where(n[..., 2] > 0, -1.0, 1.0).astype(np.float32)  # face the camera (negative z)
    n *= (sign / np.maximum(np.sqrt(np.einsum("hwc,hwc->hw", n, n)), 1e-12))[..., None]
    return n


def lambert_shade(normals: np.ndarray, light: np.ndarray, ambient: float) -> np.ndarray:
    """(H, W) brightness ambient + (1 - ambient) max(n . l, 0) for (H, W, 3) unit ``normals``
    and the unit direction towards the light ``light`` (3,), both in the camera frame."""
    lambert = np.clip(normals @ light, 0, None)
    return ambient + (1.0 - ambient) * lambert


def specular(normals: np.ndarray, rays: np.ndarray, light: np.ndarray, gloss: np.ndarray,
             exponent: float) -> np.ndarray:
    """(H, W) float32 Blinn-Phong highlight gloss (n . h)^exponent, h the half vector between
    the view direction (-ray) and ``light``; 0 where ``gloss`` (H, W) is 0.

    Args:
        normals: (H, W, 3) unit camera-frame normals; rays: (H, W, 3) camera rays (any length).
    """
    spec = np.zeros(gloss.shape, dtype=np.float32)
    shiny = gloss > 0
    if shiny.any():
        view = -rays[shiny]
        view /= np.linalg.norm(view, axis=-1, keepdims=True)
        half = view + light[None, :]
        half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-6)
        spec[shiny] = gloss[shiny] * np.clip(np.einsum("nc,nc->n", normals[shiny], half), 0, None) ** exponent
    return spec
