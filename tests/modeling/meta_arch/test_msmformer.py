"""MSMFormer: preprocessing, training losses, inference output contract, bad inputs."""
import pytest
import torch

from helpers.tiny_model import NUM_QUERIES, random_input, tiny_msmformer
from helpers.tolerance import assert_close_scaled


def synthetic_scene(seed):
    """Two bright boxes on a dark table, raised in depth: an easy segmentation."""
    h = w = 32
    g = torch.Generator().manual_seed(seed)
    image = torch.full((3, h, w), 40, dtype=torch.uint8)
    xyz = torch.zeros(3, h, w)
    xyz[2] = 1.0
    masks = torch.zeros(2, h, w, dtype=torch.bool)
    for i in range(2):
        y, x = torch.randint(0, 16, (2,), generator=g).tolist()
        masks[i, y:y + 12, x + 0:x + 10] = True
        image[:, masks[i]] = torch.tensor([200, 60 + 100 * i, 90], dtype=torch.uint8)[:, None]
        xyz[2, masks[i]] = 0.8
    return {"image": image, "xyz": xyz, "instances": {"masks": masks, "classes": torch.ones(2, dtype=torch.long)}}


@pytest.mark.parametrize("decoder", ["MSDecoder", "MaskedDecoder"])
def test_a_few_training_steps_reduce_the_loss(decoder):
    model = tiny_msmformer(decoder).train()
    batch = [synthetic_scene(0), synthetic_scene(1)]
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for step in range(12):
        torch.manual_seed(step)
        losses = model(batch)
        total = sum(losses.values())
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(total.item())
    assert set(losses) >= {"loss_ce", "loss_mask", "loss_dice", "loss_ce_0", "loss_ce_1"}
    assert all(torch.isfinite(torch.tensor(history)))
    assert sum(history[-3:]) / 3 < 0.9 * sum(history[:3]) / 3, history


def test_training_with_an_image_without_objects():
    model = tiny_msmformer().train()
    empty = dict(random_input(32, 32), instances={"masks": torch.zeros(0, 32, 32, dtype=torch.bool),
                                           "classes": torch.zeros(0, dtype=torch.long)})
    losses = model([empty])
    sum(losses.values()).backward()
    assert all(torch.isfinite(v) for v in losses.values())


@pytest.mark.parametrize("size,out", [((97, 131), None), ((40, 36), (80, 72))])
def test_inference_output_is_well_formed_at_any_size(size, out):
    model = tiny_msmformer(score_threshold=0.0).eval()
    inp = random_input(*size)
    if out is not None:
        inp.update(height=out[0], width=out[1])
    with torch.no_grad():
        (res,) = model([inp])
    h, w = out or size
    masks, scores = res["instances"]["masks"], res["instances"]["scores"]
    assert masks.dtype == torch.bool and masks.shape[1:] == (h, w)
    assert scores.shape == (masks.shape[0],) and masks.shape[0] > 0
    assert torch.all(scores[:-1] >= scores[1:])
    assert res["label_map"].dtype == torch.int64 and res["label_map"].shape == (h, w)
    assert int(res["label_map"].max()) <= masks.shape[0]
    conf = res["confidence"]
    assert conf.shape == (h, w) and conf.dtype == torch.float32
    assert conf.min() >= 0 and conf.max() <= 1
    assert torch.all(conf[res["label_map"] == 0] == 0)


def test_raw_outputs_are_at_the_padded_resolution():
    model = tiny_msmformer().eval()
    with torch.no_grad():
        out = model.raw_outputs([random_input(97, 131)])
    assert out["pred_logits"].shape == (1, NUM_QUERIES, 3)
    assert out["pred_masks"].shape == (1, NUM_QUERIES, 128, 160)


def test_inference_is_deterministic():
    model = tiny_msmformer(score_threshold=0.0).eval()
    with torch.no_grad():
        a, b = model([random_input(33, 35)])[0], model([random_input(33, 35)])[0]
    assert torch.equal(a["label_map"], b["label_map"])


def test_most_confident_mask_wins_and_confidence_is_normalised():
    model = tiny_msmformer(score_threshold=0.0, topk=4).eval()
    logits = torch.tensor([[-9.0, 5.0, -9.0], [-9.0, 1.0, 0.0], [-9.0, -9.0, 9.0]])
    mask_logits = torch.full((3, 4, 4), -5.0)
    mask_logits[0, :2, :] = 4.0  # most confident, top half
    mask_logits[0, 0, 0] = 8.0
    mask_logits[1, :3, :] = 2.0  # less confident, overlaps it
    res = model.postprocess(logits, mask_logits, (4, 4), (4, 4), (4, 4))
    assert res["instances"]["scores"][0] > res["instances"]["scores"][1]
    lm = res["label_map"]
    assert torch.all(lm[:2] == 1) and torch.all(lm[2] == 2) and torch.all(lm[3] == 0)
    assert res["confidence"][0, 0] == 1.0
    assert res["confidence"][0, 1] == pytest.approx(0.5)
    assert res["confidence"][2, 0] == 1.0  # mask 2 peaks at 2.0 on its own pixels


@pytest.mark.parametrize("threshold,kept", [(0.0, 3), (0.3, 3), (0.5, 2), (1.0, 2)])
def test_overlap_threshold_drops_masks_mostly_covered_by_more_confident_ones(threshold, kept):
    model = tiny_msmformer(score_threshold=0.0, topk=3, overlap_threshold=threshold).eval()
    logits = torch.tensor([[-9.0, 5.0, -9.0], [-9.0, 3.0, 0.0], [-9.0, 1.0, 0.0], [-9.0, -9.0, 9.0]])
    mask_logits = torch.full((4, 4, 8), -5.0)
    mask_logits[0, :, :4] = 4.0  # most confident: the left half (16 pixels)
    mask_logits[1, :, 5:] = 3.0  # the right 3 columns (12 pixels), on its own
    mask_logits[2, :, 2:5] = 2.0  # 12 pixels, 8 under mask 0: a third of it is free
    res = model.postprocess(logits, mask_logits, (4, 8), (4, 8), (4, 8))
    assert res["instances"]["masks"].shape[0] == kept
    ids = set(res["label_map"].unique().tolist()) - {0}
    assert ids == set(range(1, kept + 1))  # 1..N, contiguous
    lm = res["label_map"]
    assert torch.all(lm[:, :4] == 1) and torch.all(lm[:, 5:] == 2)
    assert torch.all(lm[:, 4] == (3 if kept == 3 else 0))  # the dropped mask's free column
    assert torch.all((res["confidence"] > 0) == (lm > 0))
    with pytest.raises(ValueError, match="overlap_threshold must be in"):
        tiny_msmformer(overlap_threshold=1.5)


def test_score_threshold_filters_instances():
    model = tiny_msmformer(score_threshold=1.0).eval()
    with torch.no_grad():
        (res,) = model([random_input(32, 32)])
    assert res["instances"]["masks"].shape == (0, 32, 32)
    assert torch.all(res["label_map"] == 0) and torch.all(res["confidence"] == 0)


def test_nan_and_inf_in_xyz_count_as_missing_depth():
    model = tiny_msmformer().eval()
    inp = random_input(32, 32)
    bad = dict(inp, xyz=inp["xyz"].clone())
    bad["xyz"][:, :5, :5] = float("nan")
    bad["xyz"][0, 10, 10] = float("inf")
    zero = dict(inp, xyz=inp["xyz"].clone())
    zero["xyz"][:, :5, :5] = 0
    zero["xyz"][:, 10, 10] = 0  # one non-finite coordinate: the whole point is missing
    with torch.no_grad():
        a, b = model.raw_outputs([bad]), model.raw_outputs([zero])
    assert torch.isfinite(a["pred_masks"]).all()
    assert_close_scaled(a["pred_masks"], b["pred_masks"], 1e-5)


@pytest.mark.parametrize(
    "change,error,match",
    [
        (lambda d: d.pop("xyz"), ValueError, "no 'xyz'"),
        (lambda d: d.update(xyz=torch.rand(3, 20, 32)), ValueError, "differ in size"),
        (lambda d: d.update(image=d["image"].float()), TypeError, "uint8"),
        (lambda d: d.update(image=torch.zeros(4, 32, 32, dtype=torch.uint8)), ValueError, r"\(3, H, W\)"),
        (lambda d: d.update(xyz=torch.zeros(3, 32, 32, dtype=torch.int32)), TypeError, "float"),
        (lambda d: d.update(xyz=torch.zeros(1, 32, 32)), ValueError, "'xyz' must be"),
        (lambda d: d.pop("image"), ValueError, "no 'image'"),
    ],
)
def test_bad_inputs_get_clear_errors(change, error, match):
    model = tiny_msmformer().eval()
    inp = random_input(32, 32)
    change(inp)
    with pytest.raises(error, match=match):
        model([inp])


def test_the_query_count_is_the_decoders():
    assert tiny_msmformer().num_queries == NUM_QUERIES
    # configs that still list model.num_queries load when it agrees with the decoder's
    assert tiny_msmformer(num_queries=NUM_QUERIES).num_queries == NUM_QUERIES
    with pytest.raises(ValueError, match="transformer_decoder.num_queries"):
        tiny_msmformer(num_queries=NUM_QUERIES + 1)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="input_format"):
        tiny_msmformer(input_format="depth")
    model = tiny_msmformer().train()
    with pytest.raises(ValueError, match="instances"):
        model([random_input(32, 32)])


def test_training_step_under_cpu_bfloat16_autocast():
    model = tiny_msmformer().train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = model([synthetic_scene(0)])
    total = sum(losses.values())
    total.backward()
    assert torch.isfinite(total)
    assert all(v.dtype == torch.float32 for v in losses.values())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_training_step_and_inference_under_autocast():
    model = tiny_msmformer(score_threshold=0.0).cuda().train()
    with torch.autocast("cuda", dtype=torch.float16):
        losses = model([synthetic_scene(0), synthetic_scene(1)])
    sum(losses.values()).backward()
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16):
        (res,) = model([random_input(45, 61)])
    assert res["label_map"].shape == (45, 61) and res["label_map"].is_cuda
    assert res["confidence"].max() <= 1


def test_a_pooled_memory_trains_and_predicts_at_full_resolution():
    model = tiny_msmformer()
    model.sem_seg_head.pixel_decoder.memory_stride = 2
    model.train()
    losses = model([synthetic_scene(0), synthetic_scene(1)])
    sum(losses.values()).backward()
    assert model.sem_seg_head.predictor.query_feat.weight.grad.abs().sum() > 0
    model.eval()
    with torch.no_grad():
        out = model([random_input(32, 32)])[0]
    assert tuple(out["label_map"].shape) == (32, 32)


def test_a_frozen_backbone_gets_no_gradients_and_keeps_its_statistics():
    model = tiny_msmformer(freeze_backbone=True).train()
    assert not model.backbone.training and model.sem_seg_head.training
    bn = model.backbone.fcn.resnet34_8s.bn1
    before = bn.running_mean.clone()
    losses = model([synthetic_scene(0), synthetic_scene(1)])
    sum(losses.values()).backward()
    assert torch.equal(bn.running_mean, before)
    assert all(p.grad is None and not p.requires_grad for p in model.backbone.parameters())
    assert model.sem_seg_head.predictor.query_feat.weight.grad.abs().sum() > 0
    # the optimizer's parameter groups leave the frozen backbone out
    from msm_plugin.solver import get_default_optimizer_params

    params = {id(p) for g in get_default_optimizer_params(model) for p in g["params"]}
    assert not params & {id(p) for p in model.backbone.parameters()}
    assert params
