"""The camera models beyond RealSense / Kinect v1 (RealSense at 1280 x 720, Asus Xtion, Azure
Kinect's time of flight), straight-down views and the sensor model's artefact switches
(8-bit depth, a range cut-off, missing bands, holes): each changes depth the way it should.
numpy only: no pybullet."""
import numpy as np
import pytest

from msm_plugin.scenegen.physics import CAMERAS, EIGHT_BIT, WIDE_CAMERAS, SensorOptions, apply_sensor, sample_view

CLEAN = dict(flying_p=(0.0, 0.0), edge_hole_p=(0.0, 0.0), noise=False, quantize=False, left_band_p=0.0)


def _run(depth, camera="realsense", seed=0, **options):
    cam = CAMERAS[camera]
    h, w = depth.shape
    return apply_sensor(depth.astype(np.float32), intr=cam.intrinsics(height=h, width=w), camera=cam,
                        rng=np.random.default_rng(seed), options=SensorOptions(**{**CLEAN, **options}))


def _ramp(lo, hi, h=60, w=80):
    return np.tile(np.linspace(lo, hi, w, dtype=np.float32), (h, 1))


def test_eight_bit_depth_keeps_5_mm_steps_up_to_1_275_m():
    depth = _ramp(0.6, 1.6, 10, 400)  # 2.5 mm a column
    out = _run(depth, **EIGHT_BIT)
    mm = np.round(out[out > 0] * 1000).astype(int)
    assert (mm % 5 == 0).all() and mm.max() <= 1275
    assert np.allclose(np.diff(np.unique(mm)), 5)  # every level up to the range is there, 5 mm from the next
    assert (np.abs(out[out > 0] - depth[out > 0]) <= 0.0025 + 1e-6).all()  # rounded to the nearest step
    assert (out[depth > 1.2776] == 0).all() and (out[depth < 1.27] > 0).all()  # beyond 255 levels: no reading
    plain = _run(depth)
    assert len(np.unique(plain)) > 2 * len(np.unique(out))  # without the switch: finer, and all of the ramp


def test_a_range_cut_off_zeroes_far_depth_only():
    depth = np.full((60, 80), 1.0, np.float32)
    depth[:, 40:] = 2.0
    cut = _run(depth, max_range=1.5, noise=True, quantize=True)
    full = _run(depth, noise=True, quantize=True)
    assert (cut[:, 45:] == 0).all() and (full[:, 45:] > 0).all()
    np.testing.assert_array_equal(cut[:, :35], full[:, :35])  # the near half as without the cut-off


def test_missing_bands_are_whole_rows_or_columns_of_their_width():
    depth = np.full((120, 160), 1.0, np.float32)
    for seed in range(6):
        out = _run(depth, seed=seed, missing_bands=(2, 2), band_px=(12.0, 12.0))  # 3 px at 160 wide
        zero = out == 0
        rows, cols = zero.all(1), zero.all(0)
        assert zero.any()
        assert (zero == (rows[:, None] | cols[None, :])).all()  # nothing else lost
        assert 3 <= rows.sum() + cols.sum() <= 6  # two bands of 3 (overlapping at worst)
    assert (_run(depth, seed=0) > 0).all()  # off by default


def test_holes_are_elliptic_patches_of_their_size():
    depth = np.full((120, 160), 1.0, np.float32)
    import cv2

    for seed in range(4):
        zero = (_run(depth, seed=seed, holes=(3, 3), hole_px=(24.0, 24.0)) == 0).astype(np.uint8)  # 6 px radius
        n, _, stats, _ = cv2.connectedComponentsWithStats(zero)
        assert 1 <= n - 1 <= 3 and zero.sum() <= 3 * np.pi * 7 ** 2
        full = [s for s in stats[1:] if s[cv2.CC_STAT_WIDTH] < 15 and s[cv2.CC_STAT_HEIGHT] < 15]
        assert full, "a hole inside the image is a disc of radius 6"


def test_switches_default_off_and_name_no_cache():
    assert SensorOptions().changed() == {}
    assert SensorOptions(**EIGHT_BIT).changed() == {"quantize_step": 0.005, "max_range": 1.275}


def test_time_of_flight_depth_has_no_steps_and_noise_linear_in_depth():
    azure = CAMERAS["azure_kinect"]
    assert azure.kind == "tof" and (azure.camera.height, azure.camera.width) == (720, 1280)
    # without noise the depth is the clean depth (no disparity steps), inside the valid region
    ramp = _ramp(0.8, 1.2, 72, 128)
    out = _run(ramp, "azure_kinect")
    ok = out > 0
    assert ok.mean() > 0.5 and np.allclose(out[ok], ramp[ok], atol=1e-6)
    std = {}
    for z in (0.6, 2.4):
        plane = np.full((72, 128), z, np.float32)
        o = _run(plane, "azure_kinect", noise=True)
        std[z] = float((o[o > 0] - z).std())
    a, b = azure.tof_noise
    assert std[2.4] / std[0.6] == pytest.approx((a + b * 2.4) / (a + b * 0.6), rel=0.2)  # not (2.4 / 0.6)^2 = 16
    assert 0.0005 < std[0.6] < 0.004


def test_time_of_flight_bands_shadows_and_mixed_pixels():
    azure = CAMERAS["azure_kinect"]
    h, w = 180, 320  # a quarter of 720 x 1280
    plane = _run(np.full((h, w), 1.0, np.float32), "azure_kinect")
    side, top = round(173 * w / 1280), round(63 * h / 720)
    assert (plane[:, :side] == 0).all() and (plane[:, w - side:] == 0).all() and (plane[:top] == 0).all()
    assert (plane[top:, side:w - side] > 0).all()
    # the depth camera sits on the colour camera's left: the gap falls on the right of a nearer object
    step = np.full((h, w), 1.0, np.float32)
    step[:, 140:180] = 0.6
    out = _run(step, "azure_kinect")
    intr = azure.intrinsics(height=h, width=w)
    gap = intr.fx * azure.baseline * (1 / 0.6 - 1 / 1.0)
    row = out[120]
    right = np.flatnonzero(row[180:220] == 0)
    assert len(right) == pytest.approx(gap, abs=1.01) and right.min() == 0
    assert (row[100:140] > 0).all()  # nothing on the left
    # mixed pixels on both sides of the edges, between the two depths (all of them at the full width)
    step = np.full((72, 1280), 1.0, np.float32)
    step[:, 560:720] = 0.6
    mixed = _run(step, "azure_kinect", flying_p=(1.0, 1.0))[40]
    assert 0.6 < mixed[559] < 1.0 and 0.6 < mixed[560] < 1.0
    assert mixed[558] == 1.0 and mixed[561] == pytest.approx(0.6)


def test_the_other_cameras_are_physical():
    xtion, kinect = CAMERAS["xtion"], CAMERAS["kinect"]
    assert xtion.camera.fx == pytest.approx(570.3) and xtion.kind == kinect.kind == "structured_light"
    far = _run(np.full((60, 80), 3.8, np.float32), "xtion")
    assert (far == 0).all()  # beyond its 3.5 m range
    # RealSense at 1280 x 720 has the depth noise of its 640 x 480 model, in metres, at one depth
    std = {}
    for name, (h, w) in (("realsense", (120, 160)), ("realsense_hd", (90, 160))):
        o = _run(np.full((h, w), 1.2, np.float32), name, noise=True, quantize=True)
        std[name] = float((o[o > 0] - 1.2).std())
    assert std["realsense_hd"] == pytest.approx(std["realsense"], rel=0.25)
    assert WIDE_CAMERAS == ("realsense_hd", "azure_kinect")
    for name, cam in CAMERAS.items():
        cam.camera.check_image(cam.camera.height, cam.camera.width, name)  # a plausible field of view
        assert cam.camera.width * (9 if name in WIDE_CAMERAS else 3) == cam.camera.height * (16 if name in
                                                                                              WIDE_CAMERAS else 4)


def test_straight_down_views_keep_their_yaw():
    rights = []
    for az in (0.0, 1.0, 2.0):
        pose = sample_view(np.random.default_rng(0), np.zeros(3), distance_range=(0.5, 0.5), top_down_p=1.0,
                           roll_deg=0.0, target_jitter=0.0, azimuth=az, azimuth_range_deg=0.0)
        np.testing.assert_allclose(pose.rotation[:, 2], [0, 0, -1], atol=1e-9)  # looking straight down
        np.testing.assert_allclose(pose.rotation.T @ pose.rotation, np.eye(3), atol=1e-9)
        assert np.linalg.det(pose.rotation) == pytest.approx(1.0)
        np.testing.assert_allclose(pose.position, [0, 0, 0.5], atol=1e-9)
        rights.append(pose.rotation[:, 0])
    assert abs(rights[0] @ rights[1]) < 0.9 and abs(rights[1] @ rights[2]) < 0.9  # the image turns with the azimuth
    # the same views with top_down_p 0 are oblique (the switch alone makes them straight down)
    oblique = sample_view(np.random.default_rng(0), np.zeros(3), elevation_deg=(30, 60))
    assert oblique.rotation[2, 2] > -0.9
