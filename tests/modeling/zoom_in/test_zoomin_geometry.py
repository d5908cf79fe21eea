import torch
import torch.nn.functional as F

from msm_plugin.modeling.zoom_in import (
    crop_and_resize,
    filter_crop_labels,
    pad_boxes,
    paste_crop_labels,
    paste_order,
    tight_boxes,
)
from msm_plugin.structures import filter_labels_by_depth, label_map_to_masks, renumber_labels, resize_nearest
from helpers.tolerance import assert_close_scaled


def test_tight_and_padded_boxes_exact():
    mask = torch.zeros(2, 50, 60, dtype=torch.bool)
    mask[0, 20:28, 10:31] = True  # x 10..30, y 20..27
    mask[1, 44:50, 0:9] = True  # x 0..8, y 44..49 (touches left and bottom edges)
    boxes = tight_boxes(mask)
    assert boxes.tolist() == [[10, 20, 30, 27], [0, 44, 8, 49]]
    padded = pad_boxes(boxes, padding=0.25, height=50, width=60)
    # box 0: x pad round(20 * .25) = 5, y pad round(7 * .25) = 2 (not square)
    # box 1: x pad 2 clipped at 0, y pad round(1.25) = 1 clipped at 49
    assert padded.tolist() == [[5, 18, 35, 29], [0, 43, 10, 49]]


def test_crop_and_resize_matches_torch_interpolate():
    torch.manual_seed(0)
    image = torch.rand(3, 30, 40)
    boxes = torch.tensor([[3, 5, 20, 17], [0, 0, 39, 29], [10, 2, 12, 28]])
    crops = crop_and_resize(image, boxes, size=16, mode="bilinear")
    near = crop_and_resize(image, boxes, size=16, mode="nearest")
    for i, (x0, y0, x1, y1) in enumerate(boxes.tolist()):
        patch = image[None, :, y0 : y1 + 1, x0 : x1 + 1]
        ref = F.interpolate(patch, size=(16, 16), mode="bilinear", align_corners=True)[0]
        assert_close_scaled(crops[i], ref, 1e-5)
        ref_n = F.interpolate(patch, size=(16, 16), mode="nearest")[0]
        assert torch.equal(near[i], ref_n)
    assert crops.shape == (3, 3, 16, 16)


def test_resize_nearest_matches_torch():
    labels = torch.randint(0, 5, (13, 13))
    out = resize_nearest(labels, height=7, width=20)
    ref = F.interpolate(labels[None, None].float(), size=(7, 20), mode="nearest")[0, 0].long()
    assert torch.equal(out, ref)


def test_crop_paste_round_trip_exact():
    # Objects 9 x 9 (box width 8 -> pad 2): padded boxes are 13 x 13, so crop_size 13 makes
    # both resizes the identity and the round trip exact.
    label = torch.zeros(40, 48, dtype=torch.long)
    label[5:14, 5:14] = 1
    label[20:29, 30:39] = 2
    label[22:31, 8:17] = 3
    masks = label_map_to_masks(label)
    boxes = pad_boxes(tight_boxes(masks), padding=0.25, height=40, width=48)
    crops = crop_and_resize(label[None], boxes, size=13, mode="nearest")[:, 0]
    crop_masks = crops == torch.arange(1, 4).view(-1, 1, 1)
    kept = filter_crop_labels(crops, crop_masks, threshold=0.5)
    order = paste_order(kept, boxes)
    pasted = paste_crop_labels(kept, boxes, order, height=40, width=48)
    assert torch.equal(pasted, label)


def test_crop_paste_round_trip_with_resizing():
    # Real resizing, upsampling as zoom-in does for small objects (boxes 31 and 37 px -> 64
    # -> back). The second stage sees the bilinear (align_corners) RGB crop, so its labels
    # are modelled by the argmax of the bilinear-cropped one-hot label map; pasting back
    # (nearest, floor) can add one boundary row/column at the bottom/right (the published
    # geometry does the same): each object keeps IoU >= 0.9 (21 x 21 -> 22 x 22 is 0.91).
    label = torch.zeros(64, 80, dtype=torch.long)
    label[10:31, 10:31] = 1
    label[30:55, 45:70] = 2
    masks = label_map_to_masks(label)
    boxes = pad_boxes(tight_boxes(masks), padding=0.25, height=64, width=80)
    one_hot = F.one_hot(label, 3).permute(2, 0, 1).float()
    crops = crop_and_resize(one_hot, boxes, size=64, mode="bilinear").argmax(dim=1)
    crop_masks = crop_and_resize(label[None], boxes, size=64, mode="nearest")[:, 0]
    crop_masks = crop_masks == torch.arange(1, 3).view(-1, 1, 1)
    kept = filter_crop_labels(crops, crop_masks)
    pasted = paste_crop_labels(kept, boxes, paste_order(kept, boxes), height=64, width=80)
    assert torch.unique(pasted).tolist() == [0, 1, 2]
    for k in (1, 2):  # ids follow the paste order, so match each object to its best id
        b = label == k
        iou = max(((pasted == j) & b).sum().item() / ((pasted == j) | b).sum().item() for j in (1, 2))
        assert iou >= 0.9


def test_overlap_filter():
    crop_mask = torch.zeros(1, 8, 8, dtype=torch.bool)
    crop_mask[0, :, :4] = True  # left half is the first-stage object
    labels = torch.zeros(1, 8, 8, dtype=torch.long)
    labels[0, 0:2, 0:4] = 1  # 100% inside
    labels[0, 2:4, 2:6] = 2  # exactly 50% inside -> kept
    labels[0, 4:6, 3:7] = 3  # 25% inside -> dropped
    labels[0, 6:8, 4:8] = 4  # 0% inside -> dropped
    out = filter_crop_labels(labels, crop_mask, threshold=0.5)
    assert sorted(torch.unique(out).tolist()) == [0, 1, 2]
    assert torch.equal(out[0, 0:4], labels[0, 0:4])


def test_paste_order_farthest_first():
    crop_labels = torch.ones(3, 4, 4, dtype=torch.long)
    boxes = torch.tensor([[0, 0, 3, 3]] * 3)
    xyz = torch.zeros(3, 3, 4, 4)
    xyz[0, 2] = 1.0
    xyz[1, 2] = 2.0
    xyz[2, 2, :2] = 3.0  # half the crop has no depth: the mean is over valid pixels only
    assert paste_order(crop_labels, boxes, xyz).tolist() == [2, 1, 0]
    # a crop's depth is the mean over its kept instances, not its background
    crop_labels[1, :, :2] = 0
    xyz[1, 2, :, :2] = 9.0
    assert paste_order(crop_labels, boxes, xyz).tolist() == [2, 1, 0]


def test_depth_ordered_paste_partial_overlap():
    image_h, image_w = 6, 10
    crops = torch.ones(2, 6, 6, dtype=torch.long)
    boxes = torch.tensor([[0, 0, 5, 5], [4, 0, 9, 5]])  # overlap on columns 4..5
    xyz = torch.zeros(2, 3, 6, 6)
    xyz[0, 2] = 0.5  # crop 0 near
    xyz[1, 2] = 1.5
    pasted = paste_crop_labels(crops, boxes, paste_order(crops, boxes, xyz), height=6, width=10)
    # the far crop is pasted first and gets id 1, the near crop id 2 and the overlap
    assert (pasted[:, 0:6] == 2).all() and (pasted[:, 6:] == 1).all()
    xyz[0, 2] = 3.0  # now crop 0 is far
    pasted = paste_crop_labels(crops, boxes, paste_order(crops, boxes, xyz), height=6, width=10)
    assert (pasted[:, 0:4] == 1).all() and (pasted[:, 4:] == 2).all()


def test_rgb_only_paste_order_by_area():
    crops = torch.ones(3, 4, 4, dtype=torch.long)
    boxes = torch.tensor([[0, 0, 3, 3], [0, 0, 9, 9], [0, 0, 5, 5]])
    assert paste_order(crops, boxes).tolist() == [1, 2, 0]


def test_depth_filter():
    label = torch.zeros(10, 10, dtype=torch.long)
    label[0:5, 0:4] = 3  # 20 pixels, 12 with depth (60%)
    label[5:10, 0:10] = 7  # 50 pixels, 45 with depth (90%)
    xyz = torch.zeros(3, 10, 10)
    xyz[2, 0:3, 0:4] = 1.0
    xyz[2, 5:10, 0:9] = 1.0
    assert torch.equal(filter_labels_by_depth(label, xyz, 0.5), label)
    out = filter_labels_by_depth(label, xyz, 0.8)
    assert torch.unique(out).tolist() == [0, 7]
    assert torch.equal(renumber_labels(out)[5:], torch.ones(5, 10, dtype=torch.long))


def test_renumber_and_masks():
    label = torch.tensor([[0, 5, 5], [9, 0, 2]])
    assert renumber_labels(label).tolist() == [[0, 2, 2], [3, 0, 1]]
    masks = label_map_to_masks(label)
    assert masks.shape == (3, 2, 3) and masks[0, 1, 2] and masks[2, 1, 0]
