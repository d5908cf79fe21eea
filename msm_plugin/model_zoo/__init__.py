"""Shipped models, so that ``msm-segment`` runs before any training; each config is stored
beside its weights as YAML.

- ``real_msmformer_rgbd.yaml`` (``DEFAULT_CONFIG``): msm-segment's default for real camera
  frames, the WHOLE pipeline as one model (configs/synthetic/msmformer_rgbd_real_pipeline.py):
  a TestTimeWrapper (the frame at 240 x 320; the edge and table refiners at the frame's own
  resolution) around a ZoomInRefiner of two networks, each loading its own shipped weights
  (``model_zoo://NAME`` in the config is this folder's NAME), so it needs no weights file of
  its own:

  - ``real_msmformer_rgbd.pth`` (``FIRST_STAGE_WEIGHTS``): a small MSMFormer RGB-D fine-tuned
    on the physics scenes at 240 x 320 (configs/synthetic/msmformer_rgbd_real.py, stage 1),
    then on the validation suite's cameras, views and depth artefacts
    (configs/synthetic/msmformer_rgbd_real_suite.py, stage 2), then on fresh scenes of the
    same recipes (configs/synthetic/msmformer_rgbd_real_suite_s3.py, stage 3);
  - ``real_msmformer_rgbd_zoomin.pth`` (``ZOOM_IN_WEIGHTS``): its zoom-in network, the same
    architecture fine-tuned on crops around single objects (configs/synthetic/msmformer_rgbd_real_zoomin.py
    at 128 x 128, then configs/synthetic/msmformer_rgbd_real_zoomin_96.py at 96 x 96, then
    configs/synthetic/msmformer_rgbd_real_zoomin_suite.py on the suite's recipes), run on a
    96 x 96 crop of each object the first stage finds;
- ``real_msmformer_rgbd_stage1.pth`` (``STAGE1_WEIGHTS``), ``real_msmformer_rgbd_stage2.pth``
  (``STAGE2_WEIGHTS``): the first stage after stages 1 and 2, which the later stages (and the
  zoom-in network, from stage 1) start from; ``real_msmformer_rgbd_zoomin_96.pth``
  (``ZOOM_IN_96_WEIGHTS``): the zoom-in network after its 96 x 96 stage, which its suite stage
  starts from;
- ``synthetic_msmformer_rgbd``: the main job's model (configs/synthetic/msmformer_rgbd.py,
  96 x 128 ray-cast scenes), which the real-frames model starts from."""
from __future__ import annotations

import os
from typing import Optional

import torch

__all__ = ["MODEL_ZOO_DIR", "DEFAULT_CONFIG", "FIRST_STAGE_WEIGHTS", "ZOOM_IN_WEIGHTS", "STAGE1_WEIGHTS", "STAGE2_WEIGHTS",
           "ZOOM_IN_96_WEIGHTS", "MAIN_JOB_CONFIG", "MAIN_JOB_WEIGHTS", "export_config", "export_model"]

MODEL_ZOO_DIR = os.path.dirname(os.path.abspath(__file__))
DEFAULT_CONFIG = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd.yaml")
FIRST_STAGE_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd.pth")
ZOOM_IN_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd_zoomin.pth")
STAGE1_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd_stage1.pth")
STAGE2_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd_stage2.pth")
ZOOM_IN_96_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd_zoomin_96.pth")
MAIN_JOB_CONFIG = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.yaml")
MAIN_JOB_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.pth")


def export_config(config_file: str, out_config: str) -> None:
    """Write the config's ``model`` entry as YAML (and its ``demo`` entry, the test-time
    settings of a config that predates TestTimeWrapper)."""
    from msm_plugin.config import LazyConfig

    cfg = LazyConfig.load(config_file)
    LazyConfig.save(LazyConfig.load(config_file, keys=[k for k in ("model", "demo") if k in cfg]), out_config)


def export_model(config_file: str, checkpoint: str, out_weights: str, out_config: Optional[str] = None, *,
                 half: bool = True) -> None:
    """Write a training checkpoint's model weights (float16 when ``half``: half the size; they
    are cast back to float32 on loading) and, with ``out_config``, the config
    (:func:`export_config`; a pipeline's networks are exported without one, and the pipeline's
    config names their files)."""
    from msm_plugin.checkpoint.checkpointer import load_checkpoint_file

    state = load_checkpoint_file(checkpoint)["model"]
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"model": state}, out_weights)
    if out_config is not None:
        export_config(config_file, out_config)
