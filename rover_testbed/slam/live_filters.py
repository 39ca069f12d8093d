"""Filters running beside a simulation: the readings listener of
:func:`~rover_testbed.sim.simulate.simulate` (``readings=``), which turns the readings into
filter events as they come (:class:`~.live_events.LiveEvents`) and feeds them to each
filter (:class:`~.filter_steps.FilterSteps`), so that estimates can be shown while the
rover drives (``rover-testbed run --online``).

The events are those of the finished Run, and the filters the same code, so the Estimates
equal :func:`~.runner.run_filter`'s on the Run bit for bit (``tests/test_live_filters.py``;
the steps' wall times aside), with one exception: a submap filter's default size reads the
whole Run's readings a frame, which are not known while it is made; beside the simulation
it counts the frames so far (:meth:`.joining_filter.JoiningFilter.from_start`). Give
``submap_size`` to have the offline result. Only the built-in filters run here: a user's
filter is handed the whole Run's readings when it starts (:mod:`.sensor_log`).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .filter_steps import FilterSteps
from .live_events import LiveEvents, frame_event
from .motion import grid_steps
from .registry import FILTERS
from .runner import check_memory, period_too_long
from .settings import settings_of_filter


ONLY_BUILT_INS = (f"only the built-in filters ({', '.join(FILTERS)}) run beside the simulation (a user's filter "
                  "gets the whole Run's readings at its start); run it on the finished Run: run_filter(run, ...), "
                  "or `rover-testbed run` without --online")


class LiveFilters:
    """Built-in filters ``names`` (with ``settings``: {name: settings}) fed a simulation's
    readings: pass it as ``simulate(..., readings=live)``, then :meth:`finish` with the
    Run it returns. ``on_step(name, t, pose, cov, landmarks_in_state, features_added,
    wall)`` and ``on_frame(name, t, ids, pos, cov)``: as :class:`~.filter_steps.FilterSteps`
    calls them, with the filter's name first (a live view)."""

    def __init__(self, names, settings=None, on_step=None, on_frame=None):
        for name in names:
            if name not in FILTERS:
                raise InputError(f"filter {name!r}: {ONLY_BUILT_INS}")
        if len(set(names)) < len(names):
            raise InputError(f"filters {list(names)}: a filter is named more than once; name each once")
        self.names = list(names)
        stray = [key for key in (settings or {}) if key not in self.names]
        if stray:
            raise InputError(f"LiveFilters: settings for {', '.join(map(repr, stray))}, not among the filters "
                             f"({', '.join(self.names)}); give settings only for the filters named")
        self.settings = {n: settings_of_filter(FILTERS[n].Settings, (settings or {}).get(n)) for n in self.names}
        self.on_step, self.on_frame = on_step, on_frame
        self.steps: dict[str, FilterSteps] = {}
        self.sources: dict[float, LiveEvents] = {}  # one event source for each filter period

    def start(self, run) -> None:
        """The Run at the start (its start pose, noise and geometry; the world's landmarks
        stand for those the Run will see in the memory check; its scenario's duration for
        the filter periods'): the filters start afresh, each simulation its own."""
        duration = run.scenario.duration_s
        for name in self.names:
            s = self.settings[name]
            if grid_steps(0.0, duration, s.period) < 1:
                raise period_too_long(s.period, duration)
            check_memory(run, name, landmarks=len(run.landmarks))
        # a submap filter's own start for a Run in the making (its default size), EKF-SLAM's from_run
        built = {name: getattr(FILTERS[name], "from_start", FILTERS[name].from_run)(run, self.settings[name])
                 for name in self.names}
        # every filter built before any is timed: a step's time is its own filter's
        self.steps = {name: FilterSteps(flt, name, self.settings[name], run.start_time,
                                        on_step=self._named(self.on_step, name),
                                        on_frame=self._named(self.on_frame, name)) for name, flt in built.items()}
        self.sources = {}
        self._simulated = (run.fingerprint, run.start_time)  # the Run that finish() must be given
        for name in self.names:
            period = self.settings[name].period
            if period not in self.sources:
                self.sources[period] = LiveEvents(run.start_time, period, run.geometry.wheel_radius)

    @staticmethod
    def _named(callback, name):
        return None if callback is None else (lambda *a: callback(name, *a))

    def tick(self, t, gyro, enc_angles, frame) -> None:
        """One tick's readings, as :func:`~rover_testbed.sim.simulate.simulate` gives them."""
        ev = None if frame is None else frame_event(frame)
        for period, source in self.sources.items():
            self._feed(period, source.push(t, gyro, enc_angles, ev))

    @np.errstate(all="ignore")  # as run_filter: the filters' own checks say what went bad
    def _feed(self, period: float, events: list) -> None:
        """The events of one source to its filters; a step whose frames are all in (the
        last of a batch: the events up to its end are) is recorded at once, for a live view."""
        for name in self.names:
            if self.settings[name].period == period:
                steps = self.steps[name]
                for ev in events:
                    steps.feed(ev)
                if events:
                    steps.record_pending()

    def finish(self, run) -> dict:
        """The Estimates of each filter ({name: Estimates}) for the finished ``run``."""
        if not self.sources:
            raise RuntimeError("LiveFilters.finish: no simulation to finish; pass this object to "
                               "simulate(..., readings=...) first (each simulation is finished once)")
        if (run.fingerprint, run.start_time) != self._simulated:  # the fingerprint holds the seeds and the duration
            raise InputError("LiveFilters.finish: the Run given is not the one simulated beside these filters (its "
                             "scenario, seed or length differs); pass the Run that simulate(..., readings=...) returned")
        for period, source in self.sources.items():
            self._feed(period, source.close())
            if not source.steps:
                raise period_too_long(period, run.duration)
        self.sources = {}
        with np.errstate(all="ignore"):
            return {name: self.steps[name].finish(run) for name in self.names}
