"""Export of MSMFormer's network (``FirstStage``) to an ONNX file that onnxruntime runs.

The graph takes the preprocessed batch and returns the decoder's last prediction
(``FirstStage``); what a runner needs to preprocess and post-process like the model
(``FirstStage.settings()``, the exported size) is stored in the file's metadata under
``METADATA_KEY``, so ``OnnxRuntimeModel(onnx_file=...)`` needs nothing else.

Torch's TorchScript-based exporter (``torch.onnx.export(..., dynamo=False)``) is used: it
needs only the ``onnx`` package, where the newer torch.export-based one also needs
``onnxscript``.
"""
import io
import json
import warnings
from typing import Optional, Tuple

import numpy as np
import torch

from msm_plugin.structures import padded_size
from msm_plugin.utils.errors import UserFacingError, UserInputError
from msm_plugin.utils.file_io import atomic_write

from .first_stage import FirstStage

__all__ = ["METADATA_KEY", "ONNX_OPSET", "OUTPUT_NAMES", "export_onnx"]

ONNX_OPSET = 17  # grid_sample (the RGB model's deformable attention) needs >= 16
OUTPUT_NAMES = ("pred_logits", "pred_masks")
METADATA_KEY = "msm_plugin"
# a dynamic export is checked at another size: onnxruntime against torch, relative to the
# outputs' magnitude; a graph that kept the traced size is off by O(1), rounding by ~1e-6
DYNAMIC_CHECK_RTOL = 1e-3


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
        torch.onnx.export(
            first_stage, _example_inputs(first_stage, size), buf, dynamo=False, input_names=names,
            output_names=list(OUTPUT_NAMES), opset_version=opset, dynamic_axes=dynamic_axes,
        )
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
        height, width: the input size the graph is traced at (and fixed to, unless dynamic).
        dynamic: free height and width.
        test_time: the config's test-time settings, stored for runners:
            ``{"input_size": (h, w) the frames are resized to, "table_refiner": a
            TableRefiner config dict, "edge_refiner" and "final_edge_refiner": EdgeRefiner
            config dicts}``, each None or absent when the config has none
            (``load_first_stage`` gives them).
        opset: ONNX opset.
        check_dynamic: run the check of a dynamic export (costs a small forward pass).

    Returns:
        The metadata stored in the file under ``METADATA_KEY``.
    """
    onnx = import_extra("onnx")
    if int(height) < 1 or int(width) < 1:
        raise UserInputError(f"export: height and width must be positive, got {height}x{width}")
    size = padded_size([(int(height), int(width))], first_stage.model.size_divisibility)
    graph = _trace_to_onnx(first_stage, size, dynamic=dynamic, opset=opset)
    if dynamic and check_dynamic:
        _check_dynamic(first_stage, graph, size)
    meta = dict(first_stage.settings())
    meta.update({
        "format_version": 1,
        "input_names": list(first_stage.input_names()),
        "output_names": list(OUTPUT_NAMES),
        # the (Hp, Wp) every input must have, or None (any multiple of size_divisibility)
        "fixed_size": None if dynamic else [int(s) for s in size],
        "input_size": None if test_time is None or test_time.get("input_size") is None
        else [int(s) for s in test_time["input_size"]],
        **{name: None if test_time is None else test_time.get(name)
           for name in ("table_refiner", "edge_refiner", "final_edge_refiner")},
    })
    proto = onnx.load_from_string(graph)
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta)
    proto.doc_string = "MSMFormer first stage (msm_plugin); pre- and post-processing in msm_plugin"
    data = proto.SerializeToString()
    atomic_write(output, lambda fh: fh.write(data))
    return meta
