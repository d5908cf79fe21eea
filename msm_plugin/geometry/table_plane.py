"""The supporting table plane of an organised point cloud: a seeded, vectorised RANSAC fit and
the table's extent.

A plane is ``n . p + offset = 0`` with a unit normal ``n`` that points to the camera side
(the camera, at the origin, has height ``offset > 0``), so points on objects standing on the
table have a positive height. The table's extent is the convex hull, in plane coordinates, of
the largest image-connected patch of inliers: a point is "over the table" when its orthogonal
projection onto the plane falls inside that hull, which holds for every pixel of an object
standing on the table, also the pixels that the image shows above the table's far edge.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import cv2
import numpy as np

from msm_plugin.utils.arrays import as_numpy

__all__ = ["TOLERANCE_SIGMAS", "TablePlane", "check_xyz", "fit_table_plane", "objects_standing", "refit_tolerance",
           "residual_scale", "table_plane_candidates", "table_top", "valid_points"]


def valid_points(xyz: np.ndarray) -> np.ndarray:
    """(H, W) bool: finite points with depth z > 0 (depth 0 means no reading)."""
    xyz = np.asarray(xyz)
    return np.isfinite(xyz).all(-1) & (xyz[..., 2] > 0)


def check_xyz(xyz, name: str = "xyz") -> np.ndarray:
    """``xyz`` (a NumPy array or torch tensor) as an (H, W, 3) array; ValueError otherwise."""
    xyz = as_numpy(xyz)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"{name}: expected an organised (H, W, 3) point cloud in metres, got shape {xyz.shape}")
    return xyz


@dataclass(frozen=True)
class TablePlane:
    """A fitted table plane.

    Attributes:
        normal: (3,) unit normal, pointing to the camera side.
        offset: plane offset d of ``normal . p + d = 0``, in metres (the camera's height above it).
        inliers: (H, W) bool, valid points within the fit's distance threshold of the plane.
        support: (H, W) bool, the largest 8-connected patch of ``inliers`` (the table top).
        origin: (3,) a point on the plane (the projected centroid of ``support``).
        axes: (2, 3) orthonormal in-plane directions; plane coordinates are ``(p - origin) @ axes.T``.
        hull: (V, 2) the convex hull of ``support`` in plane coordinates, counter-clockwise.
        rms: root-mean-square distance of the ``support`` points to the plane, metres.
        tolerance: the inlier distance of ``inliers``, metres (the fit's ``distance_threshold``,
            or the one :func:`refit_tolerance` estimated from the plane's residuals).
    """

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    support: np.ndarray
    origin: np.ndarray
    axes: np.ndarray
    hull: np.ndarray
    rms: float
    tolerance: float = 0.01

    def height(self, xyz: np.ndarray) -> np.ndarray:
        """(...,) signed distance of (..., 3) points to the plane, positive on the camera side."""
        return np.asarray(xyz, dtype=np.float64) @ self.normal + self.offset

    def over_table(self, xyz: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """(...,) bool: the orthogonal projection of (..., 3) points lies inside the table's hull
        (or within ``margin`` metres of it). Says nothing about height or validity."""
        uv = (np.asarray(xyz, dtype=np.float64) - self.origin) @ self.axes.T
        return _hull_distance(self.hull, uv) >= -margin

    def region(self, xyz: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """(H, W) bool "table region": valid pixels of (H, W, 3) ``xyz`` over the table."""
        xyz = check_xyz(xyz)
        out = np.zeros(xyz.shape[:2], dtype=bool)
        valid = valid_points(xyz)
        out[valid] = self.over_table(xyz[valid], margin=margin)
        return out


_HULL_BLOCK = 1 << 20  # point-edge pairs per block of _hull_distance


def _hull_distance(hull: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(...,) distance inside a counter-clockwise convex polygon (V, 2) of points (..., 2):
    the smallest distance to an edge line, negative outside."""
    if len(hull) < 3:
        return np.full(uv.shape[:-1], -np.inf)
    a = hull
    edge = np.roll(hull, -1, axis=0) - a
    length = np.linalg.norm(edge, axis=1)
    keep = length > 0
    a, edge, length = a[keep], edge[keep], length[keep]
    inward = np.stack([-edge[:, 1], edge[:, 0]], axis=1) / length[:, None]  # left of each edge
    flat = uv.reshape(-1, 2)
    dist = np.empty(len(flat))
    # all edges of a block of points in one product: (n, V) distances to the edge lines; blocks
    # keep the memory at a few MB (a noisy table's hull has a hundred vertices or more)
    offsets = np.einsum("ij,ij->i", a, inward)  # (V,): edge line k is {p : p . inward_k = offsets_k}
    step = max(1, _HULL_BLOCK // len(a))
    for start in range(0, len(flat), step):
        dist[start:start + step] = (flat[start:start + step] @ inward.T - offsets).min(axis=1)
    return dist.reshape(uv.shape[:-1])


def _plane_through(points: np.ndarray):
    """Least-squares plane (normal (3,), offset) of (M, 3) points."""
    centroid = points.mean(axis=0)
    # the normal is the direction of least variance
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2]
    return normal, -float(normal @ centroid)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return mask.copy()
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest


def _ransac_plane(points: np.ndarray, rng: np.random.Generator, *, distance_threshold: float,
                  num_iterations: int, max_sample_points: int, refine_steps: int):
    """(normal (3,), offset) of the plane with the most inliers among (M, 3) ``points``, or None
    when every sampled triple is collinear. All hypotheses are scored at once on a subset."""
    sample = points if len(points) <= max_sample_points else points[rng.choice(len(points), max_sample_points,
                                                                                replace=False)]
    triples = points[rng.integers(0, len(points), size=(num_iterations, 3))]  # (I, 3, 3)
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    proper = norms > 1e-12
    if not proper.any():
        return None
    normals = normals[proper] / norms[proper, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[proper, 0])
    # scored in float32 (twice as fast; a distance within float32 rounding of the threshold is a
    # tie either way), refitted below in float64
    distances = sample.astype(np.float32) @ normals.T.astype(np.float32)
    distances += offsets.astype(np.float32)
    counts = (np.abs(distances, out=distances) < distance_threshold).sum(axis=0)  # (I,)
    best = int(np.argmax(counts))
    normal, offset = normals[best], float(offsets[best])
    for _ in range(refine_steps):
        close = np.abs(points @ normal + offset) < distance_threshold
        if close.sum() < 3:
            break
        normal, offset = _plane_through(points[close])
    if offset < 0:  # the camera (origin) on the positive side
        normal, offset = -normal, -offset
    return normal, offset


def _table(xyz: np.ndarray, normal: np.ndarray, offset: float, inliers: np.ndarray, support: np.ndarray,
           tolerance: float) -> TablePlane:
    """The TablePlane of a plane and its table-top patch ``support`` (H, W) bool of ``xyz``."""
    top = xyz[support].astype(np.float64)
    centroid = top.mean(axis=0)
    origin = centroid - (centroid @ normal + offset) * normal
    # in-plane axes: any orthonormal pair; seeded from the camera axis least aligned with n
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    axes = np.stack([e1, e2])
    uv = (top - origin) @ axes.T
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) >= 3:
        signed_area = np.sum(hull[:, 0] * np.roll(hull[:, 1], -1) - np.roll(hull[:, 0], -1) * hull[:, 1])
        if signed_area < 0:
            hull = hull[::-1].copy()
    rms = float(np.sqrt(np.mean((top @ normal + offset) ** 2)))
    return TablePlane(normal=normal, offset=offset, inliers=inliers, support=support, origin=origin,
                      axes=axes, hull=hull, rms=rms, tolerance=float(tolerance))


# The inlier tolerance of refit_tolerance: this many robust standard deviations of the plane's
# residuals (a Gaussian's 3 sigma hold 99.7 % of it; a uniform quantisation error of +-a, whose
# robust sigma is 0.74 a, lies inside 2.2 a).
TOLERANCE_SIGMAS = 3.0
_SCALE_SAMPLE = 50000  # points of refit_tolerance's scale estimate


def residual_scale(distances: np.ndarray) -> float:
    """A robust standard deviation of (N,) distances: 1.4826 times their median absolute
    deviation (the standard deviation of Gaussian noise; outliers up to half leave it near)."""
    d = np.asarray(distances, dtype=np.float64).ravel()
    if d.size == 0:
        return 0.0
    return 1.4826 * float(np.median(np.abs(d - np.median(d))))


def refit_tolerance(plane: TablePlane, xyz: np.ndarray, *, min_tolerance: float = 0.005,
                    max_tolerance: float = 0.03, exclude: Optional[np.ndarray] = None,
                    steps: int = 3) -> TablePlane:
    """``plane`` with an inlier tolerance that fits the sensor: estimated from the plane's own
    residuals instead of a fixed distance.

    Each step takes the valid points within the current tolerance of the plane (at first the
    plane's own, the fit's ``distance_threshold``) and sets the tolerance to
    :data:`TOLERANCE_SIGMAS` times their robust scale (:func:`residual_scale`), clipped to
    [``min_tolerance``, ``max_tolerance``]: it narrows on a clean frame and widens, step by
    step, on coarse depth (8-bit, 5 mm steps) or a far structured-light camera's noise. The
    plane itself stays (a refit to a wider band could pull a box's top onto the table below it),
    and so does its tolerance when the estimate reaches ``max_tolerance``: residuals that do not
    settle under it are no flat surface's (a candidate through clutter), not a noisier sensor.

    Args:
        plane: a candidate plane (:func:`table_plane_candidates`).
        xyz: (H, W, 3) points in metres.
        exclude: optional (H, W) bool of points left out of the estimate (the objects' masks:
            their lowest centimetres are no table); the inliers are counted over all points.
    Returns a new :class:`TablePlane` (its ``tolerance`` the estimate; inliers, table-top patch
    and hull recomputed), or ``plane`` when too few points lie near it.
    """
    xyz = check_xyz(xyz)
    if not 0 < min_tolerance <= max_tolerance:
        raise ValueError(f"refit_tolerance: need 0 < min_tolerance <= max_tolerance, got {min_tolerance}, "
                         f"{max_tolerance}")
    usable = valid_points(xyz)
    used = usable if exclude is None else usable & ~np.asarray(exclude, dtype=bool)
    sample = xyz[used]
    if len(sample) > _SCALE_SAMPLE:  # the scale from an even sample of the points (a few ms)
        sample = sample[np.linspace(0, len(sample) - 1, _SCALE_SAMPLE).astype(np.int64)]
    d = np.abs(plane.height(sample))
    start = tolerance = float(np.clip(plane.tolerance, min_tolerance, max_tolerance))
    for _ in range(steps):
        near = d[d < tolerance]
        if len(near) < 3:
            return plane
        # the scale of the signed distances is that of the absolute ones mirrored: use both signs
        new = float(np.clip(TOLERANCE_SIGMAS * residual_scale(np.r_[near, -near]), min_tolerance, max_tolerance))
        if new >= max_tolerance:
            return plane  # residuals that do not settle under the cap: no flat surface, the fit's own stays
        if new == tolerance:
            break
        tolerance = new
    if tolerance == start == plane.tolerance:
        return plane
    distance = np.full(usable.shape, np.inf)
    distance[usable] = np.abs(plane.height(xyz[usable]))
    inliers = distance < tolerance
    support = _largest_component(inliers)
    if not support.any():
        return plane
    return _table(xyz, np.asarray(plane.normal, np.float64), float(plane.offset), inliers, support,
                  tolerance=tolerance)


def table_top(plane: TablePlane, xyz: np.ndarray, support: np.ndarray) -> TablePlane:
    """``plane`` with (H, W) bool ``support`` (a part of its inliers) as its table top, and the
    origin, hull and rms that follow from it; the plane's own ``inliers`` stay. ``plane`` as it
    is when ``support`` holds none."""
    support = np.asarray(support, dtype=bool) & plane.inliers
    if not support.any():
        return plane
    return _table(check_xyz(xyz), np.asarray(plane.normal, np.float64), float(plane.offset), plane.inliers, support,
                  tolerance=plane.tolerance)


def objects_standing(plane: TablePlane, xyz: np.ndarray, objects: np.ndarray, *, min_height: float = 0.01,
                     min_support: float = 0.3, rest_height: float = 0.05) -> int:
    """The number of instances of ``objects`` that stand on ``plane``: at least ``min_support``
    of their valid points lie higher than ``min_height`` above it and over the table, and their
    lowest points (the 5th percentile of their heights) within ``rest_height`` of it.

    A table holds the objects a segmenter found; a book's top, a box face, a wall or the floor
    under the table holds few of them: the objects lie beside or under it, or stand far above.

    Args:
        plane: a candidate plane.
        xyz: (H, W, 3) points, metres.
        objects: (H, W) int label map at xyz's size (0 background, ids > 0 instances).
    """
    xyz = check_xyz(xyz)
    objects = np.asarray(objects)
    if objects.shape != xyz.shape[:2]:
        raise ValueError(f"objects: expected a label map of shape {xyz.shape[:2]} (that of xyz), got {objects.shape}")
    valid = valid_points(xyz) & (objects > 0)
    ids = objects[valid].astype(np.int64)
    if ids.size == 0:
        return 0
    points = xyz[valid].astype(np.float64)
    height = plane.height(points)
    supported = (height > min_height) & plane.over_table(points)
    order = np.argsort(ids, kind="stable")
    ids, height, supported = ids[order], height[order], supported[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    counts = np.diff(np.r_[starts, len(ids)])
    standing = 0
    for start, n in zip(starts.tolist(), counts.tolist()):
        if supported[start:start + n].sum() >= min_support * n and \
                np.percentile(height[start:start + n], 5) <= rest_height:
            standing += 1
    return standing


def table_plane_candidates(
    xyz: np.ndarray,
    valid: Optional[np.ndarray] = None,
    *,
    distance_threshold: float = 0.01,
    num_iterations: int = 256,
    max_sample_points: int = 20000,
    refine_steps: int = 2,
    num_candidates: int = 3,
    min_relative_support: float = 0.25,
    max_tilt_deg: float = 15.0,
    seed: int = 0,
) -> List[TablePlane]:
    """The candidate planes of :func:`fit_table_plane` (same arguments), the table first: the
    rest follow in the rule's order (the eligible ones, then the others, each highest first)."""
    xyz = check_xyz(xyz)
    usable = valid_points(xyz)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != usable.shape:
            raise ValueError(f"valid: expected shape {usable.shape} (that of xyz), got {valid.shape}")
        usable &= valid
    if num_iterations < 1 or distance_threshold <= 0 or num_candidates < 1:
        raise ValueError(f"need num_iterations >= 1, distance_threshold > 0 and num_candidates >= 1, got "
                         f"{num_iterations}, {distance_threshold}, {num_candidates}")
    points = xyz[usable].astype(np.float64)
    if len(points) < 3:
        raise ValueError(f"fit_table_plane: {len(points)} valid points, need at least 3")
    rng = np.random.default_rng(seed)
    left = np.ones(len(points), dtype=bool)
    candidates = []  # (normal, offset, inliers (H, W), support (H, W))
    for _ in range(num_candidates):
        if left.sum() < 3:
            break
        found = _ransac_plane(points[left], rng, distance_threshold=distance_threshold,
                              num_iterations=num_iterations, max_sample_points=max_sample_points,
                              refine_steps=refine_steps)
        if found is None:
            if not candidates:
                raise ValueError("fit_table_plane: every sampled point triple is collinear; the points span no plane")
            break
        normal, offset = found
        close = np.abs(points @ normal + offset) < distance_threshold
        inliers = np.zeros(usable.shape, dtype=bool)
        inliers[usable] = close
        support = _largest_component(inliers)
        if support.any():
            candidates.append((normal, offset, inliers, support))
        left &= ~close
    if not candidates:
        raise ValueError("fit_table_plane: no plane has points within distance_threshold of it")
    largest = max(candidates, key=lambda c: c[3].sum())
    cos_tilt = np.cos(np.deg2rad(max_tilt_deg))
    eligible = [abs(float(c[0] @ largest[0])) >= cos_tilt and c[3].sum() >= min_relative_support * largest[3].sum()
                for c in candidates]
    order = sorted(range(len(candidates)), key=lambda k: (not eligible[k], candidates[k][1]))
    return [_table(xyz, *candidates[k], tolerance=distance_threshold) for k in order]


def fit_table_plane(
    xyz: np.ndarray,
    valid: Optional[np.ndarray] = None,
    *,
    distance_threshold: float = 0.01,
    num_iterations: int = 256,
    max_sample_points: int = 20000,
    refine_steps: int = 2,
    num_candidates: int = 3,
    min_relative_support: float = 0.25,
    max_tilt_deg: float = 15.0,
    seed: int = 0,
) -> TablePlane:
    """Fit the table plane of an organised point cloud.

    RANSAC (all hypotheses scored at once on a random subset of points, then least-squares
    refits on the inliers) finds up to ``num_candidates`` planes one after another, each on the
    points the previous ones left. A visible floor can hold more pixels than the table, so the
    table is taken as the highest one (the nearest to the camera along its normal) of the
    candidates that are parallel to the largest within ``max_tilt_deg`` and whose table-top
    patch has at least ``min_relative_support`` of the largest one's pixels
    (:func:`table_plane_candidates` returns them all).

    Args:
        xyz: (H, W, 3) points in metres, camera frame; z <= 0 or non-finite means no reading.
        valid: optional (H, W) bool of the points to use (and'ed with the valid readings).
        distance_threshold: inlier distance to the plane, metres (1 cm: a few times the
            RealSense noise on a table at about 1 m).
        num_iterations: RANSAC hypotheses per plane (three random points each).
        max_sample_points: hypotheses are scored on at most this many random points.
        refine_steps: least-squares refits on the inliers of the current plane.
        num_candidates, min_relative_support, max_tilt_deg: the choice among several planes
            (``num_candidates=1``: the plane with the most inliers).
        seed: seed of the random sampling (the fit is deterministic for a seed).
    Returns a :class:`TablePlane`. Raises ValueError with fewer than 3 valid points or when no
    hypothesis is a proper plane (all samples collinear).
    """
    return table_plane_candidates(xyz, valid, distance_threshold=distance_threshold, num_iterations=num_iterations,
                                  max_sample_points=max_sample_points, refine_steps=refine_steps,
                                  num_candidates=num_candidates, min_relative_support=min_relative_support,
                                  max_tilt_deg=max_tilt_deg, seed=seed)[0]
