"""Pixel decoders (registered in PIXEL_DECODER_REGISTRY on import).

- simple.py: ``SimplePixelDecoder``, the RGB-D model's;
- deformable_pixel_decoder.py: ``MSDeformAttnPixelDecoder``, Mask2Former's (the RGB model's);
- deformable_attention.py: ``MSDeformAttn``, the multi-scale deformable attention layer it uses;
- deformable_attention_op.py: ``multi_scale_deformable_attention``, that layer's sampling core.
"""
from .deformable_attention import MSDeformAttn
from .deformable_attention_op import multi_scale_deformable_attention
from .deformable_pixel_decoder import MSDeformAttnPixelDecoder, MSDeformAttnTransformerEncoderOnly
from .simple import SimplePixelDecoder

__all__ = [
    "MSDeformAttn", "multi_scale_deformable_attention", "MSDeformAttnPixelDecoder",
    "MSDeformAttnTransformerEncoderOnly", "SimplePixelDecoder",
]
