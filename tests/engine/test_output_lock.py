"""One run per output folder (utils.folder_lock): while another process holds the lock of a
folder, msm-segment, train_net and train_net --eval-only into it stop at once with one line
naming the folder and the holder's pid; a lock left by a killed run is taken over with a
warning. The holder is a real second process; the runs are real command lines."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers.cli_batch import one_line, run_batch
from helpers.cli_env import cli_env
from helpers.tiny_model import save_tiny_model

from msm_plugin.utils import folder_lock
from msm_plugin.utils.file_io import OutputWriteError
from msm_plugin.utils.folder_lock import LOCK_NAME, FolderInUseError, FolderLock

ROOT = Path(__file__).resolve().parents[2]
SEGMENT, TRAIN_NET = ROOT / "msm_plugin" / "cli" / "segment.py", ROOT / "tools" / "train_net.py"
TINY, TINY_EVAL = ROOT / "tests" / "configs" / "engine_tiny.py", ROOT / "tests" / "configs" / "engine_tiny_eval.py"

# Holds the lock of argv[1] as argv[2] until stdin closes. First a forked child locks the
# folders argv[3:] and is killed (SIGKILL) holding them: the lock files it leaves name a
# process that is gone, as a killed run leaves them.
_HOLDER = r"""
import os, signal, sys
from msm_plugin.utils.folder_lock import FolderLock
held, program, stale = sys.argv[1], sys.argv[2], sys.argv[3:]
child = os.fork()
if child == 0:
    for folder in stale:
        FolderLock(folder, program=program).acquire()
    os.kill(os.getpid(), signal.SIGKILL)
os.waitpid(child, 0)
FolderLock(held, program=program).acquire()
print(child, os.getpid(), flush=True)
sys.stdin.read()
"""


@pytest.fixture(scope="module")
def locked(tmp_path_factory):
    """(case name -> result, work folder, holder pid, killed holder pid)."""
    work = tmp_path_factory.mktemp("output_lock")
    held, stale_seg, stale_train = work / "held", work / "stale_seg", work / "stale_train"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(held), "train_net.py", str(stale_seg),
                               str(stale_train)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                              env=cli_env(), cwd=work)
    try:
        killed, pid = map(int, holder.stdout.readline().split())
        cv2.imwrite(str(work / "c.png"), np.full((48, 64, 3), 128, np.uint8))
        cv2.imwrite(str(work / "d.png"), np.full((48, 64), 800, np.uint16))
        (work / "cam.json").write_text(json.dumps({"fx": 60.0, "fy": 60.0, "x_offset": 32, "y_offset": 24}))
        cfg, weights = save_tiny_model(work)
        frame = ["--config-file", cfg, "--weights", weights, "--color", work / "c.png", "--depth", work / "d.png",
                 "--camera", work / "cam.json"]
        train = [TRAIN_NET, "--config-file", TINY]
        its = ["train.max_iter=2", "train.checkpointer.period=100"]
        cases = {
            "segment_held": [SEGMENT, *frame, "--output", held],
            "train_held": [*train, *its, f"train.output_dir={held}"],
            "resume_held": [*train, "--resume", *its, f"train.output_dir={held}"],
            "eval_held": [TRAIN_NET, "--config-file", TINY_EVAL, "--eval-only", "--weights", work / "w.pth",
                          f"train.output_dir={held}"],
            "train_stale": [*train, *its, f"train.output_dir={stale_train}"],
            "segment_stale": [SEGMENT, *frame, "--output", stale_seg],
        }
        found = run_batch([{"argv": a} for a in cases.values()], work)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    return dict(zip(cases, found)), work, pid, killed


def test_a_second_run_into_a_locked_folder_stops_at_once_naming_the_holder(locked):
    results, work, pid, _ = locked
    held = work / "held"
    for name, prog, flag in (("segment_held", "msm-segment", f"--output {held}"),
                             ("train_held", "train_net.py", f"train.output_dir={held}"),
                             ("resume_held", "train_net.py", f"train.output_dir={held}"),
                             ("eval_held", "train_net.py", f"train.output_dir={held}")):
        line = one_line(results[name], prog)
        assert line.startswith(f"{prog}: error: {flag} is in use by train_net.py (pid {pid}, since "), (name, line)
        assert "wait until it ends, or write elsewhere" in line
    assert sorted(p.name for p in held.iterdir()) == [LOCK_NAME]  # nothing written: no log, config, metrics
    assert json.loads((held / LOCK_NAME).read_text())["pid"] == pid  # the holder's record is untouched


def test_a_lock_left_by_a_killed_run_is_taken_over_with_a_warning(locked):
    results, work, _, killed = locked
    train = results["train_stale"]
    assert train["rc"] == 0, train["stderr"][-2000:]
    took_over = f"train.output_dir={work / 'stale_train'}: took over the lock that train_net.py (pid {killed}"
    assert took_over in train["stderr"]
    assert (work / "stale_train" / "model_final.pth").is_file()
    segment = results["segment_stale"]
    assert segment["rc"] == 0, segment["stderr"][-2000:]
    assert (f"msm-segment: warning: --output {work / 'stale_seg'}: took over the lock that train_net.py "
            f"(pid {killed}") in segment["stderr"]
    assert (work / "stale_seg" / "c-instances.json").is_file()
    assert not (work / "stale_seg" / LOCK_NAME).exists()  # released at the end of the run


def test_the_lock_is_reentrant_in_one_process_and_refuses_a_planted_link(tmp_path):
    with FolderLock(str(tmp_path / "a"), program="test") as outer:
        with FolderLock(str(tmp_path / "a"), program="test"):
            pass
        assert json.loads((tmp_path / "a" / LOCK_NAME).read_text())["pid"] == os.getpid()  # still held
        assert outer.path == str(tmp_path / "a" / LOCK_NAME)
    assert not (tmp_path / "a" / LOCK_NAME).exists()
    (tmp_path / "victim").write_text("victim")
    (tmp_path / "b").mkdir()
    os.symlink(tmp_path / "victim", tmp_path / "b" / LOCK_NAME)
    with pytest.raises(OutputWriteError, match=f"{LOCK_NAME} is a symbolic link, which is never followed"):
        FolderLock(str(tmp_path / "b"), program="test").acquire()
    assert (tmp_path / "victim").read_text() == "victim"


def test_without_fcntl_a_lock_file_is_created_exclusively(tmp_path, monkeypatch):
    monkeypatch.setattr(folder_lock, "fcntl", None)
    with FolderLock(str(tmp_path), program="test"):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["program"] == "test"
    assert not (tmp_path / LOCK_NAME).exists()
    (tmp_path / LOCK_NAME).write_text(json.dumps({"program": "msm-segment", "pid": 1}))
    with pytest.raises(FolderInUseError, match=rf"in use by msm-segment \(pid 1\).*remove {tmp_path / LOCK_NAME}"):
        FolderLock(str(tmp_path), program="test").acquire()
