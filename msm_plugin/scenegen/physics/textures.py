"""Random surface appearance of the physics generator: procedural texture images (solid,
stripes, checker, patches, print-like detail, text-like blocks) drawn from one colour
distribution for objects, table, floor and walls alike, so neither colour nor pattern tells
an object from its support."""
from __future__ import annotations

import colorsys

import cv2
import numpy as np

from ..appearance import Appearance

TEXTURE_KINDS = ("solid", "stripes", "checker", "patches", "print", "text", "noise")
_TEX = 64  # texture image side in texels


def random_color(rng: np.random.Generator) -> np.ndarray:
    """(3,) RGB 0..255: greys, pastels, saturated and dark colours."""
    mode = rng.uniform()
    if mode < 0.2:
        return np.full(3, rng.uniform(20, 235))
    sat = rng.uniform(0.05, 0.4) if mode < 0.5 else rng.uniform(0.4, 1.0)
    return np.array(colorsys.hsv_to_rgb(rng.uniform(), sat, rng.uniform(0.12, 1.0))) * 255.0


def _smooth_noise(rng, cells: int) -> np.ndarray:
    g = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
    g = np.concatenate([g, g[:1]], 0)
    g = np.concatenate([g, g[:, :1]], 1)  # wraps: tiles without seams
    up = cv2.resize(g, (_TEX + _TEX // cells, _TEX + _TEX // cells), interpolation=cv2.INTER_CUBIC)
    return up[:_TEX, :_TEX]


def _texture(rng: np.random.Generator, kind: str, c1: np.ndarray) -> np.ndarray:
    c2 = random_color(rng) if rng.uniform() < 0.6 else np.clip(c1 * rng.uniform(0.4, 0.8), 0, 255)
    yy, xx = np.mgrid[0:_TEX, 0:_TEX].astype(np.float32) / _TEX
    if kind == "solid":
        t = np.zeros((_TEX, _TEX), np.float32)
    elif kind == "stripes":
        k = int(rng.integers(1, 6))
        ang = rng.integers(0, 4)  # 0, 45, 90, 135 degrees keep the tile periodic
        a = [xx, yy, xx + yy, xx - yy][ang]
        duty = rng.uniform(0.2, 0.8)
        t = (((a * k) % 1.0) < duty).astype(np.float32)
    elif kind == "checker":
        k = int(rng.integers(2, 6))
        t = ((np.floor(xx * k) + np.floor(yy * k)) % 2).astype(np.float32)
    elif kind == "patches":
        t = (_smooth_noise(rng, int(rng.integers(2, 6))) > rng.uniform(0.35, 0.65)).astype(np.float32)
    elif kind == "noise":
        t = _smooth_noise(rng, int(rng.integers(4, 16)))
    elif kind == "text":
        t = np.zeros((_TEX, _TEX), np.float32)
        rows = int(rng.integers(4, 10))
        for r in range(rows):
            y0 = int(r * _TEX / rows + 1)
            y1 = y0 + max(1, int(_TEX / rows * rng.uniform(0.3, 0.6)))
            x = int(rng.integers(1, 6))
            while x < _TEX - 2:
                w = int(rng.integers(2, 9))
                t[y0:y1, x:min(x + w, _TEX - 1)] = 1.0
                x += w + int(rng.integers(1, 4))
        c1 = np.clip(c1 * 0.3 + 180, 0, 255)  # printed text: light paper, dark ink
        c2 = np.clip(c2 * 0.4, 0, 255)
    else:  # print: colour blocks, a logo-like blob and fine detail
        img = np.broadcast_to(c1, (_TEX, _TEX, 3)).astype(np.float32).copy()
        for _ in range(int(rng.integers(2, 6))):
            x0, y0 = rng.integers(0, _TEX, 2)
            w, h = rng.integers(6, _TEX // 2, 2)
            img[y0:y0 + h, x0:x0 + w] = random_color(rng)
        blob = _smooth_noise(rng, 3) > 0.7
        img[blob] = random_color(rng)
        img += (_smooth_noise(rng, 16)[..., None] - 0.5) * rng.uniform(10, 50)
        return np.clip(img, 0, 255).astype(np.float32)
    img = c1[None, None, :] + (c2 - c1)[None, None, :] * t[..., None]
    img += (_smooth_noise(rng, 8)[..., None] - 0.5) * rng.uniform(0, 25)  # grime and print grain
    return np.clip(img, 0, 255).astype(np.float32)


def random_appearance(rng: np.random.Generator, *, period=(0.03, 0.25), gloss_p: float = 0.25,
                      dark_p: float = 0.1, kinds=TEXTURE_KINDS) -> Appearance:
    """A random surface. ``period``: metres per texture tile (uniform); ``dark_p``: chance of a
    near-black or shiny surface that the sensor model punches holes into."""
    kind = kinds[int(rng.integers(len(kinds)))]
    c1 = random_color(rng)
    dark = rng.uniform() < dark_p
    if dark:
        c1 = c1 * rng.uniform(0.05, 0.2)
    image = _texture(rng, kind, c1)
    if dark:
        image = image * rng.uniform(0.15, 0.35)
    gloss = float(rng.uniform(0.2, 1.0)) if rng.uniform() < gloss_p else 0.0
    return Appearance(kind, image=image.astype(np.float32), period=float(rng.uniform(*period)), gloss=gloss,
                      dark=bool(dark))
