"""Errors the user can fix, and how the command-line tools report them: one line that names
the file, key or value and says what to do, without a Python traceback (``--debug`` shows it)."""
import contextlib
import sys
from typing import Iterator

__all__ = ["UserFacingError", "UserInputError", "report_user_errors"]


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


@contextlib.contextmanager
def report_user_errors(prog: str, *, debug: bool = False, exit_code: int = 2) -> Iterator[None]:
    """Report a ``UserFacingError`` (or ``FileNotFoundError``) raised inside as
    ``<prog>: error: <headline>`` on stderr and exit with ``exit_code``.

    Any other exception (a bug) keeps its traceback, and ``debug=True`` re-raises every
    error with its traceback. A worker started by ``launch`` that stopped this way already
    printed its message: the parent then exits with the same status, silently.
    """
    try:
        yield
    except (UserFacingError, FileNotFoundError) as e:
        if debug:
            raise
        if isinstance(e, UserFacingError):
            details, headline = e.details(), e.headline()
        else:
            details, headline = "", str(e)
        if details:
            print(details, file=sys.stderr)
        print(f"{prog}: error: {headline}", file=sys.stderr, flush=True)
        raise SystemExit(exit_code) from None
    except Exception as e:
        from torch.multiprocessing import ProcessExitedException

        if isinstance(e, ProcessExitedException) and e.exit_code == exit_code and not debug:
            raise SystemExit(exit_code) from None
        raise
