"""Filter events from a running simulation: readings in, tick by tick, and out the events
that :func:`.events.filter_events` makes of the finished Run, a filter step's as soon as
the readings up to its end are in (a camera frame off the filter grid, and the prediction
up to it, wait for the end of the step it falls in).

The events are those of the finished Run bit for bit (``tests/test_live_filters.py``):
every filter step is cut and filled by :func:`~.motion.inputs_between`, called on a window
of the readings that starts a filter step earlier, so that each cut near a step's start has
the neighbour it has in the whole Run's cuts, and on encoder speeds computed interval by
interval with :func:`~.motion.encoder_speeds` (element-wise arithmetic: the same values).
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from .events import _TOL, FrameEvent, PredictEvent, step_edges
from .motion import encoder_speeds, grid_steps, inputs_between


class LiveEvents:
    """Filter events of a Run that is being made.

    ``LiveEvents(start_time, period, wheel_radius)``; then, once a tick (in time order),
    :meth:`push` with the tick's time, its gyro and encoder readings (IMU and encoders read
    together, as the simulator reads them; None at the start, where only a camera frame may
    come) and the tick's camera frame, if any (:func:`frame_event` makes one of the
    simulator's): it returns the events that are complete now.
    :meth:`close` at the end: the events still owed (a last step that no reading reaches
    the end of; a Run needs two readings, as every simulated one has, before its first step);
    frames after the last filter step are dropped, as offline.
    """

    def __init__(self, start_time: float, period: float, wheel_radius: float):
        if period <= 0:
            raise ValueError(f"filter period must be > 0 s, got {period}")
        self.t0, self.period, self.wheel_radius = float(start_time), float(period), float(wheel_radius)
        # the readings still needed (older ones are dropped as the steps go by)
        self._t: list[float] = []  # reading stamps (s)
        self._gyro: list[np.ndarray] = []
        self._last_angles = None  # the last reading's encoder angles: the next interval's speed needs them
        self._speed: list[float] = []  # encoder speed of each reading once its interval is known
        self.n_readings = 0  # readings pushed in all
        self._handed_to = -math.inf  # the end of the last prediction handed out (s)
        self._frames: list[FrameEvent] = []  # frames not yet handed out, in time order
        self._cuts: list[float] = []  # off-grid frame times after the start: edges of the steps
        self._next = 0  # the next grid step to hand out ends at grid(self._next + 1)
        self._started = False  # the frames at or before the start have been handed out
        self.steps = 0  # prediction events handed out (LiveFilters: none at the end, no step fits)

    def grid(self, i: int) -> float:
        """Grid time ``i`` (s), as :func:`~.motion.step_times` computes it."""
        return self.t0 + self.period * i  # the same IEEE operations as step_times' arrays

    def push(self, t: float, gyro=None, enc_angles=None, frame: FrameEvent | None = None) -> list:
        """One tick at ``t`` (s): ``gyro`` (3,) rad/s and ``enc_angles`` (4,) rad (both or
        neither), and its camera ``frame``. Returns the events complete now, in order."""
        if (gyro is None) != (enc_angles is None):
            raise ValueError("LiveEvents.push: give the gyro and encoder readings together")
        if gyro is not None and self._t and t <= self._t[-1]:
            raise ValueError(f"LiveEvents.push: readings out of time order ({t} s after {self._t[-1]} s)")
        if frame is not None and frame.t <= self._handed_to + _TOL:
            raise ValueError(f"LiveEvents.push: camera frame at {frame.t} s after the predictions up to "
                             f"{self._handed_to} s were handed out; push each frame with its tick")
        if gyro is not None:
            self._t.append(float(t))
            self._gyro.append(np.asarray(gyro, dtype=float))
            angles = np.asarray(enc_angles, dtype=float)
            self.n_readings += 1
            if self.n_readings >= 2:  # this interval's speed; the first reading takes the second's (encoder_speeds)
                v = float(encoder_speeds(self._t[-2:], np.array([self._last_angles, angles]), self.wheel_radius)[1])
                self._speed.append(v)
                if self.n_readings == 2:
                    self._speed[0] = v
            else:
                self._speed.append(0.0)
            self._last_angles = angles
        if frame is not None:
            self._frames.append(frame)
            if frame.t > self.t0 + _TOL:
                self._cuts.append(frame.t)
        out: list = []
        if not self._started:
            self._started = True
            out += self._frames_until(self.t0)
        while self._step_ready():
            out += self._next_step()
        return out

    def close(self) -> list:
        """The events still owed at the end of the Run (see the class doc)."""
        out: list = []
        while self.n_readings >= 2 and self._in_grid(self._next + 1):  # a last step whose end no reading reaches
            out += self._next_step()
        self._frames.clear()
        return out

    # -- the steps ------------------------------------------------------------------------
    def _in_grid(self, i: int) -> bool:
        """Whether grid time ``i`` is within the readings so far (:func:`~.motion.step_times`)."""
        return i <= grid_steps(self.t0, self._t[-1], self.period)  # (called with two readings in, at least)

    def _step_ready(self) -> bool:
        """Whether the next step's readings are all in: two at least (the first's speed and
        interval are the second's), the last at or after the step's end (within 1 ns)."""
        return (self.n_readings >= 2 and self._in_grid(self._next + 1)
                and self._t[-1] >= self.grid(self._next + 1) - _TOL)

    def _edges(self, i0: int, i1: int) -> list[float]:
        """Edges from grid time ``i0`` to ``i1``: those grid times and the off-grid frame
        times between them (as :func:`.events.filter_events` adds them)."""
        grid = np.array([self.grid(i) for i in range(i0, i1 + 1)])
        return step_edges(grid, [c for c in self._cuts if grid[0] < c < grid[-1]]).tolist()

    def _next_step(self) -> list:
        """The events of the next grid step: its predictions (split at off-grid frames),
        each followed by the frames up to its end."""
        i = self._next
        first = max(i - 1, 0)  # a step of context before: its cuts, and the readings before them
        edges = self._edges(first, i + 1)
        stamps = self._t  # sorted: bisect_left is np.searchsorted(side="left")
        # the readings that cover the pieces (motion._reading_index: the first stamp at or
        # after a piece's end, within 1 ns) and the one before them, whose stamp their intervals need
        lo = max(bisect.bisect_left(stamps, edges[0] - _TOL) - 1, 0)
        hi = min(bisect.bisect_left(stamps, edges[-1] - _TOL), len(stamps) - 1)
        hi = max(hi, lo + 1)  # two readings at least: a lone reading's interval would be taken as 1 s
        t = np.array(stamps[lo : hi + 1])
        steps = inputs_between(edges, t, np.array(self._gyro[lo : hi + 1]), t, np.array(self._speed[lo : hi + 1]))
        start, end = self.grid(i), self.grid(i + 1)
        keep = [k for k, e in enumerate(edges[:-1]) if e >= start] if i > 0 else range(len(steps))
        out = []
        for k in keep:
            step = steps[k]
            rec = abs(edges[k + 1] - end) <= _TOL
            out.append(PredictEvent(step.t_end, step, bool(rec)))
            self.steps += 1
            self._handed_to = step.t_end
            out += self._frames_until(step.t_end)
        self._next += 1
        # the next step's window starts at grid(i): what lies before this one's is not needed again
        for buf in (self._t, self._gyro, self._speed):
            del buf[:lo]
        self._cuts = [c for c in self._cuts if c > start]
        return out

    def _frames_until(self, t: float) -> list:
        """The frames at or before ``t`` (within 1 ns), handed out."""
        k = 0
        while k < len(self._frames) and self._frames[k].t <= t + _TOL:
            k += 1
        out, self._frames = self._frames[:k], self._frames[k:]
        return out


def frame_event(frame) -> FrameEvent:
    """The :class:`~.events.FrameEvent` of a camera frame as the simulator hands it to a
    readings listener: ``(t, index, mast (2,), ids (m,), z (m, 3))``."""
    t, index, mast, ids, z = frame
    return FrameEvent(float(t), int(index), np.asarray(mast, dtype=float), np.asarray(ids), np.asarray(z, dtype=float))
