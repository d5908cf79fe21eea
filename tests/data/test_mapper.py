"""Augmentations (pure functions) and the RGBDDatasetMapper's output contract."""
import cv2
import numpy as np
import pytest
import torch

from msm_plugin import build_dataset_mapper
from msm_plugin.data import DataFileError, RGBDDatasetMapper, contiguous_labels
from msm_plugin.data.datasets import load_tabletop
from msm_plugin.data.transforms import (chromatic_jitter, depth_to_xyz, ellipse_dropout,
                                        gamma_depth_noise, gaussian_process_noise, zoom_in_crop)
from msm_plugin.scenegen import generate_dataset
from msm_plugin.structures import CameraError
from helpers.tolerance import assert_close_scaled

H, W = 48, 64


def _sample(seed=0):
    """A label map of rectangles, an image whose colour is a function of the label, XYZ likewise."""
    rng = np.random.default_rng(seed)
    label = np.zeros((H, W), np.int64)
    for k in range(1, 5):
        y, x = rng.integers(0, H - 12), rng.integers(0, W - 12)
        label[y:y + 12, x:x + 14] = k
    palette = np.array([[40, 40, 40], [200, 30, 30], [30, 200, 30], [30, 30, 200], [200, 200, 30]], np.uint8)
    image = palette[label]
    depth = (0.8 - 0.05 * label).astype(np.float32)
    xyz = depth_to_xyz(depth, {"fx": 60.0, "fy": 60.0, "cx": W / 2, "cy": H / 2})
    return image, xyz, label, palette


def _interior(label):
    """Pixels whose 3 x 3 neighbourhood has one label (immune to interpolation at borders)."""
    lab = label.astype(np.float32)
    return (cv2.dilate(lab, np.ones((3, 3))) == lab) & (cv2.erode(lab, np.ones((3, 3))) == lab)


def test_contiguous_labels():
    lab = np.array([[0, 1, 2], [5, 9, 2]])
    np.testing.assert_array_equal(contiguous_labels(lab, [1, 2]), [[0, 0, 0], [1, 2, 0]])
    np.testing.assert_array_equal(contiguous_labels(lab), [[0, 1, 2], [3, 4, 2]])


def test_chromatic_jitter_is_photometric_only():
    image, _, label, _ = _sample()
    out = chromatic_jitter(image, np.random.default_rng(1), prob=1.0, hue_delta=20)
    assert out.shape == image.shape and out.dtype == np.uint8 and not np.array_equal(out, image)
    for k in np.unique(label):  # one colour per region before, still one per region after
        assert len(np.unique(out[label == k], axis=0)) == 1
    np.testing.assert_array_equal(chromatic_jitter(image, np.random.default_rng(1), prob=0.0), image)


def test_depth_augmentations_keep_geometry():
    _, xyz, label, _ = _sample()
    rng = np.random.default_rng(0)
    g = gamma_depth_noise(xyz, rng)
    ratio = g[..., 2] / xyz[..., 2]
    assert_close_scaled(ratio, np.full_like(ratio, ratio.flat[0]), 1e-5)
    assert abs(ratio.flat[0] - 1) < 0.2
    assert_close_scaled(g[..., :2], xyz[..., :2] * ratio[..., None], 1e-5)
    d = ellipse_dropout(xyz, rng, mean_ellipses=5)
    kept = d[..., 2] > 0
    np.testing.assert_array_equal(d[kept], xyz[kept])  # only zeroed, never moved
    assert (~kept).any()
    holes = xyz.copy()
    holes[:5] = 0
    n = gaussian_process_noise(holes, rng)
    assert (n[:5] == 0).all() and 0 < np.abs(n[5:] - holes[5:]).mean() < 0.02


def test_zoom_in_crop_keeps_masks_aligned():
    image, xyz, label, palette = _sample(3)
    img, xz, lab, box = zoom_in_crop(image, xyz, label, np.random.default_rng(0), crop_size=40)
    assert img.shape == (40, 40, 3) and xz.shape == (40, 40, 3) and lab.shape == (40, 40)
    inside = _interior(lab)
    assert inside.sum() > 100
    assert_close_scaled(img[inside], palette[lab[inside]], 1 / 255, floor=255)  # one grey level (uint8 rounding)
    assert_close_scaled(xz[inside][:, 2], 0.8 - 0.05 * lab[inside], 1e-5)


@pytest.fixture(scope="module")
def tod_dicts(tmp_path_factory):
    root = tmp_path_factory.mktemp("tod")
    generate_dataset(str(root), fmt="tod", num_scenes=1, seed=4, height=H, width=W)
    return load_tabletop(str(root))


def test_mapper_output_contract(tod_dicts):
    m = build_dataset_mapper("RGBDDatasetMapper", is_train=True)
    out = m(tod_dicts[0], rng=np.random.default_rng(0))
    assert set(out) == {"image", "xyz", "instances", "label", "height", "width", "file_name", "image_id"}
    assert out["image"].dtype == torch.uint8 and out["image"].shape == (3, H, W)
    assert out["xyz"].dtype == torch.float32 and out["xyz"].shape == (3, H, W)
    masks, label = out["instances"]["masks"], out["label"]
    assert masks.dtype == torch.bool and label.dtype == torch.int64
    assert out["instances"]["classes"].dtype == torch.long
    n = masks.shape[0]
    assert n == int(label.max()) and torch.equal(masks, label[None] == torch.arange(1, n + 1)[:, None, None])
    assert (out["height"], out["width"]) == (H, W)


@pytest.mark.parametrize("flag", ["chromatic_jitter", "depth_gamma_noise", "ellipse_dropout", "gp_noise"])
def test_each_augmentation_switch(tod_dicts, flag):
    flags = dict(chromatic_jitter=False, depth_gamma_noise=False, ellipse_dropout=False, gp_noise=False)
    plain = RGBDDatasetMapper(is_train=True, **flags)(tod_dicts[0], rng=np.random.default_rng(0))
    flags[flag] = True
    aug = RGBDDatasetMapper(is_train=True, **flags)
    outs = [aug(tod_dicts[0], rng=np.random.default_rng(s)) for s in range(4)]
    key = "image" if flag == "chromatic_jitter" else "xyz"
    assert any(not torch.equal(o[key], plain[key]) for o in outs)
    for o in outs:  # augmentation never moves labels
        assert torch.equal(o["label"], plain["label"])
        assert torch.equal(o["instances"]["masks"], plain["instances"]["masks"])


def test_eval_mapper_is_plain_and_deterministic(tod_dicts):
    m = RGBDDatasetMapper(is_train=False)
    a, b = m(tod_dicts[1]), m(tod_dicts[1])
    assert torch.equal(a["xyz"], b["xyz"]) and torch.equal(a["image"], b["image"])
    img = cv2.imread(tod_dicts[1]["file_name"])
    np.testing.assert_array_equal(a["image"].numpy().transpose(1, 2, 0), img)


def test_mapper_zoom_in_and_resize(tod_dicts):
    m = RGBDDatasetMapper(is_train=True, zoom_in=True, crop_size=32)
    out = m(tod_dicts[0], rng=np.random.default_rng(2))
    assert out["image"].shape == (3, 32, 32) and out["label"].shape == (32, 32)
    assert out["instances"]["masks"].shape[0] >= 1
    r = RGBDDatasetMapper(is_train=False, image_size=(24, 32))(tod_dicts[0])
    assert r["image"].shape == (3, 24, 32) and r["instances"]["masks"].shape[1:] == (24, 32)


def test_label_noise_fails_fast_naming_the_file(tod_dicts, tmp_path):
    """A label map of noise (one id per pixel group) would cost one pass per id; the mapper
    refuses it before any per-id work, naming the file and the config key."""
    noise = (np.arange(H * W).reshape(H, W) % 300 + 2).astype(np.uint16)  # 300 ids (+ the table, id 1)
    path = tmp_path / "noise.png"
    cv2.imwrite(str(path), noise)
    d = {**tod_dicts[0], "label_file_name": str(path)}
    with pytest.raises(DataFileError, match=r"noise.png.*300 object ids.*max_instances=255.*mapper.max_instances"):
        RGBDDatasetMapper(is_train=False)(d)
    with pytest.raises(DataFileError, match="max_instances=100"):
        build_dataset_mapper("RGBDDatasetMapper", is_train=False, max_instances=100)(d)
    out = RGBDDatasetMapper(is_train=False, max_instances=0)(d)  # 0: no limit
    assert out["instances"]["masks"].shape[0] == 300
    ok = RGBDDatasetMapper(is_train=False, max_instances=300)(d)  # the table (id 1) is background, not counted
    assert ok["instances"]["masks"].shape[0] == 300


def test_mapper_checks_the_dataset_camera(tod_dicts):
    with pytest.raises(CameraError, match=r"depth_00002.png.*camera fx = 0"):
        RGBDDatasetMapper(is_train=False)({**tod_dicts[0], "camera": {**tod_dicts[0]["camera"], "fx": 0}})
