"""Synthetic tabletop sets as datasets: dataset dicts of a cached set (generated on first
use), and registered names for them."""
from __future__ import annotations

from typing import List, Optional, Sequence

from ..data.catalog import register_dataset
from ..data.datasets.tabletop import OBJECT_VIEWS, load_tabletop
from ..utils.errors import UserInputError
from .cache import SyntheticSetSpec, ensure_cached

__all__ = ["synthetic_tabletop_dicts", "register_synthetic_tabletop", "MAIN_JOB_SETS",
           "register_synthetic_main_job_sets"]


def _plain(value):
    """A config's list or tuple (plain or omegaconf's) as a tuple of its items; others as given."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
        return value
    return tuple(value)


def _options(spec: dict) -> dict:
    """``spec`` with its "scene" / "sensor" given as plain dicts (a config's, where a dataclass
    cannot be a LazyCall target) made the physics generator's SceneOptions / SensorOptions."""
    from .physics.sensor import SensorOptions
    from .physics.source import SceneOptions

    out = dict(spec)
    for name, kind in (("scene", SceneOptions), ("sensor", SensorOptions)):
        value = out.get(name)
        if isinstance(value, dict):
            fields = set(kind.__dataclass_fields__)
            bad = sorted(set(value) - fields)
            if bad:
                raise UserInputError(f"synthetic tabletop: unknown {name} option {bad[0]!r}; expected some of "
                                     f"{', '.join(sorted(fields))}")
            out[name] = kind(**{k: _plain(v) for k, v in value.items()})
    return out


def synthetic_tabletop_dicts(*, views: Sequence[int] = OBJECT_VIEWS, root: Optional[str] = None,
                             progress: bool = True, num_workers: int = 1, **spec) -> List[dict]:
    """Dataset dicts of the synthetic Tabletop-layout set ``SyntheticSetSpec(**spec)``
    (num_scenes, split, seed, height, width, degrade, focal_scale, generator, objects,
    camera, scene, sensor), generating it first if it is not cached. ``scene`` and ``sensor``
    may be plain dicts of SceneOptions' / SensorOptions' fields (how a config gives them).

    Args:
        views: Tabletop views to use (2..6 show objects).
        root: datasets root (default $MSM_DATASETS or ./datasets).
        progress: show a progress bar while generating.
        num_workers: processes generating scenes (the output does not depend on it).
    """
    s = SyntheticSetSpec(**_options(spec))
    folder = ensure_cached(s, root=root, progress=progress, num_workers=num_workers)
    return load_tabletop(folder, split=s.split, views=views)


def register_synthetic_tabletop(name: str, *, overwrite: bool = False, **params) -> None:
    """Register ``name`` for ``synthetic_tabletop_dicts(**params)`` (generated when first loaded)."""
    SyntheticSetSpec(**_options({k: v for k, v in params.items()
                                 if k not in ("views", "root", "progress", "num_workers")}))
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
