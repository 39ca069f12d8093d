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
2. fuses the landmarks seen in both maps with the constraint filter (Eqs. (56)-(62)):
   ``C x = 0`` with C picking ``m_old - m_new`` (Eq. (62)), ``S_c = C P C^T``,
   ``W_c = P C^T S_c^-1``, ``x_c = x + W_c (0 - C x)`` and ``P_c = P - W_c S_c W_c^T``
   (Eq. (58) prints a plus: the minus of NOTES.md is right);
3. removes the duplicates (the new copies, now equal to the old ones) and drops the old
   base pose, which nothing refers to any more (marginalisation: delete its rows).
"""

from __future__ import annotations

import numpy as np

from scipy.linalg import solve_triangular

from ..geometry import compose, compose_points, euler_to_matrix, wrap_angle
from .ekf_core import FilterDiverged, block_diag_rows


class GlobalMap:
    """Global state ``[X_B (6), m_1, m_2, ...]`` (G frame) and its covariance."""

    def __init__(self, base_pose, base_cov):
        self.x = np.asarray(base_pose, dtype=float).copy()
        self.P = np.asarray(base_cov, dtype=float).copy()
        self.ids: list[int] = []  # landmark id of each 3-block after the base
        self.joins = 0
        self.fused = 0  # landmarks fused by the constraint filter, over all joins

    @property
    def base(self) -> np.ndarray:
        return self.x[:6]

    @property
    def base_cov(self) -> np.ndarray:
        return self.P[:6, :6]

    @property
    def n_landmarks(self) -> int:
        return len(self.ids)

    def rover_in_global(self, pose_local, cov_local):
        """``X_B ⊕ x_R^S`` and its covariance (no cross-covariance, Eq. (39))."""
        pose, J_b, J_l = compose(self.base, pose_local, jacobians=True)
        cov = J_b @ self.base_cov @ J_b.T + J_l @ cov_local @ J_l.T
        return pose, 0.5 * (cov + cov.T)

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
        ``P_local`` (6 + 3k)^2 ordered [pose, m_1, ..., m_k]."""
        lm_ids = [int(i) for i in lm_ids]
        k = len(lm_ids)
        lm_local = np.asarray(lm_local, dtype=float).reshape(k, 3)
        n = len(self.x)  # 6 + 3 * n_global
        xB, PG = self.x[:6], self.P
        C_B = euler_to_matrix(xB[3:])

        # -- 1. transform the submap into G (Eqs. (50)-(55)) -------------------------------
        base_new, J_B, J_l = compose(xB, pose_local, jacobians=True)
        m_new, J_Bm, _ = compose_points(xB, lm_local)
        J_Bm = J_Bm.reshape(3 * k, 6)  # d m_new / d X_B, stacked
        # stacked Jacobian of the global rows that depend on X_B: [base_new; m_new]
        J_top = np.vstack([J_B, J_Bm])  # (6 + 3k, 6)
        N = n + 3 * k  # new layout: [base_new (6), old landmarks, new landmarks]
        x = np.empty(N)
        x[:6] = base_new
        x[6:n] = self.x[6:]
        x[n:] = m_new.ravel()
        # global part A_G P_G A_G^T, then the local part A_L P_L A_L^T with
        # A_L = blockdiag(J_l, C_B, ..., C_B); rows that depend on X_B and the submap are
        # [0:6] (new base) and [n:N] (new landmarks); the old landmarks [6:n] keep theirs
        dep = J_top @ PG[:6, :6] @ J_top.T + block_diag_rows(J_l, C_B, block_diag_rows(J_l, C_B, P_local).T)
        dep = 0.5 * (dep + dep.T)
        cross = J_top @ PG[:6, 6:]  # (6 + 3k, n - 6)
        P = np.empty((N, N))
        P[6:n, 6:n] = PG[6:, 6:]
        P[:6, 6:n], P[n:, 6:n] = cross[:6], cross[6:]
        P[6:n, :6], P[6:n, n:] = cross[:6].T, cross[6:].T
        P[:6, :6], P[:6, n:] = dep[:6, :6], dep[:6, 6:]
        P[n:, :6], P[n:, n:] = dep[6:, :6], dep[6:, 6:]
        x[5] = wrap_angle(x[5])

        # -- 2. fuse landmarks seen in both maps (Eqs. (56)-(62)), 3. drop the duplicates --
        slot_old = {lid: 6 + 3 * j for j, lid in enumerate(self.ids)}
        shared = [(slot_old[lid], n + 3 * i) for i, lid in enumerate(lm_ids) if lid in slot_old]
        if not shared:
            self.x, self.P = x, P
        else:
            a = (np.array([s for s, _ in shared])[:, None] + np.arange(3)).ravel()
            b = (np.array([s for _, s in shared])[:, None] + np.arange(3)).ravel()
            keep = np.setdiff1d(np.arange(N), b)  # drops the new copies: equal to the old ones once fused
            B = P[:, a] - P[:, b]  # P C^T with C = [.. I .. -I ..] (Eq. (62))
            S = B[a] - B[b]  # C P C^T (Eq. (60))
            try:
                L = np.linalg.cholesky(0.5 * (S + S.T))
            except np.linalg.LinAlgError:
                raise FilterDiverged("join: constraint covariance S_c is not positive definite") from None
            resid = -(x[a] - x[b])  # b - C x with b = 0
            # W_c S_c W_c^T = V V^T with V = W_c L; only the kept rows are needed
            V = solve_triangular(L, B[keep].T, lower=True, check_finite=False).T
            self.x = x[keep] + V @ solve_triangular(L, resid, lower=True, check_finite=False)  # Eq. (57)
            self.P = P[np.ix_(keep, keep)]
            self.P -= V @ V.T  # Eq. (58) with the minus sign of NOTES.md: exactly symmetric
            self.fused += len(shared)
        self.ids = self.ids + [lid for lid in lm_ids if lid not in slot_old]
        self.joins += 1
        if not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.P))):
            raise FilterDiverged("join produced non-finite values")
