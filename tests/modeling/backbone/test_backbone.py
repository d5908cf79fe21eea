"""Backbones: UCN ResNet34-8s / RGB-D fusion, detectron2-layout ResNet-50, FrozenBN."""

import pytest
import torch
import torch.nn.functional as F

from msm_plugin.modeling.backbone import DilatedResNet34, ResNet, ResNet34_8s, UCNRGBDBackbone
from msm_plugin.modeling.layers import FrozenBatchNorm2d
from msm_plugin.modeling.shape_spec import ShapeSpec
from msm_plugin.registry import BACKBONE_REGISTRY, build_backbone
from helpers.shared_data import fake_state_dict, published_shapes
from helpers.tolerance import assert_close_scaled, scaled_error


def _shapes(module):
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def _num_params(module):
    return sum(p.numel() for p in module.parameters())


# --------------------------------------------------------------------- UCN ResNet34-8s
def test_registered():
    assert BACKBONE_REGISTRY.get("UCNRGBDBackbone") is UCNRGBDBackbone
    assert BACKBONE_REGISTRY.get("ResNet") is ResNet
    assert isinstance(build_backbone("UCNRGBDBackbone", fusion="rgb", width=8), UCNRGBDBackbone)


@pytest.mark.parametrize("hw", [(97, 131), (33, 40), (64, 64)])
def test_resnet34_8s_any_size_full_resolution(hw):
    net = ResNet34_8s(width=8, embedding_dim=16).eval()
    x = torch.randn(2, 3, *hw)
    with torch.no_grad():
        trunk = net.resnet34_8s(x)
        out = net(x)
    assert out.shape == (2, 16, *hw)
    # output stride 8 (conv1, maxpool and layer2 subsample, each rounding up)
    assert trunk.shape[-2:] == tuple(-(-s // 8) for s in hw)
    # align_corners=True: the corner pixels are exactly the trunk's corner values
    assert_close_scaled(out[..., 0, 0], trunk[..., 0, 0], 1e-5)
    assert_close_scaled(out[..., -1, -1], trunk[..., -1, -1], 1e-5)
    assert_close_scaled(out, F.interpolate(trunk, size=hw, mode="bilinear", align_corners=True), 1e-5)


def test_resnet34_8s_dilation_layout():
    trunk = DilatedResNet34(width=8)
    for name, dilation in (("layer1", 1), ("layer2", 1), ("layer3", 2), ("layer4", 4)):
        layer = getattr(trunk, name)
        for block in layer:  # every block, the first included, carries the layer's dilation
            assert block.conv1.dilation == (dilation, dilation) and block.conv1.padding == (dilation, dilation)
            assert block.conv2.dilation == (dilation, dilation)
    assert trunk.layer2[0].conv1.stride == (2, 2)
    assert trunk.layer3[0].conv1.stride == (1, 1) and trunk.layer3[0].downsample[0].stride == (1, 1)
    assert trunk.layer4[0].conv1.stride == (1, 1) and trunk.layer4[0].downsample[0].stride == (1, 1)
    assert trunk.layer1[0].downsample is None
    assert trunk.fc.kernel_size == (1, 1) and trunk.fc.bias is not None


def test_resnet34_8s_fc_init():
    torch.manual_seed(0)
    fc = DilatedResNet34().fc
    assert fc.weight.shape == (64, 512, 1, 1)
    assert abs(fc.weight.std().item() - 0.01) < 0.001
    assert torch.count_nonzero(fc.bias) == 0


def test_resnet34_8s_bad_input():
    net = ResNet34_8s(width=8)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        net(torch.randn(1, 6, 16, 16))
    with pytest.raises(ValueError, match="width"):
        ResNet34_8s(width=0)


# ------------------------------------------------------------------ RGB-D fusion backbone
@pytest.mark.parametrize("fusion,channels", [("add", 8), ("cat", 16), ("early", 8), ("rgb", 8), ("depth", 8)])
def test_fusion_modes_unit_norm(fusion, channels):
    torch.manual_seed(0)
    net = UCNRGBDBackbone(fusion=fusion, embedding_dim=8, width=8)
    assert net.output_shape() == {"res_embed": ShapeSpec(channels, 1)}
    out = net(torch.randn(2, 3, 37, 45), torch.randn(2, 3, 37, 45))["res_embed"]
    assert out.shape == (2, channels, 37, 45)
    assert_close_scaled(out.norm(dim=1), torch.ones(2, 37, 45), 1e-5)
    has_depth_net = hasattr(net, "fcn_depth")
    assert has_depth_net == (fusion in ("add", "cat"))
    assert net.fcn.resnet34_8s.conv1.in_channels == (6 if fusion == "early" else 3)


def test_add_fusion_sums_unnormalised_branches():
    """The authors sum the raw branch outputs and normalise once (not per branch)."""
    torch.manual_seed(0)
    net = UCNRGBDBackbone(fusion="add", embedding_dim=8, width=8).eval()
    image, xyz = torch.randn(1, 3, 24, 32), torch.randn(1, 3, 24, 32)
    with torch.no_grad():
        expected = F.normalize(net.fcn(image) + net.fcn_depth(xyz), dim=1)
        assert_close_scaled(net(image, xyz)["res_embed"], expected, 1e-5)
        # and that differs from normalising each branch first
        per_branch = F.normalize(F.normalize(net.fcn(image), dim=1) + F.normalize(net.fcn_depth(xyz), dim=1), dim=1)
        assert scaled_error(per_branch, expected) > 1e-2


def test_depth_mode_reads_xyz_only():
    net = UCNRGBDBackbone(fusion="depth", embedding_dim=8, width=8).eval()
    xyz = torch.randn(1, 3, 16, 16)
    with torch.no_grad():
        a = net(torch.randn(1, 3, 16, 16), xyz)["res_embed"]
        b = net(torch.zeros(1, 3, 16, 16), xyz)["res_embed"]
    assert_close_scaled(a, b, 1e-5)


def test_fusion_bad_input():
    with pytest.raises(ValueError, match="fusion"):
        UCNRGBDBackbone(fusion="late")
    net = UCNRGBDBackbone(fusion="add", embedding_dim=8, width=8)
    with pytest.raises(ValueError, match="needs xyz"):
        net(torch.randn(1, 3, 16, 16))
    with pytest.raises(ValueError, match="share"):
        net(torch.randn(1, 3, 16, 16), torch.randn(1, 3, 16, 24))


def test_bn_is_ordinary_batchnorm_trained_in_train_mode():
    net = UCNRGBDBackbone(fusion="add", embedding_dim=8, width=8).train()
    bn = net.fcn.resnet34_8s.bn1
    assert isinstance(bn, torch.nn.BatchNorm2d) and bn.weight.requires_grad
    before = bn.running_mean.clone()
    net(torch.randn(2, 3, 16, 16) + 3.0, torch.randn(2, 3, 16, 16))
    assert not torch.equal(before, bn.running_mean) and bn.num_batches_tracked.item() == 1


def test_ucn_keys_match_published():
    ref = published_shapes("official_rgbd_first_stage.keys", "pretrained_backbone.")
    net = UCNRGBDBackbone()
    assert _shapes(net) == ref
    assert sum(k.startswith("fcn.resnet34_8s.") for k in ref) == 218
    assert sum(k.startswith("fcn_depth.resnet34_8s.") for k in ref) == 218
    assert _num_params(net) == 42_635_008
    assert _num_params(net.fcn) == 21_317_504
    net.load_state_dict(fake_state_dict("official_rgbd_first_stage.keys", "pretrained_backbone."), strict=True)


def test_ucn_default_is_published_shape_and_small_width_is_smaller():
    assert UCNRGBDBackbone().fcn.resnet34_8s.fc.weight.shape == (64, 512, 1, 1)
    small = UCNRGBDBackbone(width=16)
    assert small.fcn.resnet34_8s.fc.weight.shape == (64, 128, 1, 1)
    assert _num_params(small) < 42_635_008 / 10


# ----------------------------------------------------------------------------- ResNet-50
def test_resnet50_shapes_and_strides_on_padded_odd_image():
    net = ResNet().eval()
    image = torch.randn(1, 3, 97, 131)
    padded = F.pad(image, (0, 160 - 131, 0, 128 - 97))  # the caller pads to a multiple of 32
    with torch.no_grad():
        out = net(padded)
    spec = net.output_shape()
    assert spec == {
        "res2": ShapeSpec(256, 4), "res3": ShapeSpec(512, 8),
        "res4": ShapeSpec(1024, 16), "res5": ShapeSpec(2048, 32),
    }
    for name, s in spec.items():
        assert out[name].shape == (1, s.channels, 128 // s.stride, 160 // s.stride)


def test_resnet50_keys_and_params_match_published():
    ref = published_shapes("official_rgb_resnet50.keys", "pretrained_backbone.")
    net = ResNet()
    assert _shapes(net) == ref
    assert _num_params(net) == 23_454_912
    assert not any("num_batches_tracked" in k for k in net.state_dict())
    net.load_state_dict(fake_state_dict("official_rgb_resnet50.keys", "pretrained_backbone."), strict=True)


def test_resnet50_layout():
    net = ResNet()
    assert net.res3[0].conv1.stride == (1, 1) and net.res3[0].conv2.stride == (2, 2)  # stride in 3x3
    assert net.res2[0].shortcut is not None and net.res2[1].shortcut is None
    assert isinstance(net.stem.conv1.norm, FrozenBatchNorm2d)
    assert ResNet(stride_in_1x1=True).res3[0].conv1.stride == (2, 2)


def test_resnet_freeze_at_and_out_features():
    net = ResNet(freeze_at=2, out_features=["res3", "res5"])
    assert not any(p.requires_grad for p in net.stem.parameters())
    assert not any(p.requires_grad for p in net.res2.parameters())
    assert all(p.requires_grad for p in net.res3.parameters())
    assert set(net.output_shape()) == {"res3", "res5"}
    with torch.no_grad():
        out = net(torch.randn(1, 3, 64, 64))
    assert set(out) == {"res3", "res5"} and out["res5"].shape == (1, 2048, 2, 2)
    with pytest.raises(ValueError, match="out_features"):
        ResNet(out_features=["res6"])
    with pytest.raises(ValueError, match="depth"):
        ResNet(depth=34)


# ----------------------------------------------------------------------------- FrozenBN
def test_frozen_bn_formula_and_state():
    torch.manual_seed(0)
    bn = FrozenBatchNorm2d(4)
    bn.weight.copy_(torch.rand(4) + 0.5)
    bn.bias.copy_(torch.randn(4))
    bn.running_mean.copy_(torch.randn(4))
    bn.running_var.copy_(torch.rand(4) + 0.1)
    x = torch.randn(2, 4, 3, 5)
    v = lambda t: t.view(1, -1, 1, 1)
    expected = (x - v(bn.running_mean)) / torch.sqrt(v(bn.running_var) + 1e-5) * v(bn.weight) + v(bn.bias)
    assert_close_scaled(bn(x), expected, 1e-5)
    ref = torch.nn.BatchNorm2d(4).eval()
    ref.load_state_dict({**bn.state_dict(), "num_batches_tracked": torch.tensor(0)})
    assert_close_scaled(bn(x), ref(x), 1e-5)
    assert list(bn.parameters()) == []
    assert sorted(bn.state_dict()) == ["bias", "running_mean", "running_var", "weight"]
    # a state dict carrying num_batches_tracked (ordinary BN) still loads strictly
    bn.load_state_dict(ref.state_dict(), strict=True)
    assert_close_scaled(FrozenBatchNorm2d(3)(x[:, :3]), x[:, :3], 1e-5)  # fresh = identity


# ------------------------------------------------------------------ output stride 4 (CPU option)
def test_output_stride_4_keeps_the_keys_and_doubles_the_grid():
    x = torch.randn(2, 3, 64, 96)
    s8 = DilatedResNet34(in_channels=3, out_channels=8, width=4)
    s4 = DilatedResNet34(in_channels=3, out_channels=8, width=4, output_stride=4)
    assert _shapes(s8) == _shapes(s4)  # no parameters change: checkpoints load into both
    assert tuple(s8(x).shape) == (2, 8, 8, 12)
    assert tuple(s4(x).shape) == (2, 8, 16, 24)
    s4.load_state_dict(s8.state_dict())
    net = UCNRGBDBackbone(fusion="add", embedding_dim=8, width=4, output_stride=4)
    out = net(torch.randn(1, 3, 40, 56), torch.randn(1, 3, 40, 56))["res_embed"]
    assert tuple(out.shape) == (1, 8, 40, 56)
    assert_close_scaled(out.norm(dim=1), torch.ones(1, 40, 56), 1e-5)


def test_bad_output_stride_is_refused():
    with pytest.raises(ValueError, match="output_stride must be 4 or 8, got 16"):
        ResNet34_8s(embedding_dim=8, width=4, output_stride=16)
