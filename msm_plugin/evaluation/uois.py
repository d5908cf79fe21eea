"""UOIS metrics of one image: overlap and boundary P/R/F, %75 and mIoU (vectorised).

The definition (docs/EVALUATION.md) is the one every UOIS paper since UOIS-Net uses:
Hungarian matching of ground-truth and predicted objects on the pairwise F-measure, the
DAVIS boundary ("seg2bmap") with a disk tolerance of ceil(0.003 * diagonal) pixels.

Instead of one Python loop per (object, object) pair, all pair intersections come from a
single bincount, all object boundaries from one comparison of shifted label maps, and only
the matched pairs are dilated, each inside the small window that holds both boundaries.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from msm_plugin.utils.arrays import as_numpy

__all__ = [
    "COUNT_KEYS",
    "METRIC_KEYS",
    "ObjectMatching",
    "boundary_tolerance",
    "disk_kernel",
    "match_objects",
    "summarise_uois",
    "uois_metrics",
]

#: The fraction-valued keys of :func:`uois_metrics` (papers report them x100).
METRIC_KEYS = (
    "overlap_p",
    "overlap_r",
    "overlap_f",
    "boundary_p",
    "boundary_r",
    "boundary_f",
    "percent_75",
    "miou",
)

def boundary_tolerance(height: int, width: int) -> int:
    """Disk radius of the boundary tolerance: ceil(0.003 * sqrt(H^2 + W^2)) pixels."""
    return int(math.ceil(0.003 * math.sqrt(height * height + width * width)))


def disk_kernel(radius: int) -> np.ndarray:
    """(2r+1, 2r+1) uint8 disk, 1 where x^2 + y^2 <= r^2."""
    y, x = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    return (x * x + y * y <= radius * radius).astype(np.uint8)


def _as_label_map(x: Any, name: str) -> np.ndarray:
    """Validate a (H, W) label map (numpy array or torch tensor) and return it as int64."""
    arr = as_numpy(x)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a (H, W) label map, got shape {tuple(arr.shape)}")
    kind = arr.dtype.kind
    if kind == "b":
        return arr.astype(np.int64)
    if kind == "f":
        integral = np.isfinite(arr) & (arr == np.floor(arr))
        if not integral.all():
            bad = arr[~integral].flat[0].item()
            raise TypeError(f"{name}: labels must be integers, found the value {bad!r}")
    elif kind not in "iu":
        raise TypeError(f"{name}: labels must be integers, got dtype {arr.dtype}")
    if arr.size and kind in "if":
        low = arr.min()
        if low < 0:
            raise ValueError(f"{name}: labels must be non-negative, found {low.item()}")
    if arr.dtype == np.uint64 and arr.size and arr.max() > np.iinfo(np.int64).max:
        raise ValueError(f"{name}: label {arr.max()} does not fit in int64")
    return arr.astype(np.int64, copy=False)


# Joint histograms with at most this many bins are dense; larger ones go through np.unique.
_DENSE_BINS = 1 << 22


def _small_labels(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-express a label map in the narrowest unsigned dtype.

    Returns:
        small: (H, W) uint8/uint16/int64 map of indices into ``values``.
        values: (K,) int64 original label of each index.
    """
    top = int(labels.max()) if labels.size else 0
    if top < 256:
        return labels.astype(np.uint8), np.arange(top + 1, dtype=np.int64)
    if top < 65536:
        return labels.astype(np.uint16), np.arange(top + 1, dtype=np.int64)
    values, inverse = np.unique(labels, return_inverse=True)
    dtype = np.uint8 if len(values) <= 256 else (np.uint16 if len(values) <= 65536 else np.int64)
    return inverse.reshape(labels.shape).astype(dtype), values.astype(np.int64)


def _joint_histogram(g_small: np.ndarray, kg: int, p_small: np.ndarray, kp: int):
    """Pixel counts of every (gt index, pred index) pair present: one histogram pass.

    Returns (gt index, pred index, count) arrays over the pairs with a nonzero count.
    """
    bins = kg * kp
    if bins <= 65536 and g_small.size < (1 << 24):
        # cv2's histogram of a uint16 image is exact (float32 counts, < 2^24 pixels) and
        # several times faster than np.bincount, which first widens to intp.
        key = g_small.astype(np.uint16) * np.uint16(kp)
        key += p_small
        counts = cv2.calcHist([key], [0], None, [bins], [0, bins]).ravel().astype(np.int64)
        nonzero = np.flatnonzero(counts)
        return nonzero // kp, nonzero % kp, counts[nonzero]
    key = g_small.astype(np.int64) * kp + p_small
    if bins <= _DENSE_BINS:
        counts = np.bincount(key.ravel(), minlength=bins)
        nonzero = np.flatnonzero(counts)
        return nonzero // kp, nonzero % kp, counts[nonzero]
    keys, counts = np.unique(key.ravel(), return_counts=True)
    return keys // kp, keys % kp, counts.astype(np.int64)


@dataclass(frozen=True)
class _Objects:
    """The objects of one label map, in increasing order of id.

    Attributes:
        ids: (n,) original ids.
        areas: (n,) pixel counts.
        index: (K,) object number 1..n of each small label index, 0 for non-objects.
    """

    ids: np.ndarray
    areas: np.ndarray
    index: np.ndarray


def _objects(values: np.ndarray, areas_by_index: np.ndarray, ignore: frozenset) -> _Objects:
    present = np.flatnonzero(areas_by_index)
    keep = present[[int(values[k]) not in ignore for k in present]] if len(present) else present
    index = np.zeros(len(values), dtype=np.int64)
    index[keep] = np.arange(1, len(keep) + 1)
    return _Objects(ids=values[keep], areas=areas_by_index[keep].astype(np.int64), index=index)


@dataclass(frozen=True)
class _Boundaries:
    """DAVIS boundary pixels of every object of a label map.

    Object k + 1 owns ``rows[starts[k]:ends[k]]``, ``cols[...]``; ``counts[k]`` pixels,
    inside the box ``boxes[k]`` = (row min, col min, row max, col max), None when empty.
    """

    rows: np.ndarray
    cols: np.ndarray
    starts: list
    ends: list
    counts: np.ndarray
    boxes: list

    def pixels(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.rows[self.starts[k] : self.ends[k]], self.cols[self.starts[k] : self.ends[k]]


def _object_boundaries(small: np.ndarray, index: np.ndarray, n: int) -> _Boundaries:
    """Boundaries b(X_k) of all objects of a (H, W) label map at once.

    b(X)(p) is 1 where X(p) differs from X at the east, south or south-east neighbour
    (neighbours outside the image are not compared). For X = (L == k) that is: L(p) == k and
    some neighbour differs from L(p), or L(p) != k and some neighbour equals k. So a pixel
    belongs to the boundary of its own object (when any neighbour differs) and to the
    boundary of each distinct neighbouring object other than its own; this includes pixels
    of other labels just above or left of an object.

    Args:
        small: (H, W) label indices; index: (K,) object number 1..n per label index, 0 if none.
    """
    height, width = small.shape
    flat = small.ravel()
    size = flat.size
    # Only pixels that differ from some neighbour can be on any boundary: find them with
    # contiguous comparisons of the flattened map (a row's last pixel has no east/south-east).
    differs = np.zeros(size, dtype=bool)
    east = flat[:-1] != flat[1:]
    east[width - 1 :: width] = False
    differs[:-1] = east
    if height > 1:
        differs[: size - width] |= flat[:-width] != flat[width:]
        south_east = flat[: size - width - 1] != flat[width + 1 :]
        south_east[width - 1 :: width] = False
        differs[: size - width - 1] |= south_east
    idx = np.flatnonzero(differs)
    rows, cols = np.divmod(idx, width)
    own = flat[idx]
    has_e = cols < width - 1
    has_s = rows < height - 1
    # A missing neighbour is stood in for by the pixel itself: it never differs.
    lab_e = own.copy()
    lab_e[has_e] = flat[idx[has_e] + 1]
    lab_s = own.copy()
    lab_s[has_s] = flat[idx[has_s] + width]
    lab_se = own.copy()
    has_se = has_e & has_s
    lab_se[has_se] = flat[idx[has_se] + width + 1]
    obj_own, obj_e, obj_s, obj_se = index[own], index[lab_e], index[lab_s], index[lab_se]
    layers = (
        (obj_own, obj_own > 0),
        (obj_e, (lab_e != own) & (obj_e > 0)),
        (obj_s, (lab_s != own) & (lab_s != lab_e) & (obj_s > 0)),
        (obj_se, (lab_se != own) & (lab_se != lab_e) & (lab_se != lab_s) & (obj_se > 0)),
    )
    owners = np.concatenate([obj[m] for obj, m in layers])
    pixels = np.concatenate([idx[m] for _, m in layers])
    counts = np.bincount(owners, minlength=n + 1)[1:]
    # A stable sort of a narrow integer type is a radix sort in numpy.
    narrow = owners.astype(np.uint16) if n < 65536 else owners
    order = np.argsort(narrow, kind="stable")
    rows, cols = np.divmod(pixels[order], width)
    ends = np.cumsum(counts)
    starts = ends - counts
    boxes = [None] * n
    filled = np.flatnonzero(counts)
    if len(filled):
        first = starts[filled]
        # Each object's pixels are one contiguous run of the sorted arrays.
        corners = zip(
            np.minimum.reduceat(rows, first).tolist(),
            np.minimum.reduceat(cols, first).tolist(),
            np.maximum.reduceat(rows, first).tolist(),
            np.maximum.reduceat(cols, first).tolist(),
        )
        for k, box in zip(filled.tolist(), corners):
            boxes[k] = box
    return _Boundaries(rows, cols, starts.tolist(), ends.tolist(), counts, boxes)


def _boundary_hits(a: _Boundaries, ka: int, b: _Boundaries, kb: int, kernel: np.ndarray) -> tuple[int, int]:
    """(|b_a & dil(b_b)|, |b_b & dil(b_a)|) for object ka of ``a`` and object kb of ``b``.

    Both boundaries lie in the window spanned by their boxes, so dilating inside that window
    and reading the other set there gives the same counts as working on the whole image.
    """
    box_a, box_b = a.boxes[ka], b.boxes[kb]
    if box_a is None or box_b is None:
        return 0, 0
    y0, x0 = min(box_a[0], box_b[0]), min(box_a[1], box_b[1])
    h = max(box_a[2], box_b[2]) - y0 + 1
    w = max(box_a[3], box_b[3]) - x0 + 1
    rows_a, cols_a = a.pixels(ka)
    rows_b, cols_b = b.pixels(kb)
    ya, xa, yb, xb = rows_a - y0, cols_a - x0, rows_b - y0, cols_b - x0
    mask = np.zeros((h, w), dtype=np.uint8)
    mask[yb, xb] = 1
    a_hits = int(np.count_nonzero(cv2.dilate(mask, kernel)[ya, xa]))
    mask[yb, xb] = 0
    mask[ya, xa] = 1
    b_hits = int(np.count_nonzero(cv2.dilate(mask, kernel)[yb, xb]))
    return a_hits, b_hits


@dataclass(frozen=True)
class ObjectMatching:
    """Pairwise overlaps of ground-truth and predicted objects and their Hungarian matching.

    Attributes:
        gt_ids: (nG,) ground-truth object ids, increasing.
        pred_ids: (nP,) predicted object ids, increasing.
        gt_areas: (nG,) pixel counts; pred_areas: (nP,).
        intersections: (nG, nP) int64 |G_i & P_j|.
        f_measure: (nG, nP) float64 F_ij = 2pr / (p + r), 0 where p + r = 0.
        gt_index, pred_index: (min(nG, nP),) matched rows and columns (maximum total F).
    """

    gt_ids: np.ndarray
    pred_ids: np.ndarray
    gt_areas: np.ndarray
    pred_areas: np.ndarray
    intersections: np.ndarray
    f_measure: np.ndarray
    gt_index: np.ndarray
    pred_index: np.ndarray


def _prepare(pred: Any, gt: Any, ignore_labels: Iterable[int]):
    gt_map = _as_label_map(gt, "gt")
    pred_map = _as_label_map(pred, "pred")
    if gt_map.shape != pred_map.shape:
        raise ValueError(
            f"pred and gt label maps differ in shape: pred {pred_map.shape}, gt {gt_map.shape}"
        )
    ignore = frozenset(int(v) for v in ignore_labels)
    return pred_map, gt_map, ignore


def _analyse(pred: Any, gt: Any, ignore_labels: Iterable[int]):
    """Validated maps, their objects, pairwise overlaps and the matching."""
    pred_map, gt_map, ignore = _prepare(pred, gt, ignore_labels)
    g_small, g_values = _small_labels(gt_map)
    p_small, p_values = _small_labels(pred_map)
    kg, kp = len(g_values), len(p_values)
    gi, pi, counts = _joint_histogram(g_small, kg, p_small, kp)
    g_obj = _objects(g_values, np.bincount(gi, weights=counts, minlength=kg), ignore)
    p_obj = _objects(p_values, np.bincount(pi, weights=counts, minlength=kp), ignore)
    n_gt, n_pred = len(g_obj.ids), len(p_obj.ids)
    inter = np.zeros((n_gt + 1, n_pred + 1), dtype=np.int64)
    inter[g_obj.index[gi], p_obj.index[pi]] = counts
    inter = inter[1:, 1:]
    # The prec/rec form, as the definition states: 2TP/(|G|+|P|) can differ in the last bit.
    prec = inter / p_obj.areas[None, :].astype(np.float64)
    rec = inter / g_obj.areas[:, None].astype(np.float64)
    denom = prec + rec
    f = np.zeros_like(denom)
    np.divide(2 * prec * rec, denom, out=f, where=denom > 0)
    rows, cols = linear_sum_assignment(f, maximize=True)
    matching = ObjectMatching(g_obj.ids, p_obj.ids, g_obj.areas, p_obj.areas, inter, f, rows, cols)
    return matching, (g_small, g_obj.index), (p_small, p_obj.index)


def match_objects(pred: Any, gt: Any, ignore_labels: Iterable[int] = (0,)) -> ObjectMatching:
    """Pairwise intersections, F-measures and the maximum-total-F matching of two label maps.

    Args:
        pred: (H, W) predicted label map (numpy array or torch tensor, integer ids >= 0).
        gt: (H, W) ground-truth label map.
        ignore_labels: ids that are not objects (background; table/floor for UOIS-Net: (0, 1)).
    """
    return _analyse(pred, gt, ignore_labels)[0]


def _edge_case(n_gt: int, n_pred: int) -> dict:
    if n_gt == 0 and n_pred == 0:
        prec, rec, rest = 1.0, 1.0, 1.0
    elif n_pred == 0:
        prec, rec, rest = 1.0, 0.0, 0.0
    else:
        prec, rec, rest = 0.0, 1.0, 0.0
    return {
        "overlap_p": prec,
        "overlap_r": rec,
        "overlap_f": rest,
        "boundary_p": prec,
        "boundary_r": rec,
        "boundary_f": rest,
        "percent_75": rest,
        "miou": rest,
        "n_gt": n_gt,
        "n_pred": n_pred,
        "n_matched": 0,
    }


def _f_score(prec: float, rec: float) -> float:
    return 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0


def uois_metrics(pred: Any, gt: Any, ignore_labels: Iterable[int] = (0,)) -> dict:
    """UOIS metrics of one image.

    Args:
        pred: (H, W) predicted label map, numpy array or torch tensor of integer ids >= 0.
        gt: (H, W) ground-truth label map, same shape.
        ignore_labels: ids that are not objects; (0,) once table/floor are mapped to 0,
            (0, 1) for the UOIS-Net convention (1 = table).

    Returns:
        dict with the fractions in [0, 1] ``overlap_p``, ``overlap_r``, ``overlap_f``,
        ``boundary_p``, ``boundary_r``, ``boundary_f``, ``percent_75``, ``miou`` and the
        counts ``n_gt``, ``n_pred``, ``n_matched``. No prediction: P 1, R 0, rest 0; no
        ground truth: P 0, R 1, rest 0; neither: all 1. A boundary ratio whose denominator
        is 0 (an object that covers the whole image has no boundary) is 1.
    """
    m, (g_small, g_index), (p_small, p_index) = _analyse(pred, gt, ignore_labels)
    n_gt, n_pred = len(m.gt_ids), len(m.pred_ids)
    if n_gt == 0 or n_pred == 0:
        return _edge_case(n_gt, n_pred)
    rows, cols = m.gt_index, m.pred_index
    tp = int(m.intersections[rows, cols].sum())
    overlap_p = tp / int(m.pred_areas.sum())
    overlap_r = tp / int(m.gt_areas.sum())

    height, width = g_small.shape
    kernel = disk_kernel(boundary_tolerance(height, width))
    gb = _object_boundaries(g_small, g_index, n_gt)
    pb = _object_boundaries(p_small, p_index, n_pred)
    pred_hits = gt_hits = 0
    for i, j in zip(rows, cols):
        hits_p, hits_g = _boundary_hits(pb, int(j), gb, int(i), kernel)
        pred_hits += hits_p
        gt_hits += hits_g
    total_pb, total_gb = int(pb.counts.sum()), int(gb.counts.sum())
    boundary_p = pred_hits / total_pb if total_pb > 0 else 1.0
    boundary_r = gt_hits / total_gb if total_gb > 0 else 1.0

    union = int(m.pred_areas[cols].sum()) + int(m.gt_areas[rows].sum()) - tp
    return {
        "overlap_p": overlap_p,
        "overlap_r": overlap_r,
        "overlap_f": _f_score(overlap_p, overlap_r),
        "boundary_p": boundary_p,
        "boundary_r": boundary_r,
        "boundary_f": _f_score(boundary_p, boundary_r),
        "percent_75": int(np.count_nonzero(m.f_measure[rows, cols] > 0.75)) / n_gt,
        "miou": tp / union,
        "n_gt": n_gt,
        "n_pred": n_pred,
        "n_matched": len(rows),
    }


COUNT_KEYS = ("n_gt", "n_pred", "n_matched")


def summarise_uois(per_image: Iterable[dict], *, scale: float = 100.0) -> dict:
    """The dataset summary of per-image :func:`uois_metrics`: each metric's mean over the
    images (the published tables' convention: a mean of per-image values, not of pooled
    objects) times ``scale`` (100: percent; 1: fractions), the totals of the counts, and
    ``n_images``. Used by UOISEvaluator and tools/score_frames.py."""
    per_image = list(per_image)
    summary = {k: scale * float(np.mean([m[k] for m in per_image])) for k in METRIC_KEYS}
    summary["n_images"] = len(per_image)
    for key in COUNT_KEYS:
        summary[key] = int(sum(m[key] for m in per_image))
    return summary
