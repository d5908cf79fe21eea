"""The RGB-D model's pixel decoder: the backbone's full-resolution embedding is the one
memory scale; a 3x3 conv lifts it to the mask features (MSMFormer's SimpleBasePixelDecoder)."""
from typing import Dict, List, Tuple

import fvcore.nn.weight_init as weight_init
import torch
from torch import nn
from torch.nn import functional as F

from ...registry import PIXEL_DECODER_REGISTRY
from ..layers import Conv2d

__all__ = ["SimplePixelDecoder"]


@PIXEL_DECODER_REGISTRY.register()
class SimplePixelDecoder(nn.Module):
    """mask_features = Conv3x3(features[in_feature]) (bias, no norm);
    multi-scale features = [features[in_feature]] (one scale, unchanged, as published; or
    average-pooled by ``memory_stride``).

    Args:
        in_feature: name of the backbone output to read ("res_embed" for UCNRGBDBackbone).
        in_channels: its channels (64).
        mask_dim: channels of the mask features (256).
        kernel_size: of the mask-feature conv (3 in the published model).
        memory_stride: the decoder's cross-attention memory is the embedding average-pooled
            by this factor (1 = published: full resolution). The masks stay at full
            resolution; the attention masks are resized to the memory. The embedding is
            itself an upsampled stride-4/8 map, so a stride-2 memory loses little and makes
            cross-attention 4x cheaper.
    """

    def __init__(
        self,
        *,
        in_feature: str = "res_embed",
        in_channels: int = 64,
        mask_dim: int = 256,
        kernel_size: int = 3,
        memory_stride: int = 1,
    ):
        super().__init__()
        if not isinstance(memory_stride, int) or memory_stride < 1:
            raise ValueError(f"SimplePixelDecoder: memory_stride must be a positive int, got {memory_stride!r}")
        self.in_feature = in_feature
        self.memory_stride = memory_stride
        self.mask_dim = mask_dim
        self.mask_features = Conv2d(in_channels, mask_dim, kernel_size=kernel_size, padding=kernel_size // 2)
        weight_init.c2_xavier_fill(self.mask_features)

    def forward_features(self, features: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        """features[in_feature]: (B, C, H, W) -> ((B, mask_dim, H, W), [(B, C, H/s, W/s)]),
        s = memory_stride (the pooled size is rounded up)."""
        if self.in_feature not in features:
            raise KeyError(f"SimplePixelDecoder: no feature {self.in_feature!r}; got {sorted(features)}")
        x = features[self.in_feature]
        memory = x
        if self.memory_stride > 1:
            memory = F.avg_pool2d(x, self.memory_stride, ceil_mode=True, count_include_pad=False)
        return self.mask_features(x), [memory]

    def forward(self, features: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        return self.forward_features(features)
