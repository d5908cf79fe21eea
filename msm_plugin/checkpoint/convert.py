"""Map the authors' published checkpoints onto our models, strictly.

Three layouts are recognised (``detect_layout``):
  - "msmformer": the authors' detectron2 MSMFormer checkpoints (first stage or zoom-in,
    RGB-D or RGB): ``pretrained_backbone.*``, ``sem_seg_head.*``, ``criterion.*``.
    Ours differ only in the backbone prefix: ``pretrained_backbone.`` -> ``backbone.``.
  - "ucn": UCN's backbone checkpoints, a plain state_dict of the UCN network
    (``fcn.resnet34_8s.*``, ``fcn_depth.resnet34_8s.*``): they become ``backbone.*``.
  - "ours": anything else (our own checkpoints), taken as is.
A leading ``module.`` (saved from DataParallel) is stripped first when every key has it.

Conversion is all or nothing: unless every model key gets a tensor of its shape and every
checkpoint key lands in the model, ``CheckpointMismatchError`` lists the problems and no
state_dict is returned. The only relaxation is explicit: ``backbone_only=True`` takes the
model's ``backbone.*`` keys from the checkpoint (still strictly) and reports every other
model key as left at initialisation.
"""
from dataclasses import dataclass, field
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ..utils.errors import UserFacingError
from .atomic import atomic_write

__all__ = [
    "LAYOUTS",
    "CheckpointMismatchError",
    "Conversion",
    "convert_checkpoint",
    "convert_published_state_dict",
    "detect_layout",
    "extract_state_dict",
    "rename_to_ours",
    "save_converted",
]

LAYOUTS = ("msmformer", "ucn", "ours")

_MSMFORMER_BACKBONE = "pretrained_backbone."
_UCN_PREFIXES = ("fcn.", "fcn_depth.")
_BACKBONE = "backbone."
_DDP = "module."
_LAYER_KEY = re.compile(r"sem_seg_head\.predictor\.transformer_ffn_layers\.(\d+)\.")


class CheckpointMismatchError(UserFacingError, ValueError):
    """The checkpoint does not fit the model; nothing was loaded or written.

    Attributes:
        missing: model keys the checkpoint lacks.
        unexpected: (converted) checkpoint keys the model lacks.
        shape_mismatches: (key, checkpoint shape, model shape).
        source: where the checkpoint came from (for the message).
        layout: the detected layout.
        hints: extra lines suggesting a fix.
    """

    def __init__(
        self,
        *,
        missing: Sequence[str] = (),
        unexpected: Sequence[str] = (),
        shape_mismatches: Sequence[Tuple[str, Tuple[int, ...], Tuple[int, ...]]] = (),
        source: str = "",
        layout: str = "",
        hints: Sequence[str] = (),
    ):
        self.missing = sorted(missing)
        self.unexpected = sorted(unexpected)
        self.shape_mismatches = sorted(shape_mismatches)
        self.source = source
        self.layout = layout
        self.hints = list(hints)
        super().__init__(self._message())

    def add_hint(self, hint: str) -> "CheckpointMismatchError":
        """Append a line suggesting a fix (e.g. from the caller, who knows the command line)."""
        self.hints.append(hint)
        self.args = (self._message(),)
        return self

    def _summary(self) -> str:
        where = f" {self.source}" if self.source else ""
        return (
            f"Checkpoint{where} (layout {self.layout!r}) does not fit the model; nothing was loaded. "
            f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
            f"{len(self.shape_mismatches)} shape mismatches."
        )

    def _listing(self) -> List[str]:
        lines = []
        if self.missing:
            lines.append(f"In the model but not in the checkpoint ({len(self.missing)}):")
            lines += [f"  {k}" for k in self.missing]
        if self.unexpected:
            lines.append(f"In the checkpoint but not in the model ({len(self.unexpected)}):")
            lines += [f"  {k}" for k in self.unexpected]
        if self.shape_mismatches:
            lines.append(f"Shape mismatches ({len(self.shape_mismatches)}): key: checkpoint vs model")
            lines += [f"  {k}: {tuple(a)} vs {tuple(b)}" for k, a, b in self.shape_mismatches]
        return lines

    def _message(self) -> str:
        return "\n".join([self._summary(), *self._listing(), *self.hints])

    def headline(self) -> str:
        """The summary, the first mismatch and the hints, on one line (the keys are in ``details``)."""
        first = ""
        if self.shape_mismatches:
            k, a, b = self.shape_mismatches[0]
            first = f" First shape mismatch: {k}: {tuple(a)} in the checkpoint vs {tuple(b)} in the model."
        elif self.missing:
            first = f" First missing: {self.missing[0]}."
        elif self.unexpected:
            first = f" First unexpected: {self.unexpected[0]}."
        return " ".join([self._summary()[:-1] + " (listed above)." + first, *self.hints])

    def details(self) -> str:
        return "\n".join(self._listing())


@dataclass
class Conversion:
    """The result of ``convert_checkpoint``.

    Attributes:
        state_dict: our key -> tensor, loadable with ``model.load_state_dict(..., strict=True)``
            (unless ``left_at_init`` is non-empty: then with ``strict=False``).
        layout: the detected source layout ("msmformer", "ucn", "ours").
        left_at_init: model keys not in the checkpoint (``backbone_only`` only).
        ignored: checkpoint keys outside the backbone, dropped (``backbone_only`` only).
        filled: BatchNorm ``num_batches_tracked`` counters absent from an old checkpoint,
            set to 0 (they do not change any output).
        backbone_only: whether only the backbone was taken from the checkpoint.
    """

    state_dict: Dict[str, torch.Tensor]
    layout: str
    backbone_only: bool = False
    left_at_init: List[str] = field(default_factory=list)
    ignored: List[str] = field(default_factory=list)
    filled: List[str] = field(default_factory=list)


def extract_state_dict(checkpoint: Mapping[str, Any]) -> Dict[str, Any]:
    """The state_dict inside a loaded checkpoint: ``{"model": sd, ...}``,
    ``{"state_dict": sd, ...}``, or a plain state_dict."""
    if not isinstance(checkpoint, Mapping):
        raise ValueError(f"expected a dict checkpoint, got {type(checkpoint).__name__}")
    for key in ("model", "state_dict"):
        if isinstance(checkpoint.get(key), Mapping):
            return dict(checkpoint[key])
    return dict(checkpoint)


def _strip_ddp_prefix(state_dict: Mapping[str, Any]) -> Dict[str, Any]:
    if state_dict and all(k.startswith(_DDP) for k in state_dict):
        return {k[len(_DDP):]: v for k, v in state_dict.items()}
    return dict(state_dict)


def detect_layout(state_dict: Mapping[str, Any]) -> str:
    """"msmformer" (the authors' detectron2 checkpoints), "ucn" (UCN backbone
    checkpoints) or "ours". A ``module.`` prefix on every key is ignored."""
    keys = list(_strip_ddp_prefix(state_dict))
    if any(k.startswith(_MSMFORMER_BACKBONE) for k in keys):
        return "msmformer"
    if keys and all(k.startswith(_UCN_PREFIXES) for k in keys):
        return "ucn"
    return "ours"


def _rename(key: str, layout: str) -> str:
    if layout == "msmformer" and key.startswith(_MSMFORMER_BACKBONE):
        return _BACKBONE + key[len(_MSMFORMER_BACKBONE):]
    if layout == "ucn":
        return _BACKBONE + key
    return key


def rename_to_ours(state_dict: Mapping[str, Any]) -> Tuple[str, Dict[str, Any]]:
    """(layout, ``state_dict`` with our key names), without checking it against a model."""
    flat = _strip_ddp_prefix(state_dict)
    layout = detect_layout(flat)
    return layout, {_rename(k, layout): v for k, v in flat.items()}


def _as_tensor(key: str, value: Any, source: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value)
    where = f"{source}: " if source else ""
    raise ValueError(f"{where}checkpoint entry {key!r} is a {type(value).__name__}, not a tensor")


def _num_layers(keys) -> Optional[int]:
    found = {int(m.group(1)) for k in keys for m in [_LAYER_KEY.match(k)] if m}
    return max(found) + 1 if found else None


def convert_checkpoint(
    state_dict: Mapping[str, Any],
    model: nn.Module,
    *,
    backbone_only: bool = False,
    source: str = "",
) -> Conversion:
    """Map ``state_dict`` (any of ``LAYOUTS``) onto ``model``'s keys, strictly.

    Args:
        state_dict: the checkpoint's tensors (see ``extract_state_dict``).
        model: the model to load into (only its ``state_dict()`` keys and shapes are read).
        backbone_only: take only the model's ``backbone.*`` tensors from the checkpoint;
            the rest of the model stays at initialisation (``Conversion.left_at_init``) and
            checkpoint tensors outside the backbone are dropped (``Conversion.ignored``).
        source: a name for messages (e.g. the file path).

    Raises:
        CheckpointMismatchError: keys missing or left over, or shapes differ.
    """
    flat = _strip_ddp_prefix(state_dict)
    layout = detect_layout(flat)
    converted: Dict[str, torch.Tensor] = {}
    for key, value in flat.items():
        converted[_rename(key, layout)] = _as_tensor(key, value, source)

    target = model.state_dict()
    wanted = set(target)
    ignored: List[str] = []
    left_at_init: List[str] = []
    if backbone_only:
        wanted = {k for k in target if k.startswith(_BACKBONE)}
        left_at_init = sorted(set(target) - wanted)
        ignored = sorted(k for k in converted if not k.startswith(_BACKBONE))
        converted = {k: v for k, v in converted.items() if k.startswith(_BACKBONE)}

    filled = sorted(
        k for k in wanted - set(converted)
        if k.endswith(".num_batches_tracked") and k[: -len("num_batches_tracked")] + "running_mean" in converted
    )
    for k in filled:
        converted[k] = torch.zeros_like(target[k])

    missing = sorted(wanted - set(converted))
    unexpected = sorted(set(converted) - wanted)
    shapes = [
        (k, tuple(converted[k].shape), tuple(target[k].shape))
        for k in sorted(wanted & set(converted))
        if tuple(converted[k].shape) != tuple(target[k].shape)
    ]
    if missing or unexpected or shapes:
        raise CheckpointMismatchError(
            missing=missing,
            unexpected=unexpected,
            shape_mismatches=shapes,
            source=source,
            layout=layout,
            hints=_hints(layout, backbone_only, missing, converted, target),
        )
    return Conversion(
        state_dict=converted,
        layout=layout,
        backbone_only=backbone_only,
        left_at_init=left_at_init,
        ignored=ignored,
        filled=filled,
    )


def _hints(layout, backbone_only, missing, converted, target) -> List[str]:
    hints = []
    if layout == "ucn" and not backbone_only and missing and all(k.startswith(_BACKBONE) for k in converted):
        hints.append(
            "This is a UCN backbone checkpoint: it holds no pixel decoder or transformer decoder. "
            "To initialise only the backbone from it, pass --backbone-only (backbone_only=True); "
            "the rest of the model is then left at initialisation."
        )
    ckpt_layers, model_layers = _num_layers(converted), _num_layers(target)
    if ckpt_layers is not None and model_layers is not None and ckpt_layers != model_layers:
        hints.append(
            f"The checkpoint has {ckpt_layers} transformer decoder layers, the model {model_layers}: "
            f"override model.transformer_decoder.num_layers={ckpt_layers}."
        )
    if any(k.startswith(_BACKBONE + "stem.") for k in converted) != any(k.startswith(_BACKBONE + "stem.") for k in target):
        hints.append(
            "The checkpoint and the model have different backbones (ResNet-50 vs UCN ResNet34-8s): "
            "use configs/tabletop/msmformer_rgb.py for RGB checkpoints and msmformer_rgbd*.py for RGB-D ones."
        )
    return hints


def convert_published_state_dict(
    state_dict: Mapping[str, Any], model: nn.Module, *, backbone_only: bool = False, source: str = ""
) -> Dict[str, torch.Tensor]:
    """``convert_checkpoint(...).state_dict``: our key -> tensor for ``model``.

    Raises:
        CheckpointMismatchError: see ``convert_checkpoint``.
    """
    return convert_checkpoint(state_dict, model, backbone_only=backbone_only, source=source).state_dict


def save_converted(conversion: Conversion, path: str, *, source: str = "", config: str = "") -> None:
    """Write ``{"model": state_dict, "__meta__": {...}}`` to ``path`` atomically.

    ``__meta__`` records where the weights came from ("converted_from", "layout",
    "config") and, for a backbone-only conversion, the keys left at initialisation. The
    file loads with ``Checkpointer`` (``weights_only=True``) and ``--weights``.
    """
    meta = {
        "converted_from": str(source),
        "layout": conversion.layout,
        "config": str(config),
        "backbone_only": conversion.backbone_only,
        "left_at_init": list(conversion.left_at_init),
        "ignored": list(conversion.ignored),
        "filled": list(conversion.filled),
    }
    data = {"model": conversion.state_dict, "__meta__": meta}
    atomic_write(path, lambda f: torch.save(data, f))
