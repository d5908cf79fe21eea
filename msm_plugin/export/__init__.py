"""Deployment of MSMFormer's network: export to ONNX and inference with onnxruntime (the
``onnx`` extra). The pre- and post-processing stay in Python, shared with MSMFormer; a file's
metadata is plain, checked data (``OnnxMetadata``), never code."""
from .first_stage import EXPORT_ATTENTION_IMPL, FirstStage, build_first_stage, load_export_model, load_first_stage
from .metadata import METADATA_KEY, SCHEMA_VERSION, OnnxMetadata, zoom_in_graph_name
from .onnx_export import (ONNX_OPSET, ONNX_OPSET_RANGE, check_export_size, check_opset, export_model_files,
                          export_onnx)
from .onnxruntime_model import OnnxRuntimeModel
from .onnxruntime_predictor import build_onnxruntime_predictor

__all__ = [
    "EXPORT_ATTENTION_IMPL", "FirstStage", "build_first_stage", "load_export_model", "load_first_stage",
    "METADATA_KEY", "SCHEMA_VERSION", "OnnxMetadata", "zoom_in_graph_name",
    "ONNX_OPSET", "ONNX_OPSET_RANGE", "check_export_size", "check_opset", "export_model_files", "export_onnx",
    "OnnxRuntimeModel", "build_onnxruntime_predictor",
]
