"""Reading a user's own frame (msm_plugin.data.camera / io / pcd / frame): camera JSON,
intrinsics checks, float depth, organised clouds, frames without depth; the atomic writer."""
import json
import logging
import os
import warnings

import cv2
import numpy as np
import pytest

from msm_plugin.data import (DataFileError, DepthUnitWarning, PCDError, check_depth_units, check_intrinsics,
                             read_camera_json, read_depth_m, read_pcd_xyz, read_rgbd_frame, write_pcd)
from msm_plugin.data.transforms import depth_to_xyz, resize_rgbd, resize_sample
from msm_plugin.structures import CameraError
from msm_plugin.utils.file_io import OutputWriteError, check_writable_dir, write_image, write_json

H, W = 48, 64
CAM = {"fx": 60.0, "fy": 60.0, "cx": W / 2, "cy": H / 2}


def _depth_m(seed=0):
    """A tabletop-like depth map in metres with sub-millimetre detail and a hole."""
    rng = np.random.default_rng(seed)
    d = (0.8 + 0.1 * rng.random((H, W))).astype(np.float32)
    d[:6, :10] = 0
    return d


def test_camera_json_uses_the_authors_keys_and_names_file_and_key(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"fx": 600.0, "fy": 601.0, "x_offset": 320.5, "y_offset": 240.5}))
    assert read_camera_json(str(p)) == {"fx": 600.0, "fy": 601.0, "cx": 320.5, "cy": 240.5}
    p.write_text(json.dumps({"img_width": 640, "img_height": 480, "fx": 6e2, "fy": 6e2, "cx": 320, "cy": 240}))
    assert read_camera_json(str(p)) == {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0,
                                        "width": 640, "height": 480}
    p.write_text(json.dumps({"fx": 600.0}))
    with pytest.raises(ValueError, match="cam.json.*fy"):
        read_camera_json(str(p))
    p.write_text(json.dumps({"fx": "abc", "fy": 600.0, "cx": 320, "cy": 240}))
    with pytest.raises(CameraError, match=r"cam.json.*'fx' is 'abc', not a number"):
        read_camera_json(str(p))
    p.write_text("{not json")
    with pytest.raises(CameraError, match="cannot parse camera file.*cam.json"):
        read_camera_json(str(p))
    with pytest.raises(FileNotFoundError, match="nope.json"):
        read_camera_json(str(tmp_path / "nope.json"))


@pytest.mark.parametrize("key,value", [("fx", 0.0), ("fy", -600.0), ("fx", float("nan")), ("cx", float("inf"))])
def test_bad_intrinsics_are_refused_naming_the_key(tmp_path, key, value):
    cam = {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, key: value}
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(cam))  # json writes NaN / Infinity, and reads them back
    with pytest.raises(CameraError, match=rf"cam.json.*camera {key} ="):
        read_camera_json(str(p))
    with pytest.raises(CameraError, match=rf"frame.png.*camera {key} ="):
        check_intrinsics(cam, "frame.png")


def test_intrinsics_are_checked_against_the_frame_size():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_intrinsics({**CAM, "width": W, "height": H}, "d.png", height=H, width=W)
    with pytest.raises(CameraError, match=r"d.png.*frame is 64x48.*for 640x480 images"):
        check_intrinsics({**CAM, "width": 640, "height": 480}, "d.png", height=H, width=W)
    with pytest.raises(CameraError, match=r"d.png.*principal point.*far outside"):
        check_intrinsics({**CAM, "cx": 320.0, "cy": 240.0}, "d.png", height=H, width=W)
    with pytest.warns(UserWarning, match=r"d.png.*principal point.*outside the 64x48 frame"):
        check_intrinsics({**CAM, "cx": -10.0}, "d.png", height=H, width=W)  # a crop of a larger frame


def test_float_depth_is_read_as_metres(tmp_path, caplog):
    depth = _depth_m()
    depth[10, 10] = np.nan
    path = tmp_path / "d.tiff"
    assert cv2.imwrite(str(path), depth)
    with caplog.at_level(logging.INFO, logger="msm_plugin.data.io"), warnings.catch_warnings():
        warnings.simplefilter("error")  # no unit warning for plausible metres
        out = read_depth_m(str(path))
    assert "d.tiff: float32 depth, read as metres" in caplog.text
    expect = np.nan_to_num(depth, nan=0.0)
    np.testing.assert_array_equal(out, expect)  # not cut to whole millimetres
    assert (out > 0).mean() == pytest.approx((expect > 0).mean())
    mm = tmp_path / "d.png"
    cv2.imwrite(str(mm), np.round(expect * 1000).astype(np.uint16))
    np.testing.assert_allclose(read_depth_m(str(mm)), np.round(expect * 1000) / 1000, atol=1e-6)


def test_depth_in_the_wrong_unit_or_type_is_named(tmp_path):
    path = tmp_path / "mm.tiff"
    cv2.imwrite(str(path), _depth_m() * 1000)  # float, but millimetres
    with pytest.warns(DepthUnitWarning, match="mm.tiff.*looks like millimetres, not metres"):
        read_depth_m(str(path))
    d8 = tmp_path / "d8.png"
    cv2.imwrite(str(d8), np.full((H, W), 90, np.uint8))
    with pytest.raises(DataFileError, match="d8.png.*8-bit.*uint16 millimetres.*float32 metres"):
        read_depth_m(str(d8))
    exr = tmp_path / "d.exr"
    exr.write_bytes(b"\x76\x2f\x31\x01" + bytes(64))  # an EXR header OpenCV cannot decode
    with pytest.raises(DataFileError, match="d.exr.*EXR.*OPENCV_IO_ENABLE_OPENEXR.*TIFF"):
        read_depth_m(str(exr))
    with pytest.warns(DepthUnitWarning, match="looks like millimetres, not metres"):
        check_depth_units(np.full((4, 4), 800.0), "x.pcd", unit="m")


def test_unorganised_pcd_and_mm_pcd_are_refused(tmp_path):
    xyz = depth_to_xyz(_depth_m(), CAM)
    write_pcd(str(tmp_path / "flat.pcd"), xyz.reshape(1, H * W, 3))
    with pytest.raises(PCDError, match=r"flat.pcd.*unorganised point cloud \(WIDTH 3072 x HEIGHT 1\)"):
        read_pcd_xyz(str(tmp_path / "flat.pcd"))
    rgb = np.zeros((H, W, 3), np.uint8)
    write_pcd(str(tmp_path / "mm.pcd"), xyz * 1000, rgb)
    with pytest.raises(DataFileError, match="mm.pcd.*looks like millimetres"):  # data.frame_check: not metres
        read_rgbd_frame(pcd=str(tmp_path / "mm.pcd"))
    write_pcd(str(tmp_path / "m.pcd"), xyz, rgb)
    got, _ = read_pcd_xyz(str(tmp_path / "m.pcd"))
    np.testing.assert_allclose(got, xyz, rtol=1e-6, atol=1e-7)


def test_a_frame_without_depth_is_refused_unless_allowed(tmp_path):
    cv2.imwrite(str(tmp_path / "c.png"), np.full((H, W, 3), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((H, W), np.uint16))
    with pytest.raises(DataFileError, match="d.png.*no valid depth.*--allow-missing-depth"):
        read_rgbd_frame(color=str(tmp_path / "c.png"), depth=str(tmp_path / "d.png"), camera=CAM)
    bgr, xyz = read_rgbd_frame(color=str(tmp_path / "c.png"), depth=str(tmp_path / "d.png"), camera=CAM,
                               allow_missing_depth=True)
    assert bgr.shape == (H, W, 3) and xyz.shape == (H, W, 3) and not xyz.any()
    write_pcd(str(tmp_path / "nan.pcd"), np.full((H, W, 3), np.nan, np.float32), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataFileError, match="nan.pcd.*no valid depth"):
        read_rgbd_frame(pcd=str(tmp_path / "nan.pcd"))


def test_resize_rgbd_is_the_mappers_resize():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    xyz = depth_to_xyz(_depth_m(), CAM)
    label = rng.integers(0, 4, (H, W))
    img2, xyz2 = resize_rgbd(image, xyz, (24, 40))
    img3, xyz3, _ = resize_sample(image, xyz, label, (24, 40))
    np.testing.assert_array_equal(img2, img3)
    np.testing.assert_array_equal(xyz2, xyz3)
    assert img2.shape == (24, 40, 3)
    # nearest for XYZ: every output point is an input point
    assert set(map(tuple, xyz2.reshape(-1, 3))) <= set(map(tuple, xyz.reshape(-1, 3)))


def test_atomic_writes_name_the_file_and_leave_nothing_half_written(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    write_image(str(tmp_path / "a.png"), img)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a.png")), img)
    write_json(str(tmp_path / "a.json"), {"k": [1, 2]})
    assert json.loads((tmp_path / "a.json").read_text()) == {"k": [1, 2]}
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(tmp_path / "a.png").st_mode & 0o777 == 0o666 & ~umask
    with pytest.raises(OutputWriteError, match="missing/b.png"):
        write_image(str(tmp_path / "missing" / "b.png"), img)
    with pytest.raises(OutputWriteError, match="c.png"):
        write_image(str(tmp_path / "c.png"), np.zeros((4, 5, 7), np.float64))  # PNG cannot hold it
    with pytest.raises(OutputWriteError, match="d.json.*No space left"):
        _failing_json(tmp_path / "d.json")
    assert sorted(os.listdir(tmp_path)) == ["a.json", "a.png"]  # no temporary file left behind
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputWriteError, match="'.*file' is a file"):
        check_writable_dir(str(tmp_path / "file"))
    with pytest.raises(OutputWriteError, match="file/sub.*not writable"):
        check_writable_dir(str(tmp_path / "file" / "sub"))


def _failing_json(path):
    """A write that fails half-way, as on a full disk."""
    from msm_plugin.utils.file_io import atomic_write

    def write(fh):
        fh.write(b'{"partial": ')
        raise OSError(28, "No space left on device")

    atomic_write(str(path), write)
