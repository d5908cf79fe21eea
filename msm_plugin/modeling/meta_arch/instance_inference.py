"""MSMFormer's inference post-processing: class and mask logits -> instances, label map and
confidence (docs/CONTRACTS.md, "Model output").

Shared by ``MSMFormer`` and by the runners of an exported network
(``msm_plugin.export.OnnxRuntimeModel``), so both give the same outputs for the same logits.
"""
from typing import List, Sequence, Tuple

import torch
import torch.nn.functional as F

from msm_plugin.structures import masks_to_label_map

__all__ = ["instance_inference", "batch_instance_inference", "mask_confidence"]


def instance_inference(
    logits: torch.Tensor,
    mask_logits: torch.Tensor,
    *,
    padded: Tuple[int, int],
    size: Tuple[int, int],
    out_size: Tuple[int, int],
    score_threshold: float,
    topk: int,
    overlap_threshold: float = 0.0,
) -> dict:
    """One image's instances (the authors' instance inference).

    Softmax over the 3 logits; top-K of the flattened (query, class in {0 background,
    1 object}) probabilities; mask = logit > 0; score = class probability x mean sigmoid
    inside the mask; keep score > ``score_threshold``, in descending score order; then,
    with ``overlap_threshold`` > 0, drop a mask whose pixels not already taken by more
    confident kept masks are under that fraction of its area (Mask2Former's rule).

    Args:
        logits: (Q, 3) class logits.
        mask_logits: (Q, H', W') mask logits at mask-feature resolution.
        padded: (Hp, Wp) padded input size (masks are first resized to it).
        size: (H, W) unpadded input size (masks are cropped to it).
        out_size: (height, width) of the output.
        score_threshold: keep instances scoring above it.
        topk: candidates taken from the flattened (query, class) probabilities.
        overlap_threshold: in [0, 1]; 0 keeps all.

    Returns:
        {"instances": {"masks" (N, height, width) bool, "scores" (N,)}, "label_map"
        (height, width) int64 (ids 1..N in score order, the most confident mask wins each
        pixel), "confidence" (height, width) float in [0, 1] (``mask_confidence``)}.
    """
    probs = logits.float().softmax(-1)[:, :-1]  # (Q, 2): background, object
    num_cls = probs.shape[1]
    k = min(topk, probs.numel())
    top_scores, top_idx = probs.flatten().topk(k, sorted=True)
    query_idx = torch.div(top_idx, num_cls, rounding_mode="floor")
    # a score is the class probability times a mean sigmoid (< 1), so a candidate whose class
    # probability is not above the threshold cannot be kept: leave it out before its mask is
    # resized to the output size (most of the time at a large frame's size); the rest keep
    # their top-K order, so the instances are the same (scores up to float rounding)
    hopeful = top_scores > score_threshold
    top_scores, query_idx = top_scores[hopeful], query_idx[hopeful]
    if query_idx.numel() == 0:
        m = torch.zeros((0, *out_size), dtype=torch.float32, device=mask_logits.device)
    else:  # resizing is per channel, so the chosen queries can be resized alone
        m = mask_logits[query_idx][None].float()
        m = F.interpolate(m, size=padded, mode="bilinear", align_corners=False)
        m = m[:, :, : size[0], : size[1]]
        if tuple(out_size) != tuple(size):
            m = F.interpolate(m, size=out_size, mode="bilinear", align_corners=False)
        m = m[0]
    masks = m > 0
    maskf = masks.flatten(1).float()
    mask_scores = (m.sigmoid().flatten(1) * maskf).sum(1) / (maskf.sum(1) + 1e-6)
    scores = top_scores * mask_scores
    keep = scores > score_threshold
    scores, masks, m = scores[keep], masks[keep], m[keep]
    # stable descending order (ties broken by top-K rank): deterministic
    order = torch.sort(scores, descending=True, stable=True)[1]
    scores, masks, m = scores[order], masks[order], m[order]
    if overlap_threshold > 0 and masks.shape[0] > 0:
        # Mask2Former's overlap rule: drop a mask that more confident kept masks mostly
        # cover (duplicates, fragments), so the next ones may claim its pixels
        taken = torch.zeros_like(masks[0])
        kept = []
        for j in range(masks.shape[0]):
            area = masks[j].sum()
            visible = (masks[j] & ~taken).sum()
            if area > 0 and visible >= overlap_threshold * area:
                kept.append(j)
                taken |= masks[j]
        kept = torch.tensor(kept, dtype=torch.long, device=masks.device)
        scores, masks, m = scores[kept], masks[kept], m[kept]

    # masks are in score order: the most confident mask wins each pixel
    label_map = masks_to_label_map(masks, first_wins=True)
    return {
        "instances": {"masks": masks, "scores": scores},
        "label_map": label_map,
        "confidence": mask_confidence(m, masks, label_map),
    }


def batch_instance_inference(
    pred_logits: torch.Tensor,
    pred_masks: torch.Tensor,
    batched_inputs: List[dict],
    *,
    padded: Tuple[int, int],
    image_sizes: Sequence[Tuple[int, int]],
    score_threshold: float,
    topk: int,
    overlap_threshold: float = 0.0,
) -> List[dict]:
    """``instance_inference`` of every image of a batch, each at its input's optional
    "height"/"width" (else its unpadded size ``image_sizes[i]``).

    Args:
        pred_logits: (B, Q, 3); pred_masks: (B, Q, H', W') (the decoder's outputs).
        batched_inputs: the model inputs (only "height"/"width" are read).
        padded: (Hp, Wp) padded size of the batch; image_sizes: unpadded (H, W) per image.
        score_threshold, topk, overlap_threshold: as for ``instance_inference``.
    """
    results = []
    for i, d in enumerate(batched_inputs):
        size = tuple(image_sizes[i])
        out_size = (int(d.get("height", size[0])), int(d.get("width", size[1])))
        results.append(instance_inference(
            pred_logits[i], pred_masks[i], padded=tuple(padded), size=size, out_size=out_size,
            score_threshold=score_threshold, topk=topk, overlap_threshold=overlap_threshold,
        ))
    return results


def mask_confidence(mask_logits: torch.Tensor, masks: torch.Tensor, label_map: torch.Tensor) -> torch.Tensor:
    """(H, W) in [0, 1]: ReLU(mask logit) / its maximum inside the mask, read from the
    mask that owns the pixel (``label_map``, ids 1..N into ``masks`` (N, H, W)); 0 on
    background."""
    if masks.shape[0] == 0:
        return torch.zeros(label_map.shape, dtype=torch.float32, device=label_map.device)
    sim = F.relu(mask_logits) * masks  # (N, H, W)
    peak = sim.amax(dim=(1, 2), keepdim=True)
    sim = torch.where(peak > 0, sim / peak, torch.zeros((), dtype=sim.dtype, device=sim.device))
    owner = (label_map - 1).clamp(min=0)[None]
    confidence = sim.gather(0, owner)[0]
    confidence = torch.where(label_map > 0, confidence, torch.zeros((), dtype=sim.dtype, device=sim.device))
    return confidence.clamp_(0.0, 1.0)
