"""Logging set-up: console on the main process, a log file per process."""
import functools
import logging
import os
import sys
from typing import Optional

from .file_io import open_for_append


class _AppendingFileHandler(logging.FileHandler):
    """A FileHandler that opens its file with ``open_for_append``: a symbolic link planted at
    ``log.txt`` is refused (OutputWriteError), never appended through."""

    def _open(self):
        return open_for_append(self.baseFilename)


@functools.lru_cache()  # the same logger is set up once, however often this is called
def setup_logger(
    output: Optional[str] = None,
    *,
    distributed_rank: int = 0,
    name: str = "msm_plugin",
    level: int = logging.DEBUG,
) -> logging.Logger:
    """Configure the logger ``name`` and return it.

    Args:
        output: a folder (the log goes to ``output/log.txt``) or a file path ending in
            .txt/.log; rank r > 0 writes to ``<file>.rank<r>``. None: console only.
        distributed_rank: only rank 0 logs to the console.
        name: logger name; its children (``name.engine`` ...) share the handlers.
        level: the logger's level; the console shows INFO and above.
    """
    logger = logging.getLogger(name)
    logger.setLevel(level)
    logger.propagate = False
    fmt = logging.Formatter(
        "[%(asctime)s %(name)s %(levelname)s]: %(message)s", datefmt="%m/%d %H:%M:%S"
    )
    if distributed_rank == 0:
        console = logging.StreamHandler(stream=sys.stdout)
        console.setLevel(logging.INFO)
        console.setFormatter(fmt)
        logger.addHandler(console)
    if output is not None:
        filename = output if output.endswith((".txt", ".log")) else os.path.join(output, "log.txt")
        if distributed_rank > 0:
            filename = f"{filename}.rank{distributed_rank}"
        os.makedirs(os.path.dirname(os.path.abspath(filename)), exist_ok=True)
        handler = _AppendingFileHandler(filename)
        handler.setLevel(logging.DEBUG)
        handler.setFormatter(fmt)
        logger.addHandler(handler)
    return logger
