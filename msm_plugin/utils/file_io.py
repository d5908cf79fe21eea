"""The one way the package writes files.

- ``atomic_write`` (and ``write_text``, ``write_json``, ``write_image`` over it) writes a file
  through a temporary with an unpredictable name in the target folder, then renames it over
  the final name: a failed write (full disk, quota, kill) leaves the previous file intact and
  no half-written one, and a symbolic link planted at the final name is replaced, never
  followed.
- ``atomic_write_group`` writes several files that belong together (the outputs of one
  frame) so that they change together: all new, or all as before, also when Ctrl-C or SIGTERM
  arrives; ``finish_group_write`` completes such a write that a hard kill cut short.
- ``open_for_append`` opens a log (``log.txt``, ``metrics.json``) for appending; it refuses a
  symbolic link at that name instead of appending to whatever it points to.

Every failure raises ``OutputWriteError`` naming the file; a full disk raises its subclass
``NoSpaceLeftError`` (``errno`` ENOSPC), which says so.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
from typing import IO, Any, Callable, Iterator, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from .errors import UserFacingError

__all__ = [
    "NoSpaceLeftError",
    "OutputWriteError",
    "atomic_write",
    "atomic_write_group",
    "check_writable_dir",
    "finish_group_write",
    "group_journal_renames",
    "open_for_append",
    "write_image",
    "write_json",
    "write_text",
]


class OutputWriteError(UserFacingError, OSError):
    """A file or folder that could not be written; the message names it."""

    def __init__(self, message: str, *, code: Optional[int] = None):
        if code is None:
            super().__init__(message)
        else:
            super().__init__(code, message)

    def __str__(self) -> str:  # the message alone, without OSError's "[Errno 28]"
        return self.strerror or super().__str__()


class NoSpaceLeftError(OutputWriteError):
    """The disk (or quota) filled up while writing a file; the file under its final name is
    unchanged. ``errno`` is ENOSPC."""

    def __init__(self, message: str):
        super().__init__(message, code=errno.ENOSPC)


def _no_space_reason(error: BaseException) -> Optional[str]:
    """Why ``error`` looks like a full disk, or None: ENOSPC/EDQUOT anywhere in its chain, or
    torch's zip writer failing (``enforce fail at inline_container.cc``), which is how a full
    disk shows when torch writes the file itself."""
    seen: Optional[BaseException] = error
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


def _why_not(path: str, e: OSError) -> str:
    """The reason a write of ``path`` failed, naming the folder when it is the folder's fault."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return f"its folder {folder} does not exist (or is not a folder)"
    if os.path.isdir(path) and not os.path.islink(path):
        return "it is a folder"
    if isinstance(e, PermissionError):
        return f"permission denied in {folder}"
    return e.strerror or str(e)


KEPT = "the file was not written and any earlier version of it is unchanged; free some space or write elsewhere"


def _stage(path: str, write_fn: Callable[[IO[bytes]], Any]) -> str:
    """Write ``write_fn``'s content into a new temporary beside ``path`` (``.<name>.XXXXXXXX.tmp``,
    fsynced, with the mode ``open()`` would give ``path``); returns its path. On any error
    the temporary is removed and the error raised as it is."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            write_fn(fh)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)  # mkstemp makes the file 0600; give it the mode open() would
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
    except BaseException:
        _remove_quietly(tmp)
        raise
    return tmp


def _remove_quietly(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


def _write_error(path: str, e: BaseException, if_no_space: str) -> BaseException:
    """The OutputWriteError to raise for ``e`` while writing ``path``; ``e`` itself for
    anything but an OS error or a full disk (a bug, an unserialisable value)."""
    if isinstance(e, OutputWriteError):
        return e
    reason = _no_space_reason(e)
    if reason is not None:
        folder = os.path.dirname(os.path.abspath(path))
        return NoSpaceLeftError(f"no space left writing {path} ({reason}; {_free_space(folder)}): {if_no_space}")
    if isinstance(e, OSError):
        return OutputWriteError(f"cannot write {path!r}: {_why_not(path, e)}", code=e.errno)
    return e


def atomic_write(path: str, write_fn: Callable[[IO[bytes]], Any], *, if_no_space: str = KEPT) -> None:
    """Write ``path`` through ``write_fn(binary file)`` into a temporary file, then rename it.

    The temporary (``.<name>.XXXXXXXX.tmp``, made by ``mkstemp``: an unpredictable name, opened
    exclusively) lies in the folder of ``path`` and is fsynced before ``os.replace`` puts it in
    place; on any error it is removed and ``path`` keeps its earlier content. A symbolic link at
    ``path`` is replaced by the file, its target untouched. The file gets the mode ``open()``
    would give it.

    Args:
        path: the final name.
        write_fn: writes the content into the open binary file it is given.
        if_no_space: what a ``NoSpaceLeftError`` tells the user to do.

    Raises:
        NoSpaceLeftError: the disk or quota is full (``... no space left writing PATH ...``).
        OutputWriteError: any other OS error, naming ``path`` and the reason.
        Any other exception of ``write_fn`` (a bug, or an unserialisable value) as it is.
    """
    path = str(path)
    tmp = None
    try:
        tmp = _stage(path, write_fn)
        os.replace(tmp, path)
        tmp = None
    except BaseException as e:
        if tmp is not None:
            _remove_quietly(tmp)
        error = _write_error(path, e, if_no_space)
        if error is e:
            raise
        raise error from e


# ------------------------------------------------------------------ files that change together
_JOURNAL_VERSION = 1


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT (Ctrl-C) and SIGTERM that arrive inside wait until the block is done, then go to
    the handlers they would have gone to; a second one goes there at once (a write that
    hangs can still be stopped). Only the main thread can handle signals; elsewhere the
    block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: List[int] = []
    old = {}

    def defer(signum, frame):
        if caught:  # asked twice: stop now
            signal.signal(signum, old[signum])
            signal.raise_signal(signum)
        caught.append(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler is None:  # installed outside Python: leave it
            continue
        old[sig] = handler
        signal.signal(sig, defer)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(caught):
            signal.raise_signal(sig)


def atomic_write_group(files: Sequence[Tuple[str, Callable[[IO[bytes]], Any]]], *, journal: str,
                       if_no_space: str = KEPT) -> None:
    """Write several files of one folder so that they change together: afterwards all hold
    the new content, or, when anything failed or was interrupted, all keep their earlier one.

    1. Each file is written into its own temporary, as ``atomic_write`` does (an unpredictable
       name in the folder, fsynced). An error here removes them: nothing changed.
    2. ``journal`` (a file in the same folder, written atomically) lists the renames to come.
    3. Each temporary is renamed over its final name.
    4. The journal is removed.

    Ctrl-C and SIGTERM wait until step 4 is done (the few milliseconds of writing a frame's
    files), and are handled then; a second one is handled at once. A hard kill (SIGKILL, a
    power cut, that second signal) during step 3 leaves the journal behind:
    ``finish_group_write(journal)``, called at the start of the next run, completes the renames
    it lists (the content of every temporary was complete before the journal was written).

    Args:
        files: (final path, write_fn) pairs, all in one folder (see ``atomic_write``).
        journal: the journal's path, in that folder.
        if_no_space: what a ``NoSpaceLeftError`` tells the user to do.

    Raises:
        NoSpaceLeftError, OutputWriteError: as ``atomic_write``, naming the file.
    """
    folder = os.path.dirname(os.path.abspath(journal))
    for path, _ in files:
        if os.path.dirname(os.path.abspath(path)) != folder:
            raise ValueError(f"atomic_write_group: {path} is not in the journal's folder {folder}")
    staged: List[Tuple[str, str]] = []
    path, committed = journal, False
    try:
        with _signals_deferred():
            for path, write_fn in files:
                staged.append((_stage(str(path), write_fn), str(path)))
            path = journal
            renames = [[os.path.basename(t), os.path.basename(p)] for t, p in staged]
            data = json.dumps({"version": _JOURNAL_VERSION, "renames": renames}).encode("utf-8")
            atomic_write(journal, lambda fh: fh.write(data), if_no_space=if_no_space)
            committed = True  # from here on the journal completes the write
            for tmp, path in staged:
                os.replace(tmp, path)
            path = journal
            os.remove(journal)
    except BaseException as e:
        if not committed:
            for tmp, _ in staged:
                _remove_quietly(tmp)
        error = _write_error(path, e, if_no_space)
        if error is e:
            raise
        raise error from e


def group_journal_renames(journal: str) -> List[Tuple[str, str]]:
    """The (temporary, final name) pairs, both plain names in the journal's folder, that the
    ``atomic_write_group`` journal ``journal`` lists.

    Raises:
        OutputWriteError: the journal cannot be read or lists something else than renames of
            ``atomic_write``'s temporaries over their own final names.
    """
    journal = str(journal)
    try:
        with open(journal, "rb") as fh:
            renames = json.loads(fh.read().decode("utf-8"))["renames"]
        pairs = [(str(t), str(p)) for t, p in renames]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise OutputWriteError(f"{journal}: not a journal of an interrupted write ({e}); remove it") from e
    for tmp, final in pairs:
        # re.DOTALL: a name may hold any character but "/" and NUL, a newline too
        if os.path.basename(final) != final or final in ("", ".", "..") or not re.fullmatch(
                re.escape(f".{final}.") + r"[a-z0-9_]{8}\.tmp", tmp, flags=re.DOTALL):
            raise OutputWriteError(f"{journal}: lists {tmp!r} -> {final!r}, not a rename of an interrupted write; "
                                   "remove it")
    return pairs


def finish_group_write(journal: str) -> List[str]:
    """Complete the renames of an ``atomic_write_group`` that a hard kill cut short, as its
    left-over ``journal`` lists them, and remove the journal; returns the paths completed
    (none when there is no journal). Only temporaries named as ``atomic_write`` names them,
    renamed over their own final name in the journal's folder, are touched.

    Raises:
        OutputWriteError: the journal cannot be read or lists something else.
    """
    journal = str(journal)
    if not os.path.lexists(journal):
        return []
    folder = os.path.dirname(os.path.abspath(journal))
    done = []
    for tmp, final in group_journal_renames(journal):
        src = os.path.join(folder, tmp)
        if os.path.isfile(src) and not os.path.islink(src):
            try:
                os.replace(src, os.path.join(folder, final))
            except OSError as e:
                raise OutputWriteError(f"cannot complete the interrupted write of {os.path.join(folder, final)!r}: "
                                       f"{e.strerror or e}") from e
            done.append(os.path.join(folder, final))
    os.remove(journal)
    return done


def write_text(path: str, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    data = text.encode("utf-8")
    atomic_write(path, lambda fh: fh.write(data))


def write_json(path: str, obj: Any, **dumps_kwargs: Any) -> None:
    """json.dump ``obj`` to ``path`` atomically (``dumps_kwargs``: e.g. indent=2)."""
    data = json.dumps(obj, **dumps_kwargs).encode("utf-8")
    atomic_write(path, lambda fh: fh.write(data))


def write_image(path: str, image: np.ndarray) -> None:
    """Encode ``image`` by the extension of ``path`` (as cv2.imwrite would) and write it atomically."""
    ext = os.path.splitext(str(path))[1]
    try:
        ok, buf = cv2.imencode(ext, image)
    except cv2.error as e:
        raise OutputWriteError(f"cannot encode {path!r} as {ext or 'an image'}: {e.err}") from e
    if not ok:
        raise OutputWriteError(f"cannot encode {path!r} as {ext or 'an image'}")
    atomic_write(path, lambda fh: fh.write(buf.tobytes()))


def open_for_append(path: str) -> IO[str]:
    """Open the text file ``path`` for appending (created if absent), for a log that grows
    during a run (``log.txt``, ``metrics.json``).

    A symbolic link (or anything but a regular file) at ``path`` is refused, never followed:
    someone who can write the output folder could otherwise make the run append to any file
    the user can write. ``O_NOFOLLOW`` makes the check and the open one step.

    Raises:
        OutputWriteError: ``path`` is a link or not a regular file, or cannot be opened.
    """
    path = str(path)
    # O_NONBLOCK: a planted FIFO without a reader fails at once instead of hanging the run
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NONBLOCK
    flags |= getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as e:
        if os.path.islink(path):
            raise OutputWriteError(
                f"cannot append to {path}: it is a symbolic link (to {os.readlink(path)}), which is never "
                "followed for writing; remove the link (or use another output folder)", code=e.errno
            ) from e
        raise OutputWriteError(f"cannot append to {path}: {_why_not(path, e)}", code=e.errno) from e
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OutputWriteError(f"cannot append to {path}: it is not a regular file; remove it or use another output folder")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "a", encoding="utf-8")


def check_writable_dir(path: str) -> None:
    """Create folder ``path`` if needed and check a file can be created in it; else OutputWriteError."""
    path = str(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputWriteError(f"output folder {path!r} is a file; choose another folder")
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        raise OutputWriteError(f"output folder {path!r} is not writable ({e.strerror or e}); "
                               "choose another folder") from e
