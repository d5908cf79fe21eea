"""ZoomInRefiner: a first-stage segmenter, then a second-stage segmenter on a zoomed crop of
each first-stage object (the "+ zoom-in" rows of the published tables)."""
from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from msm_plugin.registry import META_ARCH_REGISTRY
from msm_plugin.structures import (
    check_inputs,
    clean_xyz,
    content_size,
    filter_labels_by_depth,
    label_map_to_masks,
    renumber_labels,
    resize_nearest,
)
from msm_plugin.structures.crops import crop_rgbd, pad_boxes, tight_boxes

from ..test_time.notes import drops_most, make_note

from .paste import filter_crop_labels, filter_crop_labels_with_free, paste_crop_labels, paste_order, paste_unrefined


@META_ARCH_REGISTRY.register()
class ZoomInRefiner(nn.Module):
    """Two-stage inference: segment, crop each object, segment the crops, paste back.

    Both stages are any models that obey the inference contract of docs/CONTRACTS.md:
    ``model(list of {"image": (3, H, W) uint8 BGR, "xyz": (3, H, W), "height", "width"})``
    returns a list of ``{"instances", "label_map": (H, W) int64, "confidence"}``. Only
    ``label_map`` of either stage is used. Inputs are checked by
    ``msm_plugin.structures.check_inputs`` (XYZ optional, for all inputs or none) and XYZ is
    cleaned by ``clean_xyz`` (missing depth as 0) before cropping.

    Per image (its "image_size" region when the input has one: the rest is padding, which the
    first stage's outputs leave out and no crop reaches): the first-stage label map goes
    through the depth filter (when XYZ is given and ``depth_filter_threshold`` is set); each
    remaining object gets its tight box padded by ``padding`` x the box width in x and x its
    height in y, clipped to the image (that region); RGB and XYZ
    are cropped and resized to ``crop_size`` (bilinear), the object's mask too (nearest); all
    crops of a batch run through the second stage together (``max_crops_per_batch`` at a
    time). A crop instance is kept if >= ``overlap_threshold`` of its pixels fall inside the
    crop's first-stage mask; crops are pasted back (nearest) farthest first by mean depth so
    nearer objects win (by box area, largest first, without XYZ), and ids are renumbered.
    With ``keep_unrefined``, an object of which no crop instance is kept keeps its
    first-stage pixels that no pasted instance claims, when they are at least
    ``overlap_threshold`` of it (``paste_unrefined``); without it (the published rule) it is
    dropped. With ``min_inside``, a crop instance is also kept when at least that fraction of
    it lies inside the crop's mask and at least ``overlap_threshold`` inside the mask or on
    pixels no first-stage object covers (``filter_crop_labels_with_free``): the zoom-in's whole
    view of an object that the first stage joined, in part, to its neighbour's mask (a white
    bowl beside a teal one, under one first-stage mask that covers a third of it).

    Each output dict is the first stage's, unchanged, plus ``"refined_label_map"`` (H, W)
    int64, ``"refined_instances"`` ``{"masks": (N, H, W) bool, "scores": (N,) float}``
    (scores are 1.0: the label map carries no per-object score) and ``"notes"``: the first
    stage's (if any), then a "zoom_in" note (msm_plugin.modeling.test_time.notes) when the
    refined map holds under half of the first stage's objects (dropped by the depth filter,
    or their crops kept no instance and their masks were not given back).

    Inference only: train the two stages separately.

    Args:
        first_stage: model run on the full images.
        second_stage: model run on the crops (the published zoom-in network).
        crop_size: side of the square crops (224).
        padding: box padding fraction on each side (0.25).
        overlap_threshold: minimum fraction of a crop instance inside the crop's mask (0.5).
        depth_filter_threshold: minimum valid-depth fraction of a first-stage object, or
            None to skip the filter (0.5 OCID / demo, 0.8 OSD).
        max_crops_per_batch: crops per second-stage call, or None for all at once.
        keep_unrefined: keep the first-stage mask of an object whose crop keeps no instance
            (False: drop it, as the published pipeline does; msm-segment's Predictor: True).
        min_inside: None (the published rule) or the least fraction inside the crop's mask of
            an instance kept because the rest of it lies on uncovered pixels (msm-segment's
            Predictor: 0.3). ``keep_unrefined`` counts only the instances the published rule keeps.
        keep_without_depth: an object the depth filter takes out is not cropped but keeps its
            first-stage pixels that no refined mask claims, when they are at least
            ``overlap_threshold`` of it (False: dropped, as published; msm-segment's Predictor:
            True). At close range a RealSense sees no depth on what is nearer than its minimum
            range, a large box filling the view; black and glossy objects lose depth too: the
            missing depth is no evidence that the object is absent.
    """

    def __init__(
        self,
        *,
        first_stage: nn.Module,
        second_stage: nn.Module,
        crop_size: int = 224,
        padding: float = 0.25,
        overlap_threshold: float = 0.5,
        depth_filter_threshold: Optional[float] = 0.5,
        max_crops_per_batch: Optional[int] = None,
        keep_unrefined: bool = False,
        min_inside: Optional[float] = None,
        keep_without_depth: bool = False,
    ):
        super().__init__()
        if crop_size < 1:
            raise ValueError(f"crop_size must be >= 1, got {crop_size}")
        if not 0.0 <= overlap_threshold <= 1.0:
            raise ValueError(f"overlap_threshold must be in [0, 1], got {overlap_threshold}")
        if max_crops_per_batch is not None and max_crops_per_batch < 1:
            raise ValueError(f"max_crops_per_batch must be >= 1, got {max_crops_per_batch}")
        self.first_stage = first_stage
        self.second_stage = second_stage
        self.crop_size = crop_size
        self.padding = padding
        self.overlap_threshold = overlap_threshold
        self.depth_filter_threshold = depth_filter_threshold
        self.max_crops_per_batch = max_crops_per_batch
        self.keep_unrefined = keep_unrefined
        if min_inside is not None and not 0.0 <= min_inside <= 1.0:
            raise ValueError(f"min_inside must be None or in [0, 1], got {min_inside}")
        self.min_inside = min_inside
        self.keep_without_depth = keep_without_depth

    def forward(self, batched_inputs: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
        if self.training:
            raise RuntimeError(
                "ZoomInRefiner is inference-only; train the first and second stages separately"
            )
        check_inputs(batched_inputs, use_xyz=None, where="ZoomInRefiner")
        with torch.no_grad():
            outputs = self.first_stage(batched_inputs)
            crops = [self._make_crops(x, o) for x, o in zip(batched_inputs, outputs)]
            crop_labels = self._run_second_stage(crops)
            results = []
            for output, crop, labels in zip(outputs, crops, crop_labels):
                refined, found, back = self._paste(crop, labels)
                result = dict(output)
                result["refined_label_map"] = refined
                result["notes"] = list(output.get("notes") or []) + self._notes(crop, found, back)
                masks = label_map_to_masks(refined)
                result["refined_instances"] = {
                    "masks": masks,
                    "scores": torch.ones(masks.shape[0], device=refined.device),
                }
                results.append(result)
        return results

    def _make_crops(self, inputs: Dict[str, Any], output: Dict[str, Any]) -> Dict[str, Any]:
        if "label_map" not in output:
            raise KeyError("ZoomInRefiner: the first stage's output has no 'label_map'")
        label_map = output["label_map"]
        device = label_map.device
        # the frame the first stage saw, without its padding (an "image_size" region): the first
        # stage's label map covers that region only, and no crop reaches into the padding
        height, width = content_size(inputs)
        image = inputs["image"][:, :height, :width].to(device)  # (3, H, W) uint8, checked in forward
        xyz = inputs.get("xyz")
        xyz = clean_xyz(xyz[:, :height, :width].to(device).float()) if xyz is not None else None
        out_size = tuple(label_map.shape[-2:])
        if out_size != (height, width):
            label_map = resize_nearest(label_map, height=height, width=width)
        received = int(torch.unique(label_map[label_map > 0]).numel())  # the first stage's objects
        no_depth = torch.zeros_like(label_map)
        if xyz is not None and self.depth_filter_threshold is not None:
            filtered = filter_labels_by_depth(label_map, xyz, self.depth_filter_threshold)
            no_depth = renumber_labels(torch.where(filtered > 0, torch.zeros_like(label_map), label_map))
            label_map = filtered
        label_map = renumber_labels(label_map)
        masks = label_map_to_masks(label_map)
        boxes = pad_boxes(tight_boxes(masks), padding=self.padding, height=height, width=width)
        rgb, crop_xyz, crop_labels = crop_rgbd(image, xyz, label_map, boxes, size=self.crop_size)
        crop_masks = crop_labels == torch.arange(1, masks.shape[0] + 1, device=device).view(-1, 1, 1)
        return {
            "rgb": rgb,
            "xyz": crop_xyz,
            "masks": crop_masks,
            "free": crop_labels == 0,  # pixels no first-stage object covers
            "boxes": boxes,
            "label_map": label_map,
            "no_depth": no_depth,  # (H, W) the objects the depth filter took out, ids 1..K
            "image_size": (height, width),
            "out_size": out_size,
            "received": received,
        }

    def _run_second_stage(self, crops: List[Dict[str, Any]]) -> List[Tensor]:
        inputs = []
        for crop in crops:
            for i in range(crop["rgb"].shape[0]):
                item = {"image": crop["rgb"][i], "height": self.crop_size, "width": self.crop_size}
                if crop["xyz"] is not None:
                    item["xyz"] = crop["xyz"][i]
                inputs.append(item)
        chunk = self.max_crops_per_batch or max(len(inputs), 1)
        labels = []
        for start in range(0, len(inputs), chunk):
            for out in self.second_stage(inputs[start : start + chunk]):
                label = out["label_map"]
                if tuple(label.shape[-2:]) != (self.crop_size, self.crop_size):
                    label = resize_nearest(label, height=self.crop_size, width=self.crop_size)
                labels.append(label.long())
        per_image, start = [], 0
        for crop in crops:
            n = crop["rgb"].shape[0]
            if n:
                device = crop["boxes"].device
                per_image.append(torch.stack([x.to(device) for x in labels[start : start + n]]))
            else:
                per_image.append(crop["masks"].long())
            start += n
        return per_image

    def _notes(self, crop: Dict[str, Any], found: int, back: int = 0) -> List[Dict[str, str]]:
        """[a "dropped_most_objects" note] when the zoom-in kept under half of the first
        stage's objects (the depth filter's and the empty crops' together), else []."""
        received, cropped = crop["received"], crop["masks"].shape[0]
        if not drops_most(received, received - found):
            return []
        causes = []
        if received - cropped > back:  # only with a depth filter
            causes.append(f"{received - cropped - back} with valid depth on under {self.depth_filter_threshold:.0%} "
                          "of their pixels")
        if cropped + back > found:
            causes.append(f"{cropped + back - found} whose crops kept no instance")
        return [make_note("zoom_in", "dropped_most_objects", f"the zoom-in dropped {received - found} of the first "
                          f"stage's {received} objects ({', '.join(causes)})")]

    def _paste(self, crop: Dict[str, Any], crop_labels: Tensor) -> Tuple[Tensor, int, int]:
        """The refined label map of one image, how many of the first stage's objects it holds (an
        instance the published rule keeps, or the object's own first-stage mask given back), and
        how many of those are objects without depth given back (``keep_without_depth``)."""
        height, width = crop["image_size"]
        kept = filter_crop_labels(crop_labels, crop["masks"], threshold=self.overlap_threshold)
        pasted = kept
        if self.min_inside is not None:
            extra = filter_crop_labels_with_free(crop_labels, crop["masks"], crop["free"],
                                                 threshold=self.overlap_threshold, min_inside=self.min_inside)
            pasted = torch.where(kept > 0, kept, extra)
        order = paste_order(pasted, crop["boxes"], crop["xyz"])
        refined = paste_crop_labels(pasted, crop["boxes"], order, height=height, width=width)
        # (N,) crops that kept an instance of their object (min_inside's extra ones are neighbours)
        found = (kept > 0).flatten(1).any(dim=1)
        if self.keep_unrefined:
            claimed = refined > 0
            refined = paste_unrefined(refined, crop["label_map"], kept, threshold=self.overlap_threshold)
            back = torch.unique(crop["label_map"][(refined > 0) & ~claimed])  # objects given their own mask back
            back = back[back > 0] - 1
            found[back] = True
        if self.keep_without_depth and int(crop["no_depth"].max()) > 0:
            k = int(crop["no_depth"].max())
            none_kept = torch.zeros((k, 1, 1), dtype=torch.long, device=refined.device)
            before = int(refined.max())
            refined = paste_unrefined(refined, crop["no_depth"], none_kept, threshold=self.overlap_threshold)
            extra_found = int(refined.max()) - before
        else:
            extra_found = 0
        if crop["out_size"] != (height, width):
            refined = renumber_labels(
                resize_nearest(refined, height=crop["out_size"][0], width=crop["out_size"][1])
            )
        return refined, int(found.sum()) + extra_found, extra_found
