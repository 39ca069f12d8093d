"""Run any filter over a Run's event stream and collect :class:`Estimates`.

A filter class (built-in, in ``FILTERS``, or a user's behind :class:`.external.ExternalFilter`)
provides: ``name``, ``Settings`` (a settings dataclass with
a ``period`` field), ``from_run(run, settings)``, ``predict(dt, v, omega, spans)`` (a step's
:class:`~.motion.StepInput` fields),
``update_frame(mast, ids, z)`` (returning the frame's ``ekf_core.FrameStats``),
``prepare(events)`` (what it computes ahead for a Run's events), optionally ``takes_time``
(True: ``predict`` and ``update_frame`` also get the event's time as a keyword ``t``, s;
a user's filter may want its clock) and ``own_time`` (s spent in the filter's own code so
far: then the steps' wall times are measured on it, not on the wall clock, leaving out the
testbed's checks of a user's filter), and the read-outs of
:class:`.readout.AnchoredPoses` (``pose_later()`` tokens that ``resolve_poses(tokens)``
turns into poses in one batch at the end, the cost spread over the steps' wall times),
``n_landmarks``, ``features_added``, ``readings_used``, ``rejected``,
``landmark_estimates()`` (the final map) and ``current_landmarks(ids)`` (those of ``ids``
in its state, as estimated now, in G; read after every frame for the Estimates'
per-frame landmark record, its time left out of the steps' wall times). It raises
``ekf_core.FilterDiverged`` when its numbers go bad.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..progress import progress_bar
from .ekf_core import CAPACITY_GROWTH, SCRATCH_ROOM
from .estimates import Estimates
from .events import FrameEvent, filter_events
from .filter_steps import FilterSteps
from .registry import FILTERS, filter_class, use_filter
from .settings import settings_of_filter


def period_too_long(period: float, duration: float) -> InputError:
    """The error for a filter period that leaves no filter step in a Run of ``duration`` s."""
    return InputError(f"filter setting 'period' = {period} s: no filter step fits in the Run's {duration:g} s; "
                      "use a shorter period")


MEMORY_FRACTION = 0.8  # of the machine's memory, at most, for the filter's covariance


def check_memory(run, name: str, landmarks: int | None = None) -> None:
    """Raise InputError if the covariance over every landmark the Run sees (or over
    ``landmarks``, where the Run is not made yet) cannot fit in
    memory: EKF-SLAM's state and the submap filters' global map hold all of them (a user's
    filter is not checked). Counted:
    8-byte n x n entries, the most of: EKF-SLAM's buffer with room to grow
    ``CAPACITY_GROWTH`` (2) times in each dimension (4), the old one while it grows (1) and
    the work array of an update's product (``SCRATCH_ROOM``, 1.44), 6.44 in all; a submap
    filter's global map (4), the copy its final read-out joins the last submap into (1)
    and that join's product (1), 6."""
    import os

    if name not in FILTERS:  # a user's filter: its memory is its own
        return
    n_seen = len(np.unique(run.cam_landmark)) if landmarks is None else int(landmarks)
    copies = max(CAPACITY_GROWTH**2 + 1 + SCRATCH_ROOM, CAPACITY_GROWTH**2 + 2)
    need = 8.0 * (8 + 3 * n_seen) ** 2 * copies
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on this platform: no check
        return
    if need > MEMORY_FRACTION * total:
        seen, fix = ("seen", "use fewer landmarks") if landmarks is None else (
            "in the world (the Run's are not known yet)",
            "use fewer landmarks, or run the filters on the finished Run, where only the landmarks it sees count")
        raise InputError(f"filter '{name}': {n_seen} landmarks {seen} need about {need / 2**30:.0f} GiB for the "
                         f"covariance, more than the {MEMORY_FRACTION * total / 2**30:.0f} GiB a filter may use "
                         f"({MEMORY_FRACTION:.0%} of this machine's {total / 2**30:.0f} GiB); {fix}")


@np.errstate(all="ignore")  # a Run's extreme values overflow in places: the filters' checks say so, once
def run_filter(run, name: str = "ekf", settings=None, events=None, progress: bool = False) -> Estimates:
    """Run filter ``name`` (a built-in's name, a user's ``FILE.py:Class``, or that class:
    :mod:`.external`) over ``run`` (or over ``events``, an iterable of filter events,
    e.g. from a live source). Divergence stops the run and returns the steps so far with
    ``diverged=True`` and the reason in ``message``. ``progress``: a bar over the events
    on a terminal, moved at each camera frame (between the steps: not in their wall times)."""
    from ..run import expect_run

    expect_run(run, "run_filter: run")
    if not isinstance(name, (str, type)):
        raise InputError(f"unknown filter {name!r}: a filter is a built-in's name, FILE.py:Class or a class")
    name = use_filter(name)
    cls = filter_class(name)
    s = settings_of_filter(cls.Settings, settings)
    check_memory(run, name)
    steps = FilterSteps(cls.from_run(run, s), name, s, run.start_time)
    bar = None
    try:
        if events is None:
            events = list(filter_events(run, s.period))
            if not any(not isinstance(ev, FrameEvent) for ev in events):
                raise period_too_long(s.period, run.duration)
            steps.prepare(events)  # the state-free motion, computed ahead
        bar = progress_bar(progress, len(events) if isinstance(events, list) else None, name, "event")
        shown = 0  # events the bar has counted
        for i, ev in enumerate(events):
            steps.feed(ev)
            if steps.diverged:
                break
            if bar is not None and isinstance(ev, FrameEvent):
                bar.update(i + 1 - shown)
                shown = i + 1
    finally:
        if bar is not None:
            bar.close()
    return steps.finish(run)
