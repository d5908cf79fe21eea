#!/usr/bin/env python
"""Validate every sample of a registered dataset: readable files, matching sizes, uint16 depth,
labels (at most --max-instances object ids each). Prints a summary and exits 1 if any sample
is bad, 2 on an error (no sample at all, an unreadable index file; --debug for the traceback).

    python tools/check_dataset.py ocid --root /data/datasets
"""
import argparse
import os
import sys
import traceback
from collections import Counter

import numpy as np
from tqdm import tqdm

import msm_plugin.scenegen  # noqa: F401  (registers the synthetic set names)
from msm_plugin.data import DatasetCatalog, RGBDDatasetMapper, get_dataset_dicts, register_all_builtin
from msm_plugin.data.datasets.coco import OUTSIDE_ROOT_ENV
from msm_plugin.utils.errors import UserFacingError, UserInputError, report_user_errors


def check(name: str, limit: int = 0, *, max_instances: int = 255, debug: bool = False) -> int:
    dicts = get_dataset_dicts(name)  # none at all: UserInputError naming the folder, as in training
    if limit:
        dicts = dicts[:limit]
    mapper = RGBDDatasetMapper(is_train=False, max_instances=max_instances)
    bad, counts, missing_depth = [], Counter(), []
    for d in tqdm(dicts, desc=f"checking {name}"):
        try:
            out = mapper(d)
        except Exception as e:  # report every bad sample, not just the first
            if debug:
                traceback.print_exc()
            bad.append((d.get("file_name"), f"{type(e).__name__}: {e}"))
            continue
        counts[int(out["instances"]["masks"].shape[0])] += 1
        missing_depth.append(float((out["xyz"][2] <= 0).float().mean()))
    ok = len(dicts) - len(bad)
    print(f"\n{name}: {len(dicts)} samples, {ok} ok, {len(bad)} bad")
    if ok:
        inst = np.array(list(counts.elements()))
        print(f"objects per image: min {inst.min()}, mean {inst.mean():.2f}, max {inst.max()}; "
              f"images without objects: {counts[0]}; missing depth: mean {100 * np.mean(missing_depth):.1f}%")
    for f, err in bad[:20]:
        print(f"  BAD {f}: {err}")
    if len(bad) > 20:
        print(f"  ... and {len(bad) - 20} more")
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="a registered dataset name, e.g. tabletop_train, ocid, osd")
    p.add_argument("--root", help="datasets root (default $MSM_DATASETS or ./datasets)")
    p.add_argument("--limit", type=int, default=0, help="check only the first N samples")
    p.add_argument("--max-instances", type=int, default=255,
                   help="flag label maps with more object ids than this (label noise; 0: no limit)")
    p.add_argument("--allow-outside-root", action="store_true",
                   help="COCO sets: accept image paths outside the image root (absolute or with ..); "
                        "the same as MSM_ALLOW_OUTSIDE_ROOT=1")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    a = p.parse_args(argv)
    if a.limit < 0:
        p.error(f"--limit {a.limit} must be >= 0 (0: every sample)")
    if a.max_instances < 0:
        p.error(f"--max-instances {a.max_instances} must be >= 0 (0: no limit)")
    if a.allow_outside_root:
        os.environ[OUTSIDE_ROOT_ENV] = "1"
    if a.root:
        os.environ["MSM_DATASETS"] = a.root
        register_all_builtin(a.root)
    if a.name not in DatasetCatalog:
        p.error(f"unknown dataset {a.name!r}; registered: {', '.join(DatasetCatalog.list())}")
    with report_user_errors("check_dataset", debug=a.debug):
        try:
            return check(a.name, a.limit, max_instances=a.max_instances, debug=a.debug)
        except (OSError, ValueError) as e:  # a loader's unreadable index file: its message names the file
            if isinstance(e, (UserFacingError, FileNotFoundError)):
                raise
            raise UserInputError(str(e)) from e


if __name__ == "__main__":
    sys.exit(main())
