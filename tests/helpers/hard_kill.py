"""A process killed between two renames of a group write (msm-segment's four outputs)."""
import os

import pytest


def write_killed_after_renames(monkeypatch, write, renames: int = 2) -> None:
    """Run ``write()`` with ``os.replace`` dying (SystemExit) after the journal's rename and
    ``renames`` renames of the outputs, as a hard kill would stop it; ``os.replace`` is
    restored afterwards."""
    real_replace, calls = os.replace, []

    def dying_replace(src, dst):
        if len(calls) == renames + 1:  # the journal and ``renames`` renames done: the process dies here
            raise SystemExit("killed")
        calls.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", dying_replace)
    try:
        with pytest.raises(SystemExit):
            write()
    finally:
        monkeypatch.undo()
