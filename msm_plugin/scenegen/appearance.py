"""Surface appearance of both scene sources: one ``Appearance`` (a texture, specular gloss, and
whether a depth sensor may lose the surface) and the two ways to look its albedo up: a
procedural two-colour pattern over 2-D surface coordinates (the ray caster) and a tiled
texture image projected along the normal's dominant axis (the physics generator)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

PATTERNS = ("solid", "stripes", "checker", "noise")  # procedural two-colour patterns


@dataclass
class Appearance:
    """A surface. ``texture``: its kind ("solid", "stripes", ...). Albedo (RGB 0..255) either from
    a procedural pattern, mix(color1, color2, pattern(frequency x coordinates)), or from
    ``image`` (T, T, 3) float32, tiled every ``period`` metres. ``gloss``: 0..1 specular strength;
    ``dark``: a dark or shiny surface the depth sensor may not see."""

    texture: str
    color1: Optional[np.ndarray] = None
    color2: Optional[np.ndarray] = None
    frequency: float = 10.0
    image: Optional[np.ndarray] = None
    period: float = 0.0
    gloss: float = 0.0
    dark: bool = False

    def describe(self) -> dict:
        """A tiled-texture surface for a scene description."""
        return {"texture": self.texture, "mean_color": self.image.reshape(-1, 3).mean(0).round(1).tolist(),
                "period": round(self.period, 4), "gloss": round(self.gloss, 3)}


def _pattern(app: Appearance, a: np.ndarray, b: np.ndarray, noise: np.ndarray) -> np.ndarray:
    f = app.frequency
    if app.texture == "stripes":
        return 0.5 + 0.5 * np.sin(f * 2 * np.pi * a)
    if app.texture == "checker":
        return ((np.floor(f * a) + np.floor(f * b)) % 2).astype(np.float32)
    if app.texture == "noise":
        n = noise.shape[0]
        return noise[(np.abs(a * f * 8).astype(np.int64)) % n, (np.abs(b * f * 8).astype(np.int64)) % n]
    return np.zeros_like(a)


def pattern_albedo(app: Appearance, a: np.ndarray, b: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """(N, 3) float32 albedo of a procedural pattern at surface coordinates ``a``, ``b`` (N,);
    ``noise``: (n, n) values in 0..1 the "noise" pattern reads."""
    c1, c2 = app.color1.astype(np.float32), app.color2.astype(np.float32)
    if app.texture == "solid":
        return np.broadcast_to(c1, (a.shape[0], 3))
    p = _pattern(app, a, b, noise).astype(np.float32)[:, None]
    return c1[None, :] + (c2 - c1)[None, :] * p


def triplanar_albedo(app: Appearance, local: np.ndarray, normal_local: np.ndarray) -> np.ndarray:
    """(N, 3) float32 albedo of a tiled texture at points ``local`` (N, 3) metres (object frame)
    with normals ``normal_local`` (N, 3): the image projected along the normal's dominant axis."""
    n = len(local)
    tex = app.image.shape[0]
    if app.texture == "solid":
        return np.broadcast_to(app.image[0, 0], (n, 3)).astype(np.float32)
    axis = np.abs(normal_local).argmax(1)
    a = np.where(axis == 0, local[:, 1], local[:, 0])
    b = np.where(axis == 2, local[:, 1], local[:, 2])
    s = tex / app.period
    i = np.floor(b * s).astype(np.int64) % tex
    j = np.floor(a * s).astype(np.int64) % tex
    return app.image[i, j]
