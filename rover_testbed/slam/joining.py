"""Sequential map joining (paper Sec. 4.3-4.4): the global map that local submaps join.

The global map holds the pose of the current submap's base ``X_B`` (6, in G) and the
global landmarks; its covariance never correlates with the local submap's (Eq. (39)), so
the local filter runs alone and the global rover pose is ``X_B ⊕ x_R^S``.

A join (:meth:`GlobalMap.join`) takes a local submap expressed in its base frame (the
rover's pose in it and its landmarks, with their joint covariance) and

1. transforms it into G (Eqs. (50)-(55)): ``X_B' = X_B ⊕ x_R^S`` becomes the next base,
   each local landmark ``m^G = X_B ⊕ m^S``; the covariance is ``A P A^T`` with the
   pose-composition Jacobians, computed block by block (O(n k + k^2) for n global and
   k local entries);
2. fuses the landmarks seen in both maps with the constraint filter (Eqs. (56)-(60)):
   ``C x = 0`` with C picking ``m_old - m_new``, ``S_c = C P C^T``,
   ``W_c = P C^T S_c^-1``, ``x_c = x + W_c (0 - C x)`` and ``P_c = P - W_c S_c W_c^T``
   (Eq. (58) prints a plus: the minus of NOTES.md is right). Departure from Eq. (62):
   the paper's ``C = [-I I 0 -I]`` states the constraint on the local coordinates
   (``m^G - X_S - m^S``, translation only); here it is stated after the exact, nonlinear
   transform of step 1, as ``[I -I]`` on the two copies in G, so the base attitude enters
   through the transform's Jacobians instead of being left out;
3. removes the duplicates (the new copies, now equal to the old ones) and drops the old
   base pose, which nothing refers to any more (marginalisation: delete its rows).

In place: the map lives in a growable buffer; the new base overwrites the old one's rows,
only the unshared new landmarks are appended, and the duplicates enter the constraint
filter only through their covariances with the kept rows, so a join writes O(N k) new
entries and its cost is the O(N^2 s) correction for s shared landmarks.
"""

from __future__ import annotations

import numpy as np

from ..geometry import compose, compose_points, euler_to_matrix, wrap_angle
from .ekf_core import StateBuffer, block_diag_rows, check_health, cholesky_lower, correct, solve_lower


class GlobalMap:
    """Global state ``[X_B (6), m_1, m_2, ...]`` (G frame) and its covariance, in a
    :class:`~.ekf_core.StateBuffer`: a join grows and updates it in place, so the old
    landmarks' block, the bulk of the map, is never copied."""

    def __init__(self, base_pose, base_cov):
        self.buf = StateBuffer(np.asarray(base_pose, dtype=float), np.asarray(base_cov, dtype=float))
        self.ids: list[int] = []  # landmark id of each 3-block after the base
        self.joins = 0
        self.fused = 0  # landmarks fused by the constraint filter, over all joins

    x = property(lambda self: self.buf.x, doc="State mean (6 + 3N,), a view.")
    P = property(lambda self: self.buf.P, doc="Covariance (6 + 3N, 6 + 3N), a view.")

    def copy(self, room: int = 0) -> "GlobalMap":
        """An independent copy with room for ``room`` more state entries (a join appends
        3 per new landmark)."""
        out = GlobalMap.__new__(GlobalMap)
        out.buf, out.ids, out.joins, out.fused = self.buf.copy(room), list(self.ids), self.joins, self.fused
        return out

    @property
    def base(self) -> np.ndarray:
        return self.x[:6]

    @property
    def base_cov(self) -> np.ndarray:
        return self.P[:6, :6]

    @property
    def n_landmarks(self) -> int:
        return len(self.ids)

    def slots(self) -> dict:
        """Landmark id -> index of its first entry in the state."""
        return {lid: 6 + 3 * j for j, lid in enumerate(self.ids)}

    def landmark_estimates(self):
        """``(ids (N,), means (N, 3), covariances (N, 3, 3))`` sorted by id."""
        if not self.ids:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
        order = np.argsort(self.ids)
        rows = 6 + 3 * order[:, None] + np.arange(3)[None, :]
        ids = np.asarray(self.ids, dtype=np.int64)[order]
        return ids, self.x[rows], self.P[rows[:, :, None], rows[:, None, :]]

    def join(self, pose_local, lm_ids, lm_local, P_local) -> None:
        """Join a local submap: rover pose ``pose_local`` (6) and landmarks ``lm_local``
        (k, 3) with ids ``lm_ids`` (k,) in the submap's base frame, joint covariance
        ``P_local`` (6 + 3k)^2 ordered [pose, m_1, ..., m_k].

        The transformed submap has rows ``[X_B' (6), m_1^G..m_k^G]`` (the "moving" rows,
        which depend on X_B and the submap). Of its landmarks, those already in the map
        (shared) are fused and then dropped, so only the rest is appended: the kept layout
        is ``[X_B', old landmarks, new unshared landmarks]``, and the constraint filter
        needs the dropped rows only through their covariances with the kept ones."""
        lm_ids = [int(i) for i in lm_ids]
        k = len(lm_ids)
        lm_local = np.asarray(lm_local, dtype=float).reshape(k, 3)
        n = self.buf.n  # 6 + 3 * n_global
        xB, PG = self.x[:6].copy(), self.P
        C_B = euler_to_matrix(xB[3:])

        # -- 1. transform the submap into G (Eqs. (50)-(55)) -------------------------------
        base_new, J_B, J_l = compose(xB, pose_local, jacobians=True)
        m_new, J_Bm, _ = compose_points(xB, lm_local)
        # Jacobian of the moving rows w.r.t. X_B: [J_B; d m^G / d X_B]; w.r.t. the submap
        # A_L = blockdiag(J_l, C_B, ..., C_B). The old landmarks keep their rows.
        J_top = np.vstack([J_B, J_Bm.reshape(3 * k, 6)])  # (6 + 3k, 6)
        dep = J_top @ PG[:6, :6] @ J_top.T + block_diag_rows(J_l, C_B, block_diag_rows(J_l, C_B, P_local).T)
        dep = 0.5 * (dep + dep.T)  # covariance of the moving rows
        cross = J_top @ PG[:6, 6:]  # (6 + 3k, n - 6): moving rows x old landmarks

        slot_old = self.slots()
        is_shared = np.array([lid in slot_old for lid in lm_ids], dtype=bool)
        new_lm = np.flatnonzero(~is_shared)
        kept = np.r_[0:6, (6 + 3 * new_lm[:, None] + np.arange(3)).ravel()]  # moving rows kept
        dropped = (6 + 3 * np.flatnonzero(is_shared)[:, None] + np.arange(3)).ravel()

        # write the kept layout in place: the moving rows go to [0:6] and the end
        s = self.buf.grow(3 * len(new_lm))
        rows = np.r_[0:6, s.start : s.stop]  # where the kept moving rows sit
        x, P = self.buf.x, self.buf.P
        x[rows] = np.r_[base_new, m_new[new_lm].ravel()]
        x[5] = wrap_angle(x[5])
        P[np.ix_(rows, rows)] = dep[np.ix_(kept, kept)]
        P[rows, 6:n] = cross[kept]
        P[6:n, rows] = cross[kept].T

        # -- 2. fuse the shared landmarks (Eqs. (56)-(62)); 3. their new copies drop out --
        if len(dropped):
            a = (np.array([slot_old[lm_ids[i]] for i in np.flatnonzero(is_shared)])[:, None] + np.arange(3)).ravel()
            # C P with C = [.. I .. -I ..] (see step 2 above) on the kept rows, as rows (3s, N)
            # (row gathers of the symmetric P are contiguous): old copies minus new copies
            Bt = P[a]
            Bt[:, rows] -= dep[np.ix_(dropped, kept)]
            Bt[:, 6:n] -= cross[dropped]
            # C P C^T (Eq. (60)): Bt at the old copies minus Bt at the new copies
            S = Bt[:, a] - (cross[dropped][:, a - 6].T - dep[np.ix_(dropped, dropped)])
            L = cholesky_lower(0.5 * (S + S.T), "join: constraint covariance S_c")
            resid = -(x[a] - m_new[is_shared].ravel())  # b - C x with b = 0
            # Eqs. (57)-(58), with the minus sign of NOTES.md: the EKF correction with
            # B = P C^T and S_c = L L^T, the same as a filter update's
            correct(self.buf, Bt.T, L, solve_lower(L, resid), scratch=False)
            self.fused += int(np.sum(is_shared))
        self.ids = self.ids + [lm_ids[i] for i in new_lm]
        self.joins += 1
        check_health(self.buf, "join")
