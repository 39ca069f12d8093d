"""The exception types the command line prints on one line with exit status 2 (bad user
input; a worker process's death; a user's filter that raised, after its traceback), and
what every numeric input shares: the check and the conversion."""

import math
import numbers


class InputError(Exception):
    """Bad input: the message says what was wrong, where, and how to fix it."""


class OutputError(InputError):
    """A file that could not be written (a full disk, a read-only folder): the message
    names the file; it is no input's fault, so nothing prefixes an input's name to it."""


class ViewerStalled(InputError):
    """A Rerun viewer took the connection but not the data. rerun-sdk's gRPC client then
    waits for it without end on every way out, closing the stream or the interpreter's
    exit included, so the command line ends the process at once after saying so
    (``os._exit``); every file is written before anything is streamed."""


class NoResult(Exception):
    """A command that ran to its end has no result to give: a stress test none of whose
    cases completed (every one failed). The command line says so in one line, after the
    report, and exits with status 1, so that a script sees it."""


class WorkerDied(Exception):
    """A worker process ended without a result (killed by the out-of-memory killer, a
    crash in a library). Not bad input, so nothing names an input as its cause; the
    command line prints it on one line and exits with status 2, as for bad input.
    ``in_hand``: the piece of work it died on where that is known (one worker), else None;
    ``how``: how it died, in words (may be empty)."""

    def __init__(self, message: str, in_hand=None, how: str = ""):
        super().__init__(message)
        self.in_hand, self.how = in_hand, how


class UserFilterFailed(Exception):
    """A user's filter (``FILE.py:Class``) raised: ``args = (message, the traceback of its
    own code)``. The command line prints that traceback, then the message on one line, and
    exits with status 2: the fault is in that code, not ours."""

    def __init__(self, message: str, trace: str = ""):
        super().__init__(message, trace)
        self.message, self.trace = message, trace

    def __str__(self) -> str:
        return self.message


def one_line(text: str) -> str:
    """``text`` on one line: its line breaks (and the spaces around them) become one space
    (a message of a user's code may hold several lines; ours are said on one)."""
    import re

    return re.sub(r"\s*[\r\n]+\s*", " ", str(text)).strip()


def safe_str(exc: BaseException) -> str:
    """``str(exc)``, or its type's name if even that raises (a user's exception class)."""
    try:
        return str(exc)
    except Exception:
        return f"(a {type(exc).__name__} that cannot be printed)"


def short_repr(value, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters (a value that cannot be printed, one
    nested too deeply for one: said so), for an error line that quotes what it got."""
    try:
        text = repr(value)
    except Exception:  # RecursionError too
        return f"(a {type(value).__name__} that cannot be printed)"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def not_a_file(path) -> str | None:
    """Why ``path``, which is not a regular file nor a folder, cannot be read as one, when
    that is not simply that nothing is there (None): a link that leads nowhere, or a pipe."""
    import os

    if os.path.islink(path) and not os.path.exists(path):
        return "a symbolic link that leads to no file (broken, or a loop of links)"
    if os.path.exists(path):
        return "not a regular file (a pipe, socket or device)"
    return None


def is_finite_number(value) -> bool:
    """A finite real number (Python's or numpy's), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def plain_number(value):
    """A numpy number as Python's (what JSON and TOML can store); anything else as it is."""
    if isinstance(value, numbers.Integral) and not isinstance(value, (bool, int)):
        return int(value)
    if isinstance(value, numbers.Real) and not isinstance(value, (bool, int, float)):
        return float(value)
    return value


def expect_path(path, what: str, suffix: str | None = None):
    """``path`` as a :class:`~pathlib.Path`, for the Python API's file arguments:
    InputError unless it is a str or os.PathLike (and, with ``suffix``, ends in it, as the
    command line asks)."""
    import os
    from pathlib import Path

    if not isinstance(path, (str, os.PathLike)) or not str(os.fspath(path)).strip():
        raise InputError(f"{what}: expected a path (a str or pathlib.Path), got {short_repr(path)}")
    out = Path(path)
    if suffix is not None and out.suffix != suffix:
        raise InputError(f"{what}: '{path}' must end in {suffix}")
    return out


def expect_instance(value, cls: type, what: str, hint: str):
    """``value``, for the Python API's arguments: InputError unless it is a ``cls``; the
    message says what was given and ``hint``, how to get a ``cls``."""
    if not isinstance(value, cls):
        import os

        plain = isinstance(value, (str, bytes, int, float, os.PathLike)) or value is None  # worth quoting
        raise InputError(f"{what}: expected {with_article(cls.__name__)} ({hint}), "
                         f"got {short_repr(value) if plain else with_article(type(value).__name__)}")
    return value


def with_article(noun: str) -> str:
    """``noun`` with its indefinite article: "a Run", "an Estimates"."""
    return f"{'an' if noun[:1].lower() in 'aeiou' else 'a'} {noun}"


def failure_line(exc: BaseException) -> str:
    """The one line a command (the CLI's, a script's) ends with, exit status 2, for bad
    input (InputError), a user's filter that failed (UserFilterFailed: its traceback is
    printed to stderr first) or a file it could not foresee (OSError: the file and why)."""
    import sys

    if isinstance(exc, UserFilterFailed):
        print(exc.trace, end="", file=sys.stderr)
    if isinstance(exc, OSError):
        where = f"'{exc.filename}': " if exc.filename else ""
        return f"{where}{exc.strerror or exc}"
    return str(exc)
