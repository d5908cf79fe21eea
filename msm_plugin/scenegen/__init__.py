"""Scene generation: synthetic RGB-D tabletop scenes written in the dataset layouts the data
side reads (Tabletop, OCID, OSD, COCO), and cached synthetic sets as datasets.

- ``source.SceneSource``: the one interface of the two scene sources, ``raycast`` (primitives,
  ray casting) and ``physics`` (pybullet, YCB meshes, real depth cameras; the "sim" extra);
- shared by both: ``cameras`` (the Tabletop camera, poses, rays), ``appearance`` and
  ``shading``;
- ``writers``: the dataset-layout writers (generate_dataset);
- ``cache``: sets keyed by a frozen ``SyntheticSetSpec``, generated once; ``datasets``: their
  dataset dicts (synthetic_tabletop_dicts) and names.

Intrinsics are msm_plugin.structures.Camera. Importing registers the main job's set names
(lazily: nothing is generated until loaded); importing does not import pybullet.
"""
from ..structures import Camera
from .cache import SyntheticSetSpec, ensure_cached
from .cameras import CameraPose, camera_rays, look_at, tabletop_camera
from .datasets import register_synthetic_main_job_sets, register_synthetic_tabletop, synthetic_tabletop_dicts
from .source import GENERATORS, MAX_OBJECTS, RenderedView, SceneSource, check_objects
from .writers import (FORMATS, LAYOUT_MAX_OBJECTS, MAX_FRAMES_PER_SEQUENCE, depth_to_pcd_xyz, generate_dataset,
                      make_source)

register_synthetic_main_job_sets()

__all__ = [
    "Camera", "SyntheticSetSpec", "ensure_cached", "CameraPose", "camera_rays", "look_at", "tabletop_camera",
    "register_synthetic_main_job_sets", "register_synthetic_tabletop", "synthetic_tabletop_dicts", "GENERATORS",
    "MAX_OBJECTS", "check_objects", "RenderedView", "SceneSource", "FORMATS", "LAYOUT_MAX_OBJECTS",
    "MAX_FRAMES_PER_SEQUENCE", "depth_to_pcd_xyz", "generate_dataset", "make_source",
]
