import torch
import torch.nn.functional as F
from torch import nn

from msm_plugin.modeling.ucn import UCN
from msm_plugin.registry import build_meta_arch


class TinyEmbeddingNet(nn.Module):
    """forward(image, xyz) -> {"embeddings": (B, D, H, W) unit vectors}."""

    def __init__(self, dim=8):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(6, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, dim, 1)
        )

    def forward(self, image, xyz=None):
        return {"embeddings": F.normalize(self.net(torch.cat([image, xyz], dim=1)), dim=1)}


def synthetic_sample(seed=0, h=24, w=32):
    g = torch.Generator().manual_seed(seed)
    image = torch.full((3, h, w), 90, dtype=torch.uint8)
    xyz = torch.zeros(3, h, w)
    xyz[2] = 1.0
    masks = torch.zeros(2, h, w, dtype=torch.bool)
    masks[0, 3:11, 4:14] = True
    masks[1, 12:21, 18:29] = True
    image[:, masks[0]] = torch.tensor([200, 30, 30], dtype=torch.uint8).view(3, 1)
    image[:, masks[1]] = torch.tensor([30, 200, 60], dtype=torch.uint8).view(3, 1)
    noise = torch.randint(-5, 6, (3, h, w), generator=g)
    image = (image.int() + noise).clamp(0, 255).to(torch.uint8)
    xyz[2, masks[0]] = 0.8
    xyz[2, masks[1]] = 0.7
    return {
        "image": image,
        "xyz": xyz,
        "instances": {"masks": masks, "classes": torch.ones(2, dtype=torch.long)},
        "height": h,
        "width": w,
    }


def test_ucn_trains_and_segments():
    torch.manual_seed(0)
    model = UCN(backbone=TinyEmbeddingNet(), num_seeds=20)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    batch = [synthetic_sample(0), synthetic_sample(1)]
    losses = []
    model.train()
    for _ in range(40):
        loss_dict = model(batch)
        assert set(loss_dict) == {"loss_intra", "loss_inter"}
        loss = sum(loss_dict.values())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]

    model.eval()
    with torch.no_grad():
        (out,) = model([synthetic_sample(2)])
    label_map = out["label_map"]
    assert label_map.shape == (24, 32) and label_map.dtype == torch.int64
    ids = torch.unique(label_map).tolist()
    assert ids == list(range(len(ids)))  # 0 plus 1..N, no gaps
    masks, scores = out["instances"]["masks"], out["instances"]["scores"]
    assert masks.dtype == torch.bool and masks.shape == (len(ids) - 1, 24, 32)
    assert torch.equal(scores, torch.ones(len(ids) - 1))
    for k in range(1, len(ids)):
        assert torch.equal(masks[k - 1], label_map == k)
    conf = out["confidence"]
    assert conf.shape == (24, 32) and conf.min() >= 0 and conf.max() <= 1
    assert (conf[label_map == 0] == 0).all()
    # the two objects are found as two instances
    gt = synthetic_sample(2)["instances"]["masks"]
    for m in gt:
        best = max(((masks[i] & m).sum() / (masks[i] | m).sum()).item() for i in range(len(masks)))
        assert best > 0.8


def test_ucn_inference_depth_filter_and_resize():
    torch.manual_seed(0)
    sample = synthetic_sample()
    model = UCN(backbone=TinyEmbeddingNet(), num_seeds=10, depth_filter_threshold=0.8).eval()
    sample["xyz"].zero_()  # no valid depth anywhere: every cluster is dropped
    (out,) = model([sample])
    assert (out["label_map"] == 0).all() and out["instances"]["masks"].shape[0] == 0
    sample = synthetic_sample()
    sample["height"], sample["width"] = 12, 16
    (out,) = model([sample])
    assert out["label_map"].shape == (12, 16) and out["confidence"].shape == (12, 16)
    assert out["instances"]["masks"].shape[-2:] == (12, 16)


def test_ucn_is_registered_and_checks_inputs():
    model = build_meta_arch("UCN", backbone=TinyEmbeddingNet(), max_pixels=100)
    assert isinstance(model, UCN) and model.num_seeds == 100
    sample = synthetic_sample()
    del sample["instances"]
    model.train()
    try:
        model([sample])
    except KeyError as e:
        assert "instances" in str(e)
    else:
        raise AssertionError("missing instances must raise")
