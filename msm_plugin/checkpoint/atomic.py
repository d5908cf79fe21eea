"""Write a file through a temporary beside it and a rename, so that a crash, a kill or a full
disk never leaves a half-written file under the final name; remove the temporaries a kill
left behind."""
import errno
import logging
import os
import re
import shutil
from typing import Callable, List, Optional

from ..utils.errors import UserFacingError
from ..utils.file_io import write_through_temporary

__all__ = ["NoSpaceLeftError", "atomic_write", "remove_stale_temporaries"]

logger = logging.getLogger(__name__)

# tempfile.mkstemp(prefix=".<name>.", suffix=".tmp") adds 8 characters of [a-z0-9_]
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")
# the files whose temporaries remove_stale_temporaries may delete: checkpoints and their tag
_OURS = re.compile(r"^(.+\.pth|last_checkpoint)$")


class NoSpaceLeftError(UserFacingError, OSError):
    """The disk filled up while writing a file; the file under its final name is unchanged."""

    def __str__(self) -> str:  # the message alone, without OSError's "[Errno 28]"
        return self.strerror or super().__str__()


def _no_space_reason(error: BaseException) -> Optional[str]:
    """Why ``error`` looks like a full disk, or None: ENOSPC/EDQUOT anywhere in its chain, or
    torch's zip writer failing (``enforce fail at inline_container.cc``), which is how a
    full disk shows when torch writes the file itself."""
    seen = error
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in (errno.ENOSPC, errno.EDQUOT):
            return os.strerror(seen.errno)
        seen = seen.__cause__ or seen.__context__
    if isinstance(error, RuntimeError) and "inline_container.cc" in str(error):
        return f"torch: {str(error).splitlines()[0]}"
    return None


def _free_space(folder: str) -> str:
    try:
        return f"{shutil.disk_usage(folder).free / 2**20:.0f} MiB free there now"
    except OSError:
        return "free space unknown"


_KEPT = "the file was not written and any earlier version of it is unchanged; free some space or write elsewhere"


def atomic_write(path: str, write_fn: Callable, *, if_no_space: str = _KEPT) -> None:
    """Write ``path`` through ``write_fn(binary file)`` into a temporary file, then rename it.

    A crash half-way leaves the previous ``path`` intact (os.replace is atomic on POSIX) and
    removes the temporary; a full disk raises ``NoSpaceLeftError`` naming ``path``, followed
    by ``if_no_space`` (what the user should do).
    """
    try:
        write_through_temporary(path, write_fn)
    except BaseException as e:
        reason = _no_space_reason(e)
        if reason is not None:
            folder = os.path.dirname(os.path.abspath(path))
            raise NoSpaceLeftError(
                errno.ENOSPC,
                f"no space left writing {path} ({reason}; {_free_space(folder)}): {if_no_space}",
            ) from e
        raise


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
