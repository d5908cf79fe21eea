"""UOIS metrics: the worked examples of the definition, edge cases, input checks, and
agreement with the straightforward loop implementation (bench/uois_reference.py)."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from msm_plugin.evaluation.uois import (
    METRIC_KEYS,
    boundary_tolerance,
    disk_kernel,
    match_objects,
    uois_metrics,
)
from helpers.tolerance import assert_close_scaled

_BENCH = Path(__file__).resolve().parents[2] / "bench"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, _BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


reference = _load("uois_reference")
reference_uois_metrics = reference.reference_uois_metrics


def grid(text: str) -> np.ndarray:
    """'2 2 3 3 / 2 2 3 3 / ...' -> (H, W) int64."""
    return np.array([[int(v) for v in row.split()] for row in text.split("/")], dtype=np.int64)


ZERO = "0 0 0 0"
G_TWO = grid(f"2 2 3 3 / 2 2 3 3 / {ZERO} / {ZERO}")


def assert_same(ours: dict, ref: dict, tol: float = 1e-12):
    assert set(ours) == set(ref)
    for key in METRIC_KEYS:
        assert abs(ours[key] - ref[key]) <= tol, (key, ours[key], ref[key])
    for key in ("n_gt", "n_pred", "n_matched"):
        assert ours[key] == ref[key], key


# ---------------------------------------------------------------- worked examples (metrics.md)


def test_example_a_merge():
    pred = grid(f"5 5 5 5 / 5 5 5 5 / {ZERO} / {ZERO}")
    m = uois_metrics(pred, G_TWO)
    assert m["overlap_p"] == m["overlap_r"] == m["overlap_f"] == 0.5
    assert m["percent_75"] == 0
    assert m["boundary_p"] == pytest.approx(3 / 4, abs=1e-12)
    assert m["boundary_r"] == pytest.approx(3 / 7, abs=1e-12)
    assert m["boundary_f"] == pytest.approx(0.5455, abs=1e-4)
    assert (m["n_gt"], m["n_pred"], m["n_matched"]) == (2, 1, 1)


def test_example_b_split():
    gt = grid(f"2 2 2 2 / 2 2 2 2 / {ZERO} / {ZERO}")
    pred = grid(f"4 4 7 7 / 4 4 7 7 / {ZERO} / {ZERO}")
    m = uois_metrics(pred, gt)
    assert m["overlap_p"] == m["overlap_r"] == m["overlap_f"] == 0.5
    assert m["percent_75"] == 0


def test_example_c_partial_overlap_and_false_positive():
    pred = grid(f"7 7 7 0 / 7 7 7 0 / {ZERO} / 9 9 9 9")
    m = uois_metrics(pred, G_TWO)
    match = match_objects(pred, G_TWO)
    pairs = {(int(match.gt_ids[i]), int(match.pred_ids[j])) for i, j in zip(match.gt_index, match.pred_index)}
    assert pairs == {(2, 7), (3, 9)}
    assert m["overlap_p"] == pytest.approx(0.4, abs=1e-12)
    assert m["overlap_r"] == pytest.approx(0.5, abs=1e-12)
    assert m["overlap_f"] == pytest.approx(0.4444, abs=1e-4)
    assert m["percent_75"] == 0.5
    assert m["boundary_p"] == pytest.approx(7 / 8, abs=1e-12)
    assert m["boundary_r"] == pytest.approx(6 / 7, abs=1e-12)
    assert m["boundary_f"] == pytest.approx(0.866, abs=1e-3)


def test_example_d_relabelled_perfect_match():
    pred = np.where(G_TWO == 2, 11, np.where(G_TWO == 3, 4, 0))
    m = uois_metrics(pred, G_TWO)
    assert all(m[k] == 1.0 for k in METRIC_KEYS)


def test_example_e_exactly_075_is_not_counted():
    gt = grid(f"2 2 2 2 / {ZERO} / {ZERO} / {ZERO}")
    pred = grid(f"0 5 5 5 / 5 0 0 0 / {ZERO} / {ZERO}")
    match = match_objects(pred, gt)
    assert match.f_measure[0, 0] == 0.75
    assert uois_metrics(pred, gt)["percent_75"] == 0


def test_example_f_table_label_left_in():
    gt = grid("1 1 1 1 / 1 2 2 1 / 1 2 2 1 / 1 1 1 1")
    pred = grid(f"{ZERO} / 0 2 2 0 / 0 2 2 0 / {ZERO}")
    m = uois_metrics(pred, gt)
    assert m["overlap_p"] == 1 and m["overlap_r"] == 0.25
    assert m["overlap_f"] == pytest.approx(0.4, abs=1e-12)
    assert m["percent_75"] == 0.5
    m = uois_metrics(pred, gt, ignore_labels=(0, 1))
    assert all(m[k] == 1.0 for k in METRIC_KEYS)


# ------------------------------------------------------------------------------ edge cases


def test_no_prediction():
    m = uois_metrics(np.zeros((4, 4), np.int64), G_TWO)
    assert (m["overlap_p"], m["overlap_r"], m["overlap_f"]) == (1, 0, 0)
    assert (m["boundary_p"], m["boundary_r"], m["boundary_f"]) == (1, 0, 0)
    assert m["percent_75"] == 0 and m["n_gt"] == 2 and m["n_pred"] == 0


def test_no_ground_truth():
    m = uois_metrics(G_TWO, np.zeros((4, 4), np.int64))
    assert (m["overlap_p"], m["overlap_r"], m["overlap_f"]) == (0, 1, 0)
    assert (m["boundary_p"], m["boundary_r"], m["boundary_f"]) == (0, 1, 0)
    assert m["percent_75"] == 0


def test_neither():
    m = uois_metrics(np.zeros((3, 5), np.int64), np.zeros((3, 5), np.int64))
    assert all(m[k] == 1.0 for k in METRIC_KEYS)
    assert (m["n_gt"], m["n_pred"], m["n_matched"]) == (0, 0, 0)


def test_zero_f_pairs_are_matched_and_counted():
    gt = grid(f"2 2 0 0 / {ZERO} / {ZERO} / 0 0 3 3")
    pred = grid(f"{ZERO} / 0 0 5 5 / {ZERO} / {ZERO}")
    m = uois_metrics(pred, gt)
    assert m["n_matched"] == 1 and m["overlap_p"] == 0 and m["overlap_f"] == 0


# --------------------------------------------------------------------------- the boundary


def test_tolerance_radius():
    assert boundary_tolerance(480, 640) == 3
    assert boundary_tolerance(224, 224) == 1
    assert disk_kernel(1).tolist() == [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    k = disk_kernel(3)
    assert k.shape == (7, 7) and k[3, 0] == 1 and k[0, 1] == 0 and k.sum() == 29


def test_seg2bmap_rule():
    mask = grid("0 0 0 0 / 0 1 1 0 / 0 1 1 0 / 0 0 0 0").astype(bool)
    expected = grid("1 1 1 0 / 1 0 1 0 / 1 1 1 0 / 0 0 0 0").astype(bool)
    assert np.array_equal(reference.seg2bmap(mask), expected)
    # An object filling the image has no boundary (the image border is never marked).
    assert not reference.seg2bmap(np.ones((3, 4), bool)).any()


def test_whole_image_object_has_vacuous_boundary_precision():
    ones = np.ones((4, 4), np.int64)
    assert all(uois_metrics(ones, ones)[k] == 1.0 for k in METRIC_KEYS)


# --------------------------------------------------------------------------- input checks


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="differ in shape"):
        uois_metrics(np.zeros((4, 5), np.int64), np.zeros((4, 4), np.int64))


def test_not_a_label_map():
    with pytest.raises(ValueError, match="pred: expected a \\(H, W\\) label map"):
        uois_metrics(np.zeros((1, 4, 4), np.int64), np.zeros((4, 4), np.int64))


def test_negative_labels_are_an_error():
    gt = G_TWO.copy()
    gt[3, 3] = -1
    with pytest.raises(ValueError, match="gt: labels must be non-negative, found -1"):
        uois_metrics(G_TWO, gt)


def test_non_integer_labels_are_an_error():
    with pytest.raises(TypeError, match="pred: labels must be integers, found the value 0.5"):
        uois_metrics(np.full((4, 4), 0.5), G_TWO)
    with pytest.raises(TypeError, match="labels must be integers, got dtype"):
        uois_metrics(np.full((4, 4), "a"), G_TWO)


def test_torch_tensors_and_other_dtypes():
    pred = grid(f"7 7 7 0 / 7 7 7 0 / {ZERO} / 9 9 9 9")
    expected = uois_metrics(pred, G_TWO)
    assert uois_metrics(torch.from_numpy(pred), torch.from_numpy(G_TWO)) == expected
    assert uois_metrics(pred.astype(np.uint8), G_TWO.astype(np.int32)) == expected
    assert uois_metrics(pred.astype(np.float32), G_TWO) == expected


def test_large_ids_take_the_same_path_results():
    pred = grid(f"7 7 7 0 / 7 7 7 0 / {ZERO} / 9 9 9 9")
    expected = uois_metrics(pred, G_TWO)
    # uint16 maps, a dense bincount, np.unique of the labels, np.unique of the pairs.
    for offset, scale in ((300, 1), (300, 300), (70_000, 70_000), (2**40, 2**40), (60_000, 1)):
        big_pred = np.where(pred > 0, pred + offset, 0)
        big_gt = np.where(G_TWO > 0, G_TWO * scale + offset, 0)
        assert uois_metrics(big_pred, big_gt) == expected


# ------------------------------------------------------- agreement with the loop reference

label_maps = st.tuples(st.integers(1, 9), st.integers(1, 9)).flatmap(
    lambda hw: st.tuples(
        arrays(np.int64, hw, elements=st.sampled_from([0, 0, 1, 2, 3, 4, 300])),
        arrays(np.int64, hw, elements=st.sampled_from([0, 0, 1, 2, 5, 6, 7])),
    )
)


@settings(max_examples=200, deadline=None)
@given(label_maps, st.sampled_from([(0,), (0, 1)]))
def test_matches_reference_on_random_maps(maps, ignore):
    gt, pred = maps
    ours = uois_metrics(pred, gt, ignore_labels=ignore)
    ref = reference_uois_metrics(pred, gt, ignore_labels=ignore)
    # Both build bit-identical F matrices and match them with the same solver, so even the
    # matching-dependent values agree exactly.
    assert_same(ours, ref)


@settings(max_examples=100, deadline=None)
@given(label_maps, st.randoms(use_true_random=False))
def test_relabelling_does_not_change_the_scores(maps, rnd):
    gt, pred = maps
    ids = sorted(set(np.unique(pred).tolist()) - {0})
    new_ids = rnd.sample(range(1, 1000), len(ids))
    lut = {0: 0, **dict(zip(ids, new_ids))}
    relabelled = np.vectorize(lut.get, otypes=[np.int64])(pred)
    a, b = match_objects(pred, gt), match_objects(relabelled, gt)
    total_a = a.f_measure[a.gt_index, a.pred_index].sum()
    total_b = b.f_measure[b.gt_index, b.pred_index].sum()
    assert_close_scaled(total_a, total_b, 1e-12)  # both matchings are optimal
    pairs_a = {(int(a.gt_ids[i]), lut[int(a.pred_ids[j])]) for i, j in zip(a.gt_index, a.pred_index)}
    pairs_b = {(int(b.gt_ids[i]), int(b.pred_ids[j])) for i, j in zip(b.gt_index, b.pred_index)}
    ma, mb = uois_metrics(pred, gt), uois_metrics(relabelled, gt)
    if pairs_a == pairs_b:
        assert ma == mb
    else:  # a tie: only the matching-independent values must agree
        assert (ma["n_gt"], ma["n_pred"], ma["n_matched"]) == (mb["n_gt"], mb["n_pred"], mb["n_matched"])


@settings(max_examples=100, deadline=None)
@given(arrays(np.int64, st.tuples(st.integers(1, 9), st.integers(1, 9)), elements=st.integers(0, 6)))
def test_a_perfect_prediction_scores_all_ones(gt):
    perm = np.array([0, 12, 3, 40, 5, 61, 7])
    m = uois_metrics(perm[gt], gt)
    assert all(m[k] == 1.0 for k in METRIC_KEYS)


def test_matches_reference_on_realistic_scenes():
    bench = _load("bench_metrics")
    for pred, gt in bench.make_pairs(3, 120, 160, seed=1) + bench.make_pairs(1, 480, 640, seed=2):
        assert_same(uois_metrics(pred, gt), reference_uois_metrics(pred, gt))
        # Bounds and F consistency on the realistic case too.
        m = uois_metrics(pred, gt)
        assert all(0.0 <= m[k] <= 1.0 for k in METRIC_KEYS)
        p, r = m["overlap_p"], m["overlap_r"]
        assert math.isclose(m["overlap_f"], 2 * p * r / (p + r) if p + r else 0.0)


def test_cv2_disk_dilation_matches_the_distance_definition():
    rng = np.random.default_rng(0)
    import cv2

    for radius in (1, 2, 3):
        mask = (rng.random((15, 17)) < 0.05).astype(np.uint8)
        dilated = cv2.dilate(mask, disk_kernel(radius)).astype(bool)
        ys, xs = np.nonzero(mask)
        yy, xx = np.mgrid[:15, :17]
        expected = np.zeros_like(dilated)
        for y, x in zip(ys, xs):
            expected |= (yy - y) ** 2 + (xx - x) ** 2 <= radius * radius
        assert np.array_equal(dilated, expected)
