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

import dataclasses
import time

import numpy as np

from ..errors import InputError, UserFilterFailed, one_line, safe_str
from ..progress import progress_bar
from .ekf_core import CAPACITY_GROWTH, SCRATCH_ROOM, FilterDiverged
from .estimates import MAX_ESTIMATE, Estimates
from .events import FrameEvent, filter_events
from .external import ExternalFilter
from .registry import FILTERS, filter_class, use_filter
from .settings import make_settings


def period_too_long(period: float, duration: float) -> InputError:
    """The error for a filter period that leaves no filter step in a Run of ``duration`` s."""
    return InputError(f"filter setting 'period' = {period} s: no filter step fits in the Run's {duration:g} s; "
                      "use a shorter period")


MEMORY_FRACTION = 0.8  # of the machine's memory, at most, for the filter's covariance


def check_memory(run, name: str) -> None:
    """Raise InputError if the covariance over every landmark the Run sees cannot fit in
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
    n_seen = len(np.unique(run.cam_landmark))
    copies = max(CAPACITY_GROWTH**2 + 1 + SCRATCH_ROOM, CAPACITY_GROWTH**2 + 2)
    need = 8.0 * (8 + 3 * n_seen) ** 2 * copies
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on this platform: no check
        return
    if need > MEMORY_FRACTION * total:
        raise InputError(f"filter '{name}': {n_seen} landmarks seen need about {need / 2**30:.0f} GiB for the "
                         f"covariance, more than the {MEMORY_FRACTION * total / 2**30:.0f} GiB a filter may use "
                         f"({MEMORY_FRACTION:.0%} of this machine's {total / 2**30:.0f} GiB); use fewer landmarks")


PERIOD_TOL = 1e-6  # s: a filter step's length against the period (the grid's times are sums of floats)


@np.errstate(all="ignore")  # a Run's extreme values overflow in places: the filters' checks say so, once
def run_filter(run, name: str = "ekf", settings=None, events=None, progress: bool = False) -> Estimates:
    """Run filter ``name`` (a built-in's name, a user's ``FILE.py:Class``, or that class:
    :mod:`.external`) over ``run`` (or over ``events``, an iterable of filter events,
    e.g. from a live source). Divergence stops the run and returns the steps so far with
    ``diverged=True`` and the reason in ``message``. ``progress``: a bar over the events
    on a terminal, moved at each camera frame (its cost, about 0.4 us a frame between
    refreshes, is in the steps' wall times)."""
    from ..run import expect_run

    expect_run(run, "run_filter: run")
    if not isinstance(name, (str, type)):
        raise InputError(f"unknown filter {name!r}: a filter is a built-in's name, FILE.py:Class or a class")
    name = use_filter(name)
    cls = filter_class(name)
    s = make_settings(cls.Settings, settings)
    check_memory(run, name)
    flt = cls.from_run(run, s)
    rows: dict[str, list] = {k: [] for k in ("t", "pose", "pose_cov", "n_lm", "added", "used", "wall")}
    seen: dict[str, list] = {k: [] for k in ("frame", "ids", "pos", "cov")}  # after each frame
    diverged, message = False, ""
    t_now = grid_t = run.start_time  # grid_t: where the last filter step ended
    pending = None  # time of a finished step, recorded once its frames are in
    # a user's filter is timed in its own methods (own_time), the testbed's checks of it left out
    clock = (lambda: flt.own_time) if hasattr(flt, "own_time") else time.perf_counter
    tick = clock()

    peak = 0  # landmarks in the filtered state at the step's frames (before any join)

    def record(t: float) -> None:
        nonlocal tick, peak
        rows["pose"].append(flt.pose_later())  # a token: resolved with the others at the end
        now = clock()
        for key, val in (("t", t), ("n_lm", max(peak, flt.n_landmarks)), ("added", flt.features_added),
                         ("used", flt.readings_used), ("wall", now - tick)):
            rows[key].append(val)
        tick = now
        peak = 0

    timed = bool(getattr(flt, "takes_time", False))
    bar = None
    try:
        if events is None:
            events = list(filter_events(run, s.period))
            if not any(not isinstance(ev, FrameEvent) for ev in events):
                raise period_too_long(s.period, run.duration)
            flt.prepare(events)  # the state-free motion, computed ahead
        bar = progress_bar(progress, len(events) if isinstance(events, list) else None, name, "event")
        shown = 0  # events the bar has counted
        for i, ev in enumerate(events):
            t_now = ev.t
            if isinstance(ev, FrameEvent):
                stats = flt.update_frame(ev.mast, ev.ids, ev.z, t=ev.t) if timed else \
                    flt.update_frame(ev.mast, ev.ids, ev.z)
                peak = max(peak, stats.landmarks)
                before = clock()
                ids, pos, cov = flt.current_landmarks(ev.ids)
                for key, val in (("frame", np.full(len(ids), ev.index)), ("ids", ids), ("pos", pos), ("cov", cov)):
                    seen[key].append(val)
                tick += clock() - before  # a read-out for the record, not the filter's work
                if bar is not None:
                    bar.update(i + 1 - shown)
                    shown = i + 1
                continue
            if pending is not None:
                t_now = pending  # a read-out that fails names its step's time
                record(pending)
                pending, t_now = None, ev.t
            step = ev.step
            if timed:
                flt.predict(step.dt, step.v, step.omega, step.spans, t=ev.t)
            else:
                flt.predict(step.dt, step.v, step.omega, step.spans)
            if ev.record:
                if abs(ev.t - grid_t - s.period) > PERIOD_TOL:  # events of another period than the settings'
                    raise InputError(f"run_filter: the events' filter steps end {ev.t - grid_t:.6g} s apart (at t = "
                                     f"{ev.t:.6g} s) but the settings' period is {s.period:g} s; make the events "
                                     "with filter_events(run, period) of the settings' period")
                pending = grid_t = ev.t
        if pending is not None:
            t_now = pending
            record(pending)
    except FilterDiverged as exc:
        diverged, message = True, f"{name} diverged at t = {t_now:.3f} s: {one_line(safe_str(exc))}"
    except UserFilterFailed as exc:  # a user's filter raised or broke the contract: when, for its author
        exc.message = f"{exc.message} (at t = {t_now:.3f} s)"
        raise
    finally:
        if bar is not None:
            bar.close()
    if rows["pose"]:  # the batched read-outs' time is spread over the steps
        rows["pose"], rows["pose_cov"] = flt.resolve_poses(rows["pose"])
        spent = clock() - tick
        rows["wall"] = [w + spent / len(rows["wall"]) for w in rows["wall"]]
    try:
        try:
            ids, pos, cov = flt.landmark_estimates()
        except FilterDiverged as exc:  # the final read-out (a submap filter's last join) can fail too
            ids, pos, cov = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
            if not diverged:
                diverged, message = True, f"{name} diverged in the final landmark read-out: {exc}"
        rejected = int(flt.rejected)
    except UserFilterFailed as exc:  # when, for its author, as for the steps
        exc.message = f"{exc.message} (in the final read-out, after t = {t_now:.3f} s)"
        raise
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(cov))) or (len(pos) and np.abs(pos).max() > MAX_ESTIMATE):
        ids, pos, cov = ids[:0], np.zeros((0, 3)), np.zeros((0, 3, 3))  # what an Estimates file may not hold
    K = len(rows["t"])
    return Estimates(
        filter_name=name,
        t=np.array(rows["t"], dtype=float),
        pose=np.array(rows["pose"], dtype=float).reshape(K, 6),
        pose_cov=np.array(rows["pose_cov"], dtype=float).reshape(K, 6, 6),
        landmarks_in_state=np.array(rows["n_lm"], dtype=np.int64),
        features_added=np.array(rows["added"], dtype=np.int64),
        readings_used=np.array(rows["used"], dtype=np.int64),
        step_wall_time=np.array(rows["wall"], dtype=float),
        landmark_ids=ids, landmark_pos=pos, landmark_cov=cov,
        seen_frame=_stacked(seen["frame"], (), np.int64), seen_landmark=_stacked(seen["ids"], (), np.int64),
        seen_pos=_stacked(seen["pos"], (3,), float), seen_cov=_stacked(seen["cov"], (3, 3), float),
        settings=dataclasses.asdict(s), diverged=diverged, message=message,
        rejected_readings=rejected, run_seed=int(run.seed), run_world_seed=int(run.world_seed),
        run_fingerprint=run.fingerprint,
        filter_source={"spec": cls.spec, "sha256": cls.sha256, "packages": dict(cls.packages)}
        if issubclass(cls, ExternalFilter) else None,
    )


def _stacked(parts: list, trailing: tuple, dtype) -> np.ndarray:
    """The per-frame arrays in ``parts`` as one (n, *trailing) array (empty if none)."""
    return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + trailing, dtype=dtype)
