"""Meta architectures (registered in META_ARCH_REGISTRY on import)."""
from .instance_inference import batch_instance_inference, instance_inference, mask_confidence
from .mask_head import MaskFormerHead
from .msmformer import MSMFormer

__all__ = ["MaskFormerHead", "MSMFormer", "batch_instance_inference", "instance_inference", "mask_confidence"]
