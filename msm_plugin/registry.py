"""Named component tables (fvcore Registry) and LazyCall-friendly build functions.

A config picks a component by name::

    model.transformer_decoder = LazyCall(build_transformer_decoder)(name="MSDecoder", hidden_dim=256)

(the config key is MSMFormer's argument ``transformer_decoder``; the built module sits at
``sem_seg_head.predictor``, the name in the published checkpoints.)

A user registers their own component from their own module, without editing ours::

    from msm_plugin import BACKBONE_REGISTRY

    @BACKBONE_REGISTRY.register()
    class MyBackbone(torch.nn.Module): ...
"""
from typing import Any

from fvcore.common.registry import Registry

from .config.instantiate import check_arguments
from .utils.errors import UserFacingError

BACKBONE_REGISTRY = Registry("BACKBONE")
BACKBONE_REGISTRY.__doc__ = "Backbones: image (and XYZ) -> dict of named feature maps."
PIXEL_DECODER_REGISTRY = Registry("PIXEL_DECODER")
PIXEL_DECODER_REGISTRY.__doc__ = "Pixel decoders: features -> (mask_features, multi-scale features)."
TRANSFORMER_DECODER_REGISTRY = Registry("TRANSFORMER_DECODER")
TRANSFORMER_DECODER_REGISTRY.__doc__ = (
    "Transformer decoders: -> {'pred_logits', 'pred_masks', 'aux_outputs'}."
)
META_ARCH_REGISTRY = Registry("META_ARCH")
META_ARCH_REGISTRY.__doc__ = "Whole models: list[dict] -> losses (train) or list[dict] (eval)."
DATASET_MAPPER_REGISTRY = Registry("DATASET_MAPPER")
DATASET_MAPPER_REGISTRY.__doc__ = "Dataset mappers: dataset dict -> model input dict."
EVALUATOR_REGISTRY = Registry("EVALUATOR")
EVALUATOR_REGISTRY.__doc__ = "Dataset evaluators: reset() / process(inputs, outputs) / evaluate()."


class UnknownComponentError(UserFacingError, KeyError):
    """A config names a component that no registry holds."""

    def __str__(self) -> str:  # KeyError's str() would quote the whole message
        return Exception.__str__(self)


def _build(registry: Registry, name: str, kwargs: dict) -> Any:
    try:
        cls = registry.get(name)
    except KeyError:
        known = ", ".join(sorted(k for k, _ in registry))
        raise UnknownComponentError(
            f"No {registry._name} named {name!r} is registered. Registered: {known or '(none)'}. "
            "Import the module that registers it before building."
        ) from None
    check_arguments(cls, kwargs, f"{registry._name} {name!r}")
    return cls(**kwargs)


def build_backbone(name: str, **kwargs: Any):
    """Build the backbone registered as ``name`` with keyword arguments."""
    return _build(BACKBONE_REGISTRY, name, kwargs)


def build_pixel_decoder(name: str, **kwargs: Any):
    """Build the pixel decoder registered as ``name`` with keyword arguments."""
    return _build(PIXEL_DECODER_REGISTRY, name, kwargs)


def build_transformer_decoder(name: str, **kwargs: Any):
    """Build the transformer decoder registered as ``name`` with keyword arguments."""
    return _build(TRANSFORMER_DECODER_REGISTRY, name, kwargs)


def build_meta_arch(name: str, **kwargs: Any):
    """Build the meta architecture (whole model) registered as ``name``."""
    return _build(META_ARCH_REGISTRY, name, kwargs)


def build_dataset_mapper(name: str, **kwargs: Any):
    """Build the dataset mapper registered as ``name``."""
    return _build(DATASET_MAPPER_REGISTRY, name, kwargs)


def build_evaluator(name: str, **kwargs: Any):
    """Build the dataset evaluator registered as ``name``."""
    return _build(EVALUATOR_REGISTRY, name, kwargs)
