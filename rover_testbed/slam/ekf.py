"""Standard EKF-SLAM (paper Sec. 3): 6-DOF rover pose + 3-D global landmarks.

State (``StateBuffer`` layout of :mod:`ekf_core`): ``[x_R (6), mast (2), m_1, m_2, ...]``.
The mast pair is a per-frame temporary (see ``ekf_core.begin_frame``), not a landmark.

* predict (Eqs. (17)-(24)): the step's state-free motion increment (Eq. (12) from the
  zero pose, computed ahead for a whole Run) composed onto the rover block; only P_RR and
  P_Rm change (:func:`ekf_core.predict_block`), O(n). Deferred: the steps' increments since
  the last frame are composed among themselves (:mod:`.pending_motion`, O(1) a step) and
  applied to the state once, when it is next used (a frame, or a read of ``x`` / ``P``).
  This is the same estimate: x ⊕ dx_1 ⊕ dx_2 = x ⊕ (dx_1 ⊕ dx_2), and by the chain rule
  F = F_2 F_1 and the noise Jacobians agree too, so P_RR and P_Rm = F_2 F_1 P_Rm are the
  step-by-step ones up to round-off (tests/test_ekf.py). The pose read-out is the rover
  block as the state last changed (a frame, or a read of ``x`` / ``P``) composed with the
  motion pending since (:mod:`.readout`).
* frame: re-observed landmarks are updated (Eqs. (32)-(37)), new ones augmented
  (Eqs. (29)-(31)); each reading costs O(n^2).

Measurement noise per reading: ``R = diag(range^2, az^2, el^2)``; the mast-angle noise
enters through the mast block (``H_mast mast_var H_mast^T`` in S, exactly, with the
correlation between the frame's readings kept).
"""

from __future__ import annotations

import math

import numpy as np

from ..camera_model import MastGeometry
from ..geometry import compose, wrap_angle
from . import ekf_core as core
from .motion import MotionNoise
from .pending_motion import PendingMotion, PreparedMotion
from .readout import AnchoredPoses, stack_parts
from .settings import ANGLE_SD_FLOOR, RANGE_SD_FLOOR, EkfSettings, make_settings


def _pick(value, default, floor: float = 0.0):
    """A setting, or the Run's own SD when it is None (then at least ``floor``). Departure
    (no paper equation covers noise-free readings): a channel of a Run with zero noise
    (--no-noise, or a scenario that sets one to 0) is taken at the floors of settings.py,
    far below the paper's 1 m and 4 deg; settings below them are refused there."""
    return max(default, floor) if value is None else value


def motion_noise(run, settings: EkfSettings) -> MotionNoise:
    """The motion model's noise for ``run`` under ``settings``: the Run's own gyro and
    encoder SDs where the settings leave them None. Shared by every filter that predicts
    with :mod:`.motion` (a user's too: ``examples/dead_reckoning.py``)."""
    nz = run.noise
    return MotionNoise(speed_sd=settings.speed_sd, slip_fraction=settings.slip_fraction,
                       encoder_sd=_pick(settings.encoder_sd, nz.encoder), wheel_radius=run.geometry.wheel_radius,
                       gyro_sd=_pick(settings.gyro_sd, nz.gyro),
                       process_pos_sd=settings.process_pos_sd, process_ang_sd=settings.process_ang_sd)


def initial_covariance(settings: EkfSettings) -> np.ndarray:
    """The (6, 6) covariance of the known start (diagonal, from ``init_pos_sd`` / ``init_ang_sd``)."""
    return np.diag([settings.init_pos_sd**2] * 3 + [settings.init_ang_sd**2] * 3)


class EkfSlam(AnchoredPoses):
    """EKF-SLAM filter; state in plain arrays ``x`` (n,) and ``P`` (n, n)."""

    name = "ekf"
    Settings = EkfSettings

    def __init__(self, pose0, pose_cov0, geom: MastGeometry, motion_noise: MotionNoise,
                 R, mast_var: float, gate: float | None = None, prepared: PreparedMotion | None = None):
        x0 = np.concatenate([np.asarray(pose0, dtype=float), np.zeros(2)])
        P0 = np.zeros((8, 8))
        P0[core.ROVER, core.ROVER] = pose_cov0
        self.buf = core.StateBuffer(x0, P0)
        self.geom = geom
        self.motion_noise = motion_noise
        # the readings' noise: R (3 x 3), or a core.ReadingNoise (a range noise that grows with the range)
        self.reading_noise = R if isinstance(R, core.ReadingNoise) else core.ReadingNoise(np.asarray(R, dtype=float))
        self.mast_var = float(mast_var)
        self.gate = gate
        self.slots: dict[int, int] = {}  # landmark id -> index of its x in the state
        self.counts = core.ReadingCounts()  # over the frames (the Estimates' counters)
        self.motion = PendingMotion(motion_noise, prepared)  # since the state was last used
        self._rover_changes = 0  # times the rover block may have changed (motion applied, frames, writes)

    # -- construction from a Run -----------------------------------------------------
    @classmethod
    def from_run(cls, run, settings=None) -> "EkfSlam":
        """Filter for ``run``: starts at its true pose at t = 0 (the paper's known initial
        position) with the tiny covariance of ``settings``."""
        s = make_settings(cls.Settings, settings)
        nz = run.noise
        R = np.diag([_pick(s.range_sd, nz.range, RANGE_SD_FLOOR), _pick(s.azimuth_sd, nz.azimuth, ANGLE_SD_FLOOR),
                     _pick(s.elevation_sd, nz.elevation, ANGLE_SD_FLOOR)]) ** 2
        gate = None if s.gate_probability is None else core.chi2_quantile(s.gate_probability, 3)
        # a new landmark's range is estimated within the camera's limits (a Run's, or a SensorLog's)
        limits = run.camera_range if nz.range_ref > 0 else (0.0, math.inf)
        noise = core.ReadingNoise(R, nz.range_ref, RANGE_SD_FLOOR, tuple(limits))
        return cls(run.start_pose, initial_covariance(s), run.geometry.mast, motion_noise(run, s), noise,
                   _pick(s.mast_sd, nz.mast, ANGLE_SD_FLOOR) ** 2, gate)

    R = property(lambda self: self.reading_noise.R,
                 doc="The readings' covariance (3, 3); the range's variance at range_ref m if that is not 0.")

    # -- state views: the pending motion applied first; the caller may write to them ------
    @property
    def x(self) -> np.ndarray:
        self._apply_motion()
        self._rover_changes += 1  # a write through the view may move the pose: a new anchor
        return self.buf.x

    @property
    def P(self) -> np.ndarray:
        self._apply_motion()
        self._rover_changes += 1
        return self.buf.P

    # pose read-outs (AnchoredPoses): the rover block as the state last changed, composed
    # with the motion pending since
    def _anchor_key(self):
        return self._rover_changes

    def _anchor_parts(self):
        return self.buf.x[core.ROVER].copy(), self.buf.P[core.ROVER, core.ROVER].copy()

    @staticmethod
    def _resolve_anchors(parts):
        return stack_parts(parts, 2)

    def _pose_in_anchor(self):
        return None if self.motion.empty else self.motion.value()

    @property
    def n_landmarks(self) -> int:
        return len(self.slots)

    features_added = property(lambda self: self.counts.features_added)
    readings_used = property(lambda self: self.counts.readings_used)
    rejected = property(lambda self: self.counts.rejected)

    def landmark_estimates(self):
        """``(ids (N,), means (N, 3), covariances (N, 3, 3))`` of the landmarks in state."""
        return core.landmark_rows(self.buf, self.slots, sorted(self.slots))

    def current_landmarks(self, ids):
        """``(ids (k,), means (k, 3), covariances (k, 3, 3))`` in G now, of those of ``ids``
        in the state, each once."""
        return core.landmark_rows(self.buf, self.slots, [i for i in core.unique_ids(ids) if i in self.slots])

    # -- filter steps --------------------------------------------------------------------
    def prepare(self, events) -> None:
        """Compute the motion increments of the Run's steps ahead, in one pass: they do not
        depend on the state (:class:`.pending_motion.PreparedMotion`)."""
        self.motion.prepared = PreparedMotion(events, self.motion_noise)

    def predict(self, dt, v, omega, spans=None) -> None:
        """Eqs. (17)-(24) over sub-steps ``dt`` (n,) s with speeds ``v`` (n,) m/s and
        gyro rates ``omega`` (n, 3) rad/s (``spans`` (n, 2): their readings' intervals,
        :class:`~.motion.StepInput`): the step's motion increment (Eq. (12) integrated
        from the zero pose, with its covariance) is composed onto the pending motion;
        :meth:`_apply_motion` puts it into the state when the state is next used. O(1) a
        step."""
        self.motion.add(dt, v, omega, spans)

    def _apply_motion(self) -> None:
        """The pending motion ``dx`` (covariance ``Q_dx``) onto the pose:
        ``x_R <- x_R ⊕ dx``, ``F = d(x_R ⊕ dx)/d x_R`` (Eq. (23)) and ``Q_RR = J Q_dx J^T``
        with ``J = d(x_R ⊕ dx)/d dx`` (Eq. (21)), O(n). This is Eq. (12) from ``x_R`` itself
        (the integration on the rotation does not depend on the frame; tested), except
        that the random-walk process noise is added in the increments' frames."""
        if self.motion.empty:
            return
        dx, Q_dx = self.motion.value()
        x_r, F, J = compose(self.buf.x[core.ROVER], dx, jacobians=True)
        x_r[5] = wrap_angle(x_r[5])
        core.predict_block(self.buf, core.ROVER, x_r, F, J @ Q_dx @ J.T)
        self.motion.clear()
        self._rover_changes += 1
        core.check_health(self.buf, "predict", full=False)

    def update_frame(self, mast, ids, z) -> core.FrameStats:
        """One camera frame: mast reading [pan, tilt] (rad), landmark ids (m,), readings
        z (m, 3). Returns the frame's counts."""
        self._apply_motion()
        self._rover_changes += 1
        stats = core.observe_frame(self.buf, self.slots, self.counts, mast, ids, z, self.reading_noise, self.mast_var,
                                   self.geom, self.gate)
        self.buf.x[5] = wrap_angle(self.buf.x[5])
        return stats
