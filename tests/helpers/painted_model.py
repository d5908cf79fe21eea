"""A fake first-stage segmenter for the tests of the test-time stages: it reads its label map
off the colour image, where :func:`paint_labels` painted each object's id, so that a test of a
refiner controls exactly which objects "the network" found."""
import numpy as np
import torch
from torch import nn

# object k is painted (B, G, R) = (BASE + STEP * k, 0, 255); the rest (H, W) grey
BASE, STEP, MAX_ID = 20, 20, 11


def paint_labels(label: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR of an (H, W) label map with ids 0..MAX_ID."""
    label = np.asarray(label)
    if label.max(initial=0) > MAX_ID:
        raise ValueError(f"paint_labels: ids up to {MAX_ID}, got {label.max()}")
    bgr = np.full(label.shape + (3,), 128, np.uint8)
    obj = label > 0
    bgr[obj] = np.stack([BASE + STEP * label[obj], np.zeros(obj.sum()), np.full(obj.sum(), 255)], -1)
    return bgr


class PaintedLabelModel(nn.Module):
    """The inference contract (docs/CONTRACTS.md): per input, the label map painted into its
    image (by :func:`paint_labels`), each object scoring ``score``."""

    def __init__(self, score: float = 0.9):
        super().__init__()
        self.score = float(score)

    def forward(self, batched_inputs):
        outs = []
        for x in batched_inputs:
            b, g, r = (x["image"][c].long() for c in range(3))
            painted = (g == 0) & (r == 255) & (b >= BASE + STEP)
            label = torch.where(painted, (b - BASE) // STEP, torch.zeros_like(b))
            ids = torch.unique(label[label > 0])
            renum = torch.zeros(int(label.max()) + 1, dtype=torch.long)
            renum[ids] = torch.arange(1, len(ids) + 1)
            label = renum[label]
            masks = label[None] == torch.arange(1, len(ids) + 1).view(-1, 1, 1)
            outs.append({"label_map": label, "confidence": (label > 0).float(),
                         "instances": {"masks": masks, "scores": torch.full((len(ids),), self.score)}})
        return outs
