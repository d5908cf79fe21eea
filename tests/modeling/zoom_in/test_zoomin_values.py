"""What the zoom-in refiner crops: the second stage must see each object's box padded by
``padding`` of its size, read from an image whose pixels encode their own coordinates."""
import pytest
import torch
from torch import nn

from msm_plugin.modeling.zoom_in import ZoomInRefiner
from helpers.zoomin_stages import GroundTruthStage, contract_output
from helpers.tolerance import assert_close_scaled

H, W = 40, 48
CROP = 16
# object: rows 10..17, cols 12..21 (tight box x 12..21, y 10..17: width 9, height 7 as
# x_max - x_min, the published convention)
Y0, Y1, X0, X1 = 10, 17, 12, 21


class Recorder(nn.Module):
    """Second stage: records its inputs, finds nothing."""

    def __init__(self):
        super().__init__()
        self.inputs = []

    def forward(self, batched_inputs):
        self.inputs += batched_inputs
        return [contract_output(torch.zeros(x["image"].shape[-2:], dtype=torch.long)) for x in batched_inputs]


def _coordinate_frame():
    """Image channel 0 = 5 x column, channel 1 = 5 x row; xyz = (column, row, 1)."""
    rows = torch.arange(H, dtype=torch.float32)[:, None].expand(H, W)
    cols = torch.arange(W, dtype=torch.float32)[None, :].expand(H, W)
    image = torch.stack([5 * cols, 5 * rows, torch.zeros(H, W)]).to(torch.uint8)
    xyz = torch.stack([cols, rows, torch.ones(H, W)])
    label = torch.zeros(H, W, dtype=torch.long)
    label[Y0:Y1 + 1, X0:X1 + 1] = 1
    return {"image": image, "xyz": xyz, "label": label, "height": H, "width": W}


def _expected_ramp(start, stop):
    # align_corners=True bilinear of a linear ramp is the ramp at CROP evenly spaced points
    return start + torch.arange(CROP, dtype=torch.float64) * (stop - start) / (CROP - 1)


# padding -> the padded box (x0, y0, x1, y1), by hand: pad = round(padding * (x_max - x_min))
# in x and round(padding * (y_max - y_min)) in y, clipped to the image
CASES = {
    0.0: (12, 10, 21, 17),
    1 / 3: (12 - 3, 10 - 2, 21 + 3, 17 + 2),  # 9 / 3 = 3, 7 / 3 = 2.33 -> 2
    1.0: (12 - 9, 10 - 7, 21 + 9, 17 + 7),
    2.0: (0, 0, 39, 31),  # 12 - 18, 10 - 14 clipped to 0; 21 + 18 = 39; 17 + 14 = 31
}


@pytest.mark.parametrize("padding", sorted(CASES))
def test_second_stage_sees_the_padded_box(padding):
    x0, y0, x1, y1 = CASES[padding]
    second = Recorder()
    model = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=second, crop_size=CROP, padding=padding,
                          depth_filter_threshold=None).eval()
    model([_coordinate_frame()])
    (crop,) = second.inputs
    assert crop["image"].shape == (3, CROP, CROP) and crop["image"].dtype == torch.uint8
    cols, rows = _expected_ramp(x0, x1), _expected_ramp(y0, y1)
    # the uint8 crop is rounded; 5 x the ramps are integers or thirds, never near a .5 tie
    assert torch.equal(crop["image"][0], (5 * cols).round().to(torch.uint8)[None, :].expand(CROP, CROP))
    assert torch.equal(crop["image"][1], (5 * rows).round().to(torch.uint8)[:, None].expand(CROP, CROP))
    assert_close_scaled(crop["xyz"][0], cols[None, :].expand(CROP, CROP), 1e-5, msg="xyz x")
    assert_close_scaled(crop["xyz"][1], rows[:, None].expand(CROP, CROP), 1e-5, msg="xyz y")


def test_padding_changes_what_is_pasted_back():
    # a second stage that labels the whole crop: the result covers the padded box, which
    # the overlap filter keeps only while the object fills >= half of it
    class WholeCrop(nn.Module):
        def forward(self, batched_inputs):
            return [contract_output(torch.ones(x["image"].shape[-2:], dtype=torch.long)) for x in batched_inputs]

    refined = {}
    for padding in (0.0, 0.1):
        model = ZoomInRefiner(first_stage=GroundTruthStage(), second_stage=WholeCrop(), crop_size=CROP, padding=padding,
                              depth_filter_threshold=None).eval()
        (out,) = model([_coordinate_frame()])
        refined[padding] = out["refined_label_map"]
    frame = _coordinate_frame()
    assert torch.equal(refined[0.0], frame["label"])
    # padding 0.1: pad round(0.9) = 1 in x and round(0.7) = 1 in y; 80 / 120 pixels inside the mask
    expected = torch.zeros(H, W, dtype=torch.long)
    expected[Y0 - 1:Y1 + 2, X0 - 1:X1 + 2] = 1
    assert torch.equal(refined[0.1], expected)
