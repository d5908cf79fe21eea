"""Predictor: a trained segmenter with its test-time stages, from a config and its weights,
loaded once; frames in, :class:`Prediction` out (all NumPy, at the frame's size).

In the spirit of detectron2's DefaultPredictor. The model a config describes is run as
msm-segment runs it: the config's ``model`` is a TestTimeWrapper (the input size, the table
refiner) around the trained segmenter, optionally with the zoom-in network as a second stage
(a ZoomInRefiner) in between. Configs exported before the wrapper existed carry the same
settings in a ``demo`` entry (``input_size``, ``table_refine``); they are read the same way.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch
from torch import nn

from msm_plugin.utils.arrays import as_numpy
from msm_plugin.utils.errors import UserInputError

__all__ = ["INPUT_SIZE_RANGE", "Prediction", "Predictor", "build_model", "check_finite_weights", "check_input_size",
           "check_score_threshold"]

logger = logging.getLogger(__name__)

# where configs exported before the TableRefiner moved name it (old `demo.table_refine` entries)
_LEGACY_TARGETS = {"msm_plugin.geometry.table_refine.TableRefiner": "msm_plugin.modeling.test_time.TableRefiner"}


# the sides (pixels) an input size given by the user may have: at 32 the coarsest feature map
# (1/32) has one cell; beyond 4096 a frame no longer fits a GPU's memory
INPUT_SIZE_RANGE = (32, 4096)


def check_input_size(size: Optional[Sequence[int]], where: str = "input_size") -> Optional[Tuple[int, int]]:
    """(h, w) of ``size`` (None stays None); UserInputError naming ``where`` unless it is two
    integers within ``INPUT_SIZE_RANGE``."""
    if size is None:
        return None
    lo, hi = INPUT_SIZE_RANGE
    try:
        h, w = (int(s) for s in size)
        ok = all(float(s) == int(s) for s in size)
    except (TypeError, ValueError):
        ok = False
    if not ok or not (lo <= h <= hi and lo <= w <= hi):
        shown = " ".join(map(str, size)) if isinstance(size, (list, tuple)) else repr(size)
        raise UserInputError(f"{where} {shown}: give the model's input height and width in pixels, each "
                             f"between {lo} and {hi} (e.g. 240 320)")
    return h, w


def check_score_threshold(value: Optional[float], where: str = "score_threshold") -> Optional[float]:
    """``value`` as a float (None stays None); UserInputError naming ``where`` unless finite."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not np.isfinite(v):
        raise UserInputError(f"{where} {value}: must be a finite number (scores lie in [0, 1])")
    return v


def check_finite_weights(model: nn.Module, weights: str) -> None:
    """UserInputError naming ``weights`` when a loaded tensor of ``model`` holds NaN or inf (a
    run that diverged segments nothing)."""
    bad = [name for name, t in model.state_dict().items()
           if torch.is_tensor(t) and t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise UserInputError(f"{weights}: {len(bad)} tensor(s) hold NaN or inf (e.g. {bad[0]}): the run that wrote "
                             "it diverged; use an earlier checkpoint of that run")


@dataclass
class Prediction:
    """The result of one frame, all NumPy at the frame's size (H, W).

    Attributes:
        label_map: (H, W) int64, 0 background, ids 1..N: the final masks (refined when a
            refinement stage ran).
        scores: {id: score} for every id of ``label_map`` (1.0 after zoom-in, 0.0 for an object
            the table refiner added from depth alone, which a ``score_threshold`` leaves out).
        confidence: (H, W) float32 in [0, 1], the first stage's per-pixel confidence.
        masks: (N, H, W) bool, row k is id k + 1 of ``label_map``.
        model_label_map: (H, W) int64, the first stage's own label map, before any refinement.
        table_plane: the frame's TablePlane (msm_plugin.geometry), fitted once by the table
            refiner, or None (no refiner, or no plane in the frame).
        stage_label_maps: {stage: (H, W) int64} of the test-time stages that ran, in order
            ("model": the refiners' input, a zoom-in's refined map if any; "edges", "table",
            "final_edges"; empty without a refiner).
    """

    label_map: np.ndarray
    scores: Dict[int, float]
    confidence: np.ndarray
    masks: np.ndarray
    model_label_map: np.ndarray
    table_plane: Any = None
    stage_label_maps: Dict[str, np.ndarray] = field(default_factory=dict)


def _is_wrapper(node: Any) -> bool:
    from msm_plugin.config.instantiate import locate
    from msm_plugin.modeling.test_time import TestTimeWrapper

    target = node.get("_target_") if hasattr(node, "get") else None
    if isinstance(target, str):
        try:
            target = locate(target)
        except ImportError:
            return False
    return target is TestTimeWrapper


def _check_file(path: str, what: str) -> None:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} not found: {path!r}")


def _legacy_table_refiner(spec: Any, config_file: str):
    from msm_plugin.config import instantiate

    target = spec.get("_target_") if hasattr(spec, "get") else None
    if isinstance(target, str) and target in _LEGACY_TARGETS:
        spec = dict(spec)
        spec["_target_"] = _LEGACY_TARGETS[target]
    return instantiate(spec)


def build_model(config_file: str, weights: str, *, score_threshold: Optional[float] = None,
                compile_backbone: bool = False, precision: Optional[str] = None) -> nn.Module:
    """The config's model with ``weights`` loaded, in eval mode on the CPU, always wrapped in a
    TestTimeWrapper (its input size and table refiner from the config: the model's own
    wrapper, or an older export's ``demo`` entry, or none).

    ``score_threshold`` (when given) replaces the segmenter's; ``compile_backbone`` compiles
    MSMFormer's backbone for inference; ``precision`` (when given: "fp32", "bf16", "auto")
    replaces every MSMFormer's ``precision``."""
    import msm_plugin.modeling  # noqa: F401 - registers the model components (a YAML config names them)
    from msm_plugin.checkpoint import Checkpointer
    from msm_plugin.config import LazyConfig, instantiate
    from msm_plugin.modeling.test_time import TestTimeWrapper, trained_model

    _check_file(config_file, "config file")
    _check_file(weights, "weights")
    cfg = LazyConfig.load(config_file)
    if "model" not in cfg:
        raise UserInputError(f"{config_file}: no 'model' entry: not a model config")
    if compile_backbone:
        (cfg.model.model if _is_wrapper(cfg.model) else cfg.model).compile_backbone = True
    model = instantiate(cfg.model)
    Checkpointer(trained_model(model)).load(weights)
    check_finite_weights(trained_model(model), weights)
    if not isinstance(model, TestTimeWrapper):
        demo = cfg.get("demo", None) or {}
        if demo:
            logger.info(f"{config_file}: reading its 'demo' entry (an older layout; model_zoo.export_model "
                        "writes the TestTimeWrapper layout)")
        size = demo.get("input_size", None)
        spec = demo.get("table_refine", None)
        model = TestTimeWrapper(model=model, input_size=list(size) if size else None,
                                table_refiner=_legacy_table_refiner(spec, config_file) if spec else None)
    if score_threshold is not None:
        for m in trained_model(model).modules():
            if hasattr(m, "score_threshold"):
                m.score_threshold = float(score_threshold)
    if precision is not None:
        set_precision(trained_model(model), precision)
    return model.eval()


def set_precision(model: nn.Module, precision: str) -> None:
    """Set the inference ``precision`` ("fp32", "bf16", "auto") of every MSMFormer in ``model``."""
    from msm_plugin.modeling import MSMFormer
    from msm_plugin.utils.precision import check_precision

    check_precision(precision)
    for m in model.modules():
        if isinstance(m, MSMFormer):
            m.precision = precision


def zoom_in_refiner(*, first_stage, second_stage, input_size: Optional[Sequence[int]] = None):
    """msm-segment's zoom-in: a ZoomInRefiner (msm_plugin.modeling.zoom_in) of two models of
    the inference contract (torch or onnxruntime), its crops square at the second stage's
    ``input_size`` (h, w) when that is square (the zoom-in config's, e.g. 96 x 96), else the
    published 224; an object whose crop keeps no instance keeps its first-stage mask where no
    refined mask claims it (``keep_unrefined``: an empty or mis-segmented crop is no evidence
    that the object is absent), and a crop instance that lies at least 30 % inside its
    object's mask and mostly on it or on uncovered pixels is kept (``min_inside``: the rest
    of an object the first stage joined, in part, to a neighbour's mask)."""
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    crop = int(input_size[0]) if input_size is not None and input_size[0] == input_size[1] else 224
    return ZoomInRefiner(first_stage=first_stage, second_stage=second_stage, crop_size=crop, keep_unrefined=True,
                         min_inside=0.3)


class Predictor:
    """Segment frames with a trained model, loaded once.

    Args:
        config_file, weights: the model (a config of msm_plugin/configs or an exported YAML)
            and its checkpoint; both None: the shipped model (msm_plugin.model_zoo).
        device: "cpu" or "cuda".
        score_threshold: keep instances scoring above it (default: the config's); also the
            table refiner's (its objects added from depth alone, score 0.0, are then left out).
        input_size: (h, w) the model runs at, each side within ``INPUT_SIZE_RANGE`` (default:
            the config's; None there: the frame's).
        table_refine: None: as the config says; False: off; True: on (an error when the
            config has no table refiner).
        zoom_in_config_file, zoom_in_weights: the zoom-in network, run as a ZoomInRefiner's
            second stage on a crop of each object (both or neither); the crops are square at the
            zoom-in config's input size (e.g. 96 x 96), 224 x 224 where it has none; an object
            whose crop keeps no instance keeps its first-stage mask (``keep_unrefined``), and
            crop instances partly on the object and otherwise on uncovered pixels are kept
            (``min_inside``; :func:`zoom_in_refiner`).
        zoom_in: None: the shipped zoom-in network with the shipped model, none with a config
            of your own (unless its files are given); False: none; True: the given one, else
            the shipped one (with any first stage).
        compile_backbone: torch.compile MSMFormer's backbone (eager where compiling fails).
        precision: the networks' inference precision, "fp32", "bf16" or "auto" (bf16 where
            the device's bf16 is native; ``MSMFormer``'s ``precision``); None: the configs'.
    """

    def __init__(self, config_file: Optional[str] = None, weights: Optional[str] = None, *, device: str = "cpu",
                 score_threshold: Optional[float] = None, input_size: Optional[Sequence[int]] = None,
                 table_refine: Optional[bool] = None, zoom_in_config_file: Optional[str] = None,
                 zoom_in_weights: Optional[str] = None, zoom_in: Optional[bool] = None,
                 compile_backbone: bool = False, precision: Optional[str] = None):
        from msm_plugin.model_zoo import DEFAULT_CONFIG, DEFAULT_WEIGHTS, DEFAULT_ZOOM_IN_CONFIG, DEFAULT_ZOOM_IN_WEIGHTS

        shipped_model = config_file is None
        if config_file is None:
            if weights is not None:
                raise UserInputError("weights given without their config file")
            if not (os.path.isfile(DEFAULT_CONFIG) and os.path.isfile(DEFAULT_WEIGHTS)):
                raise FileNotFoundError(f"no shipped model in {os.path.dirname(DEFAULT_CONFIG)!r}: give a config "
                                        "file and weights (e.g. output/synthetic_msmformer_rgbd/model_final.pth)")
            config_file, weights = DEFAULT_CONFIG, DEFAULT_WEIGHTS
        elif weights is None:
            raise UserInputError(f"the config file {config_file!r} needs its weights")
        if (zoom_in_config_file is None) != (zoom_in_weights is None):
            raise UserInputError("zoom-in refinement needs both the zoom-in config file and its weights")
        if zoom_in is False and zoom_in_config_file is not None:
            raise UserInputError("zoom-in turned off, but a zoom-in network given: drop one of them")
        shipped_zoom_in = os.path.isfile(DEFAULT_ZOOM_IN_CONFIG) and os.path.isfile(DEFAULT_ZOOM_IN_WEIGHTS)
        if zoom_in_config_file is None and (zoom_in is True or (zoom_in is None and shipped_model)):
            if shipped_zoom_in:
                zoom_in_config_file, zoom_in_weights = DEFAULT_ZOOM_IN_CONFIG, DEFAULT_ZOOM_IN_WEIGHTS
            elif zoom_in is True:
                raise FileNotFoundError(f"no shipped zoom-in network in {os.path.dirname(DEFAULT_ZOOM_IN_CONFIG)!r}: "
                                        "give its config file and weights")
        _check_device(device)
        input_size = check_input_size(input_size)
        score_threshold = check_score_threshold(score_threshold)
        wrapper = build_model(config_file, weights, score_threshold=score_threshold,
                              compile_backbone=compile_backbone, precision=precision)
        if zoom_in_config_file is not None:
            second = build_model(zoom_in_config_file, zoom_in_weights, score_threshold=score_threshold,
                                 compile_backbone=compile_backbone, precision=precision)
            wrapper.model = zoom_in_refiner(first_stage=wrapper.model, second_stage=second.model,
                                            input_size=second.input_size)
        if table_refine is True and wrapper.table_refiner is None:
            raise UserInputError(f"{config_file} has no table refiner (its model is not a TestTimeWrapper with "
                                 "a table_refiner, nor has it a demo.table_refine entry)")
        refiner = None if table_refine is False else wrapper.table_refiner
        if refiner is not None and score_threshold is not None:
            refiner.score_threshold = score_threshold  # the objects it adds are held to it too
        self._init(wrapper.with_stages(input_size=wrapper.input_size if input_size is None else input_size,
                                       table_refiner=refiner), device)

    @classmethod
    def from_model(cls, model, *, input_size: Optional[Sequence[int]] = None, device: str = "cpu",
                   table_refine=None) -> "Predictor":
        """Wrap an already built model of the inference contract (docs/CONTRACTS.md), e.g. an
        ONNX runner. ``table_refine``: None or False: off; True: a ``TableRefiner()`` (its
        defaults are the shipped model's settings); a TableRefiner: refine with it. A
        TestTimeWrapper ``model`` keeps its own stages (its edge refiners too) unless these
        arguments say otherwise."""
        from msm_plugin.modeling.test_time import TableRefiner, TestTimeWrapper

        _check_device(device)
        refiner = TableRefiner() if table_refine is True else table_refine or None
        if isinstance(model, TestTimeWrapper):
            changes = {} if input_size is None else {"input_size": input_size}
            if table_refine is not None:
                changes["table_refiner"] = refiner
            wrapper = model.with_stages(**changes)
        else:
            wrapper = TestTimeWrapper(model=model, input_size=input_size, table_refiner=refiner)
        self = cls.__new__(cls)
        self._init(wrapper, device)
        return self

    def _init(self, wrapper, device: str) -> None:
        self.model = wrapper.to(device).eval()
        self.device = device

    @property
    def input_size(self) -> Optional[Tuple[int, int]]:
        """(h, w) the model runs at, or None (the frame's own size)."""
        return self.model.input_size

    @property
    def table_refiner(self):
        """The TableRefiner that refines the masks, or None."""
        return self.model.table_refiner

    def __call__(self, frame) -> Prediction:
        """Segment a msm_plugin.data.frame.Frame (or anything with ``bgr`` and ``xyz``)."""
        return self.predict(frame.bgr, frame.xyz)

    def predict(self, bgr: np.ndarray, xyz: Optional[np.ndarray]) -> Prediction:
        """bgr: (H, W, 3) uint8; xyz: (H, W, 3) float32 metres (0 = no depth), or None for a
        model without depth input."""
        from msm_plugin.structures import model_input

        bgr = np.asarray(bgr)
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
            raise UserInputError(f"Predictor: bgr must be (H, W, 3) uint8, got {bgr.shape} {bgr.dtype}")
        if xyz is not None and np.asarray(xyz).shape != bgr.shape:
            raise UserInputError(f"Predictor: xyz {np.asarray(xyz).shape} and bgr {bgr.shape} differ in shape")
        with torch.no_grad():
            (out,) = self.model([model_input(bgr, xyz, device=self.device)])
        return to_prediction(out, bgr.shape[:2])


def _check_device(device: str) -> None:
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise UserInputError(f"device {device!r}, but CUDA is not available")


def to_prediction(out: Dict[str, Any], size: Tuple[int, int]) -> Prediction:
    """A :class:`Prediction` from one output dict of the inference contract, at ``size`` (H, W)."""
    h, w = size
    model_label = as_numpy(out["label_map"]).astype(np.int64)
    if out.get("refined_label_map") is not None:
        label = as_numpy(out["refined_label_map"]).astype(np.int64)
        scores = as_numpy(out["refined_instances"]["scores"]).tolist()
    else:
        label = model_label
        scores = as_numpy(out["instances"]["scores"]).tolist()
    # id j + 1 is the j-th instance (refined_instances: row k is id k + 1)
    n = int(label.max(initial=0))
    masks = label[None] == np.arange(1, n + 1).reshape(-1, 1, 1)
    score_of = {j + 1: float(s) for j, s in enumerate(scores)}
    present = masks.any(axis=(1, 2))
    score_map = {i: score_of.get(i, 0.0) for i in range(1, n + 1) if present[i - 1]}
    conf = out.get("confidence")
    conf = np.zeros((h, w), np.float32) if conf is None else as_numpy(conf).astype(np.float32)
    if conf.shape != (h, w):
        conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_LINEAR)
    return Prediction(label_map=label, scores=score_map, confidence=conf, masks=masks,
                      model_label_map=model_label, table_plane=out.get("table_plane"),
                      stage_label_maps={k: as_numpy(v).astype(np.int64, copy=False) for k, v in
                                        (out.get("stage_label_maps") or {}).items()})
