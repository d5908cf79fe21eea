"""Shipped models: a small MSMFormer RGB-D trained on the synthetic tabletop scenes of the
main job (configs/synthetic/msmformer_rgbd.py), so that ``msm-segment`` runs before any
training. Its config (model and demo input size only) is stored beside it as YAML."""
from __future__ import annotations

import os

import torch

__all__ = ["MODEL_ZOO_DIR", "DEFAULT_CONFIG", "DEFAULT_WEIGHTS", "MAIN_JOB_CONFIG", "MAIN_JOB_WEIGHTS", "export_model"]

MODEL_ZOO_DIR = os.path.dirname(os.path.abspath(__file__))
DEFAULT_CONFIG = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.yaml")
DEFAULT_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.pth")
# The main job's model (configs/synthetic/msmformer_rgbd.py): the real-frames model starts from it.
MAIN_JOB_CONFIG = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.yaml")
MAIN_JOB_WEIGHTS = os.path.join(MODEL_ZOO_DIR, "synthetic_msmformer_rgbd.pth")


def export_model(config_file: str, checkpoint: str, out_weights: str, out_config: str, *, half: bool = True) -> None:
    """Write a training checkpoint's model weights (float16 when ``half``: half the size; they
    are cast back to float32 on loading) and the config's ``model`` and ``demo`` entries."""
    from msm_plugin.checkpoint.checkpointer import load_checkpoint_file
    from msm_plugin.config import LazyConfig

    state = load_checkpoint_file(checkpoint)["model"]
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"model": state}, out_weights)
    cfg = LazyConfig.load(config_file)
    LazyConfig.save(LazyConfig.load(config_file, keys=[k for k in ("model", "demo") if k in cfg]), out_config)
