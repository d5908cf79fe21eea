"""MSMFormer's network alone, as a module that can be traced: (image, xyz) -> logits, masks.

The input preprocessing (normalisation, padding) and the instance post-processing are not
part of it: they stay in Python (``msm_plugin.structures.batch_inputs``,
``msm_plugin.modeling.meta_arch.instance_inference``), shared with ``MSMFormer``.
"""
import copy
import os
from typing import Optional, Sequence, Tuple, Union

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from msm_plugin.modeling.meta_arch import MSMFormer
from msm_plugin.utils.errors import UserInputError

__all__ = ["EXPORT_ATTENTION_IMPL", "FirstStage", "build_first_stage", "load_first_stage"]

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


def load_first_stage(config_file: str, weights: str, *, overrides: Sequence[str] = ()) -> Tuple[FirstStage, dict]:
    """``FirstStage`` of a config file's MSMFormer with its checkpoint, and the config's
    test-time settings ``{"input_size": [h, w] or None, "table_refiner", "edge_refiner",
    "final_edge_refiner": config dict or None}``
    (a TestTimeWrapper's, or an older export's ``demo`` entry's).

    The config's ``model`` is an MSMFormer, or a TestTimeWrapper around one (the shipped
    models); the wrapper's test-time stages stay in Python, around the exported network.
    ``overrides``: config overrides (``KEY=VALUE``) applied first.
    """
    from msm_plugin.config import LazyConfig

    for path, what in ((config_file, "config file"), (weights, "weights")):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{what} not found: {path!r}")
    cfg = LazyConfig.apply_overrides(LazyConfig.load(config_file), list(overrides))
    if "model" not in cfg:
        raise UserInputError(f"{config_file}: no 'model' entry: not a model config")
    node, test_time = cfg.model, None
    if "transformer_decoder" not in node and "model" in node:  # a TestTimeWrapper
        node, test_time = node.model, node
    elif "demo" in cfg:
        test_time = cfg.demo
    if "transformer_decoder" not in node:
        raise UserInputError(f"{config_file}: its model has no transformer_decoder; only an MSMFormer exports")
    size = None if test_time is None else test_time.get("input_size", None)

    def stage(*names):  # the first of ``names`` the test-time settings have, as a plain dict
        specs = [test_time.get(n, None) for n in names] if test_time is not None else []
        spec = next((x for x in specs if x is not None), None)
        return None if spec is None else LazyConfig.to_container(
            OmegaConf.to_container(spec, resolve=True) if isinstance(spec, DictConfig) else spec)

    settings = {
        "input_size": None if size is None else [int(size[0]), int(size[1])],
        "table_refiner": stage("table_refiner", "table_refine"),
        "edge_refiner": stage("edge_refiner"),
        "final_edge_refiner": stage("final_edge_refiner"),
    }
    return build_first_stage(node, weights=weights), settings
