"""Test-time stages around a trained segmenter: the input size it runs at, the sharpening of its
outlines with the frame's colour and depth edges (edge_refine.py) and the refinement of its masks
with the table plane (table_refine.py); post-processing on NumPy arrays."""
from .edge_refine import EdgeRefiner
from .table_refine import TableRefiner
from .wrapper import TestTimeWrapper, trained_model

__all__ = ["EdgeRefiner", "TableRefiner", "TestTimeWrapper", "trained_model"]
