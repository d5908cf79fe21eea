"""OnnxRuntimeModel: an exported MSMFormer network (``export_onnx``) run by onnxruntime, with
MSMFormer's own preprocessing and post-processing in Python around it.

It takes and returns what MSMFormer does at inference (docs/CONTRACTS.md, "Model input" and
"Model output"), so the inference layer wraps it like any model:
``Predictor.from_model(OnnxRuntimeModel(onnx_file="model.onnx"), input_size=(240, 320))``.
"""
import os
from typing import Dict, List, Optional

import numpy as np
import torch

from msm_plugin.modeling.meta_arch import batch_instance_inference
from msm_plugin.structures import batch_inputs
from msm_plugin.utils.arrays import as_numpy
from msm_plugin.utils.errors import UserInputError

from .metadata import METADATA_KEY, OUTPUT_NAMES, OnnxMetadata
from .onnx_export import import_extra

__all__ = ["OnnxRuntimeModel"]


class OnnxRuntimeModel:
    """An ONNX file written by ``export_onnx`` (tools/export_onnx.py), run on the CPU.

    Per call: ``msm_plugin.structures.batch_inputs`` with the model's statistics and
    ``size_divisibility`` (read from the file), the graph in onnxruntime, then
    ``batch_instance_inference`` with the model's thresholds: the steps MSMFormer takes
    around its network, in the same code.

    The file's metadata is data (``OnnxMetadata``, checked field by field: a bad or older
    one is a UserInputError naming the file and the field); ``metadata.graph`` says which
    network it is ("first_stage" or "zoom_in"). Attributes ``score_threshold``, ``topk`` and
    ``overlap_threshold`` are read at every call. ``input_size``, ``build_table_refiner()``
    and ``build_edge_refiners()`` are the exported config's test-time stages, for the
    Predictor that wraps the runner (``build_onnxruntime_predictor``), built from their
    checked keyword values as msm_plugin's own classes.

    Args:
        onnx_file: the exported graph.
        num_threads: onnxruntime intra-op threads (None: onnxruntime's default, all cores).
        score_threshold: replaces the exported model's, when given.
    """

    def __init__(self, *, onnx_file: str, num_threads: Optional[int] = None, score_threshold: Optional[float] = None):
        ort = import_extra("onnxruntime")
        if not os.path.isfile(onnx_file):
            raise FileNotFoundError(f"ONNX file not found: {onnx_file!r}")
        options = ort.SessionOptions()
        if num_threads is not None:
            options.intra_op_num_threads = int(num_threads)
            options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(onnx_file, options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own error types (invalid protobuf, bad graph)
            raise UserInputError(f"{onnx_file}: onnxruntime cannot load it: {str(e).splitlines()[0]}") from e
        raw = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if raw is None:
            raise UserInputError(f"{onnx_file}: no {METADATA_KEY!r} metadata: not written by tools/export_onnx.py")
        meta = OnnxMetadata.from_json(raw, source=onnx_file)
        inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if inputs != list(meta.input_names) or not set(OUTPUT_NAMES) <= set(outputs):
            raise UserInputError(
                f"{onnx_file}: the graph's inputs {inputs} and outputs {outputs} are not those of its metadata "
                f"(input_format {meta.input_format!r}: {list(meta.input_names)}; {list(OUTPUT_NAMES)}): re-export it "
                "with tools/export_onnx.py")
        self.onnx_file = onnx_file
        self.metadata = meta
        self.graph: str = meta.graph
        self.input_format: str = meta.input_format
        self.input_names: List[str] = list(meta.input_names)
        self.pixel_mean = torch.tensor(meta.pixel_mean, dtype=torch.float32).view(3, 1, 1)
        self.pixel_std = torch.tensor(meta.pixel_std, dtype=torch.float32).view(3, 1, 1)
        self.size_divisibility: int = meta.size_divisibility
        self.score_threshold = float(meta.score_threshold if score_threshold is None else score_threshold)
        self.topk: int = meta.topk
        self.overlap_threshold: float = meta.overlap_threshold
        self.num_queries: int = meta.num_queries
        self.fixed_size = meta.fixed_size
        # the exported config's test-time stages, which run around this model (Predictor)
        self.input_size = meta.input_size

    def build_table_refiner(self):
        """The exported config's TableRefiner (msm_plugin.modeling.test_time), or None when it had none."""
        return self.metadata.build_stage("table_refiner")

    def build_edge_refiners(self):
        """(edge_refiner, final_edge_refiner): the exported config's EdgeRefiners, None where it had none."""
        return self.metadata.build_stage("edge_refiner"), self.metadata.build_stage("final_edge_refiner")

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    # the inference contract's module methods; there are no parameters to move or switch
    def eval(self) -> "OnnxRuntimeModel":
        return self

    def to(self, device) -> "OnnxRuntimeModel":
        if torch.device(device).type != "cpu":
            raise UserInputError(f"OnnxRuntimeModel runs on the CPU (onnxruntime's CPU provider), not {device!r}")
        return self

    def raw_outputs(self, batched_inputs: List[dict]) -> Dict[str, torch.Tensor]:
        """{"pred_logits" (B, Q, 3), "pred_masks" (B, Q, H', W')} of the padded batch, as
        ``MSMFormer.raw_outputs`` (without aux outputs)."""
        images, xyz, _ = self._preprocess(batched_inputs)
        return self._run(images, xyz)

    def __call__(self, batched_inputs: List[dict]) -> List[dict]:
        """Inference outputs (docs/CONTRACTS.md): per input, "instances", "label_map",
        "confidence" at its "height" x "width" (default: its own size)."""
        images, xyz, sizes = self._preprocess(batched_inputs)
        out = self._run(images, xyz)
        return batch_instance_inference(
            out["pred_logits"], out["pred_masks"], batched_inputs, padded=tuple(images.shape[-2:]),
            image_sizes=sizes, score_threshold=self.score_threshold, topk=self.topk,
            overlap_threshold=self.overlap_threshold,
        )

    def _preprocess(self, batched_inputs: List[dict]):
        batch = batch_inputs(
            batched_inputs, pixel_mean=self.pixel_mean, pixel_std=self.pixel_std,
            size_divisibility=self.size_divisibility, use_xyz=self.input_format == "rgbd",
            where="OnnxRuntimeModel",
        )
        padded = tuple(batch.images.shape[-2:])
        if self.fixed_size is not None and padded != self.fixed_size:
            raise UserInputError(
                f"OnnxRuntimeModel: {self.onnx_file} was exported for {self.fixed_size[0]}x{self.fixed_size[1]} "
                f"inputs (padded to {self.size_divisibility}), got {padded[0]}x{padded[1]}: resize the frames "
                f"(input size {self.fixed_size[0]} {self.fixed_size[1]}) or export with --dynamic"
            )
        return batch

    def _run(self, images: torch.Tensor, xyz: Optional[torch.Tensor]) -> Dict[str, torch.Tensor]:
        feeds = {"image": np.ascontiguousarray(as_numpy(images), dtype=np.float32)}
        if "xyz" in self.input_names:
            feeds["xyz"] = np.ascontiguousarray(as_numpy(xyz), dtype=np.float32)
        logits, masks = self.session.run(list(OUTPUT_NAMES), feeds)
        return {"pred_logits": torch.from_numpy(logits), "pred_masks": torch.from_numpy(masks)}
