"""Inference on frames: a Predictor loads a config and its weights once and turns frames into
one result type (msm-segment, tools/score_frames.py, the ROS 2 node and the ONNX runner use it)."""
from .predictor import (INPUT_SIZE_RANGE, Prediction, Predictor, build_model, check_finite_weights, check_input_size,
                        check_score_threshold, zoom_in_refiner, zoom_in_rule)

__all__ = ["INPUT_SIZE_RANGE", "Prediction", "Predictor", "build_model", "check_finite_weights", "check_input_size",
           "check_score_threshold", "zoom_in_refiner", "zoom_in_rule"]
