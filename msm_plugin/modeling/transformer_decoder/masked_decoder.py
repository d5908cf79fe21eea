"""Mask2Former's masked-attention decoder, the ablation baseline of MSMFormer."""
from msm_plugin.registry import TRANSFORMER_DECODER_REGISTRY

from .ms_decoder import MSDecoder


@TRANSFORMER_DECODER_REGISTRY.register()
class MaskedDecoder(MSDecoder):
    """Masked-attention decoder: ``MSDecoder`` with standard scaled dot-product attention
    (cross and self) and no L2 norms. Same layer order, heads, outputs and arguments,
    so it is a drop-in replacement (``model.transformer_decoder.name=MaskedDecoder``).
    Its standard cross-attention is stored as ``multihead_attn`` (Mask2Former's name).

    Args:
        **kwargs: ``MSDecoder``'s arguments other than the attention/norm switches
            (``kappa`` and ``attention_impl`` are accepted and unused).
    """

    def __init__(self, **kwargs):
        for switch in ("meanshift_cross_attention", "meanshift_self_attention", "block_norm"):
            if switch in kwargs:
                raise TypeError(f"MaskedDecoder: {switch!r} is fixed to False; use MSDecoder to set it")
        super().__init__(
            meanshift_cross_attention=False, meanshift_self_attention=False, block_norm=False, **kwargs
        )
