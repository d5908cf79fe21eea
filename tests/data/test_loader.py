"""Train / test loaders: determinism, exact resume, rank sharding, workers."""
import numpy as np
import pytest
import torch

import msm_plugin.data.build as build
from msm_plugin.data import build_test_loader, build_train_loader

N = 7


class Recorder:
    """A mapper returning which item it saw and a number drawn from its Generator."""

    def __call__(self, d, rng=None):
        return {"i": d["i"], "r": float(rng.uniform())}


class GlobalRngMapper:
    def __call__(self, d):
        return {"i": d["i"], "r": float(np.random.uniform()), "t": float(torch.rand(()))}


DICTS = [{"i": i} for i in range(N)]


def _take(loader, n):
    it = iter(loader)
    return [[(x["i"], x["r"]) for x in next(it)] for _ in range(n)]


def test_train_loader_shuffles_every_epoch_and_is_deterministic():
    a = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=1, seed=3), 2 * N)
    b = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=1, seed=3), 2 * N)
    assert a == b
    first, second = [x[0][0] for x in a[:N]], [x[0][0] for x in a[N:]]
    assert sorted(first) == list(range(N)) and sorted(second) == list(range(N)) and first != second
    c = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=1, seed=4), N)
    assert c != a[:N]


def test_resume_skips_exactly_the_consumed_batches():
    full = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=3, seed=1), 6)
    resumed = build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=3, seed=1, start_iter=4)
    assert _take(resumed, 2) == full[4:]
    loader = build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=3, seed=1)
    loader.set_start_iter(2)
    assert _take(loader, 4) == full[2:]


def test_skipped_batches_are_not_loaded():
    seen = []

    def mapper(d, rng=None):
        seen.append(d["i"])
        return d

    next(iter(build_train_loader(dataset=DICTS, mapper=mapper, total_batch_size=2, start_iter=1000)))
    assert len(seen) == 2


def test_global_rng_mappers_are_seeded_per_sample():
    a = _take(build_train_loader(dataset=DICTS, mapper=GlobalRngMapper(), total_batch_size=2, seed=0), 3)
    b = _take(build_train_loader(dataset=DICTS, mapper=GlobalRngMapper(), total_batch_size=2, seed=0, start_iter=1), 2)
    assert a[1:] == b


def test_ranks_split_each_global_batch(monkeypatch):
    full = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=4, seed=2), 3)
    parts = []
    for rank in range(2):
        monkeypatch.setattr(build, "_rank_world", lambda r=rank: (r, 2))
        parts.append(_take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=4, seed=2), 3))
    for it in range(3):
        assert parts[0][it] + parts[1][it] == full[it]
    with pytest.raises(ValueError, match="multiple of world size"):
        build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=3)


def test_workers_give_the_same_stream():
    single = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=2, seed=5), 5)
    multi = _take(build_train_loader(dataset=DICTS, mapper=Recorder(), total_batch_size=2, seed=5,
                                     num_workers=2), 5)
    assert single == multi


def test_test_loader_in_order_and_sharded(monkeypatch):
    mapper = lambda d: d  # noqa: E731
    assert [b[0]["i"] for b in build_test_loader(dataset=DICTS, mapper=mapper)] == list(range(N))
    shards = []
    for rank in range(3):
        monkeypatch.setattr(build, "_rank_world", lambda r=rank: (r, 3))
        shards.append([b[0]["i"] for b in build_test_loader(dataset=DICTS, mapper=mapper)])
    assert sum(shards, []) == list(range(N)) and [len(s) for s in shards] == [3, 2, 2]


def test_dataset_errors():
    with pytest.raises(ValueError, match="empty"):
        build_train_loader(dataset=[], mapper=Recorder())
    with pytest.raises(KeyError, match="not registered"):
        build_test_loader(dataset="no_such_dataset")


def test_mapper_errors_propagate():
    def bad(d, rng=None):
        raise ValueError(f"bad sample {d['i']}")

    with pytest.raises(ValueError, match="bad sample"):
        next(iter(build_train_loader(dataset=DICTS, mapper=bad, total_batch_size=1)))
