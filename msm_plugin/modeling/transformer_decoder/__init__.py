"""Transformer decoders (registered in TRANSFORMER_DECODER_REGISTRY) and their blocks."""
from .hypersphere_attention import (
    ATTENTION_IMPLS,
    AttentionImpl,
    MeanShiftAttention,
    get_attention_impl,
    hypersphere_attention,
)
from .masked_decoder import MaskedDecoder
from .ms_decoder import MSDecoder

__all__ = [
    "ATTENTION_IMPLS",
    "AttentionImpl",
    "MeanShiftAttention",
    "get_attention_impl",
    "hypersphere_attention",
    "MSDecoder",
    "MaskedDecoder",
]
