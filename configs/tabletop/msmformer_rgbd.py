"""MSMFormer RGB-D, first stage (the published "tabletop_pretrained" model).

Two UCN ResNet34-8s backbones (RGB and XYZ) summed into a 64-d unit embedding at full
resolution, the simple pixel decoder, and 6 mean-shift decoder layers (+ the initial
prediction M0). Ablation (Mask2Former's masked decoder), one override:
``model.transformer_decoder.name=MaskedDecoder`` (see masked_rgbd.py).
"""
from msm_plugin.config import LazyCall as L
from msm_plugin.modeling import HungarianMatcher, MSMFormer, SetCriterion
from msm_plugin.registry import build_backbone, build_pixel_decoder, build_transformer_decoder

from ..common.optim import AdamW as optimizer
from ..common.schedule import lr_multiplier
from ..common.train import train
from .data import dataloader

NUM_POINTS = 12544  # points per mask for the matching cost and the mask losses

model = L(MSMFormer)(
    backbone=L(build_backbone)(name="UCNRGBDBackbone", fusion="add", embedding_dim=64, width=64, out_feature="res_embed"),
    pixel_decoder=L(build_pixel_decoder)(name="SimplePixelDecoder", in_feature="res_embed", in_channels=64, mask_dim=256),
    transformer_decoder=L(build_transformer_decoder)(
        name="MSDecoder",
        in_channels=64,
        num_classes=2,
        hidden_dim=256,
        num_queries=100,
        nheads=8,
        dim_feedforward=2048,
        num_layers=6,
        mask_dim=256,
        num_feature_levels=1,
        # hypersphere attention: "sparse" (skips hidden keys, default), "sdpa" (fused),
        # "chunked" (online softmax) or "reference"
        attention_impl="sparse",
    ),
    criterion=L(SetCriterion)(
        num_classes=2,
        # one_to_one Hungarian matching as the paper describes; many_to_one=True is the
        # authors' code (targets repeated so that every query is matched to some object).
        matcher=L(HungarianMatcher)(cost_class=2.0, cost_mask=5.0, cost_dice=5.0, num_points=NUM_POINTS,
                                    many_to_one=False),
        class_weight=2.0,
        mask_weight=5.0,
        dice_weight=5.0,
        eos_coef=0.1,
        num_points=NUM_POINTS,
        oversample_ratio=3.0,
        importance_sample_ratio=0.75,
    ),
    input_format="rgbd",
    # image / 255 - mean / 255 on BGR channels, no std: (image - mean) / 255
    pixel_mean=[102.9801, 115.9465, 122.7717],
    pixel_std=[255.0, 255.0, 255.0],
    size_divisibility=32,
    score_threshold=0.7,
    topk=20,
    num_queries=100,
)
