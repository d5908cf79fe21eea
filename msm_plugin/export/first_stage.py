"""MSMFormer's network alone, as a module that can be traced: (image, xyz) -> logits, masks.

The input preprocessing (normalisation, padding) and the instance post-processing are not
part of it: they stay in Python (``msm_plugin.structures.batch_inputs``,
``msm_plugin.modeling.meta_arch.instance_inference``), shared with ``MSMFormer``.
"""
import copy
import os
import warnings
from typing import Any, List, Optional, Sequence, Tuple, Union

import torch
from omegaconf import DictConfig, ListConfig
from torch import nn

from msm_plugin.modeling.meta_arch import MSMFormer
from msm_plugin.utils.errors import UserInputError

__all__ = ["EXPORT_ATTENTION_IMPL", "FirstStage", "build_first_stage", "load_export_model", "load_first_stage"]

# The hypersphere attention an exported graph uses: the straightforward dense form (it
# materialises the (B, heads, Q, K) weights). It traces to plain ONNX ops; the other forms
# use in-place updates of views ("sdpa", "chunked") or data-dependent tiles ("sparse"),
# which a traced graph does not reproduce. All give equal outputs up to float rounding.
EXPORT_ATTENTION_IMPL = "reference"


class FirstStage(nn.Module):
    """The backbone, pixel decoder and transformer decoder of an ``MSMFormer``.

    ``forward(image, xyz=None)`` takes the preprocessed batch (what ``MSMFormer.preprocess``
    returns): image (B, 3, Hp, Wp) normalised, xyz (B, 3, Hp, Wp) metres with missing points
    0 (RGB-D models only), both zero-padded to a multiple of ``size_divisibility``. It returns
    pred_logits (B, Q, 3) and pred_masks (B, Q, Hp', Wp') at the mask-feature resolution.

    Args:
        model: an MSMFormer whose decoder uses ``attention_impl="reference"`` (see
            ``EXPORT_ATTENTION_IMPL``; ``build_first_stage`` builds one from a config).
    """

    def __init__(self, *, model: MSMFormer):
        super().__init__()
        if not isinstance(model, MSMFormer):
            raise UserInputError(f"FirstStage: only an MSMFormer exports, got {type(model).__name__}")
        impl = getattr(model.sem_seg_head.predictor, "attention_impl", EXPORT_ATTENTION_IMPL)
        if impl != EXPORT_ATTENTION_IMPL:
            raise ValueError(
                f"FirstStage: the decoder's attention_impl is {impl!r}; a traced graph needs "
                f"{EXPORT_ATTENTION_IMPL!r} (build_first_stage sets it)"
            )
        self.model = model
        self.eval()

    def train(self, mode: bool = True) -> "FirstStage":
        # inference only: the exporter restores the mode it found after tracing, and the
        # BatchNorm of a model switched to training would then update its statistics
        return super().train(False)

    @property
    def input_format(self) -> str:
        return self.model.input_format

    def input_names(self) -> Tuple[str, ...]:
        """("image", "xyz") for RGB-D models, ("image",) for RGB ones."""
        return ("image", "xyz") if self.input_format == "rgbd" else ("image",)

    def settings(self) -> dict:
        """What a runner of the exported graph needs to pre- and post-process as the model
        does: input_format, pixel_mean, pixel_std, size_divisibility, score_threshold, topk,
        overlap_threshold, num_queries."""
        m = self.model
        return {
            "input_format": m.input_format,
            "pixel_mean": [float(v) for v in m.pixel_mean.flatten()],
            "pixel_std": [float(v) for v in m.pixel_std.flatten()],
            "size_divisibility": int(m.size_divisibility),
            "score_threshold": float(m.score_threshold),
            "topk": int(m.topk),
            "overlap_threshold": float(m.overlap_threshold),
            "num_queries": int(m.num_queries),
        }

    def forward(self, image: torch.Tensor, xyz: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """image, xyz: (B, 3, Hp, Wp). Returns pred_logits (B, Q, 3), pred_masks (B, Q, Hp', Wp')."""
        features = self.model.backbone(image, xyz) if xyz is not None else self.model.backbone(image)
        out = self.model.sem_seg_head(features)
        return out["pred_logits"], out["pred_masks"]


def build_first_stage(model_cfg: DictConfig, *, weights: Union[None, str, dict] = None) -> FirstStage:
    """``FirstStage`` of the MSMFormer that ``model_cfg`` (a config's ``model`` entry)
    describes, with the export attention (``EXPORT_ATTENTION_IMPL``).

    Args:
        model_cfg: the LazyConfig ``model`` node (not modified).
        weights: a checkpoint path (loaded strictly by ``Checkpointer``), a state dict
            (e.g. of a seeded model), or None (the initialisation).
    """
    import msm_plugin.modeling  # noqa: F401 - registers the components a YAML config names
    from msm_plugin.checkpoint import Checkpointer
    from msm_plugin.config import instantiate

    cfg = copy.deepcopy(model_cfg)
    if cfg.get("transformer_decoder", None) is None:
        raise UserInputError("export: the config's model has no transformer_decoder; only an MSMFormer exports")
    # both decoders (MSDecoder, MaskedDecoder) take attention_impl
    cfg.transformer_decoder.attention_impl = EXPORT_ATTENTION_IMPL
    model = instantiate(cfg)
    if not isinstance(model, MSMFormer):
        raise UserInputError(f"export: the config's model is {type(model).__name__}; only an MSMFormer exports")
    if isinstance(weights, str):
        Checkpointer(model).load(weights)
    elif weights is not None:
        model.load_state_dict(weights, strict=True)
    return FirstStage(model=model.eval())


# where configs exported before the TableRefiner moved name it (old ``demo.table_refine`` entries)
_LEGACY_TARGETS = {"msm_plugin.geometry.table_refine.TableRefiner": "msm_plugin.modeling.test_time.TableRefiner"}


def _export_attention(node: Any) -> int:
    """Set ``attention_impl`` of every transformer decoder under a config node to the export's;
    returns how many there are."""
    count = 0
    if isinstance(node, DictConfig):
        if "transformer_decoder" in node and isinstance(node.transformer_decoder, DictConfig):
            node.transformer_decoder.attention_impl = EXPORT_ATTENTION_IMPL  # both decoders take it
            count += 1
        children = [v for k, v in node.items_ex(resolve=False) if k != "transformer_decoder"]
    elif isinstance(node, ListConfig):
        children = list(node)
    else:
        return 0
    return count + sum(_export_attention(c) for c in children if isinstance(c, (DictConfig, ListConfig)))


def _own_weights(node: Any) -> List[str]:
    """The ``weights`` of every ``with_weights`` call under a plain config node ("" unset)."""
    found = []
    if isinstance(node, dict):
        target = node.get("_target_")
        if isinstance(target, str) and target.rsplit(".", 1)[-1] == "with_weights":
            found.append(node.get("weights") or "")
        nodes = node.values()
    elif isinstance(node, list):
        nodes = node
    else:
        return found
    for child in nodes:
        found += _own_weights(child)
    return found


def load_export_model(config_file: str, weights: Optional[str] = None, *, overrides: Sequence[str] = ()
                      ) -> Tuple[FirstStage, Optional[FirstStage], dict]:
    """The networks a config's model runs, for export, and its test-time settings as plain values.

    The config's ``model`` is an MSMFormer, or a TestTimeWrapper around one or around a
    ZoomInRefiner of two (the shipped pipeline); an older export's ``demo`` entry gives the
    test-time settings of a bare MSMFormer. Every network is built with the export attention
    (``EXPORT_ATTENTION_IMPL``).

    Args:
        config_file: the config (.py or .yaml).
        weights: a checkpoint of the whole model (a ZoomInRefiner's keys ``first_stage.*`` and
            ``second_stage.*``), loaded strictly; None: the config's networks load their own
            (``with_weights`` calls naming a file each).
        overrides: config overrides (``KEY=VALUE``) applied first.

    Returns:
        (first stage, zoom-in network or None, settings ``{"input_size": [h, w] or None,
        "table_refiner", "edge_refiner", "final_edge_refiner", "zoom_in": keyword values or
        None}``; ``zoom_in`` is the ZoomInRefiner's paste rule, its networks left out).
    """
    import msm_plugin.modeling  # noqa: F401 - registers the components a YAML config names
    from msm_plugin.checkpoint import Checkpointer
    from msm_plugin.config import LazyConfig, instantiate
    from msm_plugin.inference import check_finite_weights
    from msm_plugin.modeling.test_time import TestTimeWrapper
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    from .metadata import STAGES, stage_settings

    if not os.path.isfile(config_file):
        raise FileNotFoundError(f"config file not found: {config_file!r}")
    if weights is not None and not os.path.isfile(weights):
        raise FileNotFoundError(f"weights not found: {weights!r}")
    cfg = LazyConfig.apply_overrides(LazyConfig.load(config_file), list(overrides))
    if "model" not in cfg:
        raise UserInputError(f"{config_file}: no 'model' entry: not a model config")
    if _export_attention(cfg.model) == 0:
        raise UserInputError(f"{config_file}: its model has no transformer_decoder; only an MSMFormer exports")
    if weights is None:
        own = _own_weights(LazyConfig.to_container(cfg.model))
        if not own or not all(own):
            raise UserInputError(f"{config_file}: give its weights (--weights): "
                                 + ("its networks name none of their own" if not own else
                                    "one of its networks' with_weights names none"))
    model = instantiate(cfg.model)
    wrapper = model if isinstance(model, TestTimeWrapper) else None
    inner = model.model if wrapper is not None else model
    if weights is not None:
        Checkpointer(inner).load(weights)
    if isinstance(inner, ZoomInRefiner):
        first, second, rule = inner.first_stage, inner.second_stage, stage_settings(inner, "zoom_in", config_file)
    else:
        first, second, rule = inner, None, None
    for net in (first, second):
        if net is not None and not isinstance(net, MSMFormer):
            raise UserInputError(f"{config_file}: its model runs a {type(net).__name__}; only MSMFormer networks "
                                 "export")
        if net is not None:
            check_finite_weights(net, weights or config_file)
    if wrapper is not None:
        size, stages = wrapper.input_size, {n: getattr(wrapper, n) for n in STAGES}
        if not wrapper.keep_aspect:
            warnings.warn(f"{config_file}: its model.keep_aspect=False (squeeze frames to the input size) is not "
                          "exported: the exported pipeline keeps each frame's aspect and pads it", stacklevel=2)
    elif "demo" in cfg:  # an older export: a bare MSMFormer and its test-time settings
        spec = cfg.demo.get("table_refine", None)
        if spec is not None and spec.get("_target_", None) in _LEGACY_TARGETS:
            spec = LazyConfig.to_container(spec)
            spec["_target_"] = _LEGACY_TARGETS[spec["_target_"]]
        size = cfg.demo.get("input_size", None)
        stages = {"table_refiner": None if spec is None else instantiate(spec),
                  "edge_refiner": None, "final_edge_refiner": None}
    else:
        size, stages = None, dict.fromkeys(STAGES)
    settings = {
        "input_size": None if size is None else [int(size[0]), int(size[1])],
        **{n: stage_settings(stage, n, config_file) for n, stage in stages.items()},
        "zoom_in": rule,
    }
    return (FirstStage(model=first.eval()), None if second is None else FirstStage(model=second.eval()),
            settings)


def load_first_stage(config_file: str, weights: Optional[str] = None, *, overrides: Sequence[str] = ()
                     ) -> Tuple[FirstStage, dict]:
    """The first stage of a config's model and its test-time settings (``load_export_model``
    without the zoom-in network; the settings keep its paste rule, ``"zoom_in"``)."""
    first, _, settings = load_export_model(config_file, weights, overrides=overrides)
    return first, settings
