"""The Predictor of an exported graph: msm-segment ``--backend onnxruntime`` and the ROS 2
node's ``backend: onnxruntime`` build it here, so both run the same stages."""
from typing import Optional, Sequence

from msm_plugin.inference import Predictor, check_input_size, check_score_threshold, zoom_in_refiner
from msm_plugin.modeling.test_time import TestTimeWrapper

from .onnxruntime_model import OnnxRuntimeModel

__all__ = ["build_onnxruntime_predictor"]


def build_onnxruntime_predictor(onnx_file: str, *, score_threshold: Optional[float] = None,
                                input_size: Optional[Sequence[int]] = None, table_refine: bool = True,
                                num_threads: Optional[int] = None, zoom_in_onnx: Optional[str] = None) -> Predictor:
    """A CPU Predictor of ``onnx_file`` (from tools/export_onnx.py) in onnxruntime, with the
    test-time stages of the config it was exported from (input size, edge refiners, table
    refiner), so its label maps are the torch Predictor's; with ``zoom_in_onnx`` (the zoom-in
    network's graph, ``tools/export_onnx.py --zoom-in``) those of the torch Predictor with that
    zoom-in network (msm-segment's default, for the shipped models).

    Args:
        onnx_file: the exported graph (FileNotFoundError or UserInputError naming it).
        score_threshold: keep instances scoring above it (default: the exported model's); also
            the table refiner's (as ``Predictor``'s).
        input_size: (h, w) the model runs at, within ``INPUT_SIZE_RANGE`` (default: the
            exported config's).
        table_refine: refine the masks with the exported config's table refiner, when it
            had one (False: off).
        num_threads: onnxruntime intra-op threads (None: onnxruntime's default).
        zoom_in_onnx: a second graph run on a crop of each object (``zoom_in_refiner``: crops at
            its exported input size when square), or None for none.
    """
    input_size = check_input_size(input_size)
    score_threshold = check_score_threshold(score_threshold)
    model = OnnxRuntimeModel(onnx_file=onnx_file, num_threads=num_threads, score_threshold=score_threshold)
    refiner = model.build_table_refiner() if table_refine else None
    if refiner is not None and score_threshold is not None:
        refiner.score_threshold = score_threshold  # as Predictor: the objects it adds are held to it too
    edge, final_edge = model.build_edge_refiners()
    first_size = input_size or model.input_size
    if zoom_in_onnx is not None:
        second = OnnxRuntimeModel(onnx_file=zoom_in_onnx, num_threads=num_threads, score_threshold=score_threshold)
        model = zoom_in_refiner(first_stage=model, second_stage=second, input_size=second.input_size)
    wrapper = TestTimeWrapper(model=model, input_size=first_size, table_refiner=refiner,
                              edge_refiner=edge, final_edge_refiner=final_edge)
    return Predictor.from_model(wrapper)
