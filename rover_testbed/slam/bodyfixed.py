"""Body-fixed (robocentric) SLAM with local submaps (paper Sec. 5).

The local state is expressed in the current rover frame R (Eq. (63)): ``^R X_B``, the pose
of the submap's base frame seen from the rover, and the landmarks in rover coordinates.
State layout (a :class:`~.ekf_core.StateBuffer`)::

    [x_{k-1}^k (0:6) | mast [pan, tilt] (6:8) | ^R X_B (8:14) | ^R m_1, ^R m_2, ...]

The increment sits where EKF-SLAM keeps the rover pose, so the shared update sees
landmarks from it unchanged, and what compounding moves (``8:``) is one contiguous block.

* predict (Eq. (65)): the motion increment ``x_{k-1}^k`` (pose of the new rover frame in
  the old one, Eq. (12) integrated from the zero pose), with covariance ``Q`` and no
  correlation with the rest, is kept as the pending motion and written into its slot when
  the map is next used;
* update (Eqs. (66)-(69)): a landmark is seen from the new frame as ``⊖x_{k-1}^k ⊕ ^R m``,
  i.e. ``h(x_{k-1}^k, ^R m, mast)`` with the shared camera model, so the shared EKF
  machinery (:func:`.ekf_core.observe`) runs with the increment as its rover pose; new
  landmarks enter as ``g(z, x_{k-1}^k, mast)`` in the old frame;
* compounding (Eqs. (70)-(74)), done when the map is next used (see :meth:`predict`): every
  local element moves into the new rover frame, ``^R X_B <- ⊖x ⊕ ^R X_B`` and
  ``^R m <- ⊖x ⊕ ^R m``, with the pose-composition Jacobians of :mod:`..geometry`; the
  increment then leaves the state (its slot is zeroed). Cost O(n^2) in the local size.
  Departures from the print: Eqs. (64), (70) and (71) write ``^R X(k-1) ⊕ x_{k-1}^k`` (and
  (64) ``x ⊕ ^R X``); an element seen from the old frame is seen from the new one as
  ``⊖x_{k-1}^k ⊕ ^R X(k-1)``, which is what is computed. Eqs. (72)-(73) give each
  element's own block only; the full covariance is moved here, the cross-covariances
  between elements (and with the increment, after an update) included, as Castellanos
  et al.'s robocentric compounding needs.

Submaps (Eqs. (75)-(77)): when the local map holds ``submap_size`` landmarks it is
re-expressed in its base frame (rover pose ``⊖ ^R X_B``, landmarks ``(⊖ ^R X_B) ⊕ ^R m``)
and joined to the global map exactly as the submap filter does (:mod:`.joining`); the
constraint ``^R X_i^G - ^R X_i^s = 0`` of Eq. (77) is the constraint filter there (Eq.
(77) prints ``c = [0 I I]``, a sum; the constraint that a landmark's two copies agree is
their difference, ``[0 I -I]``).
Departure: the paper keeps the global map robocentric too; we keep it in G, which is the
same information and makes the global pose ``X_B ⊕ (⊖ ^R X_B)`` directly available.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import blas

from ..geometry import compose_gaussian, compose_points, inverse, inverse_compose, inverse_compose_points, wrap_angle
from . import ekf_core as core
from .pending_motion import PendingMotion
from .readout import stack_parts
from .joining_filter import JoiningFilter

INC = core.ROVER  # the increment sits where EKF-SLAM keeps the rover pose: h sees from it
BASE = slice(8, 14)
FIRST_LANDMARK = 14
MOVING = slice(8, None)  # what compounding moves: the base pose and the landmarks


class BodyFixedSlam(JoiningFilter):
    """Robocentric local submaps joined into a global map."""

    name = "bodyfixed"

    def _reset_local(self) -> None:
        self.buf = core.StateBuffer(np.zeros(FIRST_LANDMARK), np.zeros((FIRST_LANDMARK, FIRST_LANDMARK)))
        self.slots: dict[int, int] = {}
        self.motion = PendingMotion(self._template.motion_noise, self._prepared)  # what the INC slot is to hold
        self.counts = core.ReadingCounts()

    def _local_counts(self) -> core.ReadingCounts:
        return self.counts

    # -- filter steps ------------------------------------------------------------------
    def _motion(self):
        """The increment slot's motion; the slot restarts empty after every camera frame
        (the map is moved into the rover frame there), so its content at every step, the
        increments accumulated since the last frame, is known before the filter runs and
        :meth:`prepare` computes it ahead."""
        return self.motion

    def predict(self, dt, v, omega, spans=None) -> None:
        """Eq. (65): the motion increment over sub-steps ``dt`` with its covariance
        (inputs as :meth:`.ekf.EkfSlam.predict` takes them).

        The pending motion is the motion since the map was last moved into the rover frame:
        a new increment is composed onto it (``x <- x ⊕ dx``, covariances by the composition
        Jacobians, :class:`.pending_motion.PendingMotion`). Between frames the increment is
        uncorrelated with the map (a frame's update correlates them, and the compounding
        that follows it empties the slot), so only its own 6 x 6 block changes: O(1) a
        step, and the slot is written only when the map is next used (:meth:`_load_motion`).
        The map itself is moved (Eqs. (70)-(74), O(n^2)) then too, at a camera frame or a
        join.
        Departure: the paper moves it every step; with no reading in between, both give
        the same estimate to first order, and this costs O(1) instead of O(n^2) a step.
        """
        self.motion.add(dt, v, omega, spans)

    def _load_motion(self) -> None:
        """Write the pending motion into the increment slot (empty since the last
        compounding, which zeroed its rows)."""
        inc, P_inc = self.motion.value()
        self.buf.x[INC] = inc
        self.buf.P[INC, INC] = P_inc

    def update_frame(self, mast, ids, z):
        """Eqs. (66)-(69) for one camera frame, seen from the new rover frame."""
        t = self._template
        self._anchor_moved()  # the update moves ^R X_B (and compounding below, again)
        self._load_motion()
        stats = core.observe_frame(self.buf, self.slots, self.counts, mast, ids, z, t.reading_noise, t.mast_var, t.geom,
                                   t.gate)
        self._compound(after_update=True)  # the frame's new landmarks sit in the old frame
        self._join_if_full(len(ids))
        return stats

    def _compound(self, after_update: bool = False) -> None:
        """Eqs. (70)-(74): move every local element into the new rover frame. Needed after
        a frame's update, and otherwise while motion is pending."""
        if not after_update:
            if self.motion.empty:
                return
            self._load_motion()
        buf = self.buf
        x, P = buf.x, buf.P
        inc = x[INC].copy()
        base, J_x, J_b = inverse_compose(inc, x[BASE], jacobians=True)
        k = len(self.slots)
        # ⊖x ⊕ m for every landmark; Ct = d/dm is the same for all of them
        new_lm, J_lm, Ct = inverse_compose_points(inc, x[FIRST_LANDMARK:].reshape(k, 3))
        ne = buf.n - 8  # the moving elements' entries
        U = np.empty((ne, 6))  # d moved element / d increment
        U[:6] = J_x
        U[6:] = J_lm.reshape(3 * k, 6)

        # with T = blockdiag(J_b, Ct, ..., Ct) = d moved element / d element:
        # P_ee <- T P_ee T^T + T P_ei U^T + U P_ie T^T + U P_ii U^T
        #       = T P_ee T^T + A U^T + U A^T,  A = T P_ei + U P_ii / 2 (rank 6 each)
        A = core.block_diag_rows(J_b, Ct, P[MOVING, INC]) + 0.5 * (U @ P[INC, INC])
        M = P[MOVING, MOVING]
        # W = T P_ee T^T / 2 + A U^T in two passes of 3 x 3 blocks, then P_ee <- W + W^T
        # (exactly symmetric; scaling by 1/2 is exact). First T P_ee / 2: J_b on the base's
        # rows, Ct on each landmark's 3 rows; then that times T^T: Ct^T on every 3-column
        # group of each row (6 + 3k = 3 (k + 2) columns), the base's two groups redone by J_b
        Yt = buf.scratch(ne, slot=1)
        np.matmul(0.5 * J_b, M[:6], out=Yt[:6])
        np.matmul(0.5 * Ct, M[6:].reshape(k, 3, ne), out=Yt[6:].reshape(k, 3, ne))
        W = buf.scratch(ne, slot=0)
        np.matmul(Yt.reshape(-1, 3), Ct.T, out=W.reshape(-1, 3))
        np.matmul(Yt[:, :6], J_b.T, out=W[:, :6])
        Wt = blas.dgemm(1.0, U, A, beta=1.0, c=W.T, trans_b=1, overwrite_c=1)  # W^T + U A^T, in place
        np.add(Wt, Wt.T, out=M)
        # the increment leaves the state, and the mast angles (a per-frame temporary) are
        # marginalised: their rows go
        P[:8, :] = 0.0
        P[:, :8] = 0.0
        x[BASE] = base
        x[FIRST_LANDMARK:] = new_lm.ravel()
        x[INC] = 0.0
        x[BASE.start + 5] = wrap_angle(x[BASE.start + 5])
        self.motion.clear()
        self._anchor_moved()  # ^R X_B moved

    # -- read-outs (anchor and pose in it) and the local map in its base frame -----------
    def _anchor_parts(self):
        """The anchor is ``T = X_B^G ⊕ (⊖ ^R X_B)``, the rover frame of the last compounding
        in G; it moves at every frame. The parts are X_B^G and ^R X_B with covariances."""
        P = self.buf.P
        return self.glob.base.copy(), self.glob.base_cov.copy(), self.buf.x[BASE].copy(), P[BASE, BASE].copy()

    @staticmethod
    def _resolve_anchors(parts):
        X_B, cov_B, R_XB, P_BB = stack_parts(parts, 4)
        inv, J_inv = inverse(R_XB, jacobians=True)
        return compose_gaussian(X_B, cov_B, inv, J_inv @ P_BB @ np.swapaxes(J_inv, 1, 2))

    def _pose_in_anchor(self):
        """The pending increment (None after compounding), uncorrelated with the anchor
        between frames (Eq. (39), and the increment as in :meth:`predict`)."""
        return None if self.motion.empty else self.motion.value()

    def _local_map(self):
        """Rover pose, ids, landmarks and joint covariance in the base frame (for joining),
        landmarks in state order."""
        self._compound()
        x, P = self.buf.x, self.buf.P
        ids = sorted(self.slots, key=self.slots.get)
        k = len(ids)
        rover, J_inv = inverse(x[BASE], jacobians=True)
        m_base, J_r, J_m = compose_points(rover, x[FIRST_LANDMARK:].reshape(k, 3))
        # A = d [rover, m^B] / d [^R X_B, ^R m] = [[J_inv, 0], [J_r J_inv, blockdiag(J_m)]]
        below = (J_r @ J_inv).reshape(3 * k, 6)
        P_base = core.block_diag_rows(J_inv, J_m, core.block_diag_rows(J_inv, J_m, P[MOVING, MOVING], below).T, below)
        return rover, ids, m_base, 0.5 * (P_base + P_base.T)

    def _local_slots(self) -> dict:
        return self.slots

    def _local_landmarks_in_base(self, ids):
        """``m^B = ⊖ ^R X_B ⊕ ^R m`` with its covariance from the joint block of ^R X_B and
        ^R m, per landmark (O(k)). Both sit in the rover frame of the last compounding, and
        m^B does not depend on which rover frame that is, so no pending motion is needed."""
        x, P = self.buf.x, self.buf.P
        start = np.array([self.slots[i] for i in ids])
        rows = np.concatenate([np.broadcast_to(np.arange(BASE.start, BASE.stop), (len(ids), 6)),
                               start[:, None] + np.arange(3)], axis=1)  # (k, 9): ^R X_B, ^R m
        m_B, J_a, Ct = inverse_compose_points(x[BASE], x[start[:, None] + np.arange(3)])
        J = np.concatenate([J_a, np.broadcast_to(Ct, (len(ids), 3, 3))], axis=2)  # (k, 3, 9)
        return m_B, J @ P[rows[:, :, None], rows[:, None, :]] @ np.swapaxes(J, 1, 2)

    def landmarks_in_rover_frame(self):
        """``(ids, ^R m (k, 3))``: the local landmarks in the current rover frame. Does not
        change the filter: with motion pending, the means are moved into the rover frame as
        :meth:`_compound` moves them (Eq. (71), the same call), the map itself left as it
        is (moving it between frames would change later estimates at second order, as
        :meth:`landmark_estimates` notes); no covariance is needed for them."""
        k = len(self.slots)
        lm = self.buf.x[FIRST_LANDMARK:].reshape(k, 3)  # in state order, as _compound takes them
        if not self.motion.empty:
            lm = inverse_compose_points(self.motion.value()[0], lm)[0]
        ids = sorted(self.slots)
        return ids, lm[[(self.slots[i] - FIRST_LANDMARK) // 3 for i in ids]].reshape(-1, 3)
