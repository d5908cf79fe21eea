"""Our RGB-D first stage reproduces the authors' model on fake weights and a real frame."""

import numpy as np
import pytest
import torch

from msm_plugin.config import LazyConfig, instantiate
from helpers.shared_data import FRAMES, PARITY, ROOT, fakeweights, to_our_keys
from helpers.tolerance import assert_close_scaled


pytestmark = pytest.mark.skipif(
    not (PARITY / "parity_rgbd_first_stage_240x320.pt").is_file(), reason="../shared/parity is absent"
)


@pytest.fixture(scope="module")
def run():
    torch.set_num_threads(2)
    fw = fakeweights()
    model = instantiate(LazyConfig.load(str(ROOT / "configs" / "tabletop" / "msmformer_rgbd.py")).model)
    state = to_our_keys(fw.fake_state_dict(str(PARITY / "official_rgbd_first_stage.keys")))
    model.load_state_dict(state, strict=True)
    model.eval()
    image, xyz = fw.real_frame_input(str(FRAMES), "000000", 240, 320)
    inputs = [{"image": image, "xyz": xyz}]
    with torch.no_grad():
        raw = model.raw_outputs(inputs)
        model.score_threshold = -1.0  # keep all top-20 candidates to compare them
        # the post-processing of forward(), on the same raw outputs (one forward pass only)
        post = model.postprocess(raw["pred_logits"][0], raw["pred_masks"][0], (256, 320), (240, 320), (240, 320))
    return raw, post, torch.load(str(PARITY / "parity_rgbd_first_stage_240x320.pt"))


def test_logits_match(run):
    raw, _, ref = run
    # a whole float32 network on another CPU: ~1e-5 of the largest magnitude
    assert_close_scaled(raw["pred_logits"][0], ref["pred_logits"], 1e-4)
    aux = torch.stack([a["pred_logits"][0] for a in raw["aux_outputs"]])
    assert aux.shape == ref["aux_logits"].shape == (6, 100, 3)
    assert_close_scaled(aux, ref["aux_logits"], 1e-4)


def test_final_mask_logits_match(run):
    raw, _, ref = run
    assert tuple(raw["pred_masks"].shape) == tuple(ref["pred_masks_shape"])
    assert_close_scaled(raw["pred_masks"][0, :, ::8, ::8], ref["pred_masks_s8"], 1e-4)


def test_top20_instances_match(run):
    _, post, ref = run
    assert_close_scaled(post["instances"]["scores"], ref["scores"].float(), 1e-4)
    ref_masks = np.unpackbits(ref["masks_packed"].numpy(), axis=-1)[..., :320].astype(bool)
    ours = post["instances"]["masks"].numpy()
    assert ours.shape == ref_masks.shape
    # a pixel whose logit is within rounding of 0 may flip; nothing more
    assert (ours != ref_masks).sum() <= 10
