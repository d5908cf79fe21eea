"""An in-process ROS 2 graph for the node tests: a private rclpy context (its own domain id,
discovery on the loopback only), the SegmentationNode and a test node that publishes camera
frames and records the node's outputs, spun by an executor thread."""
from __future__ import annotations

import os
import threading
import time
from typing import Callable, Dict, List, Optional

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from msm_plugin.scenegen import tabletop_camera
from msm_plugin.scenegen.raycast import render_view, sample_pose, sample_scene
from msm_plugin.ros.images import image_to_array
from msm_plugin.ros.node import SegmentationNode

TOPICS = {"color_topic": "/test_camera/color", "depth_topic": "/test_camera/depth",
          "camera_info_topic": "/test_camera/camera_info"}
# a domain of its own per test process: parallel test runs on one machine do not see each other
# pytest-xdist workers (PYTEST_XDIST_WORKER = "gw0", "gw1", ...) get domains 25 apart
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
DOMAIN_ID = 50 + (_WORKER % 2) * 25 + os.getpid() % 25


def make_frame(seed: int = 0, *, height: int = 120, width: int = 160):
    """A generated RGB-D frame: (bgr (H, W, 3) uint8, depth (H, W) uint16 mm, intrinsics dict)."""
    rng = np.random.default_rng(seed)
    scene = sample_scene(rng, num_objects=4)
    intr = tabletop_camera(height=height, width=width)
    view = render_view(scene, intr, sample_pose(rng, scene.focus, azimuth=scene.azimuth))
    return np.ascontiguousarray(view.rgb[..., ::-1]), view.depth_mm, intr.as_dict()


def camera_info(camera: dict, height: int, width: int, frame_id: str = "camera_color_optical_frame") -> CameraInfo:
    msg = CameraInfo()
    msg.header.frame_id = frame_id
    msg.height, msg.width = height, width
    msg.k = [camera["fx"], 0.0, camera["cx"], 0.0, camera["fy"], camera["cy"], 0.0, 0.0, 1.0]
    return msg


def raw_image(array: np.ndarray, encoding: str) -> Image:
    """An Image of ``array``'s bytes labelled ``encoding`` (any, so also ones the node refuses)."""
    a = np.ascontiguousarray(array)
    msg = Image(height=a.shape[0], width=a.shape[1], encoding=encoding, is_bigendian=0,
                step=a.strides[0], data=a.tobytes())
    return msg


def stamp(msg, t_ns: int, frame_id: str = "camera_color_optical_frame"):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(t_ns), 1_000_000_000)
    msg.header.frame_id = frame_id
    return msg


class RosGraph:
    """The node under test and a test node, in a private context. Use as a context manager."""

    def __init__(self, predictor, *, namespace: str = "/msm_test", **params):
        self.predictor = predictor
        self.namespace = namespace
        self.params = {**TOPICS, "reliable": True, "stats_period": 0.0, **params}
        self.received: Dict[str, List] = {"label": [], "overlay": [], "confidence": [], "objects": []}
        self.arrived: Dict[str, List[float]] = {k: [] for k in self.received}  # time.monotonic() of each
        self._cond = threading.Condition()

    def __enter__(self) -> "RosGraph":
        self._env = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # read by rclpy.init
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=DOMAIN_ID)
        try:
            self.node = SegmentationNode(
                predictor=self.predictor, context=self.context, namespace=self.namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in self.params.items()])
            self.test_node = Node("test_camera", context=self.context)
            pub = self.test_node.create_publisher
            self.pub_color = pub(Image, TOPICS["color_topic"], 10)
            self.pub_depth = pub(Image, TOPICS["depth_topic"], 10)
            self.pub_info = pub(CameraInfo, TOPICS["camera_info_topic"], 10)
            for name in ("label", "overlay", "confidence"):
                self.test_node.create_subscription(Image, self.topic(name), self._recorder(name), 10)
            self.test_node.create_subscription(String, self.topic("objects"), self._recorder("objects"), 10)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
            self.executor.add_node(self.test_node)
            self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
            self._spinner.start()
            self.wait_for_subscribers()
        except BaseException:
            rclpy.try_shutdown(context=self.context)
            self._restore_env()
            raise
        return self

    def _restore_env(self) -> None:
        if self._env is None:
            os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self._env

    def __exit__(self, *exc) -> None:
        self.executor.shutdown(timeout_sec=5)
        self._spinner.join(timeout=5)
        self.node.destroy_node()
        self.test_node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._restore_env()

    def topic(self, name: str) -> str:
        return f"{self.namespace}/msm_segmentation/{name}"

    def _recorder(self, name: str) -> Callable:
        def record(msg):
            with self._cond:
                self.received[name].append(msg)
                self.arrived[name].append(time.monotonic())
                self._cond.notify_all()
        return record

    def wait_until(self, predicate: Callable[[], bool], timeout: float = 30.0, what: str = "condition") -> None:
        """Wait for ``predicate`` (checked on every output and every 0.05 s); AssertionError on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
                self._cond.wait(min(left, 0.05))

    def wait_for_subscribers(self, timeout: float = 10.0) -> None:
        """Until the node's subscriptions and the test's see their publishers (discovery)."""
        pubs = (self.pub_color, self.pub_depth, self.pub_info)
        self.wait_until(lambda: all(p.get_subscription_count() > 0 for p in pubs)
                        and self.test_node.count_publishers(self.topic("label")) > 0, timeout, "discovery")

    def publish_camera_info(self, camera: dict, height: int, width: int) -> None:
        self.pub_info.publish(camera_info(camera, height, width))

    def publish_pair(self, bgr: np.ndarray, depth: np.ndarray, t_ns: int, *, color_encoding: str = "bgr8",
                     depth_encoding: Optional[str] = None) -> None:
        """Colour (bgr8, or rgb8 converted here) and depth (16UC1 for uint16 mm, 32FC1 for float m)."""
        color = bgr[..., ::-1] if color_encoding == "rgb8" else bgr
        depth_encoding = depth_encoding or ("16UC1" if depth.dtype == np.uint16 else "32FC1")
        self.pub_color.publish(stamp(raw_image(color, color_encoding), t_ns))
        self.pub_depth.publish(stamp(raw_image(depth, depth_encoding), t_ns))

    def labels(self) -> List[Image]:
        with self._cond:
            return list(self.received["label"])

    def label_at(self, t_ns: int) -> Optional[np.ndarray]:
        """The (H, W) uint16 label map published for the input stamped ``t_ns``, or None."""
        for msg in self.labels():
            if msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t_ns:
                return image_to_array(msg, {"mono16": (np.uint16, 1)}, "label")
        return None
