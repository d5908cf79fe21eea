"""The converter of published checkpoints on tiny models: layouts, strict refusal, UCN
backbones, the Checkpointer's on-the-fly path and the command line. No ../shared needed."""
import importlib.util
import logging
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from msm_plugin.checkpoint import (
    Checkpointer,
    CheckpointMismatchError,
    convert_checkpoint,
    convert_published_state_dict,
    detect_layout,
    extract_state_dict,
)
from msm_plugin.modeling import HungarianMatcher, MSMFormer, SetCriterion
from msm_plugin.modeling.backbone import UCNRGBDBackbone
from msm_plugin.modeling.pixel_decoder import SimplePixelDecoder
from msm_plugin.modeling.ucn import UCN
from msm_plugin.registry import build_transformer_decoder


ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "convert_checkpoint.py"

TINY_CONFIG = '''
from msm_plugin.config import LazyCall as L
from msm_plugin.modeling import HungarianMatcher, MSMFormer, SetCriterion
from msm_plugin.modeling.ucn import UCN
from msm_plugin.registry import build_backbone, build_pixel_decoder, build_transformer_decoder

model = L(MSMFormer)(
    backbone=L(build_backbone)(name="UCNRGBDBackbone", fusion="add", embedding_dim=8, width=4),
    pixel_decoder=L(build_pixel_decoder)(name="SimplePixelDecoder", in_channels=8, mask_dim=16),
    transformer_decoder=L(build_transformer_decoder)(
        name="MSDecoder", in_channels=8, hidden_dim=16, num_queries=4, nheads=2,
        dim_feedforward=32, num_layers=2, mask_dim=16,
    ),
    criterion=L(SetCriterion)(matcher=L(HungarianMatcher)(num_points=16), num_points=16),
    num_queries=4,
)
ucn = L(UCN)(backbone=L(build_backbone)(name="UCNRGBDBackbone", fusion="add", embedding_dim=8, width=4))
'''


def tiny_msmformer(seed=0, num_layers=2):
    torch.manual_seed(seed)
    return MSMFormer(
        backbone=UCNRGBDBackbone(fusion="add", embedding_dim=8, width=4),
        pixel_decoder=SimplePixelDecoder(in_channels=8, mask_dim=16),
        transformer_decoder=build_transformer_decoder(
            name="MSDecoder", in_channels=8, hidden_dim=16, num_queries=4, nheads=2,
            dim_feedforward=32, num_layers=num_layers, mask_dim=16,
        ),
        criterion=SetCriterion(matcher=HungarianMatcher(num_points=16), num_points=16),
        num_queries=4,
    )


def tiny_ucn(seed=0):
    torch.manual_seed(seed)
    return UCN(backbone=UCNRGBDBackbone(fusion="add", embedding_dim=8, width=4))


def published_msmformer(model):
    """Our state_dict in the authors' detectron2 layout (``pretrained_backbone.``)."""
    return {("pretrained_backbone." + k[len("backbone."):] if k.startswith("backbone.") else k): v.clone()
            for k, v in model.state_dict().items()}


def published_ucn(model, ddp=False):
    """The backbone of ``model`` as UCN saves it: ``fcn.*``, ``fcn_depth.*`` (``module.*``)."""
    prefix = "module." if ddp else ""
    return {prefix + k[len("backbone."):]: v.clone() for k, v in model.state_dict().items() if k.startswith("backbone.")}


def assert_same(state_a, state_b):
    assert set(state_a) == set(state_b)
    for k in state_a:
        assert torch.equal(state_a[k], state_b[k]), k


# ------------------------------------------------------------------ layouts and mapping
def test_detect_layout():
    src = tiny_msmformer()
    assert detect_layout(published_msmformer(src)) == "msmformer"
    assert detect_layout(published_ucn(src)) == "ucn"
    assert detect_layout(published_ucn(src, ddp=True)) == "ucn"
    assert detect_layout(src.state_dict()) == "ours"
    assert detect_layout({"module." + k: v for k, v in published_msmformer(src).items()}) == "msmformer"


def test_extract_state_dict_unwraps_the_common_wrappers():
    sd = {"fcn.w": torch.ones(1)}
    for wrapped in (sd, {"model": sd, "iteration": 3}, {"state_dict": sd, "epoch": 16}):
        assert extract_state_dict(wrapped) == sd


def test_published_msmformer_maps_every_key_and_none_left_over():
    src, dst = tiny_msmformer(seed=1), tiny_msmformer(seed=2)
    conversion = convert_checkpoint(published_msmformer(src), dst)
    assert conversion.layout == "msmformer"
    assert set(conversion.state_dict) == set(dst.state_dict())
    assert not conversion.left_at_init and not conversion.ignored and not conversion.filled
    assert "criterion.empty_weight" in conversion.state_dict
    dst.load_state_dict(conversion.state_dict, strict=True)
    assert_same(dst.state_dict(), src.state_dict())


def test_pixel_mean_and_std_are_not_saved_but_empty_weight_is():
    keys = set(tiny_msmformer().state_dict())
    assert "pixel_mean" not in keys and "pixel_std" not in keys
    assert "criterion.empty_weight" in keys
    assert "pixel_mean" not in set(tiny_ucn().state_dict())


@pytest.mark.parametrize("ddp", [False, True])
def test_ucn_backbone_checkpoint_into_the_ucn_model(ddp):
    src, dst = tiny_ucn(seed=1), tiny_ucn(seed=2)
    state = convert_published_state_dict(published_ucn(src, ddp=ddp), dst)
    assert all(k.startswith("backbone.fcn") for k in state)
    dst.load_state_dict(state, strict=True)
    assert_same(dst.state_dict(), src.state_dict())


def test_old_ucn_checkpoint_without_num_batches_tracked_is_filled_with_zeros():
    src, dst = tiny_ucn(seed=1), tiny_ucn(seed=2)
    old = {k: v for k, v in published_ucn(src, ddp=True).items() if not k.endswith("num_batches_tracked")}
    conversion = convert_checkpoint(old, dst)
    assert conversion.filled and all(k.endswith("num_batches_tracked") for k in conversion.filled)
    assert all(int(conversion.state_dict[k]) == 0 for k in conversion.filled)
    dst.load_state_dict(conversion.state_dict, strict=True)


def test_ucn_backbone_into_msmformer_refuses_without_backbone_only():
    src, dst = tiny_msmformer(seed=1), tiny_msmformer(seed=2)
    with pytest.raises(CheckpointMismatchError) as err:
        convert_checkpoint(published_ucn(src), dst)
    assert "--backbone-only" in str(err.value)
    assert "sem_seg_head.predictor.query_feat.weight" in err.value.missing
    assert not err.value.unexpected


def test_ucn_backbone_into_msmformer_with_backbone_only_reports_the_rest():
    src, dst = tiny_msmformer(seed=1), tiny_msmformer(seed=2)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    conversion = convert_checkpoint(published_ucn(src, ddp=True), dst, backbone_only=True)
    assert conversion.backbone_only
    assert sorted(conversion.left_at_init) == sorted(k for k in before if not k.startswith("backbone."))
    dst.load_state_dict(conversion.state_dict, strict=False)
    for k, v in dst.state_dict().items():
        expected = src.state_dict()[k] if k.startswith("backbone.") else before[k]
        assert torch.equal(v, expected), k


def test_backbone_only_still_strict_inside_the_backbone():
    src, dst = tiny_msmformer(seed=1), tiny_msmformer(seed=2)
    state = published_ucn(src)
    del state["fcn_depth.resnet34_8s.layer1.0.conv1.weight"]
    with pytest.raises(CheckpointMismatchError) as err:
        convert_checkpoint(state, dst, backbone_only=True)
    assert err.value.missing == ["backbone.fcn_depth.resnet34_8s.layer1.0.conv1.weight"]


def test_msmformer_checkpoint_into_ucn_needs_backbone_only():
    src, dst = tiny_msmformer(seed=1), tiny_ucn(seed=2)
    with pytest.raises(CheckpointMismatchError) as err:
        convert_checkpoint(published_msmformer(src), dst)
    assert "criterion.empty_weight" in err.value.unexpected
    conversion = convert_checkpoint(published_msmformer(src), dst, backbone_only=True)
    assert "criterion.empty_weight" in conversion.ignored and not conversion.left_at_init
    dst.load_state_dict(conversion.state_dict, strict=True)
    assert torch.equal(dst.backbone.fcn.resnet34_8s.conv1.weight, src.backbone.fcn.resnet34_8s.conv1.weight)


# ------------------------------------------------------------------ refusals
def _expect_refusal(state, model):
    with pytest.raises(CheckpointMismatchError) as err:
        convert_checkpoint(state, model, source="weights.pth")
    return err.value


def test_a_missing_key_is_listed():
    state = published_msmformer(tiny_msmformer())
    del state["sem_seg_head.predictor.class_embed.bias"]
    err = _expect_refusal(state, tiny_msmformer())
    assert err.missing == ["sem_seg_head.predictor.class_embed.bias"]
    assert not err.unexpected and not err.shape_mismatches
    assert "sem_seg_head.predictor.class_embed.bias" in str(err) and "weights.pth" in str(err)


def test_an_extra_key_is_listed():
    state = published_msmformer(tiny_msmformer())
    state["sem_seg_head.predictor.extra_head.weight"] = torch.zeros(3)
    err = _expect_refusal(state, tiny_msmformer())
    assert err.unexpected == ["sem_seg_head.predictor.extra_head.weight"] and not err.missing
    assert "In the checkpoint but not in the model (1)" in str(err)


def test_a_shape_mismatch_is_listed():
    state = published_msmformer(tiny_msmformer())
    state["sem_seg_head.predictor.query_feat.weight"] = torch.zeros(5, 16)
    err = _expect_refusal(state, tiny_msmformer())
    assert err.shape_mismatches == [("sem_seg_head.predictor.query_feat.weight", (5, 16), (4, 16))]
    assert "(5, 16) vs (4, 16)" in str(err)


def test_a_different_layer_count_suggests_the_override():
    err = _expect_refusal(published_msmformer(tiny_msmformer(num_layers=3)), tiny_msmformer(num_layers=2))
    assert any(k.startswith("sem_seg_head.predictor.transformer_ffn_layers.2.") for k in err.unexpected)
    assert "model.transformer_decoder.num_layers=3" in str(err)


def test_a_non_tensor_entry_is_named():
    state = published_msmformer(tiny_msmformer())
    state["criterion.empty_weight"] = [1.0, 1.0, 0.1]
    with pytest.raises(ValueError, match="criterion.empty_weight"):
        convert_checkpoint(state, tiny_msmformer())


# ------------------------------------------------------------------ Checkpointer
def test_checkpointer_converts_published_checkpoints_on_the_fly(tmp_path, caplog):
    src = tiny_msmformer(seed=1)
    path = tmp_path / "norm_RGBD_pretrained.pth"
    optimizer_state = torch.optim.SGD(src.parameters(), lr=0.1).state_dict()
    torch.save({"model": published_msmformer(src), "optimizer": optimizer_state, "iteration": 69999}, path)
    dst = tiny_msmformer(seed=2)
    opt = torch.optim.SGD(dst.parameters(), lr=0.5)
    with caplog.at_level(logging.INFO, logger="msm_plugin.checkpoint.checkpointer"):
        extra = Checkpointer(dst, optimizer=opt).load(str(path))
    assert "on the fly" in caplog.text
    assert_same(dst.state_dict(), src.state_dict())
    assert opt.param_groups[0]["lr"] == 0.5  # their optimizer state is not restored
    assert extra == {"iteration": 69999}


def test_checkpointer_loads_a_plain_ucn_checkpoint_into_ucn(tmp_path):
    src, dst = tiny_ucn(seed=1), tiny_ucn(seed=2)
    path = tmp_path / "seg_resnet34_8s_embedding_cosine_rgbd_add_sampling_epoch_16.checkpoint.pth"
    torch.save(published_ucn(src, ddp=True), path)
    Checkpointer(dst).load(str(path))
    assert_same(dst.state_dict(), src.state_dict())


def test_checkpointer_refuses_a_mismatching_published_checkpoint_and_loads_nothing(tmp_path):
    state = published_msmformer(tiny_msmformer(seed=1))
    state["sem_seg_head.predictor.query_feat.weight"] = torch.zeros(5, 16)
    path = tmp_path / "bad.pth"
    torch.save({"model": state}, path)
    dst = tiny_msmformer(seed=2)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    with pytest.raises(CheckpointMismatchError, match="query_feat"):
        Checkpointer(dst).load(str(path))
    assert_same(dst.state_dict(), before)


# ------------------------------------------------------------------ command line
def _tool():
    spec = importlib.util.spec_from_file_location("convert_checkpoint_tool", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def tiny_config(tmp_path):
    path = tmp_path / "tiny.py"
    path.write_text(TINY_CONFIG)
    return path


def test_cli_round_trip_through_checkpointer(tmp_path, tiny_config, capsys):
    torch.manual_seed(1)
    from msm_plugin.config import LazyConfig, instantiate

    src = instantiate(LazyConfig.load(str(tiny_config)).model)
    torch.save({"model": published_msmformer(src), "iteration": 5}, tmp_path / "theirs.pth")
    dst_path = tmp_path / "ours.pth"
    assert _tool().main([str(tmp_path / "theirs.pth"), str(dst_path), "--config-file", str(tiny_config)]) == 0
    assert "layout 'msmformer'" in capsys.readouterr().out
    saved = torch.load(dst_path, weights_only=True)
    assert saved["__meta__"]["converted_from"] == str(tmp_path / "theirs.pth")
    assert saved["__meta__"]["layout"] == "msmformer"
    dst = tiny_msmformer(seed=7)
    extra = Checkpointer(dst).load(str(dst_path))
    assert "__meta__" in extra
    assert_same(dst.state_dict(), src.state_dict())


def test_cli_refuses_writes_nothing_and_lists_the_problems(tmp_path, tiny_config, capsys):
    state = published_msmformer(tiny_msmformer())
    del state["sem_seg_head.predictor.class_embed.bias"]
    state["sem_seg_head.predictor.extra.weight"] = torch.zeros(2)
    state["sem_seg_head.predictor.query_embed.weight"] = torch.zeros(4, 8)
    torch.save({"model": state}, tmp_path / "theirs.pth")
    dst_path = tmp_path / "ours.pth"
    code = _tool().main([str(tmp_path / "theirs.pth"), str(dst_path), "--config-file", str(tiny_config)])
    err = capsys.readouterr().err
    assert code == 1 and not dst_path.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["theirs.pth", "tiny.py"]  # no temporary left
    for text in ["sem_seg_head.predictor.class_embed.bias", "sem_seg_head.predictor.extra.weight",
                 "sem_seg_head.predictor.query_embed.weight: (4, 8) vs (4, 16)", "not written"]:
        assert text in err, text


def test_cli_ucn_backbone_only_and_into_ucn(tmp_path, tiny_config, capsys):
    src = tiny_ucn(seed=1)
    torch.save({"state_dict": published_ucn(src, ddp=True), "epoch": 16}, tmp_path / "ucn.pth")
    tool = _tool()
    assert tool.main([str(tmp_path / "ucn.pth"), str(tmp_path / "a.pth"), "--config-file", str(tiny_config)]) == 1
    assert "--backbone-only" in capsys.readouterr().err and not (tmp_path / "a.pth").exists()

    assert tool.main([str(tmp_path / "ucn.pth"), str(tmp_path / "a.pth"), "--config-file", str(tiny_config),
                      "--backbone-only"]) == 0
    out = capsys.readouterr().out
    assert "Not in checkpoint, left at initialisation" in out and "sem_seg_head.predictor.query_feat.weight" in out
    saved = torch.load(tmp_path / "a.pth", weights_only=True)
    assert saved["__meta__"]["backbone_only"] and saved["__meta__"]["left_at_init"]

    # into a UCN model: the config's "model" replaced by its "ucn" entry
    ucn_config = tmp_path / "ucn_cfg.py"
    ucn_config.write_text(TINY_CONFIG + "\nmodel = ucn\n")
    assert tool.main([str(tmp_path / "ucn.pth"), str(tmp_path / "b.pth"), "--config-file", str(ucn_config)]) == 0
    dst = tiny_ucn(seed=3)
    Checkpointer(dst).load(str(tmp_path / "b.pth"))
    assert_same(dst.state_dict(), src.state_dict())


def test_cli_help_runs_as_a_script():
    out = subprocess.run([sys.executable, str(TOOL), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for flag in ["--config-file", "--backbone-only", "SRC", "DST", "KEY=VALUE"]:
        assert flag in out.stdout


def test_cli_overrides_after_the_flags_fix_a_layer_count(tmp_path, tiny_config):
    torch.save({"model": published_msmformer(tiny_msmformer(num_layers=3))}, tmp_path / "theirs.pth")
    tool = _tool()
    args = [str(tmp_path / "theirs.pth"), str(tmp_path / "ours.pth"), "--config-file", str(tiny_config)]
    assert tool.main(args) == 1
    assert tool.main(args + ["model.transformer_decoder.num_layers=3"]) == 0
    assert (tmp_path / "ours.pth").is_file()
