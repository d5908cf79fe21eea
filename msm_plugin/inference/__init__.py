"""Inference on frames: a Predictor loads a config and its weights once and turns frames into
one result type (msm-segment, tools/score_frames.py, the ROS 2 node and the ONNX runner use it)."""
from .predictor import Prediction, Predictor, build_model

__all__ = ["Prediction", "Predictor", "build_model"]
