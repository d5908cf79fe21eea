"""TestTimeWrapper: run a segmenter at its test-time input size and refine its masks at the
frame's own resolution: their outlines with the frame's colour and depth edges (optional), and
with the frame's table plane (msm-segment's default for real frames)."""
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import nn

from msm_plugin.data.transforms import letterbox_rgbd, resize_rgbd
from msm_plugin.registry import META_ARCH_REGISTRY
from msm_plugin.structures import check_inputs, model_input
from msm_plugin.utils.arrays import as_numpy
from msm_plugin.utils.errors import UserInputError

from .notes import dropped_ids_note

__all__ = ["TestTimeWrapper", "trained_model"]

_INNER = "model."


def _strip_inner_prefix(module, state_dict, prefix, local_metadata) -> None:
    # the wrapper adds no tensors: its state dict is the wrapped model's, under the same names
    for key in [k for k in state_dict if k.startswith(prefix + _INNER)]:
        state_dict[prefix + key[len(prefix + _INNER):]] = state_dict.pop(key)


def _add_inner_prefix(module, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                      error_msgs) -> None:
    for key in [k for k in state_dict if k.startswith(prefix)]:
        state_dict[prefix + _INNER + key[len(prefix):]] = state_dict.pop(key)


def _hwc(x: torch.Tensor) -> np.ndarray:
    """(C, H, W) tensor -> contiguous (H, W, C) array, as the frame's own arrays are laid out."""
    return np.ascontiguousarray(as_numpy(x).transpose(1, 2, 0))


@META_ARCH_REGISTRY.register()
class TestTimeWrapper(nn.Module):
    """A trained segmenter as msm-segment runs it: at ``input_size``, then (optionally) its
    masks refined with the table plane at the input's full resolution.

    ``model`` is any model of the inference contract of docs/CONTRACTS.md (MSMFormer, UCN, a
    ZoomInRefiner of two of them, an ONNX runner). Per input dict (image and XYZ at the
    frame's size): image and XYZ are resized to ``input_size`` (bilinear / nearest, as the
    data mapper resizes training samples): with ``keep_aspect`` (the default) scaled by one
    factor to fit inside it and padded at the bottom/right to it (zeros: no depth; the
    model input's "image_size" is the frame's (h', w') there, so the model normalises the
    padding to 0 as it does its own size_divisibility padding, finds no object in it and
    crops it off its outputs before resizing them; a ZoomInRefiner cuts its crops from that
    region), else squeezed to it. The model runs with outputs at the input's "height" x
    "width", and with a ``table_refiner`` the model's final label map (its
    ``refined_label_map`` when it has one, else ``label_map``) is refined with the input's
    full-resolution XYZ (:class:`TableRefiner`). With an ``edge_refiner`` the outlines of that
    label map are snapped to the full-resolution frame's colour and depth edges
    (:class:`EdgeRefiner`) before the table refiner, and with a ``final_edge_refiner`` the
    outlines of the result once more (after the table refiner, whose outlines follow the depth).

    Each output dict is the model's, plus, with any refiner: ``"refined_label_map"``
    (H, W) int64 and ``"refined_instances"`` ``{"masks": (N, H, W) bool, "scores": (N,)
    float}`` (row k is id k + 1; replacing a ZoomInRefiner's), and ``"table_plane"``, the
    frame's TablePlane (fitted once, None without one or without a table refiner), and
    ``"stage_label_maps"``: {stage: (H, W) int64 NumPy label map} of each stage that ran, in
    order: "model" (the refiners' input), "edges", "table" (when a plane was found),
    "final_edges", and ``"notes"``: a list of ``{"stage", "reason", "message"}`` dicts of
    strings (msm_plugin.modeling.test_time.notes; the model's own first, e.g. a ZoomInRefiner's),
    one per stage that found no table plane or dropped more than half of the objects it
    received, so that no stage drops everything without saying so. The evaluator scores
    ``refined_label_map`` as "uois+".

    The wrapper has no tensors of its own and its state dict is the model's (same names), so a
    checkpoint of the model loads into it and vice versa. In training mode it is the model
    (tools/train_net.py trains :func:`trained_model` of it).

    Padding goes at the bottom and right, not centred: the frame keeps its origin, so one
    "image_size" (h', w') describes it and the models reuse the crop they make for their
    size_divisibility padding, which is at the bottom/right too (the network saw such zero
    rows in training: 240 rows pad to 256). A frame of ``input_size``'s aspect (640 x 480 at
    240 x 320) is not padded: its input is exactly the squeezed one.

    Args:
        model: the segmenter.
        input_size: (h, w) the model runs at, or None for the input's own size.
        keep_aspect: fit the frame inside ``input_size`` and pad it (True), or squeeze it
            to ``input_size`` (False: the behaviour before padding, for comparison).
        table_refiner: a TableRefiner, or None to keep the model's masks.
        edge_refiner: an EdgeRefiner for the model's label map (before the table refiner), or
            None to keep the model's outlines.
        final_edge_refiner: an EdgeRefiner for the final label map (after the table
            refiner), or None.
    """

    def __init__(self, *, model: nn.Module, input_size: Optional[Sequence[int]] = None, table_refiner=None,
                 edge_refiner=None, final_edge_refiner=None, keep_aspect: bool = True):
        super().__init__()
        if input_size is not None and (len(input_size) != 2 or min(int(s) for s in input_size) < 1):
            raise ValueError(f"TestTimeWrapper: input_size must be (h, w) >= 1, got {input_size}")
        self.model = model
        self.input_size = None if input_size is None else tuple(int(s) for s in input_size)
        if not isinstance(keep_aspect, (bool, np.bool_)):
            raise UserInputError(f"TestTimeWrapper: keep_aspect (model.keep_aspect in a config) must be true or "
                                 f"false, got {keep_aspect!r}")
        self.keep_aspect = bool(keep_aspect)
        self.table_refiner = table_refiner
        self.edge_refiner = edge_refiner
        self.final_edge_refiner = final_edge_refiner
        self.register_state_dict_post_hook(_strip_inner_prefix)
        self.register_load_state_dict_pre_hook(_add_inner_prefix)

    def with_stages(self, **changes) -> "TestTimeWrapper":
        """A wrapper of the same model with the same test-time stages, except those in
        ``changes`` (any of input_size, keep_aspect, table_refiner, edge_refiner, final_edge_refiner)."""
        stages = dict(input_size=self.input_size, keep_aspect=self.keep_aspect, table_refiner=self.table_refiner,
                      edge_refiner=self.edge_refiner, final_edge_refiner=self.final_edge_refiner)
        unknown = sorted(set(changes) - set(stages))
        if unknown:
            raise TypeError(f"TestTimeWrapper.with_stages: unknown stage(s) {unknown}; expected {sorted(stages)}")
        stages.update(changes)
        return TestTimeWrapper(model=self.model, **stages)

    def forward(self, batched_inputs: List[Dict[str, Any]]):
        if self.training:
            return self.model(batched_inputs)
        has_xyz = check_inputs(batched_inputs, use_xyz=None, where="TestTimeWrapper")
        if self.table_refiner is not None and not has_xyz:
            raise ValueError("TestTimeWrapper: the table refiner needs 'xyz' in every input")
        with torch.no_grad():
            outputs = self.model([self._resized(x) for x in batched_inputs])
            if self.table_refiner is None and self.edge_refiner is None and self.final_edge_refiner is None:
                return outputs
            return [self._refine(x, out) for x, out in zip(batched_inputs, outputs)]

    def _resized(self, x: Dict[str, Any]) -> Dict[str, Any]:
        """The model's input: ``x`` at ``input_size`` (fitted and padded with ``keep_aspect``,
        its "image_size" the frame's region then), outputs asked at x's height x width."""
        size = tuple(x["image"].shape[-2:])
        if self.input_size is None or self.input_size == size:
            return x
        device = x["image"].device
        bgr = _hwc(x["image"])
        xyz = None if x.get("xyz") is None else _hwc(x["xyz"])
        content = self.input_size
        if self.keep_aspect:
            bgr, xyz, content = letterbox_rgbd(bgr, xyz, self.input_size)
        else:
            bgr, xyz = resize_rgbd(bgr, xyz, self.input_size)
        out = {k: v for k, v in x.items() if k != "image_size"}  # the frame's own, if any, is replaced
        out.update(model_input(bgr, xyz, height=x.get("height", size[0]), width=x.get("width", size[1]),
                               device=device))
        if content != self.input_size:
            out["image_size"] = content
        return out

    def _refine(self, x: Dict[str, Any], out: Dict[str, Any]) -> Dict[str, Any]:
        if out.get("refined_label_map") is not None:  # a ZoomInRefiner's: refine the final masks
            label = out["refined_label_map"]
            scores = out["refined_instances"]["scores"]
        else:
            label = out["label_map"]
            scores = out["instances"]["scores"]
        xyz = _hwc(x["xyz"]) if "xyz" in x else None
        size = tuple(x["image"].shape[-2:])
        if tuple(label.shape[-2:]) != size:
            raise ValueError(f"TestTimeWrapper: the refiners work at the input's size {size}; "
                             f"the outputs were asked at {tuple(label.shape[-2:])} (height, width)")
        # id j + 1 is the j-th instance (the model's label map is painted in score order)
        scores = {j + 1: float(s) for j, s in enumerate(as_numpy(scores).tolist())}
        refined = as_numpy(label).astype(np.int64)
        stages = {"model": refined}  # each stage's label map, in order (score_frames scores them)
        bgr = None  # the full-resolution colour the refiners read (edges; the table refiner's joins), made once
        if self.edge_refiner is not None or self.final_edge_refiner is not None or self.table_refiner is not None:
            bgr = np.clip(_hwc(x["image"]), 0, 255).astype(np.uint8)
        notes = list(out.get("notes") or [])  # the model's own (a ZoomInRefiner's), then each stage's
        if self.edge_refiner is not None:
            refined = stages["edges"] = self._edges(self.edge_refiner, "edges", refined, bgr, xyz, notes)
        plane = None
        if self.table_refiner is not None:
            table = self.table_refiner.refine(refined, xyz, scores, bgr=bgr)
            notes += table.report.notes()
            plane = table.plane
            if plane is not None:
                refined, scores = table.label_map, table.scores
                stages["table"] = refined
        if self.final_edge_refiner is not None:
            refined = stages["final_edges"] = self._edges(self.final_edge_refiner, "final_edges", refined, bgr, xyz,
                                                          notes)
        refined = torch.from_numpy(refined).to(label.device)
        ids = torch.arange(1, int(refined.max()) + 1 if refined.numel() else 1, device=refined.device)
        result = dict(out)
        result["refined_label_map"] = refined
        result["refined_instances"] = {
            "masks": refined[None] == ids.view(-1, 1, 1),
            "scores": torch.tensor([scores.get(int(i), 0.0) for i in ids], dtype=torch.float32, device=refined.device),
        }
        result["table_plane"] = plane
        result["stage_label_maps"] = stages
        result["notes"] = notes
        return result

    @staticmethod
    def _edges(refiner, stage: str, label: np.ndarray, bgr: np.ndarray, xyz, notes: List[Dict[str, str]]
               ) -> np.ndarray:
        """``refiner``'s (an EdgeRefiner's) label map of ``label``; a note in ``notes`` when it
        voted most of the objects away."""
        out = refiner(label, bgr, xyz)
        notes += dropped_ids_note(stage, len(np.unique(label[label > 0])), len(np.unique(out[out > 0])),
                                  f"the edge refiner ({stage})")
        return out



def trained_model(model: nn.Module) -> nn.Module:
    """The part of ``model`` that training updates: a TestTimeWrapper's model, else ``model``."""
    return model.model if isinstance(model, TestTimeWrapper) else model
