"""Train and test loaders.

Training order and augmentation are pure functions of (seed, global sample index): the
sample at global index g (counting all ranks' samples, batch after batch) is dataset item
permutation(seed, epoch)[g % N] with epoch = g // N, and is augmented with
numpy.random.default_rng([seed, g]). So a loader started at iteration i yields exactly what
an uninterrupted one yields from its i-th batch on, without loading the skipped batches.
"""
from __future__ import annotations

import itertools
import os
import random
from typing import Callable, Iterator, List, Optional, Sequence, Union

import numpy as np
import torch
import torch.utils.data as tud

from ..utils.errors import UserInputError
from .catalog import DatasetCatalog, MetadataCatalog
from .mapper import RGBDDatasetMapper, accepts_rng

DatasetSpec = Union[str, Sequence[str], Sequence[dict]]


def _rank_world() -> tuple:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _dataset_folder(name: str) -> str:
    """Where the registered dataset ``name`` is read from, as its metadata says."""
    from .datasets.builtin import datasets_root  # resolved now: $MSM_DATASETS may change after import

    meta = MetadataCatalog.get(name)
    folder = meta.get("root") or meta.get("json_file")
    if not folder and meta.get("root_folder") is not None:
        folder = os.path.join(datasets_root(), meta.get("root_folder"))
    return str(folder or "its registered folder")


def get_dataset_dicts(dataset: DatasetSpec) -> List[dict]:
    """A registered name, a list of names (concatenated), or a list of dicts as they are.

    Raises UserInputError for a dataset without any sample (an empty or misplaced folder),
    naming the dataset and the folder it was read from."""
    names: List[str] = []
    if isinstance(dataset, str):
        names = [dataset]
    elif isinstance(dataset, (list, tuple)) or (hasattr(dataset, "__iter__") and not isinstance(dataset, dict)):
        dataset = list(dataset)
        if dataset and all(isinstance(x, str) for x in dataset):
            names = dataset
        elif not all(isinstance(x, dict) for x in dataset):
            raise UserInputError(f"dataset must be a name, a list of names or a list of dicts, got {dataset!r:.80}")
    else:
        raise UserInputError(f"dataset must be a name, a list of names or a list of dicts, got {dataset!r:.80}")
    if not names:
        if not dataset:
            raise UserInputError("dataset is an empty list of dicts: give at least one sample")
        return dataset
    dicts = [d for name in names for d in DatasetCatalog.get(name)]
    if not dicts:
        which = ", ".join(f"{n!r}" for n in names)
        folders = ", ".join(repr(_dataset_folder(n)) for n in names)
        raise UserInputError(f"dataset {which} has no samples in {folders}: check the datasets root ($MSM_DATASETS; "
                             "check_dataset.py --root) and the folder layout (datasets/README.md)")
    return dicts


def trivial_batch_collator(batch):
    """Batches are plain lists of dicts."""
    return batch


def map_sample(mapper: Callable, d: dict, seed: int, global_index: int) -> dict:
    """Apply ``mapper`` with randomness fixed by (seed, global_index)."""
    rng = np.random.default_rng([seed, int(global_index)])
    if accepts_rng(mapper):
        return mapper(d, rng=rng)
    # Mappers that draw from the global generators get them seeded the same way.
    s = int(rng.integers(2**31))
    random.seed(s)
    np.random.seed(s)
    torch.manual_seed(s)
    return mapper(d)


class _TrainStream(tud.IterableDataset):
    def __init__(self, dicts, mapper, batch_per_rank, total_batch_size, rank, seed, start_iter):
        self.dicts, self.mapper = dicts, mapper
        self.batch_per_rank, self.total, self.rank = batch_per_rank, total_batch_size, rank
        self.seed, self.start_iter = seed, start_iter
        self._perm_cache: dict = {}

    def _item(self, g: int) -> int:
        n = len(self.dicts)
        epoch, pos = divmod(g, n)
        perm = self._perm_cache.get(epoch)
        if perm is None:
            perm = np.random.default_rng([self.seed, epoch, 0x5EED]).permutation(n)
            self._perm_cache = {epoch: perm}
        return int(perm[pos])

    def batch(self, it: int) -> list:
        first = it * self.total + self.rank * self.batch_per_rank
        return [map_sample(self.mapper, self.dicts[self._item(g)], self.seed, g)
                for g in range(first, first + self.batch_per_rank)]

    def __iter__(self) -> Iterator[list]:
        info = tud.get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        # Worker w makes iterations start+w, start+w+nw, ...; the DataLoader reads workers round-robin.
        for it in itertools.count(self.start_iter + wid, nw):
            yield self.batch(it)


class TrainLoader:
    """Infinite iterable of batches (lists of ``total_batch_size / world_size`` mapped dicts).

    ``set_start_iter(i)``: the next iteration over the loader starts at batch i (resume).
    """

    def __init__(self, dicts, mapper, total_batch_size, num_workers, seed, start_iter):
        rank, world = _rank_world()
        if total_batch_size <= 0 or total_batch_size % world:
            raise ValueError(f"total_batch_size {total_batch_size} must be a positive multiple of world size {world}")
        self.dicts, self.mapper = dicts, mapper
        self.total_batch_size, self.batch_size_per_rank = total_batch_size, total_batch_size // world
        self.num_workers, self.seed, self.rank = num_workers, seed, rank
        self.start_iter = int(start_iter)

    def set_start_iter(self, start_iter: int) -> None:
        self.start_iter = int(start_iter)

    def __iter__(self) -> Iterator[list]:
        stream = _TrainStream(self.dicts, self.mapper, self.batch_size_per_rank, self.total_batch_size,
                              self.rank, self.seed, self.start_iter)
        if self.num_workers == 0:
            return iter(stream)
        return iter(tud.DataLoader(stream, batch_size=None, num_workers=self.num_workers,
                                   collate_fn=trivial_batch_collator, prefetch_factor=2))


def build_train_loader(
    *,
    dataset: DatasetSpec,
    mapper: Optional[Callable] = None,
    total_batch_size: int = 4,
    num_workers: int = 0,
    seed: int = 0,
    start_iter: int = 0,
) -> TrainLoader:
    """Infinite, shuffled, rank-sharded training loader; batches are lists of dicts.

    Args:
        dataset: a registered name, a list of names, or a list of dataset dicts.
        mapper: dataset dict -> model input (default RGBDDatasetMapper(is_train=True)).
        total_batch_size: summed over all ranks.
        start_iter: first batch to produce (skipped batches are not loaded).
    """
    dicts = get_dataset_dicts(dataset)
    mapper = mapper if mapper is not None else RGBDDatasetMapper(is_train=True)
    return TrainLoader(dicts, mapper, total_batch_size, num_workers, seed, start_iter)


class _MappedList(tud.Dataset):
    def __init__(self, dicts, mapper):
        self.dicts, self.mapper = dicts, mapper

    def __len__(self) -> int:
        return len(self.dicts)

    def __getitem__(self, i: int) -> dict:
        return self.mapper(self.dicts[i])


def inference_indices(num_items: int, rank: int, world: int) -> range:
    """Contiguous shard of 0..num_items-1 for ``rank`` (sizes differ by at most one)."""
    per, extra = divmod(num_items, world)
    start = rank * per + min(rank, extra)
    return range(start, start + per + (1 if rank < extra else 0))


def build_test_loader(*, dataset: DatasetSpec, mapper: Optional[Callable] = None, num_workers: int = 0):
    """In-order loader of batches of one mapped dict, sharded by rank (contiguous shards)."""
    dicts = get_dataset_dicts(dataset)
    mapper = mapper if mapper is not None else RGBDDatasetMapper(is_train=False)
    rank, world = _rank_world()
    return tud.DataLoader(_MappedList(dicts, mapper), batch_size=1, num_workers=num_workers,
                          sampler=list(inference_indices(len(dicts), rank, world)),
                          collate_fn=trivial_batch_collator)
