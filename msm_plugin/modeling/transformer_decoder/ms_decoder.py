"""The mean-shift (MS) transformer decoder of MSMFormer.

Learned queries are cluster centres that move by masked hypersphere attention over the
pixel features (one vMF mean-shift step per layer), interleaved with query self-attention
and an FFN. Switches select the Mask2Former masked-attention decoder instead (see
``MaskedDecoder``); the layer order, heads and parameter names are the same.
"""
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from msm_plugin.registry import TRANSFORMER_DECODER_REGISTRY
from msm_plugin.utils.precision import autocast_dtype

from ..position_encoding import PositionEmbeddingSine
from .hypersphere_attention import DEFAULT_IMPL, get_attention_impl
from .layers import MLP, CrossAttentionLayer, FFNLayer, SelfAttentionLayer
from .memory_projection import PixelMemory


def mask_product(mask_embed: torch.Tensor, mask_features: torch.Tensor) -> torch.Tensor:
    """``einsum("bqc,bchw->bqhw")`` as one batched matrix product over a view of the mask
    features in either memory format (einsum copies a channels_last map first, which in
    bfloat16 costs 5x the product itself). mask_embed (B, Q, C), mask_features (B, C, H, W)."""
    b, c, h, w = mask_features.shape
    if mask_features.is_contiguous() or not mask_features.is_contiguous(memory_format=torch.channels_last):
        flat = mask_features.reshape(b, c, h * w)
    else:  # channels_last: (B, H*W, C) is a view
        flat = mask_features.permute(0, 2, 3, 1).reshape(b, h * w, c).transpose(1, 2)
    return torch.bmm(mask_embed, flat).view(b, -1, h, w)


@TRANSFORMER_DECODER_REGISTRY.register()
class MSDecoder(nn.Module):
    """Mean-shift mask transformer decoder.

    Per layer: masked cross-attention to one feature level (round-robin over levels),
    self-attention, FFN (each post-norm), then optionally L2-normalise the queries
    ("block norm"). The prediction heads run on LayerNorm(query) before the first layer
    (the initial prediction M0) and after every layer; each prediction's mask, resized to
    the next level, gives the next cross-attention mask (sigmoid < 0.5 is masked).

    Args:
        in_channels: channels of each multi-scale feature map.
        num_classes: object classes; the class head predicts ``num_classes + 1`` logits
            (0 background, 1 object, 2 no-object for the published models).
        hidden_dim: query width C.
        num_queries: Q.
        nheads: attention heads.
        dim_feedforward: FFN hidden width.
        num_layers: transformer layers (the official config's DEC_LAYERS minus 1: 6 for
            the first stage, 8 zoom-in, 9 RGB).
        mask_dim: channels of the mask features.
        num_feature_levels: number of multi-scale maps the decoder receives (1 RGB-D, 3 RGB).
        enforce_input_proj: use a 1x1 input projection even when in_channels == hidden_dim.
        meanshift_cross_attention: hypersphere cross-attention (else standard attention).
        meanshift_self_attention: hypersphere self-attention (else standard attention).
        block_norm: L2-normalise the queries after each layer's FFN.
        use_attention_mask: mask cross-attention with the previous prediction.
        kappa: hypersphere concentration (the same for cross and self attention).
        attention_impl: hypersphere attention implementation (see ``ATTENTION_IMPLS``):
            "sparse" (default), "sdpa" or "chunked"; "reference" is the straightforward
            form of the same model (same parameters, equal outputs up to float rounding).
            How each implementation projects the memory is the cross-attention layer's
            business (``CrossAttentionLayer``).
    """

    def __init__(
        self,
        *,
        in_channels: int,
        num_classes: int = 2,
        hidden_dim: int = 256,
        num_queries: int = 100,
        nheads: int = 8,
        dim_feedforward: int = 2048,
        num_layers: int = 6,
        mask_dim: int = 256,
        num_feature_levels: int = 1,
        enforce_input_proj: bool = False,
        meanshift_cross_attention: bool = True,
        meanshift_self_attention: bool = True,
        block_norm: bool = True,
        use_attention_mask: bool = True,
        kappa: float = 30.0,
        attention_impl: str = DEFAULT_IMPL,
    ):
        super().__init__()
        impl = get_attention_impl(attention_impl)
        if num_layers < 1:
            raise ValueError(f"{type(self).__name__}: num_layers must be >= 1, got {num_layers}")
        if hidden_dim % 2 != 0:
            raise ValueError(f"{type(self).__name__}: hidden_dim must be even, got {hidden_dim}")
        self.num_heads = nheads
        self.num_layers = num_layers
        self.num_queries = num_queries
        self.num_feature_levels = num_feature_levels
        self.block_norm = block_norm
        self.use_attention_mask = use_attention_mask
        self.attention_impl = impl.name

        self.pe_layer = PositionEmbeddingSine(hidden_dim // 2, normalize=True)
        self.transformer_self_attention_layers = nn.ModuleList()
        self.transformer_cross_attention_layers = nn.ModuleList()
        self.transformer_ffn_layers = nn.ModuleList()
        for _ in range(num_layers):
            self.transformer_cross_attention_layers.append(
                CrossAttentionLayer(
                    d_model=hidden_dim, nhead=nheads, hypersphere=meanshift_cross_attention,
                    kappa=kappa, attention_impl=impl,
                )
            )
            self.transformer_self_attention_layers.append(
                SelfAttentionLayer(
                    d_model=hidden_dim, nhead=nheads, hypersphere=meanshift_self_attention,
                    kappa=kappa, attention_impl=impl,
                )
            )
            self.transformer_ffn_layers.append(FFNLayer(d_model=hidden_dim, dim_feedforward=dim_feedforward))
        self.decoder_norm = nn.LayerNorm(hidden_dim)

        self.query_feat = nn.Embedding(num_queries, hidden_dim)
        self.query_embed = nn.Embedding(num_queries, hidden_dim)
        self.level_embed = nn.Embedding(num_feature_levels, hidden_dim)
        self.input_proj = nn.ModuleList()
        for _ in range(num_feature_levels):
            if in_channels != hidden_dim or enforce_input_proj:
                proj = nn.Conv2d(in_channels, hidden_dim, kernel_size=1)
                nn.init.kaiming_uniform_(proj.weight, a=1)
                nn.init.zeros_(proj.bias)
                self.input_proj.append(proj)
            else:
                self.input_proj.append(nn.Identity())

        self.class_embed = nn.Linear(hidden_dim, num_classes + 1)
        self.mask_embed = MLP(input_dim=hidden_dim, hidden_dim=hidden_dim, output_dim=mask_dim, num_layers=3)

    def forward(
        self, x: List[torch.Tensor], mask_features: torch.Tensor, mask: Optional[torch.Tensor] = None
    ) -> Dict[str, object]:
        """Decode queries into class logits and mask logits.

        Args:
            x: ``num_feature_levels`` maps, each (B, in_channels, H_i, W_i).
            mask_features: (B, mask_dim, H', W').
            mask: padding mask; ignored, as in the published model (padded pixels are
                attended to like any other).

        Returns:
            {"pred_logits": (B, Q, num_classes + 1), "pred_masks": (B, Q, H', W'),
             "aux_outputs": [{"pred_logits", "pred_masks"}, ...]} with the aux list
            holding M0 and every layer but the last.

        Under ``torch.autocast`` (bfloat16 or float16), the pixel-sized work runs in the
        autocast dtype: the mask products with the mask features and the cross-attention's
        key / value projections, scores and weighted sums. The query-sized math (query
        projections, self-attention, FFN, LayerNorm, the heads' MLPs) stays in float32,
        and so do pred_logits and pred_masks; the aux masks keep the autocast dtype.
        """
        del mask
        compute_dtype = autocast_dtype(mask_features.device.type)
        if compute_dtype is None:
            return self._forward(x, mask_features, None)
        with torch.autocast(device_type=mask_features.device.type, enabled=False):
            out = self._forward([feat.float() for feat in x], mask_features.to(compute_dtype), compute_dtype)
        out["pred_masks"] = out["pred_masks"].float()
        return out

    def _forward(self, x: List[torch.Tensor], mask_features: torch.Tensor,
                 compute_dtype: Optional[torch.dtype]) -> Dict[str, object]:
        if len(x) != self.num_feature_levels:
            raise ValueError(
                f"{type(self).__name__}: expected {self.num_feature_levels} feature level(s), got {len(x)}"
            )
        sizes = [tuple(feat.shape[-2:]) for feat in x]
        memories = [
            PixelMemory(feats=feat, input_proj=self.input_proj[i], level_embed=self.level_embed.weight[i],
                        pe_layer=self.pe_layer)
            for i, feat in enumerate(x)
        ]

        bs = mask_features.shape[0]
        query_pos = self.query_embed.weight.unsqueeze(0).expand(bs, -1, -1)
        output = self.query_feat.weight.unsqueeze(0).repeat(bs, 1, 1)

        classes, masks = [], []
        logits, mask_logits, attn_logits = self._heads(output, mask_features, sizes[0])
        classes.append(logits)
        masks.append(mask_logits)
        for i in range(self.num_layers):
            memory = memories[i % self.num_feature_levels]
            output = self.transformer_cross_attention_layers[i](
                output, memory, mask_logits=attn_logits, query_pos=query_pos, compute_dtype=compute_dtype
            )
            output = self.transformer_self_attention_layers[i](output, query_pos=query_pos)
            output = self.transformer_ffn_layers[i](output)
            if self.block_norm:
                output = F.normalize(output, p=2.0, dim=-1)
            last = i == self.num_layers - 1
            next_size = None if last else sizes[(i + 1) % self.num_feature_levels]
            logits, mask_logits, attn_logits = self._heads(output, mask_features, next_size)
            classes.append(logits)
            masks.append(mask_logits)

        return {
            "pred_logits": classes[-1],
            "pred_masks": masks[-1],
            "aux_outputs": [{"pred_logits": c, "pred_masks": m} for c, m in zip(classes[:-1], masks[:-1])],
        }

    def _heads(
        self, output: torch.Tensor, mask_features: torch.Tensor, attn_size: Optional[Tuple[int, int]]
    ) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
        """Class logits (B, Q, K+1), mask logits (B, Q, H', W') and the mask logits resized
        to ``attn_size`` for the next cross-attention mask (None when not needed). The mask
        product runs in ``mask_features``' dtype."""
        decoded = self.decoder_norm(output)
        logits = self.class_embed(decoded)
        mask_embed = self.mask_embed(decoded).to(mask_features.dtype)
        if mask_features.dtype == torch.float32:
            mask_logits = torch.einsum("bqc,bchw->bqhw", mask_embed, mask_features)
        else:
            mask_logits = mask_product(mask_embed, mask_features)
        attn_logits = None
        if self.use_attention_mask and attn_size is not None:
            attn_logits = mask_logits
            if tuple(mask_logits.shape[-2:]) != tuple(attn_size):
                attn_logits = F.interpolate(mask_logits, size=attn_size, mode="bilinear", align_corners=False)
        return logits, mask_logits, attn_logits
