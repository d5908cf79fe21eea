"""utils.file_io.atomic_write_group: the files of one group (a frame's four outputs) change
together, also when Ctrl-C or SIGTERM arrives while they are written; finish_group_write
completes a group that a hard kill left half renamed."""
import json
import os
import signal
from pathlib import Path

import pytest

from helpers.hard_kill import write_killed_after_renames

from msm_plugin.utils.file_io import OutputWriteError, atomic_write_group, finish_group_write

NAMES = ("a-label.png", "a-overlay.png", "a-confidence.png", "a-instances.json")


def _group(folder, text, *, fail_at=None, error=KeyboardInterrupt):
    def writer(k, name):
        def write(fh):
            if k == fail_at:
                raise error()
            fh.write(f"{text} {name}".encode())
        return write

    return [(str(folder / n), writer(k, n)) for k, n in enumerate(NAMES)]


def _contents(folder):
    return {n: (folder / n).read_text() for n in sorted(os.listdir(folder))}


@pytest.mark.parametrize("error", [KeyboardInterrupt, OSError])
def test_an_interruption_while_writing_keeps_every_old_file(tmp_path, error):
    atomic_write_group(_group(tmp_path, "old"), journal=str(tmp_path / ".a.journal"))
    before = _contents(tmp_path)
    assert before == {n: f"old {n}" for n in NAMES}
    with pytest.raises(KeyboardInterrupt if error is KeyboardInterrupt else OutputWriteError):
        atomic_write_group(_group(tmp_path, "new", fail_at=2, error=error), journal=str(tmp_path / ".a.journal"))
    assert _contents(tmp_path) == before  # the first two staged files were not put in place, no temporary left


def test_a_signal_while_the_group_is_written_waits_until_all_are_done(tmp_path, monkeypatch):
    atomic_write_group(_group(tmp_path, "old"), journal=str(tmp_path / ".a.journal"))
    real_replace = os.replace
    calls = []

    def replace_then_interrupt(src, dst):
        real_replace(src, dst)
        calls.append(dst)
        if len(calls) == 2:  # Ctrl-C after the journal and the first rename
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(os, "replace", replace_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_group(_group(tmp_path, "new"), journal=str(tmp_path / ".a.journal"))
    monkeypatch.undo()
    assert len(calls) == 5  # the journal, then all four renames, before the interrupt was handled
    assert _contents(tmp_path) == {n: f"new {n}" for n in NAMES}
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_hard_kill_during_the_renames_is_completed_by_the_journal(tmp_path, monkeypatch):
    atomic_write_group(_group(tmp_path, "old"), journal=str(tmp_path / ".a.journal"))
    real_replace = os.replace
    calls = []

    def replace_then_die(src, dst):
        if len(calls) == 2:  # the process dies here: nothing after runs (simulated by a BaseException)
            raise SystemExit("killed")
        calls.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_then_die)
    with pytest.raises(SystemExit):
        atomic_write_group(_group(tmp_path, "new"), journal=str(tmp_path / ".a.journal"))
    monkeypatch.undo()
    mixed = _contents(tmp_path)
    assert mixed["a-label.png"] == "new a-label.png" and mixed["a-overlay.png"] == "old a-overlay.png"
    assert finish_group_write(str(tmp_path / ".a.journal")) == [str(tmp_path / n) for n in NAMES[1:]]
    assert _contents(tmp_path) == {n: f"new {n}" for n in NAMES}  # all new, no journal, no temporary
    assert finish_group_write(str(tmp_path / ".a.journal")) == []


def test_a_journal_that_names_other_files_is_refused(tmp_path):
    (tmp_path / ".a.journal").write_text(json.dumps({"version": 1, "renames": [["../x", "/etc/passwd"]]}))
    with pytest.raises(OutputWriteError, match=r"a.journal: lists '../x' -> '/etc/passwd'.*remove it"):
        finish_group_write(str(tmp_path / ".a.journal"))
    (tmp_path / ".a.journal").write_text("{broken")
    with pytest.raises(OutputWriteError, match="not a journal of an interrupted write"):
        finish_group_write(str(tmp_path / ".a.journal"))


def test_a_second_signal_stops_at_once(tmp_path, monkeypatch):
    real_replace = os.replace
    calls = []

    def replace_interrupting_twice(src, dst):
        calls.append(dst)
        if len(calls) in (2, 3):  # Ctrl-C, and Ctrl-C again
            os.kill(os.getpid(), signal.SIGINT)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_interrupting_twice)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_group(_group(tmp_path, "new"), journal=str(tmp_path / ".a.journal"))
    monkeypatch.undo()
    assert len(calls) == 3 and (tmp_path / ".a.journal").exists()  # stopped between renames
    finish_group_write(str(tmp_path / ".a.journal"))
    assert _contents(tmp_path) == {n: f"new {n}" for n in NAMES}
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# ------------------------------------------------------------------ msm-segment's journals
def _frame_and_prediction(name, value, size=(12, 16)):
    import numpy as np

    from msm_plugin.data.frame import Frame
    from msm_plugin.inference import Prediction

    h, w = size
    label = np.zeros((h, w), np.int64)
    label[: h // 2] = 1
    frame = Frame(name, np.full((h, w, 3), 128, np.uint8), np.zeros((h, w, 3), np.float32))
    return frame, Prediction(label_map=label, scores={1: value}, confidence=np.full((h, w), value, np.float32),
                             masks=label[None] == 1, model_label_map=label)


def _written(folder, name, value):
    """Whether frame ``name``'s four files in ``folder`` are those of the prediction ``value``
    (compared with a reference write in another folder)."""
    from msm_plugin.cli import segment

    reference = folder.parent / f"{folder.name}_reference_{value}"
    if not reference.exists():
        segment.write_outputs(str(reference), *_frame_and_prediction(name, value))
    return all(Path(p).read_bytes() == (reference / Path(p).name).read_bytes()
               for p in segment.output_paths(str(folder), name).values())


@pytest.mark.parametrize("name", ["a\nb", "a\n", "x.msm-segment-journal", " -label.png"])
def test_a_hard_kill_between_renames_is_repaired_whatever_the_frame_is_called(tmp_path, monkeypatch, name):
    from msm_plugin.cli import segment

    segment.write_outputs(str(tmp_path), *_frame_and_prediction(name, 0.2))
    write_killed_after_renames(monkeypatch, lambda: segment.write_outputs(str(tmp_path), *_frame_and_prediction(name, 0.9)))
    assert segment.finish_interrupted_writes(str(tmp_path)) == [name]
    outputs = sorted(os.path.basename(p) for p in segment.output_paths(str(tmp_path), name).values())
    assert sorted(os.listdir(tmp_path)) == outputs  # no journal, no temporary left
    assert _written(tmp_path, name, 0.9)


def test_two_writers_of_one_frame_never_share_a_journal(tmp_path, monkeypatch):
    """A second run writes the frame while the first is between its journal and its renames
    (two runs into one folder, or one folder under two names): each completes its own write,
    and the four files are all of one run."""
    from msm_plugin.cli import segment

    real_replace, journals = os.replace, []

    def replace(src, dst):
        real_replace(src, dst)
        if "journal" in os.path.basename(dst) and not journals:
            journals.append(dst)
            segment.write_outputs(str(tmp_path), *_frame_and_prediction("000001", 0.5))  # the other run, whole
            journals.append(next(p for p in os.listdir(tmp_path) if "journal" in p))

    monkeypatch.setattr(os, "replace", replace)
    segment.write_outputs(str(tmp_path), *_frame_and_prediction("000001", 0.9))
    monkeypatch.undo()
    assert os.path.basename(journals[0]) == journals[1]  # the first's journal is its own, untouched by the second
    assert _written(tmp_path, "000001", 0.9)  # the first renamed last: all four are its
    assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(p) for p in
                                                  segment.output_paths(str(tmp_path), "000001").values())


def test_a_journal_of_an_earlier_version_is_still_completed(tmp_path):
    from msm_plugin.cli import segment

    segment.write_outputs(str(tmp_path), *_frame_and_prediction("a\nb", 0.2))
    staged = tmp_path / ".a\nb-instances.json.abcd1234.tmp"
    staged.write_text("new")
    (tmp_path / ".a\nb.msm-segment-journal").write_text(
        json.dumps({"version": 1, "renames": [[staged.name, "a\nb-instances.json"]]}))
    (tmp_path / "..msm-segment-journal.0123456789abcdef.abcd1234.tmp").write_text("{cut")  # a journal cut short
    assert segment.finish_interrupted_writes(str(tmp_path)) == ["a\nb"]
    assert (tmp_path / "a\nb-instances.json").read_text() == "new" and len(os.listdir(tmp_path)) == 4
