"""utils.file_io.atomic_write_group: the files of one group (a frame's four outputs) change
together, also when Ctrl-C or SIGTERM arrives while they are written; finish_group_write
completes a group that a hard kill left half renamed."""
import json
import os
import signal

import pytest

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
