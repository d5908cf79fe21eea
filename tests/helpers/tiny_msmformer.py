"""A seeded tiny MSMFormer (UCN RGB-D backbone, 2-layer MS decoder) and random frames for
its tests."""
import torch

from msm_plugin.modeling import HungarianMatcher, MSMFormer, SetCriterion
from msm_plugin.modeling.backbone import UCNRGBDBackbone
from msm_plugin.modeling.pixel_decoder import SimplePixelDecoder
from msm_plugin.registry import build_transformer_decoder

NUM_QUERIES = 6


def tiny_model(decoder="MSDecoder", **kw):
    torch.manual_seed(0)
    return MSMFormer(
        backbone=UCNRGBDBackbone(fusion="add", embedding_dim=8, width=4),
        pixel_decoder=SimplePixelDecoder(in_channels=8, mask_dim=16),
        transformer_decoder=build_transformer_decoder(
            name=decoder, in_channels=8, hidden_dim=16, num_queries=NUM_QUERIES, nheads=2,
            dim_feedforward=32, num_layers=2, mask_dim=16,
        ),
        criterion=SetCriterion(matcher=HungarianMatcher(num_points=128), num_points=128),
        **kw,
    )


def frame(h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (3, h, w), dtype=torch.uint8, generator=g)
    xyz = torch.rand(3, h, w, generator=g)
    return {"image": image, "xyz": xyz}
