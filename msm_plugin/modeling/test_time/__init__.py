"""Test-time wrappers around a trained segmenter: the input size it runs at and the
refinement of its masks with the table plane."""
from .wrapper import TestTimeWrapper, trained_model

__all__ = ["TestTimeWrapper", "trained_model"]
