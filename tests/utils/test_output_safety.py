"""Every file the package writes goes through one atomic writer (utils.file_io): a planted
symbolic link is replaced, never written through; an appended log (log.txt, metrics.json)
refuses a link; a full disk raises NoSpaceLeftError naming the file and keeps the previous
file whole."""
from pathlib import Path
import argparse
import errno
import json
import logging
import os

import pytest
import torch

from msm_plugin.checkpoint import atomic as checkpoint_atomic
from msm_plugin.config import LazyConfig
from msm_plugin.utils import file_io
from msm_plugin.utils.events import EventStorage, JSONWriter
from msm_plugin.utils.file_io import NoSpaceLeftError, OutputWriteError, atomic_write, open_for_append


@pytest.fixture
def restored_loggers():
    """setup_logger makes the package's loggers stop propagating: undo it for later tests."""
    names = ("msm_plugin", "fvcore")
    saved = {n: (list(logging.getLogger(n).handlers), logging.getLogger(n).propagate, logging.getLogger(n).level)
             for n in names}
    yield
    for n, (handlers, propagate, level) in saved.items():
        logger = logging.getLogger(n)
        for h in logger.handlers:
            if h not in handlers:
                h.close()
        logger.handlers[:] = handlers
        logger.propagate, logger.level = propagate, level


def _plant_link(path, victim):
    victim.write_text("victim")
    os.symlink(victim, path)


def _full_disk(fh):
    fh.write(b"partial")
    raise OSError(errno.ENOSPC, "No space left on device")


def test_there_is_one_atomic_writer():
    assert checkpoint_atomic.atomic_write is file_io.atomic_write
    assert checkpoint_atomic.NoSpaceLeftError is file_io.NoSpaceLeftError
    assert not hasattr(file_io, "write_through_temporary")


def test_atomic_write_replaces_a_planted_link_and_keeps_the_old_file_on_a_full_disk(tmp_path):
    target, victim = tmp_path / "out.json", tmp_path / "victim.txt"
    _plant_link(target, victim)
    atomic_write(str(target), lambda fh: fh.write(b"new"))
    assert victim.read_text() == "victim" and not target.is_symlink() and target.read_bytes() == b"new"
    with pytest.raises(NoSpaceLeftError) as e:
        atomic_write(str(target), _full_disk)
    assert str(e.value).startswith(f"no space left writing {target} (No space left on device")
    assert e.value.errno == errno.ENOSPC and isinstance(e.value, OutputWriteError)
    assert target.read_bytes() == b"new"  # the previous file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json", "victim.txt"]  # no temporary left


def test_a_failed_write_names_the_file_and_the_reason(tmp_path):
    with pytest.raises(OutputWriteError, match=f"cannot write '{tmp_path / 'no' / 'x.pth'}': its folder {tmp_path / 'no'} does not exist"):
        atomic_write(str(tmp_path / "no" / "x.pth"), lambda fh: fh.write(b"x"))
    (tmp_path / "dir").mkdir()
    with pytest.raises(OutputWriteError, match=f"cannot write '{tmp_path / 'dir'}': it is a folder"):
        atomic_write(str(tmp_path / "dir"), lambda fh: fh.write(b"x"))
    with pytest.raises(ZeroDivisionError):  # a bug in write_fn is not disguised
        atomic_write(str(tmp_path / "y"), lambda fh: 1 / 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir"]


def test_appending_refuses_a_planted_link_and_a_fifo(tmp_path, restored_loggers):
    target, victim = tmp_path / "log.txt", tmp_path / "victim.txt"
    _plant_link(target, victim)
    with pytest.raises(OutputWriteError, match=f"cannot append to {target}: it is a symbolic link"):
        open_for_append(str(target))
    with pytest.raises(OutputWriteError, match="symbolic link"):
        JSONWriter(str(target))
    from msm_plugin.utils.logger import setup_logger

    with pytest.raises(OutputWriteError, match="symbolic link"):
        setup_logger(str(tmp_path), name="msm_plugin_test_planted_log")
    assert victim.read_text() == "victim"
    os.mkfifo(tmp_path / "fifo.txt")  # no reader: must fail at once, not hang the run
    with pytest.raises(OutputWriteError, match="fifo.txt"):
        open_for_append(str(tmp_path / "fifo.txt"))
    with open_for_append(str(tmp_path / "ok.txt")) as f:
        f.write("a\n")
    with open_for_append(str(tmp_path / "ok.txt")) as f:
        f.write("b\n")
    assert (tmp_path / "ok.txt").read_text() == "a\nb\n"


def test_config_save_never_writes_through_a_planted_name(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("victim")
    for name in (f"config.yaml.tmp{os.getpid()}", "config.yaml"):  # the old predictable temporary, the final name
        os.symlink(victim, tmp_path / name)
    LazyConfig.save(LazyConfig.load(os.path.join(str(Path(__file__).resolve().parents[2]), "tests", "configs", "engine_tiny.py")),
                    str(tmp_path / "config.yaml"))
    assert victim.read_text() == "victim"
    assert not (tmp_path / "config.yaml").is_symlink() and "ToyRegressor" in (tmp_path / "config.yaml").read_text()


def test_default_setup_replaces_a_planted_env_txt(tmp_path, restored_loggers):
    from msm_plugin.engine import default_setup

    cfg = LazyConfig.load(os.path.join(str(Path(__file__).resolve().parents[2]), "tests", "configs", "engine_tiny.py"))
    cfg.train.output_dir = str(tmp_path / "run")
    os.makedirs(cfg.train.output_dir)
    victim = tmp_path / "victim.txt"
    _plant_link(tmp_path / "run" / "env.txt", victim)
    default_setup(cfg, argparse.Namespace(config_file="", eval_only=False))
    assert victim.read_text() == "victim"
    assert not (tmp_path / "run" / "env.txt").is_symlink() and "torch" in (tmp_path / "run" / "env.txt").read_text()


def _evaluate(out_dir, overlay_dir=None):
    from msm_plugin.evaluation import UOISEvaluator

    ev = UOISEvaluator(output_dir=str(out_dir), distributed=False, overlay_dir=overlay_dir, dataset_name="d")
    label = torch.zeros(6, 8, dtype=torch.long)
    label[1:4, 1:4] = 1
    ev.process([{"label": label, "file_name": "a/b.png", "image": torch.zeros(3, 6, 8)}], [{"label_map": label}])
    return ev.evaluate()


def test_evaluator_results_are_atomic_and_a_failed_write_names_the_file(tmp_path, monkeypatch):
    _evaluate(tmp_path, overlay_dir=str(tmp_path / "overlays"))
    before = {p: (tmp_path / p).read_bytes() for p in ("d_uois_metrics.json", "d_uois_per_image.csv")}
    assert json.loads(before["d_uois_metrics.json"])["uois"]["n_images"] == 1
    assert len(os.listdir(tmp_path / "overlays")) == 1

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(NoSpaceLeftError, match="d_uois_metrics.json"):
        _evaluate(tmp_path)
    with pytest.raises(NoSpaceLeftError, match="overlays/000_a_b.png"):
        _evaluate(tmp_path / "other", overlay_dir=str(tmp_path / "overlays"))
    monkeypatch.undo()
    assert {p: (tmp_path / p).read_bytes() for p in before} == before  # earlier results kept whole
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_metrics_records_past_the_resumed_iteration_are_dropped(tmp_path):
    path = tmp_path / "metrics.json"
    lines = [json.dumps({"iteration": i, "loss": float(i)}) for i in (4, 9, 14, 19)]
    path.write_text("\n".join(lines) + '\n{"iteration": 2')  # the last line cut short by the kill
    writer = JSONWriter(str(path))
    assert writer.drop_records_after(9) == 3
    with EventStorage(10) as storage:
        storage.put_scalar("loss", 10.0)
        writer.write()
    writer.close()
    assert [json.loads(line)["iteration"] for line in path.read_text().splitlines()] == [4, 9, 10]


# ------------------------------------------------------------------ msm-segment never writes over an input
def _labelled_folder(folder, stem="000001", label=True):
    import cv2
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"{stem}-color.png"), np.full((48, 64, 3), 128, np.uint8))
    cv2.imwrite(str(folder / f"{stem}-depth.png"), np.full((48, 64), 800, np.uint16))
    (folder / "camera_params.json").write_text(json.dumps({"fx": 60.0, "fy": 60.0, "x_offset": 32, "y_offset": 24}))
    if label:
        hand_made = np.zeros((48, 64), np.uint16)
        hand_made[10:20, 10:30] = 1
        cv2.imwrite(str(folder / f"{stem}-label.png"), hand_made)
    return folder


def test_msm_segment_refuses_to_write_over_an_input_file(tmp_path):
    from helpers.cli_batch import one_line, run_batch
    from msm_plugin.data import write_pcd
    import numpy as np

    segment = Path(__file__).resolve().parents[2] / "msm_plugin" / "cli" / "segment.py"
    frames = _labelled_folder(tmp_path / "frames")  # score_frames' layout: STEM-label.png is the ground truth
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    write_pcd(str(clouds / "c.pcd"), np.full((48, 64, 3), 0.8, np.float32), np.full((48, 64, 3), 128, np.uint8))
    (clouds / "c-label.png").write_bytes((frames / "000001-label.png").read_bytes())
    out = tmp_path / "out"
    out.mkdir()
    (out / "000001-instances.json").write_text("weights, oddly named")
    label = frames / "000001-label.png"
    pair = ["--color", frames / "000001-color.png", "--depth", frames / "000001-depth.png"]
    cases = {
        "input_dir": [segment, "--input-dir", frames, "--output", frames],
        "pair": [segment, *pair, "--output", frames],
        "spelt_otherwise": [segment, *pair, "--output", tmp_path / "frames" / ".." / "frames" / ""],
        "pcd_folder": [segment, "--input-dir", clouds, "--output", clouds],
        "weights": [segment, *pair, "--config-file", frames / "camera_params.json", "--weights",
                    out / "000001-instances.json", "--output", out],
    }
    before = {p: p.read_bytes() for p in (*frames.iterdir(), *clouds.iterdir(), *out.iterdir())}
    results = dict(zip(cases, run_batch([{"argv": a} for a in cases.values()], tmp_path)))
    for name in ("input_dir", "pair", "spelt_otherwise"):
        line = one_line(results[name], "msm-segment")
        assert f"would write over {label}, the ground-truth label of {frames / '000001-color.png'}" in line, line
        assert line.endswith("choose an --output folder apart from the inputs")
    assert f"would write over {clouds / 'c-label.png'}, the ground-truth label of {clouds / 'c.pcd'}" in one_line(
        results["pcd_folder"], "msm-segment")
    assert (f"would write over {out / '000001-instances.json'}, the file given as --weights"
            in one_line(results["weights"], "msm-segment"))
    # refused before anything was written: every file as it was, no output, no lock left
    assert {p: p.read_bytes() for p in (*frames.iterdir(), *clouds.iterdir(), *out.iterdir())} == before


def test_the_ground_truth_msm_segment_spares_is_the_one_score_frames_reads(tmp_path):
    from helpers.shared_data import load_file_module
    from msm_plugin.cli.segment import check_outputs_spare_inputs
    from msm_plugin.data.frame import label_path

    sf = load_file_module(Path(__file__).resolve().parents[2] / "tools" / "score_frames.py", "score_frames_tool")
    assert sf.label_path is label_path  # one rule: score_frames reads where msm-segment spares
    jobs = {("f/000001-color.png", "f/000001-depth.png", None): "f/000001-label.png",
            ("f/rgb/a.png", "f/depth/a.png", None): "f/label/a.png", (None, None, "f/c.pcd"): "f/c-label.png",
            ("f/c-color.png", None, "f/c.pcd"): "f/c-label.png"}
    for (color, depth, pcd), expected in jobs.items():
        job = {k: v for k, v in (("color", color), ("depth", depth), ("pcd", pcd)) if v}
        assert label_path(job) == expected
    # rgb/ + depth/ with label/: the outputs in the input folder are NAME-label.png, apart from label/NAME.png
    sub = tmp_path / "sub"
    for folder in ("rgb", "depth", "label"):
        (sub / folder).mkdir(parents=True)
        (sub / folder / "a.png").write_bytes(b"x")
    check_outputs_spare_inputs(str(sub), [{"color": str(sub / "rgb" / "a.png"), "depth": str(sub / "depth" / "a.png")}])
    check_outputs_spare_inputs(str(sub / "label"), [{"color": str(sub / "rgb" / "a.png"),
                                                     "depth": str(sub / "depth" / "a.png")}])
