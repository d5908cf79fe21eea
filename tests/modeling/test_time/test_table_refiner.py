"""TableRefiner: the model decides which pixels form which object, the depth where an object ends."""
import numpy as np
import pytest
from scipy import ndimage

from msm_plugin.modeling.test_time import TableRefiner
from helpers.box_scene import CAMERA, fold_scene, make_scene

# two boxes apart, and two boxes touching (depth alone merges them; of different heights, so
# that depth steps along their common border: flush boxes with coplanar faces look like one)
APART = ((-0.12, 0.0, 0.05, 0.04, 0.08), (0.12, 0.05, 0.04, 0.06, 0.05))
TOUCHING = ((-0.05, 0.0, 0.05, 0.05, 0.08), (0.05, 0.0, 0.05, 0.05, 0.05))


def _refiner():
    return TableRefiner()  # min_area 300 at 640 x 480: 19 pixels here; the boxes cover 250-340


def _objects(label) -> int:
    return len(np.unique(label[label > 0]))


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def _is_box(out, s, k):
    """out == k is box k down to its lowest centimetre (which counts as table), with hardly any
    table (a convex hull's rounding)."""
    mask = out == k
    return _iou(mask, s.label == k) > 0.9 and (mask & (s.surface == 1)).sum() <= 0.03 * mask.sum()


def test_a_mask_spilling_onto_the_table_is_cut_to_the_object():
    s = make_scene(boxes=APART)
    pred = s.label.copy()
    spill = np.zeros_like(pred, dtype=bool)
    ys, xs = np.nonzero(s.label == 1)
    spill[ys.min() - 3: ys.max() + 4, xs.min() - 3: xs.max() + 4] = True
    pred[spill & (s.label == 0)] = 1  # a blurred outline: table pixels around box 1
    out, scores = _refiner()(pred, s.xyz, {1: 0.9, 2: 0.8})
    assert sorted(np.unique(out)) == [0, 1, 2]
    assert _is_box(out, s, 1) and _is_box(out, s, 2)
    assert scores == {1: 0.9, 2: 0.8}


def test_a_mask_on_the_table_top_is_dropped_and_a_missed_object_added():
    s = make_scene(boxes=APART)
    pred = np.zeros_like(s.label)
    pred[s.label == 1] = 1
    table = (s.surface == 1)
    ys, xs = np.nonzero(table)
    blob = np.zeros_like(table)
    blob[ys.max() - 10: ys.max(), xs.min() + 5: xs.min() + 25] = True
    pred[blob & table] = 2  # a confident mask on the bare table
    out, scores = _refiner()(pred, s.xyz, {1: 0.9, 2: 0.95})
    assert _is_box(out, s, 1) and _is_box(out, s, 2)  # box 2: from depth alone
    assert scores == {1: 0.9, 2: 0.0}
    no_added = TableRefiner(add_missed=False)(pred, s.xyz, {1: 0.9, 2: 0.95})[0]
    assert sorted(np.unique(no_added)) == [0, 1]


def test_touching_objects_are_split_where_the_model_splits_them():
    s = make_scene(boxes=TOUCHING)
    assert len(np.unique(s.label)) == 3
    pred = s.label.copy()
    # the model's masks are a little short of the boxes: the rest goes to the nearest one
    inner = np.zeros_like(pred)
    for k in (1, 2):
        ys, xs = np.nonzero(s.label == k)
        box = np.zeros_like(pred, dtype=bool)
        box[ys.min() + 2: ys.max() - 1, xs.min() + 2: xs.max() - 1] = True
        inner[box & (s.label == k)] = k
    out, _ = _refiner()(inner, s.xyz, {1: 0.9, 2: 0.8})
    assert _is_box(out, s, 1) and _is_box(out, s, 2)


def test_one_mask_over_two_objects_apart_in_depth_is_split():
    s = make_scene(boxes=APART)
    pred = (s.label > 0).astype(np.int64)  # the model merged both boxes
    out, scores = _refiner()(pred, s.xyz, {1: 0.7})
    assert sorted(np.unique(out)) == [0, 1, 2]
    assert {_is_box(out, s, 1), _is_box(out, s, 2)} == {True}
    assert scores == {1: 0.7, 2: 0.7}


def test_the_inside_of_an_objects_hull_that_its_mask_claims_is_kept():
    s = make_scene(boxes=APART)
    xyz = s.xyz.copy()
    hole = np.zeros(s.label.shape, dtype=bool)
    ys, xs = np.nonzero(s.label == 1)
    cy, cx = int(ys.mean()), int(xs.mean())
    hole[cy - 3: cy + 3, cx - 3: cx + 3] = True
    xyz[hole] = 0  # missing depth inside the box (as inside a shiny bowl)
    out, _ = _refiner()(s.label, xyz, {1: 0.9, 2: 0.8})
    assert out[hole].tolist() == [1] * int(hole.sum()) and _is_box(out, s, 1)
    # without the model's mask there, the hole stays out
    assert not _refiner()(np.where(hole, 0, s.label), xyz, {1: 0.9, 2: 0.8})[0][hole].any()


def test_no_table_leaves_the_label_map_as_it_is():
    s = make_scene(boxes=APART)
    empty = np.zeros_like(s.xyz)
    out, scores = _refiner()(s.label, empty, {1: 0.5, 2: 0.4})
    assert np.array_equal(out, s.label) and scores == {1: 0.5, 2: 0.4}


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="min_support"):
        TableRefiner(min_support=1.5)
    with pytest.raises(ValueError, match="min_enclosure"):
        TableRefiner(min_enclosure=2.0)
    s = make_scene(boxes=APART)
    with pytest.raises(ValueError, match="differ in size"):
        _refiner()(s.label[:10], s.xyz, {})


def _large_scene(boxes):
    """A 240 x 320 scene (the camera's focal lengths doubled): faces wide enough to sample
    surface normals a few pixels either side of a border."""
    return make_scene(height=240, width=320, camera={k: 2 * v for k, v in CAMERA.items()}, boxes=boxes)


def test_objects_side_by_side_at_one_depth_stay_split_where_the_model_splits_them():
    # two boxes of one height, flush: no depth step and no crease between them, one block to depth
    s = _large_scene(((-0.05, 0.0, 0.05, 0.05, 0.08), (0.05, 0.0, 0.05, 0.05, 0.08)))
    assert len(np.unique(s.label)) == 3
    out, scores = _refiner()(s.label, s.xyz, {1: 0.9, 2: 0.8})
    assert sorted(np.unique(out)) == [0, 1, 2] and scores == {1: 0.9, 2: 0.8}
    assert _is_box(out, s, 1) and _is_box(out, s, 2)


def test_a_fragment_cut_out_of_one_flat_face_is_joined_again():
    s = _large_scene(((-0.1, 0.0, 0.1, 0.08, 0.05), (0.15, 0.05, 0.04, 0.06, 0.05)))
    height = np.abs(s.xyz @ s.normal + s.offset)
    top = (s.label == 1) & (np.abs(height - 0.05) < 0.002)  # box 1's top face
    fragment = ndimage.binary_erosion(top, iterations=14)  # well inside it
    assert 0 < fragment.sum() < 0.3 * (s.label == 1).sum()
    pred = np.where(fragment, 3, s.label)  # the model cut a print out of the face
    out, scores = _refiner()(pred, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7})
    assert sorted(np.unique(out)) == [0, 1, 2] and scores == {1: 0.9, 2: 0.8}
    assert _is_box(out, s, 1) and _is_box(out, s, 2)
    # the same face cut in two halves: neither half encloses the other, no evidence: kept split
    ys, xs = np.nonzero(s.label == 1)
    halves = np.where((s.label == 1) & (np.arange(pred.shape[1])[None, :] > xs.mean()), 3, s.label)
    assert len(np.unique(_refiner()(halves, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7})[0])) == 4


def test_a_mask_over_two_objects_and_the_table_between_gives_each_only_its_own_hull():
    s = make_scene(boxes=APART)
    ys, xs = np.nonzero(s.label > 0)
    pred = np.zeros_like(s.label)
    pred[ys.min(): ys.max() + 1, xs.min(): xs.max() + 1] = 1  # one blurred mask over both and the table
    out, scores = _refiner()(pred, s.xyz, {1: 0.7})
    assert sorted(np.unique(out)) == [0, 1, 2] and scores == {1: 0.7, 2: 0.7}
    # the table between the boxes lies inside the hull of both boxes together, not of either:
    # no table pixel more than 2 pixels from a box is given to an object
    far = ndimage.distance_transform_edt(s.label == 0) > 2
    assert not ((out > 0) & (s.surface == 1) & far).any()
    assert min(_iou(out == k, s.label == k) for k in (1, 2)) > 0.85


def test_min_support_decides_whether_a_partly_supported_mask_is_kept():
    """A mask over a box and as much table again: about half its valid pixels are support.
    min_support below that keeps it, above drops it (add_missed off: nothing comes back)."""
    s = make_scene(boxes=APART)
    box = s.label == 1
    mask = box.copy()
    while (mask & (s.surface == 1)).sum() < box.sum():
        mask = ndimage.binary_dilation(mask)
    label = mask.astype(np.int64)
    kept, scores = TableRefiner(min_support=0.25, add_missed=False)(label, s.xyz, {1: 0.9})
    assert _is_box(kept, s, 1) and scores == {1: 0.9}
    # (the plane explains the mask, standing on it: the self-check lets the drop stand)
    dropped, scores = TableRefiner(min_support=0.75, add_missed=False)(label, s.xyz, {1: 0.9})
    assert dropped.max() == 0 and scores == {}


def test_a_score_threshold_leaves_out_the_objects_added_from_depth():
    """Objects found from depth alone have no model score (0.0): a threshold, as msm-segment
    --score-threshold sets it, leaves them out, so that every object returned scores above it."""
    s = make_scene(boxes=APART)
    pred = np.zeros_like(s.label)
    pred[s.label == 1] = 1  # the model misses box 2
    out, scores = TableRefiner(score_threshold=0.5)(pred, s.xyz, {1: 0.9})
    assert sorted(np.unique(out)) == [0, 1] and _is_box(out, s, 1) and scores == {1: 0.9}
    out, scores = TableRefiner(score_threshold=0.95)(pred, s.xyz, {1: 0.9})  # box 1 scores below it too
    assert not out.any() and scores == {}
    assert TableRefiner(score_threshold=-1.0)(pred, s.xyz, {1: 0.9})[1] == {1: 0.9, 2: 0.0}  # below 0: all kept


# a large flat box (a book) over most of the table, and two boxes standing beside it: the book's
# top is the highest large plane, so the baseline's rule takes it for the table
BOOK = ((0.0, -0.02, 0.2, 0.16, 0.02), (-0.29, 0.22, 0.035, 0.035, 0.08), (0.29, 0.22, 0.035, 0.035, 0.07))


def test_the_plane_is_the_one_the_models_objects_stand_on_not_a_books_top():
    s = make_scene(boxes=BOOK, height=160, width=200)
    ref = _refiner()
    rule = ref.fit_plane(s.xyz)  # no objects: the baseline's rule
    assert abs(rule.offset - s.offset) > 0.015  # the book's top, 2 cm over the table
    plane = ref.fit_plane(s.xyz, objects=s.label)
    assert abs(plane.offset - s.offset) < 0.005 and abs(float(plane.normal @ s.normal)) > 0.999
    assert ref.fit_plane(s.xyz, objects=np.zeros_like(s.label)).offset == pytest.approx(rule.offset)  # a tie
    off = TableRefiner(plane_from_objects=False).fit_plane(s.xyz, objects=s.label)
    assert off.offset == pytest.approx(rule.offset)
    # refined with the book's top, the boxes beside it are dropped (without the self-check: with
    # it, the learned masks stay, test_a_plane_that_explains_few_objects_keeps_the_learned_masks);
    # with the chosen plane all three stay
    out, _ = TableRefiner(keep_learned_masks=False)(s.label, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7}, plane=rule)
    assert out.max() < 3
    out, _ = ref(s.label, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7})
    assert sorted(np.unique(out)) == [0, 1, 2, 3]
    assert all(_iou(out == k, s.label == k) > 0.8 for k in (1, 2, 3))


def test_the_plane_is_the_table_not_a_larger_wall_behind_it():
    # a wall 1.3 m away behind the table (0.9 m): the largest plane, and the table is not
    # parallel to it, so the rule takes the wall
    s = make_scene(boxes=APART, table_half=(0.3, 0.22))
    xyz = s.xyz.copy()
    empty = xyz[..., 2] == 0
    v, u = np.nonzero(empty)
    xyz[empty] = 1.3 * np.stack([(u - CAMERA["cx"]) / CAMERA["fx"], (v - CAMERA["cy"]) / CAMERA["fy"],
                                 np.ones(len(u))], -1)
    ref = _refiner()
    assert ref.fit_plane(xyz).offset == pytest.approx(1.3, abs=0.01)
    plane = ref.fit_plane(xyz, objects=s.label)
    assert abs(plane.offset - s.offset) < 0.005
    # a candidate with a small top cannot replace the rule's: the table's top holds about a
    # third of the wall's pixels, under a minimum share of a half
    assert TableRefiner(min_plane_share=0.5).fit_plane(xyz, objects=s.label).offset == pytest.approx(1.3, abs=0.01)


def test_two_halves_of_one_printed_box_are_joined_on_their_colours():
    # a flat box three times as long as it is wide, cut by the model across its middle: the
    # cut is under a third of either half's outline (no enclosure), and the surface runs on
    s = make_scene(boxes=((0.0, 0.0, 0.15, 0.05, 0.02),), height=160, width=200)
    box = s.label == 1
    ys, xs = np.nonzero(box)
    cut = int(np.median(xs))
    pred = np.where(box, np.where(np.arange(s.label.shape[1])[None, :] < cut, 1, 2), 0)
    grey = np.full(s.label.shape + (3,), 120, np.uint8)
    ref = _refiner()
    out, _ = ref(pred, s.xyz, {1: 0.9, 2: 0.8}, bgr=grey)
    assert sorted(np.unique(out).tolist()) == [0, 1] and _iou(out == 1, box) > 0.85
    # without colours, or with two colours, the cut stays
    out, _ = ref(pred, s.xyz, {1: 0.9, 2: 0.8})
    assert sorted(np.unique(out).tolist()) == [0, 1, 2]
    two = grey.copy()
    two[pred == 1] = (200, 40, 40)
    two[pred == 2] = (40, 40, 200)
    out, _ = ref(pred, s.xyz, {1: 0.9, 2: 0.8}, bgr=two)
    assert sorted(np.unique(out).tolist()) == [0, 1, 2]
    out, _ = TableRefiner(min_colour_similarity=None)(pred, s.xyz, {1: 0.9, 2: 0.8}, bgr=grey)
    assert sorted(np.unique(out).tolist()) == [0, 1, 2]
    with pytest.raises(ValueError, match="min_colour_similarity"):
        TableRefiner(min_colour_similarity=1.5)


# ------------------------------------------------------------------ rules a wrong change broke unnoticed
def test_a_mask_mostly_over_missing_depth_keeps_its_id_and_score():
    """Support is counted among a mask's valid pixels: a box whose depth is missing on three
    quarters of it (all but a rim one pixel wide: a shiny box) is kept, with its id and score,
    not dropped for the pixels without depth (and its hull gives it back its inside)."""
    s = make_scene(boxes=APART)
    xyz = s.xyz.copy()
    box = s.label == 2
    hole = ndimage.binary_erosion(box)
    assert hole.sum() > 0.75 * box.sum()
    xyz[hole] = 0.0
    out, scores = _refiner()(s.label, xyz, {1: 0.9, 2: 0.8})
    assert scores == {1: 0.9, 2: 0.8} and sorted(np.unique(out)) == [0, 1, 2]
    mine = out == 2  # the rim and what of the inside lies within the hull of its support
    assert (mine & box).sum() >= 0.95 * mine.sum() and mine.sum() > 0.4 * box.sum() and _is_box(out, s, 1)


def test_a_small_box_touching_a_large_one_in_3d_stays_its_own_object():
    """The two boxes are one 3-D component (the small one is taller: its side meets the large
    one's top), the small one an eighth of it (under min_share): it takes part because all
    of its own support lies there."""
    s = make_scene(boxes=((-0.02, 0.0, 0.1, 0.08, 0.08), (0.105, 0.0, 0.025, 0.025, 0.1)), height=160, width=200)
    small = s.label == 2
    assert small.sum() < 0.15 * (s.label > 0).sum()
    out, scores = _refiner()(s.label, s.xyz, {1: 0.9, 2: 0.8})
    assert sorted(np.unique(out)) == [0, 1, 2] and scores == {1: 0.9, 2: 0.8}
    assert _iou(out == 2, small) > 0.7 and _iou(out == 1, s.label == 1) > 0.9


def test_a_small_print_cut_out_of_a_face_is_joined_again():
    """The enclosure test measures the smaller mask's outline: a print of a few pixels inside a
    large face borders it all round (its outline is a small share of the face's)."""
    s = _large_scene(((-0.1, 0.0, 0.1, 0.08, 0.05), (0.15, 0.05, 0.04, 0.06, 0.05)))
    height = np.abs(s.xyz @ s.normal + s.offset)
    top = (s.label == 1) & (np.abs(height - 0.05) < 0.002)
    ys, xs = np.nonzero(ndimage.binary_erosion(top, iterations=10))
    cy, cx = int(np.median(ys)), int(np.median(xs))
    pred = s.label.copy()
    pred[cy - 3: cy + 3, cx - 3: cx + 3] = 3  # a 6 x 6 print (a logo) that the model cut out
    assert (pred == 3).sum() == 36 and top[pred == 3].all()
    out, scores = _refiner()(pred, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7})
    assert sorted(np.unique(out)) == [0, 1, 2] and scores == {1: 0.9, 2: 0.8}
    assert (out[pred == 3] == 1).all() and _is_box(out, s, 1)


@pytest.mark.parametrize("tall_first", [True, False])
def test_two_touching_boxes_of_different_heights_and_one_colour_stay_two(tall_first):
    """Side by side in one colour: their shared border and colours would join them, the
    surfaces' normals do not tell them apart (no crease along most of the border); only the
    depth step along it (the lower box's top beside the taller one's) keeps them two."""
    tall, low = (-0.05, 0.0, 0.05, 0.05, 0.08), (0.05, 0.0, 0.05, 0.05, 0.05)
    if not tall_first:
        tall, low = (tall[0], *low[1:]), (low[0], *tall[1:])
    s = _large_scene((tall, low))
    grey = np.full(s.label.shape + (3,), 120, np.uint8)
    out, scores = _refiner()(s.label, s.xyz, {1: 0.9, 2: 0.8}, bgr=grey)
    assert sorted(np.unique(out)) == [0, 1, 2] and scores == {1: 0.9, 2: 0.8}
    assert _is_box(out, s, 1) and _is_box(out, s, 2)


@pytest.mark.parametrize("fold_deg, faces", [(45.0, 2), (20.0, 1)])
def test_a_fold_sharper_than_the_crease_angle_stays_split(fold_deg, faces):
    """crease_angle is in degrees (30): two faces of one colour meeting along a ridge, without a
    depth step, stay two objects when their normals are 45 degrees apart, and join at 20."""
    xyz, label = fold_scene(fold_deg=fold_deg)
    grey = np.full(label.shape + (3,), 120, np.uint8)
    out, _ = _refiner()(label, xyz, {1: 0.9, 2: 0.8}, bgr=grey)
    assert _objects(out) == faces and _iou(out > 0, label > 0) > 0.9


def test_two_halves_of_a_two_tone_print_are_joined_on_their_colours():
    """The colour similarity is the Bhattacharyya coefficient of the halves' histograms: two
    halves printed in the same two colours, one half to half, the other three to one, are
    alike (about 0.96; their histograms' intersection, 0.74, or dot product, 0.5, would not be)."""
    s = make_scene(boxes=((0.0, 0.0, 0.15, 0.05, 0.02),), height=160, width=200)
    box = s.label == 1
    ys, xs = np.nonzero(box)
    cut = int(np.median(xs))
    cols = np.arange(s.label.shape[1])[None, :]
    pred = np.where(box, np.where(cols < cut, 1, 2), 0)
    red, blue = (40, 40, 200), (200, 60, 40)
    bgr = np.full(s.label.shape + (3,), 120, np.uint8)
    bgr[(pred == 1) & (cols % 2 == 0)], bgr[(pred == 1) & (cols % 2 == 1)] = red, blue  # 1 : 1 stripes
    bgr[(pred == 2) & (cols % 4 != 0)], bgr[(pred == 2) & (cols % 4 == 0)] = red, blue  # 3 : 1 stripes
    out, _ = _refiner()(pred, s.xyz, {1: 0.9, 2: 0.8}, bgr=bgr)
    assert _objects(out) == 1 and _iou(out > 0, box) > 0.85


@pytest.mark.parametrize("trim", [0.015, 0.018])
def test_the_books_table_is_found_with_masks_missing_their_bottom_centimetres(trim):
    """A model's masks often miss an object's lowest centimetre or two: an object stands on a
    plane when its lowest points lie within rest_height (5 cm) of it, not min_height (1 cm,
    the support's threshold), or no candidate holds any object and the book's top wins."""
    s = make_scene(boxes=BOOK, height=160, width=200)
    height = s.xyz @ s.normal + s.offset
    trimmed = np.where(height >= trim, s.label, 0)
    assert all(((trimmed == k) & (s.label == k)).sum() > 0.3 * (s.label == k).sum() for k in (1, 2, 3))
    plane = _refiner().fit_plane(s.xyz, objects=trimmed)
    assert abs(plane.offset - s.offset) < 0.005 and abs(float(plane.normal @ s.normal)) > 0.999


# ------------------------------------------------------------------ a refiner that cannot fail outright (issue 30)
def _heights(s):
    return s.xyz @ s.normal + s.offset


def _quantised(xyz, step):
    """``xyz`` with its depth kept in steps of ``step`` metres (8-bit depth: 5 mm), along each ray."""
    z = xyz[..., 2]
    q = np.where(z > 0, np.round(z / step) * step, 0.0)
    return (xyz * np.divide(q, z, out=np.zeros_like(z), where=z > 0)[..., None]).astype(np.float32)


def _is_table(plane, s):
    return abs(plane.offset - s.offset) < 0.005 and abs(float(plane.normal @ s.normal)) > 0.999


def _best_iou(out, s, k):
    return max([_iou(out == j, s.label == k) for j in range(1, int(out.max()) + 1)] or [0.0])


# close range at 45 degrees: a large box in the middle of the view and four objects round it,
# most of the view objects (the table is seen round them)
CLOSE = ((0.0, 0.0, 0.12, 0.08, 0.12), (-0.2, 0.12, 0.035, 0.08, 0.1), (0.2, 0.12, 0.035, 0.08, 0.1),
         (-0.19, -0.1, 0.03, 0.03, 0.1), (0.19, -0.1, 0.03, 0.03, 0.1))


@pytest.mark.parametrize("step", [None, 0.005])
def test_close_to_a_large_box_its_faces_are_not_taken_for_the_table(step):
    """The network's masks hold the objects' upper parts (their lowest 6 cm missing, as seen from
    close above), so no object stands on the table by its masks: the rule before took the box's
    front face (two objects in front of it "stand" on it) and kept two objects. The table is the
    surface they lie above and that the box's faces lie on; all five stay, given back their
    lower parts, with depth as it is and kept in 8 bits (5 mm steps)."""
    s = make_scene(boxes=CLOSE, distance=0.5, tilt_deg=45)
    assert (s.label > 0).mean() > 0.4
    xyz = s.xyz if step is None else _quantised(s.xyz, step)
    pred = np.where(_heights(s) > 0.06, s.label, 0)
    ref = _refiner()
    assert _is_table(ref.fit_plane(xyz, objects=pred), s)
    result = ref.refine(pred, xyz, {k: 0.9 for k in range(1, 6)})
    assert _objects(result.label_map) == 5 and result.report.notes() == []
    assert min(_best_iou(result.label_map, s, k) for k in range(1, 6)) > 0.85


def test_a_stacks_tray_top_is_not_taken_for_the_table():
    """A can on a tray, a tin on the can: the tray stands on the table, the can on the tray, one
    object each, and the rule before broke the tie with the highest large plane, the tray's top,
    and dropped the tray. The tray's top lies on the table: all three stay."""
    s = make_scene(boxes=((0.0, 0.0, 0.18, 0.14, 0.06), (0.0, 0.0, 0.04, 0.04, 0.18), (0.0, 0.0, 0.025, 0.025, 0.23)),
                   height=160, width=200)
    ref = _refiner()
    assert _is_table(ref.fit_plane(s.xyz, objects=s.label), s)
    out, scores = ref(s.label, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7})
    assert sorted(np.unique(out)) == [0, 1, 2, 3] and scores == {1: 0.9, 2: 0.8, 3: 0.7}
    assert min(_best_iou(out, s, k) for k in (1, 2, 3)) > 0.9
    # the rule before, for the record of what it did
    old = TableRefiner(robust_choice=False, adaptive_tolerance=False)
    assert not _is_table(old.fit_plane(s.xyz, objects=s.label), s)


def test_a_wall_patch_over_the_table_is_not_added_but_a_missed_box_is():
    """A wall 60 cm wide and tall standing across the back of the table (the table seen past its
    ends, so that the table's hull reaches under it), covered by no mask: no object-sized thing
    standing on the table, so it is not added (the rule before added it); box 2, which the
    network missed too, is."""
    s = make_scene(boxes=APART + ((0.0, 0.2, 0.3, 0.015, 0.6),))
    wall = s.label == 3
    pred = np.where(s.label == 1, 1, 0)
    out, scores = _refiner()(pred, s.xyz, {1: 0.9})
    assert not (out[wall] > 0).any()
    assert _objects(out) == 2 and _is_box(out, s, 1) and _iou(out == 2, s.label == 2) > 0.9
    assert scores == {1: 0.9, 2: 0.0}
    everything = TableRefiner(strict_additions=False)(pred, s.xyz, {1: 0.9})[0]
    assert (everything[wall] > 0).mean() > 0.9
    with pytest.raises(ValueError, match="max_object_size"):
        TableRefiner(max_object_size=0.0)


def test_a_plane_that_explains_few_objects_keeps_the_learned_masks():
    """The self-check: refined with the book's top, the boxes lie beside it, off its hull, and
    the book's mask lies flat on it: the plane explains one of three and the refiner would drop
    all three, so it keeps its input's masks and says so (reason kept_learned_masks), where the
    rule before dropped them. Masks on the bare table top are explained (they lie on it): those
    are dropped as before."""
    s = make_scene(boxes=BOOK, height=160, width=200)
    ref = _refiner()
    rule = ref.fit_plane(s.xyz)
    assert abs(rule.offset - s.offset) > 0.015  # the book's top
    result = ref.refine(s.label, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7}, plane=rule)
    assert np.array_equal(result.label_map, s.label) and result.scores == {1: 0.9, 2: 0.8, 3: 0.7}
    assert result.report.kept_learned and result.report.explained == 1 and result.report.dropped == 3
    (note,) = result.report.notes()
    assert note["reason"] == "kept_learned_masks" and "would have dropped 3 of the 3" in note["message"]
    # the instances the user scored out stay out of the kept masks, the rest renumbered in order
    low = TableRefiner(score_threshold=0.5).refine(s.label, s.xyz, {1: 0.9, 2: 0.8, 3: 0.1}, plane=rule)
    assert low.report.kept_learned and low.scores == {1: 0.9, 2: 0.8}
    assert np.array_equal(low.label_map, np.where(s.label == 3, 0, s.label))
    off = TableRefiner(keep_learned_masks=False, keep_beyond_hull=False).refine(s.label, s.xyz, {1: 0.9, 2: 0.8, 3: 0.7},
                                                                            plane=rule)
    assert not off.report.kept_learned and off.report.notes()[0]["reason"] == "plane_explains_few_objects"
    # masks on the bare table: the plane explains them, the refiner drops them
    table = (s.surface == 1)
    ys, xs = np.nonzero(table)
    bare = np.zeros_like(s.label)
    for k, x in enumerate((xs.min() + 4, xs.min() + 30, xs.max() - 30), start=1):
        patch = np.zeros_like(table)
        patch[ys.max() - 10: ys.max() - 2, x: x + 16] = True
        bare[patch & table] = k
    bare[s.label == 2] = 4
    dropped = TableRefiner(add_missed=False).refine(bare, s.xyz, {k: 0.9 for k in range(1, 5)})
    assert not dropped.report.kept_learned and dropped.report.explained == 4
    assert _objects(dropped.label_map) == 1


def test_a_mask_above_the_plane_beyond_the_tables_hull_keeps_its_learned_mask():
    """keep_beyond_hull: the table's visible top ends before box 2 (it stands on the plane past
    the table's edge, as an object on a large box stands where the box hides the table), so the
    refiner drops its mask: no support over the table. With keep_beyond_hull it keeps the
    learned mask (the default), counted in the report; a mask on the bare table is still dropped."""
    s = make_scene(boxes=((0.0, 0.0, 0.05, 0.04, 0.08), (0.22, 0.0, 0.04, 0.04, 0.06)), table_half=(0.14, 0.12),
                   height=160, width=200)
    assert (s.label == 2).sum() > 100
    pred = s.label.copy()
    table = s.surface == 1
    ys, xs = np.nonzero(table)
    pred[ys.max() - 8: ys.max() - 2, xs.min() + 4: xs.min() + 20] = 3  # a mask on the bare table
    pred[~table & (pred == 3)] = 0
    scores = {1: 0.9, 2: 0.8, 3: 0.7}
    plain = TableRefiner(add_missed=False, keep_beyond_hull=False).refine(pred, s.xyz, scores)
    assert _objects(plain.label_map) == 1 and plain.report.kept_beyond_hull == 0
    kept = TableRefiner(add_missed=False).refine(pred, s.xyz, scores)  # the default
    assert _objects(kept.label_map) == 2 and kept.report.kept_beyond_hull == 1
    assert _is_box(kept.label_map, s, 1) and np.array_equal(kept.label_map == 2, s.label == 2)
    assert kept.scores == {1: 0.9, 2: 0.8}
    assert not (kept.label_map[pred == 3] > 0).any()


def test_a_mask_mostly_without_depth_keeps_its_learned_mask_with_depthless_fraction():
    """depthless_fraction: an instance with valid depth on under that fraction of its pixels (an
    object nearer than the sensor's range) is not judged by depth: it keeps its learned mask where
    no other object took the pixels, counted in the report; a mask with depth on the bare table is
    still dropped."""
    s = make_scene(boxes=((0.0, 0.0, 0.05, 0.04, 0.08), (0.09, 0.0, 0.04, 0.04, 0.06)), height=160, width=200)
    xyz = s.xyz.copy()
    box2 = s.label == 2
    table = s.surface == 1
    xyz[box2] = 0.0  # box 2 has no depth but on a tenth of its pixels, which see the table behind it
    seen = np.flatnonzero(box2)[::10]
    xyz.reshape(-1, 3)[seen] = xyz[table & (s.label == 0)][: len(seen)]
    pred = s.label.copy()
    ty, tx = np.nonzero(table)
    pred[ty.max() - 8: ty.max() - 2, tx.min() + 4: tx.min() + 20] = 3  # a mask on the bare table
    pred[~table & (pred == 3)] = 0
    scores = {1: 0.9, 2: 0.8, 3: 0.7}
    plain = TableRefiner(add_missed=False, depthless_fraction=None).refine(pred, xyz, scores)
    assert plain.report.kept_without_depth == 0 and not (plain.label_map[box2] > 0).any()
    kept = TableRefiner(add_missed=False).refine(pred, xyz, scores)  # the default, 0.5
    assert kept.report.kept_without_depth == 1 and kept.report.dropped == plain.report.dropped - 1
    assert np.array_equal(kept.label_map == kept.label_map[box2][0], box2) and kept.label_map[box2][0] > 0
    assert not (kept.label_map[pred == 3] > 0).any()
    assert _is_box(kept.label_map, s, 1)
    with pytest.raises(ValueError, match="depthless_fraction"):
        TableRefiner(depthless_fraction=1.5)


def test_beyond_hull_ids_are_the_objects_above_the_plane_past_the_tables_edge():
    from msm_plugin.geometry import beyond_hull_ids

    s = make_scene(boxes=((0.0, 0.0, 0.05, 0.04, 0.08), (0.22, 0.0, 0.04, 0.04, 0.06)), table_half=(0.14, 0.12),
                   height=160, width=200)
    plane = TableRefiner().fit_plane(s.xyz, objects=s.label)
    assert beyond_hull_ids(plane, s.xyz, s.label) == [2]
    assert beyond_hull_ids(plane, s.xyz, np.zeros_like(s.label)) == []


def test_a_thing_taller_than_a_tabletop_object_is_not_added_from_depth_alone():
    """max_added_height: a 45 cm post on the table (a robot arm reaching down into the view), which
    no mask covers, is not added; box 2, which the network missed too, is. Without the limit the
    post passes for an object (it is narrower than max_object_size)."""
    s = make_scene(boxes=APART + ((0.0, -0.12, 0.02, 0.02, 0.45),), height=160, width=200)
    post = s.label == 3
    assert post.sum() > 50
    pred = np.where(s.label == 1, 1, 0)
    out, scores = _refiner()(pred, s.xyz, {1: 0.9})  # the default, 0.3 m
    assert not (out[post] > 0).any()
    assert _objects(out) == 2 and _is_box(out, s, 1) and _iou(out == 2, s.label == 2) > 0.9
    unlimited = TableRefiner(max_added_height=None)(pred, s.xyz, {1: 0.9})[0]
    assert (unlimited[post] > 0).mean() > 0.9 and _objects(unlimited) == 3
    with pytest.raises(ValueError, match="max_added_height"):
        TableRefiner(max_added_height=0.0)


def test_a_component_no_mask_covers_a_fair_share_of_goes_to_no_mask_whole():
    """partial_takes: a mask on a corner of a large flat board (under min_share of it, but all of
    the mask's support) takes only what it covers, not the board; so does a mask on the foot of a
    45 cm post (taller than max_added_height: an arm over a mask on its base). The rule before
    gave each the whole component."""
    s = make_scene(boxes=((0.0, 0.0, 0.15, 0.1, 0.03), (0.0, -0.2, 0.02, 0.02, 0.45)), height=160, width=200)
    board, post = s.label == 1, s.label == 2
    ys, xs = np.nonzero(board)
    corner = board & (ys.max() - 8 <= np.arange(s.label.shape[0])[:, None]) & (np.arange(s.label.shape[1]) <= xs.min() + 8)
    assert 0 < corner.sum() < 0.2 * board.sum()
    height = np.abs(s.xyz @ s.normal + s.offset)
    foot = post & (height < 0.3)
    assert 0.25 * post.sum() < foot.sum() < 0.8 * post.sum()  # over min_share of it: the height decides
    pred = np.zeros_like(s.label)
    pred[corner], pred[foot] = 1, 2
    ref = TableRefiner(add_missed=False)
    out = ref(pred, s.xyz, {1: 0.9, 2: 0.8})[0]
    assert _objects(out) == 2
    assert (out[board] > 0).sum() <= corner.sum() and (out[post] > 0).sum() <= foot.sum()
    whole = TableRefiner(add_missed=False, partial_takes=False)(pred, s.xyz, {1: 0.9, 2: 0.8})[0]
    assert (whole[board] > 0).sum() > 3 * corner.sum() and (whole[post] > 0).mean() > 0.8


def test_a_kept_mask_mostly_without_depth_keeps_its_whole_learned_mask():
    """depthless_support: box 2 has valid depth only on a corner of its pixels (a box top nearer
    than the sensor's range), all of it above the table: the refiner keeps its whole mask, not
    the hull of the corner. With depthless_fraction=None the mask is cut to that hull."""
    s = make_scene(boxes=((0.0, 0.0, 0.05, 0.04, 0.08), (0.13, 0.0, 0.06, 0.06, 0.06)), height=160, width=200)
    xyz = s.xyz.copy()
    box2 = s.label == 2
    ys, xs = np.nonzero(box2)
    keep = box2 & (np.arange(xyz.shape[0])[:, None] >= ys.max() - 5) & (np.arange(xyz.shape[1]) <= xs.min() + 8)
    assert 10 < keep.sum() < 0.3 * box2.sum()
    xyz[box2 & ~keep] = 0.0
    scores = {1: 0.9, 2: 0.8}
    out = TableRefiner(add_missed=False)(s.label, xyz, scores)[0]
    assert np.array_equal(out == out[keep][0], box2) and out[keep][0] > 0
    assert _is_box(out, s, 1)
    cut = TableRefiner(add_missed=False, depthless_fraction=None)(s.label, xyz, scores)[0]
    assert 0 < (cut == cut[keep][0]).sum() < 0.5 * box2.sum()
    with pytest.raises(ValueError, match="depthless_support"):
        TableRefiner(depthless_support=2.0)
