"""Body-fixed (robocentric) SLAM with local submaps (paper Sec. 5).

The local state is expressed in the current rover frame R (Eq. (63)): ``^R X_B``, the pose
of the submap's base frame seen from the rover, and the landmarks in rover coordinates.
State layout (a :class:`~.ekf_core.StateBuffer`)::

    [^R X_B (0:6) | mast [pan, tilt] (6:8) | x_{k-1}^k (8:14) | ^R m_1, ^R m_2, ...]

* predict (Eq. (65)): the motion increment ``x_{k-1}^k`` (pose of the new rover frame in
  the old one, Eq. (12) integrated from the zero pose) is put into its slot with covariance
  ``Q`` and no correlation with the rest;
* update (Eqs. (66)-(69)): a landmark is seen from the new frame as ``⊖x_{k-1}^k ⊕ ^R m``,
  i.e. ``h(x_{k-1}^k, ^R m, mast)`` with the shared camera model, so the shared EKF
  machinery (:func:`.ekf_core.observe`) runs with the increment as its sensor pose; new
  landmarks enter as ``g(z, x_{k-1}^k, mast)`` in the old frame;
* compounding (Eqs. (70)-(74)), done when the map is next used (see :meth:`predict`): every
  local element moves into the new rover frame, ``^R X_B <- ⊖x ⊕ ^R X_B`` and
  ``^R m <- ⊖x ⊕ ^R m``, with the pose-composition Jacobians of :mod:`..geometry`; the
  increment then leaves the state (its slot is zeroed). Cost O(n^2) in the local size.

Submaps (Eqs. (75)-(77)): when the local map holds ``submap_size`` landmarks it is
re-expressed in its base frame (rover pose ``⊖ ^R X_B``, landmarks ``(⊖ ^R X_B) ⊕ ^R m``)
and joined to the global map exactly as the submap filter does (:mod:`.joining`); the
constraint ``^R X_i^G - ^R X_i^s = 0`` of Eq. (77) is the constraint filter there.
Departure: the paper keeps the global map robocentric too; we keep it in G, which is the
same information and makes the global pose ``X_B ⊕ (⊖ ^R X_B)`` directly available.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..geometry import compose, compose_points, inverse, inverse_compose_points, wrap_angle
from . import ekf_core as core
from .motion import StepInput, motion_increments
from .submap import JoiningFilter

BASE = slice(0, 6)
MAST = core.MAST
INC = slice(8, 14)
FIRST_LANDMARK = 14
SENSOR = np.r_[8:14, 6:8]  # what h sees a landmark from: the increment, then the mast


class BodyFixedSlam(JoiningFilter):
    """Robocentric local submaps joined into a global map."""

    name = "bodyfixed"

    def __init__(self, *args, **kwargs):
        self._ahead: deque = deque()  # motion increments computed ahead by prepare()
        super().__init__(*args, **kwargs)

    def _reset_local(self) -> None:
        self.buf = core.StateBuffer(np.zeros(FIRST_LANDMARK), np.zeros((FIRST_LANDMARK, FIRST_LANDMARK)))
        self.slots: dict[int, int] = {}
        self._pending = False  # an increment sits in the INC slot
        self._frame_pose = None  # cached X_B^G ⊕ (⊖ ^R X_B) and its covariance
        self._counts = {"features_added": 0, "readings_used": 0, "rejected": 0}

    def _local_counts(self) -> dict:
        return dict(self._counts)

    @property
    def n_landmarks(self) -> int:
        return len(self.slots)

    # -- filter steps ------------------------------------------------------------------
    def prepare(self, steps) -> None:
        """Compute the motion increments of ``steps`` (the Run's :class:`StepInput` list)
        in one vectorised pass; :meth:`predict` then takes them in order. The increments
        do not depend on the state (they start from the zero pose), so this is the same
        computation as :meth:`predict` makes alone, done ahead."""
        inc, Q = motion_increments(steps, self._template.motion_noise)
        self._ahead = deque((st.dt, inc[j], Q[j]) for j, st in enumerate(steps))

    def predict(self, dt, v, omega) -> None:
        """Eq. (65): the motion increment over sub-steps ``dt`` with its covariance.

        The slot holds the motion since the map was last moved into the rover frame: a new
        increment is composed onto it (``x <- x ⊕ dx``, covariances by the composition
        Jacobians: O(n), like EKF-SLAM's prediction). The map itself is moved (Eqs.
        (70)-(74), O(n^2)) only when it is next used, at a camera frame or a join.
        Departure: the paper moves it every step; with no reading in between, both give
        the same estimate to first order, and this costs O(n) instead of O(n^2) a step.
        """
        if self._ahead and self._ahead[0][0] is dt:  # computed by prepare() for these inputs
            _, dx, Q = self._ahead.popleft()
        else:
            step = StepInput(0.0, float(np.sum(dt)), np.asarray(dt), np.asarray(v), np.asarray(omega))
            dx, Q = (a[0] for a in motion_increments([step], self._template.motion_noise))
        P = self.buf.P
        # Between frames the increment is uncorrelated with the map (a frame's update
        # correlates them, and the compounding that follows it empties the slot), so only
        # its own 6 x 6 block changes here.
        if self._pending:
            inc, J1, J2 = compose(self.buf.x[INC], dx, jacobians=True)
            P_inc = J1 @ P[INC, INC] @ J1.T + J2 @ Q @ J2.T
        else:
            inc, P_inc = dx, Q
        P[INC, INC] = 0.5 * (P_inc + P_inc.T)
        if not (np.all(np.isfinite(inc)) and np.all(np.isfinite(P[INC, INC]))):
            raise core.FilterDiverged("non-finite motion increment in predict")
        self.buf.x[INC] = inc
        self._pending = True

    def update_frame(self, mast, ids, z):
        """Eqs. (66)-(69) for one camera frame, seen from the new rover frame."""
        t = self._template
        core.begin_frame(self.buf, mast, t.mast_var)
        stats = core.observe(self.buf, self.slots, ids, z, t.R, t.geom, t.gate, sensor=SENSOR)
        self._pending = True  # new landmarks sit in the frame before the increment
        self._counts["features_added"] += stats.added
        self._counts["readings_used"] += stats.added + stats.updated
        self._counts["rejected"] += stats.rejected
        core.check_health(self.buf, "camera update")
        self._compound()
        self._join_if_full()
        return stats

    def _compound(self) -> None:
        """Eqs. (70)-(74): move every local element into the new rover frame."""
        if not self._pending:
            return
        buf = self.buf
        x, P = buf.x, buf.P
        inc = x[INC].copy()
        # the mast angles are a per-frame temporary: marginalise them (drop their rows)
        P[MAST, :] = 0.0
        P[:, MAST] = 0.0
        inv, J_inv = inverse(inc, jacobians=True)
        base, J_a, J_b = compose(inv, x[BASE], jacobians=True)
        k = len(self.slots)
        # ⊖x ⊕ m for every landmark; Ct = d/dm is the same for all of them
        new_lm, J_lm, Ct = inverse_compose_points(inc, x[FIRST_LANDMARK:].reshape(k, 3))
        E = np.r_[0:6, FIRST_LANDMARK : buf.n]  # elements that move; INC drops out
        U = np.empty((len(E), 6))  # d element' / d increment
        U[:6] = J_a @ J_inv
        U[6:] = J_lm.reshape(3 * k, 6)

        def T_rows(M):  # blockdiag(J_b, Ct, ..., Ct) @ M without forming the matrix
            out = np.empty_like(M)
            out[:6] = J_b @ M[:6]
            if k:
                out[6:] = (Ct @ M[6:].reshape(k, 3, M.shape[1])).reshape(3 * k, M.shape[1])
            return out

        Pee = P[np.ix_(E, E)]
        TPT = T_rows(T_rows(Pee).T)  # T P_ee T^T (P_ee symmetric)
        TPU = T_rows(P[np.ix_(E, np.r_[8:14])]) @ U.T
        Pnew = TPT + TPU + TPU.T + U @ P[INC, INC] @ U.T
        P[np.ix_(E, E)] = 0.5 * (Pnew + Pnew.T)
        P[INC, :] = 0.0
        P[:, INC] = 0.0
        x[BASE] = base
        x[FIRST_LANDMARK:] = new_lm.ravel()
        x[INC] = 0.0
        x[5] = wrap_angle(x[5])
        self._pending = False
        self._frame_pose = None  # X_B moved

    # -- the local map in its base frame ---------------------------------------------------
    def pose_estimate(self):
        """Rover pose in G, ``X_B^G ⊕ (⊖ ^R X_B) ⊕ x_inc``, and its covariance.

        ``T = X_B^G ⊕ (⊖ ^R X_B)``, the rover frame of the last compounding in G, changes
        only at camera frames; it is kept until then, so a step costs one composition.
        The three parts are uncorrelated here (Eq. (39), and the increment as in
        :meth:`predict`)."""
        x, P = self.buf.x, self.buf.P
        if self._frame_pose is None:
            inv, J_inv = inverse(x[BASE], jacobians=True)
            T, J_g, J_l = compose(self.glob.base, inv, jacobians=True)
            J_l = J_l @ J_inv
            self._frame_pose = (T, J_g @ self.glob.base_cov @ J_g.T + J_l @ P[BASE, BASE] @ J_l.T)
        T, cov_T = self._frame_pose
        pose, J_T, J_i = compose(T, x[INC], jacobians=True)
        cov = J_T @ cov_T @ J_T.T + J_i @ P[INC, INC] @ J_i.T
        return pose, 0.5 * (cov + cov.T)

    def _local_map(self):
        """Rover pose, ids, landmarks and joint covariance in the base frame (for joining)."""
        self._compound()
        x, P = self.buf.x, self.buf.P
        ids = sorted(self.slots)
        k = len(ids)
        idx = np.concatenate([np.arange(6)] + [np.arange(self.slots[i], self.slots[i] + 3) for i in ids])
        rover, J_inv = inverse(x[BASE], jacobians=True)
        m_base, J_r, J_m = compose_points(rover, x[idx[6:]].reshape(k, 3))
        A = np.zeros((6 + 3 * k, 6 + 3 * k))  # d [rover, m^B] / d [^R X_B, ^R m]
        A[:6, :6] = J_inv
        A[6:, :6] = (J_r @ J_inv).reshape(3 * k, 6)
        for i in range(k):
            A[6 + 3 * i : 9 + 3 * i, 6 + 3 * i : 9 + 3 * i] = J_m
        P_base = A @ P[np.ix_(idx, idx)] @ A.T
        return rover, ids, m_base, 0.5 * (P_base + P_base.T)

    def landmarks_in_rover_frame(self):
        """``(ids, ^R m (k, 3))``: the local landmarks in the current rover frame."""
        self._compound()
        ids = sorted(self.slots)
        return ids, np.array([self.buf.x[self.slots[i] : self.slots[i] + 3] for i in ids]).reshape(-1, 3)
