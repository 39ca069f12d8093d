"""Standard output that a command's failure to write does not stop (the command line's,
and the benchmark scripts')."""

from __future__ import annotations

import contextlib
import os
import sys


class GuardedStdout:
    """``sys.stdout`` for the length of a command: a failed write (the reader gone, as with
    ``| head``; a full device) does not stop the command, which still writes the files it
    was asked for; the rest of the output goes to ``os.devnull`` and ``lost`` holds the
    error. Everything else is the real stream's."""

    def __init__(self, inner):
        self.inner = inner
        self.lost: Exception | None = None

    def _lose(self, exc: Exception) -> None:
        self.lost = exc
        with contextlib.suppress(AttributeError, ValueError, OSError):  # a stream without a file (a test's)
            target = self.inner.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(null, target)  # what the stream still buffers goes there, at exit too
            finally:
                os.close(null)

    def write(self, text: str) -> int:
        if self.lost is None:
            try:
                return self.inner.write(text)
            except (OSError, ValueError) as exc:  # ValueError: a stream closed meanwhile
                self._lose(exc)
        return len(text)

    def writelines(self, lines) -> None:
        for line in lines:
            self.write(line)

    def flush(self) -> None:
        if self.lost is None:
            try:
                self.inner.flush()
            except (OSError, ValueError) as exc:
                self._lose(exc)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def failure(self) -> str | None:
        """What to say of the output lost, or None: nothing was lost, or the reader went
        away (``| head``: its business, no error)."""
        if self.lost is None or isinstance(self.lost, BrokenPipeError):
            return None
        return f"could not write to standard output ({getattr(self.lost, 'strerror', None) or self.lost})"


class _NoStdout:
    """The guard where there is no stdout at all (fd 1 closed at start: Python's ``print``
    then writes nothing): nothing to lose."""

    @staticmethod
    def failure() -> None:
        return None


@contextlib.contextmanager
def guarded_stdout():
    """``sys.stdout`` guarded (:class:`GuardedStdout`) for the block, flushed and put back
    after it; yields the guard (where there is no stdout at all, one whose ``failure()``
    is None)."""
    inner = sys.stdout
    if inner is None:
        yield _NoStdout()
        return
    guard = sys.stdout = GuardedStdout(inner)
    try:
        yield guard
    finally:
        guard.flush()  # guarded: a reader gone is not said at exit either
        sys.stdout = inner


def run_guarded(fn, *args):
    """``fn(*args)`` with stdout guarded: ``(result, ended, why)``, ``ended`` the SystemExit
    it raised (argparse's --help and --version, a usage error; None where it returned) and
    ``why`` what :meth:`GuardedStdout.failure` says of the output."""
    result = ended = None
    with guarded_stdout() as out:
        try:
            result = fn(*args)
        except SystemExit as exc:
            ended = exc
    return result, ended, out.failure()


def exit_status(ended: SystemExit) -> int:
    """The exit status a SystemExit gives (argparse's --help: 0; None is 0, a message 1)."""
    return ended.code if isinstance(ended.code, int) else int(ended.code is not None)
