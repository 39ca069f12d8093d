"""Worker processes for many independent runs (Table 2's seeds, a stress test's cases)."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys


@contextlib.contextmanager
def pool_deaf_to_interrupts(jobs: int):
    """A process pool whose workers ignore Ctrl-C (SIGINT reaches the whole process group),
    terminated on leaving the block, however it is left: the parent alone handles Ctrl-C.

    Forked on Linux: a forked worker has nothing to import, and it starts
    with SIGINT blocked, as the parent holds it while it makes the pool, until its
    initializer ignores it (a spawned one would first spend a second in imports that
    Ctrl-C cuts short). The parent unblocks it once the pool exists, inside the block that
    terminates it, so a Ctrl-C meanwhile arrives then: a pool cut short while it starts
    its workers would leave them waiting for work for ever. Elsewhere spawned (macOS: a
    forked process may crash in its system libraries), ignoring Ctrl-C once started."""
    method = "fork" if sys.platform.startswith("linux") else "spawn"
    mask = getattr(signal, "pthread_sigmask", lambda how, signals: None)  # none on Windows
    pool = None
    mask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        pool = multiprocessing.get_context(method).Pool(jobs, initializer=_ignore_interrupts)
        mask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending Ctrl-C arrives here, the pool set
        yield pool
    finally:
        mask(signal.SIG_UNBLOCK, {signal.SIGINT})  # if making the pool failed
        if pool is not None:
            pool.terminate()  # every result is in, or the caller stopped: the workers go at once
            pool.join()


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the pool ends its workers by SIGTERM: no handler of the parent's


def default_jobs() -> int:
    """Worker processes to use by default: the machine's cores, at most 4."""
    return max(1, min(4, (os.cpu_count() or 1)))
