"""Errors the user can fix, and the one error boundary of the command-line tools: a user
error ends in one line that names the file, key or value and says what to do, without a
Python traceback; a bug keeps its traceback; ``--debug`` (or ``MSM_DEBUG=1`` in the
environment) shows the traceback of every error."""
import builtins
import contextlib
import os
import signal
import sys
import threading
from typing import Iterator, Optional, Tuple

__all__ = ["DEBUG_ENV", "Terminated", "UserFacingError", "UserInputError", "debug_requested", "report_user_errors",
           "sigterm_as_interrupt"]

DEBUG_ENV = "MSM_DEBUG"
INTERRUPTED_EXIT_CODE = 130  # 128 + SIGINT, as a shell reports a Ctrl-C


class UserFacingError(Exception):
    """Raised for a mistake in the user's input or surroundings (a file, a config key or value,
    a full disk); the message says what is wrong and what to do.

    ``headline()`` is that message on one line; ``details()`` holds optional further lines
    (e.g. every mismatched key), which ``report_user_errors`` prints above the headline.
    """

    def headline(self) -> str:
        lines = str(self).splitlines()
        return lines[0] if lines else type(self).__name__

    def details(self) -> str:
        return "\n".join(str(self).splitlines()[1:])


class UserInputError(UserFacingError, ValueError):
    """A value the user gave (on the command line, in a config or as a file) cannot be used."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a job scheduler, a container stopping), raised where the program is
    as a Ctrl-C is, so that the same cleanup runs (``sigterm_as_interrupt``)."""

    signum = signal.SIGTERM


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) instead of killing the
    process on the spot: files being written are cleaned up as after Ctrl-C, and
    ``report_user_errors`` ends the tool with ``<tool>: interrupted (SIGTERM)``, exit 143.
    Only in the main thread (elsewhere the block runs as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum, frame):
        raise Terminated()

    old = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def debug_requested(debug: bool = False) -> bool:
    """``debug``, or ``MSM_DEBUG`` set to anything but "" or "0"."""
    return bool(debug) or os.environ.get(DEBUG_ENV, "") not in ("", "0")


_TRACEBACK = "Traceback (most recent call last):\n"


def _from_worker(e: BaseException) -> Optional[Tuple[Optional[type], str]]:
    """For an error that torch re-raised from a DataLoader worker ("Caught X in DataLoader
    worker process N. Original Traceback ...") or from a process started by ``launch``
    ("-- Process N terminated with the following error: Traceback ..."), the original class
    (None when it cannot be imported) and message; None for any other error."""
    text = str(e)
    from_loader = text.startswith("Caught ") and f"\nOriginal {_TRACEBACK}" in text
    from_process = "terminated with the following error:\n" + _TRACEBACK in text
    if not (from_loader or from_process):
        return None
    lines = text.rsplit(_TRACEBACK, 1)[1].splitlines()
    i = 0
    while i < len(lines) and (not lines[i] or lines[i].startswith(" ")):  # the frames
        i += 1
    name, _, message = "\n".join(lines[i:]).partition(": ")
    cls = getattr(builtins, name, None)
    if "." in name:
        import pydoc  # the standard library's dotted-name lookup: utils imports nothing above it

        try:
            cls = pydoc.locate(name)
        except Exception:  # noqa: BLE001 - a class that is not importable here
            cls = None
    return (cls if isinstance(cls, type) else None), message


def _is_user_error(cls: Optional[type]) -> bool:
    return cls is not None and issubclass(cls, (UserFacingError, FileNotFoundError))


def _report(prog: str, details: str, headline: str, exit_code: int) -> None:
    if details:
        print(details, file=sys.stderr)
    print(f"{prog}: error: {headline}", file=sys.stderr, flush=True)
    raise SystemExit(exit_code) from None


@contextlib.contextmanager
def report_user_errors(prog: str, *, debug: bool = False, exit_code: int = 2) -> Iterator[None]:
    """The error boundary of a command-line tool ``prog``.

    - A ``UserFacingError`` (or ``FileNotFoundError``) raised inside, also one that a
      DataLoader worker raised, is printed as ``<prog>: error: <headline>`` on stderr (its
      ``details()`` above it), and the tool exits with ``exit_code``.
    - Ctrl-C (KeyboardInterrupt) prints ``<prog>: interrupted`` and exits with 130; SIGTERM
      inside ``sigterm_as_interrupt`` prints ``<prog>: interrupted (SIGTERM)`` and exits with
      143 (128 + 15, as a shell reports it).
    - Any other exception (a bug) keeps its traceback.
    - ``debug=True`` or ``MSM_DEBUG=1`` re-raises every error with its traceback.

    A worker started by ``launch`` that stopped this way already printed its message: the
    parent then exits with the same status, silently.
    """
    debug = debug_requested(debug)
    try:
        yield
    except KeyboardInterrupt as e:
        if debug:
            raise
        if isinstance(e, Terminated):
            print(f"\n{prog}: interrupted (SIGTERM)", file=sys.stderr, flush=True)
            raise SystemExit(128 + int(Terminated.signum)) from None
        print(f"\n{prog}: interrupted", file=sys.stderr, flush=True)
        raise SystemExit(INTERRUPTED_EXIT_CODE) from None
    except Exception as e:
        if debug:
            raise
        worker = _from_worker(e)
        if worker is not None:
            cls, message = worker
            if _is_user_error(cls):
                lines = message.splitlines() or [cls.__name__]
                _report(prog, "\n".join(lines[1:]), lines[0], exit_code)
            raise
        if isinstance(e, UserFacingError):
            _report(prog, e.details(), e.headline(), exit_code)
        if isinstance(e, FileNotFoundError):
            _report(prog, "", str(e), exit_code)
        from torch.multiprocessing import ProcessExitedException

        if isinstance(e, ProcessExitedException) and e.exit_code in (exit_code, INTERRUPTED_EXIT_CODE):
            raise SystemExit(e.exit_code) from None
        raise
