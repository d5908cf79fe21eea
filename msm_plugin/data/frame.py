"""One RGB-D frame a user gives (not a dataset sample): a colour image + a depth image + the
camera intrinsics, or an organised .pcd (with its rgb field or a colour image). Every error
names the file and says what to do."""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .camera import check_intrinsics
from .io import DataFileError, check_depth_units, read_depth_m, read_image_bgr
from .pcd import read_pcd_xyz
from .transforms import depth_to_xyz


def _read_color(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"colour image not found: {path!r}")
    return read_image_bgr(path)


def read_rgbd_frame(*, color: Optional[str] = None, depth: Optional[str] = None, pcd: Optional[str] = None,
                    camera: Optional[Mapping[str, float]] = None,
                    allow_missing_depth: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """(bgr (H, W, 3) uint8, xyz (H, W, 3) float32 metres, 0 where depth is missing).

    Depth images: uint16 millimetres or floating-point metres (io.read_depth_m), turned into
    XYZ with ``camera`` {"fx", "fy", "cx", "cy"[, "width", "height"]}. A .pcd is read as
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
        check_intrinsics(camera, depth, height=depth_m.shape[0], width=depth_m.shape[1])
        xyz = depth_to_xyz(depth_m, camera)
        source = depth
    if not allow_missing_depth and not (xyz[..., 2] > 0).any():
        raise DataFileError(f"{source!r} has no valid depth (every pixel 0 or NaN): an RGB-D model has nothing to go "
                            "on; fix the depth, or allow it (msm-segment --allow-missing-depth) to segment from "
                            "colour alone")
    return bgr, xyz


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
    if pcd is not None:
        return Frame(os.path.splitext(os.path.basename(pcd))[0], bgr, xyz)
    stem = os.path.splitext(os.path.basename(color))[0]
    for suffix in ("-color", "_color", "-rgb", "_rgb"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    return Frame(stem, bgr, xyz)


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


def find_frames(input_dir: str) -> List[dict]:
    """The frames of a folder as load_frame keyword dicts: NNNNNN-color.png + NNNNNN-depth.png
    (depth also .tif/.tiff/.exr) pairs, else rgb/ + depth/ subfolders with matching names, else
    *.pcd files. Colour or depth files without a partner are skipped with a UserWarning that
    lists them; a folder with no frame raises FileNotFoundError."""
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
    return used[0][1]
