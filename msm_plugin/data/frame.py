"""One RGB-D frame a user gives (not a dataset sample): a colour image + a depth image + the
camera intrinsics, or an organised .pcd (with its rgb field or a colour image). Every error
names the file and says what to do."""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..structures import Camera
from ..utils.errors import UserInputError
from .frame_check import MIN_VALID_DEPTH_FRACTION, check_frame, valid_depth_mask
from .io import DataFileError, depth_to_metres, read_depth_image, read_image_bgr
from .pcd import read_pcd_xyz

__all__ = ["COLOR_EXTS", "DEPTH_EXTS", "Frame", "MIN_CLOUD_SIDE", "MIN_VALID_DEPTH_FRACTION", "find_frames",
           "frame_name", "label_path", "load_frame", "n_pixels", "read_rgbd_frame", "valid_depth_fraction"]

# An organised cloud is an image: both sides at least this many points (WIDTH 1 x HEIGHT N
# is a list of points written as a column)
MIN_CLOUD_SIDE = 8


def _read_color(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"colour image not found: {path!r}")
    return read_image_bgr(path)


def read_rgbd_frame(*, color: Optional[str] = None, depth: Optional[str] = None, pcd: Optional[str] = None,
                    camera: Optional[Union[Camera, Mapping[str, float]]] = None,
                    allow_missing_depth: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """(bgr (H, W, 3) uint8, xyz (H, W, 3) float32 metres, 0 where depth is missing).

    Depth images: uint16 millimetres or floating-point metres (io.read_depth_image), turned
    into XYZ with ``camera`` (a Camera, or its dict {"fx", "fy", "cx", "cy"[, "width", "height"]}). A .pcd is read as
    metres; it must be organised (both sides at least ``MIN_CLOUD_SIDE``). The frame is then
    checked as every front end checks one (data.frame_check.check_frame, its errors naming
    the depth file or cloud, DataFileError): depth that is not metres (a median over 20 m:
    millimetres read as metres), inf or sentinel values, or depth valid at fewer than
    ``MIN_VALID_DEPTH_FRACTION`` (1 %) of its pixels or at none (unless
    ``allow_missing_depth``: an RGB-D model then segments from colour, and what depth there
    is). check_frame's warnings (e.g. 0.1 mm units?) are the front end's to show, once
    (msm-segment per frame, Predictor.predict once per cause); they are not raised here.
    """
    if pcd is not None:
        if not os.path.isfile(pcd):
            raise FileNotFoundError(f"point cloud not found: {pcd!r}")
        xyz, rgb = read_pcd_xyz(pcd)
        if min(xyz.shape[:2]) < MIN_CLOUD_SIDE:
            raise DataFileError(f"{pcd}: not an organised point cloud of an image (WIDTH {xyz.shape[1]} x HEIGHT "
                                f"{xyz.shape[0]}); segmentation needs one point per pixel of a depth image, both "
                                f"sides at least {MIN_CLOUD_SIDE} (as a depth camera's driver saves it)")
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
    else:
        if color is None or depth is None:
            raise ValueError("give a colour and a depth image (or a .pcd)")
        bgr = _read_color(color)
        if not os.path.isfile(depth):
            raise FileNotFoundError(f"depth image not found: {depth!r}")
        depth_m = depth_to_metres(read_depth_image(depth)[0])  # its units: check_frame, below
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
    check_frame(bgr, xyz, where=repr(source), allow_missing_depth=allow_missing_depth)
    return bgr, xyz


def n_pixels(image: np.ndarray) -> int:
    """H * W of an (H, W, ...) array."""
    return int(image.shape[0] * image.shape[1])


def valid_depth_fraction(xyz: np.ndarray) -> float:
    """The fraction of the pixels of (H, W, 3) ``xyz`` with valid depth (finite, z > 0)."""
    return float(valid_depth_mask(xyz).sum()) / max(n_pixels(xyz), 1)


# ------------------------------------------------------------------ frames of a folder
COLOR_EXTS = (".png", ".jpg", ".jpeg")
DEPTH_EXTS = (".png", ".tif", ".tiff", ".exr")


@dataclass
class Frame:
    """One input: BGR image (H, W, 3) uint8, XYZ (H, W, 3) float32 metres (0 = no depth)."""

    name: str
    bgr: np.ndarray
    xyz: np.ndarray


def load_frame(*, color: Optional[str] = None, depth: Optional[str] = None, pcd: Optional[str] = None,
               camera: Optional[dict] = None, allow_missing_depth: bool = False) -> Frame:
    """Read one frame from a colour image + depth image (uint16 mm or float metres) + intrinsics,
    or from an organised .pcd (with its rgb field, or ``color``); see data.read_rgbd_frame."""
    bgr, xyz = read_rgbd_frame(color=color, depth=depth, pcd=pcd, camera=camera,
                               allow_missing_depth=allow_missing_depth)
    return Frame(frame_name(color=color, pcd=pcd), bgr, xyz)


def frame_name(*, color: Optional[str] = None, pcd: Optional[str] = None, **_: object) -> str:
    """The stem a frame's outputs are named by: the .pcd's name, else the colour image's
    without a -color / _color / -rgb / _rgb suffix (``000001-color.png`` -> ``000001``).
    Takes a load_frame keyword dict (``frame_name(**job)``)."""
    if pcd is not None:
        return os.path.splitext(os.path.basename(pcd))[0]
    stem = os.path.splitext(os.path.basename(color))[0]
    for suffix in ("-color", "_color", "-rgb", "_rgb"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    return stem


def _by_stem(paths: Sequence[str], suffix: str, exts: Sequence[str]) -> Tuple[dict, List[str]]:
    """{stem: path} of the files named <stem><suffix><ext> (the first of ``exts`` wins), and the
    files of the same stem with a later extension."""
    found, extra = {}, []
    for ext in exts:
        for p in paths:
            name = os.path.basename(p)
            if name.lower().endswith(suffix + ext):
                stem = name[: len(name) - len(suffix + ext)]
                if stem in found:
                    extra.append(p)
                else:
                    found[stem] = p
    return found, extra


def _pair(colors: dict, depths: dict) -> Tuple[List[dict], List[str]]:
    frames = [{"color": colors[s], "depth": depths[s]} for s in sorted(colors.keys() & depths.keys())]
    unmatched = sorted([colors[s] for s in colors.keys() - depths.keys()] +
                       [depths[s] for s in depths.keys() - colors.keys()])
    return frames, unmatched


def _listing(folder: str, sub: str = "") -> List[str]:
    d = os.path.join(folder, sub)
    if not os.path.isdir(d):
        return []
    return [os.path.join(d, f) for f in sorted(os.listdir(d)) if not f.startswith(".")]


def _names(paths: Sequence[str], root: str, limit: int = 10) -> str:
    names = [os.path.relpath(p, root) for p in paths]
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def label_path(job: dict) -> str:
    """Where a frame of :func:`find_frames` keeps its hand-made label (tools/score_frames.py
    reads it; msm-segment never writes over it): STEM-label.png beside STEM-color.png (or
    beside the .pcd), else label/NAME.png beside rgb/NAME.png."""
    if job.get("pcd") and not job.get("color"):
        return os.path.splitext(job["pcd"])[0] + "-label.png"
    color = job["color"]
    if color.endswith("-color.png"):
        return color[: -len("-color.png")] + "-label.png"
    folder, name = os.path.split(color)
    return os.path.join(os.path.dirname(folder), "label", os.path.splitext(name)[0] + ".png")


def find_frames(input_dir: str) -> List[dict]:
    """The frames of a folder as load_frame keyword dicts: NNNNNN-color.png + NNNNNN-depth.png
    (depth also .tif/.tiff/.exr) pairs, else rgb/ + depth/ subfolders with matching names, else
    *.pcd files. Colour or depth files without a partner are skipped with a UserWarning that
    lists them; a folder with no frame raises FileNotFoundError; two frames whose outputs
    would have one name (``frame_name``: ``rgb/a.png`` and ``rgb/a_rgb.png``) raise
    UserInputError naming both."""
    if not os.path.isdir(input_dir):
        raise FileNotFoundError(f"input folder not found: {input_dir!r}")
    top = _listing(input_dir)
    colors, extra_c = _by_stem(top, "-color", COLOR_EXTS)
    depths, extra_d = _by_stem(top, "-depth", DEPTH_EXTS)
    pairs, unmatched = _pair(colors, depths)
    unmatched += extra_c + extra_d
    layouts = [("NNNNNN-color/-depth pairs", pairs)]
    if os.path.isdir(os.path.join(input_dir, "rgb")) or os.path.isdir(os.path.join(input_dir, "depth")):
        colors, extra_c = _by_stem(_listing(input_dir, "rgb"), "", COLOR_EXTS)
        depths, extra_d = _by_stem(_listing(input_dir, "depth"), "", DEPTH_EXTS)
        sub, sub_unmatched = _pair(colors, depths)
        unmatched += sub_unmatched + extra_c + extra_d
        layouts.append(("rgb/ + depth/ subfolders", sub))
    layouts.append((".pcd files", [{"pcd": p} for p in top if p.lower().endswith(".pcd")]))
    if unmatched:
        warnings.warn(f"{input_dir}: skipped {len(unmatched)} colour/depth file(s) without a partner of the same "
                      f"name: {_names(unmatched, input_dir)}", UserWarning, stacklevel=2)
    used = [(name, frames) for name, frames in layouts if frames]
    if not used:
        raise FileNotFoundError(f"no frames in {input_dir!r}: expected NNNNNN-color.png + NNNNNN-depth.png, "
                                "rgb/ + depth/ subfolders, or *.pcd files"
                                + (f" (unmatched: {_names(unmatched, input_dir)})" if unmatched else ""))
    if len(used) > 1:
        warnings.warn(f"{input_dir}: reading its {used[0][0]}; ignoring its "
                      + ", ".join(f"{len(frames)} {name}" for name, frames in used[1:]), UserWarning, stacklevel=2)
    frames = used[0][1]
    seen = {}
    for job in frames:  # two inputs must not write the same outputs
        name = frame_name(**job)
        source = job.get("pcd") or job["color"]
        if name in seen:
            raise UserInputError(f"{input_dir}: {_names([seen[name], source], input_dir)} would both be written as "
                                 f"{name}-*: rename one of them")
        seen[name] = source
    return frames
