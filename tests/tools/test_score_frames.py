"""tools/score_frames.py: segment and score a folder of labelled frames with the baseline and a
model, side by side; its outputs, its hand-checkable numbers and its errors."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers.box_scene import CAMERA, make_scene
from helpers.shared_data import FRAMES, ROOT, load_file_module

SCORE = ROOT / "tools" / "score_frames.py"


@pytest.fixture(scope="module")
def sf():
    return load_file_module(SCORE, "score_frames_tool")


def _write_frame(folder: Path, stem: str, xyz: np.ndarray, label=None):
    depth_mm = np.round(xyz[..., 2] * 1000).astype(np.uint16)
    gray = (255 * np.clip(1.5 - xyz[..., 2], 0, 1)).astype(np.uint8)
    cv2.imwrite(str(folder / f"{stem}-color.png"), cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(folder / f"{stem}-depth.png"), depth_mm)
    if label is not None:
        cv2.imwrite(str(folder / f"{stem}-label.png"), label.astype(np.uint16))


def _squares(h=60, w=80):
    """Two equal 10 x 10 squares, apart and off the border: ids 1 and 2."""
    lab = np.zeros((h, w), np.int64)
    lab[20:30, 15:25] = 1
    lab[20:30, 50:60] = 2
    return lab


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """000001: the box scene with its labels; 000002: the same, unlabelled; 000003: a flat
    wall 0.8 m ahead labelled with two equal squares (nothing stands out of it)."""
    d = tmp_path_factory.mktemp("frames")
    scene = make_scene(floor_drop=0.7, noise=0.001)
    _write_frame(d, "000001", scene.xyz, scene.label)
    _write_frame(d, "000002", scene.xyz)
    h, w = scene.label.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = np.full((h, w), 0.8)
    wall = np.stack([(u - CAMERA["cx"]) * z / CAMERA["fx"], (v - CAMERA["cy"]) * z / CAMERA["fy"], z], -1)
    _write_frame(d, "000003", wall.astype(np.float32), _squares(h, w))
    (d / "camera_params.json").write_text(json.dumps(
        {"fx": CAMERA["fx"], "fy": CAMERA["fy"], "x_offset": CAMERA["cx"], "y_offset": CAMERA["cy"]}))
    return d


def test_scores_of_hand_made_predictions(sf, folder, tmp_path, monkeypatch):
    """A stand-in model: the ground truth on 000001, one of the two equal squares on 000003."""
    gt1 = cv2.imread(str(folder / "000001-label.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
    one = _squares(*gt1.shape)
    one[one == 2] = 0
    predictions = {"000001": gt1 * 7, "000002": gt1, "000003": one}  # ids need not be the ground truth's
    from msm_plugin.inference import Prediction

    class StandIn:  # a Predictor without refinement
        input_size = table_refiner = model = None

        def __init__(self, *args, **kwargs):
            pass

        def __call__(self, frame):
            lab = predictions[frame.name]
            return Prediction(label_map=lab, scores={i: 0.9 for i in range(1, 20)},
                              confidence=np.zeros(lab.shape, np.float32), masks=lab[None] > 0, model_label_map=lab)

    monkeypatch.setattr(sf, "Predictor", StandIn)
    out = tmp_path / "out"
    assert sf.main(["--input-dir", str(folder), "--output", str(out), "--table-filter", "--no-table-refine"]) == 0
    report = json.loads((out / "scores.json").read_text())
    assert report["methods"] == ["baseline", "model", "model+table"]
    assert report["unlabelled"] == ["000002"]
    frames = {f["name"]: f for f in report["frames"]}
    assert frames["000002"]["scores"] == {} and not frames["000002"]["labelled"]
    exact = frames["000001"]["scores"]["model"]
    assert all(exact[k] == 1.0 for k in ("overlap_f", "boundary_f", "percent_75", "miou"))
    # the boxes stand on the table: the filter keeps them
    assert frames["000001"]["scores"]["model+table"]["overlap_f"] == 1.0
    assert frames["000001"]["scores"]["baseline"]["overlap_f"] > 0.9
    # one of two equal objects found exactly: P 1, R 1/2, F 2/3 (overlap and boundary), %75 1/2;
    # mIoU is over the matched pair only: 1
    half = frames["000003"]["scores"]["model"]
    expected = {"overlap_p": 1, "overlap_r": 0.5, "overlap_f": 2 / 3, "boundary_p": 1, "boundary_r": 0.5,
                "boundary_f": 2 / 3, "percent_75": 0.5, "miou": 1}
    for key, value in expected.items():
        assert half[key] == pytest.approx(value, rel=1e-9), key
    # on a flat wall nothing stands above the plane: the filter drops the square, the baseline finds nothing
    assert frames["000003"]["scores"]["model+table"]["n_pred"] == 0
    assert frames["000003"]["scores"]["baseline"]["overlap_f"] == 0.0
    mean = report["mean"]["model"]
    assert mean["n_frames"] == 2 and mean["overlap_f"] == pytest.approx((1 + 2 / 3) / 2, rel=1e-9)
    rows = (out / "scores.csv").read_text().splitlines()
    assert rows[0].startswith("frame,method,overlap_p") and len(rows) == 1 + 2 * 3 + 3
    for stem in ("000001", "000002", "000003"):
        overlay = cv2.imread(str(out / "overlays" / f"{stem}.png"))
        panels = 5 if stem != "000002" else 4  # image | ground truth | three methods
        assert overlay.shape[0] == gt1.shape[0] and overlay.shape[1] == panels * gt1.shape[1] + 2 * (panels - 1)
        saved = cv2.imread(str(out / "labels" / f"{stem}-model.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(saved, predictions[stem])
    assert not list(out.rglob("*.tmp-*"))


def test_errors_are_clear_and_exit_2(sf, folder, tmp_path, capsys):
    assert sf.main(["--input-dir", str(tmp_path / "none"), "--output", str(tmp_path / "o")]) == 2
    assert "input folder not found" in capsys.readouterr().err
    assert sf.main(["--input-dir", str(folder), "--output", str(tmp_path / "o"), "--methods", "baseline,ucn"]) == 2
    assert "unknown ['ucn']" in capsys.readouterr().err
    assert sf.main(["--input-dir", str(folder), "--output", str(tmp_path / "o"), "--methods", "baseline",
                    "--table-filter"]) == 2
    assert "add 'model'" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    scene = make_scene()
    _write_frame(bad, "000001", scene.xyz, scene.label[:50])
    assert sf.main(["--input-dir", str(bad), "--output", str(tmp_path / "o"), "--methods", "baseline"]) == 2
    assert "camera file not found" in capsys.readouterr().err
    (bad / "camera_params.json").write_text(json.dumps({"fx": 1.0, "fy": 1.0, "x_offset": 0.0}))
    assert sf.main(["--input-dir", str(bad), "--output", str(tmp_path / "o"), "--methods", "baseline"]) == 2
    assert "lack 'y_offset' or 'cy'" in capsys.readouterr().err
    (bad / "camera_params.json").write_text(json.dumps(CAMERA))
    assert sf.main(["--input-dir", str(bad), "--output", str(tmp_path / "o"), "--methods", "baseline"]) == 2
    err = capsys.readouterr().err
    assert "000001-label.png" in err and "160x50" in err


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(SCORE), *args], capture_output=True, text=True, env=env, timeout=300)


def test_cli_baseline_only(folder, tmp_path):
    out = tmp_path / "out"
    proc = _cli("--input-dir", str(folder), "--output", str(out), "--methods", "baseline", "--overlay-width", "40")
    assert proc.returncode == 0, proc.stderr
    assert "not scored (no label): 000002" in proc.stdout and "mean (2)" in proc.stdout
    assert {p.name for p in out.iterdir()} == {"scores.json", "scores.csv", "overlays", "labels"}
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["000001.png", "000002.png", "000003.png"]
    assert cv2.imread(str(out / "overlays" / "000002.png")).shape[1] == 2 * 40 + 2


def test_cli_with_the_default_model_at_a_tiny_size(folder, tmp_path):
    from msm_plugin.model_zoo import DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS

    if not all(os.path.isfile(f) for f in (DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS)):
        pytest.skip("no shipped model in msm_plugin/model_zoo")
    out = tmp_path / "out"
    proc = _cli("--input-dir", str(folder), "--output", str(out), "--table-filter", "--input-size", "32", "32")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "scores.json").read_text())
    assert report["settings"]["model"]["input_size"] == [32, 32]
    for frame in report["frames"]:
        if frame["labelled"]:
            assert set(frame["scores"]) == {"baseline", "model", "model+zoom-in", "model+edges", "model+refine",
                                            "model+table"}
            # filtering only removes masks
            assert frame["scores"]["model+table"]["n_pred"] <= frame["scores"]["model"]["n_pred"]


def test_each_test_time_stage_is_scored_as_msm_segment_runs_it(sf, folder, tmp_path):
    """model (the first stage), model+zoom-in, model+edges (= the Predictor with the table
    refiner off, what msm-segment --no-table-refine writes) and model+refine (msm-segment)."""
    from helpers.tiny_model import save_tiny_model

    from msm_plugin.config import LazyConfig
    from msm_plugin.data.frame import find_frames, load_frame
    from msm_plugin.inference import Predictor

    config, weights = save_tiny_model(tmp_path, edges=True)
    zoom = LazyConfig.load(config)
    zoom.model.input_size = [32, 32]
    zoom.model.table_refiner = zoom.model.edge_refiner = zoom.model.final_edge_refiner = None
    LazyConfig.save(zoom, str(tmp_path / "zoom.yaml"))
    stages = dict(zoom_in_config_file=str(tmp_path / "zoom.yaml"), zoom_in_weights=weights)
    out = tmp_path / "out"
    assert sf.main(["--input-dir", str(folder), "--output", str(out), "--config-file", config, "--weights", weights,
                    "--zoom-in-config-file", stages["zoom_in_config_file"], "--zoom-in-weights", weights]) == 0
    report = json.loads((out / "scores.json").read_text())
    assert report["methods"] == ["baseline", "model", "model+zoom-in", "model+edges", "model+refine"]
    camera = sf.read_camera(str(folder / "camera_params.json"))
    job = next(j for j in find_frames(str(folder)) if "000001" in j["color"])
    frame = load_frame(camera=camera, **job)
    full = Predictor(config, weights, **stages)(frame)
    no_table = Predictor(config, weights, table_refine=False, **stages)(frame)
    for method, expected in (("model", full.model_label_map), ("model+zoom-in", full.stage_label_maps["model"]),
                             ("model+edges", no_table.label_map), ("model+refine", full.label_map)):
        saved = cv2.imread(str(out / "labels" / f"000001-{method}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(saved, expected, err_msg=method)
    assert sf.main(["--input-dir", str(folder), "--output", str(out), "--config-file", config, "--weights", weights,
                    "--zoom-in-weights", weights]) == 2  # one without the other


def test_baseline_on_the_labelled_real_frame(sf):
    if not (FRAMES / "000000-label.png").is_file():
        pytest.skip(f"{FRAMES} is absent")
    from msm_plugin.baselines import PlaneComponents
    from msm_plugin.data.io import read_label
    from msm_plugin.evaluation import uois_metrics

    frame = sf.load_frame(color=str(FRAMES / "000000-color.png"), depth=str(FRAMES / "000000-depth.png"),
                          camera=sf.read_camera(str(FRAMES / "camera_params.json")))
    scores = uois_metrics(PlaneComponents()(frame.xyz), read_label(str(FRAMES / "000000-label.png")))
    assert scores["n_pred"] >= 5 and scores["overlap_f"] > 0.5 and scores["boundary_f"] > 0.3


def test_a_tabletop_layout_is_scored_with_each_scenes_camera(sf, tmp_path):
    from msm_plugin.baselines import PlaneComponents
    from msm_plugin.data.datasets.tabletop import load_tabletop
    from msm_plugin.data.frame import read_rgbd_frame
    from msm_plugin.data.io import read_label
    from msm_plugin.scenegen import generate_dataset
    from msm_plugin.evaluation import uois_metrics

    root = tmp_path / "tod"
    generate_dataset(str(root), fmt="tod", num_scenes=2, seed=3, height=60, width=80)
    records = load_tabletop(str(root), split="train")
    out = tmp_path / "out"
    assert sf.main(["--tabletop", str(root), "--output", str(out), "--methods", "baseline"]) == 0
    report = json.loads((out / "scores.json").read_text())
    assert len(report["frames"]) == len(records) and all(f["labelled"] for f in report["frames"])
    # the numbers of the baseline on each view, with the table label as background
    r = records[-1]
    _, xyz = read_rgbd_frame(color=r["file_name"], depth=r["depth_file_name"], camera=r["camera"])
    gt = read_label(r["label_file_name"])
    gt[np.isin(gt, [0, *r["background_labels"]])] = 0
    expected = uois_metrics(PlaneComponents()(xyz), gt)
    got = report["frames"][-1]["scores"]["baseline"]
    assert got["n_gt"] == expected["n_gt"] > 0
    assert abs(got["overlap_f"] - expected["overlap_f"]) < 1e-9
    proc = _cli("--tabletop", str(root), "--input-dir", str(root), "--output", str(out))
    assert proc.returncode == 2 and "not allowed with argument" in proc.stderr


def test_the_mean_over_frames_is_the_mean_not_the_median(sf, tmp_path, monkeypatch):
    """Three labelled frames scored overlap F 1, 2/3 and 0: the mean is 5/9, the median 2/3."""
    from msm_plugin.inference import Prediction

    d = tmp_path / "frames"
    d.mkdir()
    gt = _squares()
    xyz = np.zeros(gt.shape + (3,), np.float32)
    xyz[..., 2] = 0.8
    for stem in ("000001", "000002", "000003"):
        _write_frame(d, stem, xyz, gt)
    one = gt.copy()
    one[one == 2] = 0
    predictions = {"000001": gt, "000002": one, "000003": np.zeros_like(gt)}

    class StandIn:
        input_size = table_refiner = model = None

        def __init__(self, *args, **kwargs):
            pass

        def __call__(self, frame):
            lab = predictions[frame.name]
            return Prediction(label_map=lab, scores={1: 0.9, 2: 0.9}, confidence=np.zeros(lab.shape, np.float32),
                              masks=lab[None] > 0, model_label_map=lab)

    monkeypatch.setattr(sf, "Predictor", StandIn)
    out = tmp_path / "out"
    assert sf.main(["--input-dir", str(d), "--output", str(out), "--methods", "model", "--camera",
                    str(_camera_file(tmp_path))]) == 0
    report = json.loads((out / "scores.json").read_text())
    per_frame = [f["scores"]["model"]["overlap_f"] for f in report["frames"]]
    assert per_frame == pytest.approx([1.0, 2 / 3, 0.0])
    mean = report["mean"]["model"]
    assert mean["n_frames"] == 3 and mean["overlap_f"] == pytest.approx(5 / 9, rel=1e-9)
    assert mean["overlap_f"] != pytest.approx(float(np.median(per_frame)))


def _camera_file(folder: Path) -> Path:
    path = folder / "camera_params.json"
    path.write_text(json.dumps({"fx": CAMERA["fx"], "fy": CAMERA["fy"], "x_offset": 40.0, "y_offset": 30.0}))
    return path


def _tiny_suite():
    """Two raycast sets of one scene at 48 x 64 (the suite's plumbing, without pybullet)."""
    from msm_plugin.scenegen import SyntheticSetSpec
    from msm_plugin.scenegen.suite import SuiteSet

    return [SuiteSet("tiny_a", "one scene, two views", SyntheticSetSpec(num_scenes=1, split="test", seed=5, height=48,
                                                                       width=64), views=(2, 3)),
            SuiteSet("tiny_b", "one scene, one view", SyntheticSetSpec(num_scenes=1, split="test", seed=6, height=48,
                                                                      width=64), views=(4,))]


def test_the_suite_is_scored_per_set_and_stage_with_the_frames(sf, folder, tmp_path, monkeypatch, capsys):
    """--suite: every set's views and the --input-dir folder, a table per set and the summary
    (JSON + markdown), per-view scores per set, and an overlay of each set's worst view."""
    from msm_plugin.scenegen.suite import select_sets

    tiny = _tiny_suite()
    monkeypatch.setattr(sf, "select_sets", lambda names=None: select_sets(names, suite=tiny))
    out = tmp_path / "out"
    argv = ["--suite", "--input-dir", str(folder), "--output", str(out), "--methods", "baseline",
            "--root", str(tmp_path / "datasets"), "--overlay-width", "40"]
    assert sf.main(argv) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "suite.json").read_text())
    assert [e["name"] for e in report["sets"]] == ["tiny_a", "tiny_b", "frames"]
    per_set = {e["name"]: e for e in report["sets"]}
    assert [per_set[n]["n_views"] for n in ("tiny_a", "tiny_b", "frames")] == [2, 1, 3]
    assert per_set["frames"]["n_labelled"] == 2  # 000002 has no label
    for name, e in per_set.items():
        views = json.loads((out / name / "scores.json").read_text())
        assert len(views["frames"]) == e["n_views"] and (out / name / "scores.csv").is_file()
        # the set's mean is the mean over its labelled views; the worst view is the lowest
        fs = [f["scores"]["baseline"]["overlap_f"] for f in views["frames"] if f["labelled"]]
        assert e["mean"]["baseline"]["overlap_f"] == pytest.approx(np.mean(fs))
        assert e["worst"]["overlap_f"] == pytest.approx(min(fs))
        assert cv2.imread(str(out / "worst" / f"{name}.png")).shape[1] == 3 * 40 + 2 * 2  # image | truth | baseline
    # the mean over the suite's sets leaves the frames folder out, each set counting once
    expected = np.mean([per_set[n]["mean"]["baseline"]["boundary_f"] for n in ("tiny_a", "tiny_b")])
    assert report["mean_over_sets"]["baseline"]["boundary_f"] == pytest.approx(expected)
    md = (out / "suite.md").read_text()
    for name in ("tiny_a", "tiny_b", "frames"):
        assert f"| {name} |" in md and f"### {name}" in md and f"| {name} |" in printed
    assert "mean over the 2 suite sets" in md and "| baseline |" in md
    # a second run reuses the cached sets: the same scores
    assert sf.main(argv + ["--sets", "tiny_b"]) == 0
    again = json.loads((out / "suite.json").read_text())
    assert [e["name"] for e in again["sets"]] == ["tiny_b", "frames"]
    assert again["sets"][0]["mean"] == per_set["tiny_b"]["mean"]


def test_suite_errors_are_one_line_and_exit_2(sf, folder, tmp_path, monkeypatch, capsys):
    from msm_plugin.scenegen.suite import select_sets

    tiny = _tiny_suite()
    monkeypatch.setattr(sf, "select_sets", lambda names=None: select_sets(names, suite=tiny))
    out = str(tmp_path / "out")
    assert sf.main(["--suite", "--sets", "tiny_a,nope", "--output", out, "--root", str(tmp_path)]) == 2
    assert "unknown suite set 'nope'; the sets are tiny_a, tiny_b" in capsys.readouterr().err
    for argv, message in ((["--suite", "--tabletop", str(tmp_path)], "not --tabletop"),
                          (["--sets", "tiny_a", "--input-dir", str(folder)], "--sets is an option of --suite"),
                          ([], "one of the arguments --input-dir --tabletop --suite is required"),
                          (["--suite", "--workers", "0"], "--workers must be >= 1")):
        with pytest.raises(SystemExit) as e:
            sf.main(argv + ["--output", out])
        assert e.value.code == 2 and message in capsys.readouterr().err
