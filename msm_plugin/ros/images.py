"""sensor_msgs/Image and CameraInfo <-> numpy, in place of cv_bridge (not available as a wheel).

Every decoding error is a BadInput whose ``cause`` names the kind of problem (the node logs
each cause once)."""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo, Image

from msm_plugin.data.io import depth_to_metres

__all__ = ["BadInput", "COLOR_ENCODINGS", "DEPTH_ENCODINGS", "image_to_array", "color_to_bgr", "depth_to_m",
           "camera_info_intrinsics", "array_to_image"]

# encoding -> (numpy dtype, channels); colour ones are turned into BGR
COLOR_ENCODINGS = {"bgr8": (np.uint8, 3), "rgb8": (np.uint8, 3), "bgra8": (np.uint8, 4), "rgba8": (np.uint8, 4)}
# 16UC1 / mono16: millimetres (RealSense, Azure Kinect); 32FC1: metres (Fetch / OpenNI "depth_registered")
DEPTH_ENCODINGS = {"16UC1": (np.uint16, 1), "mono16": (np.uint16, 1), "32FC1": (np.float32, 1)}
_ENCODINGS = {**COLOR_ENCODINGS, **DEPTH_ENCODINGS}


class BadInput(ValueError):
    """An input message the node cannot use; ``cause`` is a short key (one log line per cause)."""

    def __init__(self, cause: str, message: str):
        super().__init__(message)
        self.cause = cause


def image_to_array(msg: Image, allowed: dict, what: str) -> np.ndarray:
    """(H, W) or (H, W, C) array of an Image with one of the ``allowed`` encodings (a copy)."""
    if msg.encoding not in allowed:
        raise BadInput(f"{what} encoding {msg.encoding}",
                       f"{what} image has encoding {msg.encoding!r}; expected one of {', '.join(allowed)}")
    dtype, channels = allowed[msg.encoding]
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w = int(msg.height), int(msg.width)
    row = w * channels * dtype.itemsize
    if h == 0 or w == 0:
        raise BadInput(f"{what} empty", f"{what} image is empty ({w}x{h})")
    if msg.step < row or len(msg.data) < h * msg.step:
        raise BadInput(f"{what} layout", f"{what} image is {w}x{h} {msg.encoding} with step {msg.step} but holds "
                                         f"{len(msg.data)} bytes")
    rows = np.frombuffer(msg.data, np.uint8, count=h * msg.step).reshape(h, msg.step)[:, :row]
    a = np.ascontiguousarray(rows).view(dtype).reshape((h, w, channels) if channels > 1 else (h, w))
    return a.astype(dtype.newbyteorder("="), copy=True)


def color_to_bgr(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 BGR of a bgr8 / rgb8 / bgra8 / rgba8 image."""
    a = image_to_array(msg, COLOR_ENCODINGS, "colour")
    if msg.encoding.startswith("rgb"):
        a = a[..., 2::-1]
    return np.ascontiguousarray(a[..., :3])


def depth_to_m(msg: Image) -> np.ndarray:
    """(H, W) float32 metres of a 16UC1 / mono16 (millimetres) or 32FC1 (metres) depth image,
    0 where depth is missing (as msm-segment reads depth files)."""
    return depth_to_metres(image_to_array(msg, DEPTH_ENCODINGS, "depth"))


def camera_info_intrinsics(msg: CameraInfo) -> dict:
    """{"fx", "fy", "cx", "cy"} from K (row-major 3x3), plus "width"/"height" when the message
    gives them (drivers that leave them 0 are not checked against the image size)."""
    k = [float(v) for v in msg.k]
    camera = {"fx": k[0], "fy": k[4], "cx": k[2], "cy": k[5]}
    if msg.width > 0 and msg.height > 0:
        camera.update(width=int(msg.width), height=int(msg.height))
    return camera


def array_to_image(array: np.ndarray, encoding: str, header=None) -> Image:
    """An Image (little-endian, rows unpadded) of a (H, W) or (H, W, C) array of the encoding's
    dtype and channels, with ``header``."""
    dtype, channels = _ENCODINGS[encoding]
    a = np.ascontiguousarray(array, dtype=dtype)
    if (a.shape[2] if a.ndim == 3 else 1) != channels:
        raise ValueError(f"array_to_image: {encoding} needs {channels} channel(s), got shape {a.shape}")
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(a.shape[1] * channels * a.dtype.itemsize)
    msg.data = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
    return msg
