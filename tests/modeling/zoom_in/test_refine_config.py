"""The two-stage refine config: each stage loads its own weights; the wrapper runs end to end."""
from pathlib import Path

import torch

from msm_plugin.config import LazyConfig, instantiate

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "tabletop" / "msmformer_rgbd_refine.py"


def test_refine_config_loads_each_stage_and_runs(tmp_path):
    cfg = LazyConfig.load(str(CONFIG))
    assert cfg.model.first_stage.model.transformer_decoder.num_layers == 6
    assert cfg.model.second_stage.model.transformer_decoder.num_layers == 8

    # A checkpoint of our own for the first stage: the config must load exactly these weights.
    torch.manual_seed(0)
    first = instantiate(cfg.model.first_stage.model)
    weights = tmp_path / "first.pth"
    torch.save({"model": first.state_dict()}, weights)
    LazyConfig.apply_overrides(
        cfg,
        [
            f"model.first_stage.weights={weights}",
            # Random weights score low: keep two instances so the second stage has crops.
            "model.first_stage.model.score_threshold=0.0",
            "model.first_stage.model.topk=2",
            "model.crop_size=32",
        ],
    )
    model = instantiate(cfg.model).eval()
    for k, v in first.state_dict().items():
        assert torch.equal(model.first_stage.state_dict()[k], v), k

    image = torch.randint(0, 255, (3, 48, 64), dtype=torch.uint8)
    xyz = torch.rand(3, 48, 64) + torch.tensor([0.0, 0.0, 0.5])[:, None, None]
    with torch.no_grad():
        out = model([{"image": image, "xyz": xyz}])[0]
    assert out["label_map"].shape == (48, 64)
    assert out["refined_label_map"].shape == (48, 64) and out["refined_label_map"].dtype == torch.int64
