"""Fake stages for ZoomInRefiner tests: outputs in the inference contract, a first stage that
returns the ground truth, and a second stage that decodes object ids from grey levels."""
import torch
from torch import nn

from msm_plugin.structures import label_map_to_masks


# Object k is painted with grey level 40 * k + 20; the fake second stage decodes it back.
def paint(label: torch.Tensor) -> torch.Tensor:
    grey = torch.where(label > 0, 40 * label + 20, torch.zeros_like(label))
    return grey.clamp(0, 255).to(torch.uint8).expand(3, -1, -1).clone()


def contract_output(label_map: torch.Tensor) -> dict:
    masks = label_map_to_masks(label_map)
    return {
        "instances": {"masks": masks, "scores": torch.ones(masks.shape[0])},
        "label_map": label_map,
        "confidence": (label_map > 0).float(),
    }


class GroundTruthStage(nn.Module):
    """First stage: returns the input's ground-truth label map."""

    def forward(self, batched_inputs):
        return [contract_output(x["label"].long()) for x in batched_inputs]


class GreyLevelStage(nn.Module):
    """Second stage: decodes object ids from grey levels; records its batch sizes."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, batched_inputs):
        self.calls.append(len(batched_inputs))
        outs = []
        for x in batched_inputs:
            assert x["image"].dtype == torch.uint8 and x["image"].shape[0] == 3
            grey = x["image"][0].long()
            label = torch.where(grey >= 40, (grey - 20 + 20) // 40, torch.zeros_like(grey))
            outs.append(contract_output(label))
        return outs
