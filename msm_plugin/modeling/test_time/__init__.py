"""Test-time stages around a trained segmenter: the input size it runs at and the refinement of
its masks with the table plane (post-processing on NumPy arrays, table_refine.py)."""
from .table_refine import TableRefiner
from .wrapper import TestTimeWrapper, trained_model

__all__ = ["TableRefiner", "TestTimeWrapper", "trained_model"]
