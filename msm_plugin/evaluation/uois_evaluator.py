"""Dataset evaluator for the UOIS metrics: per-image scores, dataset means x100."""
from __future__ import annotations

import csv
import io
import logging
import os
from typing import Iterable, Optional

import numpy as np

from msm_plugin.registry import EVALUATOR_REGISTRY

from ..utils.arrays import as_numpy
from ..utils.comm import all_gather, is_main_process
from ..utils.file_io import write_image, write_json, write_text
from .evaluator import DatasetEvaluator
from .uois import COUNT_KEYS, METRIC_KEYS, summarise_uois, uois_metrics

__all__ = ["UOISEvaluator", "format_uois_table"]

logger = logging.getLogger(__name__)

_COUNT_KEYS = COUNT_KEYS
_COLUMN_NAMES = {
    "overlap_p": "Overlap P",
    "overlap_r": "Overlap R",
    "overlap_f": "Overlap F",
    "boundary_p": "Boundary P",
    "boundary_r": "Boundary R",
    "boundary_f": "Boundary F",
    "percent_75": "%75",
    "miou": "mIoU",
}


def format_uois_table(results: dict) -> str:
    """A Markdown table with one row per section (e.g. "uois", "uois+") of ``results``."""
    header = ["", *(_COLUMN_NAMES[k] for k in METRIC_KEYS), "images"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for name, summary in results.items():
        cells = [name, *(f"{summary[k]:.1f}" for k in METRIC_KEYS), str(summary["n_images"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


@EVALUATOR_REGISTRY.register()
class UOISEvaluator(DatasetEvaluator):
    """Overlap/boundary P/R/F, %75 and mIoU of predicted label maps, averaged over images.

    Reads ``inputs[i]["label"]`` (H, W) ground truth and ``outputs[i]["label_map"]`` (H, W);
    when an output also has ``"refined_label_map"`` (ZoomInRefiner, a TestTimeWrapper's table
    refiner) that is scored too, in the section "uois+". ``evaluate()`` returns ``{"uois": {...}, "uois+": {...}}``
    with the dataset means x100 (the papers' numbers) and the totals ``n_images``, ``n_gt``,
    ``n_pred``, ``n_matched``; it logs a table and, with ``output_dir``, writes
    ``uois_metrics.json`` and ``uois_per_image.csv`` there.
    """

    def __init__(
        self,
        *,
        dataset_name: Optional[str] = None,
        output_dir: Optional[str] = None,
        ignore_labels: Iterable[int] = (0,),
        per_image_csv: bool = True,
        distributed: bool = True,
        overlay_dir: Optional[str] = None,
        num_overlays: int = 8,
    ):
        """
        Args:
            dataset_name: shown in the log and prefixed to the output file names.
            output_dir: where the JSON (and CSV) go; None writes nothing.
            ignore_labels: label ids that are not objects ((0, 1) for the UOIS-Net convention).
            per_image_csv: also write one CSV row per image.
            distributed: gather the per-image scores of all processes before summarising.
            overlay_dir: where to write ``<index>_<name>.png`` overlays of the first
                ``num_overlays`` images (image | ground truth | prediction | confidence).
            num_overlays: how many overlays to write (main process only).
        """
        self.dataset_name = dataset_name
        self.output_dir = output_dir
        self.ignore_labels = tuple(int(v) for v in ignore_labels)
        self.per_image_csv = per_image_csv
        self.distributed = distributed
        self.overlay_dir = overlay_dir
        self.num_overlays = int(num_overlays)
        self.reset()

    def reset(self) -> None:
        self._records: list[dict] = []
        self._num_drawn = 0

    def _draw(self, inp: dict, out: dict) -> None:
        from msm_plugin.utils.visualize import confidence_heatmap, overlay, side_by_side

        image = inp.get("image")
        if image is None:
            return
        bgr = np.ascontiguousarray(as_numpy(image).transpose(1, 2, 0)).astype(np.uint8)
        pred = as_numpy(out["label_map"])
        gt = as_numpy(inp["label"])
        if pred.shape != bgr.shape[:2] or gt.shape != bgr.shape[:2]:
            return  # outputs at another size than the input image: nothing sensible to draw
        panels = [bgr, overlay(gt, bgr), overlay(pred, bgr)]
        conf = out.get("confidence")
        if conf is not None and tuple(conf.shape) == bgr.shape[:2]:
            panels.append(confidence_heatmap(conf))
        os.makedirs(self.overlay_dir, exist_ok=True)
        stem = os.path.splitext(os.path.basename(str(inp.get("file_name") or "image")))[0]
        parent = os.path.basename(os.path.dirname(str(inp.get("file_name") or "")))
        name = f"{self._num_drawn:03d}_{parent + '_' if parent else ''}{stem}.png"
        write_image(os.path.join(self.overlay_dir, name), side_by_side(*panels))  # OutputWriteError names it
        self._num_drawn += 1

    def _score(self, pred, gt, where: str) -> dict:
        try:
            return uois_metrics(pred, gt, ignore_labels=self.ignore_labels)
        except (TypeError, ValueError) as err:
            raise type(err)(f"{where}: {err}") from None

    def process(self, inputs: list[dict], outputs: list[dict]) -> None:
        if len(inputs) != len(outputs):
            raise ValueError(f"UOISEvaluator: {len(inputs)} inputs but {len(outputs)} outputs")
        for inp, out in zip(inputs, outputs):
            where = f"image {inp.get('file_name', inp.get('image_id', '?'))!s}"
            if "label" not in inp:
                raise KeyError(f"{where}: the input has no 'label' (ground-truth label map)")
            if "label_map" not in out:
                raise KeyError(f"{where}: the output has no 'label_map'")
            record = {
                "file_name": inp.get("file_name"),
                "image_id": inp.get("image_id"),
                "uois": self._score(out["label_map"], inp["label"], where),
            }
            if out.get("refined_label_map") is not None:
                record["uois+"] = self._score(out["refined_label_map"], inp["label"], where)
            self._records.append(record)
            if self.overlay_dir and self._num_drawn < self.num_overlays and is_main_process():
                self._draw(inp, out)

    def evaluate(self) -> dict:
        records = self._records
        if self.distributed:
            records = [r for part in all_gather(records) for r in part]
            if not is_main_process():
                return {}
        if not records:
            logger.warning("UOISEvaluator: no images were processed")
            return {}
        results = {"uois": summarise_uois([r["uois"] for r in records])}
        refined = [r["uois+"] for r in records if "uois+" in r]
        if refined:
            results["uois+"] = summarise_uois(refined)
        title = f"UOIS metrics on {self.dataset_name}" if self.dataset_name else "UOIS metrics"
        table = format_uois_table(results)
        if logging.getLogger("msm_plugin").handlers:  # set up by utils.logger.setup_logger
            logger.info("%s (x100, mean over images):\n%s", title, table)
        else:
            print(f"{title} (x100, mean over images):\n{table}")
        if self.output_dir:
            self._write(results, records)
        return results

    def _write(self, results: dict, records: list[dict]) -> None:
        os.makedirs(self.output_dir, exist_ok=True)
        prefix = f"{self.dataset_name}_" if self.dataset_name else ""
        # atomic: a failed write (full disk) raises OutputWriteError naming the file, and the
        # results of an earlier run stay whole
        write_json(os.path.join(self.output_dir, f"{prefix}uois_metrics.json"), results, indent=2)
        if not self.per_image_csv:
            return
        sections = [s for s in ("uois", "uois+") if any(s in r for r in records)]
        columns = ["file_name", "image_id"] + [
            f"{k}{'+' if s == 'uois+' else ''}" for s in sections for k in (*METRIC_KEYS, *_COUNT_KEYS)
        ]
        text = io.StringIO(newline="")
        writer = csv.writer(text)
        writer.writerow(columns)
        for r in records:
            row = [r["file_name"], r["image_id"]]
            for s in sections:
                values = r.get(s)
                row += [values[k] if values else "" for k in (*METRIC_KEYS, *_COUNT_KEYS)]
            writer.writerow(row)
        write_text(os.path.join(self.output_dir, f"{prefix}uois_per_image.csv"), text.getvalue())
