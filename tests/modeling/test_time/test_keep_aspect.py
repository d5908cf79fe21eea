"""test_time.TestTimeWrapper(keep_aspect=True): a frame of any aspect is fitted inside the input size and
padded (bottom/right), the models crop the padding off their outputs ("image_size"), and the
masks come back at the frame's own size where the objects are; a 4:3 frame is run as before.

The network here is MSMFormer's own pre- and post-processing around a painted stand-in for its
decoder (each query's mask logit read off the object colours of ``paint_labels``), so the
crop of the padding and the upsampling are the real code's."""
import importlib.util

import numpy as np
import pytest
import torch
from torch import nn

from helpers.painted_model import BASE, STEP, PaintedLabelModel, paint_labels
from helpers.tiny_model import random_input, tiny_msmformer

from msm_plugin.data.transforms import fit_size, letterbox_rgbd
from msm_plugin.modeling import test_time
from msm_plugin.modeling.ucn import UCN
from msm_plugin.modeling.zoom_in import ZoomInRefiner
from msm_plugin.structures import batch_inputs, check_inputs, model_input
from msm_plugin.utils.errors import UserInputError

INPUT = (48, 64)
# (H, W) of a 16:9, a 4:3 and a portrait frame; their fitted sizes: 36 x 64, 48 x 64, 48 x 36
FRAMES = {"16:9": (144, 256), "4:3": (96, 128), "portrait": (128, 96)}


class _Recorder(nn.Module):
    """``model``, keeping the inputs it was called with."""

    def __init__(self, model):
        super().__init__()
        self.model, self.calls = model, []

    def forward(self, batched_inputs):
        self.calls.append(batched_inputs)
        return self.model(batched_inputs)


def painted_msmformer(*, padding_object: bool = True):
    """An MSMFormer whose "decoder" paints query k's mask logit +4 on object k's colour, -4
    elsewhere (class: object for the objects present); with ``padding_object`` one more query
    claims every pixel without depth as an object (a network that reads padding as a thing)."""
    model = tiny_msmformer().eval()
    mean, std = model.pixel_mean, model.pixel_std

    def decode(images, xyz):
        bgr = (images * std + mean).round()
        b, g, r = bgr[:, 0], bgr[:, 1], bgr[:, 2]
        ids = torch.where((g < 64) & (r > 192) & (b >= BASE + STEP / 2), ((b - BASE) / STEP).round(), 0)
        queries = model.num_queries
        masks = torch.stack([ids == k for k in range(1, queries + 1)], 1)
        if padding_object:
            masks[:, -1] = (xyz == 0).all(1)
        logits = torch.zeros(images.shape[0], queries, 3)
        logits[..., 2] = 10.0  # no object ...
        present = masks.flatten(2).any(-1)
        logits[..., 1] = torch.where(present, 20.0, 0.0)  # ... but where a mask has pixels
        return {"pred_logits": logits, "pred_masks": torch.where(masks, 4.0, -4.0)}

    model._decode = decode
    return model


def boxes_frame(height: int, width: int):
    """(bgr, xyz, label): three painted boxes (one in the bottom-right corner) on a grey table
    with depth everywhere."""
    label = np.zeros((height, width), np.int64)
    label[height // 8: height // 3, width // 8: width // 3] = 1
    label[height // 2: height * 3 // 4, width // 2: width * 2 // 3] = 2
    label[height * 4 // 5:, width * 4 // 5:] = 3
    xyz = np.full((height, width, 3), 0.8, np.float32)
    xyz[label > 0, 2] = 0.75
    return paint_labels(label), xyz, label


def _box(mask: np.ndarray):
    rows, cols = np.nonzero(mask)
    return np.array([rows.min(), rows.max(), cols.min(), cols.max()])


def assert_aligned(label_map, truth, pixel: float) -> None:
    """Each true object is found once, its box edges within ``pixel`` frame pixels of the
    truth's; nothing is found elsewhere."""
    label_map = np.asarray(label_map)
    assert label_map.shape == truth.shape
    found = {int(i) for i in np.unique(label_map[label_map > 0])}
    assert len(found) == int(truth.max())
    for k in range(1, int(truth.max()) + 1):
        ids, counts = np.unique(label_map[truth == k], return_counts=True)
        best = ids[np.argmax(counts)]
        assert best > 0
        assert np.abs(_box(label_map == best) - _box(truth == k)).max() <= pixel, k


def test_fit_size_and_letterbox_keep_the_aspect_and_pad_bottom_right():
    assert fit_size((480, 640), (240, 320)) == (240, 320)
    assert fit_size((720, 1280), (240, 320)) == (180, 320)
    assert fit_size((640, 480), (240, 320)) == (240, 180)
    assert fit_size((1, 5000), (240, 320)) == (1, 320)
    bgr, xyz, _ = boxes_frame(144, 256)
    img, x, content = letterbox_rgbd(bgr, xyz, INPUT)
    assert img.shape == (48, 64, 3) and x.shape == (48, 64, 3) and content == (36, 64)
    assert (img[36:] == 0).all() and (x[36:] == 0).all() and (x[:36, :, 2] > 0).all()
    img, x, content = letterbox_rgbd(bgr[:128, :96], None, INPUT)
    assert x is None and content == (48, 36) and (img[:, 36:] == 0).all()


def test_batch_inputs_treat_the_region_outside_image_size_as_padding():
    """The region outside "image_size" is what size_divisibility's padding is: 0 after
    normalisation and no depth, whatever the pixels there; image_sizes names the region."""
    x = random_input(40, 64)
    model = tiny_msmformer()
    batch = batch_inputs([{**x, "image_size": (30, 50)}], pixel_mean=model.pixel_mean,
                         pixel_std=model.pixel_std, size_divisibility=32)
    assert batch.images.shape[-2:] == (64, 64) and batch.image_sizes == [(30, 50)]
    full = batch_inputs([x], pixel_mean=model.pixel_mean, pixel_std=model.pixel_std, size_divisibility=32)
    assert torch.equal(batch.images[..., :30, :50], full.images[..., :30, :50])
    assert torch.equal(batch.xyz[..., :30, :50], full.xyz[..., :30, :50])
    outside = torch.ones(64, 64, dtype=torch.bool)
    outside[:30, :50] = False
    assert (batch.images[0][:, outside] == 0).all() and (batch.xyz[0][:, outside] == 0).all()
    for bad in [(41, 64), (0, 10), (10,), "30x50", (30.0, 50)]:
        with pytest.raises(ValueError, match="input 0 'image_size'"):
            check_inputs([{**x, "image_size": bad}])


@pytest.mark.parametrize("frame", sorted(FRAMES))
def test_masks_come_back_where_the_objects_are_and_none_in_the_padding(frame):
    """16:9, 4:3 and portrait frames: the model sees the frame fitted and padded (zeros, its
    "image_size" the fitted size), a query that claims the padding is cropped away, and each
    object's mask lines up with it at the frame's size within one network pixel."""
    height, width = FRAMES[frame]
    bgr, xyz, truth = boxes_frame(height, width)
    net = _Recorder(painted_msmformer())
    (out,) = test_time.TestTimeWrapper(model=net, input_size=INPUT).eval()([model_input(bgr, xyz)])
    (seen,) = net.calls[-1]
    content = fit_size((height, width), INPUT)
    assert tuple(seen["image"].shape[-2:]) == INPUT
    if content == INPUT:
        assert "image_size" not in seen
    else:
        assert seen["image_size"] == content
        pad = torch.ones(INPUT, dtype=torch.bool)
        pad[: content[0], : content[1]] = False
        assert (seen["image"][:, pad] == 0).all() and (seen["xyz"][:, pad] == 0).all()
    scale = content[0] / height
    assert_aligned(out["label_map"], truth, pixel=1.0 / scale)
    assert out["confidence"].shape == (height, width) and out["instances"]["masks"].shape[-2:] == (height, width)


def test_without_the_crop_the_padding_would_misalign_the_masks():
    """The check above fails on a model that ignores "image_size" (stretching the padded
    input over the frame), so it pins the crop."""
    bgr, xyz, truth = boxes_frame(*FRAMES["16:9"])
    net = painted_msmformer(padding_object=False)

    class _IgnoresImageSize(nn.Module):
        def forward(self, batched_inputs):
            return net([{k: v for k, v in x.items() if k != "image_size"} for x in batched_inputs])

    (out,) = test_time.TestTimeWrapper(model=_IgnoresImageSize(), input_size=INPUT).eval()([model_input(bgr, xyz)])
    with pytest.raises(AssertionError):
        assert_aligned(out["label_map"], truth, pixel=4.0)


def test_a_4_3_frame_gives_exactly_the_squeezed_result_and_keep_aspect_false_squeezes():
    """A tiny MSMFormer of random weights (every query kept): on a 4:3 frame keep_aspect True
    and False give identical outputs; on a 16:9 frame False is the squeeze of before."""
    model = tiny_msmformer(score_threshold=0.0, topk=4).eval()
    x = random_input(96, 128, seed=3)
    x = {**x, "xyz": x["xyz"] + 0.5}
    pad, squeeze = (test_time.TestTimeWrapper(model=model, input_size=INPUT, keep_aspect=keep).eval()
                    for keep in (True, False))
    (a,), (b,) = pad([x]), squeeze([x])
    for key in ("label_map", "confidence"):
        assert torch.equal(a[key], b[key])
    assert torch.equal(a["instances"]["masks"], b["instances"]["masks"])
    assert torch.equal(a["instances"]["scores"], b["instances"]["scores"])
    net = _Recorder(model)
    test_time.TestTimeWrapper(model=net, input_size=INPUT, keep_aspect=False).eval()([random_input(72, 128)])
    (seen,) = net.calls[-1]
    assert tuple(seen["image"].shape[-2:]) == INPUT and "image_size" not in seen
    assert pad.with_stages(input_size=(24, 32)).keep_aspect is True
    assert squeeze.with_stages(input_size=(24, 32)).keep_aspect is False
    with pytest.raises(UserInputError, match=r"keep_aspect \(model.keep_aspect in a config\) must be true or false"):
        test_time.TestTimeWrapper(model=model, keep_aspect="no")


def test_the_zoom_in_cuts_its_crops_from_the_frame_not_the_padding():
    """A ZoomInRefiner behind the wrapper on a 16:9 frame: no crop holds padding (the frame
    has no black pixel), and the refined masks line up with the objects within the zoom-in's
    own round trip (crops of 32 px pasted back: 1.5 network pixels, as when squeezed)."""
    bgr, xyz, truth = boxes_frame(*FRAMES["16:9"])
    second = _Recorder(PaintedLabelModel())
    zoom = ZoomInRefiner(first_stage=painted_msmformer(), second_stage=second, crop_size=32,
                         depth_filter_threshold=0.5)
    (out,) = test_time.TestTimeWrapper(model=zoom, input_size=INPUT).eval()([model_input(bgr, xyz)])
    crops = [c["image"] for c in second.calls[-1]]
    assert len(crops) == 3
    assert all(not (c == 0).all(0).any() for c in crops)
    assert_aligned(out["refined_label_map"], truth, pixel=6.0)


class _Embed(nn.Module):
    def forward(self, image, xyz=None):
        return {"e": torch.nn.functional.normalize(torch.cat([10 * image, xyz], 1), dim=1)}


def test_ucn_clusters_only_the_image_size_region():
    """UCN behind the wrapper on a 16:9 frame: its depth filter reads the region's depth (the
    embedding is cropped to it), and the objects come back where they are."""
    bgr, xyz, truth = boxes_frame(*FRAMES["16:9"])
    net = _Recorder(UCN(backbone=_Embed(), num_seeds=10, depth_filter_threshold=0.5))
    (out,) = test_time.TestTimeWrapper(model=net, input_size=INPUT).eval()([model_input(bgr, xyz)])
    assert net.calls[-1][0]["image_size"] == (36, 64)
    label = out["label_map"].numpy()
    assert label.shape == FRAMES["16:9"] and (label[truth > 0] > 0).mean() > 0.9
    assert (label[truth == 0] == 0).mean() > 0.9


def test_a_fixed_size_onnx_graph_runs_a_16_9_frame_padded_as_torch_does(tmp_path):
    """The ONNX runner of a graph exported at 48 x 64 behind the same wrapper: the padded
    16:9 frame has the graph's size, and its label map is torch's."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from helpers.tiny_model import box_frame, save_tiny_model

    from msm_plugin.export import build_onnxruntime_predictor, export_onnx, load_first_stage
    from msm_plugin.inference import Predictor

    cfg, weights = save_tiny_model(tmp_path)
    first_stage, settings = load_first_stage(cfg, weights)
    assert settings["input_size"] == list(INPUT)
    export_onnx(first_stage, str(tmp_path / "fixed.onnx"), height=INPUT[0], width=INPUT[1], test_time=settings)
    frame, _ = box_frame(height=72, width=128)
    onnx = build_onnxruntime_predictor(str(tmp_path / "fixed.onnx"), num_threads=1, table_refine=False)
    torch_pred = Predictor(cfg, weights, table_refine=False)
    assert onnx.model.keep_aspect and torch_pred.model.keep_aspect
    a, b = onnx.predict(frame.bgr, frame.xyz), torch_pred.predict(frame.bgr, frame.xyz)
    assert a.label_map.shape == (72, 128) and np.array_equal(a.label_map, b.label_map)


def test_keep_aspect_false_is_reachable_from_the_config(tmp_path):
    """A config's ``model.keep_aspect = False`` reaches the Predictor's wrapper (the squeeze
    of before, for comparison); without it the wrapper pads."""
    from helpers.tiny_model import save_tiny_model

    from msm_plugin.config import LazyConfig
    from msm_plugin.inference import Predictor

    cfg, weights = save_tiny_model(tmp_path)
    assert Predictor(cfg, weights).model.keep_aspect is True
    squeezed = LazyConfig.load(cfg)
    squeezed.model.keep_aspect = False
    LazyConfig.save(squeezed, str(tmp_path / "squeeze.yaml"))
    predictor = Predictor(str(tmp_path / "squeeze.yaml"), weights, input_size=(36, 64))
    assert predictor.model.keep_aspect is False and predictor.input_size == (36, 64)
    if importlib.util.find_spec("onnx") is not None:  # the export does not carry it: it says so
        from msm_plugin.export import load_first_stage

        with pytest.warns(UserWarning, match="squeeze.yaml: its model.keep_aspect=False .* is not exported"):
            load_first_stage(str(tmp_path / "squeeze.yaml"), weights)
