"""The rover's motion since the map was last used, kept apart from the map until then.

Between camera frames nothing observes the map, so every filter can carry the motion since
the last frame as one pose increment with its covariance, uncorrelated with the map
(Eq. (65) for the body-fixed filter, where that is the filter itself; for EKF-SLAM it is
Eqs. (17)-(24) deferred, see :mod:`.ekf`). Composing the steps' increments
``x <- x ⊕ dx`` (covariances by the composition Jacobians) costs O(1) a step.

The steps' increments do not depend on any state, and the increment restarts empty at
every frame, so for a Run the whole sequence is known ahead: :class:`PreparedMotion`
computes it in one vectorised pass per position within a segment between frames, and
:class:`PendingMotion` hands out the prepared values while the events arrive in the same
order. This is the same arithmetic as composing step by step, done ahead, so online and
offline results are equal bit for bit (tests/test_submaps.py).
"""

from __future__ import annotations

import numpy as np

from ..geometry import compose_gaussian
from .ekf_core import FilterDiverged
from .events import FrameEvent, PredictEvent
from .motion import IncrementsAhead, MotionNoise, increment_of


class PreparedMotion:
    """For a Run's filter events: each prediction step's increment (``ahead``, an
    :class:`~.motion.IncrementsAhead` whose cursor the filters advance) and the increments
    accumulated since the last frame up to and including that step: ``pos[j]`` (the
    step's position in its segment), ``inc[j]`` (6,), ``cov[j]`` (6, 6) and ``finite[j]``."""

    def __init__(self, events, noise: MotionNoise):
        steps, pos, p = [], [], 0
        for ev in events:
            if isinstance(ev, PredictEvent):
                steps.append(ev.step)
                pos.append(p)
                p += 1
            elif isinstance(ev, FrameEvent):  # a camera frame: the map is used, the increment restarts
                p = 0
            else:  # a wrapper passing on its own prepare(steps): those say nothing of the frames
                raise TypeError(f"prepare() takes the filter events (slam.events.PredictEvent and FrameEvent), not "
                                f"{type(ev).__name__}; a filter's prepare(steps) gets no frames: let the wrapped "
                                "filter compute its motion step by step instead")
        self.ahead = IncrementsAhead(steps, noise)
        self.pos = pos
        inc, cov = self.ahead.inc.copy(), self.ahead.Q.copy()
        pos_a = np.array(pos, dtype=np.int64)
        for k in range(1, int(pos_a.max(initial=0)) + 1):  # inc_j = inc_{j-1} ⊕ dx_j within a segment
            j = np.flatnonzero(pos_a == k)
            inc[j], cov[j] = compose_gaussian(inc[j - 1], cov[j - 1], inc[j], cov[j])
        self.inc, self.cov = inc, cov
        self.finite = (np.all(np.isfinite(inc), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))).tolist()


class PendingMotion:
    """The motion since it was last cleared: ``inc`` (6,), the pose of the current rover
    frame in the frame at the last clear, and its covariance ``cov`` (6, 6); zero when
    empty. ``prepared``: a :class:`PreparedMotion` for the events being fed, or None."""

    def __init__(self, noise: MotionNoise, prepared: PreparedMotion | None = None):
        self.noise = noise
        self.prepared = prepared
        self.clear()

    def clear(self) -> None:
        self.empty = True
        self.inc, self.cov = np.zeros(6), np.zeros((6, 6))
        self.step = None  # which prepared step's accumulation this is, if any

    def add(self, dt, v, omega, spans=None) -> None:
        """Compose one step's increment (sub-steps ``dt`` (n,) s, speeds ``v`` (n,) m/s,
        gyro rates ``omega`` (n, 3) rad/s, their readings' intervals ``spans`` (n, 2) s or
        None, :class:`~.motion.StepInput`) onto the pending motion. Raises FilterDiverged
        on a non-finite increment."""
        prep = self.prepared
        j = prep.ahead.take(dt, v, omega, spans) if prep is not None else None
        # the prepared value holds while the motion follows the prepared path: empty at the
        # first step of a segment, then holding the previous prepared step's accumulation
        if j is not None and ((prep.pos[j] == 0 and self.empty) or (prep.pos[j] > 0 and self.step == j - 1)):
            if not prep.finite[j]:
                raise FilterDiverged("non-finite motion increment in predict")
            self.inc, self.cov, self.step = prep.inc[j], prep.cov[j], j  # read-only views: never written
        else:  # no prepared step, or the pending motion left the prepared path: compose here
            if j is not None:
                dx, Q = prep.ahead.inc[j : j + 1], prep.ahead.Q[j : j + 1]  # the step's own increment
            else:
                dx, Q = increment_of(dt, v, omega, self.noise, spans)
            if not self.empty:
                dx, Q = compose_gaussian(self.inc[None], self.cov[None], dx, Q)
            if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(Q))):
                raise FilterDiverged("non-finite motion increment in predict")
            self.inc, self.cov, self.step = dx[0], Q[0], None
        self.empty = False

    def value(self):
        """``(inc (6,), cov (6, 6))``; the arrays may be shared: do not write to them."""
        return self.inc, self.cov
