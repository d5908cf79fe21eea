"""Mask2Former's set criterion: Hungarian-matched class, mask BCE and dice losses."""
from typing import Dict, List

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from .matcher import HungarianMatcher
from .point_sampling import calculate_uncertainty, get_uncertain_point_coords_with_randomness, point_sample


def dice_loss(inputs: torch.Tensor, targets: torch.Tensor, num_masks: float) -> torch.Tensor:
    """Sum over masks of ``1 - (2|p t| + 1) / (|p| + |t| + 1)``, divided by num_masks.
    inputs: (N, P) logits; targets: (N, P) in {0, 1}."""
    inputs = inputs.sigmoid()
    numerator = 2 * (inputs * targets).sum(-1)
    denominator = inputs.sum(-1) + targets.sum(-1)
    return (1 - (numerator + 1) / (denominator + 1)).sum() / num_masks


def sigmoid_ce_loss(inputs: torch.Tensor, targets: torch.Tensor, num_masks: float) -> torch.Tensor:
    """Sum over masks of the mean-over-points sigmoid BCE, divided by num_masks."""
    loss = F.binary_cross_entropy_with_logits(inputs, targets, reduction="none")
    return loss.mean(1).sum() / num_masks


def _num_masks_all_workers(targets: List[Dict[str, torch.Tensor]], device: torch.device) -> float:
    num = torch.as_tensor([float(sum(len(t["labels"]) for t in targets))], device=device)
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(num)
        num = num / dist.get_world_size()
    return max(num.item(), 1.0)


class SetCriterion(nn.Module):
    """Loss of a set prediction: match queries to targets, then a weighted cross-entropy
    on every query's class (unmatched ones target "no object") and sigmoid BCE + dice on
    the matched masks at importance-sampled points. With deep supervision the same losses
    are added for every entry of ``aux_outputs`` (suffix ``_0``, ``_1``, ...).

    Returns weighted losses (the weights are already applied): ``loss_ce``, ``loss_mask``,
    ``loss_dice`` and their aux copies.

    Args:
        num_classes: object classes K; logits have K + 1 entries, the last "no object".
        matcher: the query-target matcher.
        class_weight: weight of the class loss.
        mask_weight: weight of the mask BCE loss.
        dice_weight: weight of the dice loss.
        eos_coef: class weight of "no object" (the ``empty_weight`` buffer is
            [1] * K + [eos_coef]).
        num_points: points per mask for the mask losses.
        oversample_ratio: candidate points per sampled point.
        importance_sample_ratio: share of points chosen by uncertainty.
        deep_supervision: add the losses of the aux outputs.
    """

    def __init__(
        self,
        *,
        num_classes: int = 2,
        matcher: HungarianMatcher,
        class_weight: float = 2.0,
        mask_weight: float = 5.0,
        dice_weight: float = 5.0,
        eos_coef: float = 0.1,
        num_points: int = 12544,
        oversample_ratio: float = 3.0,
        importance_sample_ratio: float = 0.75,
        deep_supervision: bool = True,
    ):
        super().__init__()
        self.num_classes = num_classes
        self.matcher = matcher
        self.weights = {"loss_ce": class_weight, "loss_mask": mask_weight, "loss_dice": dice_weight}
        self.num_points = num_points
        self.oversample_ratio = oversample_ratio
        self.importance_sample_ratio = importance_sample_ratio
        self.deep_supervision = deep_supervision
        empty_weight = torch.ones(num_classes + 1)
        empty_weight[-1] = eos_coef
        self.register_buffer("empty_weight", empty_weight)

    def forward(
        self, outputs: Dict[str, object], targets: List[Dict[str, torch.Tensor]]
    ) -> Dict[str, torch.Tensor]:
        """Args:
            outputs: the decoder's {"pred_logits" (B, Q, K+1), "pred_masks" (B, Q, H, W),
                "aux_outputs": [...]}.
            targets: per image {"labels": (M,) long, "masks": (M, H_t, W_t) bool/float}; all
                images' masks have the same (H_t, W_t) (padded by the model). M may be 0.
        Returns:
            dict of weighted scalar losses.
        """
        device = outputs["pred_logits"].device
        num_masks = _num_masks_all_workers(targets, device)
        losses = self._losses(outputs, targets, num_masks)
        if self.deep_supervision:
            for i, aux in enumerate(outputs.get("aux_outputs", [])):
                losses.update({f"{k}_{i}": v for k, v in self._losses(aux, targets, num_masks).items()})
        return losses

    def _losses(self, outputs, targets, num_masks: float) -> Dict[str, torch.Tensor]:
        indices = self.matcher(outputs, targets)
        losses = {"loss_ce": self._loss_labels(outputs, targets, indices)}
        losses.update(self._loss_masks(outputs, targets, indices, num_masks))
        return {k: v * self.weights[k] for k, v in losses.items()}

    def _loss_labels(self, outputs, targets, indices) -> torch.Tensor:
        logits = outputs["pred_logits"].float()
        target_classes = torch.full(logits.shape[:2], self.num_classes, dtype=torch.int64, device=logits.device)
        for b, (src, tgt) in enumerate(indices):
            target_classes[b, src.to(logits.device)] = targets[b]["labels"][tgt.to(targets[b]["labels"].device)].to(logits.device)
        return F.cross_entropy(logits.transpose(1, 2), target_classes, self.empty_weight)

    def _loss_masks(self, outputs, targets, indices, num_masks: float) -> Dict[str, torch.Tensor]:
        pred_masks = outputs["pred_masks"]
        # one gather for the whole batch: a gather per image would cost its backward a
        # zero-filled (B, Q, H, W) gradient per image, summed
        src = [src.to(pred_masks.device, torch.int64) for src, _ in indices]
        batch_idx = torch.cat([torch.full_like(s, b) for b, s in enumerate(src)])
        src_masks = pred_masks[batch_idx, torch.cat(src)]
        if src_masks.shape[0] == 0:
            zero = pred_masks.sum() * 0.0  # keeps the graph: safe to backpropagate
            return {"loss_mask": zero, "loss_dice": zero.clone()}
        tgt_masks = torch.cat(
            [targets[b]["masks"][tgt.to(targets[b]["masks"].device)] for b, (_, tgt) in enumerate(indices)]
        ).to(device=src_masks.device, dtype=torch.float32)
        src_masks = src_masks[:, None].float()
        tgt_masks = tgt_masks[:, None]
        with torch.no_grad():
            coords = get_uncertain_point_coords_with_randomness(
                src_masks, calculate_uncertainty, self.num_points, self.oversample_ratio, self.importance_sample_ratio
            )
            point_labels = point_sample(tgt_masks, coords).squeeze(1)
        point_logits = point_sample(src_masks, coords).squeeze(1)
        return {
            "loss_mask": sigmoid_ce_loss(point_logits, point_labels, num_masks),
            "loss_dice": dice_loss(point_logits, point_labels, num_masks),
        }
