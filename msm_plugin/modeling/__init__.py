"""Model components; importing this registers every backbone, pixel decoder,
transformer decoder and meta architecture."""
from . import backbone, meta_arch, pixel_decoder, test_time, transformer_decoder, ucn, zoom_in
from .criterion import SetCriterion
from .matcher import HungarianMatcher
from .test_time import TestTimeWrapper
from .meta_arch import MSMFormer
from .transformer_decoder import MaskedDecoder, MSDecoder
from .ucn import UCN
from .zoom_in import ZoomInRefiner

__all__ = [
    "backbone", "pixel_decoder", "transformer_decoder", "meta_arch",
    "ucn", "zoom_in", "test_time",
    "SetCriterion", "HungarianMatcher", "MSMFormer", "MSDecoder", "MaskedDecoder", "UCN", "ZoomInRefiner",
    "TestTimeWrapper",
]
