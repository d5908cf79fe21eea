"""Classical (non-learned) segmenters used as references for the learned models."""
from .plane_components import PlaneComponents

__all__ = ["PlaneComponents"]
