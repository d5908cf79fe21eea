"""Writing output files atomically: each goes to a temporary file in the same folder, then is
renamed over the target, so a failed write (full disk, quota, lost mount) leaves no
half-written file, and every failure raises OutputWriteError naming the file."""
from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Callable, IO

import cv2
import numpy as np

from .errors import UserFacingError


class OutputWriteError(UserFacingError, OSError):
    """A file or folder that could not be written; the message names it."""


def write_through_temporary(path: str, write_fn: Callable[[IO[bytes]], Any]) -> None:
    """Write ``path`` through ``write_fn(binary file)`` into a temporary beside it (fsynced),
    then rename it over ``path`` (atomic on POSIX). On any error the temporary is removed,
    ``path`` is unchanged and the error is raised as it is (callers translate it)."""
    path = str(path)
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
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def atomic_write(path: str, write_fn: Callable[[IO[bytes]], Any]) -> None:
    """Write ``path`` through ``write_fn(binary file)`` into a temporary file, then rename it;
    an OS error raises OutputWriteError naming ``path``."""
    try:
        write_through_temporary(path, write_fn)
    except OSError as e:
        if isinstance(e, OutputWriteError):
            raise
        raise OutputWriteError(f"cannot write {str(path)!r}: {e.strerror or e}") from e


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


def write_json(path: str, obj: Any) -> None:
    """json.dump ``obj`` to ``path`` atomically."""
    data = json.dumps(obj).encode("utf-8")
    atomic_write(path, lambda fh: fh.write(data))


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
