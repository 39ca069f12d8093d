"""One filter fed its events one at a time, and the :class:`~.estimates.Estimates` it
makes: the loop of :func:`.runner.run_filter`, and of filters running beside a simulation
(:mod:`.live_filters`), which feed the same events and so get the same Estimates."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..errors import InputError, UserFilterFailed, one_line, safe_str
from .ekf_core import FilterDiverged
from .estimates import MAX_ESTIMATE, Estimates
from .events import FrameEvent
from .external import ExternalFilter

PERIOD_TOL = 1e-6  # s: a filter step's length against the period (the grid's times are sums of floats)


class FilterSteps:
    """Filter ``flt`` (built, with its settings ``settings``; ``name`` for the Estimates)
    fed the events of a Run that starts at ``start_time`` (s) with :meth:`feed`
    (:meth:`prepare` first, for what it computes ahead of a Run's events);
    :meth:`finish` gives the Estimates.

    A step's wall time is the time spent in the calls since the last step ended (the
    filter's ``own_time`` if it keeps one: see :mod:`.runner`), without the read-outs made
    for the record; time between the calls (making the events, the simulation, a progress
    bar) is left out; :meth:`prepare` counts in the first step.

    ``on_step(t, pose (6,), cov (6, 6), landmarks_in_state, features_added, wall)`` is
    called when a step is recorded (at the next prediction, once the step's frames are in,
    at :meth:`record_pending` or at :meth:`finish`) and ``on_frame(t, ids, pos, cov)`` after
    each camera frame with the frame's landmarks as estimated now: both for a live view,
    their read-outs left out of the wall times, and changing nothing in the filter. A
    divergence (``diverged`` True, the reason in ``message``) ends the filter's work: later
    events are ignored.
    """

    def __init__(self, flt, name: str, settings, start_time: float, on_step=None, on_frame=None):
        self.filter, self.name, self.settings = flt, name, settings
        self.on_step, self.on_frame = on_step, on_frame
        self.rows: dict[str, list] = {k: [] for k in ("t", "pose", "pose_cov", "n_lm", "added", "used", "wall")}
        self.seen: dict[str, list] = {k: [] for k in ("frame", "ids", "pos", "cov")}  # after each frame
        self.diverged, self.message = False, ""
        self.t_now = self.grid_t = float(start_time)  # the event's time; where the last filter step ended
        self.pending = None  # time of a finished step, recorded once its frames are in
        # a user's filter is timed in its own methods (own_time), the testbed's checks of it left out
        self.clock = (lambda: flt.own_time) if hasattr(flt, "own_time") else time.perf_counter
        self._step_began = self.clock()  # the clock when the step began, moved on by the time not the filter's
        self._left = self._step_began  # the clock when a call last returned (or this object was made)
        self.peak = 0  # landmarks in the filtered state at the step's frames (before any join)
        self.timed = bool(getattr(flt, "takes_time", False))

    def prepare(self, events) -> None:
        """The filter's ``prepare(events)``: what it computes ahead of a Run's events."""
        self._guarded(self.filter.prepare, events)

    def feed(self, ev) -> None:
        """One event (:class:`~.events.PredictEvent` or :class:`~.events.FrameEvent`)."""
        self._guarded(self._feed, ev)

    def record_pending(self) -> None:
        """Record the step that ended last now, if it waits for its frames and they are all
        in (the caller knows: a live source hands out a step's frames with it). The same
        record as at the next prediction: nothing happens to the filter in between."""
        if self.pending is not None:
            self._guarded(self._record, self.pending)

    def _guarded(self, work, *args) -> None:
        """``work(*args)`` in the filter's time; a divergence ends the filter's work, a user's
        filter that fails is named with the time."""
        if self.diverged:
            return
        if self._left is not None:
            self._step_began += self.clock() - self._left  # time between the calls is not the filter's
        try:
            work(*args)
        except FilterDiverged as exc:
            self.diverged = True
            self.message = f"{self.name} diverged at t = {self.t_now:.3f} s: {one_line(safe_str(exc))}"
        except UserFilterFailed as exc:  # a user's filter raised or broke the contract: when, for its author
            exc.message = f"{exc.message} (at t = {self.t_now:.3f} s)"
            raise
        finally:
            self._left = self.clock()

    def _record(self, t: float) -> None:
        flt, rows = self.filter, self.rows
        self.t_now = t  # a read-out that fails names its step's time
        rows["pose"].append(flt.pose_later())  # a token: resolved with the others at the end
        now = self.clock()
        for key, val in (("t", t), ("n_lm", max(self.peak, flt.n_landmarks)), ("added", flt.features_added),
                         ("used", flt.readings_used), ("wall", now - self._step_began)):
            rows[key].append(val)
        self._step_began = now
        self.peak = 0
        self.pending = None
        if self.on_step is not None:
            pose, cov = flt.pose_estimate()
            self.on_step(t, pose, cov, rows["n_lm"][-1], rows["added"][-1], rows["wall"][-1])
            self._step_began += self.clock() - now  # a read-out for the live view, not the filter's work

    def _feed(self, ev) -> None:
        flt, s = self.filter, self.settings
        if isinstance(ev, FrameEvent):
            self.t_now = ev.t
            stats = flt.update_frame(ev.mast, ev.ids, ev.z, t=ev.t) if self.timed else \
                flt.update_frame(ev.mast, ev.ids, ev.z)
            self.peak = max(self.peak, stats.landmarks)
            before = self.clock()
            ids, pos, cov = flt.current_landmarks(ev.ids)
            for key, val in (("frame", np.full(len(ids), ev.index)), ("ids", ids), ("pos", pos), ("cov", cov)):
                self.seen[key].append(val)
            if self.on_frame is not None:
                self.on_frame(ev.t, ids, pos, cov)
            self._step_began += self.clock() - before  # a read-out for the record, not the filter's work
            return
        if self.pending is not None:
            self._record(self.pending)
        self.t_now = ev.t
        step = ev.step
        if self.timed:
            flt.predict(step.dt, step.v, step.omega, step.spans, t=ev.t)
        else:
            flt.predict(step.dt, step.v, step.omega, step.spans)
        if ev.record:
            if abs(ev.t - self.grid_t - s.period) > PERIOD_TOL:  # events of another period than the settings'
                raise InputError(f"run_filter: the events' filter steps end {ev.t - self.grid_t:.6g} s apart (at t = "
                                 f"{ev.t:.6g} s) but the settings' period is {s.period:g} s; make the events "
                                 "with filter_events(run, period) of the settings' period")
            self.pending = self.grid_t = ev.t

    def finish(self, run) -> Estimates:
        """The Estimates of the events fed, for ``run`` (the finished Run: its seeds and
        fingerprint go into them)."""
        flt, rows, name = self.filter, self.rows, self.name
        if self._left is not None:
            self._step_began += self.clock() - self._left
            self._left = None
        self.record_pending()
        t_now = self.t_now
        if rows["pose"]:  # the batched read-outs' time is spread over the steps
            rows["pose"], rows["pose_cov"] = flt.resolve_poses(rows["pose"])
            spent = self.clock() - self._step_began
            rows["wall"] = [w + spent / len(rows["wall"]) for w in rows["wall"]]
        diverged, message = self.diverged, self.message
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
        cls, seen = type(flt), self.seen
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
            settings=dataclasses.asdict(self.settings), diverged=diverged, message=message,
            rejected_readings=rejected, run_seed=int(run.seed), run_world_seed=int(run.world_seed),
            run_fingerprint=run.fingerprint,
            filter_source={"spec": cls.spec, "sha256": cls.sha256, "packages": dict(cls.packages)}
            if issubclass(cls, ExternalFilter) else None,
        )


def _stacked(parts: list, trailing: tuple, dtype) -> np.ndarray:
    """The per-frame arrays in ``parts`` as one (n, *trailing) array (empty if none)."""
    return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + trailing, dtype=dtype)
