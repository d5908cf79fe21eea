"""The validation suite: small physics sets of other cameras, viewpoints, arrangements,
distractors and depth artefacts than the one room the pipeline was developed on.

Each set is a name, a short description and a frozen ``SyntheticSetSpec`` (pybullet), cached
once under ``$MSM_DATASETS/synthetic_tabletop/test_<hash>/`` like any synthetic set; the
hash covers the generator's versions (SIM_VERSION, EXTRAS_VERSION), so a change of the
generator regenerates the sets. A set scores view 2 (the first with objects) of each of
its scenes: 8 scenes, 8 views, one physics run each.

    python tools/score_frames.py --suite --output out/                  # every set, per stage
    python tools/score_frames.py --suite --input-dir FRAMES --output out/  # and a folder of real frames

Labelling (every set): objects are labelled; the table, the room and the distractors
(physics.distractors: a wall with fixtures, keyboards, boards, paper sheets, a robot arm)
are background. No set draws the generator's own labelled paper sheets (flat_kinds: books
and markers only), so a sheet of paper is background wherever it lies.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

from ..utils.errors import UserInputError
from .cache import SyntheticSetSpec, ensure_cached
from .physics.sensor import EIGHT_BIT, SensorOptions
from .physics.source import SceneOptions

__all__ = ["SuiteSet", "SUITE", "SUITE_VERSION", "select_sets", "ensure_suite"]

# Bump when the suite's sets change (added, removed, respecified): tables of different
# versions are not comparable. (A change of the generator changes the sets' cache names.)
SUITE_VERSION = 1

VGA = dict(height=480, width=640)  # the 4:3 cameras' own size
HD = dict(height=720, width=1280)  # the 16:9 ones'
# no labelled paper in any set: a sheet of paper is a distractor (background) wherever it lies
FLAT = ("book", "marker")


@dataclass(frozen=True)
class SuiteSet:
    """A set of the suite: ``spec`` generates it; ``views`` are the Tabletop views scored of
    each scene (2..6 show objects)."""

    name: str
    description: str
    spec: SyntheticSetSpec
    views: Tuple[int, ...] = (2,)

    @property
    def num_views(self) -> int:
        return self.spec.num_scenes * len(self.views)

    @property
    def size(self) -> Tuple[int, int]:
        return self.spec.height, self.spec.width


def _spec(seed: int, camera: str, size: dict, objects: tuple, scene: SceneOptions,
          sensor: Optional[SensorOptions] = None, scenes: int = 8) -> SyntheticSetSpec:
    return SyntheticSetSpec(num_scenes=scenes, split="test", seed=seed, generator="pybullet", camera=camera,
                            objects=objects, scene=scene, sensor=sensor, **size)


SUITE: Tuple[SuiteSet, ...] = (
    SuiteSet("d435_close_large",
             "RealSense D435 0.35-0.7 m from the objects at 35-60 degrees, over a large box and bottles lying flat "
             "that cover much of the view (and what was dropped onto them)",
             _spec(3001, "realsense", VGA, (5, 9),
                   SceneOptions(arrangements=("large",), distance_range=(0.35, 0.7), elevation_deg=(35, 60),
                                flat_kinds=FLAT))),
    SuiteSet("d435_close_topdown",
             "RealSense D435 0.35-0.7 m looking down at 30-90 degrees, a third of the views straight down (a wrist "
             "camera); rows, clusters and scattered objects",
             _spec(3002, "realsense", VGA, (4, 10),
                   SceneOptions(arrangements=("row", "cluster", "scatter"), distance_range=(0.35, 0.7),
                                elevation_deg=(30, 90), top_down_p=1 / 3, flat_kinds=FLAT))),
    SuiteSet("d435_far",
             "RealSense D435 0.7-1.5 m at 20-70 degrees, every arrangement (the development frames' camera, in other "
             "rooms)",
             _spec(3003, "realsense", VGA, (5, 15),
                   SceneOptions(distance_range=(0.7, 1.5), elevation_deg=(20, 70), flat_kinds=FLAT))),
    SuiteSet("d435_hd_clutter",
             "RealSense D435 at 1280 x 720 (16:9) 0.5-1.0 m, clusters and rows among a keyboard and sheets of paper",
             _spec(3004, "realsense_hd", HD, (5, 10),
                   SceneOptions(arrangements=("cluster", "row"), distractors=("keyboard", "paper"),
                                distance_range=(0.5, 1.0), elevation_deg=(30, 70), flat_kinds=FLAT))),
    SuiteSet("kinect_stacks",
             "Kinect v1 0.8-1.2 m: a tin on a can on a bowl, stacks of boxes and books",
             _spec(3005, "kinect", VGA, (3, 8),
                   SceneOptions(arrangements=("tower", "stack"), distance_range=(0.8, 1.2), elevation_deg=(25, 60),
                                flat_kinds=FLAT))),
    SuiteSet("kinect_wall",
             "Kinect v1 0.8-1.2 m at 20-50 degrees, the table against a wall with a radiator, sockets and a shelf "
             "or a pipe; rows and clusters",
             _spec(3006, "kinect", VGA, (4, 10),
                   SceneOptions(arrangements=("row", "cluster"), distractors=("wall",), distance_range=(0.8, 1.2),
                                elevation_deg=(20, 50), flat_kinds=FLAT))),
    SuiteSet("xtion_rows",
             "Asus Xtion (640 x 480) 0.8-1.3 m, rows and clusters with boards and paper on the table",
             _spec(3007, "xtion", VGA, (4, 10),
                   SceneOptions(arrangements=("row", "cluster"), distractors=("board", "paper"),
                                distance_range=(0.8, 1.3), elevation_deg=(25, 65), flat_kinds=FLAT))),
    SuiteSet("azure_arm",
             "Azure Kinect (time of flight, 1280 x 720, 16:9) 0.6-1.2 m: clusters, towers and scattered objects with "
             "a robot arm, a keyboard, a board and paper in view",
             _spec(3008, "azure_kinect", HD, (4, 10),
                   SceneOptions(arrangements=("cluster", "tower", "scatter"),
                                distractors=("arm", "keyboard", "board", "paper"), distance_range=(0.6, 1.2),
                                elevation_deg=(30, 70), flat_kinds=FLAT))),
    SuiteSet("d435_8bit",
             "RealSense D435 0.6-1.1 m with its depth kept in 8 bits: 5 mm steps, nothing beyond 1.275 m",
             _spec(3009, "realsense", VGA, (4, 12),
                   SceneOptions(distance_range=(0.6, 1.1), flat_kinds=FLAT), SensorOptions(**EIGHT_BIT))),
    SuiteSet("kinect_dropout",
             "Kinect v1 0.8-1.2 m with 1-3 missing bands of rows or columns, 2-6 large holes and a 1.4 m range "
             "cut-off",
             _spec(3010, "kinect", VGA, (4, 12),
                   SceneOptions(distance_range=(0.8, 1.2), elevation_deg=(25, 65), flat_kinds=FLAT),
                   SensorOptions(missing_bands=(1, 3), holes=(2, 6), max_range=1.4))),
)


def select_sets(names: Optional[Sequence[str]] = None, suite: Sequence[SuiteSet] = SUITE) -> List[SuiteSet]:
    """The sets named ``names`` (None or empty: all), in the suite's order; UserInputError
    naming an unknown one."""
    if not names:
        return list(suite)
    known = {s.name: s for s in suite}
    bad = [n for n in names if n not in known]
    if bad:
        raise UserInputError(f"unknown suite set {bad[0]!r}; the sets are {', '.join(known)}")
    wanted = set(names)
    return [s for s in suite if s.name in wanted]


def ensure_suite(sets: Optional[Sequence[SuiteSet]] = None, *, root: Optional[str] = None, progress: bool = True,
                 num_workers: int = 1) -> List[Tuple[SuiteSet, str]]:
    """(set, cache folder) of each set (default: the whole suite), generating those not cached
    yet (``num_workers`` processes each; the output does not depend on it)."""
    return [(s, ensure_cached(s.spec, root=root, progress=progress, num_workers=num_workers))
            for s in (SUITE if sets is None else sets)]
