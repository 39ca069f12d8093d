"""Dead reckoning: a filter of your own, run by rover-testbed like its built-in ones.

The rover's pose from the wheel encoders and the gyro alone, with its covariance; the
camera is not used. It is the baseline a SLAM filter has to beat, and a small example of
the interface in ``rover_testbed/slam/external.py``::

    .venv/bin/rover-testbed run --filters ekf,examples/dead_reckoning.py:DeadReckoning

It predicts with the same motion model as the built-in filters (Eq. (12) integrated from
the zero pose, then composed onto the pose: ``rover_testbed.slam.motion``), so on a Run
without camera readings it gives EKF-SLAM's pose and covariance (tests/test_external.py).
The increments do not depend on the estimate, so :meth:`DeadReckoning.prepare` computes
every step's ahead, in one pass, as the built-in filters do; ``predict`` composes them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rover_testbed.errors import InputError, is_finite_number
from rover_testbed.geometry import compose_gaussian, wrap_angle
from rover_testbed.slam.ekf import initial_covariance, motion_noise
from rover_testbed.slam.external import FilterSettings
from rover_testbed.slam.motion import IncrementsAhead, increment_of
from rover_testbed.slam.settings import MAX_SETTING, EkfSettings


@dataclasses.dataclass(frozen=True)
class DeadReckoningSettings(FilterSettings):
    """The period (FilterSettings) and the odometry noise, as EKF-SLAM's (SI units)."""

    speed_sd: float = EkfSettings.speed_sd  # m/s, floor on the encoder-speed SD (wheel slip)
    slip_fraction: float = EkfSettings.slip_fraction  # extra speed SD per unit |v|

    def validate(self) -> None:
        super().validate()
        for name in ("speed_sd", "slip_fraction"):
            value = getattr(self, name)
            if not is_finite_number(value) or not 0 <= value <= MAX_SETTING:
                raise InputError(f"filter setting '{name}' = {value!r}: must be a number within 0 to {MAX_SETTING:g}")


class DeadReckoning:
    """Odometry only: ``x <- x ⊕ dx`` at every step, ``P <- J_x P J_x^T + J_dx Q_dx J_dx^T``."""

    name = "deadreckoning"
    Settings = DeadReckoningSettings

    def __init__(self, run, settings: DeadReckoningSettings):
        ekf = EkfSettings(speed_sd=settings.speed_sd, slip_fraction=settings.slip_fraction)
        self.noise = motion_noise(run, ekf)  # the Run's gyro and encoder SDs
        self.x = np.array(run.start_pose)  # the known start, as the built-in filters'
        self.P = initial_covariance(ekf)
        self.ahead = None  # the steps' increments, if prepared

    def prepare(self, steps):
        """Every step's increment and its covariance, in one pass (the inputs of the steps
        ``predict`` will get, in its order)."""
        self.ahead = IncrementsAhead(steps, self.noise)

    def predict(self, dt, v, omega, spans=None):
        j = None if self.ahead is None else self.ahead.take(dt, v, omega, spans)  # the step prepared for this call?
        if j is not None:
            dx, Q_dx = self.ahead.inc[j : j + 1], self.ahead.Q[j : j + 1]
        else:  # an online source, or other steps: computed now
            dx, Q_dx = increment_of(dt, v, omega, self.noise, spans)
        x, P = compose_gaussian(self.x[None], self.P[None], dx, Q_dx)
        self.x, self.P = x[0], P[0]
        self.x[5] = wrap_angle(self.x[5])

    def update(self, mast, ids, z):
        return 0  # no reading used

    def pose_estimate(self):
        return self.x, self.P
