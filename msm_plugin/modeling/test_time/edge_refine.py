"""Test-time sharpening of a label map's outlines with the frame's colour and depth edges.

A model that predicts its masks on a coarse grid (MSMFormer at 240 x 320 predicts at 60 x 80)
and upsamples them bilinearly draws every outline as a smooth curve within a few full-resolution
pixels of the true edge: the mask's resolution, not the model, bounds its boundary F. The
frame itself marks the edges sharply, in colour and (where the sensor has depth) in 3-D.
:class:`EdgeRefiner` moves the outlines onto them, on any model's label map:

1. the *band*: the pixels within ``band`` pixels of a label boundary (between two instances,
   or an instance and the background); only these may change;
2. the *anchors*: the pixels outside the band, whose label the model has right whenever its
   outline lies within ``band`` pixels of the true edge. An instance too thin to keep pixels
   outside the band keeps its innermost half as anchors (its medial core), so that a small
   object is not voted away;
3. a label-space joint bilateral filter: each band pixel takes the label (0, the background,
   being one) whose anchors at a fixed set of offsets up to ``radius`` pixels away are most
   similar to it, each anchor voting with weight
   ``exp(-d_px^2 / 2 sigma_px^2 - d_colour^2 / 2 sigma_colour^2 - d_xyz^2 / 2 sigma_xyz^2)``;
   the 3-D term is left out for a pair where either pixel has no depth (colour only). A band
   pixel no anchor reaches keeps its label.

Post-processing on NumPy arrays, vectorised over the band's pixels (one loop over the offsets).
"""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

__all__ = ["EdgeRefiner"]


# The distance the 3 x 3 L2 transform gives a pixel beside an outline pixel (0.955, not 1: OpenCV's
# mask approximates the Euclidean metric): the least an anchor's distance may be. With 1.0, a
# bar 4 pixels wide (inner pixels at 0.955) had no anchor and was voted away whole.
_STEP = float(cv2.distanceTransform(np.array([[0, 1]], np.uint8), cv2.DIST_L2, 3)[0, 1])


def _offsets(radius: int, step: int) -> np.ndarray:
    """(K, 2) int (dy, dx): the points of a square grid of spacing ``step`` within a disc of
    ``radius`` pixels, the centre left out."""
    half = np.arange(step, radius + 1, step)
    r = np.concatenate([-half[::-1], [0], half])  # symmetric about 0
    dy, dx = np.meshgrid(r, r, indexing="ij")
    keep = (dy ** 2 + dx ** 2 <= radius ** 2) & ((dy != 0) | (dx != 0))
    return np.stack([dy[keep], dx[keep]], 1)


class EdgeRefiner:
    """Snap the outlines of a label map to the frame's colour and depth edges (see the module).

    Args:
        band: pixels on either side of a label boundary that may change label (at the frame's
            resolution; about the model's mask cell, 8 for masks at a quarter of 240 x 320
            upsampled to 480 x 640).
        radius: the farthest anchor that votes for a band pixel, pixels (> band, so that a
            pixel in the middle of the band reaches anchors on both sides).
        step: spacing of the grid of voting offsets, pixels (the cost grows as
            (radius / step)^2).
        sigma_px: spatial scale of a vote's weight, pixels.
        sigma_colour: colour scale, in CIE L*a*b* units of OpenCV's 8-bit conversion.
        sigma_xyz: 3-D scale, metres.
    """

    def __init__(self, *, band: int = 8, radius: int = 20, step: int = 5, sigma_px: float = 6.0,
                 sigma_colour: float = 10.0, sigma_xyz: float = 0.01):
        for name, value in (("band", band), ("radius", radius), ("step", step)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"EdgeRefiner: {name} must be an integer >= 1, got {value!r}")
        if radius <= band:
            raise ValueError(f"EdgeRefiner: radius ({radius}) must exceed band ({band}): a pixel in the middle "
                             "of the band needs anchors on both sides")
        for name, value in (("sigma_px", sigma_px), ("sigma_colour", sigma_colour), ("sigma_xyz", sigma_xyz)):
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"EdgeRefiner: {name} must be a number > 0, got {value!r}")
        self.band = int(band)
        self.radius = int(radius)
        self.step = int(step)
        self.sigma_px = float(sigma_px)
        self.sigma_colour = float(sigma_colour)
        self.sigma_xyz = float(sigma_xyz)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"EdgeRefiner({args})"

    def _anchors(self, label: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels at least ``band`` from a boundary, or in the inner half of an
        instance too thin to have such pixels."""
        h, w = label.shape
        edge = np.zeros((h, w), bool)
        edge[:, 1:] |= label[:, 1:] != label[:, :-1]
        edge[:, :-1] |= label[:, 1:] != label[:, :-1]
        edge[1:] |= label[1:] != label[:-1]
        edge[:-1] |= label[1:] != label[:-1]
        dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)
        need = np.full(int(label.max()) + 1, float(self.band), np.float32)
        # per label: its deepest pixel; a thin one's anchors are its pixels past half that depth
        deepest = np.zeros(len(need), np.float32)
        np.maximum.at(deepest, label.ravel(), dist.ravel())
        need = np.minimum(need, 0.5 * deepest)
        return dist >= np.maximum(need[label], _STEP)

    def __call__(self, label_map: np.ndarray, bgr: np.ndarray, xyz: Optional[np.ndarray] = None) -> np.ndarray:
        """label_map: (H, W) int ids >= 0 (0 background); bgr: (H, W, 3) uint8; xyz: (H, W, 3)
        metres (0 = no depth) or None (colour only). Returns the refined (H, W) label map, of
        label_map's dtype, with no id that label_map lacks."""
        label = np.asarray(label_map)
        if label.ndim != 2 or not np.issubdtype(label.dtype, np.integer):
            raise ValueError(f"EdgeRefiner: label_map must be (H, W) integers, got {label.shape} {label.dtype}")
        bgr = np.asarray(bgr)
        if bgr.shape != (*label.shape, 3) or bgr.dtype != np.uint8:
            raise ValueError(f"EdgeRefiner: bgr must be (H, W, 3) uint8 at the label map's size {label.shape}, "
                             f"got {bgr.shape} {bgr.dtype}")
        if xyz is not None:
            xyz = np.asarray(xyz)
            if xyz.shape != bgr.shape:
                raise ValueError(f"EdgeRefiner: xyz must be (H, W, 3) at the label map's size {label.shape}, "
                                 f"got {xyz.shape}")
        if label.size and label.min() < 0:
            raise ValueError(f"EdgeRefiner: label_map has a negative id ({label.min()})")
        if label.size == 0 or label.min() == label.max():
            return label.copy()
        # compact ids 0..K-1 (K small): the votes are a (band pixels, K) table
        present = np.flatnonzero(np.bincount(label.ravel()))
        lut = np.zeros(int(present[-1]) + 1, np.int64)
        lut[present] = np.arange(len(present))
        compact = lut[label]
        anchor = self._anchors(compact)
        ys, xs = np.nonzero(~anchor)
        if not len(ys):
            return label.copy()
        # everything padded by ``radius`` (no anchor there) and flattened: an offset is a shift
        # of the flat index
        r = self.radius
        h, w = label.shape
        wp = w + 2 * r
        code = np.pad(np.where(anchor, compact, -1), r, constant_values=-1).ravel()
        feat = cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB).astype(np.float32) / self.sigma_colour
        if xyz is not None:
            pts = np.asarray(xyz, np.float32)
            valid = np.isfinite(pts).all(-1) & (pts[..., 2] > 0)
            pts = np.where(valid[..., None], pts / self.sigma_xyz, 0.0).astype(np.float32)
            # a 7th channel: 1 with depth; the 3-D term counts where both pixels have depth
            feat = np.concatenate([feat, pts, valid[..., None].astype(np.float32)], -1)
        # channels first: a gather gives contiguous rows, one per channel
        feat = np.ascontiguousarray(np.pad(feat, ((r, r), (r, r), (0, 0))).reshape(-1, feat.shape[-1]).T)
        idx = (ys + r) * wp + (xs + r)
        own = np.take(feat, idx, axis=1)
        k = len(present)
        votes = np.zeros(len(idx) * k, np.float32)  # (band pixels, K), flat
        base = np.arange(len(idx)) * k
        d2 = np.empty(len(idx), np.float32)
        for dy, dx in _offsets(r, self.step):
            n = idx + (dy * wp + dx)
            c = code[n]
            diff = np.take(feat, n, axis=1)
            diff -= own
            diff *= diff
            np.add(diff[0], diff[1], out=d2)
            d2 += diff[2]
            if xyz is not None:
                # the 3-D term where both pixels have depth: diff[6] is 0 where both or neither has
                both = own[6] - own[6] * diff[6]
                d2 += (diff[3] + diff[4] + diff[5]) * both
            d2 += (dy * dy + dx * dx) / self.sigma_px ** 2
            d2 *= -0.5
            wgt = np.exp(d2)
            wgt *= c >= 0  # not an anchor (c = -1): no vote
            votes[base + np.maximum(c, 0)] += wgt
        votes = votes.reshape(-1, k)
        rows = np.arange(len(idx))
        best = votes.argmax(1)
        reached = votes[rows, best] > 0
        out = label.copy()
        out[ys[reached], xs[reached]] = present[best[reached]].astype(label.dtype)
        return out
