"""check_dataset.py and make_synthetic_tabletop.py on bad arguments and bad datasets: exit
status 2 and one line naming the file, entry or value (a bad sample: listed as BAD, exit 1),
and nothing written outside --out. All cases run as command lines in one subprocess."""
import json
import re
import shutil
from pathlib import Path

import pytest

from msm_plugin.scenegen import generate_dataset
from helpers.cli_batch import one_line, run_batch

ROOT = Path(__file__).resolve().parents[2]
CHECK, MAKE = (str(ROOT / "tools" / n) for n in ("check_dataset.py", "make_synthetic_tabletop.py"))
SMALL = ["--scenes", "1", "--height", "16", "--width", "16"]


def _coco_root(base: Path, name: str, edit) -> str:
    """A UOAIS-Sim layout root holding a generated one-image COCO set, its JSON changed by ``edit``."""
    root = base / name
    shutil.copytree(base / "coco", root / "UOAIS-Sim")
    src = root / "UOAIS-Sim" / "annotations" / "coco_anns_synthetic_train.json"
    data = json.loads(src.read_text())
    edit(data, root)
    (src.parent / "coco_anns_uoais_sim_train.json").write_text(json.dumps(data))
    return str(root)


def _tod_root(base: Path, name: str, edit) -> str:
    root = base / name
    shutil.copytree(base / "tod", root / "tabletop")
    edit(next((root / "tabletop" / "training_set").iterdir()))
    return str(root)


def _polygon(data, polygon):
    data["annotations"][0]["segmentation"] = [polygon]


def _escape(data, root):
    data["images"][0]["file_name"] = "../outside.png"
    shutil.copy(root / "UOAIS-Sim" / "train" / "color" / "000000.png", root / "outside.png")


def _description(scene: Path, drop=None, **values):
    path = scene / "scene_description.txt"
    desc = json.loads(path.read_text())
    desc["camera_intrinsics"].update(values)
    desc["camera_intrinsics"].pop(drop, None)
    path.write_text(json.dumps(desc))


def _truncate(scene: Path):
    jpeg = scene / "rgb_00002.jpeg"
    jpeg.write_bytes(jpeg.read_bytes()[:-200])


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    work = tmp_path_factory.mktemp("dataset_cli")
    generate_dataset(str(work / "coco"), fmt="coco", num_scenes=1, seed=1, height=24, width=32)
    generate_dataset(str(work / "tod"), fmt="tod", num_scenes=1, seed=1, height=24, width=32)
    (work / "a_file").write_text("x")
    roots = {
        "escape": _coco_root(work, "escape", _escape),
        "nan": _coco_root(work, "nan", lambda d, r: _polygon(d, [1, 1, 20, 1, float("nan"), 20])),
        "huge": _coco_root(work, "huge", lambda d, r: _polygon(d, [1, 1, 1e12, 1, 20, 20])),
        "odd": _coco_root(work, "odd", lambda d, r: _polygon(d, [1, 1, 20, 1, 20, 20, 1])),
        "dup": _coco_root(work, "dup", lambda d, r: d["images"].append({**d["images"][0]})),
        "orphan": _coco_root(work, "orphan", lambda d, r: d["annotations"][1].update(image_id=7)),
        "noimageid": _coco_root(work, "noimageid", lambda d, r: d["annotations"][2].pop("image_id")),
        "noheight": _tod_root(work, "noheight", lambda s: _description(s, drop="height")),
        "fxabc": _tod_root(work, "fxabc", lambda s: _description(s, fx="abc")),
        "truncated": _tod_root(work, "truncated", _truncate),
    }
    cases = {
        "limit": [CHECK, "ocid", "--limit", "-1"],
        "max_instances": [CHECK, "ocid", "--max-instances", "-1"],
        "escape": [CHECK, "uoais_sim_train", "--root", roots["escape"]],
        "escape_allowed": [CHECK, "uoais_sim_train", "--root", roots["escape"], "--allow-outside-root"],
        "nan": [CHECK, "uoais_sim_train", "--root", roots["nan"]],
        "huge": [CHECK, "uoais_sim_train", "--root", roots["huge"]],
        "odd": [CHECK, "uoais_sim_train", "--root", roots["odd"]],
        "dup": [CHECK, "uoais_sim_train", "--root", roots["dup"]],
        "orphan": [CHECK, "uoais_sim_train", "--root", roots["orphan"]],
        "noimageid": [CHECK, "uoais_sim_train", "--root", roots["noimageid"]],
        "noheight": [CHECK, "tabletop_train", "--root", roots["noheight"]],
        "fxabc": [CHECK, "tabletop_train", "--root", roots["fxabc"]],
        "truncated": [CHECK, "tabletop_train", "--root", roots["truncated"]],
        "root_file": [CHECK, "synthetic_tabletop_train", "--root", str(work / "a_file")],
        "split": [MAKE, "--out", str(work / "made" / "a" / "b"), "--format", "coco", "--split", "../../escaped", *SMALL],
        "out_file": [MAKE, "--out", str(work / "a_file"), "--format", "tod", *SMALL],
        "out_below_file": [MAKE, "--out", str(work / "a_file" / "sub"), "--format", "tod", *SMALL],
        "objects": [MAKE, "--out", str(work / "made2"), "--format", "tod", "--objects", "5", "2", *SMALL],
        "fx_negative": [MAKE, "--out", str(work / "made3"), "--format", "tod", "--fx", "-50", *SMALL],
        "fx_zero": [MAKE, "--out", str(work / "made3"), "--format", "tod", "--fx", "0", *SMALL],
        "frames": [MAKE, "--out", str(work / "made4"), "--format", "ocid", "--frames-per-sequence", "0", *SMALL],
        # nothing below may write a file (made5): each is refused before any work
        "seed": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--seed", "-1", *SMALL],
        "huge_size": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--scenes", "1", "--height", "100000",
                 "--width", "100000"],
        "fx_1e9": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--fx", "1e9", *SMALL],
        "focal_1e9": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--focal-scale", "1e9", *SMALL],
        "frames_many": [MAKE, "--out", str(work / "made5"), "--format", "ocid", "--frames-per-sequence", "100000",
                        *SMALL],
        "objects_huge": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--objects", "100000", "100000",
                         *SMALL],
        "objects_raycast": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--objects", "3", "5", *SMALL],
        "objects_physics": [MAKE, "--out", str(work / "made5"), "--format", "tod", "--generator", "pybullet",
                            "--objects", "2000", "2000", *SMALL],
        # honoured: 16 frames (more than a scene's at most 12 objects), then a check of the set
        "frames_16": [MAKE, "--out", str(work / "ocid16" / "OCID-dataset"), "--format", "ocid",
                      "--frames-per-sequence", "16", *SMALL],
        "check_16": [CHECK, "ocid", "--root", str(work / "ocid16")],
    }
    found = run_batch([{"argv": argv} for argv in cases.values()], work)
    return dict(zip(cases, found)), work


@pytest.mark.parametrize("case, prog, expected", [
    ("limit", "check_dataset.py", r"--limit -1 must be >= 0"),
    ("max_instances", "check_dataset.py", r"--max-instances -1 must be >= 0"),
    ("escape", "check_dataset", r"coco_anns_uoais_sim_train\.json': images\[0\] \(id 0\) file_name '\.\./outside\.png' "
                                r"lies outside the image root .*MSM_ALLOW_OUTSIDE_ROOT=1"),
    ("dup", "check_dataset", r"images\[1\] has id 0, as images\[0\] does; image ids must be unique"),
    ("orphan", "check_dataset", r"annotations\[1\] \(id 2\) has image_id 7, which no image has"),
    ("noimageid", "check_dataset", r"annotations\[2\] \(id 3\) lacks 'image_id'"),
    ("noheight", "check_dataset", r"scene_description\.txt': camera_intrinsics lacks 'height'"),
    ("fxabc", "check_dataset", r"scene_description\.txt': camera_intrinsics 'fx' is 'abc', not a number"),
    ("root_file", "check_dataset", r"datasets root '.*a_file' \(\$MSM_DATASETS\): '.*a_file' is a file, not a folder"),
    ("split", "make_synthetic_tabletop", r"coco split '\.\./\.\./escaped' must be a plain name"),
    ("out_file", "make_synthetic_tabletop.py", r"--out '.*a_file' is a file; give a folder"),
    ("out_below_file", "make_synthetic_tabletop", r"cannot create the output folder '.*a_file/sub' \(Not a directory\)"),
    ("objects", "make_synthetic_tabletop.py", r"--objects 5 2: need 1 <= MIN <= MAX"),
    ("fx_negative", "make_synthetic_tabletop", r"camera fx = -50\.0 must be a focal length in pixels, > 0"),
    ("fx_zero", "make_synthetic_tabletop", r"camera fx = 0\.0 must be a focal length in pixels, > 0"),
    ("frames", "make_synthetic_tabletop.py", r"--frames-per-sequence 0 must be >= 1"),
    ("seed", "make_synthetic_tabletop.py", r"--seed -1 must be >= 0"),
    ("huge_size", "make_synthetic_tabletop", r"100000 x 100000 images are 10,000,000,000 pixels, more than the limit of "
                                        r"50,000,000 \(MSM_MAX_IMAGE_PIXELS\)"),
    # the rule check_dataset applies (Camera.check_image), before anything is written
    ("fx_1e9", "make_synthetic_tabletop", r"--fx/--fy/--cx/--cy: camera fx = 1e\+09 gives a 0\.0 degree horizontal "
                                          r"field of view"),
    ("focal_1e9", "make_synthetic_tabletop", r"--focal-scale: camera fx = .* gives a 0\.0 degree"),
    ("frames_many", "make_synthetic_tabletop.py", r"--frames-per-sequence 100000: at most 3600"),
    ("objects_huge", "make_synthetic_tabletop.py", r"--objects 100000 100000: a scene holds at most 20 objects"),
    ("objects_raycast", "make_synthetic_tabletop.py", r"--objects is an option of --generator pybullet; the raycast "
                                                      r"generator draws 1-20 objects per scene"),
    ("objects_physics", "make_synthetic_tabletop.py", r"--objects 2000 2000: a scene holds at most 20 objects"),
])
def test_user_errors_end_in_one_line(results, case, prog, expected):
    line = one_line(results[0][case], prog)
    assert re.search(expected, line), line


@pytest.mark.parametrize("case, expected", [
    ("nan", r"annotation 1 \(id 1\): polygon 0 has a coordinate that is not finite"),
    ("huge", r"annotation 1 \(id 1\): polygon 0 has the point \(1e\+12, 1\), far outside the 32 x 24 image"),
    ("odd", r"annotation 1 \(id 1\): polygon 0 has 7 coordinates"),
    ("truncated", r"rgb_00002\.jpeg' is a truncated JPEG"),
])
def test_bad_samples_are_listed_bad(results, case, expected):
    r = results[0][case]
    assert r["rc"] == 1 and "Traceback" not in r["stderr"], r["stdout"] + r["stderr"]
    assert re.search(r"1 bad", r["stdout"]) and re.search(r"BAD .*" + expected, r["stdout"]), r["stdout"]


def test_paths_outside_the_root_are_read_when_allowed_and_nothing_escapes_out(results):
    found, work = results
    r = found["escape_allowed"]
    assert r["rc"] == 0 and "1 samples, 1 ok, 0 bad" in r["stdout"], r["stdout"] + r["stderr"]
    assert not (work / "made" / "escaped").exists() and not (work / "escaped").exists()
    assert not (work / "made4").exists() or not any((work / "made4").iterdir())
    assert not (work / "made5").exists() or not any((work / "made5").iterdir())


def test_frames_per_sequence_is_honoured_and_the_set_passes_check_dataset(results):
    found, work = results
    assert found["frames_16"]["rc"] == 0, found["frames_16"]["stderr"][-2000:]
    for sub in ("rgb", "depth", "label", "pcd"):
        assert len(list((work / "ocid16").rglob(f"{sub}/result_*"))) == 16, sub
    r = found["check_16"]
    assert r["rc"] == 0 and "16 samples, 16 ok, 0 bad" in r["stdout"], r["stdout"] + r["stderr"]
