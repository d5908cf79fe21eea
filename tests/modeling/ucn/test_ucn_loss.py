import math

import torch
import torch.nn.functional as F

from msm_plugin.modeling.ucn import EmbeddingLoss, sample_pixels_per_cluster


def one_hot_embeddings(labels, dim=8):
    return F.one_hot(labels, dim).permute(0, 3, 1, 2).float()  # (B, D, H, W)


def test_zero_when_clusters_perfect_and_margins_hold():
    labels = torch.zeros(2, 6, 6, dtype=torch.long)
    labels[:, 1:3, 1:3] = 1
    labels[0, 4:, 4:] = 2
    # orthogonal unit directions: intra distance 0, inter distance exactly delta = 0.5
    loss = EmbeddingLoss()(one_hot_embeddings(labels), labels)
    assert loss["loss_intra"].item() == 0.0 and loss["loss_inter"].item() == 0.0


def test_positive_otherwise_and_finite_gradients():
    torch.manual_seed(0)
    labels = torch.zeros(1, 8, 8, dtype=torch.long)
    labels[0, :4] = 1
    # noisy embeddings around one shared direction: spread clusters, means too close
    raw = (torch.randn(1, 4, 8, 8) + 3 * F.one_hot(torch.tensor(0), 4).view(1, 4, 1, 1))
    raw.requires_grad_(True)
    loss = EmbeddingLoss()(F.normalize(raw, dim=1), labels)
    assert loss["loss_intra"].item() > 0 and loss["loss_inter"].item() > 0
    (loss["loss_intra"] + loss["loss_inter"]).backward()
    assert torch.isfinite(raw.grad).all() and raw.grad.abs().sum() > 0
    # only the inter term: two clusters closer than delta, each tight
    emb = torch.zeros(1, 2, 8, 8)
    emb[0, 0] = 1.0
    emb[0, :, :4] = torch.tensor([math.cos(0.5), math.sin(0.5)]).view(2, 1, 1)
    out = EmbeddingLoss()(emb, labels)
    assert out["loss_intra"].item() == 0.0 and out["loss_inter"].item() > 0


def reference_loss(x, labels, alpha=0.02, delta=0.5, beyond_only=False):
    # plain loops over the published formulas, for one image: x (N, D), labels (N,)
    ids = sorted(set(labels.tolist()) - {-1})
    k = len(ids)
    means = {c: F.normalize(x[labels == c].sum(0), dim=0) for c in ids}
    d = {c: 0.5 * (1 - x[labels == c] @ means[c]) for c in ids}
    intra = 0.0
    if any((d[c] > alpha).any() for c in ids):
        for c in ids:
            terms = d[c] ** 2 if not beyond_only else (d[c] ** 2) * (d[c] > alpha)
            intra += terms.sum().item() / (k * max((d[c] > alpha).sum().item(), 50))
    inter = 0.0
    for a in ids:
        for b in ids:
            if a != b:
                inter += max(0.0, delta - 0.5 * (1 - (means[a] @ means[b]).item())) ** 2
    inter = inter / (k * (k - 1) / 2) if k > 1 else 0.0
    return 10 * intra, 10 * inter


def test_matches_reference_normalisation():
    torch.manual_seed(1)
    labels = torch.randint(-1, 4, (1, 12, 12))
    emb = F.normalize(torch.randn(1, 5, 12, 12) + 2 * F.one_hot(labels.clamp(min=0), 5).permute(0, 3, 1, 2), dim=1)
    x = emb[0].flatten(1).T
    for beyond in (False, True):
        out = EmbeddingLoss(intra_beyond_alpha_only=beyond)(emb, labels)
        ref_intra, ref_inter = reference_loss(x, labels.flatten(), beyond_only=beyond)
        assert math.isclose(out["loss_intra"].item(), ref_intra, rel_tol=1e-4)
        assert math.isclose(out["loss_inter"].item(), ref_inter, rel_tol=1e-4)


def test_batch_is_averaged_per_image():
    torch.manual_seed(2)
    labels = torch.randint(0, 3, (2, 6, 6))
    emb = F.normalize(torch.randn(2, 4, 6, 6), dim=1)
    both = EmbeddingLoss()(emb, labels)
    singles = [EmbeddingLoss()(emb[i : i + 1], labels[i : i + 1]) for i in range(2)]
    for key in ("loss_intra", "loss_inter"):
        assert torch.isclose(both[key], (singles[0][key] + singles[1][key]) / 2)


def test_sample_pixels_per_cluster():
    labels = torch.zeros(40, 40, dtype=torch.long)
    labels[:10] = 1  # 400 pixels
    labels[10:12] = 2  # 80 pixels
    labels[39, 39] = -1
    out = sample_pixels_per_cluster(labels, 100, generator=torch.Generator().manual_seed(0))
    counts = {k: int((out == k).sum()) for k in (0, 1, 2)}
    assert counts == {0: 100, 1: 100, 2: 80}
    kept = out >= 0
    assert torch.equal(out[kept], labels[kept])  # sampled pixels keep their ids
    assert out[39, 39] == -1
