"""Which candidate plane is the table: the one a segmenter's objects stand on, scored on
evidence, not the highest large plane.

Close to a cluttered table, a large box and objects lying flat cover much of the view and a
plane through their tops can hold more pixels than what is left of the table, and it is the
highest. Its inliers, though, lie inside the objects' masks, and the objects lie at or below
it; the table's inliers lie mostly outside the masks, and the objects stand on it, above it.
A wall or the floor under the table lies outside the masks too, but the objects float high
above them. :func:`plane_evidence` counts these for one candidate, :func:`choose_table` ranks
the candidates by it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from .table_plane import TablePlane, check_xyz, valid_points

__all__ = ["PlaneEvidence", "choose_table", "explained_objects", "lies_on", "plane_evidence"]


@dataclass(frozen=True)
class PlaneEvidence:
    """What speaks for and against one candidate plane being the table of a label map.

    Attributes:
        standing: objects standing on it: at least ``min_support`` of their valid points higher
            than ``min_height`` above it and over the table's hull, and their lowest points (the
            5th percentile of their heights) within ``rest_height`` of it, above or under it
            (:func:`msm_plugin.geometry.objects_standing` counts those far under it too).
        above: objects with at least ``min_support`` of their valid points higher than
            ``min_height`` above it and over its hull, and their lowest points within
            ``max_height`` of it (standing, or with masks that miss their lowest centimetres;
            not floating high above it as over a wall or the floor under the table).
        below: objects with more than half of their valid points lower than ``min_height``
            under it and over its hull (under a plane through the objects' tops).
        outside: pixels of its table-top patch outside every object's mask.
        inside: pixels of its table-top patch inside the masks.
        clutter: valid pixels outside the masks, over its hull and higher than ``rest_height``
            above it (under a wall or a floor taken for the table lies the real table).
    """

    standing: int
    above: int
    below: int
    outside: int
    inside: int
    clutter: int

    def key(self) -> Tuple[int, int, int]:
        """The ranking (larger is better): objects standing on it less objects under it; then
        objects above it less those under it; then its patch outside the masks less clutter."""
        return (self.standing - self.below, self.above - self.below, self.outside - self.clutter)


def plane_evidence(plane: TablePlane, xyz: np.ndarray, objects: np.ndarray, *, min_height: float = 0.01,
                   min_support: float = 0.3, rest_height: float = 0.05, max_height: float = 0.5) -> PlaneEvidence:
    """The :class:`PlaneEvidence` of ``plane`` for the (H, W) int label map ``objects`` (0
    background, ids > 0 instances) of (H, W, 3) ``xyz`` (metres)."""
    xyz = check_xyz(xyz)
    objects = np.asarray(objects)
    if objects.shape != xyz.shape[:2]:
        raise ValueError(f"objects: expected a label map of shape {xyz.shape[:2]} (that of xyz), got {objects.shape}")
    masks = objects > 0
    valid = valid_points(xyz)
    inside = int((plane.support & masks).sum())
    outside = int(plane.support.sum()) - inside
    rest = valid & ~masks
    clutter = 0
    if rest.any():
        pts = xyz[rest].astype(np.float64)
        high = plane.height(pts) > rest_height
        if high.any():
            clutter = int(plane.over_table(pts[high]).sum())
    standing = above = below = 0
    sel = valid & masks
    if sel.any():
        ids = objects[sel].astype(np.int64)
        points = xyz[sel].astype(np.float64)
        height = plane.height(points)
        over = plane.over_table(points)
        supported = (height > min_height) & over
        under = (height < -min_height) & over
        order = np.argsort(ids, kind="stable")
        ids, height, supported, under = ids[order], height[order], supported[order], under[order]
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        for start, n in zip(starts.tolist(), np.diff(np.r_[starts, len(ids)]).tolist()):
            part = slice(start, start + n)
            if supported[part].sum() >= min_support * n:
                lowest = np.percentile(height[part], 5)
                above += bool(lowest <= max_height)
                # resting on it: its lowest points near it, neither high above nor far under it
                # (an object beside a box reaches down past the box's top to the table)
                standing += bool(-rest_height <= lowest <= rest_height)
            below += bool(under[part].sum() > 0.5 * n)
    return PlaneEvidence(standing=standing, above=above, below=below, outside=outside, inside=inside,
                         clutter=clutter)


# Points of a candidate's table-top patch sampled to test whether it lies on another candidate.
_SAMPLE = 2000


def lies_on(top: TablePlane, base: TablePlane, xyz: np.ndarray, *, min_height: float = 0.01,
            max_height: float = 0.5) -> bool:
    """Whether ``top``'s table-top patch lies on ``base``: most of its points (a sample) higher
    than ``min_height`` and at most ``max_height`` above ``base``, over its hull. Such a surface
    is a face of something standing on ``base`` (a box's top or side, a book), within an
    object's size of it; the table lies on the floor from much higher."""
    xyz = check_xyz(xyz)
    points = xyz[top.support]
    if len(points) > _SAMPLE:
        points = points[np.linspace(0, len(points) - 1, _SAMPLE).astype(np.int64)]
    points = points.astype(np.float64)
    height = base.height(points)
    on = (height > min_height) & (height <= max_height)
    on[on] = base.over_table(points[on])
    return bool(len(points) and on.mean() > 0.5)


def choose_table(candidates: Sequence[TablePlane], xyz: np.ndarray, objects: np.ndarray, *,
                 min_height: float = 0.01, min_support: float = 0.3, rest_height: float = 0.05,
                 max_height: float = 0.5, eligible: Optional[Sequence[bool]] = None,
                 use_tolerance: bool = False) -> int:
    """The index of the table among ``candidates`` (in the fit's order) for the label map
    ``objects``, by :class:`PlaneEvidence`: of the eligible candidates, those that lie on no
    other one (:func:`lies_on`, the other not on them) with more objects above it (a box's top
    or face, not the table under the box), the one of the largest
    :meth:`PlaneEvidence.key`; ties go
    to the earlier candidate. ``eligible``: (K,) bool, the candidates that may be chosen (None:
    all; the first always may); ``use_tolerance``: a point is above or under a candidate beyond
    ``min_height`` or the candidate's own tolerance, whichever is larger."""
    if not len(candidates):
        raise ValueError("choose_table: no candidate planes")
    lift = [max(min_height, c.tolerance) if use_tolerance else min_height for c in candidates]
    allowed = [k for k in range(len(candidates)) if k == 0 or eligible is None or eligible[k]]
    evidence = {k: plane_evidence(candidates[k], xyz, objects, min_height=lift[k], min_support=min_support,
                                  rest_height=rest_height, max_height=max_height) for k in allowed}
    def on(a: int, b: int) -> bool:
        return lies_on(candidates[a], candidates[b], xyz, min_height=lift[b], max_height=max_height)

    # a top on a base: it lies on the base and the base not on it (planes that cross do both)
    pool = [a for a in allowed
            if not any(b != a and evidence[b].above > evidence[a].above and on(a, b) and not on(b, a)
                       for b in allowed)] or allowed
    return max(pool, key=lambda k: (evidence[k].key(), -k))


def _point_shares(plane: TablePlane, xyz: np.ndarray, objects: np.ndarray, test) -> tuple:
    """(ids, n, hits) of ``objects`` (an (H, W) int label map of (H, W, 3) ``xyz``): its ids > 0,
    and per id (indexed by id) its valid points and how many of them pass ``test(plane, points)``
    ((P, 3) float64 metres -> (P,) bool)."""
    xyz = check_xyz(xyz)
    objects = np.asarray(objects)
    if objects.shape != xyz.shape[:2]:
        raise ValueError(f"objects: expected a label map of shape {xyz.shape[:2]} (that of xyz), got {objects.shape}")
    ids = np.unique(objects[objects > 0])
    n = np.zeros(int(ids.max(initial=0)) + 1)
    hits = np.zeros(len(n))
    valid = valid_points(xyz) & (objects > 0)
    if valid.any():
        labels = objects[valid].astype(np.int64)
        passed = test(plane, xyz[valid].astype(np.float64))
        n = np.bincount(labels, minlength=len(n)).astype(np.float64)
        hits = np.bincount(labels, weights=passed.astype(np.float64), minlength=len(n))
    return ids, n, hits


def explained_objects(plane: TablePlane, xyz: np.ndarray, objects: np.ndarray, *, min_height: float = 0.01) -> int:
    """The number of instances of ``objects`` (an (H, W) int label map of (H, W, 3) ``xyz``)
    that ``plane`` explains as the table would: more than half of their valid points lie over
    the table's hull, on it or above it (no lower than ``min_height`` under it): objects standing
    on it, or masks on its bare top. Instances without valid depth count as explained (the depth
    says nothing against them). A plane that is no table, or a table whose visible top does not
    reach under the objects, leaves most of them beside, beyond or under it: unexplained."""
    ids, n, hits = _point_shares(plane, xyz, objects,
                                 lambda p, pts: p.over_table(pts) & (p.height(pts) >= -min_height))
    return int(sum(1 for i in ids.tolist() if n[i] == 0 or hits[i] > 0.5 * n[i]))


def beyond_hull_ids(plane: TablePlane, xyz: np.ndarray, objects: np.ndarray, *, min_height: float = 0.01) -> list:
    """The ids of ``objects`` (an (H, W) int label map of (H, W, 3) ``xyz``) that stand above
    ``plane`` beyond the table's hull: most of their valid points lie outside the hull and
    above the plane by more than ``min_height`` (an object on a large box or a shelf whose top
    hides the table under it; also a patch of a wall)."""
    ids, n, hits = _point_shares(plane, xyz, objects,
                                 lambda p, pts: ~p.over_table(pts) & (p.height(pts) > min_height))
    return [int(i) for i in ids.tolist() if n[i] > 0 and hits[i] > 0.5 * n[i]]
