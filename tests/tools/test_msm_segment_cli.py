"""msm-segment and score_frames.py on inputs that used to give a traceback or a silently wrong
result: each ends in exit status 2 and one line naming the file, flag or value. The cases run
as command lines, batched in one subprocess (helpers/cli_batch.py). Then a real msm-segment
process interrupted by SIGINT and SIGTERM while it rewrites an output folder: every frame's
four files are all of the old run or all of the new one."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from helpers.cli_batch import one_line, run_batch
from helpers.cli_env import cli_env
from helpers.hard_kill import write_killed_after_renames
from helpers.tiny_model import save_tiny_model

from msm_plugin.data import write_pcd

ROOT = Path(__file__).resolve().parents[2]
SEGMENT, SCORE = ROOT / "msm_plugin" / "cli" / "segment.py", ROOT / "tools" / "score_frames.py"
H, W = 48, 64
CAM = {"fx": 60.0, "fy": 60.0, "x_offset": W / 2, "y_offset": H / 2}


def _depth_mm(seed=0):
    return (800 + 50 * np.random.default_rng(seed).random((H, W))).astype(np.uint16)


def _color():
    return np.full((H, W, 3), 128, np.uint8)


def _frame_folder(folder: Path, stems=("000001",)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, stem in enumerate(stems):
        cv2.imwrite(str(folder / f"{stem}-color.png"), _color())
        cv2.imwrite(str(folder / f"{stem}-depth.png"), _depth_mm(k))
    (folder / "camera_params.json").write_text(json.dumps(CAM))
    return folder


def _own_weights_config(cfg: str, weights: str, work: Path) -> Path:
    """The tiny config with its MSMFormer wrapped in ``with_weights`` naming a checkpoint of its
    own (the layout of the shipped pipeline's YAML)."""
    from msm_plugin.config import LazyConfig

    state = torch.load(weights, weights_only=True)["model"]
    if all(k.startswith("model.") for k in state):  # the wrapper's names: the network's are below "model."
        state = {k[len("model."):]: v for k, v in state.items()}
    torch.save({"model": state}, work / "inner.pth")
    own = LazyConfig.load(cfg)
    own.model.model = {"_target_": "msm_plugin.checkpoint.pretrained.with_weights", "model": own.model.model,
                       "weights": str(work / "inner.pth")}
    LazyConfig.save(own, str(work / "own.yaml"))
    return work / "own.yaml"


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """(name -> result, work folder) for every case, run in one subprocess."""
    work = tmp_path_factory.mktemp("segment_cli")
    frames = _frame_folder(work / "frames")
    color, depth = frames / "000001-color.png", frames / "000001-depth.png"
    (work / "cam_mm.json").write_text(json.dumps({"fx": 1.93, "fy": 1.93, "x_offset": 32, "y_offset": 24}))
    (work / "cam_norm.json").write_text(json.dumps({"fx": 0.905, "fy": 1.2, "x_offset": 0.5, "y_offset": 0.5}))
    (work / "cam_broken.json").write_text("{broken")
    sparse = np.zeros((H, W), np.uint16)
    sparse[10, 10] = 800
    cv2.imwrite(str(work / "sparse-depth.png"), sparse)
    rng = np.random.default_rng(0)
    write_pcd(str(work / "column.pcd"), (rng.random((H * W, 1, 3)) + 0.5).astype(np.float32),
              np.zeros((H * W, 1, 3), np.uint8))
    write_pcd(str(work / "cloud.pcd"), (rng.random((H, W, 3)) + 0.5).astype(np.float32), _color())
    for sub in ("rgb", "depth"):
        (work / "collide" / sub).mkdir(parents=True)
    for name in ("scene.png", "scene_rgb.png"):
        cv2.imwrite(str(work / "collide" / "rgb" / name), _color())
        cv2.imwrite(str(work / "collide" / "depth" / name), _depth_mm())
    (work / "collide" / "camera_params.json").write_text(json.dumps(CAM))
    ok, jpeg = cv2.imencode(".jpg", np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8))
    (work / "cut-color.jpg").write_bytes(jpeg.tobytes()[: len(jpeg) // 2])  # a copy cut short
    cfg, weights = save_tiny_model(work)
    state = torch.load(weights, weights_only=True)
    key = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][key] = torch.full_like(state["model"][key], float("nan"))
    torch.save(state, work / "diverged.pth")
    (work / "a_file").write_text("x")
    own = _own_weights_config(cfg, weights, work)

    out = ["--output", work / "out"]
    pair = ["--color", color, "--depth", depth]
    cases = {
        "size_0": [SEGMENT, *pair, *out, "--input-size", "0", "0"],
        "size_neg": [SEGMENT, *pair, *out, "--input-size", "-4", "8"],
        "size_1": [SEGMENT, *pair, *out, "--input-size", "1", "1"],
        "nan_threshold": [SEGMENT, *pair, *out, "--score-threshold", "nan"],
        "mm": [SEGMENT, *pair, *out, "--camera", work / "cam_mm.json"],
        "normalised": [SEGMENT, *pair, *out, "--fx", "0.905", "--fy", "0.905", "--cx", "0.5", "--cy", "0.5"],
        "sparse": [SEGMENT, "--color", color, "--depth", work / "sparse-depth.png", *out],
        "column": [SEGMENT, "--pcd", work / "column.pcd", *out],
        "pcd_and_depth": [SEGMENT, "--pcd", work / "cloud.pcd", "--depth", depth, *out],
        "pcd_and_camera": [SEGMENT, "--pcd", work / "cloud.pcd", "--camera", work / "cam_mm.json", *out],
        "camera_and_fx": [SEGMENT, *pair, *out, "--camera", work / "cam_broken.json", "--fx", "60", "--fy", "60",
                          "--cx", "32", "--cy", "24"],
        "collide": [SEGMENT, "--input-dir", work / "collide", *out],
        "nan_weights": [SEGMENT, "--config-file", cfg, "--weights", work / "diverged.pth", *pair, *out],
        "jpeg": [SEGMENT, "--color", work / "cut-color.jpg", "--depth", depth, "--camera",
                 frames / "camera_params.json", "--output", work / "out_jpeg"],
        "overlay_width": [SCORE, "--input-dir", frames, "--output", work / "scores", "--overlay-width", "-5",
                          "--methods", "baseline"],
        "score_output_file": [SCORE, "--input-dir", frames, "--output", work / "a_file", "--methods", "baseline"],
        "score_size": [SCORE, "--input-dir", frames, "--output", work / "scores", "--input-size", "1", "1"],
        "no_weights": [SEGMENT, "--config-file", cfg, *pair, *out],
        # a config whose network names its weights (as an exported pipeline does) needs no --weights
        "own_weights": [SEGMENT, "--config-file", own, *pair, "--output", work / "out_own"],
        "score_own": [SCORE, "--input-dir", frames, "--output", work / "scores_own", "--config-file", own,
                      "--methods", "model"],
    }
    found = run_batch([{"argv": a} for a in cases.values()], work)
    return dict(zip(cases, found)), work


@pytest.mark.parametrize(
    "case, expected",
    [
        ("size_0", r"--input-size 0 0: give the model's input height and width in pixels, each between 32 and 4096"),
        ("size_neg", r"--input-size -4 8: .* each between 32 and 4096"),
        ("size_1", r"--input-size 1 1: .* each between 32 and 4096"),
        ("nan_threshold", r"--score-threshold nan: must be a finite number"),
        ("mm", r"000001-depth\.png: camera fx = 1\.93 gives a 173\.1 degree horizontal field of view for the 64x48 "
               r"frame, outside the plausible 1-150; fx must be in pixels"),
        ("normalised", r"000001-depth\.png: camera fx = 0\.905 gives a 17\d\.\d degree horizontal field of view"),
        ("sparse", r"sparse-depth\.png' has valid depth at only 1 of 3072 pixels .*--allow-missing-depth"),
        ("column", r"column\.pcd: not an organised point cloud of an image \(WIDTH 1 x HEIGHT 3072\)"),
        ("pcd_and_depth", r"give --pcd .*cloud\.pcd or --depth .*000001-depth\.png, not both"),
        ("pcd_and_camera", r"--camera: --pcd .*cloud\.pcd holds its own XYZ; drop the intrinsics"),
        ("camera_and_fx", r"give the intrinsics once: --camera .*cam_broken\.json or --fx/--fy/--cx/--cy, not both"),
        ("collide", r"collide: rgb/scene\.png, rgb/scene_rgb\.png would both be written as scene-\*: rename one"),
        ("no_weights", r"the config file '.*cfg\.yaml' needs its weights"),
        ("nan_weights", r"diverged\.pth: 1 tensor\(s\) hold NaN or inf \(e\.g\. .*\): the run that wrote it diverged"),
    ],
)
def test_msm_segment_refuses_in_one_line(results, case, expected):
    found, work = results
    line = one_line(found[case], "msm-segment")
    assert "wrote" not in found[case]["stdout"]
    import re

    assert re.search(expected, line), line
    assert not (work / "out").exists() or not list((work / "out").iterdir())  # nothing written


def test_a_config_naming_its_own_weights_runs_without_weights(results):
    found, work = results
    for case in ("own_weights", "score_own"):
        assert found[case]["rc"] == 0, found[case]["stderr"][-2000:]
    assert (work / "out_own" / "000001-label.png").is_file()
    assert json.loads((work / "scores_own" / "scores.json").read_text())


def test_msm_segment_refuses_a_truncated_jpeg(results):
    found, work = results
    line = one_line(found["jpeg"], "msm-segment")  # the image reader's check (msm_plugin.data.io)
    assert "cut-color.jpg" in line and "truncated JPEG" in line
    assert not (work / "out_jpeg").exists() or not list((work / "out_jpeg").iterdir())


@pytest.mark.parametrize(
    "case, expected",
    [
        ("overlay_width", r"--overlay-width -5: give the width of one overlay panel in pixels, between 16 and 8192"),
        ("score_output_file", r"output folder '.*a_file' is a file; choose another folder"),
        ("score_size", r"--input-size 1 1: .* each between 32 and 4096"),
    ],
)
def test_score_frames_refuses_up_front_in_one_line(results, case, expected):
    import re

    found, work = results
    line = one_line(found[case], "score_frames")
    assert re.search(expected, line), line
    assert not (work / "scores" / "scores.json").exists()


# ------------------------------------------------------------------ interrupted while rewriting outputs
_DRIVER = r"""
import contextlib, io, json, os, shutil, signal, sys
import torch
import msm_plugin.utils.file_io as file_io
from msm_plugin.inference import Predictor
from msm_plugin.cli import segment as segment_cli

frames, work = sys.argv[1], sys.argv[2]


def fake_model(value):
    # every run paints another half of the frame with another confidence: its four files differ
    def model(inputs):
        h, w = inputs[0]["image"].shape[1:]
        label = torch.zeros(h, w, dtype=torch.long)
        label[: h // 2] = 1 if value < 0.5 else 0
        label[h // 2:] = 0 if value < 0.5 else 1
        return [{"label_map": label, "instances": {"scores": torch.tensor([value])},
                 "confidence": torch.full((h, w), value)}]
    return model


def segment(out, value):
    segment_cli._predictor = lambda args: Predictor.from_model(fake_model(value))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = segment_cli.main(["--input-dir", frames, "--output", out])
    return rc, err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else ""


def signal_at(sig, when, count):
    # send `sig` to this process right after the count-th file is staged / renamed
    seen = []
    if when == "stage":
        real = file_io._stage
        def stage(path, write_fn):
            tmp = real(path, write_fn)
            seen.append(path)
            if len(seen) == count:
                os.kill(os.getpid(), sig)
            return tmp
        file_io._stage = stage
        return lambda: setattr(file_io, "_stage", real)
    real = os.replace
    def replace(src, dst):
        real(src, dst)
        if not dst.endswith("journal"):
            seen.append(dst)
            if len(seen) == count:
                os.kill(os.getpid(), sig)
    os.replace = replace
    return lambda: setattr(os, "replace", real)


results = {}
results["old"] = segment(os.path.join(work, "old"), 0.2)
results["new"] = segment(os.path.join(work, "new"), 0.8)
for name, sig, when, count in (("sigint_staging", signal.SIGINT, "stage", 6),
                               ("sigterm_renaming", signal.SIGTERM, "rename", 6)):
    out = os.path.join(work, name)
    shutil.copytree(os.path.join(work, "old"), out)
    undo = signal_at(sig, when, count)  # the 2nd file of the 2nd frame
    try:
        results[name] = segment(out, 0.8)
    finally:
        undo()
    results[name + "_handler_restored"] = signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
with open(os.path.join(work, "results.json"), "w") as f:
    json.dump(results, f)
"""


def _which_run(work: Path, out: str, stem: str) -> str:
    """"old", "new" or "mixed": whose four files frame ``stem`` of ``out`` holds."""
    names = [f"{stem}-{k}" for k in ("label.png", "overlay.png", "confidence.png", "instances.json")]
    got = {n: (work / out / n).read_bytes() for n in names}
    for run in ("old", "new"):
        if all(got[n] == (work / run / n).read_bytes() for n in names):
            return run
    return "mixed"


def test_an_interrupted_rewrite_leaves_every_frame_all_old_or_all_new(tmp_path):
    frames = _frame_folder(tmp_path / "frames", ("000001", "000002", "000003"))
    run = subprocess.run([sys.executable, "-c", _DRIVER, str(frames), str(tmp_path)], capture_output=True, text=True,
                         env=cli_env(), timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["old"][0] == 0 and results["new"][0] == 0
    stems = ("000001", "000002", "000003")
    assert {_which_run(tmp_path, "new", s) for s in stems} == {"new"}  # the two runs' files differ
    assert [_which_run(tmp_path, "old", s) for s in stems] == ["old"] * 3
    # Ctrl-C while frame 2's files are written or renamed: they are finished first, then the
    # run stops (frame 3 untouched)
    assert results["sigint_staging"] == [130, "msm-segment: interrupted"]
    assert [_which_run(tmp_path, "sigint_staging", s) for s in stems] == ["new", "new", "old"]
    assert results["sigterm_renaming"] == [143, "msm-segment: interrupted (SIGTERM)"]
    assert [_which_run(tmp_path, "sigterm_renaming", s) for s in stems] == ["new", "new", "old"]
    assert results["sigint_staging_handler_restored"] and results["sigterm_renaming_handler_restored"]
    for out in ("sigint_staging", "sigterm_renaming"):
        assert sorted((tmp_path / out).iterdir()) == sorted(tmp_path / out / p.name for p in (tmp_path / "old").iterdir())


def test_a_frame_left_half_renamed_by_a_hard_kill_is_completed_at_the_next_start(tmp_path, monkeypatch, caplog):
    import os

    from msm_plugin.data.frame import Frame
    from msm_plugin.inference import Prediction
    from msm_plugin.cli import segment as segment_cli

    frame = Frame("000001", _color(), np.zeros((H, W, 3), np.float32))

    def prediction(value):
        label = np.zeros((H, W), np.int64)
        label[: H // 2] = 1
        return Prediction(label_map=label, scores={1: value}, confidence=np.full((H, W), value, np.float32),
                          masks=label[None] == 1, model_label_map=label)

    segment_cli.write_outputs(str(tmp_path), frame, prediction(0.2))
    write_killed_after_renames(monkeypatch, lambda: segment_cli.write_outputs(str(tmp_path), frame, prediction(0.9)))
    (tmp_path / ".000002-overlay.png.abcd1234.tmp").write_bytes(b"cut short")  # a kill while staging
    with caplog.at_level("WARNING", logger="msm_plugin.segment"):
        assert segment_cli.finish_interrupted_writes(str(tmp_path)) == ["000001"]
    assert "completed the outputs of 1 frame(s)" in caplog.text and "000001" in caplog.text
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(os.path.basename(p) for p in
                                                                segment_cli.output_paths(str(tmp_path), "000001").values())
    assert json.loads((tmp_path / "000001-instances.json").read_text())["instances"][0]["score"] == pytest.approx(0.9)
