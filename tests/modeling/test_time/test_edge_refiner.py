"""EdgeRefiner: a blocky (upsampled-looking) outline snaps to the frame's colour and depth edges;
TestTimeWrapper runs it on a model's label map (before the table refiner) and on the final one."""
import numpy as np
import pytest
import torch
from torch import nn

from msm_plugin.modeling import test_time
from msm_plugin.modeling.test_time import EdgeRefiner
from msm_plugin.structures import model_input

H, W = 64, 80
TOP, BOTTOM, LEFT, RIGHT = 13, 45, 19, 53  # the square, off the coarse grid of the blocky mask


def _refiner(**kw):
    return EdgeRefiner(**{"band": 4, "radius": 10, "step": 2, **kw})


def _frame(seed=0):
    """A grey table at 0.9 m with a red square object standing 5 cm in front of it, a little
    noise on both; returns bgr (H, W, 3) uint8, xyz (H, W, 3) float32, truth (H, W) int64."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((H, W), np.int64)
    truth[TOP:BOTTOM, LEFT:RIGHT] = 1
    bgr = np.where(truth[..., None] == 1, [40, 40, 200], [120, 120, 120]).astype(np.float64)
    bgr = np.clip(bgr + rng.normal(0, 3, bgr.shape), 0, 255).astype(np.uint8)
    z = np.where(truth == 1, 0.85, 0.9) + rng.normal(0, 0.001, truth.shape)
    v, u = np.mgrid[0:H, 0:W]
    xyz = np.stack([(u - W / 2) * z / 100, (v - H / 2) * z / 100, z], -1).astype(np.float32)
    return bgr, xyz, truth


def _blocky(truth, cell=4):
    """The truth sampled at the centres of a grid ``cell`` times coarser and upsampled back by
    repetition."""
    coarse = truth[cell // 2::cell, cell // 2::cell]
    return np.repeat(np.repeat(coarse, cell, 0), cell, 1).astype(np.int64)


def _errors(label, truth):
    return int((label != truth).sum())


def test_a_blocky_square_snaps_to_the_colour_and_depth_edge():
    bgr, xyz, truth = _frame()
    blocky = _blocky(truth)
    assert _errors(blocky, truth) > 50
    out = _refiner()(blocky, bgr, xyz)
    assert _errors(out, truth) <= 2


@pytest.mark.parametrize("width", [4, 5, 8, 12, 16, 24, 32])
def test_a_thin_bar_snaps_within_a_pixel_per_row(width):
    """A bar narrower than twice the band keeps its medial core as anchors (down to the pixel
    beside its outline: a 4-pixel bar's inner two), so it snaps to its edges, not away."""
    rng = np.random.default_rng(width)
    truth = np.zeros((H, W), np.int64)
    truth[TOP:BOTTOM, 27:27 + width] = 1
    bgr = np.where(truth[..., None] == 1, [40, 40, 200], [120, 120, 120]).astype(np.float64)
    bgr = np.clip(bgr + rng.normal(0, 3, bgr.shape), 0, 255).astype(np.uint8)
    z = np.where(truth == 1, 0.85, 0.9) + rng.normal(0, 0.001, truth.shape)
    v, u = np.mgrid[0:H, 0:W]
    xyz = np.stack([(u - W / 2) * z / 100, (v - H / 2) * z / 100, z], -1).astype(np.float32)
    blocky = _blocky(truth)
    assert (blocky == 1).any() and _errors(blocky, truth) > 0
    assert _errors(_refiner()(blocky, bgr, xyz), truth) <= BOTTOM - TOP  # at most one pixel per row


@pytest.mark.parametrize("shift", [(0, 5), (0, -5), (5, 0), (-5, 0)])
def test_a_mask_five_pixels_off_snaps_back_under_the_defaults(shift):
    """EdgeRefiner() as the shipped config runs it (band 8, anchors up to 20 pixels away, votes
    weighted by distance at sigma_px 6) on a 96 x 128 crop of a 640 x 480-like camera (600 px
    focal length), a greyish-blue box 5 cm in front of a grey table: a mask shifted by 5 pixels
    comes back onto the box. For the pixels to flip, the right label's nearest anchors lie 9-13
    pixels away, the wrong one's 4-8: a distance weight much steeper than exp(-d^2 / 2 sigma_px^2)
    (d^2 / sigma_px, say) leaves over a hundred of them wrong."""
    rng = np.random.default_rng(1)
    truth = np.zeros((96, 128), np.int64)
    truth[28:68, 40:88] = 1
    bgr = np.where(truth[..., None] == 1, [100, 100, 150], [120, 120, 120]).astype(np.float64)
    bgr = np.clip(bgr + rng.normal(0, 3, bgr.shape), 0, 255).astype(np.uint8)
    z = np.where(truth == 1, 0.85, 0.9) + rng.normal(0, 0.001, truth.shape)
    v, u = np.mgrid[0:96, 0:128]
    xyz = np.stack([(u - 64) * z / 600, (v - 48) * z / 600, z], -1).astype(np.float32)
    shifted = np.roll(truth, shift, axis=(0, 1))
    assert _errors(shifted, truth) >= 400
    assert _errors(EdgeRefiner()(shifted, bgr, xyz), truth) <= 4


def test_an_object_whose_core_has_no_depth_is_not_made_worse():
    """A black or shiny object: depth on its rim only. Its core's anchors vote by colour alone
    (the 3-D term needs depth at both pixels; a missing point is no point at the origin), so its
    outline still snaps."""
    bgr, xyz, truth = _frame()
    core = np.zeros_like(truth, dtype=bool)
    core[TOP + 4:BOTTOM - 4, LEFT + 4:RIGHT - 4] = True
    xyz[core] = 0.0
    blocky = _blocky(truth)
    assert _errors(blocky, truth) > 50
    assert _errors(_refiner()(blocky, bgr, xyz), truth) <= 2


@pytest.mark.parametrize("depth", ["none", "all missing", "half missing"])
def test_colour_alone_snaps_where_depth_is_missing(depth):
    bgr, xyz, truth = _frame()
    if depth == "none":
        xyz = None
    elif depth == "all missing":
        xyz = np.zeros_like(xyz)
    else:
        xyz[:, : W // 2] = 0.0
    out = _refiner()(_blocky(truth), bgr, xyz)
    assert _errors(out, truth) <= 2
    if depth == "all missing":  # without depth anywhere the 3-D term drops out: colour only
        np.testing.assert_array_equal(out, _refiner()(_blocky(truth), bgr, None))


def test_only_the_band_around_a_boundary_changes():
    bgr, xyz, truth = _frame()
    blocky = _blocky(truth)
    bgr[2:8, 2:12] = (40, 40, 200)  # an object-coloured patch on the table, far from any outline
    out = _refiner()(blocky, bgr, xyz)
    assert (out[2:8, 2:12] == 0).all()
    # pixels farther than the band from the blocky outline keep their label
    from scipy import ndimage
    edge = blocky != ndimage.grey_erosion(blocky, size=3)
    edge |= blocky != ndimage.grey_dilation(blocky, size=3)
    far = ndimage.distance_transform_edt(~edge) > 4 + 1
    np.testing.assert_array_equal(out[far], blocky[far])


def test_two_instances_share_an_edge():
    bgr, xyz, truth = _frame()
    truth[truth == 1] = np.where(np.arange(W) >= 36, 2, 1)[None].repeat(H, 0)[truth == 1]
    bgr[truth == 2] = (200, 60, 40)  # instance 2: blue, and farther back than instance 1
    xyz[truth == 2] *= 0.87 / 0.85
    out = _refiner()(_blocky(truth), bgr, xyz)
    assert _errors(out, truth) <= 4


@pytest.mark.parametrize("dtype", [np.int32, np.int64, np.uint16, np.uint8])
def test_shape_dtype_and_ids_are_kept(dtype):
    bgr, xyz, truth = _frame()
    blocky = (_blocky(truth) * 7).astype(dtype)  # an id that is not 1
    out = _refiner()(blocky, bgr, xyz)
    assert out.shape == blocky.shape and out.dtype == blocky.dtype
    assert set(np.unique(out)) <= set(np.unique(blocky))
    assert blocky.max() == 7  # the input is not changed in place
    flat = np.zeros((H, W), dtype)
    np.testing.assert_array_equal(_refiner()(flat, bgr, xyz), flat)


@pytest.mark.parametrize("kw, match", [
    (dict(band=0), "band"), (dict(band=2.5), "band"), (dict(step=0), "step"),
    (dict(band=6, radius=6), "radius"), (dict(sigma_px=0.0), "sigma_px"),
    (dict(sigma_colour=-1.0), "sigma_colour"), (dict(sigma_xyz=float("nan")), "sigma_xyz"),
])
def test_bad_settings_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        _refiner(**kw)


def test_bad_arrays_raise():
    bgr, xyz, truth = _frame()
    r = _refiner()
    with pytest.raises(ValueError, match="label_map"):
        r(truth.astype(np.float32), bgr, xyz)
    with pytest.raises(ValueError, match="negative"):
        r(truth - 1, bgr, xyz)
    with pytest.raises(ValueError, match="bgr"):
        r(truth, bgr[:-1], xyz)
    with pytest.raises(ValueError, match="bgr"):
        r(truth, bgr.astype(np.float32), xyz)
    with pytest.raises(ValueError, match="xyz"):
        r(truth, bgr, xyz[:, :-1])


class _Blocky(nn.Module):
    """A stand-in segmenter: the same label map for every input, with one score per id."""

    def __init__(self, label):
        super().__init__()
        self.label = torch.from_numpy(label)

    def forward(self, batched_inputs):
        n = int(self.label.max())
        masks = self.label[None] == torch.arange(1, n + 1).view(-1, 1, 1)
        return [{"label_map": self.label.clone(), "instances": {"masks": masks, "scores": torch.full((n,), 0.9)}}
                for _ in batched_inputs]


@pytest.mark.parametrize("where", [("edge_refiner",), ("final_edge_refiner",), ("edge_refiner", "final_edge_refiner")])
def test_the_wrapper_sharpens_the_model_label_map(where):
    bgr, xyz, truth = _frame()
    blocky = _blocky(truth)
    wrapper = test_time.TestTimeWrapper(model=_Blocky(blocky), **{k: _refiner() for k in where}).eval()
    (out,) = wrapper([model_input(bgr, xyz)])
    torch.testing.assert_close(out["label_map"], torch.from_numpy(blocky))  # the model's own, as it was
    refined = out["refined_label_map"]
    assert refined.dtype == torch.int64 and tuple(refined.shape) == (H, W)
    assert _errors(refined.numpy(), truth) <= 2
    assert out["refined_instances"]["masks"].shape == (1, H, W)
    assert out["refined_instances"]["scores"].tolist() == pytest.approx([0.9])
    assert out["table_plane"] is None


def test_the_wrapper_without_refiners_returns_the_model_outputs():
    bgr, xyz, truth = _frame()
    (out,) = test_time.TestTimeWrapper(model=_Blocky(_blocky(truth))).eval()([model_input(bgr, xyz)])
    assert "refined_label_map" not in out


def test_with_stages_keeps_the_model_and_the_other_stages():
    first, final, table = _refiner(), _refiner(), test_time.TableRefiner()
    model = _Blocky(_blocky(_frame()[2]))
    wrapper = test_time.TestTimeWrapper(model=model, input_size=(24, 32), table_refiner=table,
                                        edge_refiner=first, final_edge_refiner=final)
    other = wrapper.with_stages(table_refiner=None, input_size=None)
    assert other is not wrapper and other.model is model
    assert other.table_refiner is None and other.input_size is None
    assert other.edge_refiner is first and other.final_edge_refiner is final
    assert wrapper.table_refiner is table and wrapper.input_size == (24, 32)  # unchanged
    with pytest.raises(TypeError, match=r"unknown stage\(s\) \['zoom'\]"):
        wrapper.with_stages(zoom=None)
