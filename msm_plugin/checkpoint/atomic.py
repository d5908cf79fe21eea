"""Checkpoints are written with the package's one atomic writer
(``msm_plugin.utils.file_io.atomic_write``, re-exported here); this module removes the
temporaries that a kill left behind in a checkpoint folder."""
import logging
import os
import re
from typing import List

from ..utils.file_io import NoSpaceLeftError, atomic_write

__all__ = ["NoSpaceLeftError", "atomic_write", "remove_stale_temporaries"]

logger = logging.getLogger(__name__)

# tempfile.mkstemp(prefix=".<name>.", suffix=".tmp") adds 8 characters of [a-z0-9_]
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")
# the files whose temporaries remove_stale_temporaries may delete: checkpoints and their tag
_OURS = re.compile(r"^(.+\.pth|last_checkpoint)$")


def remove_stale_temporaries(folder: str) -> List[str]:
    """Delete the temporaries that ``atomic_write`` left in ``folder`` when it was killed
    (``.<name>.pth.XXXXXXXX.tmp``, ``.last_checkpoint.XXXXXXXX.tmp``); returns their paths.

    Only that name pattern, only directly in ``folder``: call it when no other process is
    writing checkpoints there (at the start of a run).
    """
    removed = []
    if not folder or not os.path.isdir(folder):
        return removed
    for name in sorted(os.listdir(folder)):
        m = _TEMPORARY.match(name)
        path = os.path.join(folder, name)
        if m and _OURS.match(m.group("name")) and os.path.isfile(path) and not os.path.islink(path):
            os.remove(path)
            removed.append(path)
    if removed:
        logger.info(f"Removed {len(removed)} temporary file(s) left by an interrupted checkpoint write: "
                    + ", ".join(os.path.basename(p) for p in removed))
    return removed
