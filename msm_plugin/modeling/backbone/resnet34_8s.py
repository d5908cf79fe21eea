"""UCN's ResNet34-8s embedding network: a dilated ResNet-34 (output stride 8) whose
1x1 "fc" conv maps 512 channels to the embedding, upsampled back to the input size.

Parameter names follow the published UCN / MSMFormer checkpoints:
``resnet34_8s.{conv1, bn1, layer1..layer4, fc}`` with torchvision-style BasicBlocks
(``conv1, bn1, conv2, bn2, downsample.0/1``).
"""
from typing import List, Optional

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["BasicBlock", "DilatedResNet34", "ResNet34_8s"]


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs (both dilated by ``dilation``) and a residual.

    Args:
        in_channels: input channels.
        out_channels: output channels.
        stride: stride of the first 3x3 conv.
        dilation: dilation (and padding) of both 3x3 convs.
        downsample: module applied to the residual (1x1 conv + BN), or None.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        dilation: int = 1,
        downsample: Optional[nn.Module] = None,
    ):
        super().__init__()
        self.conv1 = nn.Conv2d(
            in_channels, out_channels, 3, stride=stride, padding=dilation, dilation=dilation, bias=False
        )
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(
            out_channels, out_channels, 3, padding=dilation, dilation=dilation, bias=False
        )
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        residual = x if self.downsample is None else self.downsample(x)
        return F.relu(out + residual, inplace=True)


class DilatedResNet34(nn.Module):
    """ResNet-34 trunk with output stride 8, no average pool, and a 1x1 conv head ``fc``.

    As in UCN (after warmspringwinds' pytorch-segmentation-detection): layer2 is the last
    layer that subsamples; layer3 and layer4 drop their stride (the 1x1 downsample convs
    too) and use dilation 2 and 4 in *every* block, the first block included.

    Args:
        in_channels: input channels (3, or 6 for early RGB-D fusion).
        out_channels: channels of the ``fc`` output (the embedding dimension).
        width: channels of layer1; layers 2-4 use 2x, 4x, 8x (64 = published ResNet-34).
        output_stride: 8 (published) or 4 (the stem's max-pool dropped: a CPU option for
            small inputs, where a stride-8 grid gives objects only a cell or two).
    """

    def __init__(self, *, in_channels: int = 3, out_channels: int = 64, width: int = 64, output_stride: int = 8):
        super().__init__()
        if output_stride not in (4, 8):
            raise ValueError(f"DilatedResNet34: output_stride must be 4 or 8, got {output_stride!r}")
        self.conv1 = nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        # no parameters either way, so checkpoints load into both
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1) if output_stride == 8 else nn.Identity()
        self._in = width
        self.layer1 = self._make_layer(width, 3, stride=1, dilation=1)
        self.layer2 = self._make_layer(2 * width, 4, stride=2, dilation=1)
        self.layer3 = self._make_layer(4 * width, 6, stride=1, dilation=2)
        self.layer4 = self._make_layer(8 * width, 3, stride=1, dilation=4)
        self.fc = nn.Conv2d(8 * width, out_channels, 1)
        del self._in

        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.fc.weight, mean=0.0, std=0.01)
        nn.init.zeros_(self.fc.bias)

    def _make_layer(self, channels: int, num_blocks: int, *, stride: int, dilation: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._in != channels:
            # the 1x1 shortcut conv is never dilated
            downsample = nn.Sequential(
                nn.Conv2d(self._in, channels, 1, stride=stride, bias=False), nn.BatchNorm2d(channels)
            )
        blocks: List[nn.Module] = [
            BasicBlock(
                in_channels=self._in, out_channels=channels, stride=stride, dilation=dilation,
                downsample=downsample,
            )
        ]
        for _ in range(1, num_blocks):
            blocks.append(BasicBlock(in_channels=channels, out_channels=channels, dilation=dilation))
        self._in = channels
        return nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in_channels, H, W) -> (B, out_channels, ~H/s, ~W/s), s = output_stride."""
        x = self.maxpool(F.relu(self.bn1(self.conv1(x)), inplace=True))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(x)


class ResNet34_8s(nn.Module):
    """UCN's ResNet34-8s: the dilated trunk (child ``resnet34_8s``), then bilinear
    upsampling (align_corners=True, as UCN's ``upsample_bilinear``) to the input size.
    The output is NOT normalised here (UCN normalises after fusing the branches).

    Args:
        in_channels: input channels (3, or 6 for early RGB-D fusion).
        embedding_dim: output channels (64 in the published model).
        width: base width of the trunk (64 = published shape; 16 or 32 for CPU models).
        output_stride: 8 (published) or 4 (see DilatedResNet34).
    """

    def __init__(self, *, in_channels: int = 3, embedding_dim: int = 64, width: int = 64, output_stride: int = 8):
        super().__init__()
        for name, value in (("in_channels", in_channels), ("embedding_dim", embedding_dim), ("width", width)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ResNet34_8s: {name} must be a positive int, got {value!r}")
        self.in_channels = in_channels
        self.embedding_dim = embedding_dim
        self.resnet34_8s = DilatedResNet34(
            in_channels=in_channels, out_channels=embedding_dim, width=width, output_stride=output_stride
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in_channels, H, W), any H, W -> (B, embedding_dim, H, W)."""
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"ResNet34_8s expects (B, {self.in_channels}, H, W) input, got {tuple(x.shape)}"
            )
        out = self.resnet34_8s(x)
        return F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=True)
