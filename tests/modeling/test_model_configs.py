"""Every tabletop config instantiates and runs; the published key layouts load strictly."""
from pathlib import Path

import pytest
import torch

from msm_plugin.config import LazyConfig, instantiate
from helpers.shared_data import PARITY, fake_state_dict, to_our_keys


ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs" / "tabletop"

CASES = {
    "msmformer_rgbd.py": ("MSDecoder", 6, "official_rgbd_first_stage.keys", 52_521_987),
    "masked_rgbd.py": ("MaskedDecoder", 6, None, 52_521_987),
    "msmformer_rgbd_zoomin.py": ("MSDecoder", 8, "official_rgbd_zoomin.keys", 55_679_491),
    "msmformer_rgb.py": ("MSDecoder", 9, "official_rgb_resnet50.keys", 39_221_251),
}


def _model(name):
    return instantiate(LazyConfig.load(str(CONFIGS / name)).model)


@pytest.mark.parametrize("name", sorted(CASES))
def test_config_instantiates_and_runs_a_forward_pass(name):
    decoder, layers, _, num_params = CASES[name]
    cfg = LazyConfig.load(str(CONFIGS / name))
    assert {"model", "dataloader", "optimizer", "lr_multiplier", "train"} <= set(cfg.keys())
    assert set(cfg.dataloader.test) == {"ocid", "osd"}
    torch.manual_seed(0)
    model = instantiate(cfg.model).eval()
    assert type(model.sem_seg_head.predictor).__name__ == decoder
    assert model.sem_seg_head.predictor.num_layers == layers
    assert sum(p.numel() for p in model.parameters()) == num_params
    g = torch.Generator().manual_seed(0)
    inp = {"image": torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8, generator=g),
           "xyz": torch.rand(3, 64, 64, generator=g)}
    with torch.no_grad():
        (res,) = model([inp])
    assert res["label_map"].shape == (64, 64)
    assert res["instances"]["masks"].shape[1:] == (64, 64)


def test_one_override_swaps_in_the_masked_decoder():
    cfg = LazyConfig.load(str(CONFIGS / "msmformer_rgbd.py"))
    cfg = LazyConfig.apply_overrides(cfg, ["model.transformer_decoder.name=MaskedDecoder"])
    assert cfg.model.transformer_decoder.name == "MaskedDecoder"
    # loading the ablation must not change the base config
    LazyConfig.load(str(CONFIGS / "masked_rgbd.py"))
    assert LazyConfig.load(str(CONFIGS / "msmformer_rgbd.py")).model.transformer_decoder.name == "MSDecoder"


def test_shared_values_are_stated_once():
    cfg = LazyConfig.load(str(CONFIGS / "msmformer_rgbd.py"))
    cfg = LazyConfig.apply_overrides(cfg, ["model.backbone.embedding_dim=32", "model.backbone.out_feature=emb",
                                           "model.pixel_decoder.mask_dim=128", "model.criterion.num_points=99",
                                           "model.criterion.class_weight=3.0"])
    m = cfg.model
    assert m.pixel_decoder.in_channels == m.transformer_decoder.in_channels == 32
    assert m.pixel_decoder.in_feature == "emb" and m.transformer_decoder.mask_dim == 128
    assert m.criterion.num_classes == m.transformer_decoder.num_classes
    assert m.criterion.matcher.num_points == 99 and m.criterion.matcher.cost_class == 3.0
    assert "num_queries" not in m  # the decoder's
    ucn = LazyConfig.apply_overrides(LazyConfig.load(str(CONFIGS / "ucn_rgbd.py")), ["model.backbone.out_feature=emb"])
    assert ucn.model.embedding_key == "emb"
    # the RGB model's decoder reads the deformable pixel decoder's maps
    rgb = LazyConfig.apply_overrides(LazyConfig.load(str(CONFIGS / "msmformer_rgb.py")), ["model.pixel_decoder.conv_dim=32"])
    assert rgb.model.transformer_decoder.in_channels == 32 and rgb.model.transformer_decoder.mask_dim == 256


@pytest.mark.skipif(not PARITY.is_dir(), reason="../shared/parity is absent")
@pytest.mark.parametrize("name", [n for n, c in sorted(CASES.items()) if c[2]])
def test_published_key_layout_loads_strictly(name):
    state = to_our_keys(fake_state_dict(CASES[name][2]))
    model = _model(name)
    model.load_state_dict(state, strict=True)


def test_ucn_config_trains_and_segments():
    cfg = LazyConfig.load(str(CONFIGS / "ucn_rgbd.py"))
    assert {"model", "dataloader", "optimizer", "lr_multiplier", "train"} <= set(cfg.keys())
    torch.manual_seed(0)
    model = instantiate(cfg.model)
    # Same backbone layout as MSMFormer's, so a UCN checkpoint pre-trains MSMFormer.
    assert sum(p.numel() for p in model.backbone.parameters()) == 42_635_008
    cfg.optimizer.params.model = model
    optimizer = instantiate(cfg.optimizer)
    assert isinstance(optimizer, torch.optim.Adam) and optimizer.param_groups[0]["lr"] == 1e-5
    g = torch.Generator().manual_seed(0)
    masks = torch.zeros(2, 64, 64, dtype=torch.bool)
    masks[0, 4:24, 4:24] = True
    masks[1, 30:60, 30:60] = True
    inp = {"image": torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8, generator=g),
           "xyz": torch.rand(3, 64, 64, generator=g) + 0.5,
           "instances": {"masks": masks, "classes": torch.ones(2, dtype=torch.long)}}
    losses = model([inp])
    assert set(losses) == {"loss_intra", "loss_inter"} and all(torch.isfinite(v) for v in losses.values())
    model.eval()
    with torch.no_grad():
        (res,) = model([inp])
    assert res["label_map"].shape == (64, 64) and res["confidence"].shape == (64, 64)
