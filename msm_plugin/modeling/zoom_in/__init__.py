"""Zoom-in refinement: crop each first-stage object, segment the crop, paste back (the crop
geometry, shared with the training crops, is ``msm_plugin.structures.crops``)."""
from msm_plugin.structures.crops import crop_and_resize, pad_boxes, tight_boxes

from .paste import filter_crop_labels, filter_crop_labels_with_free, paste_crop_labels, paste_order, paste_unrefined
from .refiner import ZoomInRefiner

__all__ = [
    "ZoomInRefiner",
    "crop_and_resize",
    "filter_crop_labels",
    "filter_crop_labels_with_free",
    "pad_boxes",
    "paste_crop_labels",
    "paste_order",
    "paste_unrefined",
    "tight_boxes",
]
