"""The data structures every model and the data side share: the model input batch
(inputs.py), integer label maps (label_map.py) and the pinhole camera (camera.py)."""
from .camera import Camera, CameraError
from .inputs import ImageBatch, batch_inputs, check_inputs, clean_xyz, content_size, model_input, pad_to, padded_size
from .label_map import (
    contiguous_labels,
    filter_labels_by_depth,
    label_map_to_masks,
    masks_to_label_map,
    renumber_labels,
    resize_nearest,
)

__all__ = [
    "Camera",
    "CameraError",
    "ImageBatch",
    "batch_inputs",
    "check_inputs",
    "clean_xyz",
    "content_size",
    "contiguous_labels",
    "filter_labels_by_depth",
    "label_map_to_masks",
    "masks_to_label_map",
    "model_input",
    "pad_to",
    "padded_size",
    "renumber_labels",
    "resize_nearest",
]
