"""Export of MSMFormer's network (``FirstStage``) to an ONNX file that onnxruntime runs.

The graph takes the preprocessed batch and returns the decoder's last prediction
(``FirstStage``); what a runner needs to preprocess and post-process like the model
(``FirstStage.settings()``, the exported size, the test-time stages' keyword values) is stored
in the file's metadata under ``METADATA_KEY``, as plain values (``OnnxMetadata``), so
``OnnxRuntimeModel(onnx_file=...)`` needs nothing else. ``export_model_files`` exports a
config's whole pipeline: the first stage, and beside it the zoom-in network's graph when the
config's model is a ZoomInRefiner.

Torch's TorchScript-based exporter (``torch.onnx.export(..., dynamo=False)``) is used: it
needs only the ``onnx`` package, where the newer torch.export-based one also needs
``onnxscript``.
"""
import io
import os
import warnings
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

from msm_plugin.structures import padded_size
from msm_plugin.utils.errors import UserFacingError, UserInputError
from msm_plugin.utils.file_io import atomic_write

from .first_stage import FirstStage, load_export_model
from .metadata import (GRAPH_KINDS, METADATA_KEY, OUTPUT_NAMES, SCHEMA_VERSION, STAGES, OnnxMetadata,
                       zoom_in_graph_name)

__all__ = ["METADATA_KEY", "ONNX_OPSET", "ONNX_OPSET_RANGE", "OUTPUT_NAMES", "check_export_size", "check_opset",
           "export_model_files", "export_onnx"]

ONNX_OPSET = 17  # grid_sample (the RGB model's deformable attention) needs >= 16


def _torch_opset_range() -> Tuple[int, int]:
    """The opsets this package's graphs export at: from 16 (grid_sample; einsum needs 12, the
    interpolations 11) to the highest torch's TorchScript exporter supports."""
    try:
        from torch.onnx import _constants
        high = int(getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", _constants.ONNX_MAX_OPSET))
    except (ImportError, AttributeError):  # a torch that moved its constants: the one this was written for
        high = 20
    return 16, high


ONNX_OPSET_RANGE = _torch_opset_range()
# a dynamic export is checked at another size: onnxruntime against torch, relative to the
# outputs' magnitude; a graph that kept the traced size is off by O(1), rounding by ~1e-6
DYNAMIC_CHECK_RTOL = 1e-3


def check_opset(opset, where: str = "export: opset") -> int:
    """``opset`` as an int; UserInputError naming ``where`` unless within ``ONNX_OPSET_RANGE``."""
    lo, hi = ONNX_OPSET_RANGE
    if isinstance(opset, bool) or not isinstance(opset, (int, np.integer)) or not lo <= int(opset) <= hi:
        raise UserInputError(f"{where} {opset}: must be an ONNX opset between {lo} and {hi} (torch "
                             f"{torch.__version__.split('+')[0]}'s exporter, and this model's operators; "
                             f"default {ONNX_OPSET})")
    return int(opset)


def check_export_size(height, width, where: str = "export: input size") -> Tuple[int, int]:
    """(height, width) as ints; UserInputError naming ``where`` unless each side is within
    msm_plugin.inference.INPUT_SIZE_RANGE and the frame within the image-size limit
    (msm_plugin.data.io.max_image_pixels)."""
    from msm_plugin.data.io import max_image_pixels
    from msm_plugin.inference import INPUT_SIZE_RANGE

    lo, hi = INPUT_SIZE_RANGE
    ok = all(not isinstance(s, bool) and isinstance(s, (int, np.integer)) and lo <= int(s) <= hi
             for s in (height, width))
    if not ok:
        raise UserInputError(f"{where} {height}x{width}: each side must be an integer between {lo} and {hi} pixels")
    if int(height) * int(width) > max_image_pixels():
        raise UserInputError(f"{where} {height}x{width}: more than the limit of {max_image_pixels():,} pixels per "
                             f"frame (MSM_MAX_IMAGE_PIXELS)")
    return int(height), int(width)


def import_extra(name: str):
    """Import onnx or onnxruntime, or say how to install them (the ``onnx`` extra)."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise UserFacingError(f"{name} is not installed: pip install -e \".[onnx]\" (onnx and onnxruntime)") from e


def _example_inputs(first_stage: FirstStage, size: Tuple[int, int], seed: int = 0) -> Tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    image = torch.randn((1, 3) + tuple(size), generator=g)
    if first_stage.input_format != "rgbd":
        return (image,)
    xyz = torch.rand((1, 3) + tuple(size), generator=g) * torch.tensor([0.4, 0.3, 1.0]).view(1, 3, 1, 1)
    return image, xyz


def _trace_to_onnx(first_stage: FirstStage, size: Tuple[int, int], *, dynamic: bool, opset: int) -> bytes:
    names = list(first_stage.input_names())
    axes = {0: "batch", 2: "height", 3: "width"} if dynamic else {0: "batch"}
    dynamic_axes = {n: axes for n in names}
    dynamic_axes.update({"pred_logits": {0: "batch"}, "pred_masks": {0: "batch", 2: "mask_height", 3: "mask_width"}
                         if dynamic else {0: "batch"}})
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        # the TorchScript exporter is deprecated in favour of the one needing onnxscript
        warnings.filterwarnings("ignore", message="You are using the legacy TorchScript-based ONNX export")
        warnings.filterwarnings("ignore", message="The feature will be removed", category=DeprecationWarning)
        # shape checks in the model's Python code; a dynamic export is checked at another size
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        try:
            torch.onnx.export(
                first_stage, _example_inputs(first_stage, size), buf, dynamo=False, input_names=names,
                output_names=list(OUTPUT_NAMES), opset_version=opset, dynamic_axes=dynamic_axes,
            )
        except torch.onnx.OnnxExporterError as e:  # an operator this opset lacks (its message dumps the graph)
            raise UserInputError(f"export: torch cannot export this model at opset {opset}: "
                                 f"{str(e).splitlines()[0][:300]} (default --opset {ONNX_OPSET})") from None
    return buf.getvalue()


def _check_dynamic(first_stage: FirstStage, graph: bytes, traced: Tuple[int, int]) -> None:
    """Run the graph at a size other than the traced one and compare with torch."""
    ort = import_extra("onnxruntime")
    d = first_stage.model.size_divisibility
    size = (2 * d, 3 * d) if tuple(traced) != (2 * d, 3 * d) else (3 * d, 2 * d)
    inputs = _example_inputs(first_stage, size, seed=1)
    options = ort.SessionOptions()
    options.log_severity_level = 4  # a failing run is reported below, not logged by onnxruntime
    session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])
    try:
        got = session.run(list(OUTPUT_NAMES), {n: t.numpy() for n, t in zip(first_stage.input_names(), inputs)})
    except Exception as e:  # onnxruntime raises its own error types
        got, failure = None, f"onnxruntime fails at {size[0]}x{size[1]}: {str(e).splitlines()[0]}"
    if got is not None:
        with torch.no_grad():
            expected = first_stage(*inputs)
        failure = None
        for name, a, b in zip(OUTPUT_NAMES, got, expected):
            b = b.numpy()
            scale = max(1.0, float(np.abs(b).max()))
            if a.shape != b.shape or float(np.abs(a - b).max()) > DYNAMIC_CHECK_RTOL * scale:
                failure = f"{name} differs from torch at {size[0]}x{size[1]}"
                break
    if failure:
        raise UserInputError(
            f"export: this model's graph keeps the traced input size ({failure}); "
            f"export it at a fixed size (without --dynamic)"
        )


def export_onnx(
    first_stage: FirstStage,
    output: str,
    *,
    height: int,
    width: int,
    dynamic: bool = False,
    test_time: Optional[dict] = None,
    opset: int = ONNX_OPSET,
    check_dynamic: bool = True,
    graph: str = "first_stage",
    zoom_in_onnx: Optional[str] = None,
) -> dict:
    """Write ``first_stage`` as an ONNX graph to ``output`` (atomically).

    Inputs "image" (B, 3, Hp, Wp) float32 normalised, and "xyz" (B, 3, Hp, Wp) float32
    metres for RGB-D models, with (Hp, Wp) = (height, width) padded up to the model's
    ``size_divisibility``; outputs "pred_logits" (B, Q, 3) and "pred_masks" (B, Q, Hp',
    Wp'). The batch size is free; the height and width are fixed at (Hp, Wp), or free with
    ``dynamic`` (the trace is then checked by onnxruntime at another size, and an export
    whose graph kept the traced size is refused).

    Args:
        first_stage: the network (``build_first_stage``).
        output: the .onnx path.
        height, width: the input size the graph is traced at (and fixed to, unless dynamic),
            each within msm_plugin.inference.INPUT_SIZE_RANGE.
        dynamic: free height and width.
        test_time: the config's test-time settings, stored for runners as plain values:
            ``{"input_size": (h, w) the frames are resized to, "table_refiner": TableRefiner
            keyword values, "edge_refiner" and "final_edge_refiner": EdgeRefiner keyword
            values, "zoom_in": ZoomInRefiner keyword values (the paste rule)}``, each None or
            absent when the config has none (``load_first_stage`` gives them).
        opset: ONNX opset, within ``ONNX_OPSET_RANGE``.
        check_dynamic: run the check of a dynamic export (costs a small forward pass).
        graph: "first_stage", or "zoom_in" for the network a ZoomInRefiner runs on the crops
            (its test_time has an input size only).
        zoom_in_onnx: with a "zoom_in" rule in ``test_time``: the file name of the zoom-in
            graph beside ``output`` (default ``zoom_in_graph_name(output)``).

    Returns:
        The metadata stored in the file under ``METADATA_KEY`` (``OnnxMetadata.to_dict()``).
    """
    onnx = import_extra("onnx")
    if graph not in GRAPH_KINDS:
        raise ValueError(f"export_onnx: graph must be one of {GRAPH_KINDS}, got {graph!r}")
    height, width = check_export_size(height, width)
    opset = check_opset(opset)
    size = padded_size([(height, width)], first_stage.model.size_divisibility)
    test_time = dict(test_time or {})
    rule = test_time.get("zoom_in")
    zoom_in = None if rule is None else {"onnx": zoom_in_onnx or zoom_in_graph_name(output), **rule}
    # checked before tracing, by the reader's own rules: an export writes only what loads
    meta = OnnxMetadata.from_dict({
        "schema_version": SCHEMA_VERSION, "graph": graph, **first_stage.settings(),
        # the (Hp, Wp) every input must have, or None (any multiple of size_divisibility)
        "fixed_size": None if dynamic else [int(s) for s in size],
        "input_size": None if test_time.get("input_size") is None else [int(s) for s in test_time["input_size"]],
        **{name: test_time.get(name) for name in STAGES}, "zoom_in": zoom_in,
    }, source="export")
    graph_bytes = _trace_to_onnx(first_stage, size, dynamic=dynamic, opset=opset)
    if dynamic and check_dynamic:
        _check_dynamic(first_stage, graph_bytes, size)
    proto = onnx.load_from_string(graph_bytes)
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, meta.to_json()
    what = "first stage" if graph == "first_stage" else "zoom-in network (run on crops)"
    proto.doc_string = f"MSMFormer {what} (msm_plugin); pre- and post-processing in msm_plugin"
    data = proto.SerializeToString()
    atomic_write(output, lambda fh: fh.write(data))
    return meta.to_dict()


def export_model_files(config_file: str, weights: Optional[str], output: str, *, height: Optional[int] = None,
                       width: Optional[int] = None, dynamic: bool = False, opset: int = ONNX_OPSET,
                       overrides: Sequence[str] = ()) -> List[Tuple[str, dict]]:
    """Export the pipeline a config describes (tools/export_onnx.py): its first stage to
    ``output`` at (height, width) (default: the config's input size), which also becomes the
    metadata's input size; and, when the config's model is a ZoomInRefiner, its zoom-in network
    to ``zoom_in_graph_name(output)`` beside it (at its crop size), which the first stage's
    metadata names with the paste rule. ``weights``: a checkpoint of the whole model, or None
    (the config's networks load their own). Returns [(path, metadata)], the zoom-in graph first
    (it is written first, so a first stage never names a graph that is not there)."""
    if (height is None) != (width is None):
        raise UserInputError("export: give both the height and the width, or neither")
    if height is not None:
        check_export_size(height, width)
    check_opset(opset)
    first, second, settings = load_export_model(config_file, weights, overrides=overrides)
    size = (height, width) if height is not None else settings["input_size"]
    if size is None:
        raise UserInputError(f"{config_file} names no input size: give --height and --width")
    test_time = dict(settings, input_size=[int(s) for s in size])
    written = []
    zoom_name = None
    if second is not None:
        zoom_name = zoom_in_graph_name(output)
        path = os.path.join(os.path.dirname(output), zoom_name)
        crop = int(settings["zoom_in"]["crop_size"])
        meta = export_onnx(second, path, height=crop, width=crop, dynamic=dynamic, opset=opset,
                           test_time={"input_size": [crop, crop]}, graph="zoom_in")
        written.append((path, meta))
    meta = export_onnx(first, output, height=size[0], width=size[1], dynamic=dynamic, test_time=test_time,
                       opset=opset, zoom_in_onnx=zoom_name)
    written.append((output, meta))
    return written
