"""The Predictor of an exported pipeline: msm-segment ``--backend onnxruntime`` and the ROS 2
node's ``backend: onnxruntime`` build it here, so both run the same stages."""
import os
from typing import Optional, Sequence

from msm_plugin.inference import Predictor, check_input_size, check_score_threshold
from msm_plugin.modeling.test_time import TestTimeWrapper
from msm_plugin.utils.errors import UserInputError

from .onnxruntime_model import OnnxRuntimeModel

__all__ = ["build_onnxruntime_predictor"]


def _check_graph(model: OnnxRuntimeModel, want: str) -> None:
    """UserInputError naming the file and its kind unless it is the graph ``want``."""
    if model.graph == want:
        return
    if want == "first_stage":
        raise UserInputError(
            f"{model.onnx_file}: this is a zoom-in graph (metadata graph 'zoom_in': the network run on each "
            f"object's crop), not a first stage: give the first stage's .onnx (tools/export_onnx.py --output), "
            f"which finds this one beside it")
    raise UserInputError(
        f"{model.onnx_file}: this is a first-stage graph (metadata graph 'first_stage'), not a zoom-in graph: give "
        f"the zoom-in graph tools/export_onnx.py wrote beside the first stage (NAME.zoom_in.onnx)")


def build_onnxruntime_predictor(onnx_file: str, *, score_threshold: Optional[float] = None,
                                input_size: Optional[Sequence[int]] = None, table_refine: bool = True,
                                num_threads: Optional[int] = None, zoom_in_onnx: Optional[str] = None,
                                zoom_in: bool = True) -> Predictor:
    """A CPU Predictor of the pipeline exported to ``onnx_file`` (tools/export_onnx.py) in
    onnxruntime: the first stage's graph with the test-time stages its metadata records (input
    size, edge refiners, table refiner) and, when the exported pipeline has a zoom-in, the
    zoom-in graph as a ZoomInRefiner's second stage with the paste rule the metadata records,
    so its label maps are the torch pipeline's.

    Args:
        onnx_file: the first stage's graph (FileNotFoundError or UserInputError naming it; a
            zoom-in graph is refused).
        score_threshold: keep instances scoring above it (default: the exported model's); also
            the table refiner's (as ``Predictor``'s).
        input_size: (h, w) the model runs at, within ``INPUT_SIZE_RANGE`` (default: the
            exported one).
        table_refine: refine the masks with the exported table refiner, when there is one
            (False: off).
        num_threads: onnxruntime intra-op threads (None: onnxruntime's default).
        zoom_in_onnx: the zoom-in graph, when not at the file name the metadata gives beside
            ``onnx_file``; only for a pipeline with a zoom-in.
        zoom_in: run the pipeline's zoom-in (False: leave it out, as msm-segment --no-zoom-in).
            A pipeline with a zoom-in whose graph is missing is refused, never run without it.
    """
    input_size = check_input_size(input_size)
    score_threshold = check_score_threshold(score_threshold)
    if zoom_in_onnx is not None and not zoom_in:
        raise UserInputError("a zoom-in graph (--zoom-in-onnx) given with the zoom-in left out (--no-zoom-in): "
                             "drop one of them")
    model = OnnxRuntimeModel(onnx_file=onnx_file, num_threads=num_threads, score_threshold=score_threshold)
    _check_graph(model, "first_stage")
    meta = model.metadata
    if zoom_in_onnx is not None and meta.zoom_in is None:
        raise UserInputError(f"{onnx_file}: its pipeline has no zoom-in (metadata zoom_in is null), so a zoom-in "
                             f"graph does not apply: drop --zoom-in-onnx, or export a config whose model is a "
                             f"ZoomInRefiner (tools/export_onnx.py writes both graphs)")
    refiner = model.build_table_refiner() if table_refine else None
    if refiner is not None and score_threshold is not None:
        refiner.score_threshold = score_threshold  # as Predictor: the objects it adds are held to it too
    edge, final_edge = model.build_edge_refiners()
    first_size = input_size or model.input_size
    if meta.zoom_in is not None and zoom_in:
        from msm_plugin.modeling.zoom_in import ZoomInRefiner

        path = zoom_in_onnx
        if path is None:
            path = os.path.join(os.path.dirname(onnx_file), meta.zoom_in_graph)
            if not os.path.isfile(path):
                raise UserInputError(
                    f"{onnx_file}: its pipeline runs a zoom-in whose graph {path!r} is missing: copy it beside "
                    f"the first stage (tools/export_onnx.py writes both), give it (--zoom-in-onnx), or run "
                    f"without the zoom-in (--no-zoom-in; ROS zoom_in:=false)")
        second = OnnxRuntimeModel(onnx_file=path, num_threads=num_threads, score_threshold=score_threshold)
        _check_graph(second, "zoom_in")
        model = ZoomInRefiner(first_stage=model, second_stage=second, **meta.zoom_in_rule)
    wrapper = TestTimeWrapper(model=model, input_size=first_size, table_refiner=refiner,
                              edge_refiner=edge, final_edge_refiner=final_edge)
    return Predictor.from_model(wrapper)
