"""The node tests' ROS 2 graph (msm_plugin.ros.loopback in a domain of this test process, on
the test camera's topics) and stand-in predictors whose answers the tests know exactly."""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from msm_plugin.ros.loopback import LoopbackGraph, camera_info, make_frame, raw_image, stamp  # noqa: F401

TOPICS = {"color_topic": "/test_camera/color", "depth_topic": "/test_camera/depth",
          "camera_info_topic": "/test_camera/camera_info"}
# a domain of its own per test process: parallel test runs on one machine do not see each other
# pytest-xdist workers (PYTEST_XDIST_WORKER = "gw0", "gw1", ...) get domains 25 apart
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
DOMAIN_ID = 50 + (_WORKER % 2) * 25 + os.getpid() % 25


class RosGraph(LoopbackGraph):
    """The node under test and a test camera node, in this process's domain."""

    def __init__(self, predictor, *, namespace: str = "/msm_test", **params):
        super().__init__(predictor, domain_id=DOMAIN_ID, namespace=namespace, **{**TOPICS, **params})


@dataclass
class FixedPrediction:
    """The fields of msm_plugin.inference.Prediction that the node reads."""

    label_map: np.ndarray
    scores: Dict[int, float]
    confidence: np.ndarray


class FixedPredictor:
    """Answers every frame with ``label_map`` (score 0.5 + id / 100 per id) and records the
    (bgr, xyz) it was given. ``fail``: exceptions to raise instead, one per call, first."""

    def __init__(self, label_map: np.ndarray, *, fail: Optional[List[BaseException]] = None):
        self.label_map = np.asarray(label_map, np.int64)
        self.fail = list(fail or [])
        self.calls: List[tuple] = []

    def predict(self, bgr: np.ndarray, xyz: np.ndarray) -> FixedPrediction:
        self.calls.append((bgr, xyz))
        if self.fail:
            raise self.fail.pop(0)
        ids = [int(i) for i in np.unique(self.label_map) if i > 0]
        return FixedPrediction(self.label_map.copy(), {i: 0.5 + i / 100 for i in ids},
                               np.full(self.label_map.shape, 0.75, np.float32))


class GatedPredictor(FixedPredictor):
    """A FixedPredictor whose predict waits for ``release`` (set) after setting ``started``:
    a frame held in flight."""

    def __init__(self, label_map: np.ndarray):
        super().__init__(label_map)
        self.started, self.release = threading.Event(), threading.Event()

    def predict(self, bgr, xyz):
        self.started.set()
        self.release.wait(30)
        return super().predict(bgr, xyz)
