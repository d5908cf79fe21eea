"""Synthetic tabletop sets as datasets: dataset dicts of a cached set (generated on first
use), and registered names for them."""
from __future__ import annotations

from typing import List, Optional, Sequence

from ..data.catalog import register_dataset
from ..data.datasets.tabletop import OBJECT_VIEWS, load_tabletop
from .cache import SyntheticSetSpec, ensure_cached

__all__ = ["synthetic_tabletop_dicts", "register_synthetic_tabletop", "MAIN_JOB_SETS",
           "register_synthetic_main_job_sets"]


def synthetic_tabletop_dicts(*, views: Sequence[int] = OBJECT_VIEWS, root: Optional[str] = None,
                             progress: bool = True, num_workers: int = 1, **spec) -> List[dict]:
    """Dataset dicts of the synthetic Tabletop-layout set ``SyntheticSetSpec(**spec)``
    (num_scenes, split, seed, height, width, degrade, focal_scale, generator, objects,
    camera), generating it first if it is not cached.

    Args:
        views: Tabletop views to use (2..6 show objects).
        root: datasets root (default $MSM_DATASETS or ./datasets).
        progress: show a progress bar while generating.
        num_workers: processes generating scenes (the output does not depend on it).
    """
    s = SyntheticSetSpec(**spec)
    folder = ensure_cached(s, root=root, progress=progress, num_workers=num_workers)
    return load_tabletop(folder, split=s.split, views=views)


def register_synthetic_tabletop(name: str, *, overwrite: bool = False, **params) -> None:
    """Register ``name`` for ``synthetic_tabletop_dicts(**params)`` (generated when first loaded)."""
    SyntheticSetSpec(**{k: v for k, v in params.items() if k not in ("views", "root", "progress", "num_workers")})
    register_dataset(name, lambda: synthetic_tabletop_dicts(**params),
                     {"evaluator_type": "uois", "background_labels": [1], **params}, overwrite=overwrite)


# The main job's sets (configs/synthetic): 96 x 128, focal length x2, held-out test scenes from another seed.
MAIN_JOB_SETS = {
    "synthetic_tabletop_train": dict(split="train", num_scenes=400, seed=0, height=96, width=128, focal_scale=2.0),
    "synthetic_tabletop_test": dict(split="test", num_scenes=20, seed=1000, height=96, width=128, focal_scale=2.0),
}


def register_synthetic_main_job_sets() -> None:
    """Register the names of MAIN_JOB_SETS (lazily: nothing is generated until loaded)."""
    for name, params in MAIN_JOB_SETS.items():
        register_synthetic_tabletop(name, overwrite=True, **params)
