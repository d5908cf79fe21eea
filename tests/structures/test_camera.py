"""The one camera type (msm_plugin.structures.Camera): checks naming the source, the authors'
JSON keys, back-projection, scaling for a resize, and the dict of a dataset dict."""
import json

import numpy as np
import pytest

from msm_plugin.structures import Camera, CameraError


def test_construction_checks_the_values():
    cam = Camera(50.0, 80.0, 3.5, 1.25, height=6, width=9)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.height, cam.width) == (50.0, 80.0, 3.5, 1.25, 6, 9)
    assert hash(cam) == hash(Camera(50.0, 80.0, 3.5, 1.25, 6, 9))  # frozen: usable as a cache key
    for bad in ({"fx": 0.0}, {"fy": -1.0}, {"cx": float("nan")}, {"cy": float("inf")}, {"height": 0}):
        with pytest.raises(CameraError, match="Camera"):
            Camera(**{"fx": 50.0, "fy": 80.0, "cx": 3.5, "cy": 1.25, **bad})


def test_from_dict_and_json_name_the_source(tmp_path):
    p = tmp_path / "camera_params.json"
    p.write_text(json.dumps({"fx": 600, "fy": 601.5, "x_offset": 320.5, "y_offset": 240, "img_width": 640,
                             "img_height": 480}))
    assert Camera.from_json(str(p)) == Camera(600.0, 601.5, 320.5, 240.0, 480, 640)
    with pytest.raises(CameraError, match=r"calib\.json.*camera fy = -1"):
        Camera.from_dict({"fx": 1, "fy": -1, "cx": 0, "cy": 0}, "calib.json")
    with pytest.raises(CameraError, match=r"calib\.json.*lack 'y_offset' or 'cy'"):
        Camera.from_dict({"fx": 1, "fy": 1, "cx": 0}, "calib.json")
    with pytest.raises(CameraError, match=r"calib\.json.*'fx' is True, not a number"):
        Camera.from_dict({"fx": True, "fy": 1, "cx": 0, "cy": 0}, "calib.json")
    cam = Camera(50.0, 80.0, 3.5, 1.25)
    assert Camera.from_dict(cam) is cam
    assert Camera.from_dict(cam.as_dict()) == cam
    assert Camera(1.0, 2.0, 3.0, 4.0, 5, 6).as_dict(with_size=True) == {"fx": 1.0, "fy": 2.0, "cx": 3.0, "cy": 4.0,
                                                                      "height": 5, "width": 6}


def test_check_image_refuses_another_resolution_and_warns_on_a_crop():
    Camera(50.0, 50.0, 4.0, 3.0, 6, 8).check_image(6, 8, "d.png")
    with pytest.raises(CameraError, match=r"d\.png.*frame is 16x12.*for 8x6 images"):
        Camera(50.0, 50.0, 4.0, 3.0, 6, 8).check_image(12, 16, "d.png")
    with pytest.raises(CameraError, match=r"d\.png.*far outside"):
        Camera(50.0, 50.0, 40.0, 3.0).check_image(6, 8, "d.png")
    with pytest.warns(UserWarning, match=r"d\.png.*outside the 8x6 frame"):
        Camera(50.0, 50.0, -2.0, 3.0).check_image(6, 8, "d.png")


def test_backproject_inverts_the_projection():
    cam = Camera(50.0, 80.0, 3.5, 1.25)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 2.0, (6, 9)).astype(np.float32)
    depth[0, 0] = 0.0
    xyz = cam.backproject(depth)
    assert xyz.shape == (6, 9, 3) and xyz.dtype == np.float32
    assert (xyz[0, 0] == 0).all()
    v, u = np.mgrid[0:6, 0:9]
    ok = depth > 0
    x, y, z = xyz[ok].T
    np.testing.assert_allclose(cam.fx * x / z + cam.cx, u[ok], atol=1e-4)
    np.testing.assert_allclose(cam.fy * y / z + cam.cy, v[ok], atol=1e-4)


def test_resized_and_zoomed():
    cam = Camera(600.0, 500.0, 320.0, 240.0, 480, 640)
    half = cam.resized(240, 320)
    assert half == Camera(300.0, 250.0, 160.0, 120.0, 240, 320)
    assert cam.zoomed(2.0) == Camera(1200.0, 1000.0, 320.0, 240.0, 480, 640)
    # a point seen at (u, v) in the full image is seen at (u / 2, v / 2) in the half-size one
    x, y, z = 0.1, -0.05, 1.0
    u, v = cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy
    np.testing.assert_allclose([half.fx * x / z + half.cx, half.fy * y / z + half.cy], [u / 2, v / 2])
    with pytest.raises(CameraError, match="size is unknown"):
        Camera(1.0, 1.0, 0.0, 0.0).resized(2, 2)


def test_two_names_of_one_value_must_agree(tmp_path):
    """x_offset and a different cx (or img_width and width) are refused naming both keys;
    the same value under both names is accepted."""
    from msm_plugin.data import read_camera_json

    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"fx": 500, "fy": 500, "x_offset": 320, "cx": 300, "y_offset": 240}))
    with pytest.raises(CameraError, match=r"camera\.json'.*'x_offset' = 320 and 'cx' = 300 both give the camera's cx "
                                          r"and differ; keep one of them"):
        read_camera_json(str(p))
    with pytest.raises(CameraError, match=r"'img_width' = 640 and 'width' = 320 both give the camera's width"):
        Camera.from_dict({"fx": 5, "fy": 5, "cx": 2, "cy": 2, "img_width": 640, "width": 320}, "calib")
    p.write_text(json.dumps({"fx": 500, "fy": 500, "x_offset": 320, "cx": 320.0, "y_offset": 240}))
    assert read_camera_json(str(p)) == {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}
