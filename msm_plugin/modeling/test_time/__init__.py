"""Test-time stages around a trained segmenter: the input size it runs at, the sharpening of its
outlines with the frame's colour and depth edges (edge_refine.py) and the refinement of its masks
with the table plane (table_refine.py); post-processing on NumPy arrays. Each stage that finds
no table plane or drops most of what it received says so in a note (notes.py)."""
from .edge_refine import EdgeRefiner
from .notes import MOST_DROPPED
from .table_refine import TableRefiner, TableReport, TableResult
from .wrapper import TestTimeWrapper, trained_model

__all__ = ["EdgeRefiner", "MOST_DROPPED", "TableRefiner", "TableReport", "TableResult", "TestTimeWrapper",
           "trained_model"]
