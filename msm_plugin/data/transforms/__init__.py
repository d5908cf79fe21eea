"""Pure augmentation functions on numpy arrays; randomness from a numpy Generator argument."""
from .color import chromatic_jitter
from .crop import crop_resize, zoom_in_box, zoom_in_crop
from .depth import ellipse_dropout, gamma_depth_noise, gaussian_process_noise
from .geometry import depth_to_xyz, fit_size, letterbox_rgbd, resize_rgbd, resize_sample
from .scale import horizontal_flip, random_scale_crop

__all__ = [
    "chromatic_jitter", "crop_resize", "zoom_in_box", "zoom_in_crop", "ellipse_dropout",
    "gamma_depth_noise", "gaussian_process_noise", "depth_to_xyz", "fit_size", "letterbox_rgbd", "resize_rgbd",
    "resize_sample", "horizontal_flip", "random_scale_crop",
]
