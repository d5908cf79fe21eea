"""Deployment of MSMFormer's network: export to ONNX and inference with onnxruntime (the
``onnx`` extra). The pre- and post-processing stay in Python, shared with MSMFormer."""
from .first_stage import EXPORT_ATTENTION_IMPL, FirstStage, build_first_stage, load_first_stage
from .onnx_export import METADATA_KEY, ONNX_OPSET, export_onnx
from .onnxruntime_model import OnnxRuntimeModel
from .onnxruntime_predictor import build_onnxruntime_predictor

__all__ = [
    "EXPORT_ATTENTION_IMPL", "FirstStage", "build_first_stage", "load_first_stage",
    "METADATA_KEY", "ONNX_OPSET", "export_onnx", "OnnxRuntimeModel", "build_onnxruntime_predictor",
]
