"""The table plane fit (RANSAC), the table's extent, the plane + 3-D components baseline and the
filter of predicted masks off the table, on hand-made scenes."""
import dataclasses

import numpy as np
import pytest
import torch

from helpers.box_scene import make_scene
from msm_plugin.baselines import PlaneComponents
from msm_plugin.evaluation import match_objects
from msm_plugin.geometry import (filter_instances_off_table, filter_label_map_off_table, fit_table_plane,
                                 objects_standing, table_plane_candidates, valid_points)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(abs(float(a @ b)) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def _noisy_plane_cloud(seed=1, h=60, w=80, outlier_fraction=0.3, noise=0.002):
    """An organised cloud: points of n . p + d = 0 with noise, a share replaced by outliers,
    some missing (z = 0). Returns xyz (H, W, 3), true inlier mask, normal, offset."""
    rng = np.random.default_rng(seed)
    normal = np.array([0.2, -0.8, -0.5])
    normal /= np.linalg.norm(normal)
    offset = 0.6
    # points on the plane along each pixel ray z = 1 direction: p = t * r, n . p + d = 0
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, w), np.linspace(-0.4, 0.4, h))
    rays = np.stack([u, v, np.ones_like(u)], -1)
    t = -offset / (rays @ normal)
    xyz = rays * t[..., None] + rng.normal(0, noise, (h, w, 3)) * normal
    outlier = rng.random((h, w)) < outlier_fraction
    xyz[outlier] = rng.uniform([-0.6, -0.6, 0.3], [0.6, 0.6, 2.0], (int(outlier.sum()), 3))
    missing = rng.random((h, w)) < 0.05
    xyz[missing] = 0
    return xyz.astype(np.float32), ~outlier & ~missing, normal, offset


def test_plane_fit_recovers_a_known_plane_under_noise_and_outliers():
    xyz, truth, normal, offset = _noisy_plane_cloud()
    plane = fit_table_plane(xyz, distance_threshold=0.01, seed=0)
    assert _angle_deg(plane.normal, normal) < 1.0
    assert np.sign(plane.normal @ normal) > 0  # oriented to the camera side, as the true one
    assert abs(plane.offset - offset) < 0.005 * offset
    assert plane.offset > 0 and abs(np.linalg.norm(plane.normal) - 1) < 1e-9
    # nearly all true plane points are inliers; missing points never are
    assert (plane.inliers & truth).sum() >= 0.97 * truth.sum()
    assert not plane.inliers[~valid_points(xyz)].any()
    # the residual is that of the noise (2 mm along the normal), not of the outliers
    assert plane.rms < 0.004
    # seeded: the same seed, the same fit
    again = fit_table_plane(xyz, distance_threshold=0.01, seed=0)
    assert np.array_equal(again.inliers, plane.inliers) and again.offset == plane.offset


def test_plane_fit_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        fit_table_plane(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="valid points"):
        fit_table_plane(np.zeros((4, 4, 3), np.float32))
    xyz, *_ = _noisy_plane_cloud()
    with pytest.raises(ValueError, match="valid: expected shape"):
        fit_table_plane(xyz, valid=np.ones((3, 3), bool))


def test_the_table_is_the_highest_large_plane_not_the_floor_with_more_pixels():
    scene = make_scene(floor_drop=0.7, noise=0.001)
    assert (scene.surface == 2).sum() > (scene.surface == 1).sum()  # the floor holds more pixels
    plane = fit_table_plane(scene.xyz, seed=0)
    assert _angle_deg(plane.normal, scene.normal) < 1.0
    assert abs(plane.offset - scene.offset) < 0.01 * scene.offset
    # the plane with most inliers alone would be the floor
    floor = fit_table_plane(scene.xyz, seed=0, num_candidates=1)
    assert abs(floor.offset - (scene.offset + 0.7)) < 0.01


def test_candidate_planes_come_in_the_rules_order_and_count_the_objects_standing_on_them():
    scene = make_scene(floor_drop=0.7, noise=0.001)
    candidates = table_plane_candidates(scene.xyz, seed=0, num_candidates=3)
    assert len(candidates) >= 2
    assert candidates[0].offset == fit_table_plane(scene.xyz, seed=0).offset  # the rule's table first
    floor = min(candidates, key=lambda c: abs(c.offset - (scene.offset + 0.7)))
    assert abs(floor.offset - (scene.offset + 0.7)) < 0.01
    # both boxes stand on the table; over the floor they stand 0.7 m up, resting on nothing
    assert objects_standing(candidates[0], scene.xyz, scene.label) == 2
    assert objects_standing(floor, scene.xyz, scene.label) == 0
    assert objects_standing(floor, scene.xyz, scene.label, rest_height=1.0) == 2
    one = np.where(scene.label == 2, 0, scene.label)
    assert objects_standing(candidates[0], scene.xyz, one) == 1
    assert objects_standing(candidates[0], scene.xyz, np.zeros_like(scene.label)) == 0
    with pytest.raises(ValueError, match="objects: expected a label map of shape"):
        objects_standing(candidates[0], scene.xyz, scene.label[:-1])


def test_over_table_is_the_projection_inside_the_table_hull():
    scene = make_scene(noise=0.0)
    plane = fit_table_plane(scene.xyz, seed=0)
    up = scene.normal
    centre = scene.origin
    edge = scene.origin + 0.34 * scene.axes[0]  # the table's half-width is 0.35
    beyond = scene.origin + 0.45 * scene.axes[0]
    pts = np.stack([centre + 0.2 * up, edge + 0.05 * up, beyond + 0.05 * up, centre - 0.3 * up])
    assert plane.over_table(pts).tolist() == [True, True, False, True]  # says nothing of height
    assert plane.over_table(beyond[None], margin=0.15).tolist() == [True]
    heights = plane.height(pts)
    assert heights[0] == pytest.approx(0.2, abs=1e-3) and heights[3] == pytest.approx(-0.3, abs=1e-3)
    region = plane.region(scene.xyz)
    assert region.shape == scene.label.shape
    assert region[scene.surface == 1].mean() > 0.98 and region[scene.surface >= 3].all()


def test_the_baseline_finds_exactly_the_two_boxes():
    scene = make_scene(floor_drop=0.7, noise=0.001)
    labels = PlaneComponents()(scene.xyz)
    assert labels.shape == scene.label.shape and labels.dtype == np.int64
    assert sorted(np.unique(labels).tolist()) == [0, 1, 2]
    m = match_objects(labels, scene.label)
    # each box matched by one component; the bottom centimetre of a box is cut off with the table
    assert len(m.gt_index) == 2 and (m.f_measure[m.gt_index, m.pred_index] > 0.9).all()
    assert not (labels[scene.surface <= 2] > 0).any()  # nothing on the table or the floor


def test_baseline_min_area_scales_with_the_frame_and_drops_small_components():
    b = PlaneComponents(min_area=300)
    assert b.min_pixels(480, 640) == 300 and b.min_pixels(240, 320) == 75
    scene = make_scene(noise=0.0)
    areas = np.bincount(scene.label.ravel())[1:]
    # at 120 x 160, a 640 x 480 minimum of 16x the smaller box's area drops only that box
    big = PlaneComponents(min_area=int(16 * (areas.min() + areas.max()) / 2))
    assert PlaneComponents(min_height=0.01)(scene.xyz).max() == 2
    assert big(scene.xyz).max() == 1
    with pytest.raises(ValueError, match="connectivity"):
        PlaneComponents(connectivity=6)


def test_table_filter_drops_masks_below_on_or_off_the_table_and_keeps_one_above():
    scene = make_scene(floor_drop=0.7, noise=0.0)
    xyz = scene.xyz.copy()
    plane = fit_table_plane(xyz, seed=0)
    box = scene.label == 1
    floor = scene.surface == 2
    table = scene.surface == 1
    border = np.zeros_like(box)
    border[:, :6] = True
    xyz[border] = 0  # an invalid depth band, as on a RealSense's left border
    masks = np.stack([box, floor, table, border])
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    kept_masks, kept_scores, keep = filter_instances_off_table(masks, scores, xyz, plane)
    assert keep.tolist() == [True, False, False, False]
    assert kept_masks.shape == (1, *box.shape) and kept_scores.tolist() == [0.9]
    # torch in, torch out
    tm, ts, tkeep = filter_instances_off_table(torch.from_numpy(masks), torch.from_numpy(scores), xyz, plane)
    assert isinstance(tm, torch.Tensor) and tm.shape[0] == 1 and tkeep.tolist() == keep.tolist()
    # a label map: kept ids renumbered in order, scores follow them
    label = np.zeros(box.shape, np.int64)
    label[floor] = 1
    label[box] = 2
    label[scene.label == 2] = 3
    out, out_scores = filter_label_map_off_table(label, {1: 0.5, 2: 0.9, 3: 0.8}, xyz, plane)
    assert np.array_equal(out == 1, box) and np.array_equal(out == 2, scene.label == 2)
    assert out_scores == {1: 0.9, 2: 0.8}
    # no masks at all (a model that found nothing)
    none, _, keep = filter_instances_off_table(np.zeros((0, *box.shape), bool), np.zeros(0), xyz, plane)
    assert none.shape == (0, *box.shape) and keep.shape == (0,)
    out, out_scores = filter_label_map_off_table(np.zeros(box.shape, np.int64), {}, xyz, plane)
    assert not out.any() and out_scores == {}
    with pytest.raises(ValueError, match="masks: expected"):
        filter_instances_off_table(masks[:, :10], scores, xyz, plane)


def test_boxes_touching_in_the_image_but_apart_in_depth_stay_two():
    """A low box in front of a tall one: their pixels meet in the image, their points lie
    centimetres apart (more than the 1.5 cm neighbour gap; a gap 100 times larger merges them)."""
    from scipy import ndimage

    scene = make_scene(boxes=((0.0, -0.05, 0.05, 0.03, 0.05), (0.0, 0.05, 0.05, 0.03, 0.12)))
    front, back = scene.label == 1, scene.label == 2
    assert (ndimage.binary_dilation(front, np.ones((3, 3), bool)) & back).any()  # neighbours in the image
    labels = PlaneComponents()(scene.xyz)
    assert labels.max() == 2
    for k in (1, 2):
        ids, counts = np.unique(labels[scene.label == k], return_counts=True)
        assert ids[np.argmax(counts)] > 0 and counts.max() > 0.8 * (scene.label == k).sum()
    assert len({int(np.bincount(labels[scene.label == k]).argmax()) for k in (1, 2)}) == 2
    assert PlaneComponents(neighbour_gap=100 * 0.015)(scene.xyz).max() == 1  # what the gap prevents


# ------------------------------------------------------------------ issue 30: the tolerance and the table's choice
def test_the_tolerance_fits_the_planes_own_residuals():
    """refit_tolerance: three robust standard deviations of the plane's residuals, clipped. Noise
    of 12 mm (a far structured-light camera): the fixed 1 cm holds three quarters of the plane,
    the refitted tolerance all but a few points; clean depth narrows it to the floor, 8-bit depth
    (5 mm steps) keeps every plane point an inlier; a candidate through clutter (residuals that
    reach the cap) keeps the fit's own."""
    from msm_plugin.geometry import refit_tolerance, residual_scale

    assert residual_scale(np.random.default_rng(0).normal(0, 0.004, 20000)) == pytest.approx(0.004, rel=0.05)
    assert residual_scale(np.zeros(0)) == 0.0
    xyz, truth, _, _ = _noisy_plane_cloud(noise=0.012, outlier_fraction=0.2)
    plane = fit_table_plane(xyz, seed=0)
    assert plane.tolerance == 0.01 and (plane.inliers & truth).sum() < 0.8 * truth.sum()
    fitted = refit_tolerance(plane, xyz, min_tolerance=0.005, max_tolerance=0.03)
    assert 0.015 < fitted.tolerance < 0.03 and (fitted.inliers & truth).sum() > 0.99 * truth.sum()
    assert np.array_equal(fitted.normal, plane.normal) and fitted.offset == plane.offset  # the plane stays
    clean, truth, _, _ = _noisy_plane_cloud(noise=0.0005)
    assert refit_tolerance(fit_table_plane(clean, seed=0), clean, min_tolerance=0.005).tolerance == 0.005
    z = clean[..., 2]
    steps = (clean * np.divide(np.round(z / 0.005) * 0.005, z, out=np.zeros_like(z), where=z > 0)[..., None])
    coarse = refit_tolerance(fit_table_plane(steps, seed=0), steps, min_tolerance=0.005)
    assert coarse.tolerance < 0.01 and coarse.inliers[truth].all()
    junk = np.random.default_rng(0).uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], (40, 50, 3)).astype(np.float32)
    wide = fit_table_plane(junk, seed=0)
    assert refit_tolerance(wide, junk) is wide
    with pytest.raises(ValueError, match="min_tolerance"):
        refit_tolerance(plane, xyz, min_tolerance=0.02, max_tolerance=0.01)


def test_plane_evidence_lies_on_and_explained_objects():
    """The evidence of the table's choice on the floor scene: both boxes stand on the table and
    lie above it, none under it; over the floor they float 0.7 m up (above within max_height
    only with a larger one). The table lies on the floor from much higher than an object's size,
    so neither lies on the other. explained_objects: the boxes stand on the table, a mask on the
    bare table top is explained too; the same plane with the objects under it explains none."""
    from msm_plugin.geometry import choose_table, explained_objects, plane_evidence
    from msm_plugin.geometry.table_choice import lies_on

    scene = make_scene(floor_drop=0.7, noise=0.001)
    table, floor = (min(table_plane_candidates(scene.xyz, seed=0, num_candidates=3),
                        key=lambda c: abs(c.offset - off)) for off in (scene.offset, scene.offset + 0.7))
    ev = plane_evidence(table, scene.xyz, scene.label)
    assert (ev.standing, ev.above, ev.below) == (2, 2, 0) and ev.outside > 0.9 * table.support.sum()
    low = plane_evidence(floor, scene.xyz, scene.label)
    assert (low.standing, low.above) == (0, 0) and low.clutter > 0.5 * (scene.surface == 1).sum()
    assert plane_evidence(floor, scene.xyz, scene.label, max_height=1.0).above == 2
    assert ev.key() > low.key()
    assert not lies_on(table, floor, scene.xyz) and not lies_on(floor, table, scene.xyz)
    assert choose_table([floor, table], scene.xyz, scene.label) == 1
    # no objects: the last key decides, the floor has the table high above it (clutter)
    assert choose_table([floor, table], scene.xyz, np.zeros_like(scene.label)) == 1
    assert explained_objects(table, scene.xyz, scene.label) == 2
    under = dataclasses.replace(table, normal=-table.normal, offset=-table.offset)  # the objects under it
    assert explained_objects(under, scene.xyz, scene.label) == 0
    bare = scene.label.copy()
    ys, xs = np.nonzero(scene.surface == 1)
    bare[ys.max() - 6: ys.max() - 1, xs.min() + 2: xs.min() + 12] = 3
    assert explained_objects(table, scene.xyz, bare) == 3
    with pytest.raises(ValueError, match="no candidate planes"):
        choose_table([], scene.xyz, scene.label)
