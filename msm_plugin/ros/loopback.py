"""An in-process ROS 2 graph around the node, for measuring it (bench/bench_deploy_ros.py) and
testing it: a private rclpy context (its own domain id, discovery on the loopback only), the
SegmentationNode, and a camera node that publishes RGB-D frames as a driver does and records
the node's outputs, spun by an executor thread.

    with LoopbackGraph(predictor, domain_id=42, namespace="/bench") as g:
        g.publish_camera_info(camera, h, w)
        g.publish_pair(bgr, depth_mm, t_ns)
        g.wait_until(lambda: g.label_at(t_ns) is not None)
"""
from __future__ import annotations

import os
import threading
import time
from typing import Callable, Dict, List, Optional

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from .images import image_to_array
from .node import SegmentationNode

__all__ = ["CAMERA_TOPICS", "LoopbackGraph", "make_frame", "camera_info", "raw_image", "stamp"]

CAMERA_TOPICS = {"color_topic": "/loopback_camera/color", "depth_topic": "/loopback_camera/depth",
                 "camera_info_topic": "/loopback_camera/camera_info"}
OUTPUTS = {"label": Image, "overlay": Image, "confidence": Image, "objects": String, "markers": MarkerArray}
COLOR_FRAME = "camera_color_optical_frame"


def make_frame(seed: int = 0, *, height: int = 120, width: int = 160):
    """A generated RGB-D tabletop frame: (bgr (H, W, 3) uint8, depth (H, W) uint16 mm, intrinsics dict)."""
    from msm_plugin.scenegen import tabletop_camera
    from msm_plugin.scenegen.raycast import render_view, sample_pose, sample_scene

    rng = np.random.default_rng(seed)
    scene = sample_scene(rng, num_objects=4)
    intr = tabletop_camera(height=height, width=width)
    view = render_view(scene, intr, sample_pose(rng, scene.focus, azimuth=scene.azimuth))
    return np.ascontiguousarray(view.rgb[..., ::-1]), view.depth_mm, intr.as_dict()


def camera_info(camera: dict, height: int, width: int, frame_id: str = COLOR_FRAME) -> CameraInfo:
    """A CameraInfo of intrinsics {"fx", "fy", "cx", "cy"} for a ``height`` x ``width`` image."""
    msg = CameraInfo()
    msg.header.frame_id = frame_id
    msg.height, msg.width = height, width
    msg.k = [float(camera["fx"]), 0.0, float(camera["cx"]), 0.0, float(camera["fy"]), float(camera["cy"]),
             0.0, 0.0, 1.0]
    return msg


def raw_image(array: np.ndarray, encoding: str) -> Image:
    """An Image of ``array``'s bytes labelled ``encoding`` (any, so also ones the node refuses)."""
    a = np.ascontiguousarray(array)
    return Image(height=a.shape[0], width=a.shape[1], encoding=encoding, is_bigendian=0, step=a.strides[0],
                 data=a.tobytes())


def stamp(msg, t_ns: int, frame_id: str = COLOR_FRAME):
    """``msg`` with its header's stamp set to ``t_ns`` nanoseconds and its frame_id."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(t_ns), 1_000_000_000)
    msg.header.frame_id = frame_id
    return msg


class LoopbackGraph:
    """The node (its parameters: ``params`` over the camera topics, reliable QoS, no stats
    lines) and a camera node, in a private context. Use as a context manager; the node's
    outputs collect in ``received`` (name -> messages) and ``arrived`` (their time.monotonic())."""

    def __init__(self, predictor, *, domain_id: int, namespace: str = "/msm_loopback", **params):
        """
        Args:
            predictor: for SegmentationNode (None: built from the parameters).
            domain_id: the ROS domain of the private context (0-101; one no other graph uses).
            namespace: the node's namespace (its outputs: ``<namespace>/msm_segmentation/...``).
            params: the node's parameters, over the defaults here.
        """
        self.predictor = predictor
        self.domain_id = int(domain_id)
        self.namespace = namespace
        self.params = {**CAMERA_TOPICS, "reliable": True, "stats_period": 0.0, **params}
        self.received: Dict[str, List] = {name: [] for name in OUTPUTS}
        self.arrived: Dict[str, List[float]] = {name: [] for name in OUTPUTS}
        self._cond = threading.Condition()

    def __enter__(self) -> "LoopbackGraph":
        self._env = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # read by rclpy.init
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.node = self.test_node = None
        try:
            self.node = SegmentationNode(
                predictor=self.predictor, context=self.context, namespace=self.namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in self.params.items()])
            self.test_node = Node("loopback_camera", context=self.context)
            pub = self.test_node.create_publisher
            self.pub_color = pub(Image, self.params["color_topic"], 10)
            self.pub_depth = pub(Image, self.params["depth_topic"], 10)
            self.pub_info = pub(CameraInfo, self.params["camera_info_topic"], 10)
            for name, kind in OUTPUTS.items():
                self.test_node.create_subscription(kind, self.topic(name), self._recorder(name), 10)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
            self.executor.add_node(self.test_node)
            self._spinner = threading.Thread(target=self._spin, daemon=True)
            self._spinner.start()
            self.wait_for_subscribers()
        except BaseException:
            for node in (self.node, self.test_node):
                if node is not None:
                    node.destroy_node()
            rclpy.try_shutdown(context=self.context)
            self._restore_env()
            raise
        return self

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except ExternalShutdownException:  # the context was shut down (a test of the node's shutdown)
            pass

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
        """Until the node's subscriptions and the camera node's see their publishers (discovery)."""
        pubs = (self.pub_color, self.pub_depth, self.pub_info)
        self.wait_until(lambda: all(p.get_subscription_count() > 0 for p in pubs)
                        and self.test_node.count_publishers(self.topic("label")) > 0, timeout, "discovery")

    def publish_camera_info(self, camera: dict, height: int, width: int, *, wait: bool = True) -> None:
        """Publish a camera_info; ``wait``: until the node holds it."""
        msg = camera_info(camera, height, width)
        self.pub_info.publish(msg)
        if wait:
            def held():
                info = self.node._camera_info
                return (info is not None and np.array_equal(np.asarray(info.k), np.asarray(msg.k), equal_nan=True)
                        and (info.width, info.height) == (width, height))

            self.wait_until(held, what="camera_info")

    def publish_pair(self, bgr: np.ndarray, depth: np.ndarray, t_ns: int, *, color_encoding: str = "bgr8",
                     depth_encoding: Optional[str] = None, depth_t_ns: Optional[int] = None,
                     depth_frame_id: str = COLOR_FRAME) -> None:
        """Colour (bgr8, or rgb8 converted here) stamped ``t_ns``, and depth (16UC1 for uint16
        mm, 32FC1 for float m) stamped ``depth_t_ns`` (default: ``t_ns``) in ``depth_frame_id``."""
        color = bgr[..., ::-1] if color_encoding == "rgb8" else bgr
        depth_encoding = depth_encoding or ("16UC1" if depth.dtype == np.uint16 else "32FC1")
        self.pub_color.publish(stamp(raw_image(color, color_encoding), t_ns))
        self.pub_depth.publish(stamp(raw_image(depth, depth_encoding), t_ns if depth_t_ns is None else depth_t_ns,
                                     depth_frame_id))

    def labels(self) -> List[Image]:
        with self._cond:
            return list(self.received["label"])

    def label_at(self, t_ns: int) -> Optional[np.ndarray]:
        """The (H, W) uint16 label map published for the input stamped ``t_ns``, or None."""
        for msg in self.labels():
            if msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t_ns:
                return image_to_array(msg, {"mono16": (np.uint16, 1)}, "label")
        return None
