"""Test-time refinement of a model's instances with the table plane: the model decides which
pixels form which object, the depth decides where an object ends.

A model trained on synthetic scenes gets the *identity* of objects right more often than
their *outline* on a real frame (outlines come out blurred by the model's input size, and
masks spill onto the table), and it puts masks where a real frame differs most from its
training data (missing depth at the border, walls, the table's edge). The depth of a real
frame, on the other hand, marks an object's extent sharply wherever it stands on the table.
:class:`TableRefiner` combines the two:

1. fit the table plane (RANSAC, :func:`fit_table_plane`): of a few candidate planes, each with
   an inlier tolerance from its own residuals (:func:`msm_plugin.geometry.refit_tolerance`),
   the one the evidence of the model's instances favours (:meth:`TableRefiner.fit_plane`,
   :func:`msm_plugin.geometry.choose_table`: not a face of something standing on another
   candidate, the most instances standing on it and above it, the fewest under it; depth alone
   takes a large book's top, a close-up's box face or a wall for the table, and every object
   then lies beside, under or in front of it); without a plane the label map is returned as
   it is;
2. the *support* of the frame: valid points higher than ``min_height`` (or the plane's
   tolerance, if larger) above the plane and over the table, split into 3-D connected
   components (msm_plugin.geometry, as the classical baseline
   msm_plugin.baselines.PlaneComponents does: an object's lowest ``min_height`` counts as
   table);
3. a model instance with too little support among its valid pixels (on the table top, the
   floor, a wall, the missing-depth border) is dropped (with ``depthless_fraction``, one with
   valid depth on too few of its pixels to judge keeps its learned mask; one it keeps whose
   valid pixels are mostly support keeps its whole learned mask, unsplit: the depth it lacks is
   more of it, an object nearer than the sensor's minimum range);
4. every support component goes to the kept instances that cover it: to one instance whole,
   split between several by their masks (touching objects that depth alone merges; a pixel
   no mask covers goes to the nearest covered one), or, covered by none, it becomes an object
   of its own (one the model missed) when it lies inside the table's hull and is object-sized
   (``strict_additions``: not a wall patch or a fixture that the hull cuts; ``max_added_height``:
   no taller than a tabletop object, not a robot arm reaching into the view). With
   ``partial_takes``, a component that no mask covers a fair share of (a board that an
   object's corner touches) or that is taller than ``max_added_height`` (an arm whose base a
   mask covers) goes to no instance whole: each takes only what its mask covers. A split the model
   made is kept: objects side by side at one depth meet without a depth step, so its absence
   is no evidence of one object. Two masks of a component are joined only on positive
   evidence that a print cut one surface:
   the smaller is largely enclosed by the larger (at least ``min_enclosure`` of its outline's
   pixel pairs lie on their common border) or, given the frame's colours, the two share a
   stretch of border (``min_shared_border`` of the smaller's outline) and the same colours
   (the Bhattacharyya coefficient of their L*a*b* histograms at least
   ``min_colour_similarity``: a large printed box that the model cut in two halves), and the
   surface runs on across the border, with
   no depth step (fewer than ``min_edge_share`` of the pixel pairs across it lie more than
   ``edge_factor`` times the component's median neighbour spacing apart) and no crease (the
   surface normals ``normal_offset`` pixels into either side differ by more than
   ``crease_angle`` degrees on at most ``max_crease_share`` of it; where two objects touch,
   their surfaces meet at an angle);
5. an instance that received several large components apart in 3-D (objects the model
   merged) is split into one object per component;
6. each resulting object keeps the pixels of its instance's mask that are not support but
   lie inside the convex hull of its own support pixels (a bowl's inside, parts whose depth
   is missing). This comes after step 5: the hull of an instance that merged two objects
   would span the table between them (and give one object the inside of the other).

The self-check (``keep_learned_masks``): when the refiner would drop most of the instances and
the plane explains at most half of them (most lie beside, beyond or under it: a wrong plane, or
a table whose visible top does not reach under them), the learned stages' masks come back
unrefined. :meth:`TableRefiner.refine` also returns a :class:`TableReport`: how many instances
it kept, dropped (and why) or joined, and the notes (msm_plugin.modeling.test_time.notes) that
say so when it found no plane, dropped most of the instances or kept the learned masks.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np
from scipy import ndimage

from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from msm_plugin.geometry import (TablePlane, above_table, beyond_hull_ids, choose_table, components_3d, explained_objects,
                                facing_top, fit_table_plane, min_pixels, objects_standing, refit_tolerance,
                                surface_normals, table_plane_candidates, valid_points)

from .notes import MOST_DROPPED, drops_most, make_note

__all__ = ["TableRefiner", "TableReport", "TableResult"]

_OFF = "turn the table refiner off (msm-segment --no-table-refine) to keep them"


@dataclass(frozen=True)
class TableReport:
    """What one :meth:`TableRefiner.refine` did with the instances of a label map.

    Every instance received is counted once: ``scored_out`` (at or under ``score_threshold``:
    the user's threshold, not counted as dropped), ``no_depth`` (no valid depth pixel),
    ``too_small`` (enough of it above the table, but on parts under the minimum area,
    ``min_pixels`` at the frame's size), ``unsupported`` (under ``min_support`` of its valid
    pixels is above the table: it lies on the plane, beside or under it), ``untaken`` (kept,
    but no support component went to it), ``merged`` (joined to another mask of its surface:
    a print cut out of a face) or ``kept`` (an object of the output). ``split_off`` and
    ``added`` count the output's further objects (parts of a merged instance, objects from
    depth alone). ``standing``: of the instances not scored out, those standing on the plane
    (:func:`msm_plugin.geometry.objects_standing`), counted only when most were dropped
    (else None). ``explained``: of the same, those the plane explains as a table would
    (:func:`msm_plugin.geometry.explained_objects`: standing on it, or masks on its bare top),
    counted only when most were dropped (else None). ``refused``: support components no instance
    covers that were not added, being no object on the table (``strict_additions``).
    ``kept_beyond_hull``: of the unsupported ones, those that kept their learned mask standing
    above the plane beyond the table's hull (``keep_beyond_hull``; they are not dropped).
    ``kept_without_depth``: of the instances it would drop, those with valid depth on under
    ``depthless_fraction`` of their pixels that kept their learned mask (not dropped).
    ``kept_learned``: the refiner would have dropped most of the instances it weighed, of which
    the plane explains at most half, and returned its input's masks instead
    (``keep_learned_masks``); the counts say what it would have done.
    """

    received: int
    plane: bool
    valid_points: int
    scored_out: int = 0
    no_depth: int = 0
    too_small: int = 0
    unsupported: int = 0
    untaken: int = 0
    merged: int = 0
    kept: int = 0
    split_off: int = 0
    added: int = 0
    standing: Optional[int] = None
    min_support: float = 0.3
    min_pixels: int = 1
    refused: int = 0
    explained: Optional[int] = None
    kept_beyond_hull: int = 0
    kept_without_depth: int = 0
    kept_learned: bool = False

    @property
    def dropped(self) -> int:
        """The instances (not scored out) that are no object of the output, nor joined to one."""
        return (self.no_depth + self.too_small + self.unsupported + self.untaken - self.kept_beyond_hull
                - self.kept_without_depth)

    @property
    def considered(self) -> int:
        """The instances the refiner weighed: those not scored out."""
        return self.received - self.scored_out

    def notes(self) -> List[Dict[str, str]]:
        """The stage's notes (msm_plugin.modeling.test_time.notes): "no_plane" when the frame has
        no plane; when more than half the instances weighed were dropped, "kept_learned_masks"
        when the refiner kept its input's masks instead, else "plane_explains_few_objects" (at
        most half of them stand on the plane) or "dropped_most_objects"; else none."""
        if not self.plane:
            return [make_note("table", "no_plane", f"the table refiner found no table plane in the depth "
                              f"({self.valid_points} valid points): the {self.received} object(s) are left unrefined")]
        n, dropped = self.considered, self.dropped
        if not drops_most(n, dropped):
            return []
        added = f"; it added {self.added} object(s) from depth alone" if self.added else ""
        if self.kept_learned:
            return [make_note("table", "kept_learned_masks",
                              f"the table refiner would have dropped {dropped} of the {n} objects it received, and "
                              f"the plane it took for the table explains only {self.explained} of them (standing "
                              f"on it or lying on its bare top; the rest lie beside, beyond or under it): it kept "
                              f"the learned stages' masks unrefined instead")]
        if self.standing is not None and not self.standing > MOST_DROPPED * n:
            return [make_note("table", "plane_explains_few_objects",
                              f"the table refiner dropped {dropped} of the {n} objects it received: only "
                              f"{self.standing} of them stand on the plane it took for the table (are they masks on "
                              f"the bare table, or is that plane a box face or a wall, or the table not flat?)"
                              f"{added}; {_OFF}")]
        causes = [f"{k} {what}" for k, what in (
            (self.unsupported, f"with under {self.min_support:.0%} of their valid pixels above the table"),
            (self.too_small, f"on parts above the table smaller than {self.min_pixels} pixels (min_area)"),
            (self.no_depth, "without depth"), (self.untaken, "given no part of what stands on the table")) if k]
        return [make_note("table", "dropped_most_objects", f"the table refiner dropped {dropped} of the {n} objects it "
                          f"received ({', '.join(causes)}){added}; {_OFF}")]


@dataclass(frozen=True)
class TableResult:
    """:meth:`TableRefiner.refine`'s result: the refined (H, W) int64 label map, its id -> score,
    the frame's plane (None: none, and the label map is the input's) and the report."""

    label_map: np.ndarray
    scores: Dict[int, float]
    plane: Optional[TablePlane]
    report: TableReport


def _hull_mask(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the filled convex hull of the True pixels of ``mask``."""
    ys, xs = np.nonzero(mask)
    out = np.zeros(mask.shape, dtype=np.uint8)
    if len(ys) >= 3:
        hull = cv2.convexHull(np.stack([xs, ys], 1).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1)
    out[ys, xs] = 1
    return out.astype(bool)


def _accumulate(table: Dict[int, Tuple[int, int]], keys: np.ndarray, hits: np.ndarray) -> None:
    """table[key] += (pairs with that key, those of them hit), for (n,) int keys and bool hits."""
    uniq, inv = np.unique(keys, return_inverse=True)
    n = np.bincount(inv, minlength=len(uniq))
    e = np.bincount(inv, weights=hits.astype(np.float64), minlength=len(uniq))
    for kval, nk, ek in zip(uniq.tolist(), n.tolist(), e.tolist()):
        n0, e0 = table.get(int(kval), (0, 0))
        table[int(kval)] = (n0 + int(nk), e0 + int(ek))


def _creases(split: np.ndarray, xyz: np.ndarray, base: int, *, offset: int, max_angle: float
             ) -> Dict[int, Tuple[int, int]]:
    """a * base + b -> (border pixel pairs of masks a < b of ``split`` sampled, those whose
    surface normals, ``offset`` pixels into either side, differ by more than ``max_angle``
    degrees: a crease where two objects meet, not one smooth surface). The normals come from
    central differences ``offset // 2`` pixels wide, so that a sample sees one side only."""
    normals, ok = surface_normals(xyz, step=max(1, int(offset) // 2))
    cos_max = np.cos(np.radians(max_angle))
    out: Dict[int, Tuple[int, int]] = {}
    k = int(offset)
    for lab, nrm, good in ((split, normals, ok), (split.T, normals.transpose(1, 0, 2), ok.T)):
        w = lab.shape[1]
        if w < 2 * k + 1:
            continue
        # a border pair (x, x + 1), its samples at x - k + 1 and x + k (each k pixels from the border)
        la, l0, l1, lb = (lab[:, j: j + w - 2 * k + 1] for j in (0, k - 1, k, 2 * k - 1))
        na, nb = nrm[:, : w - 2 * k + 1], nrm[:, 2 * k - 1:]
        ga, gb = good[:, : w - 2 * k + 1], good[:, 2 * k - 1:]
        sel = (l0 > 0) & (l1 > 0) & (l0 != l1) & (la == l0) & (lb == l1) & ga & gb
        if not sel.any():
            continue
        crease = np.abs(np.sum(na[sel] * nb[sel], axis=-1)) < cos_max
        _accumulate(out, np.minimum(l0[sel], l1[sel]) * base + np.maximum(l0[sel], l1[sel]), crease)
    return out


class _Standalone:
    """Whether a support component that no instance covers is an object of its own: it lies
    inside the table's hull (what the hull cut off it, the points above the plane beyond the
    hull that are one 3-D component with it, is no larger than it: not a wall or a fixture on
    it), it is object-sized (at most ``max_object_size`` along the table's axes and in height,
    together with what the hull cut off it: an object at the table's edge hangs over it by its
    own size, a wall runs on far beyond) and, with ``added_rest_height``, it stands on the table
    (its lowest points within that height). Made once per frame; the components of all the
    points above the plane are found on first use."""

    def __init__(self, refiner: "TableRefiner", xyz: np.ndarray, plane: TablePlane, above: np.ndarray, lift: float):
        self.refiner, self.xyz, self.plane, self.above, self.lift = refiner, xyz, plane, above, lift
        self._high: Optional[np.ndarray] = None

    def _components(self) -> np.ndarray:
        """(H, W) int64: the 3-D components of all the valid points higher than ``lift``."""
        if self._high is None:
            valid = valid_points(self.xyz)
            high = np.zeros(valid.shape, dtype=bool)
            high[valid] = self.plane.height(self.xyz[valid]) > self.lift
            self._high = components_3d(self.xyz, high, neighbour_gap=self.refiner.neighbour_gap)
        return self._high

    def is_object(self, box, comp: np.ndarray) -> bool:
        pts = self.xyz[box][comp].astype(np.float64)
        rest = self.refiner.added_rest_height
        if rest is not None and np.percentile(self.plane.height(pts), 5) > rest:
            return False  # floating: a shelf, an arm (and a stacked object whose support has no depth)
        high = self._components()
        main = int(np.bincount(high[box][comp]).argmax())
        cut = (high == main) & ~self.above  # what the table's hull cut off it
        if cut.sum() > comp.sum():
            return False  # mostly beyond the table: part of a wall, a fixture on it
        if self.refiner._too_tall(pts, self.plane):
            return False  # taller than a tabletop object: an arm reaching into the view, a wall's fixture
        if cut.any():
            pts = np.concatenate([pts, self.xyz[cut].astype(np.float64)])
        uv = (pts - self.plane.origin) @ self.plane.axes.T
        lo, hi = np.percentile(uv, [2, 98], axis=0)
        size = max(float(np.max(hi - lo)), float(np.percentile(self.plane.height(pts), 98)))
        return size <= self.refiner.max_object_size  # larger: a wall patch, the table's own far part


class TableRefiner:
    """Refine a predicted label map with the table plane of the frame's depth (see the module).

    Args:
        min_support: an instance is kept when at least this fraction of its valid pixels is
            support (higher than ``min_height`` over the table).
        min_share: an instance takes part in a support component when its mask covers at
            least this fraction of the component, or when at least half of the instance's
            support lies in it (a small object touching a large one).
        split_share: an instance is split (step 5) when each of its components holds at
            least this fraction of its support pixels (and the components' minimum area).
        min_enclosure, edge_factor, min_edge_share, crease_angle, max_crease_share, normal_offset:
            two masks that split a support component are joined only when at least
            ``min_enclosure`` of the smaller one's outline borders the larger one, fewer than
            ``min_edge_share`` of the pixel pairs across their border are more than
            ``edge_factor`` times the component's median neighbour spacing apart (a depth
            step; the spacing follows the resolution and the distance) and at most
            ``max_crease_share`` of the border's normal pairs, sampled ``normal_offset`` pixels
            into either side, differ by more than ``crease_angle`` degrees (step 4).
        add_missed: support components no kept instance covers become objects of their own.
            The model gave them no score: their score is 0.0.
        score_threshold: None (default): keep every object; a number: the refined map holds
            only objects scoring above it, so the objects added from depth alone (score 0.0)
            are left out for any threshold >= 0 (msm-segment --score-threshold sets it with
            the model's, so that every object written scores above the threshold given).
        min_height, neighbour_gap, min_area, plane_threshold, seed: the plane and component
            settings (as the baseline's; ``min_area`` in pixels of a 640 x 480 frame).
        min_colour_similarity, min_shared_border: with the frame's colours (``bgr``), two masks
            that split a support component are also joined, on the same depth and crease tests,
            when they share at least ``min_shared_border`` of the smaller one's outline and the
            Bhattacharyya coefficient of their L*a*b* histograms (4 x 4 x 4 bins) is at least
            ``min_colour_similarity`` (None: the enclosure test alone).
        plane_from_objects: of ``num_planes`` candidate planes, take the one that the most of
            the label map's instances stand on (:meth:`fit_plane`); False: the baseline's rule
            alone, which a large book's top, a close-up's box face or the floor under a table
            seen from low can fool.
        num_planes: the candidate planes (RANSAC, one after another).
        min_plane_share: a candidate replaces the rule's plane only when its table-top patch has
            at least this share of the largest candidate's pixels (the rule's own minimum).
        rest_height: metres; an instance stands on a plane when it has support there and its
            lowest points lie within this height of it.
        robust_choice: with ``plane_from_objects``, the table is the candidate that the
            evidence favours (:func:`msm_plugin.geometry.choose_table`): of those that lie on no
            other candidate within ``max_object_size`` with more instances above it (a box's top
            or face), the one with the
            most instances standing on it less those under it, then the most above it (within
            ``max_object_size``: not a wall or the floor) less those under it, then the most of
            its top outside the masks less the unmasked points high above it; False: the
            candidate the most instances stand on, ties to the highest large plane (the rule
            before, which a plane through the tops of large objects close to the camera fools).
        adaptive_tolerance: each candidate's inlier tolerance is estimated from its own
            residuals (:func:`msm_plugin.geometry.refit_tolerance`: three robust standard
            deviations, clipped to [``min_tolerance``, ``max_tolerance``] metres) instead of
            ``plane_threshold``; a point is support when it lies higher than ``min_height`` or
            that tolerance, whichever is larger (8-bit depth in 5 mm steps, a far Kinect's
            noise). False: ``plane_threshold`` and ``min_height`` as given.
        keep_beyond_hull: an instance the refiner would drop that stands above the plane beyond
            the table's hull (most of its valid points outside the hull and higher than the
            support height: :func:`msm_plugin.geometry.beyond_hull_ids`) keeps its learned mask
            where no other object took the pixels: the table's visible top ends before it (an
            object on a large box or a shelf that hides the table under it), which is no
            evidence against it. Measured with the shipped network on the validation suite
            (docs/RESULTS.md, "Stage 2").
        keep_learned_masks: the self-check: when the refiner would drop most of the instances
            it weighed (the report's "plane_explains_few_objects" and "dropped_most_objects"
            cases) and the plane explains at most half of them
            (:func:`msm_plugin.geometry.explained_objects`: most of them lie beside, beyond or
            under it, not on or above its top: a wrong plane, or a table whose visible top does
            not reach under the objects), it returns the learned stages' masks (its input, less
            the instances scored out) instead, and its note says so ("kept_learned_masks").
            Masks on the bare table top are explained: they are dropped as before.
        strict_additions: with ``add_missed``, a support component no kept instance covers
            becomes an object only when it lies inside the table's hull and is object-sized: the
            points above the plane beyond the hull that are one 3-D component with it (what the
            hull cut off it) are no more than it, and together with them it spans at most
            ``max_object_size`` metres along the table's axes and in height (a wall patch or a
            fixture on the wall that the hull cuts runs on beyond it). False: every such
            component is added.
        depthless_fraction: None, or a fraction: an instance the refiner would drop that has valid
            depth on under this fraction of its pixels keeps its learned mask where no other
            object took the pixels (``TableReport.kept_without_depth``): the depth cannot judge
            it (an object nearer than the sensor's minimum range, black or glossy). None: it is
            dropped like any other (the rule before; the missing-depth border's false masks go
            too). 0.5, the zoom-in's depth filter threshold, was measured on the validation suite
            (docs/RESULTS.md).
        facing_angle: None, or degrees: the chosen plane's table top leaves out its inliers whose
            surface faces more than this far from its normal, but for those next to the rest
            (:func:`msm_plugin.geometry.facing_top`): the band where a wall or a fixture crosses
            the table's height joins the top in the image and stretched its hull over the wall,
            whose patches then passed for objects on the table. None: the largest image-connected
            patch of inliers, as the baseline.
        max_added_height: None, or metres: with ``strict_additions``, such a component must also
            be no taller (98th percentile of its height above the plane) than this: a missed
            tabletop object is at most about 30 cm tall; a robot arm reaching down into the view,
            a fixture on a wall above the table are taller. With ``partial_takes``, a component
            taller than this goes to no instance whole. 0.3 was measured on the validation suite
            (docs/RESULTS.md). None: no limit.
        depthless_support: with ``depthless_fraction``, a kept instance with valid depth on under
            that fraction of its pixels, and at least this fraction of whose valid pixels are
            support, keeps its whole learned mask where no other object took the pixels, and is
            not split (step 5): its missing depth is more of the object (a box top nearer than the
            sensor's minimum range). One whose valid pixels are mostly table (a mask over a glare
            hole in the table) is refined as any other.
        partial_takes: a support component that no instance's mask covers ``min_share`` of, or
            that rises higher than ``max_added_height``, goes to no instance whole: each instance
            that takes part in it (by the half-its-support rule) takes only the pixels its mask
            covers. False: the one instance takes the whole component (the rule before: a board
            that a plate's rim touched, the arm over a mask on its base became that object).
        added_rest_height: None, or metres: with ``strict_additions``, such a component must
            also stand on the table, its lowest points within this height of it (not a shelf or
            an arm over the table; but a stacked object whose support has no depth floats too).
    """

    def __init__(self, *, min_support: float = 0.3, min_share: float = 0.2, split_share: float = 0.2,
                 min_enclosure: float = 0.4, edge_factor: float = 3.0, min_edge_share: float = 0.25,
                 crease_angle: float = 30.0, max_crease_share: float = 0.5, normal_offset: int = 6,
                 add_missed: bool = True,
                 min_height: float = 0.01, neighbour_gap: float = 0.015, min_area: int = 300,
                 plane_threshold: float = 0.01, seed: int = 0, score_threshold: Optional[float] = None,
                 plane_from_objects: bool = True, num_planes: int = 4, min_plane_share: float = 0.25,
                 rest_height: float = 0.05, min_colour_similarity: Optional[float] = 0.8,
                 min_shared_border: float = 0.1, robust_choice: bool = True,
                 adaptive_tolerance: bool = True, min_tolerance: float = 0.01, max_tolerance: float = 0.03,
                 keep_learned_masks: bool = True, keep_beyond_hull: bool = True, strict_additions: bool = True,
                 max_object_size: float = 0.5,
                 added_rest_height: Optional[float] = None, depthless_fraction: Optional[float] = 0.5,
                 facing_angle: Optional[float] = 60.0, max_added_height: Optional[float] = 0.3,
                 depthless_support: float = 0.5, partial_takes: bool = True):
        if not 0.0 <= min_support <= 1.0 or not 0.0 < min_share <= 1.0:
            raise ValueError(f"TableRefiner: need 0 <= min_support <= 1 and 0 < min_share <= 1, got "
                             f"{min_support}, {min_share}")
        self.min_support = float(min_support)
        self.min_share = float(min_share)
        self.split_share = float(split_share)
        self.edge_factor = float(edge_factor)
        self.min_edge_share = float(min_edge_share)
        for name, value in (("min_enclosure", min_enclosure), ("min_edge_share", min_edge_share),
                            ("max_crease_share", max_crease_share)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"TableRefiner: need 0 <= {name} <= 1, got {value}")
        self.min_enclosure = float(min_enclosure)
        self.crease_angle = float(crease_angle)
        self.max_crease_share = float(max_crease_share)
        if normal_offset < 1:
            raise ValueError(f"TableRefiner: need normal_offset >= 1, got {normal_offset}")
        self.normal_offset = int(normal_offset)
        self.add_missed = bool(add_missed)
        if min_height < 0 or neighbour_gap <= 0 or min_area < 0:
            raise ValueError(f"TableRefiner: need min_height >= 0, neighbour_gap > 0, min_area >= 0; got "
                             f"{min_height}, {neighbour_gap}, {min_area}")
        self.min_height = float(min_height)
        self.neighbour_gap = float(neighbour_gap)
        self.min_area = int(min_area)
        self.plane_threshold = float(plane_threshold)
        self.seed = int(seed)
        self.score_threshold = None if score_threshold is None else float(score_threshold)
        if num_planes < 1 or rest_height < 0 or not 0.0 <= min_plane_share <= 1.0:
            raise ValueError(f"TableRefiner: need num_planes >= 1, rest_height >= 0 and 0 <= min_plane_share <= 1, got "
                             f"{num_planes}, {rest_height}, {min_plane_share}")
        self.min_plane_share = float(min_plane_share)
        self.plane_from_objects = bool(plane_from_objects)
        self.num_planes = int(num_planes)
        self.rest_height = float(rest_height)
        if min_colour_similarity is not None and not 0.0 <= min_colour_similarity <= 1.0:
            raise ValueError(f"TableRefiner: need min_colour_similarity None or in [0, 1], got {min_colour_similarity}")
        if not 0.0 <= min_shared_border <= 1.0:
            raise ValueError(f"TableRefiner: need 0 <= min_shared_border <= 1, got {min_shared_border}")
        self.min_colour_similarity = None if min_colour_similarity is None else float(min_colour_similarity)
        self.min_shared_border = float(min_shared_border)
        if not 0.0 < min_tolerance <= max_tolerance:
            raise ValueError(f"TableRefiner: need 0 < min_tolerance <= max_tolerance (metres), got {min_tolerance}, "
                             f"{max_tolerance}")
        if not max_object_size > 0:
            raise ValueError(f"TableRefiner: need max_object_size > 0 (metres), got {max_object_size}")
        self.robust_choice = bool(robust_choice)
        self.adaptive_tolerance = bool(adaptive_tolerance)
        self.min_tolerance = float(min_tolerance)
        self.max_tolerance = float(max_tolerance)
        self.keep_learned_masks = bool(keep_learned_masks)
        self.keep_beyond_hull = bool(keep_beyond_hull)
        self.strict_additions = bool(strict_additions)
        self.max_object_size = float(max_object_size)
        if added_rest_height is not None and not added_rest_height >= 0:
            raise ValueError(f"TableRefiner: need added_rest_height None or >= 0 (metres), got {added_rest_height}")
        self.added_rest_height = None if added_rest_height is None else float(added_rest_height)
        if depthless_fraction is not None and not 0.0 <= depthless_fraction <= 1.0:
            raise ValueError(f"TableRefiner: need depthless_fraction None or in [0, 1], got {depthless_fraction}")
        self.depthless_fraction = None if depthless_fraction is None else float(depthless_fraction)
        if not 0.0 <= depthless_support <= 1.0:
            raise ValueError(f"TableRefiner: need 0 <= depthless_support <= 1, got {depthless_support}")
        self.depthless_support = float(depthless_support)
        self.partial_takes = bool(partial_takes)
        if facing_angle is not None and not 0.0 < facing_angle <= 90.0:
            raise ValueError(f"TableRefiner: need facing_angle None or in (0, 90] degrees, got {facing_angle}")
        self.facing_angle = None if facing_angle is None else float(facing_angle)
        if max_added_height is not None and not max_added_height > 0:
            raise ValueError(f"TableRefiner: need max_added_height None or > 0 (metres), got {max_added_height}")
        self.max_added_height = None if max_added_height is None else float(max_added_height)

    def _scored_out(self, score: float) -> bool:
        return self.score_threshold is not None and not score > self.score_threshold

    def _join_smooth(self, split: np.ndarray, xyz: np.ndarray, lab: Optional[np.ndarray] = None) -> np.ndarray:
        """(h, w) ids of one component split between masks: the masks that meet along one
        continuous surface joined (each group takes the id of its largest member)."""
        ids = [int(i) for i in np.unique(split) if i > 0]
        base = max(ids) + 1
        shifts = (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                  ((slice(None, -1), slice(None)), (slice(1, None), slice(None))))
        inside = [np.linalg.norm(xyz[a][(split[a] > 0) & (split[a] == split[b])] -
                                 xyz[b][(split[a] > 0) & (split[a] == split[b])], axis=-1) for a, b in shifts]
        spacing = float(np.median(np.concatenate(inside))) if sum(len(d) for d in inside) else 0.0
        steps: Dict[int, Tuple[int, int]] = {}  # a * base + b -> (pixel pairs across the a|b border, depth steps)
        for a_sl, b_sl in shifts:
            la, lb = split[a_sl], split[b_sl]
            border = (la > 0) & (lb > 0) & (la != lb)
            if not border.any():
                continue
            step = np.linalg.norm(xyz[a_sl][border] - xyz[b_sl][border], axis=-1) > self.edge_factor * spacing
            _accumulate(steps, np.minimum(la[border], lb[border]) * base + np.maximum(la[border], lb[border]), step)
        creases = _creases(split, xyz, base, offset=self.normal_offset, max_angle=self.crease_angle)
        # each mask's outline: its pixel pairs with any other pixel (other masks, the rest of the box, beyond it)
        padded = np.pad(split, 1)
        outline = np.zeros(base, dtype=np.int64)
        for a_sl, b_sl in shifts:
            la, lb = padded[a_sl], padded[b_sl]
            differ = la != lb
            outline += np.bincount(la[differ], minlength=base) + np.bincount(lb[differ], minlength=base)
        sizes = {i: int((split == i).sum()) for i in ids}
        hists = {}  # id -> (64,) colour histogram: L*a*b* in 4 x 4 x 4 bins
        if lab is not None and self.min_colour_similarity is not None:
            q = (lab[..., 0] // 64).astype(np.int64) * 16 + (lab[..., 1] // 64) * 4 + lab[..., 2] // 64
            counts = np.bincount((split.astype(np.int64) * 64 + q).ravel(), minlength=base * 64).reshape(base, 64)
            hists = {i: counts[i] / max(counts[i].sum(), 1) for i in ids}
        # one object: the smaller mask is largely enclosed by the larger one (or the two share a
        # stretch of border and their colours), and the surface runs on across their border:
        # (almost) no depth step, normals that agree on most of it
        joined = []
        for kval, (n, e) in steps.items():
            a, b = divmod(kval, base)
            small = min((a, b), key=lambda i: (sizes[i], i))
            m, c = creases.get(kval, (0, 0))
            # or the two share a stretch of border and the same colours (Bhattacharyya coefficient)
            similar = (a in hists and b in hists and n >= self.min_shared_border * outline[small]
                       and float(np.sum(np.sqrt(hists[a] * hists[b]))) >= self.min_colour_similarity)
            if ((n >= self.min_enclosure * outline[small] or similar) and e < self.min_edge_share * n
                    and m > 0 and c <= self.max_crease_share * m):
                joined.append((a, b))
        index = {i: k for k, i in enumerate(ids)}
        rows, cols = [index[a] for a, _ in joined], [index[b] for _, b in joined]
        graph = coo_matrix((np.ones(len(joined), dtype=np.int8), (rows, cols)), shape=(len(ids), len(ids)))
        _, group = connected_components(graph, directed=False)
        groups = {}
        for i, g in zip(ids, group):
            groups.setdefault(int(g), []).append(i)
        out = split.copy()
        for members in groups.values():
            keep = max(members, key=lambda i: (sizes[i], -i))
            out[np.isin(split, members)] = keep
        return out

    def fit_plane(self, xyz: np.ndarray, objects: Optional[np.ndarray] = None) -> Optional[TablePlane]:
        """The table plane of (H, W, 3) ``xyz`` with this refiner's RANSAC settings, or None
        when the frame has none (too few valid points). With ``objects``, the (H, W) label map
        to refine, and ``plane_from_objects``: of ``num_planes`` candidate planes, the one the
        evidence favours (``robust_choice``, :func:`msm_plugin.geometry.choose_table`) or the
        most of its instances stand on (:func:`msm_plugin.geometry.objects_standing`), ties
        going to the baseline's rule (the highest large plane). With ``adaptive_tolerance``
        each plane's tolerance is refitted to its residuals (the masks left out)."""
        try:
            if objects is None or not self.plane_from_objects:
                return self._facing(self._fitted(fit_table_plane(xyz, distance_threshold=self.plane_threshold,
                                                                 num_iterations=256, seed=self.seed), xyz, None), xyz)
            candidates = table_plane_candidates(xyz, distance_threshold=self.plane_threshold, num_iterations=256,
                                                seed=self.seed, num_candidates=self.num_planes)
        except ValueError:
            return None
        objects = np.asarray(objects)
        candidates = [self._fitted(c, xyz, objects > 0) for c in candidates]
        # a table is a large plane: a candidate with a small top (a box's face that one stray mask
        # stands on) cannot replace the rule's
        largest = max(int(c.support.sum()) for c in candidates)
        large = [k == 0 or c.support.sum() >= self.min_plane_share * largest for k, c in enumerate(candidates)]
        if self.robust_choice:
            if not (objects > 0).any():
                return self._facing(candidates[0], xyz)  # no evidence: the rule's
            return self._facing(candidates[choose_table(candidates, xyz, objects, min_height=self.min_height,
                                                        min_support=self.min_support, rest_height=self.rest_height,
                                                        max_height=self.max_object_size, eligible=large,
                                                        use_tolerance=self.adaptive_tolerance)], xyz)
        standing = [objects_standing(c, xyz, objects, min_height=self.min_height, min_support=self.min_support,
                                     rest_height=self.rest_height) if large[k] else -1
                    for k, c in enumerate(candidates)]
        return self._facing(candidates[int(np.argmax(standing))], xyz)  # the first of the most: the rule's order breaks ties

    def _fitted(self, plane: TablePlane, xyz: np.ndarray, exclude: Optional[np.ndarray]) -> TablePlane:
        """``plane`` with its tolerance refitted to its residuals (``adaptive_tolerance``), else as it is."""
        if not self.adaptive_tolerance:
            return plane
        return refit_tolerance(plane, xyz, min_tolerance=self.min_tolerance, max_tolerance=self.max_tolerance,
                               exclude=exclude)

    def _facing(self, plane: TablePlane, xyz: np.ndarray) -> TablePlane:
        """The chosen ``plane`` with its top from the inliers facing its way (``facing_angle``:
        :func:`msm_plugin.geometry.facing_top`), else as it is. Only the chosen one: the choice
        weighs each candidate by its whole patch (a box face's patch reaches onto the table)."""
        if self.facing_angle is None:
            return plane
        return facing_top(plane, xyz, max_angle=self.facing_angle)

    def _too_tall(self, pts: np.ndarray, plane: TablePlane) -> bool:
        """Whether (n, 3) points rise higher above ``plane`` than any tabletop object (98th
        percentile above ``max_added_height``; False without a limit)."""
        return (self.max_added_height is not None
                and float(np.percentile(plane.height(pts.astype(np.float64)), 98)) > self.max_added_height)

    def _support_height(self, plane: TablePlane) -> float:
        """Metres: a point higher than this above ``plane`` is support (not table)."""
        if not self.adaptive_tolerance:
            return self.min_height
        return max(self.min_height, float(plane.tolerance))

    def __call__(self, label_map: np.ndarray, xyz: np.ndarray, scores: Optional[Dict[int, float]] = None, *,
                 plane: Optional[TablePlane] = None, bgr: Optional[np.ndarray] = None
                 ) -> Tuple[np.ndarray, Dict[int, float]]:
        """The refined label map and its id -> score of :meth:`refine` (same arguments)."""
        result = self.refine(label_map, xyz, scores, plane=plane, bgr=bgr)
        return result.label_map, result.scores

    def refine(self, label_map: np.ndarray, xyz: np.ndarray, scores: Optional[Dict[int, float]] = None, *,
               plane: Optional[TablePlane] = None, bgr: Optional[np.ndarray] = None) -> TableResult:
        """label_map: (H, W) int ids (0 background, 1..N by decreasing confidence); xyz: (H, W, 3)
        metres at the same size; scores: id -> score; plane: the frame's table plane, fitted
        once and shared (:meth:`fit_plane`; None: fitted here); bgr: (H, W, 3) uint8 colour
        of the frame, for the colour evidence of a join (None: none). Returns a
        :class:`TableResult`: the refined (H, W) int64 label map (kept instances first, in
        their order, then the added ones), its id -> score (0.0 for an object added from depth
        alone; a split-off part keeps its instance's score), the plane and the
        :class:`TableReport`. A frame without a plane comes back as it is."""
        label_map = np.asarray(label_map)
        if label_map.shape != xyz.shape[:2]:
            raise ValueError(f"TableRefiner: label map {label_map.shape} and xyz {xyz.shape[:2]} differ in size")
        scores = dict(scores or {})
        if plane is None:
            plane = self.fit_plane(xyz, objects=label_map)
        valid = valid_points(xyz)
        ids = [int(i) for i in np.unique(label_map) if i > 0]
        if plane is None:  # no plane in the frame: nothing to refine with
            report = TableReport(received=len(ids), plane=False, valid_points=int(valid.sum()),
                                 min_support=self.min_support)
            return TableResult(label_map=label_map.astype(np.int64), scores=scores, plane=None, report=report)
        h, w = label_map.shape
        lab = None  # L*a*b* colour (OpenCV's 8-bit scale) for the colour evidence of a join
        if bgr is not None and self.min_colour_similarity is not None:
            lab = cv2.cvtColor(np.ascontiguousarray(bgr, dtype=np.uint8), cv2.COLOR_BGR2LAB)
        smallest = min_pixels(self.min_area, h, w)
        lift = self._support_height(plane)
        above = above_table(xyz, plane, min_height=lift)
        comps = components_3d(xyz, above, neighbour_gap=self.neighbour_gap, min_size=smallest)
        support = comps > 0  # components under the minimum area are no support either
        label_map = label_map.astype(np.int64)

        kept, weighed, no_depth, small = [], [], 0, 0  # weighed: the instances not scored out
        # instances with valid depth on under depthless_fraction of their pixels: those it keeps
        # whose valid pixels are mostly support keep their whole learned mask, those it drops are
        # given it back
        depthless = set()
        for i in ids:
            if self._scored_out(float(scores.get(i, 0.0))):
                continue
            weighed.append(i)
            m = label_map == i
            n_valid = int((m & valid).sum())
            on_support = int((m & support).sum())
            if (self.depthless_fraction is not None and n_valid < self.depthless_fraction * m.sum()
                    and (on_support >= self.depthless_support * n_valid or on_support < self.min_support * n_valid)):
                depthless.add(i)
            no_depth += n_valid == 0
            if n_valid and on_support >= self.min_support * n_valid:
                kept.append(i)
            elif n_valid and (m & above).sum() >= self.min_support * n_valid:
                small += 1  # above the table, but on parts under the minimum area

        out = np.zeros((h, w), dtype=np.int64)
        owner = np.where(np.isin(label_map, kept), label_map, 0)
        own_support = np.bincount(owner[support], minlength=max(ids, default=0) + 1)
        boxes = ndimage.find_objects(comps)  # per component: its bounding-box slices
        added, taken = [], {i: [] for i in kept}  # taken: instance -> the components it got
        alone = _Standalone(self, xyz, plane, above, lift) if self.strict_additions else None
        refused = 0  # uncovered components that are no object standing on the table
        for c, box in enumerate(boxes, start=1):
            comp = comps[box] == c
            size = int(comp.sum())
            counts = np.bincount(owner[box][comp], minlength=len(own_support))
            counts[0] = 0
            takers = [int(i) for i in np.nonzero(counts)[0]
                      if counts[i] >= self.min_share * size or counts[i] >= 0.5 * own_support[i]]
            if not takers:
                if self.add_missed and not self._scored_out(0.0):
                    if alone is None or alone.is_object(box, comp):
                        added.append(((box, comp), 0.0, None))
                    else:
                        refused += 1
                continue
            for i in takers:
                taken[i].append(c)
            if self.partial_takes and (not any(counts[i] >= self.min_share * size for i in takers)
                                       or self._too_tall(xyz[box][comp], plane)):
                # no mask covers a fair share of it (a board or a wall patch that an object's corner
                # touches), or it is taller than any tabletop object (a robot arm whose base a mask
                # covers): it is no one object; each mask takes what it covers of it
                own_box = owner[box]
                for i in takers:
                    out[box][comp & (own_box == i)] = i
                continue
            if len(takers) == 1:
                out[box][comp] = takers[0]
                continue
            # split between the instances whose masks cover it; the rest to the nearest covered pixel
            own_box = owner[box]
            mine = comp & np.isin(own_box, takers)
            _, (iy, ix) = ndimage.distance_transform_edt(~mine, return_indices=True)
            split = np.where(comp, own_box[iy, ix], 0)
            out[box][comp] = self._join_smooth(split, xyz[box], None if lab is None else lab[box])[comp]
        for i in kept:  # one instance over components apart in 3-D: the objects it merged
            if len(taken[i]) < 2 or i in depthless:  # a depthless one: its depth cannot tell
                continue
            parts = [(c, int(((out[boxes[c - 1]] == i) & (comps[boxes[c - 1]] == c)).sum())) for c in taken[i]]
            total = sum(n for _, n in parts)
            large = sorted((n, c) for c, n in parts if n >= max(smallest, self.split_share * total))
            for _, c in large[:-1]:  # the largest part keeps the instance
                box = boxes[c - 1]
                part = (out[box] == i) & (comps[box] == c)
                out[box][part] = 0
                added.append(((box, part), float(scores.get(i, 0.0)), i))

        # renumber: the kept instances in their order, then the added objects
        new_scores: Dict[int, float] = {}
        source: Dict[int, int] = {}  # final id -> the model instance whose mask it came from
        lookup = np.zeros(max(ids, default=0) + 1, dtype=np.int64)
        for i in kept:
            if i in taken and (out == i).any():
                lookup[i] = len(new_scores) + 1
                new_scores[len(new_scores) + 1] = float(scores.get(i, 0.0))
                source[len(new_scores)] = i
        refined = lookup[out]
        for (box, part), score, src in added:
            new_scores[len(new_scores) + 1] = score
            refined[box][part] = len(new_scores)
            if src is not None:
                source[len(new_scores)] = src
        # each object keeps the pixels of its mask that are no support but lie inside the convex
        # hull of its own support (a bowl's inside, parts without depth); after the split, so
        # that an instance that merged two objects does not claim the table between them
        for k, box in enumerate(ndimage.find_objects(refined), start=1):
            if box is None or k not in source:
                continue
            extra = ((label_map[box] == source[k]) & (refined[box] == 0) & ~support[box]
                     & _hull_mask(refined[box] == k))
            refined[box][extra] = k
        for k, i in source.items():  # a kept depthless one: the missing depth is more of it
            if i in depthless:
                refined[(label_map == i) & (refined == 0)] = k
        n_kept = int(lookup[kept].astype(bool).sum()) if kept else 0
        untaken = sum(1 for i in kept if not taken[i])
        dropped = len(weighed) - len(kept) + untaken
        standing = explained = None
        if drops_most(len(weighed), dropped):  # why: does the plane explain the model's objects?
            mine = np.where(np.isin(label_map, weighed), label_map, 0)
            standing = objects_standing(plane, xyz, mine, min_height=lift, min_support=self.min_support,
                                        rest_height=self.rest_height)
            explained = explained_objects(plane, xyz, mine, min_height=lift)
        n_split = sum(1 for _, _, src in added if src is not None)
        report = TableReport(received=len(ids), plane=True, valid_points=int(valid.sum()),
                             scored_out=len(ids) - len(weighed), no_depth=no_depth, too_small=small,
                             min_pixels=smallest, unsupported=len(weighed) - len(kept) - no_depth - small,
                             untaken=untaken,
                             merged=len(kept) - untaken - n_kept, kept=n_kept, split_off=n_split,
                             added=len(added) - n_split, standing=standing, min_support=self.min_support,
                             refused=refused, explained=explained,
                             kept_learned=bool(self.keep_learned_masks and explained is not None
                                               and not explained > MOST_DROPPED * len(weighed)))
        kept_ids = set(kept)
        dropped_ids = [i for i in weighed if i not in kept_ids]

        def give_back(back_ids) -> int:
            """Each instance of ``back_ids`` keeps its learned mask where nothing else took the
            pixels, as a new object; returns how many did."""
            n = 0
            for i in back_ids:
                free = (label_map == i) & (refined == 0)
                if free.any():
                    new_scores[len(new_scores) + 1] = float(scores.get(i, 0.0))
                    refined[free] = len(new_scores)
                    n += 1
            return n

        if self.keep_beyond_hull and not report.kept_learned and dropped_ids:
            # an instance it drops that stands above the plane beyond the table's hull: the
            # table's visible top ends before it (an object on a large box or a shelf), which is
            # no evidence against it
            mine = np.where(np.isin(label_map, dropped_ids), label_map, 0)
            report = replace(report, kept_beyond_hull=give_back(beyond_hull_ids(plane, xyz, mine, min_height=lift)))
        if self.depthless_fraction is not None and not report.kept_learned:
            # an instance it drops with valid depth on under depthless_fraction of its pixels: the
            # depth cannot judge it (an object nearer than the sensor's minimum range, black or glossy)
            report = replace(report, kept_without_depth=give_back([i for i in dropped_ids if i in depthless]))
        if report.kept_learned:  # the self-check: the depth explains few of the learned objects
            lookup = np.zeros(max(ids, default=0) + 1, dtype=np.int64)
            lookup[weighed] = np.arange(1, len(weighed) + 1)
            return TableResult(label_map=lookup[label_map], plane=plane, report=report,
                               scores={k: float(scores.get(i, 0.0)) for k, i in enumerate(weighed, start=1)})
        return TableResult(label_map=refined, scores=new_scores, plane=plane, report=report)
