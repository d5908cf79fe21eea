"""Data: catalogs, dataset registration, PCD reader, mapper, augmentation, loaders, the
reading of a user's own RGB-D frames (frame.py, camera.py), and the synthetic scene
generator (msm_plugin.data.synthetic).

Importing registers the built-in dataset names (lazily: no file is touched) and the
"RGBDDatasetMapper" in DATASET_MAPPER_REGISTRY.
"""
from .build import build_test_loader, build_train_loader, get_dataset_dicts
from .camera import check_intrinsics, read_camera_json
from .catalog import DatasetCatalog, Metadata, MetadataCatalog
from .datasets import (BUILTIN_NAMES, register_all_builtin, register_coco_instances, register_ocid,
                       register_osd, register_tabletop)
from ..structures import contiguous_labels
from .frame import read_rgbd_frame
from .io import (DataFileError, DepthUnitWarning, check_depth_units, read_depth_m, read_depth_mm, read_image_bgr,
                 read_label)
from .mapper import RGBDDatasetMapper
from .pcd import PCDError, PointCloud, read_pcd, read_pcd_xyz, write_pcd
from .transforms import depth_to_xyz

register_all_builtin()

__all__ = [
    "build_test_loader", "build_train_loader", "get_dataset_dicts", "DatasetCatalog", "Metadata",
    "MetadataCatalog", "BUILTIN_NAMES", "register_all_builtin", "register_coco_instances", "register_ocid",
    "register_osd", "register_tabletop", "DataFileError", "read_depth_mm", "read_image_bgr", "read_label",
    "RGBDDatasetMapper", "contiguous_labels", "PCDError", "PointCloud", "read_pcd", "write_pcd", "depth_to_xyz",
    "check_intrinsics", "read_camera_json", "read_rgbd_frame", "DepthUnitWarning", "check_depth_units", "read_depth_m",
    "read_pcd_xyz",
]
