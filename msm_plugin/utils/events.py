"""Training-time metric storage and the writers that report it.

``EventStorage`` collects scalars during training (the trainer opens one around the
loop); writers read it periodically: ``CommonMetricPrinter`` (console), ``JSONWriter``
(one JSON object per line) and ``TensorboardXWriter`` (only if tensorboard is installed).
"""
import datetime
import json
import logging
import os
import time
from collections import defaultdict
from typing import Dict, List, Optional, Tuple

import torch
from fvcore.common.history_buffer import HistoryBuffer

from .file_io import open_for_append

_CURRENT_STORAGE_STACK: List["EventStorage"] = []


def get_event_storage() -> "EventStorage":
    """The innermost open ``EventStorage``; an error outside ``with EventStorage():``."""
    if not _CURRENT_STORAGE_STACK:
        raise RuntimeError(
            "get_event_storage() has to be called inside a 'with EventStorage(...):' context"
        )
    return _CURRENT_STORAGE_STACK[-1]


class EventStorage:
    """Scalars per name with their history, stamped with the current iteration.

    Args:
        start_iter: the iteration the storage starts counting at.
    """

    def __init__(self, start_iter: int = 0):
        self.iter = start_iter
        self._history: Dict[str, HistoryBuffer] = defaultdict(HistoryBuffer)
        self._smoothing_hints: Dict[str, bool] = {}
        self._latest_scalars: Dict[str, Tuple[float, int]] = {}

    def put_scalar(self, name: str, value, smoothing_hint: bool = True) -> None:
        """Record ``value`` for ``name`` at the current iteration.

        ``smoothing_hint`` tells writers whether to report a windowed median (losses) or
        the latest value (lr).
        """
        if isinstance(value, torch.Tensor):
            value = value.detach().item()
        value = float(value)
        self._history[name].update(value, self.iter)
        self._latest_scalars[name] = (value, self.iter)
        previous = self._smoothing_hints.get(name)
        if previous is not None and previous != smoothing_hint:
            raise ValueError(f"Scalar {name!r} was put with different smoothing hints")
        self._smoothing_hints[name] = smoothing_hint

    def put_scalars(self, *, smoothing_hint: bool = True, **kwargs) -> None:
        for k, v in kwargs.items():
            self.put_scalar(k, v, smoothing_hint=smoothing_hint)

    def history(self, name: str) -> HistoryBuffer:
        if name not in self._history:
            raise KeyError(f"No history metric available for {name!r}")
        return self._history[name]

    def histories(self) -> Dict[str, HistoryBuffer]:
        return dict(self._history)

    def latest(self) -> Dict[str, Tuple[float, int]]:
        """name -> (latest value, iteration it was put at)."""
        return dict(self._latest_scalars)

    def latest_with_smoothing_hint(self, window_size: int = 20) -> Dict[str, Tuple[float, int]]:
        """Like ``latest`` but smoothed scalars are the median over ``window_size`` values."""
        out = {}
        for k, (v, itr) in self._latest_scalars.items():
            if self._smoothing_hints[k]:
                v = self._history[k].median(window_size)
            out[k] = (v, itr)
        return out

    def smoothing_hints(self) -> Dict[str, bool]:
        return dict(self._smoothing_hints)

    def step(self) -> None:
        """Advance to the next iteration (the trainer sets ``iter`` directly)."""
        self.iter += 1

    def __enter__(self) -> "EventStorage":
        _CURRENT_STORAGE_STACK.append(self)
        return self

    def __exit__(self, exc_type, exc_val, exc_tb) -> None:
        assert _CURRENT_STORAGE_STACK[-1] is self
        _CURRENT_STORAGE_STACK.pop()


class EventWriter:
    """Base class: ``write()`` reports the current storage; ``close()`` releases files."""

    def write(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class JSONWriter(EventWriter):
    """Appends one JSON object per line: the iteration and every scalar put since last write.

    Args:
        json_file: path of metrics.json (appended to, so a resumed run continues it; a
            symbolic link there is refused, see ``utils.file_io.open_for_append``).
        window_size: median window for scalars with smoothing_hint=True.
    """

    def __init__(self, json_file: str, *, window_size: int = 20):
        self._path = json_file
        self._file = open_for_append(json_file)
        self._window_size = window_size
        self._last_write = -1

    def drop_records_after(self, iteration: int) -> int:
        """Remove the records of iterations after ``iteration`` (and unreadable lines, e.g. one
        cut short by a kill) from the file, atomically; returns how many were removed.

        A run resumed from the checkpoint of ``iteration`` calls this before training: the
        killed run's records past it would otherwise appear twice, with other values.
        """
        from .file_io import write_text

        self._file.close()
        kept, dropped = [], 0
        with open(self._path, encoding="utf-8") as f:
            for line in f:
                try:
                    record = json.loads(line)
                    keep = int(record["iteration"]) <= iteration
                except (ValueError, KeyError, TypeError):
                    keep = False
                if keep:
                    kept.append(line if line.endswith("\n") else line + "\n")
                else:
                    dropped += int(bool(line.strip()))
        if dropped:
            write_text(self._path, "".join(kept))
        self._file = open_for_append(self._path)
        return dropped

    def write(self) -> None:
        storage = get_event_storage()
        by_iter: Dict[int, Dict[str, float]] = defaultdict(dict)
        for k, (v, itr) in storage.latest_with_smoothing_hint(self._window_size).items():
            if itr > self._last_write:
                by_iter[itr][k] = v
        for itr in sorted(by_iter):
            self._file.write(json.dumps({"iteration": itr, **by_iter[itr]}, sort_keys=True) + "\n")
        if by_iter:
            self._last_write = max(by_iter)
        self._file.flush()
        try:
            os.fsync(self._file.fileno())
        except OSError:
            pass

    def close(self) -> None:
        self._file.close()


def tensorboard_available() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


class TensorboardXWriter(EventWriter):
    """Writes scalars to TensorBoard event files (needs the ``tensorboard`` package).

    Args:
        log_dir: folder of the event files.
        window_size: median window for scalars with smoothing_hint=True.
    """

    def __init__(self, log_dir: str, *, window_size: int = 20):
        if not tensorboard_available():
            raise ImportError("TensorboardXWriter needs the 'tensorboard' package (pip install tensorboard)")
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(log_dir)
        self._window_size = window_size
        self._last_write = -1

    def write(self) -> None:
        storage = get_event_storage()
        newest = self._last_write
        for k, (v, itr) in storage.latest_with_smoothing_hint(self._window_size).items():
            if itr > self._last_write:
                self._writer.add_scalar(k, v, itr)
                newest = max(newest, itr)
        self._last_write = newest

    def close(self) -> None:
        self._writer.close()


class CommonMetricPrinter(EventWriter):
    """Console writer: iteration, ETA, each loss, time per iteration, data time, lr, memory.

    Args:
        max_iter: total iterations, for the ETA.
        window_size: median window for the losses and timings.
    """

    def __init__(self, max_iter: int, *, window_size: int = 20):
        self.logger = logging.getLogger("msm_plugin.utils.events")
        self._max_iter = max_iter
        self._window_size = window_size
        self._last_eta: Optional[Tuple[int, float]] = None  # (iteration, wall time)

    def _eta(self, storage: EventStorage, iteration: int) -> str:
        try:
            seconds = storage.history("time").median(1000) * (self._max_iter - iteration - 1)
            return str(datetime.timedelta(seconds=int(seconds)))
        except KeyError:
            # no "time" yet (e.g. no IterationTimer): estimate from wall time between writes
            now = time.perf_counter()
            eta = "N/A"
            if self._last_eta is not None and iteration > self._last_eta[0]:
                per_iter = (now - self._last_eta[1]) / (iteration - self._last_eta[0])
                eta = str(datetime.timedelta(seconds=int(per_iter * (self._max_iter - iteration - 1))))
            self._last_eta = (iteration, now)
            return eta

    def write(self) -> None:
        storage = get_event_storage()
        iteration = storage.iter
        if iteration == self._max_iter:
            return  # after training; the final iteration was already printed
        hist = storage.histories()

        def fmt(name: str, unit: str) -> str:
            if name not in hist:
                return ""
            return f"{name}: {hist[name].median(self._window_size):.4f} {unit}  "

        losses = "  ".join(
            f"{k}: {v.median(self._window_size):.4g}"
            for k, v in sorted(hist.items())
            if "loss" in k
        )
        lr = f"lr: {hist['lr'].latest():.5g}  " if "lr" in hist else ""
        memory = ""
        if torch.cuda.is_available():
            memory = f"max_mem: {torch.cuda.max_memory_allocated() / 2**20:.0f}M"
        self.logger.info(
            f" eta: {self._eta(storage, iteration)}  iter: {iteration}/{self._max_iter}  "
            f"{losses}  {fmt('time', 's/it')}{fmt('data_time', 's')}{lr}{memory}".rstrip()
        )
