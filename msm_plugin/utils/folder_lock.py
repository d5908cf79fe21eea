"""One run per output folder: a lock that a second run writing into the same folder meets at once.

``FolderLock(folder, program=...)`` takes an exclusive lock on ``<folder>/.msm_plugin.lock``
(``fcntl.flock``: the kernel drops it when the holder ends, however it ends). The file
records the holder (program, pid, host, start time), so a second run fails with one line
naming the folder and the holder. A lock file left by a holder that was killed (its process
gone, so the kernel lock is free) is taken over with a warning. The lock is re-entrant within
one process (train, then evaluate, into one folder), never shared with a forked child.

Where ``fcntl`` is missing (Windows) the lock file is created exclusively instead; a file left
by a killed run must then be removed by hand, which the error says.
"""
from __future__ import annotations

import atexit
import datetime
import errno
import json
import os
import socket
import time
import warnings
from typing import Dict, Optional, Tuple

from .file_io import OutputWriteError

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None

__all__ = ["LOCK_NAME", "FolderInUseError", "FolderLock", "hold_folder_lock"]

LOCK_NAME = ".msm_plugin.lock"


class FolderInUseError(OutputWriteError):
    """Another run holds the lock of an output folder; the message names the folder and the holder."""


# (st_dev, st_ino) of a locked folder -> [the FolderLock that holds it, how many acquired it]
_HELD: Dict[Tuple[int, int], list] = {}


def _folder_key(folder: str) -> Tuple[int, int]:
    st = os.stat(folder)
    return st.st_dev, st.st_ino


def _describe(info: Optional[dict]) -> str:
    """'msm-segment (pid 123 on host, since 2024-01-01 12:00:00)' from a lock file's record."""
    if not info:
        return "another process"
    where = f"pid {info.get('pid', '?')}"
    if info.get("host") and info.get("host") != socket.gethostname():
        where += f" on {info['host']}"
    if info.get("since"):
        where += f", since {info['since']}"
    return f"{info.get('program') or 'another process'} ({where})"


def _parse(data: bytes) -> Optional[dict]:
    try:
        info = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    return info if isinstance(info, dict) else None


class FolderLock:
    """An exclusive lock of output folder ``folder`` for the run of ``program``.

    ``acquire()`` creates the folder if needed and takes the lock, or raises FolderInUseError
    (``<label> is in use by <program> (pid N, since T): ...``) at once, without waiting;
    ``release()`` (or leaving the ``with`` block) drops it and removes the lock file.

    Args:
        folder: the output folder.
        program: the holder's name in the other run's error ("msm-segment", "train_net.py").
        label: how the error names the folder (default ``output folder 'F'``).
    """

    def __init__(self, folder: str, *, program: str, label: Optional[str] = None):
        self.folder = str(folder)
        self.program = program
        self.label = label or f"output folder {self.folder!r}"
        self.path = os.path.join(self.folder, LOCK_NAME)
        self._fd: Optional[int] = None
        self._pid: Optional[int] = None
        self._key: Optional[Tuple[int, int]] = None

    # ------------------------------------------------------------------ public
    def acquire(self) -> "FolderLock":
        try:
            os.makedirs(self.folder, exist_ok=True)
            key = _folder_key(self.folder)
        except OSError as e:
            raise OutputWriteError(f"{self.label} cannot be created ({e.strerror or e}); choose another folder",
                                   code=e.errno) from e
        held = _HELD.get(key)
        if held is not None and held[0]._pid == os.getpid():  # this process holds it already
            held[1] += 1
            self._key = key
            return self
        if fcntl is None:
            self._acquire_exclusive_file()
        else:
            self._acquire_flock()
        self._pid, self._key = os.getpid(), key
        _HELD[key] = [self, 1]
        return self

    def release(self) -> None:
        key, self._key = self._key, None
        held = _HELD.get(key) if key is not None else None
        if held is None or held[0]._pid != os.getpid():  # not held, or inherited through fork
            return
        held[1] -= 1
        if held[1] > 0:
            return
        del _HELD[key]
        owner = held[0]
        try:  # remove the file while still holding the lock: a waiter then sees a new file
            os.remove(owner.path)
        except OSError:
            pass
        if owner._fd is not None:
            os.close(owner._fd)  # drops the flock
            owner._fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    # ------------------------------------------------------------------ the two ways to lock
    def _open(self, flags: int) -> int:
        flags |= os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            return os.open(self.path, flags, 0o666)
        except OSError as e:
            if os.path.islink(self.path):
                raise OutputWriteError(f"cannot lock {self.label}: {self.path} is a symbolic link, which is never "
                                       "followed; remove it", code=e.errno) from e
            if e.errno == errno.EEXIST:
                raise
            raise OutputWriteError(f"cannot lock {self.label}: cannot open {self.path} ({e.strerror or e}); "
                                   "choose another folder", code=e.errno) from e

    def _busy(self, fd: Optional[int]) -> FolderInUseError:
        info = None
        for _ in range(20):  # the holder writes its record right after locking: wait a moment for it
            info = _parse(os.pread(fd, 4096, 0)) if fd is not None else _parse(self._read())
            if info:
                break
            time.sleep(0.01)
        hint = "wait until it ends, or write elsewhere (two runs in one folder would mix their files)"
        if fcntl is None:
            hint += f"; if no such run is going, remove {self.path}"
        return FolderInUseError(f"{self.label} is in use by {_describe(info)}: {hint}")

    def _read(self) -> bytes:
        try:
            with open(self.path, "rb") as fh:
                return fh.read(4096)
        except OSError:
            return b""

    def _acquire_flock(self) -> None:
        for _ in range(100):
            fd = self._open(os.O_CREAT)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    os.close(fd)
                    raise OutputWriteError(f"cannot lock {self.label}: {e.strerror or e}", code=e.errno) from e
                error = self._busy(fd)
                os.close(fd)
                raise error from None
            try:  # the holder before may have removed the file between our open and our lock
                same = os.path.samestat(os.fstat(fd), os.stat(self.path, follow_symlinks=False))
            except OSError:
                same = False
            if not same:
                os.close(fd)
                continue
            left = _parse(os.pread(fd, 4096, 0))
            if left and left.get("pid") != os.getpid():
                # the kernel freed the lock, so its holder is gone without removing the file
                warnings.warn(f"{self.label}: took over the lock that {_describe(left)} left behind; that run "
                              "is no longer running (it was killed or crashed), so its files there may be "
                              "incomplete", UserWarning, stacklevel=4)
            self._fd = fd
            self._write_record(fd)
            return
        raise OutputWriteError(f"cannot lock {self.label}: {self.path} keeps being replaced")

    def _acquire_exclusive_file(self) -> None:
        try:
            fd = self._open(os.O_CREAT | os.O_EXCL)
        except FileExistsError:
            raise self._busy(None) from None
        self._fd = fd
        self._write_record(fd)

    def _write_record(self, fd: int) -> None:
        record = {"program": self.program, "pid": os.getpid(), "host": socket.gethostname(),
                  "since": datetime.datetime.now().strftime("%Y-%m-%d %H:%M:%S")}
        data = json.dumps(record).encode("utf-8")
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, data)


def hold_folder_lock(folder: str, *, program: str, label: Optional[str] = None) -> FolderLock:
    """Lock ``folder`` (``FolderLock.acquire``) until this process ends (a training run's
    output folder); taking it again in the same process is a no-op. Returns the lock."""
    lock = FolderLock(folder, program=program, label=label).acquire()
    atexit.register(lock.release)
    return lock
