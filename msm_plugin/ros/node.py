"""msm-ros2: the segmentation node.

    msm-ros2 --ros-args -p device:=cpu                      # a RealSense driver's topics
    msm-ros2 --ros-args -p color_topic:=/head_camera/rgb/image_raw \\
        -p depth_topic:=/head_camera/depth_registered/image_raw -p camera_info_topic:=/head_camera/rgb/camera_info
    msm-ros2 --ros-args --params-file msm_ros2.yaml -r __ns:=/perception
    msm-ros2 --ros-args -p backend:=onnxruntime -p onnx:=model.onnx [-p zoom_in_onnx:=zoom.onnx]   # graphs from tools/export_onnx.py

It subscribes to a colour image (bgr8/rgb8), the depth image aligned to it (16UC1 millimetres
or 32FC1 metres) and the colour camera_info, pairs colour and depth by stamp (within
``slop``), segments each pair with msm_plugin.inference.Predictor (the model msm-segment
uses, with the same defaults; ``backend`` onnxruntime: msm-segment's ``--backend
onnxruntime`` predictor) and publishes, with the colour image's header:

    ~/label       sensor_msgs/Image mono16: 0 background, 1..N objects
    ~/overlay     sensor_msgs/Image bgr8: the objects' colours and contours over the image
    ~/confidence  sensor_msgs/Image 32FC1: the model's per-pixel confidence
    ~/objects     std_msgs/String JSON: {"header": {...}, "objects": [{"id", "score", "bbox"
                  [x, y, w, h], "area", "centroid" [x, y, z] metres in the camera frame or null}]}
    ~/markers     visualization_msgs/MarkerArray: a sphere at each centroid (``markers``)

``mode`` "topic" segments every pair: a pair that arrives while one is being segmented waits
in a queue of one, replacing any older one (counted as dropped), so the outputs are never
more than one frame behind. ``mode`` "service" segments only on a std_srvs/Trigger call of
``~/segment``: the latest pair, answered with the objects JSON. Input the node cannot use
(colour and depth of different sizes, an unknown encoding, no camera_info yet, a depth image
without any valid pixel) is logged once per cause and skipped.
"""
from __future__ import annotations

import json
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Deque, Optional, Sequence

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from msm_plugin.data.camera import check_intrinsics
from msm_plugin.data.io import DataFileError
from msm_plugin.data.transforms import depth_to_xyz
from msm_plugin.utils.errors import UserInputError, report_user_errors
from msm_plugin.utils.precision import PRECISIONS
from msm_plugin.utils.visualize import id_colors, overlay

from .images import BadInput, array_to_image, camera_info_intrinsics, color_to_bgr, depth_to_m
from .objects import object_summaries
from .pairing import LatestSlot, StampPairer

__all__ = ["SegmentationNode", "NodeStats", "main"]

MODES = ("topic", "service")
BACKENDS = ("torch", "onnxruntime")

# name -> default; a type (no default) means "unset: the model's config decides"
PARAMETERS = {
    "color_topic": "/camera/color/image_raw",
    "depth_topic": "/camera/aligned_depth_to_color/image_raw",
    "camera_info_topic": "/camera/color/camera_info",
    "slop": 0.02,  # seconds between the stamps of a colour and a depth image of one pair
    "mode": "topic",
    "config_file": "",  # "": the shipped model (as msm-segment)
    "weights": "",
    "device": "cpu",
    "precision": "",  # "": the config's (fp32); fp32, bf16 or auto (bf16 where the CPU / GPU has it natively)
    "backend": "torch",  # or "onnxruntime": the graph in ``onnx`` (tools/export_onnx.py), on the CPU
    "onnx": "",
    "zoom_in_onnx": "",  # with backend onnxruntime: the zoom-in graph, when not beside onnx (NAME.zoom_in.onnx)
    "score_threshold": Parameter.Type.DOUBLE,
    "input_size": Parameter.Type.INTEGER_ARRAY,  # [H, W]
    "table_refine": True,  # refine the masks with the table plane where the config says so
    "zoom_in": True,  # the shipped model's zoom-in network (False: leave it out; as msm-segment --no-zoom-in)
    "zoom_in_config_file": "",
    "zoom_in_weights": "",
    "markers": True,
    "reliable": False,  # subscribe reliably (default: best effort, which any driver's QoS matches)
    "num_threads": 0,  # torch (and onnxruntime) CPU threads (0: their default)
    "stats_period": 10.0,  # seconds between the latency / drop-count log lines (0: none)
}


@dataclass
class NodeStats:
    """Counts since the node started. Latencies, seconds: from a pair's completion (its later
    message received; in service mode, from the request) to its outputs published."""

    pairs: int = 0
    segmented: int = 0
    dropped: int = 0  # replaced in the queue of one by a newer pair before being segmented
    unpaired: int = 0  # colour or depth messages that found no partner within the slop
    max_behind: int = 0  # most pairs newer than a pair when it was taken for segmentation
    bad_input: Counter = field(default_factory=Counter)  # cause -> pairs skipped
    latencies: Deque[float] = field(default_factory=lambda: deque(maxlen=1000))  # the latest ones


@dataclass
class _Job:
    color: Image
    depth: Image
    camera_info: Optional[CameraInfo]
    received: float  # time.monotonic() when the pair was complete
    seq: int  # 1 for the first pair


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def build_predictor(params: dict):
    """The Predictor the node's parameters describe (checked by the node), as msm-segment builds it."""
    from msm_plugin.inference import Predictor

    size = params["input_size"]
    if params["backend"] == "onnxruntime":
        from msm_plugin.export import build_onnxruntime_predictor

        return build_onnxruntime_predictor(params["onnx"], score_threshold=params["score_threshold"],
                                           input_size=tuple(size) if size else None,
                                           table_refine=params["table_refine"],
                                           num_threads=params["num_threads"] or None,
                                           zoom_in_onnx=params["zoom_in_onnx"] or None,
                                           zoom_in=params["zoom_in"])
    return Predictor(params["config_file"] or None, params["weights"] or None, device=params["device"],
                     score_threshold=params["score_threshold"], input_size=tuple(size) if size else None,
                     table_refine=None if params["table_refine"] else False,
                     zoom_in_config_file=params["zoom_in_config_file"] or None,
                     zoom_in_weights=params["zoom_in_weights"] or None,
                     zoom_in=None if params["zoom_in"] else False, precision=params["precision"] or None)


def check_backend(params: dict) -> None:
    """UserInputError for a ``backend`` / ``onnx`` / ``zoom_in_onnx`` that does not fit the other parameters."""
    backend = params["backend"]
    if backend not in BACKENDS:
        raise UserInputError(f"parameter backend is {backend!r}; expected one of {', '.join(BACKENDS)}")
    if backend == "torch":
        for name in ("onnx", "zoom_in_onnx"):
            if params[name]:
                raise UserInputError(f"parameter {name} needs backend:=onnxruntime")
        return
    if not params["onnx"]:
        raise UserInputError("parameter backend is 'onnxruntime' but onnx is empty: give onnx:=model.onnx "
                             "(a graph from tools/export_onnx.py)")
    for name in ("config_file", "weights", "zoom_in_config_file", "zoom_in_weights", "precision"):
        if params.get(name):
            raise UserInputError(f"parameter {name} does not apply to backend onnxruntime (the graph is the model)")
    if params["device"] != "cpu":
        raise UserInputError(f"parameter device is {params['device']!r} but backend onnxruntime runs on the CPU: "
                             "leave device at cpu")


class SegmentationNode(Node):
    """Segments paired colour + aligned depth images; see the module docstring for topics,
    parameters and behaviour."""

    def __init__(self, *, predictor: Any = None, node_name: str = "msm_segmentation", **node_kwargs):
        """
        Args:
            predictor: a msm_plugin.inference.Predictor (or anything with its ``predict(bgr,
                xyz)``); None builds one from the node's parameters (config_file, weights,
                device, backend, onnx, zoom_in_onnx, score_threshold, input_size, table_refine,
                zoom_in_*).
            node_name: the node's name (its outputs are ``/<namespace>/<node_name>/...``).
            node_kwargs: for rclpy.node.Node: context, namespace, parameter_overrides, cli_args.
        """
        self._slot, self._worker, self._closing = LatestSlot(), None, False  # destroy_node needs them
        super().__init__(node_name, **node_kwargs)
        self.params = self._declare_parameters()
        p = self.params
        if p["num_threads"] > 0:
            import torch

            torch.set_num_threads(p["num_threads"])
        self.predictor = predictor if predictor is not None else build_predictor(p)
        self.stats = NodeStats()
        self._pairer = StampPairer(slop=p["slop"])
        self._lock = threading.Lock()  # the pairer, the latest pair and the stats
        self._camera_info: Optional[CameraInfo] = None
        self._latest: Optional[_Job] = None
        self._logged: set = set()
        self._period = (time.monotonic(), 0, 0, [])  # since the last stats line: start, segmented, dropped, latencies

        qos = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE if p["reliable"] else ReliabilityPolicy.BEST_EFFORT)
        self.create_subscription(Image, p["color_topic"], lambda m: self._on_image("color", m), qos)
        self.create_subscription(Image, p["depth_topic"], lambda m: self._on_image("depth", m), qos)
        self.create_subscription(CameraInfo, p["camera_info_topic"], self._on_camera_info, qos)
        self._pub_label = self.create_publisher(Image, "~/label", 5)
        self._pub_overlay = self.create_publisher(Image, "~/overlay", 5)
        self._pub_confidence = self.create_publisher(Image, "~/confidence", 5)
        self._pub_objects = self.create_publisher(String, "~/objects", 5)
        self._pub_markers = self.create_publisher(MarkerArray, "~/markers", 5) if p["markers"] else None

        if p["mode"] == "service":
            self.create_service(Trigger, "~/segment", self._on_trigger)
        else:
            self._worker = threading.Thread(target=self._run, name="msm_segmentation", daemon=True)
            self._worker.start()
        if p["stats_period"] > 0:
            self.create_timer(p["stats_period"], self._log_stats)
        self.get_logger().info(
            f"segmenting {p['color_topic']} + {p['depth_topic']} ({p['camera_info_topic']}) in {p['mode']} mode; "
            f"outputs under {self.resolve_topic_name('~')}")

    # ------------------------------------------------------------------ setup
    def _declare_parameters(self) -> dict:
        params = {}
        for name, default in PARAMETERS.items():
            params[name] = self.declare_parameter(name, default).value
        if params["mode"] not in MODES:
            raise UserInputError(f"parameter mode is {params['mode']!r}; expected one of {', '.join(MODES)}")
        if params["slop"] < 0:
            raise UserInputError(f"parameter slop is {params['slop']}; it must be >= 0 seconds")
        size = params["input_size"]
        if size is not None and (len(size) != 2 or min(size) <= 0):
            raise UserInputError(f"parameter input_size is {list(size)}; expected [H, W] of positive integers")
        if params["device"] not in ("cpu", "cuda"):
            raise UserInputError(f"parameter device is {params['device']!r}; expected cpu or cuda")
        if params["precision"] not in ("",) + PRECISIONS:
            raise UserInputError(f"parameter precision is {params['precision']!r}; expected {', '.join(PRECISIONS)}")
        check_backend(params)
        return params

    # ------------------------------------------------------------------ inputs
    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._camera_info = msg

    def _on_image(self, side: str, msg: Image) -> None:
        with self._lock:
            pair = self._pairer.add(side, stamp_ns(msg.header.stamp), msg)
            self.stats.unpaired = self._pairer.unpaired
            if pair is None:
                return
            self.stats.pairs += 1
            job = _Job(pair[0], pair[1], self._camera_info, time.monotonic(), self.stats.pairs)
            self._latest = job
            if self._worker is not None:
                self._slot.put(job)
                self.stats.dropped = self._slot.dropped

    def _decode(self, job: _Job):
        """(bgr, xyz) of a pair, or BadInput."""
        p = self.params
        if job.camera_info is None:
            raise BadInput("no camera_info", f"no camera_info on {p['camera_info_topic']} yet: frames are skipped "
                                             "until one arrives")
        bgr = color_to_bgr(job.color)
        depth = depth_to_m(job.depth)
        if bgr.shape[:2] != depth.shape:
            raise BadInput("size", f"colour {p['color_topic']} is {bgr.shape[1]}x{bgr.shape[0]} but depth "
                                   f"{p['depth_topic']} is {depth.shape[1]}x{depth.shape[0]}: subscribe to the depth "
                                   "aligned to the colour image")
        camera = camera_info_intrinsics(job.camera_info)
        try:
            check_intrinsics(camera, f"camera_info on {p['camera_info_topic']}", height=depth.shape[0],
                             width=depth.shape[1])
        except DataFileError as e:
            raise BadInput("camera_info", str(e)) from None
        if not (depth > 0).any():
            raise BadInput("empty depth", f"depth {p['depth_topic']} has no valid pixel (all 0 or NaN): an RGB-D model "
                                          "has nothing to go on")
        return bgr, depth_to_xyz(depth, camera)

    def _log_once(self, cause: str, text: str) -> None:
        if cause not in self._logged:
            self._logged.add(cause)
            self.get_logger().warning(f"{text} (logged once; the node keeps running)")

    # ------------------------------------------------------------------ segmentation
    def _run(self) -> None:
        while not self._closing:
            job = self._slot.get(timeout=0.5)
            if job is None:
                continue
            with self._lock:
                self.stats.max_behind = max(self.stats.max_behind, self.stats.pairs - job.seq)
            try:
                self.segment(job)
            except BadInput:
                pass  # counted and logged

    def segment(self, job: _Job, *, since: Optional[float] = None) -> str:
        """Segment one pair and publish its outputs; returns the objects JSON. A pair that
        cannot be segmented raises BadInput (counted in stats.bad_input, logged once per cause).
        ``since``: the time.monotonic() its latency counts from (default: the pair's completion)."""
        try:
            bgr, xyz = self._decode(job)
            try:
                pred = self.predictor.predict(bgr, xyz)
            except Exception as e:  # the node keeps running; a bug or a CUDA error says what
                raise BadInput(f"failed {type(e).__name__}", f"segmentation failed: {type(e).__name__}: {e}") from e
        except BadInput as e:
            with self._lock:
                self.stats.bad_input[e.cause] += 1
            self._log_once(e.cause, str(e))
            raise
        text = self._publish(job, bgr, xyz, pred)
        latency = time.monotonic() - (job.received if since is None else since)
        with self._lock:
            self.stats.segmented += 1
            self.stats.latencies.append(latency)
            self._period[3].append(latency)
        return text

    def _publish(self, job: _Job, bgr: np.ndarray, xyz: np.ndarray, pred) -> str:
        header = job.color.header
        label = np.asarray(pred.label_map)
        self._pub_label.publish(array_to_image(label.astype(np.uint16), "mono16", header))
        self._pub_overlay.publish(array_to_image(overlay(label, bgr), "bgr8", header))
        self._pub_confidence.publish(array_to_image(np.asarray(pred.confidence, np.float32), "32FC1", header))
        objects = object_summaries(label, pred.scores, xyz)
        text = json.dumps({"header": {"stamp": {"sec": int(header.stamp.sec), "nanosec": int(header.stamp.nanosec)},
                                      "frame_id": header.frame_id},
                           "objects": objects})
        self._pub_objects.publish(String(data=text))
        if self._pub_markers is not None:
            self._pub_markers.publish(centroid_markers(objects, header))
        return text

    def _on_trigger(self, request, response):
        with self._lock:
            job = self._latest
        if job is None:
            response.success = False
            response.message = (f"no colour + depth pair received yet on {self.params['color_topic']} and "
                                f"{self.params['depth_topic']}")
            return response
        try:
            response.message, response.success = self.segment(job, since=time.monotonic()), True
        except BadInput as e:
            response.message, response.success = f"the latest pair could not be segmented: {e}", False
        return response

    def _log_stats(self) -> None:
        with self._lock:
            s, now = self.stats, time.monotonic()
            t0, seg0, drop0, lat = self._period
            self._period = (now, s.segmented, s.dropped, [])
        if not lat and s.dropped == drop0:
            return
        line = (f"{s.segmented - seg0} frame(s) in {now - t0:.1f} s, {s.dropped - drop0} dropped (replaced by a newer "
                "pair while waiting)")
        if lat:
            lat_ms = np.asarray(lat) * 1e3
            line += f"; latency {lat_ms.mean():.0f} ms mean, {lat_ms.max():.0f} ms max"
        self.get_logger().info(f"{line}; in all {s.segmented} segmented, {s.dropped} dropped")

    def destroy_node(self) -> None:
        """Stop the segmentation thread (after the frame in progress), then the node."""
        self._closing = True
        self._slot.close()
        if self._worker is not None:
            self._worker.join()
        super().destroy_node()


def centroid_markers(objects: Sequence[dict], header) -> MarkerArray:
    """A DELETEALL marker, then a 3 cm sphere at each object's centroid, coloured as the overlay."""
    markers = MarkerArray()
    clear = Marker()
    clear.header = header
    clear.action = Marker.DELETEALL
    markers.markers.append(clear)
    colors = id_colors(max([o["id"] for o in objects], default=0))
    for o in objects:
        if o["centroid"] is None:
            continue
        m = Marker()
        m.header = header
        m.ns, m.id, m.type, m.action = "msm_objects", o["id"], Marker.SPHERE, Marker.ADD
        m.pose.position.x, m.pose.position.y, m.pose.position.z = o["centroid"]
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 0.03
        b, g, r = (float(c) / 255.0 for c in colors[o["id"]])
        m.color.r, m.color.g, m.color.b, m.color.a = r, g, b, 1.0
        markers.markers.append(m)
    return markers


def main(argv: Optional[Sequence[str]] = None) -> int:
    """The msm-ros2 console script: ROS arguments after --ros-args (parameters, remappings)."""
    import sys

    rclpy.init(args=list(sys.argv if argv is None else ["msm-ros2", *argv]))
    node = None
    try:
        with report_user_errors("msm-ros2"):
            node = SegmentationNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
