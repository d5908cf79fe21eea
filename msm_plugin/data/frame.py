"""One RGB-D frame a user gives (not a dataset sample): a colour image + a depth image + the
camera intrinsics, or an organised .pcd (with its rgb field or a colour image). Every error
names the file and says what to do."""
from __future__ import annotations

import os
from typing import Mapping, Optional, Tuple, Union

import numpy as np

from ..structures import Camera
from .io import DataFileError, check_depth_units, read_depth_m, read_image_bgr
from .pcd import read_pcd_xyz


def _read_color(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"colour image not found: {path!r}")
    return read_image_bgr(path)


def read_rgbd_frame(*, color: Optional[str] = None, depth: Optional[str] = None, pcd: Optional[str] = None,
                    camera: Optional[Union[Camera, Mapping[str, float]]] = None,
                    allow_missing_depth: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """(bgr (H, W, 3) uint8, xyz (H, W, 3) float32 metres, 0 where depth is missing).

    Depth images: uint16 millimetres or floating-point metres (io.read_depth_m), turned into
    XYZ with ``camera`` (a Camera, or its dict {"fx", "fy", "cx", "cy"[, "width", "height"]}). A .pcd is read as
    metres. A frame without any valid depth raises DataFileError unless ``allow_missing_depth``
    (an RGB-D model then segments from colour alone).
    """
    if pcd is not None:
        if not os.path.isfile(pcd):
            raise FileNotFoundError(f"point cloud not found: {pcd!r}")
        xyz, rgb = read_pcd_xyz(pcd)
        if color is not None:
            bgr = _read_color(color)
        elif rgb is not None:
            bgr = np.ascontiguousarray(rgb[..., ::-1])
        else:
            raise DataFileError(f"{pcd!r} has no rgb field; give the colour image with --color")
        if bgr.shape[:2] != xyz.shape[:2]:
            raise DataFileError(f"size mismatch: colour {bgr.shape[1]}x{bgr.shape[0]} vs point cloud "
                                f"{xyz.shape[1]}x{xyz.shape[0]} ({pcd!r}); the cloud must be organised")
        source = pcd
        if (xyz[..., 2] > 0).any():
            check_depth_units(xyz[..., 2], pcd, unit="m")
    else:
        if color is None or depth is None:
            raise ValueError("give a colour and a depth image (or a .pcd)")
        bgr = _read_color(color)
        if not os.path.isfile(depth):
            raise FileNotFoundError(f"depth image not found: {depth!r}")
        depth_m = read_depth_m(depth)
        if bgr.shape[:2] != depth_m.shape:
            raise DataFileError(f"size mismatch: colour {color!r} is {bgr.shape[1]}x{bgr.shape[0]}, depth {depth!r} "
                                f"is {depth_m.shape[1]}x{depth_m.shape[0]}")
        if camera is None:
            raise DataFileError(f"no camera intrinsics for {depth!r}: give --camera JSON (fx, fy, x_offset, "
                                "y_offset), --fx/--fy/--cx/--cy, or put camera_params.json beside the images")
        cam = Camera.from_dict(camera, depth)
        cam.check_image(depth_m.shape[0], depth_m.shape[1], depth)
        xyz = cam.backproject(depth_m)
        source = depth
    if not allow_missing_depth and not (xyz[..., 2] > 0).any():
        raise DataFileError(f"{source!r} has no valid depth (every pixel 0 or NaN): an RGB-D model has nothing to go "
                            "on; fix the depth, or allow it (msm-segment --allow-missing-depth) to segment from "
                            "colour alone")
    return bgr, xyz
