"""The ROS 2 node with real rclpy (no mocks), in-process: a test node publishes generated
RGB-D frames and reads the node's outputs. Skipped where the ros extra is not installed."""
import json
import re
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from std_srvs.srv import Trigger  # noqa: E402

from msm_plugin.data.transforms import depth_to_xyz  # noqa: E402
from msm_plugin.inference import Predictor  # noqa: E402
from msm_plugin.ros.images import BadInput, color_to_bgr, depth_to_m  # noqa: E402
from msm_plugin.ros.pairing import LatestSlot, StampPairer  # noqa: E402
from msm_plugin.utils.errors import UserInputError  # noqa: E402
from helpers.ros_harness import RosGraph, make_frame  # noqa: E402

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
        g.wait_until(lambda: bad["empty depth"] == 1, what="empty depth")
        g.publish_pair(bgr[..., 0].copy(), depth_mm, 6 * SEC, color_encoding="mono8")
        g.wait_until(lambda: bad["colour encoding mono8"] == 1, what="unknown encoding")
        g.publish_pair(bgr, depth_mm, 7 * SEC)  # a good pair after all that
        g.wait_until(lambda: g.label_at(7 * SEC) is not None, what="the good pair's label")
        np.testing.assert_array_equal(g.label_at(7 * SEC),
                                      expected(predictor, bgr, depth_mm / np.float32(1000), camera).label_map)
    err = capfd.readouterr().err
    assert err.count("no camera_info on /test_camera/camera_info yet") == 1
    assert err.count("but depth /test_camera/depth is 80x60") == 1
    assert err.count("has no valid pixel") == 1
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
