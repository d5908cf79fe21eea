"""Evaluation: UOIS metrics, dataset evaluators (registered in EVALUATOR_REGISTRY), inference."""
from .coco_evaluation import COCOSegmEvaluator
from .evaluator import DatasetEvaluator, DatasetEvaluators, inference_context, inference_on_dataset
from .uois import COUNT_KEYS, METRIC_KEYS, ObjectMatching, match_objects, summarise_uois, uois_metrics
from .uois_evaluator import UOISEvaluator, format_uois_table

__all__ = [
    "COCOSegmEvaluator",
    "COUNT_KEYS",
    "DatasetEvaluator",
    "DatasetEvaluators",
    "METRIC_KEYS",
    "ObjectMatching",
    "UOISEvaluator",
    "format_uois_table",
    "inference_context",
    "inference_on_dataset",
    "match_objects",
    "summarise_uois",
    "uois_metrics",
]
