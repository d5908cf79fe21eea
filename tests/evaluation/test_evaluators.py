"""UOISEvaluator, COCOSegmEvaluator and inference_on_dataset on fake inputs and models."""
import csv
import json
import math

import numpy as np
import pytest
import torch

from msm_plugin.evaluation import (
    COCOSegmEvaluator,
    DatasetEvaluator,
    DatasetEvaluators,
    UOISEvaluator,
    inference_on_dataset,
    uois_metrics,
)
from msm_plugin.registry import build_evaluator

ZERO = "0 0 0 0"


def grid(text: str) -> torch.Tensor:
    return torch.tensor([[int(v) for v in row.split()] for row in text.split("/")], dtype=torch.int64)


GT = grid(f"2 2 3 3 / 2 2 3 3 / {ZERO} / {ZERO}")
PRED_C = grid(f"7 7 7 0 / 7 7 7 0 / {ZERO} / 9 9 9 9")


def instances_of(label_map: torch.Tensor) -> dict:
    ids = [int(v) for v in torch.unique(label_map) if v != 0]
    masks = torch.stack([label_map == v for v in ids]) if ids else torch.zeros((0, *label_map.shape), dtype=torch.bool)
    return {"masks": masks, "scores": torch.linspace(0.9, 0.5, len(ids))}


def sample(i: int, label: torch.Tensor) -> dict:
    return {"file_name": f"img{i}.png", "image_id": i, "label": label}


def output(label_map: torch.Tensor, refined=None) -> dict:
    out = {"label_map": label_map, "instances": instances_of(label_map)}
    if refined is not None:
        out["refined_label_map"] = refined
    return out


def test_uois_evaluator_reports_means_x100_and_writes_files(tmp_path, capsys):
    evaluator = build_evaluator("UOISEvaluator", output_dir=str(tmp_path), dataset_name="toy")
    evaluator.reset()
    evaluator.process([sample(0, GT), sample(1, GT)], [output(PRED_C, refined=GT), output(GT, refined=GT)])
    results = evaluator.evaluate()
    c = uois_metrics(PRED_C, GT)
    assert results["uois"]["overlap_p"] == pytest.approx(100 * (c["overlap_p"] + 1) / 2)
    assert results["uois"]["boundary_f"] == pytest.approx(100 * (c["boundary_f"] + 1) / 2)
    assert results["uois"]["percent_75"] == pytest.approx(75.0)
    assert results["uois"]["n_images"] == 2 and results["uois"]["n_gt"] == 4
    assert all(results["uois+"][k] == 100.0 for k in ("overlap_f", "boundary_f", "percent_75", "miou"))
    assert "Overlap F" in capsys.readouterr().out  # the printed table
    saved = json.loads((tmp_path / "toy_uois_metrics.json").read_text())
    assert saved["uois"]["overlap_p"] == pytest.approx(results["uois"]["overlap_p"])
    rows = list(csv.DictReader(open(tmp_path / "toy_uois_per_image.csv")))
    assert [r["file_name"] for r in rows] == ["img0.png", "img1.png"]
    assert float(rows[0]["overlap_p"]) == pytest.approx(c["overlap_p"])
    assert float(rows[0]["overlap_p+"]) == 1.0


def test_uois_evaluator_reset_and_uois_net_convention():
    table_gt = grid("1 1 1 1 / 1 2 2 1 / 1 2 2 1 / 1 1 1 1")
    pred = grid(f"{ZERO} / 0 2 2 0 / 0 2 2 0 / {ZERO}")
    evaluator = UOISEvaluator(ignore_labels=(0, 1))
    evaluator.process([sample(0, GT)], [output(PRED_C)])
    evaluator.reset()
    evaluator.process([sample(0, table_gt)], [output(pred)])
    results = evaluator.evaluate()
    assert results["uois"]["n_images"] == 1 and results["uois"]["overlap_f"] == 100.0
    assert "uois+" not in results


def test_uois_evaluator_errors_name_the_image():
    evaluator = UOISEvaluator()
    with pytest.raises(ValueError, match="img3.png.*differ in shape"):
        evaluator.process([sample(3, GT)], [output(torch.zeros(4, 5, dtype=torch.int64))])
    with pytest.raises(KeyError, match="img4.png.*'label'"):
        evaluator.process([{"file_name": "img4.png"}], [output(GT)])


def test_coco_evaluator_perfect_prediction_is_100():
    evaluator = build_evaluator("COCOSegmEvaluator")
    big = torch.zeros(64, 64, dtype=torch.int64)
    big[5:40, 5:40] = 1
    big[45:60, 10:30] = 4
    evaluator.process([sample(0, GT), sample(1, big)], [output(GT), output(big)])
    stats = evaluator.evaluate()["segm"]
    for key in ("AP", "AP50", "AP75", "APs", "AR10", "AR100"):
        assert stats[key] == pytest.approx(100.0), key
    assert stats["AR1"] == pytest.approx(50.0)  # one detection per image, two objects each
    assert math.isnan(stats["APl"])  # no large objects in these tiny images


def test_coco_evaluator_misses_and_false_positives_lower_ap(tmp_path):
    evaluator = COCOSegmEvaluator(output_dir=str(tmp_path))
    evaluator.process([sample(0, GT)], [output(PRED_C)])
    stats = evaluator.evaluate()["segm"]
    assert 0.0 <= stats["AP"] < 100.0
    assert len(json.loads((tmp_path / "coco_segm_results.json").read_text())) == 2


def test_coco_evaluator_without_predictions_gives_zero():
    evaluator = COCOSegmEvaluator()
    evaluator.process([sample(0, GT)], [output(torch.zeros(4, 4, dtype=torch.int64))])
    assert evaluator.evaluate()["segm"]["AP"] == 0.0


class EchoModel(torch.nn.Module):
    """Predicts the ground truth, and records the mode and grad state it ran in."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.ones(1))
        self.seen = []

    def forward(self, batch):
        self.seen.append((self.training, torch.is_grad_enabled()))
        return [output(x["label"] * self.weight.detach().long()) for x in batch]


class CountingEvaluator(DatasetEvaluator):
    def reset(self):
        self.n = 0

    def process(self, inputs, outputs):
        self.n += len(outputs)

    def evaluate(self):
        return {"count": {"images": self.n}}


def test_inference_on_dataset_runs_in_eval_mode_and_returns_results():
    model = EchoModel()
    model.train()
    loader = [[sample(i, GT), sample(i + 10, GT)] for i in range(4)]
    results = inference_on_dataset(model, loader, [UOISEvaluator(), CountingEvaluator()])
    assert model.training  # restored
    assert model.seen == [(False, False)] * 4
    assert results["count"]["images"] == 8
    assert results["uois"]["overlap_f"] == 100.0 and results["uois"]["n_images"] == 8


def test_inference_on_dataset_without_evaluator_and_with_a_generator():
    model = EchoModel().eval()
    assert inference_on_dataset(model, ([sample(i, GT)] for i in range(3)), None) == {}
    assert not model.training and len(model.seen) == 3


def test_dataset_evaluators_reject_clashing_keys():
    evaluators = DatasetEvaluators([CountingEvaluator(), CountingEvaluator()])
    evaluators.reset()
    with pytest.raises(KeyError, match="count"):
        evaluators.evaluate()


def test_uois_evaluator_empty_dataset_returns_empty():
    assert UOISEvaluator().evaluate() == {}
    np.testing.assert_equal(COCOSegmEvaluator().evaluate(), {})
