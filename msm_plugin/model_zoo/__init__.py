"""Shipped models, so that ``msm-segment`` runs before any training; each config (its ``model``
entry, with the test-time input size and refinement when the model is a TestTimeWrapper) is
stored beside it as YAML.

- ``real_msmformer_rgbd``: msm-segment's default, for real camera frames: a small MSMFormer
  RGB-D at 240 x 320 fine-tuned on the physics scenes (configs/synthetic/msmformer_rgbd_real.py),
  its masks refined with the table plane;
- ``real_msmformer_rgbd_zoomin``: its zoom-in network, the same architecture fine-tuned on crops
  around single objects (configs/synthetic/msmformer_rgbd_real_zoomin.py at 128 x 128, then
  configs/synthetic/msmformer_rgbd_real_zoomin_96.py at 96 x 96), which msm-segment runs on a
  96 x 96 crop of each object the first stage finds;
- ``synthetic_msmformer_rgbd``: the main job's model (configs/synthetic/msmformer_rgbd.py,
  96 x 128 ray-cast scenes), which the real-frames model starts from."""
from __future__ import annotations

import os

import torch

__all__ = ["MODEL_ZOO_DIR", "DEFAULT_CONFIG", "DEFAULT_WEIGHTS", "DEFAULT_ZOOM_IN_CONFIG", "DEFAULT_ZOOM_IN_WEIGHTS",
           "MAIN_JOB_CONFIG", "MAIN_JOB_WEIGHTS", "export_config", "export_model"]

MODEL_ZOO_DIR = os.path.dirname(os.path.abspath(__file__))
DEFAULT_CONFIG = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd.yaml")
DEFAULT_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd.pth")
DEFAULT_ZOOM_IN_CONFIG = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd_zoomin.yaml")
DEFAULT_ZOOM_IN_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "real_msmformer_rgbd_zoomin.pth")
MAIN_JOB_CONFIG = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.yaml")
MAIN_JOB_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.pth")


def export_config(config_file: str, out_config: str) -> None:
    """Write the config's ``model`` entry as YAML (and its ``demo`` entry, the test-time
    settings of a config that predates TestTimeWrapper)."""
    from msm_plugin.config import LazyConfig

    cfg = LazyConfig.load(config_file)
    LazyConfig.save(LazyConfig.load(config_file, keys=[k for k in ("model", "demo") if k in cfg]), out_config)


def export_model(config_file: str, checkpoint: str, out_weights: str, out_config: str, *, half: bool = True) -> None:
    """Write a training checkpoint's model weights (float16 when ``half``: half the size; they
    are cast back to float32 on loading) and the config (:func:`export_config`)."""
    from msm_plugin.checkpoint.checkpointer import load_checkpoint_file

    state = load_checkpoint_file(checkpoint)["model"]
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"model": state}, out_weights)
    export_config(config_file, out_config)
