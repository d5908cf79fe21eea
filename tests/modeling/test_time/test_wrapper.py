"""TestTimeWrapper: what its stages see through it (the frame's colours, its own size), with a
fake segmenter that returns a fixed label map at the size it is asked for."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from msm_plugin.inference import Predictor
from msm_plugin.modeling import test_time
from msm_plugin.modeling.test_time import EdgeRefiner, TableRefiner
from msm_plugin.structures import model_input
from helpers.box_scene import make_scene


class _Fixed(nn.Module):
    """The inference contract: ``label`` (nearest-resized) at the input's "height" x "width",
    or at its image's size without them; every object scores 0.9."""

    def __init__(self, label: np.ndarray):
        super().__init__()
        self.label = torch.from_numpy(np.asarray(label, np.int64))

    def forward(self, batched_inputs):
        outs = []
        for x in batched_inputs:
            size = (x.get("height", x["image"].shape[-2]), x.get("width", x["image"].shape[-1]))
            label = F.interpolate(self.label[None, None].float(), size=size, mode="nearest")[0, 0].long()
            n = int(self.label.max())
            masks = label[None] == torch.arange(1, n + 1).view(-1, 1, 1)
            outs.append({"label_map": label, "instances": {"masks": masks, "scores": torch.full((n,), 0.9)},
                         "confidence": (label > 0).float()})
        return outs


def _objects(label) -> int:
    label = np.asarray(label)
    return len(np.unique(label[label > 0]))


def test_the_colour_join_works_through_the_wrapper_and_the_predictor():
    """A flat printed box that the model cut in two halves of one colour: the table refiner joins
    them on their colours, which only the frame gives it (the wrapper passes the image on)."""
    s = make_scene(boxes=((0.0, 0.0, 0.15, 0.05, 0.02),), height=160, width=200)
    box = s.label == 1
    cut = int(np.median(np.nonzero(box)[1]))
    halves = np.where(box, np.where(np.arange(box.shape[1])[None, :] < cut, 1, 2), 0)
    bgr = np.full(box.shape + (3,), 120, np.uint8)
    bgr[box] = (40, 90, 200)
    assert _objects(TableRefiner()(halves, s.xyz, {1: 0.9, 2: 0.9})[0]) == 2  # no colours: kept apart
    wrapper = test_time.TestTimeWrapper(model=_Fixed(halves), table_refiner=TableRefiner()).eval()
    (out,) = wrapper([model_input(bgr, s.xyz)])
    assert _objects(out["label_map"].numpy()) == 2 and _objects(out["refined_label_map"].numpy()) == 1
    pred = Predictor.from_model(_Fixed(halves), table_refine=True).predict(bgr, s.xyz)
    assert _objects(pred.label_map) == 1 and (pred.label_map[box] > 0).mean() > 0.85
    assert Predictor.from_model(wrapper).predict(bgr, s.xyz).scores == pred.scores == {1: pytest.approx(0.9)}


@pytest.mark.parametrize("stages", [{}, {"edge_refiner": EdgeRefiner(band=2, radius=4, step=1)}])
def test_a_non_square_frame_without_height_and_width_comes_back_at_its_own_size(stages):
    """The model runs at input_size (24 x 32); the outputs come at the frame's 30 x 50, taken
    from its image when the input dict has no "height"/"width"."""
    label = np.zeros((30, 50), np.int64)
    label[5:20, 10:40] = 1
    bgr = np.where(label[..., None] > 0, (40, 40, 200), (120, 120, 120)).astype(np.uint8)
    x = model_input(bgr, np.full((30, 50, 3), 0.9, np.float32))
    del x["height"], x["width"]
    wrapper = test_time.TestTimeWrapper(model=_Fixed(label), input_size=(24, 32), **stages).eval()
    (out,) = wrapper([x])
    assert tuple(out["label_map"].shape) == (30, 50)
    if stages:
        assert tuple(out["refined_label_map"].shape) == (30, 50)
        assert out["refined_instances"]["masks"].shape == (1, 30, 50)
