"""Standard output that a command's failure to write does not stop (the command line's,
and the benchmark scripts')."""

from __future__ import annotations

import contextlib
import os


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
