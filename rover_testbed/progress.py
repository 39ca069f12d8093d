"""Progress for long runs (simulation, filters, Table 2's seeds, a stress test's cases):
a bar on a terminal; where stderr is not one (a cluster job's log, CI), none, or for the
runs that take hours (``log_lines``) a plain line now and then; nothing when not asked for."""

from __future__ import annotations

import sys
import time

LOG_INTERVAL_S = 60.0  # at most one plain line a minute where stderr is not a terminal


def progress_bar(enabled: bool, total: int | None, desc: str, unit: str, initial: int = 0,
                 log_lines: bool = False):
    """A tqdm bar that leaves no line behind, or None when ``enabled`` is false. The
    caller updates it and closes it (before printing an error, so the error gets its own
    line). ``initial``: work already done (a resumed run), which the rate and the time left
    do not count. ``log_lines``: where stderr is not a terminal, a :class:`LogLines`
    instead of nothing."""
    if not enabled:
        return None
    if log_lines and not _is_terminal(sys.stderr):
        return LogLines(total, desc, unit, initial)
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, leave=False, mininterval=0.5, disable=None, initial=initial)


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # closed, or not a file
        return False


class LogLines:
    """The bar's ``update`` / ``close`` as plain lines on stderr for a log file: at most one
    every :data:`LOG_INTERVAL_S` (``stress: 12/40 cases (30 %), 0:14:05 elapsed, about
    0:32:52 left``), the first after that long, so a short run writes none, and a last
    one at ``close`` only after one was written. The time left is from this run's own
    rate (``initial`` work, done before it, left out)."""

    def __init__(self, total, desc: str, unit: str, initial: int = 0, clock=time.monotonic, stream=None):
        self.total, self.desc, self.unit, self.initial = total, desc, unit, initial
        self.n, self._clock, self._stream = initial, clock, stream
        self._start = self._last = clock()
        self._written = False

    def update(self, k: int = 1) -> None:
        self.n += k
        if self._clock() - self._last >= LOG_INTERVAL_S:
            self._write()

    def close(self) -> None:
        if self._written:
            self._write()

    def _write(self) -> None:
        now = self._clock()
        self._last, self._written = now, True
        elapsed = now - self._start
        line = f"{self.desc}: {self.n}"
        if self.total:
            line += f"/{self.total} {self.unit}s ({100 * self.n / self.total:.0f} %)"
        else:
            line += f" {self.unit}s"
        line += f", {_hms(elapsed)} elapsed"
        done_here = self.n - self.initial
        if self.total and 0 < done_here and self.n < self.total:
            line += f", about {_hms(elapsed / done_here * (self.total - self.n))} left"
        print(line, file=self._stream or sys.stderr, flush=True)


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
