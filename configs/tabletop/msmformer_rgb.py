"""MSMFormer RGB only: ResNet-50 (detectron2 layout, FrozenBN), the multi-scale
deformable-attention pixel decoder over res3-res5 (d_model 64), and 9 mean-shift decoder
layers cycling over the stride 32/16/8 maps."""
from msm_plugin.config import LazyCall as L
from msm_plugin.registry import build_backbone, build_pixel_decoder

from .msmformer_rgbd import dataloader, lr_multiplier, model, optimizer, train

model.backbone = L(build_backbone)(name="ResNet", depth=50, norm="FrozenBN", out_features=["res2", "res3", "res4", "res5"])
model.pixel_decoder = L(build_pixel_decoder)(
    name="MSDeformAttnPixelDecoder",
    transformer_in_features=["res3", "res4", "res5"],
    conv_dim=64,
    mask_dim=256,
    norm="GN",
    transformer_nheads=8,
    transformer_dim_feedforward=1024,
    transformer_enc_layers=6,
    common_stride=4,
)
# the decoder reads the pixel decoder's multi-scale maps (conv_dim channels)
model.transformer_decoder.in_channels = "${..pixel_decoder.conv_dim}"
model.transformer_decoder.num_layers = 9
model.transformer_decoder.num_feature_levels = 3
model.input_format = "rgb"
# The published RGB weights were trained on BGR images normalised with RGB-ordered
# ImageNet statistics (the authors' loaders); kept for compatibility with those weights.
model.pixel_mean = [123.675, 116.28, 103.53]
model.pixel_std = [58.395, 57.12, 57.375]

