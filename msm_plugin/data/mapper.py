"""RGBDDatasetMapper: a dataset dict -> the model input dict of docs/CONTRACTS.md.

Reads RGB, XYZ (from the organised .pcd when the dict has one, else from the depth PNG and
the camera) and labels; maps ``background_labels`` (table, floor) to 0 and renumbers objects
1..N; optionally augments. The image stays BGR uint8: the model subtracts its pixel mean
itself, so normalising here would normalise twice.
"""
from __future__ import annotations

import inspect
from typing import Optional, Sequence, Tuple

import numpy as np
import torch

from ..registry import DATASET_MAPPER_REGISTRY
from ..structures import Camera, clean_xyz, contiguous_labels, label_map_to_masks, masks_to_label_map, model_input
from .io import DataFileError, check_label_ids, read_depth_mm, read_image_bgr, read_label
from .pcd import read_pcd_xyz
from .transforms import (chromatic_jitter, ellipse_dropout, gamma_depth_noise, gaussian_process_noise,
                         random_scale_crop, resize_sample, zoom_in_crop)
from .transforms import horizontal_flip as mirror_sample


def check_polygons(seg: list, height: int, width: int, what: str) -> None:
    """Refuse, naming ``what``, COCO polygons that pycocotools would mis-decode or never finish
    decoding: not lists of numbers, an odd number or fewer than 6 coordinates, a coordinate that
    is not finite or lies more than one image size outside the (height, width) image."""
    for p, poly in enumerate(seg):
        if not isinstance(poly, (list, tuple)) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in poly):
            raise DataFileError(f"{what}: polygon {p} must be a list of numbers [x1, y1, x2, y2, ...]")
        if len(poly) % 2 or len(poly) < 6:
            raise DataFileError(f"{what}: polygon {p} has {len(poly)} coordinates; a polygon needs an even "
                                "number, at least 6 (x, y pairs of 3 or more points)")
        xy = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(xy).all():
            raise DataFileError(f"{what}: polygon {p} has a coordinate that is not finite (NaN or inf)")
        lo, hi = -np.array([width, height], float), 2 * np.array([width, height], float)
        if ((xy < lo) | (xy > hi)).any():
            bad = xy[((xy < lo) | (xy > hi)).any(axis=1)][0]
            raise DataFileError(f"{what}: polygon {p} has the point ({bad[0]:g}, {bad[1]:g}), far outside the "
                                f"{width} x {height} image; fix the coordinates (pixels of this image)")


def check_rle(seg, height: int, width: int, what: str) -> None:
    """Refuse, naming ``what``, an RLE whose "size" is not this (height, width) image (pycocotools
    would allocate the size it claims) or whose uncompressed "counts" are not non-negative
    integers summing to height x width."""
    if not isinstance(seg, dict) or "counts" not in seg or "size" not in seg:
        raise DataFileError(f"{what}: segmentation must be polygons or an RLE {{'size': [h, w], 'counts': ...}}")
    size = seg["size"]
    if not isinstance(size, (list, tuple)) or list(size) != [height, width]:
        raise DataFileError(f"{what}: RLE size {seg['size']!r} is not the image's [{height}, {width}]")
    counts = seg["counts"]
    if isinstance(counts, list):
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts):
            raise DataFileError(f"{what}: RLE counts must be non-negative integers")
        if sum(counts) != height * width:
            raise DataFileError(f"{what}: RLE counts sum to {sum(counts)}, not {height} x {width} = {height * width}")
    elif not isinstance(counts, (str, bytes)):
        raise DataFileError(f"{what}: RLE counts must be a list of integers or a compressed string")


def labels_from_annotations(annotations: Sequence[dict], height: int, width: int, where: str) -> np.ndarray:
    """Paint COCO-format annotations (RLE or polygons) into an (H, W) int64 map, ids 1..N in order."""
    from pycocotools import mask as mask_utils

    masks = []
    for k, ann in enumerate(annotations, start=1):
        seg = ann["segmentation"]
        what = f"{where}: annotation {k}" + (f" (id {ann['id']})" if ann.get("id") is not None else "")
        if isinstance(seg, list):
            check_polygons(seg, height, width, what)
        else:
            check_rle(seg, height, width, what)
        try:
            if isinstance(seg, list):  # polygons
                rle = mask_utils.merge(mask_utils.frPyObjects(seg, height, width))
            elif isinstance(seg.get("counts"), list):  # uncompressed RLE
                rle = mask_utils.frPyObjects(seg, height, width)
            else:
                rle = dict(seg)
                if isinstance(rle["counts"], str):
                    rle["counts"] = rle["counts"].encode("ascii")
            m = mask_utils.decode(rle).astype(bool)
        except Exception as e:  # pycocotools raises bare exceptions on malformed input
            raise DataFileError(f"{where}: annotation {k} has an unreadable segmentation ({e})") from None
        if m.shape != (height, width):
            raise DataFileError(f"{where}: annotation {k} mask is {m.shape}, image is {(height, width)}")
        masks.append(m)
    masks = np.stack(masks) if masks else np.zeros((0, height, width), dtype=bool)
    return masks_to_label_map(torch.from_numpy(masks)).numpy()  # a later annotation wins an overlap


@DATASET_MAPPER_REGISTRY.register()
class RGBDDatasetMapper:
    """Dataset dict -> {"image", "xyz", "instances", "label", "height", "width", "file_name", "image_id"}.

    Args:
        is_train: training mode; the augmentation flags default to it.
        chromatic_jitter: HLS jitter of the image (p 0.9).
        depth_gamma_noise: multiply XYZ by Gamma(1000, 0.001).
        ellipse_dropout: zero Poisson(10) random ellipses of depth.
        gp_noise: smooth XYZ noise (sigma 5 mm at 1/4 resolution).
        zoom_in: crop a padded square (uniform(0.05, 0.5) of its side) around a random object
            and resize it to ``crop_size`` (the zoom-in model's training input).
        image_size: optional (h, w) to resize every sample to (before cropping).
        scale_jitter: optional (lo, hi): crop a random window of s x the sample's height and
            width, s ~ uniform(lo, hi), and resize it to ``scale_jitter_size`` (objects
            scaled by size / (s x sample size); XYZ values kept: a longer focal length).
        scale_jitter_size: (h, w) of the scale-jittered sample; None: the sample's own size.
        horizontal_flip: mirror the sample left-right with probability 0.5 (x negated).
        min_instance_pixels: drop instances smaller than this after resizing / cropping.
        max_instances: a label map with more object ids than this raises DataFileError (label
            noise, or a colour / depth image given as labels); 0 or None: no limit.
        seed: seed of the mapper's own Generator, used when __call__ gets no ``rng``.
    Output: image (3, H, W) uint8 BGR; xyz (3, H, W) float32 metres, 0 where depth is missing;
        instances {"masks": (N, H, W) bool, "classes": (N,) long of 1}; label (H, W) int64.
    """

    def __init__(
        self,
        *,
        is_train: bool = True,
        chromatic_jitter: Optional[bool] = None,
        depth_gamma_noise: Optional[bool] = None,
        ellipse_dropout: Optional[bool] = None,
        gp_noise: Optional[bool] = None,
        zoom_in: bool = False,
        crop_size: int = 224,
        crop_pad_range: Tuple[float, float] = (0.05, 0.5),
        image_size: Optional[Tuple[int, int]] = None,
        scale_jitter: Optional[Tuple[float, float]] = None,
        scale_jitter_size: Optional[Tuple[int, int]] = None,
        horizontal_flip: bool = False,
        min_instance_pixels: int = 1,
        max_instances: Optional[int] = 255,
        seed: int = 0,
    ):
        def flag(v):
            return is_train if v is None else bool(v)

        self.is_train = is_train
        self.chromatic_jitter = flag(chromatic_jitter)
        self.depth_gamma_noise = flag(depth_gamma_noise)
        self.ellipse_dropout = flag(ellipse_dropout)
        self.gp_noise = flag(gp_noise)
        self.zoom_in = zoom_in
        self.crop_size = int(crop_size)
        self.crop_pad_range = tuple(crop_pad_range)
        self.image_size = tuple(image_size) if image_size is not None else None
        self.scale_jitter = tuple(float(v) for v in scale_jitter) if scale_jitter is not None else None
        if self.scale_jitter is not None and not (len(self.scale_jitter) == 2 and 0 < self.scale_jitter[0]
                                                  <= self.scale_jitter[1] <= 1):
            raise ValueError(f"RGBDDatasetMapper: scale_jitter must be (lo, hi) with 0 < lo <= hi <= 1, "
                             f"got {scale_jitter}")
        self.scale_jitter_size = tuple(int(v) for v in scale_jitter_size) if scale_jitter_size is not None else None
        self.horizontal_flip = bool(horizontal_flip)
        self.min_instance_pixels = int(min_instance_pixels)
        self.max_instances = int(max_instances) if max_instances else None
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def read(self, d: dict) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Read and check one sample: (image (H, W, 3) uint8 BGR, xyz (H, W, 3) float32, raw label (H, W) int64)."""
        name = d.get("file_name")
        if not name:
            raise DataFileError(f"dataset dict has no file_name: {d}")
        image = read_image_bgr(name)
        if d.get("pcd_file_name"):
            xyz, _ = read_pcd_xyz(d["pcd_file_name"])
            src = d["pcd_file_name"]
        elif d.get("depth_file_name"):
            camera = d.get("camera")
            if not camera:
                raise DataFileError(f"{d['depth_file_name']!r}: the dataset dict has no 'camera' intrinsics for depth -> XYZ")
            depth = read_depth_mm(d["depth_file_name"])
            camera = Camera.from_dict(camera, d["depth_file_name"])
            camera.check_image(depth.shape[0], depth.shape[1], d["depth_file_name"])
            xyz = camera.backproject(depth.astype(np.float32) / 1000.0)
            src = d["depth_file_name"]
        else:
            raise DataFileError(f"{name!r}: the dataset dict has neither pcd_file_name nor depth_file_name")
        xyz = clean_xyz(xyz, channel_dim=-1)  # missing depth (NaN in a .pcd) as 0
        if d.get("label_file_name"):
            label = read_label(d["label_file_name"], max_instances=None)  # counted in check_instance_count
            lsrc = d["label_file_name"]
        elif "annotations" in d:
            label = labels_from_annotations(d["annotations"], image.shape[0], image.shape[1], name)
            lsrc = name
        else:
            raise DataFileError(f"{name!r}: the dataset dict has neither label_file_name nor annotations")
        shapes = {name: image.shape[:2], src: xyz.shape[:2], lsrc: label.shape}
        if len(set(shapes.values())) != 1:
            raise DataFileError("rgb/depth/label sizes differ: " + ", ".join(f"{k!r} {v}" for k, v in shapes.items()))
        if "height" in d and "width" in d and (d["height"], d["width"]) != image.shape[:2]:
            raise DataFileError(f"{name!r} is {image.shape[:2]}, the dataset dict says {(d['height'], d['width'])}")
        return image, xyz, label

    def check_instance_count(self, label: np.ndarray, background_labels: Sequence[int], where: str) -> None:
        """Raise DataFileError naming ``where`` when ``label`` has more than ``max_instances`` object ids
        (checked before any per-id work: label noise with 10,000 ids would take minutes and gigabytes)."""
        check_label_ids(label, where, max_instances=self.max_instances, background_labels=background_labels)

    def __call__(self, dataset_dict: dict, rng: Optional[np.random.Generator] = None) -> dict:
        rng = self._rng if rng is None else rng
        image, xyz, label = self.read(dataset_dict)
        background = dataset_dict.get("background_labels", ())
        self.check_instance_count(label, background, dataset_dict.get("label_file_name") or dataset_dict["file_name"])
        label = contiguous_labels(label, background)
        if self.image_size is not None:
            image, xyz, label = resize_sample(image, xyz, label, self.image_size)
        if self.scale_jitter is not None:
            size = self.scale_jitter_size or label.shape
            image, xyz, label = random_scale_crop(image, xyz, label, rng, scale_range=self.scale_jitter, size=size)
        if self.horizontal_flip and rng.uniform() < 0.5:
            image, xyz, label = mirror_sample(image, xyz, label)
        if self.zoom_in:
            image, xyz, label, _ = zoom_in_crop(image, xyz, label, rng, crop_size=self.crop_size,
                                                pad_range=self.crop_pad_range)
        if self.chromatic_jitter:
            image = chromatic_jitter(image, rng)
        if self.depth_gamma_noise:
            xyz = gamma_depth_noise(xyz, rng)
        if self.ellipse_dropout:
            xyz = ellipse_dropout(xyz, rng)
        if self.gp_noise:
            xyz = gaussian_process_noise(xyz, rng)
        if self.min_instance_pixels > 1:
            ids, counts = np.unique(label, return_counts=True)
            small = ids[(ids > 0) & (counts < self.min_instance_pixels)]
            label = np.where(np.isin(label, small), 0, label)
        label = torch.from_numpy(contiguous_labels(label))
        masks = label_map_to_masks(label)
        return {
            **model_input(image, xyz),
            "instances": {"masks": masks, "classes": torch.ones(masks.shape[0], dtype=torch.long)},
            "label": label,
            "file_name": dataset_dict["file_name"],
            "image_id": dataset_dict.get("image_id"),
        }


def accepts_rng(mapper) -> bool:
    """Whether ``mapper(d, rng=...)`` is accepted (our mappers take the Generator explicitly)."""
    try:
        return "rng" in inspect.signature(mapper).parameters
    except (TypeError, ValueError):
        return False
