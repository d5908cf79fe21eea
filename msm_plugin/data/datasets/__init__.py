"""Dataset registration for the layouts users bring (TOD, OCID, OSD, COCO-format)."""
from .builtin import BUILTIN_NAMES, datasets_root, register_all_builtin
from .concat import concat_dataset_dicts
from .coco import load_coco_json, register_coco_instances
from .ocid import load_ocid, ocid_scene_type, register_ocid
from .osd import load_osd, register_osd
from .tabletop import load_tabletop, register_tabletop

__all__ = [
    "BUILTIN_NAMES", "datasets_root", "register_all_builtin", "concat_dataset_dicts", "load_coco_json", "register_coco_instances",
    "load_ocid", "ocid_scene_type", "register_ocid", "load_osd", "register_osd", "load_tabletop",
    "register_tabletop",
]
