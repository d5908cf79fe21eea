"""The tests' tiny, seeded MSMFormer RGB-D, in two forms of one set of sizes:

- ``tiny_msmformer``: the network built from its classes (UCN RGB-D backbone, 2-layer
  decoder, a criterion), for the modelling tests, with ``random_input`` frames;
- ``tiny_config`` / ``save_tiny_model``: the real-frames config (a TestTimeWrapper with an
  input size and a table refiner) around a 1-layer one, saved as YAML + weights, with
  ``box_frame`` to run it on.
"""
from pathlib import Path
from typing import Tuple

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
REAL_CONFIG = ROOT / "configs" / "synthetic" / "msmformer_rgbd_real.py"
# the sizes every tiny MSMFormer here has: part -> argument -> value
TINY_SIZES = {
    "backbone": {"width": 4, "embedding_dim": 8},
    "pixel_decoder": {"in_channels": 8, "mask_dim": 16},
    "transformer_decoder": {"in_channels": 8, "hidden_dim": 16, "mask_dim": 16, "nheads": 2},
}
NUM_QUERIES = 6  # tiny_msmformer's
# tiny_config's overrides of the real-frames config's MSMFormer: the sizes, a 1-layer decoder,
# and every query kept (topk 4, no score threshold)
TINY = [f"{part}.{arg}={value}" for part, args in TINY_SIZES.items() for arg, value in args.items()] + [
    "transformer_decoder.dim_feedforward=16", "transformer_decoder.num_layers=1", "topk=4", "score_threshold=0.0"]


def tiny_msmformer(decoder: str = "MSDecoder", **kw):
    """An MSMFormer of TINY_SIZES (seed 0): UCN RGB-D backbone, a 2-layer ``decoder`` of
    NUM_QUERIES queries, a criterion of 128 points; ``kw`` for MSMFormer."""
    from msm_plugin.modeling import HungarianMatcher, MSMFormer, SetCriterion
    from msm_plugin.modeling.backbone import UCNRGBDBackbone
    from msm_plugin.modeling.pixel_decoder import SimplePixelDecoder
    from msm_plugin.registry import build_transformer_decoder

    torch.manual_seed(0)
    return MSMFormer(
        backbone=UCNRGBDBackbone(fusion="add", **TINY_SIZES["backbone"]),
        pixel_decoder=SimplePixelDecoder(**TINY_SIZES["pixel_decoder"]),
        transformer_decoder=build_transformer_decoder(
            name=decoder, num_queries=NUM_QUERIES, dim_feedforward=32, num_layers=2,
            **TINY_SIZES["transformer_decoder"]),
        criterion=SetCriterion(matcher=HungarianMatcher(num_points=128), num_points=128),
        **kw,
    )


def random_input(h: int, w: int, seed: int = 0) -> dict:
    """A model input of random pixels: {"image": (3, h, w) uint8, "xyz": (3, h, w) float in [0, 1)}."""
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (3, h, w), dtype=torch.uint8, generator=g)
    xyz = torch.rand(3, h, w, generator=g)
    return {"image": image, "xyz": xyz}


def tiny_config(input_size=(48, 64), *, edges: bool = False):
    """The real-frames config with a tiny, always-predicting MSMFormer inside its wrapper.
    ``edges``: keep its edge refiners (off by default: the tests of the input size and the
    table refiner compare against the table refiner alone; tests/inference/test_predictor.py
    checks the whole chain)."""
    from msm_plugin.config import LazyConfig

    cfg = LazyConfig.load(str(REAL_CONFIG))
    cfg = LazyConfig.apply_overrides(cfg, [f"model.model.{o}" for o in TINY])
    cfg.model.input_size = list(input_size)
    if not edges:
        cfg.model.edge_refiner = None
        cfg.model.final_edge_refiner = None
    return cfg


def save_tiny_model(folder: Path, *, legacy: bool = False, seed: int = 0, edges: bool = False,
                    name: str = "cfg.yaml") -> Tuple[str, str]:
    """(config YAML, weights) of :func:`tiny_config` (with its edge refiners when ``edges``), as
    ``name`` beside w.pth; ``legacy``: the YAML in the older layout (the MSMFormer as ``model``,
    the test-time settings in a ``demo`` entry)."""
    from omegaconf import OmegaConf

    from msm_plugin.config import LazyConfig, instantiate

    cfg = tiny_config(edges=edges)
    torch.manual_seed(seed)
    model = instantiate(cfg.model)
    torch.save({"model": model.state_dict()}, folder / "w.pth")
    keep = LazyConfig.load(str(REAL_CONFIG), keys=["model"])
    keep.model = cfg.model
    LazyConfig.save(keep, str(folder / name))
    if legacy:  # from the saved YAML, whose targets are names
        wrapper = OmegaConf.to_container(LazyConfig.load(str(folder / name)).model, resolve=False)
        refiner = dict(wrapper["table_refiner"])
        refiner["_target_"] = "msm_plugin.geometry.table_refine.TableRefiner"  # the old exports' name
        name = "legacy.yaml"
        LazyConfig.save(OmegaConf.create({"model": wrapper["model"], "demo": {
            "input_size": wrapper["input_size"], "table_refine": refiner}}), str(folder / name))
    return str(folder / name), str(folder / "w.pth")


def box_frame(height: int = 96, width: int = 128, seed: int = 0):
    """A Frame of tests/box_scene.py's tilted table with two boxes (colours per surface)."""
    from helpers.box_scene import make_scene

    from msm_plugin.data.frame import Frame

    scene = make_scene(height=height, width=width, noise=0.001, seed=seed)
    palette = np.array([[30, 30, 30], [150, 160, 170], [90, 90, 90], [40, 40, 200], [200, 60, 40],
                        [60, 200, 60]], np.uint8)
    bgr = palette[np.minimum(scene.surface, len(palette) - 1)]
    noise = np.random.default_rng(seed).integers(0, 20, bgr.shape, dtype=np.uint8)
    return Frame("boxes", np.ascontiguousarray(bgr + noise), scene.xyz), scene.label
