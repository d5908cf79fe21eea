"""Mask2Former's multi-scale deformable-attention pixel decoder (the RGB model's).

A 6-layer deformable-attention encoder over res3-res5, then one FPN level over res2,
then a 1x1 conv to the mask features. Pure PyTorch (see deformable_attention_op.py).
Attribute names follow the published checkpoints: ``input_proj.<i>.{0,1}`` (res5 first),
``transformer.level_embed``, ``transformer.encoder.layers.<i>.*``, ``adapter_1``,
``layer_1``, ``mask_features``.
"""
import math
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import fvcore.nn.weight_init as weight_init
import torch
from torch import nn
from torch.nn import functional as F

from ...registry import PIXEL_DECODER_REGISTRY
from ..layers import Conv2d
from ..position_encoding import PositionEmbeddingSine
from ..shape_spec import ShapeSpec
from .deformable_attention import MSDeformAttn

__all__ = [
    "MSDeformAttnEncoderLayer",
    "MSDeformAttnEncoder",
    "MSDeformAttnTransformerEncoderOnly",
    "MSDeformAttnPixelDecoder",
    "RESNET_INPUT_SHAPE",
]

RESNET_INPUT_SHAPE = {
    "res2": ShapeSpec(256, 4),
    "res3": ShapeSpec(512, 8),
    "res4": ShapeSpec(1024, 16),
    "res5": ShapeSpec(2048, 32),
}

ShapeLike = Union[ShapeSpec, Sequence[int], Mapping[str, int]]


def _to_shape_spec(name: str, spec: ShapeLike) -> ShapeSpec:
    if isinstance(spec, ShapeSpec):
        return spec
    if isinstance(spec, Mapping) and "channels" in spec and "stride" in spec:
        return ShapeSpec(int(spec["channels"]), int(spec["stride"]))
    if not isinstance(spec, (str, Mapping)) and len(spec) == 2:
        return ShapeSpec(int(spec[0]), int(spec[1]))
    raise ValueError(
        f"input_shape[{name!r}] must be ShapeSpec, (channels, stride) or "
        f"{{'channels', 'stride'}}, got {spec!r}"
    )


class MSDeformAttnEncoderLayer(nn.Module):
    """Post-norm encoder layer: deformable self-attention, then a ReLU FFN.

    Args:
        d_model: channels.
        d_ffn: FFN hidden size.
        dropout: dropout probability.
        n_levels, n_heads, n_points: as for MSDeformAttn.
    """

    def __init__(
        self, *, d_model: int = 256, d_ffn: int = 1024, dropout: float = 0.0,
        n_levels: int = 3, n_heads: int = 8, n_points: int = 4,
    ):
        super().__init__()
        self.self_attn = MSDeformAttn(d_model=d_model, n_levels=n_levels, n_heads=n_heads, n_points=n_points)
        self.dropout1 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.dropout2 = nn.Dropout(dropout)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.dropout3 = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(
        self, src: torch.Tensor, pos: torch.Tensor, reference_points: torch.Tensor,
        spatial_shapes: torch.Tensor, padding_mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """src, pos: (N, S, C); reference_points: (N, S, L, 2). Returns (N, S, C)."""
        attn = self.self_attn(src + pos, reference_points, src, spatial_shapes, padding_mask)
        src = self.norm1(src + self.dropout1(attn))
        ffn = self.linear2(self.dropout2(F.relu(self.linear1(src))))
        return self.norm2(src + self.dropout3(ffn))


class MSDeformAttnEncoder(nn.Module):
    """A stack of encoder layers sharing one set of reference points (pixel centres).

    Args:
        num_layers: number of layers.
        **layer_kwargs: passed to every MSDeformAttnEncoderLayer.
    """

    def __init__(self, *, num_layers: int = 6, **layer_kwargs):
        super().__init__()
        self.layers = nn.ModuleList([MSDeformAttnEncoderLayer(**layer_kwargs) for _ in range(num_layers)])

    @staticmethod
    def reference_points(
        spatial_shapes: Sequence[Tuple[int, int]], batch: int, num_levels: int,
        device: torch.device, dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Normalised (x, y) centres of every pixel of every level: (batch, S, L, 2).
        Without padding (all valid ratios 1) a point has the same coordinates on every level."""
        points = []
        for h, w in spatial_shapes:
            ys = torch.linspace(0.5, h - 0.5, h, dtype=dtype, device=device) / h
            xs = torch.linspace(0.5, w - 0.5, w, dtype=dtype, device=device) / w
            ref_y, ref_x = torch.meshgrid(ys, xs, indexing="ij")
            points.append(torch.stack((ref_x.reshape(-1), ref_y.reshape(-1)), -1))
        ref = torch.cat(points, 0)  # (S, 2)
        return ref[None, :, None, :].expand(batch, -1, num_levels, -1)

    def forward(
        self, src: torch.Tensor, spatial_shapes: torch.Tensor, pos: torch.Tensor,
        padding_mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        shapes = [(int(h), int(w)) for h, w in spatial_shapes.tolist()]
        ref = self.reference_points(shapes, src.shape[0], len(shapes), src.device, src.dtype)
        out = src
        for layer in self.layers:
            out = layer(out, pos, ref, spatial_shapes, padding_mask)
        return out


class MSDeformAttnTransformerEncoderOnly(nn.Module):
    """Flattens the levels, adds positional + level embeddings, runs the encoder.

    Args:
        d_model: channels.
        nhead: heads.
        num_encoder_layers: layers.
        dim_feedforward: FFN hidden size.
        dropout: dropout probability.
        num_feature_levels: levels L.
        enc_n_points: sampling points per head per level.
    """

    def __init__(
        self, *, d_model: int = 256, nhead: int = 8, num_encoder_layers: int = 6,
        dim_feedforward: int = 1024, dropout: float = 0.0, num_feature_levels: int = 3,
        enc_n_points: int = 4,
    ):
        super().__init__()
        self.encoder = MSDeformAttnEncoder(
            num_layers=num_encoder_layers, d_model=d_model, d_ffn=dim_feedforward, dropout=dropout,
            n_levels=num_feature_levels, n_heads=nhead, n_points=enc_n_points,
        )
        self.level_embed = nn.Parameter(torch.empty(num_feature_levels, d_model))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        for m in self.modules():
            if isinstance(m, MSDeformAttn):
                m.reset_parameters()
        nn.init.normal_(self.level_embed)

    def forward(
        self, srcs: List[torch.Tensor], pos_embeds: List[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """srcs, pos_embeds: per level (N, C, H_l, W_l).
        Returns memory (N, S, C), spatial_shapes (L, 2) long, level_start_index (L,) long."""
        flat, flat_pos, shapes = [], [], []
        for lvl, (src, pos) in enumerate(zip(srcs, pos_embeds)):
            shapes.append(src.shape[-2:])
            flat.append(src.flatten(2).transpose(1, 2))
            flat_pos.append(pos.flatten(2).transpose(1, 2) + self.level_embed[lvl].view(1, 1, -1))
        src_flatten = torch.cat(flat, 1)
        pos_flatten = torch.cat(flat_pos, 1)
        spatial_shapes = torch.as_tensor([tuple(s) for s in shapes], dtype=torch.long, device=src_flatten.device)
        level_start_index = torch.cat((spatial_shapes.new_zeros((1,)), spatial_shapes.prod(1).cumsum(0)[:-1]))
        memory = self.encoder(src_flatten, spatial_shapes, pos_flatten)
        return memory, spatial_shapes, level_start_index


@PIXEL_DECODER_REGISTRY.register()
class MSDeformAttnPixelDecoder(nn.Module):
    """Deformable-attention encoder over the coarse levels + FPN over the fine ones.

    Defaults are the published RGB MSMFormer model (ResNet-50 input, conv_dim 64).
    ``forward_features`` returns mask features at ``common_stride`` (4) and the first 3
    encoder/FPN outputs, coarse to fine (strides 32, 16, 8), each with conv_dim channels.
    It runs in float32 with autocast disabled, as Mask2Former's does.

    Args:
        input_shape: name -> ShapeSpec (or (channels, stride)) of every input feature;
            default ResNet res2..res5.
        transformer_in_features: the features the encoder reads (res3..res5).
        conv_dim: channels of the encoder and FPN (d_model).
        mask_dim: channels of the mask features.
        norm: "GN" (GroupNorm(32)) or "" (none, with bias) for the FPN convs.
        transformer_dropout, transformer_nheads, transformer_dim_feedforward,
        transformer_enc_layers, transformer_n_points: encoder settings.
        common_stride: stride of the mask features.
        num_output_levels: how many multi-scale features to return.
    """

    def __init__(
        self,
        *,
        input_shape: Optional[Mapping[str, ShapeLike]] = None,
        transformer_in_features: Sequence[str] = ("res3", "res4", "res5"),
        conv_dim: int = 64,
        mask_dim: int = 256,
        norm: str = "GN",
        transformer_dropout: float = 0.0,
        transformer_nheads: int = 8,
        transformer_dim_feedforward: int = 1024,
        transformer_enc_layers: int = 6,
        transformer_n_points: int = 4,
        common_stride: int = 4,
        num_output_levels: int = 3,
    ):
        super().__init__()
        shapes = RESNET_INPUT_SHAPE if input_shape is None else input_shape
        shapes = {k: _to_shape_spec(k, v) for k, v in shapes.items()}
        missing = [f for f in transformer_in_features if f not in shapes]
        if missing:
            raise ValueError(
                f"MSDeformAttnPixelDecoder: transformer_in_features {missing} not in input_shape "
                f"({sorted(shapes)})"
            )
        if norm not in ("GN", ""):
            raise ValueError(f"MSDeformAttnPixelDecoder: norm must be 'GN' or '', got {norm!r}")
        if conv_dim % 32 != 0:
            raise ValueError(f"MSDeformAttnPixelDecoder: conv_dim must be a multiple of 32 (GroupNorm(32)), got {conv_dim}")
        ordered = sorted(shapes.items(), key=lambda kv: kv[1].stride)
        self.in_features = [k for k, _ in ordered]  # fine to coarse
        feature_channels = [v.channels for _, v in ordered]
        t_ordered = [(k, v) for k, v in ordered if k in transformer_in_features]
        self.transformer_in_features = [k for k, _ in t_ordered]  # fine to coarse
        t_strides = [v.stride for _, v in t_ordered]
        self.num_levels = len(self.transformer_in_features)

        # coarse to fine (res5 first), as the published input_proj.0 is res5's
        self.input_proj = nn.ModuleList(
            nn.Sequential(nn.Conv2d(v.channels, conv_dim, kernel_size=1), nn.GroupNorm(32, conv_dim))
            for _, v in reversed(t_ordered)
        )
        for proj in self.input_proj:
            nn.init.xavier_uniform_(proj[0].weight, gain=1)
            nn.init.zeros_(proj[0].bias)

        self.transformer = MSDeformAttnTransformerEncoderOnly(
            d_model=conv_dim, nhead=transformer_nheads, num_encoder_layers=transformer_enc_layers,
            dim_feedforward=transformer_dim_feedforward, dropout=transformer_dropout,
            num_feature_levels=self.num_levels, enc_n_points=transformer_n_points,
        )
        self.pe_layer = PositionEmbeddingSine(num_pos_feats=conv_dim // 2, normalize=True)

        self.mask_dim = mask_dim
        self.mask_features = Conv2d(conv_dim, mask_dim, kernel_size=1)
        weight_init.c2_xavier_fill(self.mask_features)

        self.num_output_levels = num_output_levels
        self.common_stride = common_stride
        self.num_fpn_levels = int(math.log2(min(t_strides)) - math.log2(common_stride))
        use_bias = norm == ""
        lateral_convs, output_convs = [], []
        for idx, in_channels in enumerate(feature_channels[: self.num_fpn_levels]):
            lateral = Conv2d(
                in_channels, conv_dim, kernel_size=1, bias=use_bias,
                norm=nn.GroupNorm(32, conv_dim) if norm == "GN" else None,
            )
            output = Conv2d(
                conv_dim, conv_dim, kernel_size=3, padding=1, bias=use_bias,
                norm=nn.GroupNorm(32, conv_dim) if norm == "GN" else None, activation=F.relu,
            )
            weight_init.c2_xavier_fill(lateral)
            weight_init.c2_xavier_fill(output)
            self.add_module(f"adapter_{idx + 1}", lateral)
            self.add_module(f"layer_{idx + 1}", output)
            lateral_convs.append(lateral)
            output_convs.append(output)
        # coarse to fine, the order of the top-down pass (plain lists: the modules are
        # registered above under their checkpoint names)
        self.lateral_convs = lateral_convs[::-1]
        self.output_convs = output_convs[::-1]

    def forward_features(
        self, features: Dict[str, torch.Tensor]
    ) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        """features: {"res2": (B, C2, H/4, W/4), ..., "res5": (B, C5, H/32, W/32)}.
        Returns mask_features (B, mask_dim, H/4, W/4) and multi-scale features
        [(B, conv_dim, H/32, W/32), (B, conv_dim, H/16, W/16), (B, conv_dim, H/8, W/8)]."""
        missing = [f for f in self.in_features if f not in features]
        if missing:
            raise KeyError(f"MSDeformAttnPixelDecoder: missing input features {missing}; got {sorted(features)}")
        device_type = features[self.in_features[0]].device.type
        with torch.autocast(device_type=device_type, enabled=False):
            return self._forward(features)

    def _forward(self, features: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        srcs, pos = [], []
        for idx, name in enumerate(reversed(self.transformer_in_features)):
            x = features[name].float()
            srcs.append(self.input_proj[idx](x))
            pos.append(self.pe_layer(x))
        memory, spatial_shapes, _ = self.transformer(srcs, pos)
        batch = memory.shape[0]
        sizes = [int(h) * int(w) for h, w in spatial_shapes.tolist()]
        out = [
            z.transpose(1, 2).reshape(batch, -1, int(h), int(w))
            for z, (h, w) in zip(memory.split(sizes, dim=1), spatial_shapes.tolist())
        ]
        for idx, name in enumerate(reversed(self.in_features[: self.num_fpn_levels])):
            cur = self.lateral_convs[idx](features[name].float())
            y = cur + F.interpolate(out[-1], size=cur.shape[-2:], mode="bilinear", align_corners=False)
            out.append(self.output_convs[idx](y))
        return self.mask_features(out[-1]), out[: self.num_output_levels]

    def forward(self, features: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        return self.forward_features(features)
