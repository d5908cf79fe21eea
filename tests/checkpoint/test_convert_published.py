"""The three published key layouts (../shared/parity/*.keys) convert onto the models of the
three configs with every key mapped and none left over, and the converted models run on a
real frame with finite outputs. Skips when ../shared is absent."""

import pytest
import torch

from msm_plugin.checkpoint import convert_checkpoint, detect_layout
from msm_plugin.config import LazyConfig, instantiate
from helpers.shared_data import FRAMES, PARITY, ROOT, fakeweights
from helpers.tolerance import assert_close_scaled


# config -> (key file, tensors, parameters, decoder layers, input size of the forward pass)
CASES = {
    "msmformer_rgbd.py": ("official_rgbd_first_stage.keys", 562, 52_521_987, 6, (32, 64)),
    "msmformer_rgbd_zoomin.py": ("official_rgbd_zoomin.keys", 598, 55_679_491, 8, (32, 32)),
    "msmformer_rgb.py": ("official_rgb_resnet50.keys", 564, 39_221_251, 9, (64, 64)),
}

pytestmark = pytest.mark.skipif(
    not all((PARITY / keys).is_file() for keys, *_ in CASES.values()) or not (PARITY / "fakeweights.py").is_file(),
    reason="../shared/parity is absent",
)


@pytest.fixture(scope="module", params=sorted(CASES))
def converted(request):
    """(config name, fake published state_dict, the converted model in eval mode, conversion)."""
    torch.set_num_threads(2)
    name = request.param
    fw = fakeweights()
    published = fw.fake_state_dict(str(PARITY / CASES[name][0]))
    model = instantiate(LazyConfig.load(str(ROOT / "configs" / "tabletop" / name)).model)
    conversion = convert_checkpoint(published, model, source=CASES[name][0])
    model.load_state_dict(conversion.state_dict, strict=True)
    return name, published, model.eval(), conversion


def test_every_listed_key_is_mapped_and_none_left_over(converted):
    name, published, model, conversion = converted
    keys, num_tensors, num_params, num_layers, _ = CASES[name]
    assert conversion.layout == "msmformer" == detect_layout(published)
    assert len(published) == num_tensors == len(conversion.state_dict) == len(model.state_dict())
    assert set(conversion.state_dict) == set(model.state_dict())
    assert not conversion.left_at_init and not conversion.ignored and not conversion.filled
    assert sum(p.numel() for p in model.parameters()) == num_params
    assert model.sem_seg_head.predictor.num_layers == num_layers
    # each published tensor lands, unchanged, under its renamed key
    for key, value in published.items():
        ours = "backbone." + key[len("pretrained_backbone."):] if key.startswith("pretrained_backbone.") else key
        assert torch.equal(model.state_dict()[ours], value), key
    # our buffers the published model lacks are not saved
    assert {"pixel_mean", "pixel_std"}.isdisjoint(model.state_dict())


def test_converted_model_runs_on_a_real_frame(converted):
    if not (FRAMES / "000000-color.png").is_file():
        pytest.skip("../shared/real_frames is absent")
    name, _, model, _ = converted
    h, w = CASES[name][4]
    image, xyz = fakeweights().real_frame_input(str(FRAMES), "000000", h, w)
    inputs = [{"image": image} if model.input_format == "rgb" else {"image": image, "xyz": xyz}]
    with torch.no_grad():
        raw = model.raw_outputs(inputs)
        padded = tuple(-(-s // 32) * 32 for s in (h, w))
        result = model.postprocess(raw["pred_logits"][0], raw["pred_masks"][0], padded, (h, w), (h, w))
    assert raw["pred_logits"].shape == (1, 100, 3)
    assert len(raw["aux_outputs"]) == CASES[name][3]
    assert torch.isfinite(raw["pred_logits"]).all() and torch.isfinite(raw["pred_masks"]).all()
    assert result["label_map"].shape == (h, w)
    assert torch.isfinite(result["confidence"]).all()


def test_rgb_model_uses_the_loaders_normalisation(converted):
    name, _, model, _ = converted
    if name != "msmformer_rgb.py":
        pytest.skip("RGB model only")
    assert model.input_format == "rgb"
    assert type(model.backbone).__name__ == "ResNet"
    image = torch.randint(0, 256, (3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    images, xyz, _ = model.preprocess([{"image": image}])
    mean = torch.tensor([123.675, 116.28, 103.53]).view(3, 1, 1)
    std = torch.tensor([58.395, 57.12, 57.375]).view(3, 1, 1)
    assert xyz is None
    assert_close_scaled(images[0], (image.float() - mean) / std, 1e-5)


@pytest.fixture(scope="module")
def ucn_checkpoint():
    """A UCN backbone checkpoint as UCN saved it: the published first stage's backbone
    tensors under ``module.fcn.*`` / ``module.fcn_depth.*``."""
    published = fakeweights().fake_state_dict(str(PARITY / "official_rgbd_first_stage.keys"))
    prefix = "pretrained_backbone."
    return {"module." + k[len(prefix):]: v for k, v in published.items() if k.startswith(prefix)}


def test_ucn_checkpoint_converts_into_the_ucn_config(ucn_checkpoint):
    if not (ROOT / "configs" / "tabletop" / "ucn_rgbd.py").is_file():
        pytest.skip("configs/tabletop/ucn_rgbd.py is absent")
    assert len(ucn_checkpoint) == 2 * 218 and detect_layout(ucn_checkpoint) == "ucn"
    model = instantiate(LazyConfig.load(str(ROOT / "configs" / "tabletop" / "ucn_rgbd.py")).model)
    conversion = convert_checkpoint(ucn_checkpoint, model)
    assert set(conversion.state_dict) == set(model.state_dict())
    model.load_state_dict(conversion.state_dict, strict=True)
    key = "fcn_depth.resnet34_8s.layer4.2.conv2.weight"
    assert torch.equal(model.state_dict()["backbone." + key], ucn_checkpoint["module." + key])


def test_ucn_checkpoint_into_msmformer_backbone_only(converted, ucn_checkpoint):
    name, _, model, _ = converted
    if name != "msmformer_rgbd.py":
        pytest.skip("RGB-D first stage only")
    conversion = convert_checkpoint(ucn_checkpoint, model, backbone_only=True)
    assert len(conversion.state_dict) == 2 * 218
    assert set(conversion.left_at_init) == {k for k in model.state_dict() if not k.startswith("backbone.")}
