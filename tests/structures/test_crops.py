"""Zoom-in training crops (the data mapper's zoom_in_crop) and inference crops (ZoomInRefiner)
follow one convention: the same object, with the same box, gives the same image and XYZ
pixels."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from msm_plugin.data.transforms import zoom_in_box, zoom_in_crop
from msm_plugin.modeling.zoom_in import ZoomInRefiner
from msm_plugin.structures.crops import crop_and_resize, pad_boxes, square_boxes, tight_boxes
from helpers.zoomin_stages import GreyLevelStage, GroundTruthStage

H, W = 48, 64
CROP = 24


def _frame():
    """Random BGR and XYZ (valid depth everywhere) with two square objects (tight boxes
    17 x 17 and 11 x 11 as x_max - x_min), so the training square is the tight box."""
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (3, H, W), dtype=torch.uint8, generator=g)
    xyz = torch.rand(3, H, W, generator=g)
    xyz[2] += 0.5
    label = torch.zeros(H, W, dtype=torch.long)
    label[10:28, 20:38] = 1
    label[30:42, 2:14] = 2
    return {"image": image, "xyz": xyz, "label": label, "height": H, "width": W}


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_training_and_inference_crop_the_same_pixels(seed):
    frame = _frame()
    refiner = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=GreyLevelStage(), crop_size=CROP,
                            padding=0.25).eval()
    crops = refiner._make_crops(frame, GroundTruthStage()([frame])[0])

    image = frame["image"].permute(1, 2, 0).numpy()
    xyz = frame["xyz"].permute(1, 2, 0).numpy()
    label = frame["label"].numpy().astype(np.int32)
    img, xz, lab, box = zoom_in_crop(image, xyz, label, np.random.default_rng(seed), crop_size=CROP,
                                     pad_range=(0.25, 0.25))
    k = crops["boxes"].tolist().index(list(box))  # the object the training crop picked
    assert img.dtype == np.uint8 and xz.dtype == np.float32 and lab.dtype == np.int32
    assert np.array_equal(img, crops["rgb"][k].permute(1, 2, 0).numpy())
    assert np.array_equal(xz, crops["xyz"][k].permute(1, 2, 0).numpy())
    # the labels (targets) are resized "nearest_aligned", the first-stage mask at inference
    # the published "nearest": the two agree away from the object's edge
    mask = crops["masks"][k]
    inner = ~F.max_pool2d((~mask).float()[None], 3, stride=1, padding=1)[0].bool()
    outer = ~F.max_pool2d(mask.float()[None], 3, stride=1, padding=1)[0].bool()
    assert inner.any() and outer.any()
    assert np.all((lab == k + 1)[inner.numpy()]) and not np.any((lab == k + 1)[outer.numpy()])


def test_aligned_labels_take_the_pixel_nearest_to_the_bilinear_sample():
    # coordinates as values: the bilinear crop gives where it samples, the label crop which
    # pixel it reads; an upsampling box (12 px -> 30), where torch's "nearest" is up to half
    # a source pixel off
    cols = torch.arange(W)[None, None, :].expand(1, H, W)
    rows = torch.arange(H)[None, :, None].expand(1, H, W)
    coords = torch.cat([cols, rows])
    boxes = torch.tensor([[5, 7, 16, 18], [40, 0, 63, 9]])
    where = crop_and_resize(coords, boxes, size=30, mode="bilinear")
    aligned = crop_and_resize(coords, boxes, size=30, mode="nearest_aligned")
    assert aligned.dtype == coords.dtype
    assert (aligned - where).abs().max() <= 0.5
    floor = crop_and_resize(coords, boxes, size=30, mode="nearest")
    assert (floor - where).abs().max() > 0.5


def test_training_box_is_the_padded_square_around_the_object():
    mask = np.zeros((100, 100), bool)
    mask[40:50, 30:61] = True  # x 30..60, y 40..49: 30 wide, 9 high (as x_max - x_min)
    assert zoom_in_box(mask, 0.0) == (30, 30, 60, 60)  # grown 21 rows: 10 up, 11 down
    assert zoom_in_box(mask, 0.5) == (15, 15, 75, 75)  # pad 15 on each side
    assert zoom_in_box(mask, 0.25) == (22, 22, 68, 68)  # pad round(7.5) = 8 (half to even)
    assert zoom_in_box(mask, 0.05) == (28, 28, 62, 62)  # pad round(1.5) = 2
    x0, y0, x1, y1 = zoom_in_box(mask[:60, :70], 0.5)  # clipped to the image
    assert (x0, y0, x1, y1) == (15, 15, 69, 59)
    with pytest.raises(ValueError, match="empty"):
        zoom_in_box(np.zeros((5, 5), bool), 0.1)


def test_square_boxes_grow_the_short_side_about_the_centre():
    boxes = torch.tensor([[30, 40, 60, 49], [5, 5, 7, 12], [0, 0, 4, 4]])
    assert square_boxes(boxes).tolist() == [[30, 30, 60, 60], [3, 5, 10, 12], [0, 0, 4, 4]]
    # the training box is the inference box code on a square
    masks = torch.zeros(1, 20, 20, dtype=torch.bool)
    masks[0, 3:9, 4:15] = True
    expected = pad_boxes(square_boxes(tight_boxes(masks)), padding=0.3, height=20, width=20)
    assert list(zoom_in_box(masks[0].numpy(), 0.3)) == expected[0].tolist()


def test_no_object_leaves_the_sample_alone():
    image, xyz, label = np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8, 3), np.float32), np.zeros((6, 8), np.int32)
    img, xz, lab, box = zoom_in_crop(image, xyz, label, np.random.default_rng(0), crop_size=4)
    assert img is image and xz is xyz and lab is label and box == (0, 0, 7, 5)
