"""Class-agnostic COCO segm AP/AR of predicted instances against ground-truth label maps."""
from __future__ import annotations

import contextlib
import io
import json
import logging
import os
from typing import Iterable, Optional

import numpy as np
from pycocotools import mask as mask_util
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from msm_plugin.registry import EVALUATOR_REGISTRY

from ..utils.arrays import as_numpy
from ..utils.comm import all_gather, is_main_process
from .evaluator import DatasetEvaluator
from .uois import _as_label_map

__all__ = ["COCOSegmEvaluator"]

logger = logging.getLogger(__name__)

# Names of COCOeval.stats, in order.
_STAT_NAMES = ("AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl")


def _encode(masks: np.ndarray) -> list[dict]:
    """(N, H, W) bool -> N compressed RLEs (counts as str, so they are JSON-serialisable)."""
    if len(masks) == 0:
        return []
    rles = mask_util.encode(np.asfortranarray(masks.transpose(1, 2, 0).astype(np.uint8)))
    for rle in rles:
        rle["counts"] = rle["counts"].decode("ascii")
    return rles


@EVALUATOR_REGISTRY.register()
class COCOSegmEvaluator(DatasetEvaluator):
    """COCO-style mask AP/AR (pycocotools COCOeval, iouType "segm"), one class "object".

    Ground-truth objects are the ids of ``inputs[i]["label"]`` outside ``ignore_labels``;
    predictions are ``outputs[i]["instances"]`` ``{"masks": (N, H, W) bool, "scores": (N,)}``.
    ``evaluate()`` returns ``{"segm": {"AP", "AP50", "AP75", "APs", "APm", "APl", "AR1",
    "AR10", "AR<max_dets>", "ARs", "ARm", "ARl"}}`` x100 (NaN where a size range has no
    ground truth).
    """

    def __init__(
        self,
        *,
        dataset_name: Optional[str] = None,
        output_dir: Optional[str] = None,
        ignore_labels: Iterable[int] = (0,),
        max_dets: int = 100,
        distributed: bool = True,
    ):
        """
        Args:
            dataset_name: shown in the log and prefixed to the output file name.
            output_dir: where ``coco_segm_results.json`` (the predictions) goes; None: nowhere.
            ignore_labels: label ids that are not objects.
            max_dets: the largest number of detections per image that is scored.
            distributed: gather all processes' images before evaluating.
        """
        self.dataset_name = dataset_name
        self.output_dir = output_dir
        self.ignore_labels = frozenset(int(v) for v in ignore_labels)
        self.max_dets = int(max_dets)
        self.distributed = distributed
        self.reset()

    def reset(self) -> None:
        self._images: list[dict] = []

    def process(self, inputs: list[dict], outputs: list[dict]) -> None:
        for inp, out in zip(inputs, outputs):
            where = f"image {inp.get('file_name', inp.get('image_id', '?'))!s}"
            if "label" not in inp:
                raise KeyError(f"{where}: the input has no 'label' (ground-truth label map)")
            if "instances" not in out:
                raise KeyError(f"{where}: the output has no 'instances'")
            label = _as_label_map(inp["label"], f"{where} label")
            ids = [int(v) for v in np.unique(label) if int(v) not in self.ignore_labels]
            gt_masks = np.stack([label == v for v in ids]) if ids else np.zeros((0, *label.shape), bool)
            masks = as_numpy(out["instances"]["masks"]).astype(bool)
            scores = as_numpy(out["instances"]["scores"]).astype(np.float64).reshape(-1)
            if masks.ndim != 3 or masks.shape[1:] != label.shape or len(masks) != len(scores):
                raise ValueError(
                    f"{where}: instances masks {masks.shape} and scores {scores.shape} do not "
                    f"fit the label map {label.shape} (expected (N, H, W) and (N,))"
                )
            self._images.append(
                {
                    "file_name": inp.get("file_name"),
                    "height": label.shape[0],
                    "width": label.shape[1],
                    "gt": _encode(gt_masks),
                    "pred": _encode(masks),
                    "scores": scores.tolist(),
                }
            )

    def evaluate(self) -> dict:
        images = self._images
        if self.distributed:
            images = [im for part in all_gather(images) for im in part]
            if not is_main_process():
                return {}
        if not images:
            logger.warning("COCOSegmEvaluator: no images were processed")
            return {}
        gt_dataset = {"images": [], "annotations": [], "categories": [{"id": 1, "name": "object"}]}
        results = []
        for image_id, im in enumerate(images, start=1):
            gt_dataset["images"].append(
                {"id": image_id, "height": im["height"], "width": im["width"], "file_name": im["file_name"]}
            )
            for rle in im["gt"]:
                gt_dataset["annotations"].append(
                    {
                        "id": len(gt_dataset["annotations"]) + 1,
                        "image_id": image_id,
                        "category_id": 1,
                        "segmentation": rle,
                        "area": float(mask_util.area(rle)),
                        "bbox": mask_util.toBbox(rle).tolist(),
                        "iscrowd": 0,
                    }
                )
            for rle, score in zip(im["pred"], im["scores"]):
                results.append(
                    {"image_id": image_id, "category_id": 1, "segmentation": rle, "score": score}
                )
        if self.output_dir:
            os.makedirs(self.output_dir, exist_ok=True)
            prefix = f"{self.dataset_name}_" if self.dataset_name else ""
            with open(os.path.join(self.output_dir, f"{prefix}coco_segm_results.json"), "w") as f:
                json.dump(results, f)
        names = [*_STAT_NAMES[:8], f"AR{self.max_dets}", *_STAT_NAMES[9:]]
        if not results:
            logger.warning("COCOSegmEvaluator: no predicted instances; AP and AR are 0")
            return {"segm": {name: 0.0 for name in names}}
        log = io.StringIO()
        with contextlib.redirect_stdout(log):  # pycocotools prints its progress and tables
            coco_gt = COCO()
            coco_gt.dataset = gt_dataset
            coco_gt.createIndex()
            coco_dt = coco_gt.loadRes(results)
            coco_eval = COCOeval(coco_gt, coco_dt, iouType="segm")
            coco_eval.params.maxDets = [1, 10, self.max_dets]
            coco_eval.evaluate()
            coco_eval.accumulate()
            coco_eval.summarize()
        summary_lines = [line for line in log.getvalue().splitlines() if "Average" in line]
        logger.info(
            "COCO segm evaluation%s:\n%s",
            f" on {self.dataset_name}" if self.dataset_name else "",
            "\n".join(summary_lines),
        )
        stats = {}
        for name, value in zip(names, coco_eval.stats):
            stats[name] = float("nan") if value < 0 else 100.0 * float(value)
        return {"segm": stats}

