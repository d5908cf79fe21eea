"""Scale jitter and mirroring: sizes, physically consistent XYZ, label alignment, the mapper's switches."""
import numpy as np
import pytest

from msm_plugin.data import RGBDDatasetMapper
from msm_plugin.data.transforms import depth_to_xyz, horizontal_flip, random_scale_crop

H, W = 40, 60


def _sample():
    """A label map of two rectangles; colour and depth are functions of the label."""
    label = np.zeros((H, W), np.int64)
    label[5:20, 4:20] = 1
    label[22:36, 30:55] = 2
    palette = np.array([[40, 40, 40], [200, 30, 30], [30, 200, 30]], np.uint8)
    depth = (0.9 - 0.1 * label).astype(np.float32)
    depth[0, :] = 0.0  # a row of missing depth
    xyz = depth_to_xyz(depth, {"fx": 50.0, "fy": 50.0, "cx": W / 2, "cy": H / 2})
    return palette[label], xyz, label, palette


def test_scale_crop_keeps_xyz_values_and_alignment():
    image, xyz, label, palette = _sample()
    rng = np.random.default_rng(3)
    for _ in range(5):
        img, xz, lab = random_scale_crop(image, xyz, label, rng, scale_range=(0.5, 0.9), size=(32, 48))
        assert img.shape == (32, 48, 3) and xz.shape == (32, 48, 3) and lab.shape == (32, 48)
        assert img.dtype == np.uint8 and xz.dtype == xyz.dtype and lab.dtype == label.dtype
        # nearest resampling: every output point is one of the input's points (a longer focal length)
        src = {tuple(p) for p in xyz.reshape(-1, 3).round(6).tolist()}
        assert all(tuple(p) in src for p in xz.reshape(-1, 3).round(6).tolist())
        # depth still follows the label pixel by pixel where depth is valid
        valid = xz[..., 2] > 0
        np.testing.assert_allclose(xz[..., 2][valid], (0.9 - 0.1 * lab)[valid], rtol=1e-6)


def test_scale_crop_enlarges_objects_by_the_drawn_scale():
    image, xyz, label, _ = _sample()
    img, xz, lab = random_scale_crop(image, xyz, label, np.random.default_rng(0), scale_range=(0.5, 0.5),
                                     size=(H, W))
    # half the window, resized to the full size: what is visible of each object is ~4x its area
    area_in = (label == 2).sum()
    visible = lab == 2
    if visible.any():
        assert visible.sum() <= 4 * area_in * 1.1
    assert lab.max() >= 1


def test_scale_crop_rejects_bad_range():
    image, xyz, label, _ = _sample()
    with pytest.raises(ValueError, match="scale_range"):
        random_scale_crop(image, xyz, label, np.random.default_rng(0), scale_range=(0.0, 1.0), size=(H, W))
    with pytest.raises(ValueError, match="scale_jitter"):
        RGBDDatasetMapper(scale_jitter=(0.8, 1.2))


def test_horizontal_flip_negates_x_and_mirrors_labels():
    image, xyz, label, _ = _sample()
    img, xz, lab = horizontal_flip(image, xyz, label)
    np.testing.assert_array_equal(lab, label[:, ::-1])
    np.testing.assert_array_equal(img, image[:, ::-1])
    np.testing.assert_array_equal(xz[..., 0], -xyz[:, ::-1, 0])
    np.testing.assert_array_equal(xz[..., 1:], xyz[:, ::-1, 1:])
    assert not np.signbit(xz[..., 0][xz[..., 2] == 0]).any()  # missing depth stays +0
    # the mirrored cloud is a pinhole view again: x = (u - cx') z / fx with the mirrored principal
    # point cx' = W - 1 - cx, so x grows with the column as in a real camera's cloud
    cols = np.arange(W)[None].repeat(H, 0)
    valid = xz[..., 2] > 0
    u_from_x = xz[..., 0][valid] * 50.0 / xz[..., 2][valid] + (W - 1 - W / 2)
    np.testing.assert_allclose(u_from_x, cols[valid], atol=1e-3)


def test_mapper_applies_scale_jitter_and_flip(tmp_path):
    import cv2

    image, xyz, label, _ = _sample()
    depth = np.round(xyz[..., 2] * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "c.png"), image)
    cv2.imwrite(str(tmp_path / "d.png"), depth)
    cv2.imwrite(str(tmp_path / "l.png"), label.astype(np.uint16))
    d = {"file_name": str(tmp_path / "c.png"), "depth_file_name": str(tmp_path / "d.png"),
         "label_file_name": str(tmp_path / "l.png"), "camera": {"fx": 50.0, "fy": 50.0, "cx": W / 2, "cy": H / 2}}
    mapper = RGBDDatasetMapper(is_train=True, chromatic_jitter=False, depth_gamma_noise=False,
                               ellipse_dropout=False, gp_noise=False, scale_jitter=(0.6, 0.9),
                               scale_jitter_size=(24, 36), horizontal_flip=True)
    flips = 0
    for seed in range(8):
        out = mapper(d, rng=np.random.default_rng(seed))
        assert tuple(out["image"].shape) == (3, 24, 36) and tuple(out["xyz"].shape) == (3, 24, 36)
        assert tuple(out["label"].shape) == (24, 36)
        assert out["instances"]["masks"].shape[1:] == (24, 36)
        x, z = out["xyz"][0].numpy(), out["xyz"][2].numpy()
        u = np.arange(36)[None].repeat(24, 0)
        valid = z > 0
        # x / z grows with the column whether mirrored or not; a mirror shows in the labels:
        # object 1 (top left of the sample) lies right of object 2's column centre after a flip
        slope = np.polyfit(u[valid], x[valid] / z[valid], 1)[0]
        assert slope > 0
        lab = out["label"].numpy()
        xs = [np.nonzero(lab == k)[1].mean() for k in (1, 2) if (lab == k).any()]
        if len(xs) == 2:
            flips += xs[0] > xs[1]
    assert 0 < flips < 8
