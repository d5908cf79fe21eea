import pytest
import torch

from msm_plugin.modeling.zoom_in import ZoomInRefiner
from msm_plugin.registry import build_meta_arch
from helpers.zoomin_stages import GreyLevelStage, GroundTruthStage, paint


def scene():
    label = torch.zeros(40, 48, dtype=torch.long)
    label[5:14, 5:14] = 1
    label[20:29, 30:39] = 2
    label[22:31, 8:17] = 3
    xyz = torch.zeros(3, 40, 48)
    xyz[2] = 1.0
    return {"image": paint(label), "xyz": xyz, "label": label, "height": 40, "width": 48}


def test_refiner_round_trip_and_batched_crops():
    second = GreyLevelStage()
    model = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=second, crop_size=13)
    model.eval()
    sample = scene()
    outputs = model([sample, sample])
    assert second.calls == [6]  # every crop of the batch in one second-stage call
    for out in outputs:
        assert torch.equal(out["label_map"], sample["label"])  # first-stage output kept
        refined = out["refined_label_map"]
        assert refined.dtype == torch.int64 and refined.shape == (40, 48)
        assert torch.equal(refined, sample["label"])
        masks = out["refined_instances"]["masks"]
        assert masks.shape == (3, 40, 48) and masks.dtype == torch.bool
        assert out["refined_instances"]["scores"].shape == (3,)


def test_refiner_chunks_and_rgb_only():
    second = GreyLevelStage()
    model = ZoomInRefiner(
        first_stage=GroundTruthStage(), second_stage=second, crop_size=13, max_crops_per_batch=2
    ).eval()
    sample = scene()
    del sample["xyz"]
    (out,) = model([sample])
    assert second.calls == [2, 1]
    assert torch.equal(out["refined_label_map"], sample["label"])


def test_refiner_depth_filter_drops_object_without_depth():
    sample = scene()
    sample["xyz"][2, 22:31, 8:17] = 0.0  # object 3 has no depth
    model = ZoomInRefiner(
        first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), crop_size=13,
        depth_filter_threshold=0.5,
    ).eval()
    (out,) = model([sample])
    refined = out["refined_label_map"]
    assert torch.unique(refined).tolist() == [0, 1, 2]
    assert (refined[22:31, 8:17] == 0).all()
    assert torch.equal(refined[:20], sample["label"][:20])


def test_refiner_keep_without_depth_gives_back_the_filtered_objects_first_stage_mask():
    """keep_without_depth: an object the depth filter takes out (nearer than the sensor's range,
    black or glossy) is not cropped but keeps its first-stage pixels that no refined mask claims."""
    sample = scene()
    sample["xyz"][2, 22:31, 8:17] = 0.0  # object 3 has no depth
    sample["xyz"][2, 22:24, 8:17] = 1.0  # but 2 of its 9 rows (22 %)
    second = GreyLevelStage()
    model = ZoomInRefiner(
        first_stage=GroundTruthStage(), second_stage=second, crop_size=13,
        depth_filter_threshold=0.5, keep_unrefined=True, keep_without_depth=True,
    ).eval()
    (out,) = model([sample])
    assert second.calls == [2]  # objects 1 and 2 cropped, object 3 not
    refined = out["refined_label_map"]
    assert torch.equal(refined > 0, sample["label"] > 0)
    assert torch.unique(refined[22:31, 8:17]).numel() == 1 and int(refined[25, 10]) == 3
    assert out["notes"] == []  # the object is found, not dropped
    # without it (the published rule) the object is dropped, and with it a filter of None changes nothing
    off = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), crop_size=13,
                        depth_filter_threshold=0.5, keep_unrefined=True).eval()
    assert (off([sample])[0]["refined_label_map"][22:31, 8:17] == 0).all()


def test_refiner_rejects_crop_instances_outside_the_mask():
    # The second stage sees the whole scene; a neighbour partly inside a crop must not be
    # pasted from that crop (overlap < 50%), so it is not duplicated or enlarged.
    label = torch.zeros(30, 30, dtype=torch.long)
    label[4:13, 4:13] = 1
    label[4:13, 14:23] = 2  # next to object 1, inside its padded box
    sample = {"image": paint(label), "label": label, "xyz": torch.ones(3, 30, 30)}
    model = ZoomInRefiner(
        first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), crop_size=13
    ).eval()
    (out,) = model([sample])
    assert torch.equal(out["refined_label_map"], label)


def test_refiner_no_objects_and_training_mode():
    sample = scene()
    sample["label"] = torch.zeros_like(sample["label"])
    model = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=GreyLevelStage()).eval()
    (out,) = model([sample])
    assert (out["refined_label_map"] == 0).all()
    assert out["refined_instances"]["masks"].shape == (0, 40, 48)
    with pytest.raises(RuntimeError, match="inference-only"):
        model.train()([sample])


def test_refiner_is_registered():
    model = build_meta_arch(
        "ZoomInRefiner", first_stage=GroundTruthStage(), second_stage=GreyLevelStage()
    )
    assert isinstance(model, ZoomInRefiner) and model.crop_size == 224


class _BlindStage(GreyLevelStage):
    """Second stage that sees nothing in crops whose centre pixel has ``grey``."""

    def __init__(self, grey):
        super().__init__()
        self.grey = grey

    def forward(self, batched_inputs):
        outs = super().forward(batched_inputs)
        for x, out in zip(batched_inputs, outs):
            s = x["image"].shape[-1]
            if int(x["image"][0, s // 2, s // 2]) == self.grey:
                out["label_map"] = torch.zeros_like(out["label_map"])
        return outs


def test_refiner_drops_or_keeps_an_object_its_crop_misses():
    sample = scene()
    second = _BlindStage(grey=40 * 2 + 20)  # object 2's crop comes back empty
    published = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=second, crop_size=13).eval()
    (out,) = published([sample])
    assert (out["refined_label_map"][20:29, 30:39] == 0).all()  # dropped
    assert torch.unique(out["refined_label_map"]).tolist() == [0, 1, 2]
    keeping = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=second, crop_size=13,
                            keep_unrefined=True).eval()
    (out,) = keeping([sample])
    refined = out["refined_label_map"]
    assert torch.unique(refined).tolist() == [0, 1, 2, 3]
    # the same partition as the first stage: object 2 back with its own first-stage pixels
    for k in (1, 2, 3):
        ids = torch.unique(refined[sample["label"] == k])
        assert ids.numel() == 1 and int(ids) > 0
    assert torch.equal(refined > 0, sample["label"] > 0)


def test_paste_unrefined_leaves_claimed_pixels_to_the_refined_masks():
    from msm_plugin.modeling.zoom_in import paste_unrefined

    first = torch.zeros(10, 10, dtype=torch.long)
    first[0:4, 0:4] = 1  # its crop kept an instance, which grew onto object 2
    first[0:4, 4:8] = 2  # its crop kept nothing
    first[6:9, 0:3] = 3  # its crop kept nothing and a refined mask covers most of it
    refined = torch.zeros(10, 10, dtype=torch.long)
    refined[0:4, 0:5] = 1
    refined[5:9, 0:3] = 2
    kept = torch.zeros(3, 5, 5, dtype=torch.long)
    kept[0, 1:3, 1:3] = 1
    out = paste_unrefined(refined, first, kept, threshold=0.5)
    assert torch.equal(out[0:4, 0:5], refined[0:4, 0:5])  # refined pixels win
    back = out[0:4, 5:8]
    assert torch.unique(back).numel() == 1 and int(back[0, 0]) not in (0, 1, 2)  # 3/4 of object 2 free
    assert torch.equal(out[5:9, 0:3], refined[5:9, 0:3])  # object 3 mostly claimed: left out
    assert torch.unique(out).tolist() == [0, 1, 2, 3]
    none = paste_unrefined(refined, first, kept, threshold=0.8)
    assert torch.equal(none, refined)  # 3/4 < 0.8: object 2 stays out too


def test_min_inside_keeps_an_object_the_first_stage_joined_in_part_to_its_neighbour():
    truth = torch.zeros(30, 40, dtype=torch.long)
    truth[4:12, 4:12] = 1  # A
    truth[4:12, 12:21] = 2  # B, beside A: the first stage joins its three left columns to A
    truth[14:22, 4:12] = 3  # C, below A (inside A's padded box), found on its own
    first = torch.zeros_like(truth)
    first[truth == 1] = 1
    first[4:12, 12:15] = 1  # of the eight columns of B in A's crop (padded by half), three
    first[truth == 3] = 2
    sample = {"image": paint(truth), "label": first, "xyz": torch.ones(3, 30, 40)}
    b_free = (truth == 2) & (first == 0)

    kw = dict(first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), crop_size=16, padding=0.5)
    published = ZoomInRefiner(**kw).eval()
    (out,) = published([sample])
    assert (out["refined_label_map"][b_free] == 0).all()  # B lies 3/8 inside A's mask: dropped

    model = ZoomInRefiner(**kw, min_inside=0.3).eval()
    (out,) = model([sample])
    refined = out["refined_label_map"]
    a_id = int(torch.mode(refined[truth == 1]).values)
    b_ids = refined[truth == 2]
    b_id = int(torch.mode(b_ids).values)
    assert b_id not in (0, a_id) and (b_ids == b_id).float().mean() >= 0.6  # B, apart from A
    assert (refined[truth == 1] == a_id).float().mean() >= 0.9
    # C lies on another first-stage object's mask: pasted from its own crop only, once
    c_ids = torch.unique(refined[truth == 3])
    assert c_ids.numel() == 1 and int(c_ids) not in (0, a_id, b_id)
    assert torch.unique(refined).numel() == 4
    # 3/8 inside is under a min_inside of 0.5: B is dropped again
    (out,) = ZoomInRefiner(**kw, min_inside=0.5).eval()([sample])
    assert (out["refined_label_map"][b_free] == 0).all()
    with pytest.raises(ValueError, match="min_inside"):
        ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), min_inside=1.5)


def test_filter_crop_labels_with_free_keeps_instances_on_the_mask_or_uncovered_pixels():
    from msm_plugin.modeling.zoom_in.paste import filter_crop_labels_with_free

    labels = torch.zeros(1, 4, 10, dtype=torch.long)
    labels[0, :, 0:4] = 1  # all on the mask
    labels[0, :, 4:7] = 2  # a third on the mask, the rest uncovered
    labels[0, :, 7:10] = 3  # a third on the mask, the rest on another object
    mask = torch.zeros(1, 4, 10, dtype=torch.bool)
    mask[0, :, 0:5] = True
    mask[0, :, 7] = True
    free = torch.zeros_like(mask)
    free[0, :, 5:7] = True
    out = filter_crop_labels_with_free(labels, mask, free, threshold=0.5, min_inside=0.3)
    assert torch.unique(out).tolist() == [0, 1, 2]
    assert torch.equal(out[labels != 3], labels[labels != 3])
    assert torch.unique(filter_crop_labels_with_free(labels, mask, free, min_inside=0.4)).tolist() == [0, 1]
    with pytest.raises(ValueError, match="crop_free"):
        filter_crop_labels_with_free(labels, mask, free[:, :2])


class _EmptyStage(GreyLevelStage):
    """Second stage that finds nothing in any crop."""

    def forward(self, batched_inputs):
        outs = super().forward(batched_inputs)
        for out in outs:
            out["label_map"] = torch.zeros_like(out["label_map"])
        return outs


def test_a_zoom_in_that_drops_most_first_stage_objects_says_so():
    from msm_plugin.inference import Predictor

    sample = scene()
    sample["xyz"][2, 22:31, 8:17] = 0.0  # object 3 has no depth: the depth filter drops it
    # the first stage reads the objects off the painted image (as the Predictor below gives no "label")
    published = ZoomInRefiner(first_stage=GreyLevelStage(), second_stage=_EmptyStage(), crop_size=13).eval()
    (out,) = published([sample])
    assert not out["refined_label_map"].any()
    (note,) = out["notes"]
    assert note == {"stage": "zoom_in", "reason": "dropped_most_objects",
                    "message": "the zoom-in dropped 3 of the first stage's 3 objects (1 with valid depth on under 50% "
                               "of their pixels, 2 whose crops kept no instance)"}
    # the note reaches the Prediction, with or without the test-time stages after it
    frame = (sample["image"].permute(1, 2, 0).numpy().copy(), sample["xyz"].permute(1, 2, 0).numpy().copy())
    assert Predictor.from_model(published).predict(*frame).notes == [note]
    # given their own masks back (keep_unrefined), objects 1 and 2 stay: 1 of 3 dropped, no note
    keeping = ZoomInRefiner(first_stage=GreyLevelStage(), second_stage=_EmptyStage(), crop_size=13,
                            keep_unrefined=True).eval()
    (out,) = keeping([sample])
    assert torch.unique(out["refined_label_map"]).tolist() == [0, 1, 2] and out["notes"] == []
    (out,) = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), crop_size=13).eval()([scene()])
    assert out["notes"] == []


class _BlindTo(GreyLevelStage):
    """Second stage that never finds object ``k`` (its grey level) in any crop."""

    def __init__(self, k):
        super().__init__()
        self.k = k

    def forward(self, batched_inputs):
        outs = super().forward(batched_inputs)
        for out in outs:
            out["label_map"] = torch.where(out["label_map"] == self.k, 0, out["label_map"])
        return outs


def test_an_object_whose_crop_keeps_only_a_min_inside_neighbour_keeps_its_first_stage_mask():
    """A's crop: the second stage misses A and finds B, which lies 3/8 inside A's first-stage
    mask and otherwise on uncovered pixels (kept by min_inside). B is no refinement of A: A
    keeps its own first-stage pixels that B does not claim (keep_unrefined counts only the
    instances the published rule keeps)."""
    truth = torch.zeros(30, 40, dtype=torch.long)
    truth[4:12, 4:12] = 1  # A
    truth[4:12, 12:21] = 2  # B, beside A: the first stage joins its three left columns to A
    first = torch.zeros_like(truth)
    first[truth == 1] = 1
    first[4:12, 12:15] = 1
    sample = {"image": paint(truth), "label": first, "xyz": torch.ones(3, 30, 40)}
    model = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=_BlindTo(1), crop_size=16,
                          padding=0.5, keep_unrefined=True, min_inside=0.3).eval()
    (out,) = model([sample])
    refined = out["refined_label_map"]
    a_ids, b_ids = torch.unique(refined[truth == 1]), refined[truth == 2]
    b_id = int(torch.mode(b_ids).values)
    assert a_ids.numel() == 1 and int(a_ids) not in (0, b_id)  # A, whole, apart from B
    assert b_id != 0 and (b_ids == b_id).float().mean() >= 0.6  # B: from A's crop only (its edges resized)
    assert torch.unique(refined).numel() == 3 and out["notes"] == []
