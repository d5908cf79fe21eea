"""A user's frame that would be segmented silently wrong is refused, naming the file: focal
lengths that are not pixels, depth valid at a handful of pixels, a cloud that is a column of
points, two inputs that would write the same outputs."""
import shutil
import warnings

import cv2
import numpy as np
import pytest

from msm_plugin.data import DataFileError, read_rgbd_frame, write_pcd
from msm_plugin.data.frame import MIN_VALID_DEPTH_FRACTION, find_frames, frame_name
from msm_plugin.structures import Camera, CameraError
from msm_plugin.utils.errors import UserInputError

H, W = 48, 64
CAM = {"fx": 60.0, "fy": 60.0, "cx": W / 2, "cy": H / 2}


def _pair(folder, depth_mm, stem="f"):
    cv2.imwrite(str(folder / f"{stem}-color.png"), np.full((*depth_mm.shape, 3), 128, np.uint8))
    cv2.imwrite(str(folder / f"{stem}-depth.png"), depth_mm.astype(np.uint16))
    return str(folder / f"{stem}-color.png"), str(folder / f"{stem}-depth.png")


@pytest.mark.parametrize("fx,fy,cx,cy", [(1.93, 1.93, 320.0, 240.0),    # millimetres
                                          (0.905, 1.2, 0.5, 0.5),      # normalised by the image size
                                          (612.0, 1.93, 320.0, 240.0),  # one axis in millimetres
                                          (50000.0, 50000.0, 320.0, 240.0)])  # a 0.7 degree view
def test_focal_lengths_that_are_not_pixels_are_refused(fx, fy, cx, cy):
    cam = Camera(fx, fy, cx, cy)
    with pytest.raises(CameraError, match=r"cam.json: camera f[xy] = .* degree .* field of view for the 640x480 "
                                          r"frame, outside the plausible 1-150; f[xy] must be in pixels"):
        cam.check_image(480, 640, "cam.json")


def test_a_real_sensors_intrinsics_pass():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Camera(612.9, 613.2, 322.5, 248.2).check_image(480, 640, "cam.json")  # a RealSense D435 (69 x 43 degrees)
        Camera(86.0, 86.0, 320.0, 240.0).check_image(480, 640, "cam.json")  # 150 degrees wide
        Camera(60.0, 90.0, 7.5, 4.0).check_image(12, 16, "crop.png")  # a small crop: 15 x 8 degrees


def test_depth_valid_at_a_handful_of_pixels_is_refused_unless_allowed(tmp_path):
    depth = np.zeros((H, W), np.uint16)
    depth[10, 10] = 800  # 1 valid pixel of 3072
    color, dpath = _pair(tmp_path, depth)
    with pytest.raises(DataFileError, match=r"f-depth.png.*valid depth at only 1 of 3072 pixels \(0.033 %, under "
                                            r"1 %\).*--allow-missing-depth"):
        read_rgbd_frame(color=color, depth=dpath, camera=CAM)
    _, xyz = read_rgbd_frame(color=color, depth=dpath, camera=CAM, allow_missing_depth=True)
    assert (xyz[..., 2] > 0).sum() == 1
    depth.flat[: int(np.ceil(MIN_VALID_DEPTH_FRACTION * H * W))] = 800  # just enough
    color, dpath = _pair(tmp_path, depth)
    read_rgbd_frame(color=color, depth=dpath, camera=CAM)


def test_a_cloud_one_point_wide_is_not_an_organised_image(tmp_path):
    rng = np.random.default_rng(0)
    column = (rng.random((H * W, 1, 3)) + 0.5).astype(np.float32)  # WIDTH 1 x HEIGHT 3072
    write_pcd(str(tmp_path / "column.pcd"), column, np.zeros((H * W, 1, 3), np.uint8))
    with pytest.raises(DataFileError, match=r"column.pcd: not an organised point cloud of an image \(WIDTH 1 x "
                                            r"HEIGHT 3072\)"):
        read_rgbd_frame(pcd=str(tmp_path / "column.pcd"))


def test_two_inputs_with_one_output_name_are_refused_naming_both(tmp_path):
    for sub in ("rgb", "depth"):
        (tmp_path / sub).mkdir()
    color, depth = _pair(tmp_path, np.full((H, W), 800))
    for name in ("scene.png", "scene_rgb.png", "other.png"):
        shutil.copy(color, tmp_path / "rgb" / name)
        shutil.copy(depth, tmp_path / "depth" / name)
    for f in (color, depth):
        (tmp_path / f).unlink()
    assert frame_name(color=str(tmp_path / "rgb" / "scene_rgb.png")) == "scene"
    with pytest.raises(UserInputError, match=r"rgb/scene.png, rgb/scene_rgb.png would both be written as scene-\*: "
                                             r"rename one of them"):
        find_frames(str(tmp_path))
    (tmp_path / "rgb" / "scene_rgb.png").rename(tmp_path / "rgb" / "scene2.png")
    (tmp_path / "depth" / "scene_rgb.png").rename(tmp_path / "depth" / "scene2.png")
    assert [frame_name(**j) for j in find_frames(str(tmp_path))] == ["other", "scene", "scene2"]


def test_uint16_depth_in_0_1_mm_units_warns():
    from msm_plugin.data import DepthUnitWarning, check_depth_units

    with pytest.warns(DepthUnitWarning, match=r"d.png: median depth 7000 .* looks like 0.1 mm units"):
        check_depth_units(np.full((4, 4), 7000, np.uint16), "d.png")  # a table 0.7 m away, in 0.1 mm
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_depth_units(np.full((4, 4), 1800, np.uint16), "d.png")  # 1.8 m, in millimetres


def test_a_frame_read_from_files_gets_the_frame_check(tmp_path):
    """The readers raise check_frame's errors naming the file: floating-point millimetres, a
    sentinel for no depth (inf and NaN in files are read as missing depth)."""
    color, _ = _pair(tmp_path, np.full((H, W), 800))
    cv2.imwrite(str(tmp_path / "mm.tiff"), np.full((H, W), 800.0, np.float32))  # float, but millimetres
    with pytest.raises(DataFileError, match=r"mm.tiff': median depth 800 m \(over 20 m\) looks like millimetres"):
        read_rgbd_frame(color=color, depth=str(tmp_path / "mm.tiff"), camera=CAM)
    xyz = np.zeros((H, W, 3), np.float32)
    xyz[..., 2] = 0.8
    xyz[:4, :, 2] = 1e30
    write_pcd(str(tmp_path / "sentinel.pcd"), xyz, np.zeros((H, W, 3), np.uint8))
    with pytest.raises(UserInputError, match=r"sentinel.pcd': xyz holds 1e\+30 at 256 pixel\(s\)"):
        read_rgbd_frame(pcd=str(tmp_path / "sentinel.pcd"))
