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
``~/segment``: the latest pair, answered with the objects JSON. A pair the node cannot use
(no camera_info yet or a camera_info that does not fit the image, colour and depth of
different sizes, an unknown encoding, a frame over the image-size limit, depth that is not
metres or valid at under 1 % of the pixels: msm_plugin.data.frame_check.check_frame, as
msm-segment checks a frame), and any failure while one pair is handled, is logged once per
cause and skipped (in service mode: answered with the reason); the node goes on with the
next pair. Colour and depth that do not pair within ``slop`` are logged once, with their
stamp difference. Every parameter is checked at start-up: a misspelt name, a wrong type or
an invalid topic name ends msm-ros2 with one line.
"""
from __future__ import annotations

import difflib
import json
import math
import threading
import time
import warnings as warnings_module  # "warnings" names check_frame's list below
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Deque, Optional, Sequence

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidTopicNameException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from msm_plugin.data.camera import check_intrinsics
from msm_plugin.data.frame_check import FrameWarning, check_frame, new_warnings
from msm_plugin.data.io import MAX_PIXELS_ENV, max_image_pixels
from msm_plugin.utils.errors import UserFacingError, UserInputError, report_user_errors, sigterm_as_interrupt
from msm_plugin.utils.precision import PRECISIONS
from msm_plugin.utils.visualize import id_colors, overlay

from .images import BadInput, array_to_image, camera_info_intrinsics, color_to_bgr, depth_to_m
from .objects import object_summaries
from .pairing import LatestSlot, StampPairer

__all__ = ["SegmentationNode", "NodeStats", "init_ros", "main"]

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
TOPIC_PARAMETERS = ("color_topic", "depth_topic", "camera_info_topic")
# messages dropped unpaired, none paired since, before the node says why they do not pair
NEVER_PAIRED = 5
# msm-ros2 spins in steps of this many seconds, so that SIGINT / SIGTERM (Python's handlers)
# stop it within one step
SPIN_STEP = 0.2


@dataclass
class NodeStats:
    """Counts since the node started. Latencies, seconds: from a pair's completion (its later
    message received; in service mode, from the request) to its outputs published."""

    images: int = 0  # colour and depth messages received
    pairs: int = 0
    segmented: int = 0
    dropped: int = 0  # replaced in the queue of one by a newer pair before being segmented
    unpaired: int = 0  # colour or depth messages that found no partner within the slop
    max_behind: int = 0  # most pairs newer than a pair when it was taken for segmentation
    # cause -> pairs skipped: "no camera_info", "camera_info", "size", "size limit", "frame"
    # (check_frame), "<side> encoding <enc>", "<side> empty", "<side> layout", "failed <Error>"
    bad_input: Counter = field(default_factory=Counter)
    latencies: Deque[float] = field(default_factory=lambda: deque(maxlen=1000))  # the latest ones


@dataclass
class _Job:
    color: Image
    depth: Image
    camera_info: Optional[CameraInfo]
    received: float  # time.monotonic() when the pair was complete
    seq: int  # 1 for the first pair


class _ShuttingDown(Exception):
    """The node's context was shut down (SIGINT / SIGTERM) while a pair was being handled."""


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _typed(name: str, value: Any, default: Any) -> Any:
    """``value`` of parameter ``name`` as the type its ``default`` says (None: unset, where the
    default is a Parameter.Type); UserInputError naming it otherwise."""
    kind = default if isinstance(default, Parameter.Type) else None
    if kind is not None and value is None:
        return None
    if kind is Parameter.Type.INTEGER_ARRAY:
        if (isinstance(value, (str, bytes)) or not hasattr(value, "__len__")
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
            raise UserInputError(f"parameter {name} is {_shown(value)}; expected [H, W], two integers")
        return [int(v) for v in value]
    if kind is Parameter.Type.DOUBLE or isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            unit = " (seconds)" if name in ("slop", "stats_period") else ""
            raise UserInputError(f"parameter {name} is {_shown(value)}; expected a number{unit}")
        return float(value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise UserInputError(f"parameter {name} is {_shown(value)}; expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserInputError(f"parameter {name} is {_shown(value)}; expected an integer")
        return value
    if not isinstance(value, str):
        raise UserInputError(f"parameter {name} is {_shown(value)}; expected a string")
    return value


def _shown(value: Any) -> str:
    """A parameter value as the user wrote it (lists, arrays and tuples as a list)."""
    if hasattr(value, "__len__") and not isinstance(value, (str, bytes)):
        return repr(list(value))
    return repr(value)


def _topic_problem(topic: str) -> Optional[str]:
    """Why ``topic`` is not a valid ROS topic name (None when it is)."""
    try:
        validate_topic_name(topic)
    except InvalidTopicNameException as e:  # "Invalid topic name: <why>:\n  '<name>'\n  ^"
        why = str(e).splitlines()[0].split(": ", 1)[-1].rstrip(":")
        return why or "not a topic name"
    return None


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
        self._logged: set = set()  # causes of the problems logged (msm_plugin.data.frame_check.new_warnings)
        self._warned: set = set()  # causes of check_frame's warnings logged
        # since the last stats line: start, segmented, dropped, latencies, unpaired
        self._period = (time.monotonic(), 0, 0, [], 0)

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
        """The parameters, each checked (UserInputError naming the first bad one): types,
        values, topic names, and no parameter the node does not have."""
        params, dynamic = {}, ParameterDescriptor(dynamic_typing=True)  # types are checked here, in one line
        for name, default in PARAMETERS.items():
            value = self.declare_parameter(name, None if isinstance(default, Parameter.Type) else default,
                                           dynamic).value
            params[name] = _typed(name, value, default)
        # overrides of names not declared are ignored by rclpy: a misspelt name would be lost
        overrides = getattr(self, "_parameter_overrides", {}) or {}
        unknown = sorted(n for n in overrides if not self.has_parameter(n) and not n.startswith("qos_overrides."))
        if unknown:
            name = unknown[0]
            close = difflib.get_close_matches(name, PARAMETERS, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise UserInputError(f"parameter {name} is not a parameter of msm-ros2{hint}; its parameters: "
                                 f"{', '.join(PARAMETERS)}")
        for name in TOPIC_PARAMETERS:
            why = _topic_problem(params[name])
            if why:
                raise UserInputError(f"parameter {name} is {params[name]!r}: {why}; give a ROS topic name, e.g. "
                                     f"{PARAMETERS[name]}")
        if params["color_topic"] == params["depth_topic"]:
            raise UserInputError(f"parameters color_topic and depth_topic are both {params['color_topic']}: give the "
                                 "colour image's topic and its aligned depth image's")
        if params["mode"] not in MODES:
            raise UserInputError(f"parameter mode is {params['mode']!r}; expected one of {', '.join(MODES)}")
        for name in ("slop", "stats_period"):
            if not (math.isfinite(params[name]) and params[name] >= 0):
                raise UserInputError(f"parameter {name} is {params[name]}; it must be a finite number >= 0 seconds")
        if params["num_threads"] < 0:
            raise UserInputError(f"parameter num_threads is {params['num_threads']}; it must be >= 0 (0: the default)")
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
        self._camera_info = msg  # checked against each pair's image (its size is the pair's)

    def _on_image(self, side: str, msg: Image) -> None:
        with self._lock:
            self.stats.images += 1
            pair = self._pairer.add(side, stamp_ns(msg.header.stamp), msg)
            self.stats.unpaired = self._pairer.unpaired
            if pair is None:
                if self._pairer.misses >= NEVER_PAIRED:
                    self._log_unpaired()
                return
            self.stats.pairs += 1
            job = _Job(pair[0], pair[1], self._camera_info, time.monotonic(), self.stats.pairs)
            self._latest = job
            if self._worker is not None:
                self._slot.put(job)
                self.stats.dropped = self._slot.dropped

    def _log_unpaired(self) -> None:
        """Say once why colour and depth do not pair: no message on one side, or stamps too far apart."""
        p, gap = self.params, self._pairer.nearest_miss_ns
        if gap is None:  # the dropped messages never saw one of the other side
            silent, topic = (("depth", p["depth_topic"]) if self._pairer.miss_side == "color"
                             else ("colour", p["color_topic"]))
            self._log_once("unpaired", f"no {silent} image on {topic} while the other images arrive: nothing is "
                                       "segmented until both do (check the topic names and the driver)")
            return
        self._log_once("unpaired", (
            f"colour {p['color_topic']} and depth {p['depth_topic']} do not pair: the last {self._pairer.misses} "
            f"unpaired messages were at best {gap / 1e6:.1f} ms apart, more than slop ({p['slop'] * 1e3:g} ms); "
            "subscribe to the depth aligned to this colour image (one camera, one clock), or raise slop"))

    def _where(self) -> str:
        return f"the frame of {self.params['color_topic']} + {self.params['depth_topic']}"

    def _decode(self, job: _Job):
        """(bgr, xyz, warnings) of a pair, or BadInput. The sizes are checked from the messages'
        headers, before any pixel is converted."""
        p = self.params
        if job.camera_info is None:
            raise BadInput("no camera_info", f"no camera_info on {p['camera_info_topic']} yet: frames are skipped "
                                             "until one arrives")
        limit = max_image_pixels()
        for what, msg in (("colour", job.color), ("depth", job.depth)):
            h, w = int(msg.height), int(msg.width)
            if h * w > limit:
                topic = p["color_topic"] if what == "colour" else p["depth_topic"]
                raise BadInput("size limit", f"{what} {topic} is {w} x {h} = {h * w:,} pixels, over the limit of "
                                             f"{limit:,} ({MAX_PIXELS_ENV}); publish smaller images, or raise "
                                             f"{MAX_PIXELS_ENV} if the memory allows")
        ch, cw = int(job.color.height), int(job.color.width)
        dh, dw = int(job.depth.height), int(job.depth.width)
        if (ch, cw) != (dh, dw):
            raise BadInput("size", f"colour {p['color_topic']} is {cw}x{ch} but depth {p['depth_topic']} is {dw}x{dh}: "
                                   "subscribe to the depth aligned to the colour image")
        bgr = color_to_bgr(job.color)
        depth = depth_to_m(job.depth)
        try:
            camera = check_intrinsics(camera_info_intrinsics(job.camera_info),
                                      f"camera_info on {p['camera_info_topic']}", height=depth.shape[0],
                                      width=depth.shape[1])
        except UserFacingError as e:  # CameraError: K all zero or NaN, another image size, fx in millimetres
            raise BadInput("camera_info", str(e)) from None
        xyz = camera.backproject(depth)
        try:
            warnings = check_frame(bgr, xyz, where=self._where())
        except UserFacingError as e:  # depth that is not metres, valid at under 1 %, ...
            raise BadInput("frame", str(e)) from None
        return bgr, xyz, warnings

    def _log_once(self, cause: str, text: str) -> None:
        """Log ``text`` as a warning unless one of its cause (the text without its numbers) was."""
        if new_warnings([f"{cause}: {text}"], self._logged):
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
            except Exception as e:  # noqa: BLE001 - the worker outlives any pair
                self._log_once(f"worker {type(e).__name__}", f"the segmentation thread caught {type(e).__name__}: {e}")

    def segment(self, job: _Job, *, since: Optional[float] = None) -> Optional[str]:
        """Segment one pair and publish its outputs; returns the objects JSON (None when the
        node was shut down meanwhile: nothing is published then). A pair that cannot be
        segmented, or whose handling fails in any way, raises BadInput (counted in
        stats.bad_input, logged once per cause). ``since``: the time.monotonic() its latency
        counts from (default: the pair's completion)."""
        try:
            try:
                bgr, xyz, warnings = self._decode(job)
                for text in new_warnings(warnings, self._warned):
                    self.get_logger().warning(f"{text} (logged once)")
                with warnings_module.catch_warnings():
                    warnings_module.simplefilter("ignore", FrameWarning)  # the Predictor's copies of the lines above
                    pred = self.predictor.predict(bgr, xyz)
                for note in getattr(pred, "notes", None) or ():  # a stage found no plane, or dropped most objects
                    if new_warnings([f"note {note['stage']} {note['reason']}"], self._warned):
                        self.get_logger().warning(f"{note['message']} (logged once per cause)")
                text = self._publish(job, bgr, xyz, pred)
            except (BadInput, _ShuttingDown):
                raise
            except UserFacingError as e:  # the predictor's own check of the frame
                raise BadInput("frame", str(e)) from None
            except Exception as e:  # noqa: BLE001 - a bug, a CUDA error, a model that fails: say what, go on
                if self._closing or not self._context_ok():
                    raise _ShuttingDown() from None
                raise BadInput(f"failed {type(e).__name__}",
                               f"handling the pair of {stamp_ns(job.color.header.stamp) / 1e9:.3f} s failed: "
                               f"{type(e).__name__}: {e}") from e
        except BadInput as e:
            with self._lock:
                self.stats.bad_input[e.cause] += 1
            self._log_once(e.cause, str(e))
            raise
        except _ShuttingDown:
            return None
        latency = time.monotonic() - (job.received if since is None else since)
        with self._lock:
            self.stats.segmented += 1
            self.stats.latencies.append(latency)
            self._period[3].append(latency)
        return text

    def _context_ok(self) -> bool:
        """Whether the node's context is still valid. Not rclpy's Context.ok(): it takes the lock
        that a shutdown in progress holds while it destroys the node, which waits for this thread."""
        try:
            return bool(self.context.handle.ok())
        except Exception:  # noqa: BLE001 - a context already destroyed
            return False

    def _send(self, publisher, msg) -> None:
        """Publish, unless the node is shutting down (destroy_node called, or its context shut
        down by a signal handler): _ShuttingDown then."""
        if self._closing:
            raise _ShuttingDown()
        try:
            publisher.publish(msg)
        except Exception:
            if self._closing or not self._context_ok():
                raise _ShuttingDown() from None
            raise

    def _publish(self, job: _Job, bgr: np.ndarray, xyz: np.ndarray, pred) -> str:
        header = job.color.header
        label = np.asarray(pred.label_map)
        if label.shape != bgr.shape[:2]:
            raise ValueError(f"the model's label map is {label.shape[1]}x{label.shape[0]}, not the frame's "
                             f"{bgr.shape[1]}x{bgr.shape[0]}")
        objects = object_summaries(label, pred.scores, xyz)
        text = json.dumps({"header": {"stamp": {"sec": int(header.stamp.sec), "nanosec": int(header.stamp.nanosec)},
                                      "frame_id": header.frame_id},
                           "objects": objects})
        outputs = [(self._pub_label, array_to_image(label.astype(np.uint16), "mono16", header)),
                   (self._pub_overlay, array_to_image(overlay(label, bgr), "bgr8", header)),
                   (self._pub_confidence, array_to_image(np.asarray(pred.confidence, np.float32), "32FC1", header)),
                   (self._pub_objects, String(data=text))]
        if self._pub_markers is not None:
            outputs.append((self._pub_markers, centroid_markers(objects, header)))
        for publisher, msg in outputs:  # every output built before the first goes out
            self._send(publisher, msg)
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
            text = self.segment(job, since=time.monotonic())
            response.success = text is not None
            response.message = text if text is not None else "the node is shutting down"
        except BadInput as e:
            response.message, response.success = f"the latest pair could not be segmented: {e}", False
        except Exception as e:  # noqa: BLE001 - the caller gets an answer, the node goes on
            response.success = False
            response.message = f"the latest pair could not be segmented: {type(e).__name__}: {e}"
        return response

    def _log_stats(self) -> None:
        with self._lock:
            s, now = self.stats, time.monotonic()
            t0, seg0, drop0, lat, unpaired0 = self._period
            self._period = (now, s.segmented, s.dropped, [], s.unpaired)
        if not lat and s.dropped == drop0 and s.unpaired == unpaired0:
            return
        line = (f"{s.segmented - seg0} frame(s) in {now - t0:.1f} s, {s.dropped - drop0} dropped (replaced by a newer "
                f"pair while waiting), {s.unpaired - unpaired0} unpaired")
        if lat:
            lat_ms = np.asarray(lat) * 1e3
            line += f"; latency {lat_ms.mean():.0f} ms mean, {lat_ms.max():.0f} ms max"
        self.get_logger().info(f"{line}; in all {s.segmented} segmented, {s.dropped} dropped, {s.unpaired} unpaired, "
                               f"{sum(s.bad_input.values())} refused")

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


def init_ros(args: Sequence[str]) -> None:
    """rclpy.init with the command line ``args``, without rclpy's signal handlers (msm-ros2
    handles SIGINT and SIGTERM itself); UserInputError (one line) for ROS arguments that rcl
    cannot parse (``-p slop`` without a value, a missing --params-file)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=list(args), signal_handler_options=SignalHandlerOptions.NO)
    except rclpy_implementation.RCLError as e:
        # "failed to initialize rcl: <what>. Error: <why>, at <source>:<line>, at ..."
        text = str(e).split("failed to initialize rcl: ", 1)[-1]
        what, _, why = text.partition(". Error: ")
        why = why.split(", at /", 1)[0].strip()
        raise UserInputError(f"the ROS arguments cannot be used: {what}" + (f" ({why})" if why else "")
                             + "; give parameters as -p name:=value, a file as --params-file FILE") from None


def main(argv: Optional[Sequence[str]] = None) -> int:
    """The msm-ros2 console script: ROS arguments after --ros-args (parameters, remappings).

    SIGINT or SIGTERM while it runs stop it with exit status 0: a frame in flight is finished
    but not published, then the node and rclpy shut down. (rclpy's own handlers shut the
    context down from another thread at any moment, and were seen to lose a signal: Python's
    handlers, between spin steps of SPIN_STEP seconds, do neither.) During start-up (the model
    loading) they stop it as the other tools: ``msm-ros2: interrupted``, status 130 / 143."""
    import sys

    with report_user_errors("msm-ros2"):
        init_ros(sys.argv if argv is None else ["msm-ros2", *argv])
    node = None
    try:
        with sigterm_as_interrupt():
            with report_user_errors("msm-ros2"):
                node = SegmentationNode()
            spin_until_stopped(node)
    finally:
        if node is not None:
            node.destroy_node()  # waits for the frame in flight, which publishes nothing
        rclpy.try_shutdown()
    return 0


def spin_until_stopped(node: Node) -> None:
    """Spin ``node`` until Ctrl-C (KeyboardInterrupt, also SIGTERM in sigterm_as_interrupt) or
    until its context is shut down, in steps of SPIN_STEP seconds."""
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok():
            executor.spin_once(timeout_sec=SPIN_STEP)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown(timeout_sec=0)


if __name__ == "__main__":
    raise SystemExit(main())
