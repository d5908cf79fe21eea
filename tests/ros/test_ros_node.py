"""The ROS 2 node with real rclpy (no mocks), in-process: a test node publishes generated
RGB-D frames (or small hand-made ones, for a stand-in model whose answer is known) and reads
the node's outputs; msm-ros2's command line in subprocesses. Skipped where the ros extra is
not installed."""
import json
import math
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

import rclpy  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from msm_plugin.data.transforms import depth_to_xyz  # noqa: E402
from msm_plugin.inference import Predictor  # noqa: E402
from msm_plugin.ros.images import BadInput, color_to_bgr, depth_to_m  # noqa: E402
from msm_plugin.ros.objects import object_summaries  # noqa: E402
from msm_plugin.ros.pairing import LatestSlot, StampPairer  # noqa: E402
from msm_plugin.utils.errors import UserInputError  # noqa: E402
from helpers.cli_batch import one_line, run_batch  # noqa: E402
from helpers.cli_env import cli_env  # noqa: E402
from helpers.ros_harness import (DOMAIN_ID, TOPICS, FixedPredictor, GatedPredictor, RosGraph, make_frame,  # noqa: E402
                                 raw_image, stamp)

H, W = 120, 160
SEC = 1_000_000_000


@pytest.fixture(scope="module")
def predictor():
    """The shipped model at a small input size (a frame in well under a second here)."""
    return Predictor(input_size=(96, 128))


@pytest.fixture(scope="module")
def frame():
    return make_frame(0, height=H, width=W)


def expected(predictor, bgr, depth_m, camera):
    """What the inference layer gives for the frame as msm-segment reads it (depth -> XYZ)."""
    return predictor.predict(bgr, depth_to_xyz(depth_m, camera))


def test_label_is_the_predictors_and_headers_are_carried(predictor, frame):
    bgr, depth_mm, camera = frame
    with RosGraph(predictor, namespace="/t_label") as g:
        g.publish_camera_info(camera, H, W)
        g.wait_until(lambda: g.node._camera_info is not None, what="camera_info")
        t = 7 * SEC + 250
        g.publish_pair(bgr, depth_mm, t, color_encoding="rgb8")  # rgb8 in, BGR to the model
        g.wait_until(lambda: all(len(g.received[k]) for k in g.received), what="all four outputs")
        want = expected(predictor, bgr, depth_mm.astype(np.float32) / 1000.0, camera)
        np.testing.assert_array_equal(g.label_at(t), want.label_map)
        for name in ("label", "overlay", "confidence"):
            (msg,) = g.received[name]
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 250)
            assert msg.header.frame_id == "camera_color_optical_frame"
            assert (msg.height, msg.width) == (H, W)
        conf = g.received["confidence"][0]
        assert conf.encoding == "32FC1"
        np.testing.assert_array_equal(np.frombuffer(conf.data, np.float32).reshape(H, W), want.confidence)
        (objects,) = g.received["objects"]
        doc = json.loads(objects.data)
        assert doc["header"] == {"stamp": {"sec": 7, "nanosec": 250}, "frame_id": "camera_color_optical_frame"}
        ids = sorted(int(i) for i in np.unique(want.label_map) if i > 0)
        assert [o["id"] for o in doc["objects"]] == ids and ids
        for o in doc["objects"]:
            mask = want.label_map == o["id"]
            assert o["area"] == int(mask.sum())
            assert o["score"] == pytest.approx(want.scores[o["id"]])
            z = depth_mm[mask & (depth_mm > 0)] / 1000.0
            assert o["centroid"][2] == pytest.approx(z.mean(), rel=1e-5)


def test_label_is_msm_segments_for_the_same_frame(predictor, frame, tmp_path):
    import cv2

    from msm_plugin.cli.segment import main as msm_segment

    bgr, depth_mm, camera = frame
    cv2.imwrite(str(tmp_path / "000000-color.png"), bgr)
    cv2.imwrite(str(tmp_path / "000000-depth.png"), depth_mm)
    intrinsics = [a for k in ("fx", "fy", "cx", "cy") for a in (f"--{k}", repr(camera[k]))]
    assert msm_segment(["--input-dir", str(tmp_path), "--output", str(tmp_path / "out"), "--input-size", "96", "128",
                        *intrinsics]) == 0
    want = cv2.imread(str(tmp_path / "out" / "000000-label.png"), cv2.IMREAD_UNCHANGED)
    with RosGraph(predictor, namespace="/t_cli") as g:
        g.publish_camera_info(camera, H, W)
        g.wait_until(lambda: g.node._camera_info is not None, what="camera_info")
        g.publish_pair(bgr, depth_mm, 3 * SEC)
        g.wait_until(lambda: g.label_at(3 * SEC) is not None, what="the label")
        np.testing.assert_array_equal(g.label_at(3 * SEC), want)


def test_burst_leaves_the_node_at_most_one_behind(predictor, frame, capfd):
    bgr, depth_mm, camera = frame
    depth_m = depth_mm.astype(np.float32) / 1000.0  # 32FC1 metres this time
    with RosGraph(predictor, namespace="/t_burst", stats_period=0.2) as g:
        g.publish_camera_info(camera, H, W)
        g.wait_until(lambda: g.node._camera_info is not None, what="camera_info")
        stamps = [(100 + k) * SEC for k in range(20)]
        for k, t in enumerate(stamps):  # as fast as the node's subscriptions take them in
            g.publish_pair(bgr, depth_m, t)
            g.wait_until(lambda: g.node.stats.pairs == k + 1, what=f"pair {k + 1} received")
        g.wait_until(lambda: g.label_at(stamps[-1]) is not None, what="the label of the last pair")
        s = g.node.stats
        # every pair is segmented or replaced by a newer one while waiting (the last one's stats
        # are counted just after its outputs went out)
        g.wait_until(lambda: s.segmented + s.dropped == s.pairs == 20, what="the stats of the last pair")
        assert s.dropped > 0 and s.max_behind <= 1  # a FIFO would segment all 20, falling behind
        got = [m.header.stamp.sec for m in g.labels()]
        assert got == sorted(set(got)) and len(got) == s.segmented
        np.testing.assert_array_equal(g.label_at(stamps[-1]), expected(predictor, bgr, depth_m, camera).label_map)
        time.sleep(0.5)  # a stats line after the last frame
    # the node logs its latency and drop count
    lines = re.findall(r"(\d+) frame\(s\) in [\d.]+ s, (\d+) dropped .*; latency \d+ ms mean, \d+ ms max; in all "
                       r"(\d+) segmented, (\d+) dropped", capfd.readouterr().err)
    assert lines and sum(int(n) for n, *_ in lines) == s.segmented
    assert lines[-1][2:] == (str(s.segmented), str(s.dropped))


def test_bad_input_is_logged_once_per_cause_and_the_node_keeps_running(predictor, frame, capfd):
    bgr, depth_mm, camera = frame
    with RosGraph(predictor, namespace="/t_bad") as g:
        bad = g.node.stats.bad_input
        g.publish_pair(bgr, depth_mm, 1 * SEC)  # before any camera_info
        g.wait_until(lambda: bad["no camera_info"] == 1, what="no camera_info")
        g.publish_camera_info(camera, H, W)
        g.wait_until(lambda: g.node._camera_info is not None, what="camera_info")
        small = np.ascontiguousarray(depth_mm[::2, ::2])
        for k in (1, 2):  # depth of another size, twice
            g.publish_pair(bgr, small, (1 + k) * SEC)
            g.wait_until(lambda: bad["size"] == k, what=f"size mismatch {k}")
        g.publish_pair(bgr, np.zeros_like(depth_mm), 4 * SEC)  # no valid depth
        g.wait_until(lambda: bad["frame"] == 1, what="empty depth")
        g.publish_pair(bgr[..., 0].copy(), depth_mm, 6 * SEC, color_encoding="mono8")
        g.wait_until(lambda: bad["colour encoding mono8"] == 1, what="unknown encoding")
        g.publish_pair(bgr, depth_mm, 7 * SEC)  # a good pair after all that
        g.wait_until(lambda: g.label_at(7 * SEC) is not None, what="the good pair's label")
        np.testing.assert_array_equal(g.label_at(7 * SEC),
                                      expected(predictor, bgr, depth_mm / np.float32(1000), camera).label_map)
    err = capfd.readouterr().err
    assert err.count("no camera_info on /test_camera/camera_info yet") == 1
    assert err.count("but depth /test_camera/depth is 80x60") == 1
    assert err.count("has no valid depth") == 1
    assert err.count("encoding 'mono8'") == 1


def test_service_mode_answers_with_the_objects(predictor, frame):
    bgr, depth_mm, camera = frame
    with RosGraph(predictor, namespace="/t_srv", mode="service") as g:
        client = g.test_node.create_client(Trigger, g.topic("segment"))
        assert client.wait_for_service(timeout_sec=10)

        def call():
            future = client.call_async(Trigger.Request())
            g.wait_until(future.done, what="the service answer")
            return future.result()

        first = call()
        assert not first.success and "no colour + depth pair" in first.message
        g.publish_camera_info(camera, H, W)
        g.wait_until(lambda: g.node._camera_info is not None, what="camera_info")
        g.publish_pair(bgr, depth_mm, 9 * SEC)
        g.wait_until(lambda: g.node.stats.pairs == 1, what="the pair")
        assert not g.received["label"]  # service mode segments on request only
        answer = call()
        assert answer.success
        want = expected(predictor, bgr, depth_mm.astype(np.float32) / 1000.0, camera)
        doc = json.loads(answer.message)
        assert [o["id"] for o in doc["objects"]] == sorted(int(i) for i in np.unique(want.label_map) if i > 0)
        g.wait_until(lambda: g.label_at(9 * SEC) is not None, what="the label")
        np.testing.assert_array_equal(g.label_at(9 * SEC), want.label_map)


def test_bad_parameters_raise_user_input_errors(predictor):
    for name, value in (("mode", "stream"), ("slop", -0.1), ("input_size", [240])):
        with pytest.raises(UserInputError, match=name), RosGraph(predictor, namespace="/t_param", **{name: value}):
            pass


# ---------------------------------------------------------------- the pieces, without a graph
def test_stamp_pairer_pairs_nearest_within_slop_and_drops_stale():
    p = StampPairer(slop=0.01)
    assert p.add("color", 0, "c0") is None
    assert p.add("color", 33_000_000, "c1") is None
    assert p.add("depth", 35_000_000, "d1") == ("c1", "d1")  # nearest colour; c0 is stale now
    assert p.unpaired == 1
    assert p.add("depth", 100_000_000, "d2") is None
    assert p.add("color", 120_000_000, "c2") is None  # 20 ms apart: beyond the slop
    assert p.add("color", 101_000_000, "c3") == ("c3", "d2")


def test_latest_slot_keeps_only_the_newest():
    slot = LatestSlot()
    assert not slot.put(1)
    assert slot.put(2) and slot.put(3)
    assert slot.get(timeout=0) == 3 and slot.dropped == 2
    assert slot.get(timeout=0) is None
    slot.close()
    assert slot.get() is None


def test_image_conversion_checks_encoding_and_layout(frame):
    from msm_plugin.ros.images import array_to_image

    bgr, depth_mm, _ = frame
    msg = array_to_image(bgr[..., ::-1], "rgb8")
    np.testing.assert_array_equal(color_to_bgr(msg), bgr)
    alpha = np.full((H, W, 1), 255, np.uint8)
    np.testing.assert_array_equal(color_to_bgr(array_to_image(np.concatenate([bgr, alpha], -1), "bgra8")), bgr)
    np.testing.assert_array_equal(color_to_bgr(array_to_image(np.concatenate([bgr[..., ::-1], alpha], -1), "rgba8")),
                                  bgr)
    padded = array_to_image(depth_mm, "16UC1")
    step = padded.step + 6  # rows padded, as some drivers send them
    rows = np.zeros((H, step), np.uint8)
    rows[:, :padded.step] = np.frombuffer(padded.data, np.uint8).reshape(H, -1)
    padded.step, padded.data = step, rows.tobytes()
    np.testing.assert_array_equal(depth_to_m(padded), depth_mm / np.float32(1000))
    msg.encoding = "yuv422"
    with pytest.raises(BadInput, match="yuv422"):
        color_to_bgr(msg)
    msg.encoding, msg.step = "rgb8", 10
    with pytest.raises(BadInput, match="step"):
        color_to_bgr(msg)
    with pytest.raises(BadInput, match="empty") as e:
        depth_to_m(array_to_image(np.zeros((0, 4), np.uint16), "16UC1"))
    assert e.value.cause == "depth empty"


def test_msm_ros2_reports_a_bad_parameter_in_one_line(monkeypatch, capsys):
    from msm_plugin.ros.node import main
    from helpers.ros_harness import DOMAIN_ID

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    with pytest.raises(SystemExit) as e:
        main(["--ros-args", "-p", "mode:=stream"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "msm-ros2: error: parameter mode is 'stream'; expected one of topic, service")


# ---------------------------------------------------------------- a stand-in model whose answer is known
SH, SW = 40, 60  # the small frames below
SMALL_CAMERA = {"fx": 50.0, "fy": 50.0, "cx": 30.0, "cy": 20.0}


def boxes_label():
    """Three objects: a 20 x 10 box, an L of two bars, one pixel (bboxes written out below)."""
    label = np.zeros((SH, SW), np.int64)
    label[5:15, 10:30] = 1
    label[20:35, 40:45] = 2
    label[30:35, 45:55] = 2
    label[38, 2] = 3
    return label


BBOXES = {1: [10, 5, 20, 10], 2: [40, 20, 15, 15], 3: [2, 38, 1, 1]}  # [x, y, w, h]
AREAS = {1: 200, 2: 125, 3: 1}


def small_frame():
    """(bgr, depth uint16 mm): depth rising across the columns, missing on the left half of
    object 1 and at object 3's pixel."""
    bgr = np.random.default_rng(0).integers(0, 256, (SH, SW, 3), dtype=np.uint8)
    depth = (700 + 2 * np.arange(SW))[None, :].repeat(SH, 0).astype(np.uint16)
    depth[5:15, 10:20] = 0
    depth[38, 2] = 0
    return bgr, depth


def centroid_by_hand(label, depth_mm, i):
    """The mean camera-frame point of object ``i``'s pixels that have depth (pinhole model)."""
    v, u = np.nonzero((label == i) & (depth_mm > 0))
    z = depth_mm[v, u] / 1000.0
    c = SMALL_CAMERA
    return [float(np.mean((u - c["cx"]) * z / c["fx"])), float(np.mean((v - c["cy"]) * z / c["fy"])), float(z.mean())]


def test_object_summaries_bboxes_and_centroids_of_the_pixels_with_depth():
    from msm_plugin.data.transforms import depth_to_xyz

    label = boxes_label()
    _, depth = small_frame()
    objects = object_summaries(label, {1: 0.9}, depth_to_xyz(depth / np.float32(1000), SMALL_CAMERA))
    assert [(o["id"], o["bbox"], o["area"], o["score"]) for o in objects] == [
        (i, BBOXES[i], AREAS[i], 0.9 if i == 1 else 0.0) for i in (1, 2, 3)]
    for o in objects[:2]:
        assert o["centroid"] == pytest.approx(centroid_by_hand(label, depth, o["id"]), abs=1e-6)
    assert objects[2]["centroid"] is None  # its only pixel has no depth


def test_outputs_carry_the_colour_header_exact_bboxes_and_centroids_and_a_used_pair_is_consumed():
    """Items 14-17 of issue 32: a used pair is consumed; every output carries the colour
    image's header (the depth image's frame_id and stamp differ); the objects JSON has exact
    bboxes; a centroid is the mean of the pixels with depth."""
    label = boxes_label()
    bgr, depth = small_frame()
    with RosGraph(FixedPredictor(label), namespace="/t_fixed") as g:
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        t = 11 * SEC + 500
        g.publish_pair(bgr, depth, t, depth_t_ns=t + 7_000_000, depth_frame_id="camera_depth_optical_frame")
        g.wait_until(lambda: all(len(v) for v in g.received.values()), what="all five outputs")
        # a depth image 5 ms after the used one: within the slop of the colour, which is used up
        g.pub_depth.publish(stamp(raw_image(depth, "16UC1"), t + 5_000_000))
        t2 = 12 * SEC
        g.publish_pair(bgr, depth, t2)
        g.wait_until(lambda: g.label_at(t2) is not None, what="the second pair's label")
        assert g.node.stats.pairs == 2
        assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in g.labels()] == [(11, 500), (12, 0)]

        for name in ("label", "overlay", "confidence"):
            msg = g.received[name][0]
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (
                11, 500, "camera_color_optical_frame"), name
        markers = g.received["markers"][0].markers
        assert [(m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) for m in markers] == [
            (11, 500, "camera_color_optical_frame")] * len(markers)
        doc = json.loads(g.received["objects"][0].data)
        assert doc["header"] == {"stamp": {"sec": 11, "nanosec": 500}, "frame_id": "camera_color_optical_frame"}
        np.testing.assert_array_equal(g.label_at(t), label)
    objects = {o["id"]: o for o in doc["objects"]}
    assert {i: o["bbox"] for i, o in objects.items()} == BBOXES
    assert {i: o["area"] for i, o in objects.items()} == AREAS
    for i in (1, 2):
        assert objects[i]["centroid"] == pytest.approx(centroid_by_hand(label, depth, i), abs=1e-6)
    assert objects[3]["centroid"] is None
    spheres = [m for m in markers if m.action == m.ADD]
    assert [m.id for m in spheres] == [1, 2]  # none for the object without depth
    assert [spheres[0].pose.position.x, spheres[0].pose.position.y, spheres[0].pose.position.z] == pytest.approx(
        objects[1]["centroid"])


def test_stamp_pairer_consumes_a_used_pair():
    p = StampPairer(slop=0.02)
    assert p.add("color", 0, "c") is None
    assert p.add("depth", 0, "d1") == ("c", "d1")
    assert p.add("depth", 5_000_000, "d2") is None  # "c" is used: no second pair with it
    assert p.add("color", 6_000_000, "c2") == ("c2", "d2")
    assert p.unpaired == 0


BAD_CAMERAS = [  # (intrinsics, height, width, what the log line says)
    ({"fx": 0.0, "fy": 0.0, "cx": 0.0, "cy": 0.0}, SH, SW, "camera fx = 0.0 must be a focal length in pixels"),
    ({**SMALL_CAMERA, "fx": math.nan}, SH, SW, "camera fx = nan must be a focal length in pixels"),
    (SMALL_CAMERA, 2 * SH, 2 * SW, f"the frame is {SW}x{SH} but the camera intrinsics are for {2 * SW}x{2 * SH}"),
    ({**SMALL_CAMERA, "fx": 1.93, "fy": 1.93}, SH, SW, "camera fx = 1.93 gives a"),
]


def test_a_bad_camera_info_is_logged_once_per_cause_and_the_next_good_pair_is_answered(capfd):
    bgr, depth = small_frame()
    with RosGraph(FixedPredictor(boxes_label()), namespace="/t_caminfo") as g:
        bad, n = g.node.stats.bad_input, 0
        for camera, h, w, _ in BAD_CAMERAS:
            g.publish_camera_info(camera, h, w)
            for _ in range(2):  # twice each: one log line per cause
                n += 1
                g.publish_pair(bgr, depth, n * SEC)
                g.wait_until(lambda: bad["camera_info"] == n, timeout=10, what=f"bad camera_info {n}")
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        g.publish_pair(bgr, depth, 100 * SEC)
        g.wait_until(lambda: g.label_at(100 * SEC) is not None, timeout=10, what="the good pair's label")
    err = capfd.readouterr().err
    for *_, line in BAD_CAMERAS:
        assert err.count(line) == 1, line
    assert "Traceback" not in err


def test_an_error_after_the_model_is_logged_once_and_the_next_pair_is_answered(capfd):
    class WrongSizeOnce(FixedPredictor):
        def predict(self, bgr, xyz):
            out = super().predict(bgr, xyz)
            if len(self.calls) <= 2:
                out.label_map = out.label_map[:3, :3]  # a label map of another size: publishing fails
            return out

    bgr, depth = small_frame()
    with RosGraph(WrongSizeOnce(boxes_label()), namespace="/t_after") as g:
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        for k in (1, 2):
            g.publish_pair(bgr, depth, k * SEC)
            g.wait_until(lambda: sum(g.node.stats.bad_input.values()) == k, timeout=10, what=f"failure {k}")
        g.publish_pair(bgr, depth, 3 * SEC)
        g.wait_until(lambda: g.label_at(3 * SEC) is not None, timeout=10, what="the next pair's label")
    err = capfd.readouterr().err
    assert len(re.findall(r"handling the pair .* failed", err)) == 1
    assert "Traceback" not in err


def test_service_mode_answers_an_error_for_a_bad_camera_info_and_keeps_serving(capfd):
    bgr, depth = small_frame()
    with RosGraph(FixedPredictor(boxes_label()), namespace="/t_srv_bad", mode="service") as g:
        client = g.test_node.create_client(Trigger, g.topic("segment"))
        assert client.wait_for_service(timeout_sec=10)

        def call():
            future = client.call_async(Trigger.Request())
            g.wait_until(future.done, timeout=10, what="the service answer")
            return future.result()

        g.publish_camera_info(*BAD_CAMERAS[0][:3])
        g.publish_pair(bgr, depth, 1 * SEC)
        g.wait_until(lambda: g.node.stats.pairs == 1, what="the pair")
        answer = call()
        assert not answer.success and BAD_CAMERAS[0][3] in answer.message
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        g.publish_pair(bgr, depth, 2 * SEC)
        g.wait_until(lambda: g.node.stats.pairs == 2, what="the second pair")
        answer = call()
        assert answer.success and [o["bbox"] for o in json.loads(answer.message)["objects"]] == list(BBOXES.values())


def test_depth_units_and_too_little_depth_are_logged_once_per_cause(capfd):
    bgr, depth = small_frame()
    one_pixel = np.zeros_like(depth)
    one_pixel[3, 3] = 800
    with RosGraph(FixedPredictor(boxes_label()), namespace="/t_units") as g:
        bad = g.node.stats.bad_input
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        for k in (1, 2):  # 32FC1 holding millimetres: no metres, refused
            g.publish_pair(bgr, depth.astype(np.float32), k * SEC)
            g.wait_until(lambda: bad["frame"] == k, timeout=10, what=f"millimetres in 32FC1 {k}")
        for k in (3, 4):  # valid depth at 1 of 2400 pixels, as msm-segment refuses it
            g.publish_pair(bgr, one_pixel, k * SEC)
            g.wait_until(lambda: bad["frame"] == k, timeout=10, what=f"too little depth {k}")
        for k in (5, 6):  # 16UC1 in 0.1 mm: segmented, with a warning
            g.publish_pair(bgr, depth * np.uint16(10), k * SEC)
            g.wait_until(lambda: g.label_at(k * SEC) is not None, timeout=10, what=f"0.1 mm depth {k}")
        assert g.node.stats.segmented == 2
    err = capfd.readouterr().err
    assert err.count("looks like millimetres or finer units, not metres") == 1
    assert err.count(f"has valid depth at only 1 of {SH * SW} pixels") == 1
    assert err.count("is the depth in 0.1 mm units?") == 1


def test_the_size_limit_applies_before_a_message_is_converted(monkeypatch, capfd):
    import msm_plugin.ros.node as node_module

    converted = []
    monkeypatch.setattr(node_module, "color_to_bgr", lambda msg: converted.append(msg) or 1 / 0)
    monkeypatch.setenv("MSM_MAX_IMAGE_PIXELS", str(SH * SW - 1))
    bgr, depth = small_frame()
    with RosGraph(FixedPredictor(boxes_label()), namespace="/t_limit") as g:
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        for k in (1, 2):
            g.publish_pair(bgr, depth, k * SEC)
            g.wait_until(lambda: g.node.stats.bad_input["size limit"] == k, timeout=10, what=f"refusal {k}")
    assert not converted
    err = capfd.readouterr().err
    assert err.count(f"is {SW} x {SH} = {SH * SW:,} pixels, over the limit of {SH * SW - 1:,} "
                     "(MSM_MAX_IMAGE_PIXELS)") == 1


def test_pairs_that_never_pair_say_why_and_the_stats_count_them(capfd):
    bgr, depth = small_frame()
    with RosGraph(FixedPredictor(boxes_label()), namespace="/t_unpaired", stats_period=0.2) as g:
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        for k in range(8):  # depth 100 ms after its colour; the slop is 20 ms
            g.publish_pair(bgr, depth, k * SEC, depth_t_ns=k * SEC + 100_000_000)
            g.wait_until(lambda: g.node.stats.images == 2 * (k + 1), timeout=10, what=f"pair {k} received")
        assert g.node.stats.unpaired == 6  # 8 on each side, the last 5 kept
        time.sleep(0.5)  # a stats line
        unpaired = g.node.stats.unpaired
        assert not g.labels()
    err = capfd.readouterr().err
    why = [line for line in err.splitlines() if "do not pair" in line]
    assert len(why) == 1 and "100.0 ms apart" in why[0] and "slop (20 ms)" in why[0], why
    counts = re.findall(r"in all \d+ segmented, \d+ dropped, (\d+) unpaired", err)
    assert counts and int(counts[-1]) == unpaired


def test_a_frame_in_flight_at_shutdown_is_not_published_and_nothing_is_raised(capfd):
    errors = []
    old_hook, threading.excepthook = threading.excepthook, lambda args: errors.append(args.exc_value)
    try:
        bgr, depth = small_frame()
        predictor = GatedPredictor(boxes_label())
        with RosGraph(predictor, namespace="/t_shutdown") as g:
            g.publish_camera_info(SMALL_CAMERA, SH, SW)
            g.publish_pair(bgr, depth, 1 * SEC)
            assert predictor.started.wait(10)
            threading.Timer(0.2, predictor.release.set).start()  # the frame ends during the shutdown
            rclpy.try_shutdown(context=g.context)  # what SIGINT / SIGTERM do (it destroys the node: waits the frame)
            assert predictor.release.is_set() and not g.node._worker.is_alive()
            assert not g.labels() and g.node.stats.segmented == 0
    finally:
        threading.excepthook = old_hook
    assert not errors, errors
    err = capfd.readouterr().err
    assert "context is invalid" not in err and "Traceback" not in err


# ---------------------------------------------------------------- parameters
@pytest.mark.parametrize("params, match", [
    ({"colour_topic": "/x"}, r"parameter colour_topic is not a parameter of msm-ros2 \(did you mean color_topic\?\)"),
    ({"color_topic": "bad topic"}, "parameter color_topic is 'bad topic': topic name must not contain characters"),
    ({"depth_topic": TOPICS["color_topic"]}, "color_topic and depth_topic are both /test_camera/color"),
    ({"slop": "abc"}, "parameter slop is 'abc'; expected a number"),
    ({"slop": math.nan}, "parameter slop is nan; it must be a finite number >= 0 seconds"),
    ({"stats_period": -1.0}, "parameter stats_period is -1.0; it must be a finite number >= 0 seconds"),
    ({"markers": "yes"}, "parameter markers is 'yes'; expected true or false"),
    ({"num_threads": 1.5}, "parameter num_threads is 1.5; expected an integer"),
    ({"input_size": [240.0, 320.0]}, r"parameter input_size is \[240.0, 320.0\]; expected \[H, W\]"),
])
def test_every_parameter_is_checked_at_start(params, match):
    predictor = FixedPredictor(boxes_label())
    with pytest.raises(UserInputError, match=match), RosGraph(predictor, namespace="/t_p", **params):
        pass


def test_an_integer_slop_is_seconds():
    with RosGraph(FixedPredictor(boxes_label()), namespace="/t_int", slop=1, stats_period=2) as g:
        assert g.node.params["slop"] == 1.0 and g.node.params["stats_period"] == 2.0


def test_msm_ros2_reports_bad_command_line_parameters_in_one_line(tmp_path):
    script = tmp_path / "msm_ros2.py"
    script.write_text("from msm_plugin.ros.node import main\nraise SystemExit(main())\n")
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(DOMAIN_ID)}
    cases = [
        (["-p", "colour_topic:=/x"], "msm-ros2: error: parameter colour_topic is not a parameter of msm-ros2 "
                                     "(did you mean color_topic?)"),
        (["-p", "slop:=abc"], "msm-ros2: error: parameter slop is 'abc'; expected a number (seconds)"),
        (["-p", "color_topic:=bad topic"], "msm-ros2: error: parameter color_topic is 'bad topic': topic name must "
                                           "not contain characters"),
        (["-p", "slop"], "msm-ros2: error: the ROS arguments cannot be used: Couldn't parse parameter override rule: "
                         "'-p slop'"),
    ]
    results = run_batch([{"argv": [script, "--ros-args", *args], "env": env} for args, _ in cases], tmp_path)
    for (args, want), result in zip(cases, results):
        assert one_line(result, "msm-ros2").startswith(want), (args, result["stderr"])


SHUTDOWN_SCRIPT = """
import sys, time
import numpy as np
import msm_plugin.ros.node as node
from helpers.ros_harness import FixedPredictor, camera_info, raw_image, stamp

class Slow(FixedPredictor):
    def predict(self, bgr, xyz):
        print("predict started", flush=True)
        time.sleep(1.0)
        return super().predict(bgr, xyz)

node.build_predictor = lambda params: Slow(np.ones((8, 8), np.int64))
init = node.SegmentationNode.__init__

def init_and_feed(self, **kw):  # a pair as the subscriptions would hand it over, without a camera
    init(self, **kw)
    self._on_camera_info(camera_info({"fx": 10.0, "fy": 10.0, "cx": 4.0, "cy": 4.0}, 8, 8))
    self._on_image("color", stamp(raw_image(np.zeros((8, 8, 3), np.uint8), "bgr8"), 1))
    self._on_image("depth", stamp(raw_image(np.full((8, 8), 800, np.uint16), "16UC1"), 1))

node.SegmentationNode.__init__ = init_and_feed
sys.exit(node.main(["--ros-args", "-p", "stats_period:=0.0"]))
"""


def test_sigint_or_sigterm_with_a_frame_in_flight_exits_cleanly(tmp_path):
    (tmp_path / "run_node.py").write_text(SHUTDOWN_SCRIPT)
    env = cli_env(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(DOMAIN_ID))
    env["PYTHONPATH"] += f":{Path(__file__).resolve().parents[1]}"
    runs = {sig: subprocess.Popen([sys.executable, str(tmp_path / "run_node.py")], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, run in runs.items():
        assert run.stdout.readline().strip() == "predict started", run.stderr.read()
        run.send_signal(sig)
    for sig, run in runs.items():
        out, err = run.communicate(timeout=30)
        assert run.returncode == 0 and "context is invalid" not in err and "Traceback" not in err, (sig, err)


def test_a_stage_that_dropped_most_objects_is_logged_once_per_cause(capfd):
    """Prediction.notes (a stage found no plane, or dropped most of the network's objects) reach
    the node's log, once per stage and reason however many frames carry them."""
    note = {"stage": "table", "reason": "no_plane", "message": "the table refiner found no table plane"}

    class Noted(FixedPredictor):
        def predict(self, bgr, xyz):
            out = super().predict(bgr, xyz)
            out.notes = [note]
            return out

    bgr, depth = small_frame()
    with RosGraph(Noted(boxes_label()), namespace="/t_notes") as g:
        g.publish_camera_info(SMALL_CAMERA, SH, SW)
        for k in (1, 2, 3):
            g.publish_pair(bgr, depth, k * SEC)
            g.wait_until(lambda: g.label_at(k * SEC) is not None, timeout=10, what=f"label {k}")
    err = capfd.readouterr().err
    assert err.count(note["message"]) == 1, err[-2000:]
