"""UCN's RGB-D embedding backbone: ResNet34-8s on RGB (``fcn``) and on XYZ (``fcn_depth``),
fused into one unit-norm embedding per pixel at full input resolution."""
from typing import Dict, Optional

import torch
from torch import nn
from torch.nn import functional as F

from ...registry import BACKBONE_REGISTRY
from ..shape_spec import ShapeSpec
from .resnet34_8s import ResNet34_8s

__all__ = ["UCNRGBDBackbone", "FUSION_MODES"]

FUSION_MODES = ("add", "cat", "early", "rgb", "depth")


@BACKBONE_REGISTRY.register()
class UCNRGBDBackbone(nn.Module):
    """Two-stream (or one-stream) UCN embedding backbone.

    Modes (UCN's FUSION_TYPE / INPUT):
      - "add": fcn(image) + fcn_depth(xyz), then L2-normalised over channels.
      - "cat": concat(fcn(image), fcn_depth(xyz)) (2 x embedding_dim), normalised.
      - "early": one net ``fcn`` on concat(image, xyz) (6 channels), normalised.
      - "rgb": ``fcn(image)``; "depth": ``fcn(xyz)`` (UCN names the single net ``fcn``
        in both single-modality cases), normalised.

    As in the authors' code, the branches are NOT normalised before they are summed or
    concatenated: the fused map is normalised once (MSMFormer normalises it again, which
    changes nothing). Ordinary BatchNorm, trained in train mode.

    Output: ``{out_feature: (B, C, H, W)}`` with C = embedding_dim (2 x for "cat"),
    unit-norm along C (when ``normalize``), at stride 1.

    Args:
        fusion: one of "add", "cat", "early", "rgb", "depth".
        embedding_dim: channels per branch (64 in the published model).
        width: base width of each ResNet34-8s (64 = published shape).
        output_stride: stride of the trunks before upsampling: 8 (published) or 4.
        normalize: L2-normalise the fused embedding over channels.
        out_feature: name of the output feature map.
    """

    def __init__(
        self,
        *,
        fusion: str = "add",
        embedding_dim: int = 64,
        width: int = 64,
        output_stride: int = 8,
        normalize: bool = True,
        out_feature: str = "res_embed",
    ):
        super().__init__()
        if fusion not in FUSION_MODES:
            raise ValueError(f"UCNRGBDBackbone: fusion must be one of {FUSION_MODES}, got {fusion!r}")
        self.fusion = fusion
        self.embedding_dim = embedding_dim
        self.normalize = normalize
        self.out_feature = out_feature
        in_channels = 6 if fusion == "early" else 3
        self.fcn = ResNet34_8s(
            in_channels=in_channels, embedding_dim=embedding_dim, width=width, output_stride=output_stride
        )
        if fusion in ("add", "cat"):
            self.fcn_depth = ResNet34_8s(
                in_channels=3, embedding_dim=embedding_dim, width=width, output_stride=output_stride
            )

    @property
    def out_channels(self) -> int:
        return 2 * self.embedding_dim if self.fusion == "cat" else self.embedding_dim

    def output_shape(self) -> Dict[str, ShapeSpec]:
        return {self.out_feature: ShapeSpec(channels=self.out_channels, stride=1)}

    def forward(self, image: torch.Tensor, xyz: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        """image: (B, 3, H, W) normalised colour; xyz: (B, 3, H, W) metres (needed unless
        fusion == "rgb"). Returns {out_feature: (B, C, H, W)}."""
        if self.fusion != "rgb":
            if xyz is None:
                raise ValueError(f"UCNRGBDBackbone(fusion={self.fusion!r}) needs xyz, got None")
            if xyz.shape[0] != image.shape[0] or xyz.shape[-2:] != image.shape[-2:]:
                raise ValueError(
                    f"UCNRGBDBackbone: image {tuple(image.shape)} and xyz {tuple(xyz.shape)} "
                    "must share batch size and (H, W)"
                )
        if self.fusion == "rgb":
            features = self.fcn(image)
        elif self.fusion == "depth":
            features = self.fcn(xyz)
        elif self.fusion == "early":
            features = self.fcn(torch.cat((image, xyz), dim=1))
        elif self.fusion == "add":
            features = self.fcn(image) + self.fcn_depth(xyz)
        else:
            features = torch.cat((self.fcn(image), self.fcn_depth(xyz)), dim=1)
        if self.normalize:
            features = F.normalize(features, p=2, dim=1)
        return {self.out_feature: features}
