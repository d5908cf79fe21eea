"""The DatasetEvaluator API and the inference loop that feeds evaluators."""
from __future__ import annotations

import datetime
import logging
import time
from contextlib import contextmanager
from typing import Iterable, Iterator, Sequence, Union

import torch
from tqdm import tqdm

from ..utils.comm import get_world_size, is_main_process

__all__ = ["DatasetEvaluator", "DatasetEvaluators", "inference_context", "inference_on_dataset"]

logger = logging.getLogger(__name__)


class DatasetEvaluator:
    """Accumulates model outputs over a dataset and summarises them (detectron2's API).

    ``reset()`` before a pass, ``process(inputs, outputs)`` for every batch, ``evaluate()``
    at the end: a dict of results (``{}`` on non-main processes in distributed runs).
    """

    def reset(self) -> None:
        pass

    def process(self, inputs: list[dict], outputs: list[dict]) -> None:
        pass

    def evaluate(self) -> dict:
        return {}


class DatasetEvaluators(DatasetEvaluator):
    """Several evaluators run as one; their result dicts are merged (keys must not clash)."""

    def __init__(self, evaluators: Sequence[DatasetEvaluator]):
        """Args: evaluators: the evaluators, called in order."""
        super().__init__()
        self._evaluators = list(evaluators)

    def reset(self) -> None:
        for evaluator in self._evaluators:
            evaluator.reset()

    def process(self, inputs: list[dict], outputs: list[dict]) -> None:
        for evaluator in self._evaluators:
            evaluator.process(inputs, outputs)

    def evaluate(self) -> dict:
        results: dict = {}
        for evaluator in self._evaluators:
            for key, value in (evaluator.evaluate() or {}).items():
                if key in results:
                    raise KeyError(
                        f"Two evaluators report the key {key!r} "
                        f"(the second is {type(evaluator).__name__}); give them distinct names"
                    )
                results[key] = value
        return results


@contextmanager
def inference_context(model: torch.nn.Module) -> Iterator[None]:
    """Put ``model`` in eval mode for the duration and restore its training mode after."""
    training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(training)


def _as_evaluator(
    evaluator: Union[DatasetEvaluator, Iterable[DatasetEvaluator], None],
) -> DatasetEvaluator:
    if evaluator is None:
        return DatasetEvaluators([])
    if isinstance(evaluator, DatasetEvaluator):
        return evaluator
    if isinstance(evaluator, (list, tuple)):
        return DatasetEvaluators(evaluator)
    if all(hasattr(evaluator, name) for name in ("reset", "process", "evaluate")):
        return evaluator  # duck-typed evaluator
    raise TypeError(
        f"evaluator must be a DatasetEvaluator, a list of them or None, got {type(evaluator)}"
    )


def _sync_device() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def inference_on_dataset(
    model: torch.nn.Module,
    data_loader: Iterable[list[dict]],
    evaluator: Union[DatasetEvaluator, Sequence[DatasetEvaluator], None],
    *,
    num_warmup: int = 5,
) -> dict:
    """Run ``model`` over ``data_loader`` and return ``evaluator``'s results.

    The model runs in eval mode under ``torch.no_grad()`` (its training mode is restored
    after). Time per image is logged, leaving out the first ``num_warmup`` batches.

    Args:
        model: takes a batch (``list[dict]``) and returns ``list[dict]``, one per input.
        data_loader: iterable of batches.
        evaluator: one evaluator, a list of them (run together), or None (just run the model).
        num_warmup: batches left out of the timing (fewer when the loader is short).

    Returns:
        the evaluator's ``evaluate()`` dict (``{}`` when it returns None).
    """
    evaluator = _as_evaluator(evaluator)
    evaluator.reset()
    try:
        total = len(data_loader)  # type: ignore[arg-type]
    except TypeError:
        total = None
    warmup = min(num_warmup, total - 1) if total else num_warmup
    warmup = max(warmup, 0)
    n_timed_images, compute_time = 0, 0.0
    n_images = 0
    start = time.perf_counter()
    with inference_context(model), torch.no_grad():
        progress = tqdm(
            data_loader, total=total, desc="inference", disable=not is_main_process(), leave=False
        )
        for step, inputs in enumerate(progress):
            _sync_device()
            tic = time.perf_counter()
            outputs = model(inputs)
            _sync_device()
            if step >= warmup:
                compute_time += time.perf_counter() - tic
                n_timed_images += len(inputs)
            evaluator.process(inputs, outputs)
            n_images += len(inputs)
    elapsed = time.perf_counter() - start
    if n_timed_images:
        logger.info(
            "Inference done on %d images in %s: %.4f s/image of model time (%d warm-up batches "
            "left out, %d processes)",
            n_images,
            datetime.timedelta(seconds=int(elapsed)),
            compute_time / n_timed_images,
            warmup,
            get_world_size(),
        )
    results = evaluator.evaluate()
    return {} if results is None else results
