"""msm_plugin.structures: the input batch (checks, XYZ cleaning, normalisation, padding) and
the label-map operations, and the models and the mapper that go through them."""
import numpy as np
import pytest
import torch

from msm_plugin.data import RGBDDatasetMapper
from msm_plugin.data.pcd import write_pcd
from msm_plugin.modeling.ucn import UCN
from msm_plugin.structures import (
    batch_inputs,
    check_inputs,
    clean_xyz,
    contiguous_labels,
    label_map_to_masks,
    masks_to_label_map,
    pad_to,
    padded_size,
    renumber_labels,
)

MEAN = torch.tensor([100.0, 110.0, 120.0]).view(3, 1, 1)
STD = torch.tensor([2.0, 4.0, 8.0]).view(3, 1, 1)


def _input(h, w, seed=0, xyz=True):
    g = torch.Generator().manual_seed(seed)
    d = {"image": torch.randint(0, 256, (3, h, w), dtype=torch.uint8, generator=g)}
    if xyz:
        d["xyz"] = torch.rand(3, h, w, generator=g) + 0.5
    return d


def test_clean_xyz_zeroes_a_point_with_any_non_finite_coordinate():
    xyz = torch.rand(3, 4, 5) + 0.1
    xyz[0, 1, 1] = float("nan")  # one coordinate: the whole point is missing depth
    xyz[2, 2, 3] = float("inf")
    xyz[:, 3, 0] = float("-inf")
    out = clean_xyz(xyz)
    missing = torch.zeros(4, 5, dtype=torch.bool)
    missing[1, 1] = missing[2, 3] = missing[3, 0] = True
    assert out.dtype == xyz.dtype and out.shape == xyz.shape
    assert (out[:, missing] == 0).all()
    assert torch.equal(out[:, ~missing], xyz[:, ~missing])  # finite points are untouched
    # the same rule on an (H, W, 3) array, channel last (the data side)
    arr = xyz.permute(1, 2, 0).numpy().astype(np.float32)
    cleaned = clean_xyz(arr, channel_dim=-1)
    assert cleaned.dtype == np.float32
    np.testing.assert_array_equal(cleaned, out.permute(1, 2, 0).numpy())
    with pytest.raises(ValueError, match="3 coordinates"):
        clean_xyz(torch.zeros(4, 2, 2))


def test_batch_inputs_normalises_cleans_and_pads():
    a, b = _input(5, 7, seed=1), _input(6, 3, seed=2)
    b["xyz"][1, 0, 0] = float("nan")
    batch = batch_inputs([a, b], pixel_mean=MEAN, pixel_std=STD, size_divisibility=4)
    assert batch.image_sizes == [(5, 7), (6, 3)]
    assert batch.images.shape == (2, 3, 8, 8) and batch.xyz.shape == (2, 3, 8, 8)
    assert batch.images.dtype == torch.float32
    assert torch.equal(batch.images[0, :, :5, :7], (a["image"].float() - MEAN) / STD)
    assert torch.equal(batch.images[1, :, :6, :3], (b["image"].float() - MEAN) / STD)
    assert (batch.images[0, :, 5:] == 0).all() and (batch.images[1, :, :, 3:] == 0).all()
    assert torch.equal(batch.xyz[1, :, :6, :3], clean_xyz(b["xyz"]))
    assert (batch.xyz[1, :, 0, 0] == 0).all() and (batch.xyz[0, :, :, 7:] == 0).all()
    images, xyz, sizes = batch  # unpacks as a tuple
    assert xyz is batch.xyz
    # without XYZ, or with use_xyz=False, there is none
    assert batch_inputs([_input(4, 4, xyz=False)], pixel_mean=MEAN, pixel_std=STD, use_xyz=None).xyz is None
    assert batch_inputs([a], pixel_mean=MEAN, pixel_std=STD, use_xyz=False).xyz is None


@pytest.mark.parametrize(
    "inputs,use_xyz,error,match",
    [
        ([], True, ValueError, "non-empty list"),
        ([{"xyz": torch.zeros(3, 2, 2)}], True, ValueError, "input 0 has no 'image'"),
        ([dict(_input(4, 4), image=torch.zeros(3, 4, 4))], True, TypeError, "uint8"),
        ([_input(4, 4), _input(4, 4, xyz=False)], True, ValueError, "input 1 has no 'xyz'"),
        ([_input(4, 4), _input(4, 4, xyz=False)], None, ValueError, r"inputs \[1\] have no 'xyz'"),
        ([dict(_input(4, 4), xyz=torch.zeros(3, 4, 5))], None, ValueError, "differ in size"),
        ([dict(_input(4, 4), xyz=np.zeros((3, 4, 4)))], True, TypeError, "float tensor"),
    ],
)
def test_check_inputs_names_the_input_and_field(inputs, use_xyz, error, match):
    with pytest.raises(error, match=match):
        check_inputs(inputs, use_xyz=use_xyz, where="Model")
    with pytest.raises(error, match="^Model: "):
        check_inputs(inputs, use_xyz=use_xyz, where="Model")


def test_pad_to_and_padded_size():
    assert padded_size([(5, 7), (6, 3)]) == (6, 7)
    assert padded_size([(5, 7), (6, 3)], 32) == (32, 32)
    x = torch.arange(6).view(1, 2, 3)
    out = pad_to(x, (3, 4), value=-1)
    assert out.tolist() == [[[0, 1, 2, -1], [3, 4, 5, -1], [-1, -1, -1, -1]]]
    assert pad_to(x, (2, 3)) is x
    with pytest.raises(ValueError, match="smaller"):
        pad_to(x, (1, 3))


def test_masks_to_label_map_overlap_rules_and_round_trip():
    masks = torch.zeros(3, 4, 4, dtype=torch.bool)
    masks[0, :2, :2] = True
    masks[1, 1:3, 1:3] = True  # overlaps mask 0 at (1, 1)
    masks[2, 3, 3] = True
    later = masks_to_label_map(masks)
    first = masks_to_label_map(masks, first_wins=True)
    assert later[1, 1] == 2 and first[1, 1] == 1
    assert later.dtype == torch.int64 and later[0, 0] == 1 and later[3, 3] == 3 and later[3, 0] == 0
    assert torch.equal(first[later != first], torch.tensor([1]))
    # disjoint masks survive label map -> masks -> label map exactly
    label = torch.tensor([[0, 1, 1], [2, 0, 3]])
    assert torch.equal(masks_to_label_map(label_map_to_masks(label)), label)
    assert masks_to_label_map(torch.zeros(0, 2, 3, dtype=torch.bool)).tolist() == [[0, 0, 0], [0, 0, 0]]


def test_renumber_with_background_labels_and_its_numpy_form():
    label = torch.tensor([[0, 1, 2], [5, 9, 2]])
    assert renumber_labels(label, background_labels=[1, 2]).tolist() == [[0, 0, 0], [1, 2, 0]]
    assert renumber_labels(label).tolist() == [[0, 1, 2], [3, 4, 2]]
    lab = label.numpy().astype(np.uint16)  # label PNGs are unsigned
    out = contiguous_labels(lab, [1, 2])
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, [[0, 0, 0], [1, 2, 0]])


def test_mapper_reads_a_pcd_with_missing_points_as_zero(tmp_path):
    h, w = 6, 8
    xyz = np.random.default_rng(0).uniform(0.5, 1.0, size=(h, w, 3)).astype(np.float32)
    xyz[1, 2] = np.nan
    xyz[4, 5, 0] = np.inf  # one bad coordinate: the point is missing
    rgb = np.full((h, w, 3), 90, np.uint8)
    write_pcd(str(tmp_path / "a.pcd"), xyz, rgb, data="binary")
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), rgb)
    label = np.zeros((h, w), np.uint8)
    label[2:5, 2:6] = 7
    label[0, :] = 1  # a table id, mapped to background
    cv2.imwrite(str(tmp_path / "l.png"), label)
    d = {"file_name": str(tmp_path / "a.png"), "pcd_file_name": str(tmp_path / "a.pcd"),
         "label_file_name": str(tmp_path / "l.png"), "background_labels": [1], "image_id": 0}
    out = RGBDDatasetMapper(is_train=False)(d)
    got = out["xyz"].numpy()
    assert (got[:, 1, 2] == 0).all() and (got[:, 4, 5] == 0).all()
    ok = np.ones((h, w), bool)
    ok[1, 2] = ok[4, 5] = False
    np.testing.assert_array_equal(got.transpose(1, 2, 0)[ok], xyz[ok])
    assert out["label"].unique().tolist() == [0, 1]
    assert out["instances"]["masks"].shape == (1, h, w) and out["instances"]["classes"].tolist() == [1]


class _Embed(torch.nn.Module):
    """A tiny embedding net: unit vectors from a 1x1 conv of RGB + XYZ."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(6, 4, 1)

    def forward(self, image, xyz=None):
        return {"emb": torch.nn.functional.normalize(self.conv(torch.cat([image, xyz], 1)), dim=1)}


def test_ucn_treats_non_finite_xyz_as_missing_depth():
    torch.manual_seed(0)
    model = UCN(backbone=_Embed(), max_pixels_per_cluster=None).train()
    a = _input(8, 10, seed=3)
    masks = torch.zeros(1, 8, 10, dtype=torch.bool)
    masks[0, 2:6, 3:8] = True
    a["instances"] = {"masks": masks}
    bad = dict(a, xyz=a["xyz"].clone())
    bad["xyz"][2, :2, :2] = float("nan")
    zero = dict(a, xyz=a["xyz"].clone())
    zero["xyz"][:, :2, :2] = 0
    lb, lz = model([bad]), model([zero])
    assert all(torch.isfinite(v) for v in lb.values())
    assert all(torch.equal(lb[k], lz[k]) for k in lb)
