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

# Each shared value is written once; the others follow it by interpolation (inside
# model.pixel_decoder, "${..backbone.embedding_dim}" reads model.backbone.embedding_dim), so
# one override, e.g. model.backbone.embedding_dim=32, changes them all.
model = L(MSMFormer)(
    backbone=L(build_backbone)(name="UCNRGBDBackbone", fusion="add", embedding_dim=64, width=64, out_feature="res_embed"),
    pixel_decoder=L(build_pixel_decoder)(
        name="SimplePixelDecoder",
        in_feature="${..backbone.out_feature}",
        in_channels="${..backbone.embedding_dim}",
        mask_dim=256,
    ),
    transformer_decoder=L(build_transformer_decoder)(
        name="MSDecoder",
        # the cross-attention memory is the pixel decoder's input (one scale)
        in_channels="${..pixel_decoder.in_channels}",
        num_classes=2,
        hidden_dim=256,
        num_queries=100,  # MSMFormer's query count is the decoder's
        nheads=8,
        dim_feedforward=2048,
        num_layers=6,
        mask_dim="${..pixel_decoder.mask_dim}",
        num_feature_levels=1,
        # hypersphere attention: "sparse" (skips hidden keys, default), "sdpa" (fused),
        # "chunked" (online softmax) or "reference"
        attention_impl="sparse",
    ),
    criterion=L(SetCriterion)(
        num_classes="${..transformer_decoder.num_classes}",
        # one_to_one Hungarian matching as the paper describes; many_to_one=True is the
        # authors' code (targets repeated so that every query is matched to some object).
        # The matching costs are the loss weights, on the same sampled points (Mask2Former).
        matcher=L(HungarianMatcher)(cost_class="${..class_weight}", cost_mask="${..mask_weight}",
                                    cost_dice="${..dice_weight}", num_points="${..num_points}",
                                    many_to_one=False),
        class_weight=2.0,
        mask_weight=5.0,
        dice_weight=5.0,
        eos_coef=0.1,
        num_points=12544,  # points per mask for the matching cost and the mask losses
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
)
