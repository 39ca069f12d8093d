"""Worker processes for many independent runs (Table 2's seeds, a stress test's cases)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from .errors import WorkerDied


def in_workers(func, work: list, jobs: int, *, ordered: bool = True, what: str = "case", resumes: bool = False,
               describe=None):
    """Yield ``func(w)`` for every ``w`` of ``work`` from ``jobs`` worker processes: in the
    order of ``work``, or as they finish (``ordered=False``). ``what`` names one piece of
    work in the message of a worker's death; ``resumes``: the caller keeps what finished,
    so rerunning resumes (the message says so); ``describe(w)``: names a piece of work, for
    the message of a death with one worker, where the piece in hand is known.

    The workers ignore Ctrl-C (SIGINT reaches the whole process group): the parent alone
    handles it, and however the iteration ends (done, an error, Ctrl-C, SIGTERM, the
    generator closed) the workers are stopped at once. A worker that dies raises
    :class:`WorkerDied` (``multiprocessing.Pool`` would start another and wait for the
    lost task for ever).

    Forked on Linux: a forked worker has nothing to import, and it starts with SIGINT
    blocked, as the parent holds it while the workers are forked (at the first submit),
    until their initializer ignores it; a spawned one would first spend a second in
    imports that Ctrl-C cuts short. The parent unblocks it once the work is submitted, so a
    Ctrl-C meanwhile arrives then. Elsewhere spawned (macOS: a forked process may crash in
    its system libraries), ignoring Ctrl-C once started."""
    method = "fork" if sys.platform.startswith("linux") else "spawn"
    mask = getattr(signal, "pthread_sigmask", lambda how, signals: None)  # none on Windows
    executor, workers, finished = None, [], False
    mask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        executor = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context(method),
                                       initializer=_ignore_interrupts, initargs=(os.getpid(),))
        futures = [executor.submit(func, w) for w in work]
        workers = _processes_of(executor)
        mask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending Ctrl-C arrives here
        for future in (futures if ordered else as_completed(futures)):
            try:
                result = future.result()
            except BrokenProcessPool:
                lost = [w for f, w in zip(futures, work) if not f.done() or f.exception() is not None]
                in_hand = lost[0] if jobs == 1 and lost else None  # one worker takes the work in order
                named = describe(in_hand) if in_hand is not None and describe is not None else None
                how = _how_it_died(workers)
                raise WorkerDied(_death_message(how, what, resumes, jobs, named), in_hand, how) from None
            yield result
        finished = True
    finally:
        mask(signal.SIG_UNBLOCK, {signal.SIGINT})  # if making the pool failed
        if executor is not None:
            # (an error or SIGTERM during the submits comes before the table is read above)
            workers = workers or _processes_of(executor)
            if not finished:  # the caller stopped (an error, Ctrl-C): the workers go now
                for w in workers:
                    if w.is_alive():
                        w.terminate()
            # the executor's thread joins the workers; joining them here as well would race
            # it for their exit status (the loser reads "still running")
            executor.shutdown(wait=True, cancel_futures=True)


def _processes_of(executor) -> list:
    """The executor's worker processes, to stop them at once: shutdown() alone waits for
    the running ones (Python 3.14 has terminate_workers(); until then, the executor's own
    table, which fork fills at the first submit)."""
    return list((getattr(executor, "_processes", None) or {}).values())


def _how_it_died(workers) -> str:
    """``killed by SIGKILL: out of memory?`` and the like, or ``""``."""
    # the executor's thread reaps the workers (and stops the rest by SIGTERM) and sets
    # their exit codes as it does: wait for those a moment, rather than racing it to reap
    deadline = time.monotonic() + 2.0
    while any(w.exitcode is None for w in workers) and time.monotonic() < deadline:
        time.sleep(0.02)
    # name the first death that is not one of the executor's SIGTERMs
    codes = sorted((w.exitcode for w in workers if w.exitcode not in (None, 0)), key=lambda c: c == -signal.SIGTERM)
    how = ""
    if (not codes or codes[0] == -signal.SIGTERM) and any(w.exitcode == 0 for w in workers):
        who = "it" if len(workers) == 1 else "one"
        how = f"{who} ended by itself, exit status 0, with work in hand: code that calls os._exit?"
    elif codes and codes[0] < 0:
        name = signal.Signals(-codes[0]).name if -codes[0] in signal.valid_signals() else f"signal {-codes[0]}"
        how = f"killed by {name}" + (": out of memory?" if codes[0] == -signal.SIGKILL else "")
    elif codes:
        how = f"exit status {codes[0]}"
    return how


def _death_message(how: str, what: str, resumes: bool, jobs: int = 2, in_hand: str | None = None) -> str:
    kept = f"the {what}s finished so far are kept, so rerunning resumes; " if resumes else ""
    rerun = ("rerun the command" if jobs == 1 else  # one worker: its error, if it had one, would have come back
             f"rerun the command, with --jobs 1 to see the failing {what}'s own error")
    during = f" on {in_hand}" if in_hand else f" before every {what} was done"
    return f"a worker process died{f' ({how})' if how else ''}{during}; {kept}{rerun}"


def _ignore_interrupts(parent: int | None = None) -> None:
    """A worker's start: Ctrl-C is the parent's; SIGTERM ends it; and on Linux it gets
    SIGTERM when the parent dies, however (a ``kill -9``, the out-of-memory killer), so that
    it does not wait for work for ever, holding its memory."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent ends its workers by SIGTERM: no handler of the parent's
    if sys.platform.startswith("linux") and parent is not None:
        _end_with_parent(parent)


def _end_with_parent(parent: int) -> None:
    """``prctl(PR_SET_PDEATHSIG, SIGTERM)``: this process gets SIGTERM when the thread that
    made it ends (the parent's main thread, which submits the work); if the parent died
    before this ran, it ends now."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # no prctl (another libc): the worker keeps the old behaviour
        return
    if os.getppid() != parent:
        os._exit(1)


def default_jobs() -> int:
    """Worker processes to use by default: the cores this process may run on (a cluster
    job's allocation, not the node's), at most 4."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(4, cores))
