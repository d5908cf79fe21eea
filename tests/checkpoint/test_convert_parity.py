"""The parity fixture, reproduced through the converter: the authors' RGB-D first stage
checkpoint layout written to disk as {"model": state_dict}, loaded (a) through
tools/convert_checkpoint.py then the Checkpointer, which reproduces the authors' logits
within 1e-4, and (b) by the Checkpointer directly (on-the-fly conversion), which gives
identical tensors."""
from pathlib import Path

import pytest
import torch

from msm_plugin.checkpoint import Checkpointer
from msm_plugin.config import LazyConfig, instantiate
from helpers.shared_data import FRAMES, PARITY, ROOT, fakeweights, load_file_module
from helpers.tolerance import assert_close_scaled

CONFIG = ROOT / "configs" / "tabletop" / "msmformer_rgbd.py"

pytestmark = pytest.mark.skipif(
    not (PARITY / "parity_rgbd_first_stage_240x320.pt").is_file() or not FRAMES.is_dir(),
    reason="../shared/parity or ../shared/real_frames is absent",
)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The published-layout checkpoint on disk, and its conversion by the command line."""
    torch.set_num_threads(2)
    folder = tmp_path_factory.mktemp("parity_ckpt")
    fw = fakeweights()
    theirs = folder / "norm_RGBD_pretrained.pth"
    torch.save({"model": fw.fake_state_dict(str(PARITY / "official_rgbd_first_stage.keys")), "iteration": 0}, theirs)
    ours = folder / "msmformer_rgbd_converted.pth"
    tool = load_file_module(ROOT / "tools" / "convert_checkpoint.py", "convert_checkpoint_tool")
    assert tool.main([str(theirs), str(ours), "--config-file", str(CONFIG)]) == 0
    image, xyz = fw.real_frame_input(str(FRAMES), "000000", 240, 320)
    return theirs, ours, [{"image": image, "xyz": xyz}]


@pytest.fixture(scope="module")
def reference():
    return torch.load(str(PARITY / "parity_rgbd_first_stage_240x320.pt"))


def _loaded(checkpoint: Path):
    model = instantiate(LazyConfig.load(str(CONFIG)).model)
    Checkpointer(model).load(str(checkpoint))
    return model.eval()


def test_converted_file_reproduces_the_authors_outputs(files, reference):
    _, ours, inputs = files
    with torch.no_grad():
        raw = _loaded(ours).raw_outputs(inputs)
    ref = reference
    # a whole float32 network on another CPU: ~1e-5 of the largest magnitude
    assert_close_scaled(raw["pred_logits"][0], ref["pred_logits"], 1e-4)
    aux = torch.stack([a["pred_logits"][0] for a in raw["aux_outputs"]])
    assert_close_scaled(aux, ref["aux_logits"], 1e-4)
    assert tuple(raw["pred_masks"].shape) == tuple(ref["pred_masks_shape"])
    assert_close_scaled(raw["pred_masks"][0, :, ::8, ::8], ref["pred_masks_s8"], 1e-4)


def test_published_file_loaded_directly_gives_the_same_model(files):
    # the same tensors as the converted file, hence the same outputs (one forward pass is enough)
    theirs, ours, _ = files
    direct = _loaded(theirs).state_dict()
    converted = torch.load(str(ours), weights_only=True)["model"]
    assert set(direct) == set(converted)
    for key, value in converted.items():
        assert torch.equal(direct[key], value), key
