import pytest
import torch
import torch.nn.functional as F

from msm_plugin.modeling.ucn import connected_components, select_seeds, vmf_mean_shift
from helpers.tolerance import assert_close_scaled


def vmf_like_clusters(sizes, dim=16, spread=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = F.normalize(torch.randn(len(sizes), dim, generator=g), dim=1)
    points, truth = [], []
    for k, n in enumerate(sizes):
        noise = spread * torch.randn(n, dim, generator=g)
        points.append(F.normalize(centres[k] + noise, dim=1))
        truth.append(torch.full((n,), k))
    perm = torch.randperm(sum(sizes), generator=g)
    return torch.cat(points)[perm], torch.cat(truth)[perm], centres


def test_recovers_well_separated_clusters_largest_is_background():
    x, truth, centres = vmf_like_clusters([400, 150, 250, 100])
    result = vmf_mean_shift(x, num_seeds=30)
    labels = result.labels
    assert labels.shape == (900,) and labels.dtype == torch.int64
    assert sorted(torch.unique(labels).tolist()) == [0, 1, 2, 3]
    # each true cluster maps to exactly one predicted id: a perfect partition
    for k in range(4):
        assert torch.unique(labels[truth == k]).numel() == 1
    # the largest cluster (truth 0, 400 points) is 0; the rest by decreasing size
    assert (labels[truth == 0] == 0).all()
    assert (labels[truth == 2] == 1).all() and (labels[truth == 1] == 2).all()
    assert (labels[truth == 3] == 3).all()
    # centres are unit vectors close to the true directions
    assert result.centers.shape == (4, 16)
    assert_close_scaled(result.centers.norm(dim=1), torch.ones(4), 1e-5)
    assert (result.centers[0] @ centres[0]) > 0.99


def test_deterministic_and_subsampled():
    x, truth, _ = vmf_like_clusters([300, 200, 100], seed=1)
    a = vmf_mean_shift(x, seed=3).labels
    b = vmf_mean_shift(x, seed=3).labels
    assert torch.equal(a, b)
    c = vmf_mean_shift(x, max_pixels=120, seed=3).labels
    assert c.shape == (600,)
    for k in range(3):
        assert torch.unique(c[truth == k]).numel() == 1
    assert (c[truth == 0] == 0).all()


def test_close_seeds_merge_transitively():
    # a chain of seeds 0.03 apart (cosine distance < epsilon 0.04) forms one component even
    # though its ends are farther apart than epsilon; a far seed stays alone
    angles = torch.tensor([0.0, 0.34, 0.68, 2.5])  # 0.5 * (1 - cos(0.34)) ~= 0.029
    z = torch.stack([torch.cos(angles), torch.sin(angles)], dim=1)
    ids = connected_components(z, 0.04)
    assert ids.tolist() == [0, 0, 0, 1]
    assert 0.5 * (1 - z[0] @ z[2]) > 0.04


def test_seeds_first_random_then_farthest():
    x = F.normalize(torch.tensor([[1.0, 0.0], [0.99, 0.1], [-1.0, 0.0], [0.0, 1.0]]), dim=1)
    idx = select_seeds(x, 3, generator=torch.Generator().manual_seed(0))
    first = idx[0].item()
    # the second seed is the farthest from the first
    d = 0.5 * (1 - x @ x[first])
    assert idx[1].item() == int(torch.argmax(d))
    assert len(set(idx.tolist())) == 3
    assert select_seeds(x, 10, generator=torch.Generator()).numel() == 4  # clamped to N


def test_identical_points_one_cluster():
    x = F.normalize(torch.ones(50, 8), dim=1)
    result = vmf_mean_shift(x)
    assert (result.labels == 0).all() and result.centers.shape == (1, 8)


def test_nearby_modes_merge_into_one_cluster():
    # two tight groups 0.01 apart in cosine distance (< epsilon 0.04) plus a far group
    a = F.normalize(torch.tensor([1.0, 0.0, 0.0]), dim=0)
    b = F.normalize(torch.tensor([1.0, 0.2, 0.0]), dim=0)  # 0.5 * (1 - cos) ~= 0.0098
    c = torch.tensor([0.0, 0.0, 1.0])
    x = torch.cat([a.expand(60, 3), b.expand(50, 3), c.expand(40, 3)])
    labels = vmf_mean_shift(x, num_seeds=10).labels
    assert (labels[:110] == 0).all() and (labels[110:] == 1).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    x, _, _ = vmf_like_clusters([300, 200, 100], seed=4)
    cpu = vmf_mean_shift(x, seed=5).labels
    gpu = vmf_mean_shift(x.cuda(), seed=5).labels
    assert gpu.device.type == "cuda" and torch.equal(gpu.cpu(), cpu)
