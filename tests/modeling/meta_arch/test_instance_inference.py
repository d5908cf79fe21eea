"""instance_inference leaves out candidates whose class probability cannot reach the score
threshold before resizing their masks: the result is that of scoring every top-K candidate
(the same instances; scores up to float rounding, the resizing being vectorised differently)."""
import pytest
import torch
import torch.nn.functional as F

from msm_plugin.modeling.meta_arch.instance_inference import instance_inference
from msm_plugin.structures import masks_to_label_map


def _every_candidate(logits, mask_logits, *, padded, size, out_size, score_threshold, topk):
    """The rule with every top-K candidate's mask resized and scored (no early exit)."""
    probs = logits.float().softmax(-1)[:, :-1]
    top_scores, top_idx = probs.flatten().topk(min(topk, probs.numel()), sorted=True)
    m = F.interpolate(mask_logits[top_idx // probs.shape[1]][None].float(), size=padded, mode="bilinear",
                      align_corners=False)[:, :, : size[0], : size[1]]
    m = F.interpolate(m, size=out_size, mode="bilinear", align_corners=False)[0]
    masks = m > 0
    maskf = masks.flatten(1).float()
    scores = top_scores * (m.sigmoid().flatten(1) * maskf).sum(1) / (maskf.sum(1) + 1e-6)
    keep = scores > score_threshold
    scores, masks = scores[keep], masks[keep]
    order = torch.sort(scores, descending=True, stable=True)[1]
    return scores[order], masks[order]


@pytest.mark.parametrize("threshold", [-1.0, 0.0, 0.3, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_kept_instances_are_those_of_scoring_every_candidate(threshold, seed):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(30, 3, generator=g) * 3
    mask_logits = torch.randn(30, 12, 16, generator=g) * 4
    kw = dict(padded=(48, 64), size=(40, 64), out_size=(75, 120), score_threshold=threshold, topk=20)
    out = instance_inference(logits, mask_logits, **kw)
    scores, masks = _every_candidate(logits, mask_logits, **kw)
    torch.testing.assert_close(out["instances"]["scores"], scores, rtol=1e-5, atol=1e-6)
    assert torch.equal(out["instances"]["masks"], masks)
    assert torch.equal(out["label_map"], masks_to_label_map(masks, first_wins=True))
    assert out["confidence"].shape == (75, 120)


def test_no_candidate_above_the_threshold_gives_an_empty_result_at_the_output_size():
    logits = torch.tensor([[0.0, 0.0, 5.0]]).repeat(8, 1)  # every query says "no object"
    out = instance_inference(logits, torch.randn(8, 6, 8), padded=(24, 32), size=(24, 32), out_size=(30, 40),
                             score_threshold=0.5, topk=5)
    assert out["instances"]["masks"].shape == (0, 30, 40) and out["instances"]["scores"].shape == (0,)
    assert out["label_map"].shape == (30, 40) and not out["label_map"].any()
    assert out["confidence"].shape == (30, 40) and not out["confidence"].any()
