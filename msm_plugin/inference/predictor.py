"""Predictor: a trained segmenter with its test-time stages, from a config and its weights,
loaded once; frames in, :class:`Prediction` out (all NumPy, at the frame's size).

In the spirit of detectron2's DefaultPredictor. The model a config describes is run as
msm-segment runs it: the config's ``model`` is a TestTimeWrapper (the input size, the edge and
table refiners) around the trained segmenter, or around a ZoomInRefiner of two networks (the
shipped pipeline's config describes both, their zoom-in settings and their weights). Configs exported before the wrapper existed carry the same
settings in a ``demo`` entry (``input_size``, ``table_refine``); they are read the same way.
"""
from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch
from omegaconf import DictConfig, ListConfig
from torch import nn

from msm_plugin.utils.arrays import as_numpy
from msm_plugin.utils.errors import UserInputError

__all__ = ["INPUT_SIZE_RANGE", "Prediction", "Predictor", "build_model", "check_finite_weights", "check_input_size",
           "check_score_threshold", "zoom_in_refiner", "zoom_in_rule"]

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
    try:  # whole numbers only: 240.5 is refused, not cut to 240
        h, w = (int(s) for s in size)
        ok = all(float(s) == int(s) for s in size)
    except (TypeError, ValueError, OverflowError):  # not two numbers ("a", "b"), NaN, inf
        ok = False
    if not ok or not (lo <= h <= hi and lo <= w <= hi):
        shown = " ".join(map(str, size)) if isinstance(size, (list, tuple)) else repr(size)
        raise UserInputError(f"{where} {shown}: give the model's input height and width in pixels, each "
                             f"between {lo} and {hi} (e.g. 240 320)")
    return h, w


def check_score_threshold(value: Optional[float], where: str = "score_threshold") -> Optional[float]:
    """``value`` as a float (None stays None); UserInputError naming ``where`` unless a finite
    number within [0, 1], where scores lie (1.5 would drop every object, -0.1 keep all)."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not np.isfinite(v):
        raise UserInputError(f"{where} {value}: must be a finite number (scores lie in [0, 1])")
    if not 0.0 <= v <= 1.0:
        raise UserInputError(f"{where} {value}: scores lie in [0, 1]; give a threshold within them (e.g. 0.5)")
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
        notes: [{"stage", "reason", "message"}] of the stages that found no table plane or
            dropped more than half of the objects they received (msm_plugin.modeling.test_time.notes;
            empty: none did).
    """

    label_map: np.ndarray
    scores: Dict[int, float]
    confidence: np.ndarray
    masks: np.ndarray
    model_label_map: np.ndarray
    table_plane: Any = None
    stage_label_maps: Dict[str, np.ndarray] = field(default_factory=dict)
    notes: List[Dict[str, str]] = field(default_factory=list)


def _targets(node: Any, cls: type) -> bool:
    from msm_plugin.config.instantiate import locate

    target = node.get("_target_") if isinstance(node, (DictConfig, dict)) else None
    if isinstance(target, str):
        try:
            target = locate(target)
        except ImportError:
            return False
    return target is cls


def _nodes_of(node: Any, cls: type) -> List[Any]:
    """The config nodes (of a loaded config) that build a ``cls``, depth first."""
    found = [node] if _targets(node, cls) else []
    children = node.values() if isinstance(node, (DictConfig, dict)) else node if isinstance(node, (list, ListConfig)) else ()
    for child in children:
        if isinstance(child, (DictConfig, ListConfig, dict, list)):
            found += _nodes_of(child, cls)
    return found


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


def build_model(config_file: str, weights: Optional[str] = None, *, score_threshold: Optional[float] = None,
                compile_backbone: bool = False, precision: Optional[str] = None) -> nn.Module:
    """The config's model with its weights, in eval mode on the CPU, always wrapped in a
    TestTimeWrapper (its input size and refiners from the config: the model's own wrapper, or
    an older export's ``demo`` entry, or none).

    ``weights``: a checkpoint of the whole model; None: the config's networks load their own
    (``with_weights`` calls naming a file each, as the shipped pipeline's two networks do).
    ``score_threshold`` (when given) replaces the segmenters'; ``compile_backbone`` compiles
    each MSMFormer's backbone for inference; ``precision`` (when given: "fp32", "bf16",
    "auto") replaces every MSMFormer's ``precision``."""
    import msm_plugin.modeling  # noqa: F401 - registers the model components (a YAML config names them)
    from msm_plugin.checkpoint import Checkpointer
    from msm_plugin.checkpoint.pretrained import own_weights
    from msm_plugin.config import LazyConfig, instantiate
    from msm_plugin.modeling import MSMFormer
    from msm_plugin.modeling.test_time import TestTimeWrapper, trained_model

    _check_file(config_file, "config file")
    cfg = LazyConfig.load(config_file)
    if "model" not in cfg:
        raise UserInputError(f"{config_file}: no 'model' entry: not a model config")
    if weights is None:
        own = own_weights(LazyConfig.to_container(cfg.model), "model")
        unset = [k for k, v in own.items() if not v]
        if not own or unset:
            raise UserInputError(f"the config file {config_file!r} needs its weights"
                                 + (f" ({unset[0]} is empty)" if unset else ""))
    else:
        _check_file(weights, "weights")
    if compile_backbone:
        for node in _nodes_of(cfg.model, MSMFormer):
            node.compile_backbone = True
    model = instantiate(cfg.model)
    if weights is not None:
        Checkpointer(trained_model(model)).load(weights)
    check_finite_weights(trained_model(model), weights or config_file)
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


def zoom_in_rule(config_file: Optional[str] = None) -> Optional[Dict[str, Any]]:
    """The zoom-in settings of a config's ZoomInRefiner (its keywords other than the two
    stages: crop_size, keep_unrefined, min_inside, ...) as plain values; default: the shipped
    pipeline's (msm_plugin.model_zoo.DEFAULT_CONFIG). None when the config has no ZoomInRefiner
    (or, for the default, when no model is shipped)."""
    from msm_plugin.config import LazyConfig
    from msm_plugin.model_zoo import DEFAULT_CONFIG
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    if config_file is None:
        if not os.path.isfile(DEFAULT_CONFIG):
            return None
        config_file = DEFAULT_CONFIG
    cfg = LazyConfig.load(config_file)
    nodes = _nodes_of(cfg.get("model", {}), ZoomInRefiner)
    if not nodes:
        return None
    rule = LazyConfig.to_container(nodes[0])
    return {k: v for k, v in rule.items() if k not in ("_target_", "first_stage", "second_stage")}


def zoom_in_refiner(*, first_stage, second_stage, input_size: Optional[Sequence[int]] = None,
                    rule: Optional[Dict[str, Any]] = None):
    """A ZoomInRefiner (msm_plugin.modeling.zoom_in) of two models of the inference contract
    (torch or onnxruntime) with the zoom-in settings ``rule`` (:func:`zoom_in_rule`; None: the
    shipped pipeline's, else ZoomInRefiner's published defaults), its crops square at the
    second stage's ``input_size`` (h, w) when that is square (the size that network runs at,
    e.g. 96 x 96), else the rule's ``crop_size``."""
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    settings = dict(zoom_in_rule() or {}) if rule is None else dict(rule)
    if input_size is not None and input_size[0] == input_size[1]:
        settings["crop_size"] = int(input_size[0])
    return ZoomInRefiner(first_stage=first_stage, second_stage=second_stage, **settings)


def _with_model(wrapper, model):
    """``wrapper``'s test-time stages around another model."""
    from msm_plugin.modeling.test_time import TestTimeWrapper

    return TestTimeWrapper(model=model, input_size=wrapper.input_size, table_refiner=wrapper.table_refiner,
                           edge_refiner=wrapper.edge_refiner, final_edge_refiner=wrapper.final_edge_refiner,
                           keep_aspect=wrapper.keep_aspect)


class Predictor:
    """Segment frames with a trained model, loaded once.

    Args:
        config_file, weights: the model (a config of msm_plugin/configs or an exported YAML)
            and a checkpoint of it, or weights None for a config whose networks load their
            own (``with_weights``); both None: the shipped pipeline (msm_plugin.model_zoo:
            its config describes every stage, the zoom-in and its rule included).
        device: "cpu" or "cuda".
        score_threshold: keep instances scoring above it (default: the config's); also the
            table refiner's (its objects added from depth alone, score 0.0, are then left out).
        input_size: (h, w) the model runs at, each side within ``INPUT_SIZE_RANGE`` (default:
            the config's; None there: the frame's).
        table_refine: None: as the config says; False: off; True: on (an error when the
            config has no table refiner).
        zoom_in_config_file, zoom_in_weights: a zoom-in network of your own (both or
            neither), run as a ZoomInRefiner's second stage on a crop of each object: it
            replaces the config's zoom-in network (keeping the config's zoom-in settings), or
            joins a config without one with the shipped pipeline's settings
            (:func:`zoom_in_rule`); its crops are square at the zoom-in config's input size
            (e.g. 96 x 96), at the settings' ``crop_size`` where it has none.
        zoom_in: None: as the config says (or the network given); False: none (the config's
            first stage alone); True: the given one, else the config's, else the shipped
            pipeline's network and settings (with any first stage).
        compile_backbone: torch.compile MSMFormer's backbone (eager where compiling fails).
        precision: the networks' inference precision, "fp32", "bf16" or "auto" (bf16 where
            the device's bf16 is native; ``MSMFormer``'s ``precision``); None: the configs'.
    """

    def __init__(self, config_file: Optional[str] = None, weights: Optional[str] = None, *, device: str = "cpu",
                 score_threshold: Optional[float] = None, input_size: Optional[Sequence[int]] = None,
                 table_refine: Optional[bool] = None, zoom_in_config_file: Optional[str] = None,
                 zoom_in_weights: Optional[str] = None, zoom_in: Optional[bool] = None,
                 compile_backbone: bool = False, precision: Optional[str] = None):
        from msm_plugin.model_zoo import DEFAULT_CONFIG
        from msm_plugin.modeling.zoom_in import ZoomInRefiner

        if config_file is None:
            if weights is not None:
                raise UserInputError("weights given without their config file")
            if not os.path.isfile(DEFAULT_CONFIG):
                raise FileNotFoundError(f"no shipped model in {os.path.dirname(DEFAULT_CONFIG)!r}: give a config "
                                        "file and weights (e.g. output/synthetic_msmformer_rgbd/model_final.pth)")
            config_file = DEFAULT_CONFIG
        if (zoom_in_config_file is None) != (zoom_in_weights is None):
            raise UserInputError("zoom-in refinement needs both the zoom-in config file and its weights")
        if zoom_in is False and zoom_in_config_file is not None:
            raise UserInputError("zoom-in turned off, but a zoom-in network given: drop one of them")
        _check_device(device)
        input_size = check_input_size(input_size)
        score_threshold = check_score_threshold(score_threshold)
        options = dict(score_threshold=score_threshold, compile_backbone=compile_backbone, precision=precision)
        wrapper = build_model(config_file, weights, **options)
        zoom = wrapper.model if isinstance(wrapper.model, ZoomInRefiner) else None
        if zoom is not None and zoom_in is False:
            wrapper = _with_model(wrapper, zoom.first_stage)
        elif zoom_in_config_file is not None:
            second = build_model(zoom_in_config_file, zoom_in_weights, **options)
            wrapper = _with_model(wrapper, zoom_in_refiner(
                first_stage=wrapper.model if zoom is None else zoom.first_stage, second_stage=second.model,
                input_size=second.input_size, rule=None if zoom is None else zoom_in_rule(config_file)))
        elif zoom is None and zoom_in is True:
            if not os.path.isfile(DEFAULT_CONFIG):
                raise FileNotFoundError(f"no shipped zoom-in network in {os.path.dirname(DEFAULT_CONFIG)!r}: "
                                        "give its config file and weights")
            shipped = build_model(DEFAULT_CONFIG, **options).model
            wrapper = _with_model(wrapper, zoom_in_refiner(first_stage=wrapper.model,
                                                           second_stage=shipped.second_stage))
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
        arguments say otherwise. ``input_size``: (h, w), each side within ``INPUT_SIZE_RANGE``
        (``check_input_size``)."""
        from msm_plugin.modeling.test_time import TableRefiner, TestTimeWrapper

        _check_device(device)
        input_size = check_input_size(input_size)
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

    def __call__(self, frame, *, allow_missing_depth: bool = False) -> Prediction:
        """Segment a msm_plugin.data.frame.Frame (or anything with ``bgr`` and ``xyz``)."""
        return self.predict(frame.bgr, frame.xyz, allow_missing_depth=allow_missing_depth)

    def predict(self, bgr: np.ndarray, xyz: Optional[np.ndarray], *, allow_missing_depth: bool = False) -> Prediction:
        """bgr: (H, W, 3) uint8; xyz: (H, W, 3) floating-point metres (0 or NaN = no depth), or
        None for a model without depth input.

        The frame is checked as every front end checks one (data.frame_check.check_frame):
        a wrong dtype or shape, a frame over the image-size limit, inf or sentinel values,
        depth that is not metres, and (unless ``allow_missing_depth``) depth valid at under 1 %
        of the pixels raise UserInputError; its warnings (e.g. 0.1 mm units?) are shown once
        per cause (FrameWarning). NaN depth is passed to the model as 0."""
        from msm_plugin.data.frame_check import FrameWarning, check_frame, new_warnings
        from msm_plugin.structures import model_input

        notes = check_frame(bgr, xyz, where="Predictor.predict", allow_missing_depth=allow_missing_depth)
        shown = self.__dict__.setdefault("_frame_warnings_shown", set())
        for note in new_warnings(notes, shown):
            warnings.warn(note, FrameWarning, stacklevel=2)
        bgr = np.asarray(bgr)
        if xyz is not None:
            xyz = np.asarray(xyz)
            missing = ~np.isfinite(xyz).all(axis=2)  # NaN: no depth (check_frame refused inf)
            if missing.any():
                xyz = xyz.copy()
                xyz[missing] = 0.0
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
                                        (out.get("stage_label_maps") or {}).items()},
                      notes=[{k: str(v) for k, v in note.items()} for note in out.get("notes") or []])
