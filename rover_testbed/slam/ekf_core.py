"""EKF-SLAM maths on a block-structured state, shared by the standard, submap and
body-fixed filters (Sec. 3; Sec. 4 applies the same maths to a local block).

Layout of a :class:`StateBuffer` used for SLAM: the pose the landmarks are seen from at
``0:6`` (EKF-SLAM's rover pose; the body-fixed filter's motion increment, whose base pose
then sits at ``8:14``, before its landmarks), the two mast angles at ``6:8`` (a per-frame
temporary, see :func:`begin_frame`), then 3-D landmarks. Every
function here touches only the blocks it needs, so a prediction costs O(n), an
augmentation O(n) and an update O(n^2) in the state size n; nothing forms a dense n x n
Jacobian product (that would be O(n^3)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import blas, lapack

from .. import camera_model
from ..geometry import wrap_angle

ROVER = slice(0, 6)
MAST = slice(6, 8)
SENSOR = np.arange(8)  # rover pose + mast angles: what h and g depend on besides the landmark


class FilterDiverged(RuntimeError):
    """The filter's numbers stopped making sense (non-finite, negative variance, S not
    positive definite). The message says what and where."""


CAPACITY_GROWTH = 2  # a StateBuffer's room grows by this factor in each dimension when full
SCRATCH_ROOM = 1.44  # a work array holds this many times n^2 entries: room for n to grow 1.2x


class StateBuffer:
    """State mean ``x`` and covariance ``P`` with room to grow (amortised O(n) appends)."""

    def __init__(self, x0, P0, capacity: int | None = None):
        """``capacity``: entries before the first reallocation; by default twice the
        state's size (at least 64)."""
        n = len(x0)
        cap = max(64, CAPACITY_GROWTH * n) if capacity is None else max(capacity, n)
        self._x = np.zeros(cap)
        self._P = np.zeros((cap, cap))
        self.n = n
        self._x[:n] = x0
        self._P[:n, :n] = P0
        self._scratch = [None, None]  # see scratch()

    @property
    def x(self) -> np.ndarray:
        """View of the state mean (n,)."""
        return self._x[: self.n]

    @property
    def P(self) -> np.ndarray:
        """View of the covariance (n, n)."""
        return self._P[: self.n, : self.n]

    def grow(self, k: int) -> slice:
        """Append ``k`` zero entries; returns their slice."""
        need = self.n + k
        if need > len(self._x):
            cap = max(need, CAPACITY_GROWTH * len(self._x))
            x, P = np.zeros(cap), np.zeros((cap, cap))
            x[: self.n] = self.x
            P[: self.n, : self.n] = self.P
            self._x, self._P = x, P
        s = slice(self.n, need)
        self.n = need
        self._x[s] = 0.0
        self._P[s, :need] = 0.0
        self._P[:need, s] = 0.0
        return s

    def copy(self, room: int = 0) -> "StateBuffer":
        """An independent copy with room for ``room`` more entries, and no more: the spare
        capacity and the work arrays are not copied."""
        return StateBuffer(self.x, self.P, capacity=self.n + room)

    def __deepcopy__(self, memo) -> "StateBuffer":
        """The same state and capacity, without the work arrays (whatever they hold is
        never read before it is written, and they can be as large as P)."""
        out = StateBuffer.__new__(StateBuffer)
        memo[id(self)] = out
        out.n, out._x, out._P, out._scratch = self.n, self._x.copy(), self._P.copy(), [None, None]
        return out

    def scratch(self, m: int | None = None, slot: int = 0) -> np.ndarray:
        """A contiguous (m, m) work array (``m``: by default n) for products the size of P,
        kept between calls (its contents are whatever the last user left): a fresh n x n
        temporary at every update costs the page faults of a new allocation, which grows
        with n. ``slot`` 0 or 1: two independent arrays, for a computation that needs two.
        The filter updates (:func:`correct`) and the body-fixed compounding use them; a
        join, rare, allocates its own."""
        m = self.n if m is None else m
        need = m * m
        work = self._scratch[slot]
        if work is None or len(work) < need:
            self._scratch[slot] = None  # let the old one go first
            work = self._scratch[slot] = np.empty(int(SCRATCH_ROOM * need) + 1)
        return work[:need].reshape(m, m)


def block_diag_rows(J, C, M, below=None):
    """``A @ M`` for ``A = blockdiag(J, C, ..., C)`` without forming A: ``J`` (6, 6) acts on
    the first 6 rows of ``M`` (6 + 3k, m), ``C`` (3, 3) on each following 3-row block. The
    Jacobian of moving a pose and k points by one transformation. With ``below`` (3k, 6),
    A also has that block under J (points that depend on the pose as well)."""
    out = np.empty_like(M)
    out[:6] = J @ M[:6]
    k = (len(M) - 6) // 3
    if k:
        out[6:] = (C @ M[6:].reshape(k, 3, M.shape[1])).reshape(3 * k, M.shape[1])
        if below is not None:
            out[6:] += below @ M[:6]
    return out


def cholesky_lower(S, what: str = "innovation covariance S") -> np.ndarray:
    """Lower Cholesky factor L of the symmetric ``S`` (``S = L L^T``), by LAPACK directly
    (numpy's wrapper costs more than the factorisation at these sizes). Raises
    FilterDiverged if ``S`` is not positive definite."""
    L, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0:
        raise FilterDiverged(f"{what} is not positive definite")
    return L


def solve_lower(L, b) -> np.ndarray:
    """``L^-1 b`` for a lower-triangular ``L`` (m, m) and a vector ``b`` (m,)."""
    return blas.dtrsv(L, b, lower=1)


def right_solve_lower_t(B, L, overwrite: bool = False) -> np.ndarray:
    """``B L^-T`` for ``B`` (n, m) and a lower-triangular ``L`` (m, m). ``overwrite``: the
    result may take B's memory (in place when B is Fortran-ordered, e.g. the transpose of a
    C-ordered array; otherwise BLAS works on a copy either way)."""
    return blas.dtrsm(1.0, L, B, side=1, lower=1, trans_a=1, overwrite_b=int(overwrite))


def predict_block(buf: StateBuffer, r: slice, x_r, F, Q) -> None:
    """Eq. (20): move block ``r`` to ``x_r``; ``P_rr <- F P_rr F^T + Q``, ``P_rm <- F P_rm``.
    The landmark block P_mm is untouched (Eq. (13): landmarks are static)."""
    P = buf.P
    buf.x[r] = x_r
    rows = F @ P[r, :]  # [F P_rr, F P_rm]
    P_rr = rows[:, r] @ F.T + Q
    P[r, :] = rows
    P[:, r] = rows.T  # P_mr = P_rm^T exactly, so P stays exactly symmetric
    P[r, r] = 0.5 * (P_rr + P_rr.T)


def augment(buf: StateBuffer, idx, m, G_s, G_z, R) -> slice:
    """Eqs. (29)-(31): append landmarks ``m`` (q, 3) (or one, (3,)) = g(z_i, x_s) of the
    state entries ``idx``, with ``G_s`` (q, 3, len(idx)) and ``G_z`` (q, 3, 3) (or one each);
    the readings' noise ``R`` (3, 3), or one per reading (q, 3, 3).

    With ``G`` the stacked ``G_s``: ``P_mx = G P_sx``, ``P_mm = G P_ss G^T +
    blockdiag(G_z R G_z^T)``, the landmarks correlated with each other through the
    sensor entries: the same as q augmentations one after the other, in one pass.
    Returns the slice of the new entries.
    """
    m = np.asarray(m, dtype=float).reshape(-1, 3)
    q = len(m)
    G = np.asarray(G_s, dtype=float).reshape(3 * q, len(idx))
    G_z = np.asarray(G_z, dtype=float).reshape(q, 3, 3)
    n = buf.n
    cross = G @ buf.P[idx, :]  # (3q, n): P_mx
    s = buf.grow(3 * q)
    P = buf.P
    buf.x[s] = m.ravel()
    P[s, :n] = cross
    P[:n, s] = cross.T
    Pmm = cross[:, idx] @ G.T
    Pmm = 0.5 * (Pmm + Pmm.T)
    noise = G_z @ R @ np.swapaxes(G_z, 1, 2)
    diag = Pmm.reshape(q, 3, q, 3)[np.arange(q), :, np.arange(q), :]  # (q, 3, 3) copies
    Pmm.reshape(q, 3, q, 3)[np.arange(q), :, np.arange(q), :] = diag + 0.5 * (noise + np.swapaxes(noise, 1, 2))
    P[s, s] = Pmm
    return s


def correct(buf: StateBuffer, B, L, a, scratch: bool = True) -> None:
    """Eqs. (35)-(36) from ``B = P H^T`` (n x m), ``S = H P H^T + R = L L^T`` and
    ``a = L^-1 r``: ``x += W r`` and ``P -= W S W^T = V V^T`` with ``W = B S^-1``,
    ``V = B L^-T``. Writing Eq. (36) as ``P - V V^T`` keeps P exactly symmetric at O(n^2)
    (``V V^T`` is a symmetric rank-m product), so no symmetrising pass is needed after it.
    NOTES.md allows this form; unlike the Joseph form ``(I - W H) P (I - W H)^T + W R W^T``
    (also O(n^2 m) with the block-sparse H: two more rank-3m corrections) it does not
    guarantee a positive semi-definite P in round-off, so :func:`check_health` watches the
    variances instead (tests/test_ekf.py checks the smallest eigenvalue over a run).
    ``scratch``: form ``V V^T`` in the buffer's kept work array (:meth:`StateBuffer.scratch`);
    False for a rare caller (a join), whose temporary is freed again. ``B`` may be
    overwritten: callers pass a temporary."""
    V = right_solve_lower_t(B, L, overwrite=True)  # B L^-T, in B's memory
    buf.x[:] += V @ a  # W r = B S^-1 r = V L^-1 r
    buf.P[...] -= np.matmul(V, V.T, out=buf.scratch()) if scratch else V @ V.T  # the same syrk, bit for bit


def begin_frame(buf: StateBuffer, mast, mast_var: float) -> None:
    """Put the frame's mast reading into the mast block ``6:8`` as a fresh state with
    covariance ``mast_var I`` and no correlation.

    All readings of one frame share the same mast-angle error. Carrying it as two state
    entries during the frame makes the sequential per-landmark updates and augmentations
    exact (the remaining range/azimuth/elevation noise is independent between readings),
    at O(n^2) per reading, instead of one stacked update with a dense correlated R
    (O(n^2 m + m^3) and one gate for the whole frame). Resetting the block here
    marginalises the previous frame's mast angles, which nothing observes again.
    """
    buf.x[MAST] = mast
    buf.P[MAST, :] = 0.0
    buf.P[:, MAST] = 0.0
    buf.P[MAST, MAST] = mast_var * np.eye(2)


@dataclass
class FrameStats:
    """Counts of one frame's readings: augmented, updated, rejected by the gate; and the
    landmarks in the state after the frame (before a submap filter joins its map)."""

    added: int = 0
    updated: int = 0
    rejected: int = 0
    landmarks: int = 0


@dataclass
class ReadingCounts:
    """Running counts over a filter's frames (the Estimates' counters): landmarks appended
    to the state (augmentations), readings that entered it (augmented or accepted) and
    readings the gate rejected."""

    features_added: int = 0
    readings_used: int = 0
    rejected: int = 0

    def add(self, other: "ReadingCounts") -> None:
        self.features_added += other.features_added
        self.readings_used += other.readings_used
        self.rejected += other.rejected


@dataclass(frozen=True)
class ReadingNoise:
    """A camera reading's noise: ``R`` (3 x 3: range, azimuth and elevation variances) and
    ``range_ref`` (m): 0, the range SD the same at any range (Table 1); d > 0, that of ``R``
    at d, growing as (range / d)^2 (a stereo pair's; a departure from the paper), at least
    ``floor`` (m); ``limits`` (m): the camera's range limits, which bound the true range of
    any reading (a new landmark's range is estimated within them, :meth:`new_landmarks`)."""

    R: np.ndarray
    range_ref: float = 0.0
    floor: float = 0.0
    limits: tuple = (0.0, math.inf)

    def at(self, ranges) -> np.ndarray:
        """The covariances of readings at ``ranges`` (M,) m: ``R`` (3, 3) for all if the
        range noise does not grow, else one (M, 3, 3) each."""
        R = np.asarray(self.R, dtype=float)
        if self.range_ref <= 0:
            return R
        ranges = np.asarray(ranges, dtype=float).reshape(-1)
        out = np.repeat(R[None], len(ranges), axis=0)
        out[:, 0, 0] = np.maximum(math.sqrt(R[0, 0]) * (ranges / self.range_ref) ** 2, self.floor) ** 2
        return out

    def new_landmarks(self, z_range):
        """``(ranges (q,), R)``: the ranges and reading covariances to initialise new landmarks
        read at ``z_range`` (q,) m with. A range noise the same at any range: the read ranges
        and ``R``. One that grows with the range: the read range's SD would be too small
        for a reading that came out short (and its error the larger), so the range is the
        mean and variance of its posterior given the reading, the true range within
        ``limits`` with a prior density growing as the range (landmarks spread over the
        ground): one quadrature per reading, on a grid in inverse range, where the noise is
        about the same at any range (a disparity's). Without a finite upper limit: the read
        range and its SD."""
        if self.range_ref <= 0 or not math.isfinite(self.limits[1]):  # without a limit, no prior to weigh it with
            return z_range, self.at(z_range)
        z_range = np.asarray(z_range, dtype=float).reshape(-1)
        a = math.sqrt(self.R[0, 0]) / self.range_ref ** 2  # range SD a r^2; about a in 1 / r
        s_min, s_max = 1.0 / self.limits[1], 1.0 / max(self.limits[0], 1e-3)  # inverse range
        # a fine grid 10 SDs either side of the reading and a geometric one over the whole span
        # (a reading that came out short may be of a far landmark), trapezoidal weights
        s0 = 1.0 / np.clip(z_range, 1.0 / s_max, 1.0 / s_min)
        u = np.linspace(-1.0, 1.0, 401)
        half = 10.0 * np.maximum(a, self.floor * s0**2)  # 10 SDs of the reading in inverse range
        fine = np.clip(s0[:, None] + half[:, None] * u[None], s_min, s_max)
        coarse = np.broadcast_to(np.geomspace(s_min, s_max, 1201), (len(z_range), 1201))
        grid = np.sort(np.concatenate([fine, coarse], axis=1), axis=1)
        step = np.diff(grid, axis=1)
        width = 0.5 * (np.pad(step, ((0, 0), (1, 0))) + np.pad(step, ((0, 0), (0, 1))))
        r = 1.0 / grid
        sd = np.maximum(a * r * r, self.floor)
        # density in s: prior r dr = r^3 ds, times the reading's likelihood
        logw = 3.0 * np.log(r) - np.log(sd) - 0.5 * ((z_range[:, None] - r) / sd) ** 2
        w = np.exp(logw - logw.max(axis=1, keepdims=True)) * width
        w /= w.sum(axis=1, keepdims=True)
        mean = np.sum(w * r, axis=1)
        var = np.maximum(np.sum(w * (r - mean[:, None]) ** 2, axis=1), self.floor ** 2)
        R = np.repeat(np.asarray(self.R, dtype=float)[None], len(z_range), axis=0)
        R[:, 0, 0] = var
        return mean, R


def observe_frame(buf: StateBuffer, slots: dict, counts: ReadingCounts, mast, ids, z, R, mast_var: float,
                  geom: camera_model.MastGeometry, gate: float | None) -> FrameStats:
    """One camera frame on a SLAM state, the same for every filter: the mast reading into
    its block (:func:`begin_frame`), the readings (:func:`observe`), the frame's counts
    added to ``counts`` and a health check. Returns the frame's :class:`FrameStats`."""
    begin_frame(buf, mast, mast_var)
    stats = observe(buf, slots, ids, z, R, geom, gate)
    counts.add(ReadingCounts(stats.added, stats.added + stats.updated, stats.rejected))
    check_health(buf, "camera update")
    return stats


def _nis3(S, r) -> np.ndarray:
    """``r_i^T S_i^-1 r_i`` for k 3 x 3 innovation covariances ``S`` (k, 3, 3) and residuals
    ``r`` (k, 3): ``|L_i^-1 r_i|^2`` with ``S_i = L_i L_i^T`` (one batched Cholesky, then
    the 3 x 3 forward substitution written out, vectorised over the k readings). Raises
    FilterDiverged unless every S_i is finite (LAPACK lets NaN through, and an infinite
    variance can factorise) and positive definite (the factorisation fails otherwise)."""
    if not np.all(np.isfinite(S)):
        raise FilterDiverged("non-finite innovation covariance S")
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise FilterDiverged("innovation covariance S is not positive definite") from None
    y0 = r[:, 0] / L[:, 0, 0]
    y1 = (r[:, 1] - L[:, 1, 0] * y0) / L[:, 1, 1]
    y2 = (r[:, 2] - L[:, 2, 0] * y0 - L[:, 2, 1] * y1) / L[:, 2, 2]
    return y0 * y0 + y1 * y1 + y2 * y2


def update_stacked(buf: StateBuffer, sensor, slots_j, H_sensor, H_lm, r, R, gate: float | None = None):
    """Eqs. (32)-(37) for m readings at once: reading i sees the ``sensor`` entries and
    the landmark at ``slots_j[i]``; ``H_sensor`` (m, 3, len(sensor)), ``H_lm`` (m, 3, 3),
    residuals ``r`` (m, 3), independent noise ``R`` (3, 3) each, or one per reading (m, 3, 3).

    The EKF update with the block-sparse ``H`` of the whole frame, then
    :func:`correct`, so one rank-3m correction ``P -= V V^T`` replaces m rank-3 ones: the
    same O(n^2 m) flops in one BLAS pass instead of m passes over P. ``B = P H^T`` and
    ``S = H P H^T`` are computed from H's blocks (the sensor columns, dense, and one 3 x 3
    block per reading), O(n m (len(sensor) + 3)) instead of the dense O(n m (len(sensor) +
    3 m)). With a ``gate``, each reading is gated on its own NIS against the prior (its
    3 x 3 block of the stacked S) and the rejected ones are left out of the update.
    Returns the accepted mask (m,) and the NIS of every reading (m,) (None without a gate).
    """
    m = len(slots_j)
    lm = (np.asarray(slots_j)[:, None] + np.arange(3)).ravel()  # (3m,) the landmarks' entries
    H_s = np.asarray(H_sensor, dtype=float).reshape(3 * m, len(sensor))
    H_lm = np.asarray(H_lm, dtype=float).reshape(m, 3, 3)
    r = np.asarray(r, dtype=float).reshape(m, 3)
    P = buf.P
    B = P[:, sensor] @ H_s.T  # (n, 3m): P H^T, the sensor columns' part
    B += np.einsum("nmj,mij->nmi", P[:, lm].reshape(-1, m, 3), H_lm).reshape(-1, 3 * m)  # and each landmark's
    S = H_s @ B[sensor]  # H B, the same two parts
    S += (H_lm @ B[lm].reshape(m, 3, 3 * m)).reshape(3 * m, 3 * m)
    blocks = (np.arange(m), slice(None), np.arange(m), slice(None))  # the m diagonal 3 x 3 blocks
    S.reshape(m, 3, m, 3)[blocks] += R
    S = 0.5 * (S + S.T)
    ok, nis = np.ones(m, dtype=bool), None
    if gate is not None:
        nis = _nis3(S.reshape(m, 3, m, 3)[blocks], r)
        if not np.all(np.isfinite(nis)):
            raise FilterDiverged("non-finite innovation")
        ok = nis <= gate
        if not ok.all():
            keep = np.repeat(ok, 3)
            B, S, r = B[:, keep], S[np.ix_(keep, keep)], r[ok]
    if ok.any():
        L = cholesky_lower(S)
        correct(buf, B, L, solve_lower(L, r.ravel()))
    return ok, nis


def observe(buf: StateBuffer, slots: dict, ids, z, R, geom: camera_model.MastGeometry,
            gate: float | None, sensor=SENSOR) -> FrameStats:
    """Process one frame's readings (after :func:`begin_frame`) with known association.

    Re-observed ids are gated one by one (NIS against the prior, chi-square ``gate``; a
    departure: the paper gates nothing, and ``gate=None`` runs without) and the accepted
    ones update the state together (:func:`update_stacked`; the frame's mast angles sit
    in the state, so the readings' remaining noise is independent and the
    stacked update is the exact EKF update of the whole frame). New ids are then augmented
    from the updated pose (Eqs. (29)-(31); the paper augments (Sec. 3.2) before it updates
    (Sec. 3.3): the same estimate for linear models, and here the new landmarks start from
    the better linearisation point); a new id read more than once in the frame is
    augmented from its first reading and updated with the others. ``slots`` maps landmark
    id -> first state index. ``sensor`` (8,) holds the state indices of the pose the
    landmarks are seen from (6) and of the mast angles (2): the rover pose in G for
    EKF-SLAM, the motion increment for the body-fixed filter. ``R``: the readings' noise,
    (3, 3) or a :class:`ReadingNoise` (one whose range noise grows with the range takes it
    at the predicted range of a landmark in the state, and initialises a new landmark at its
    range's posterior mean and variance, :meth:`ReadingNoise.new_landmarks`: the read range
    would weight the readings that came out short the most).
    """
    sensor = np.asarray(sensor)
    z = np.asarray(z, dtype=float)
    R = R if isinstance(R, ReadingNoise) else ReadingNoise(np.asarray(R, dtype=float))
    stats = FrameStats()
    _update_known(buf, slots, ids, z, [i for i in range(len(ids)) if int(ids[i]) in slots], R, geom, gate, sensor,
                  stats)
    new, again, seen = [], [], set()
    for i in range(len(ids)):
        lid = int(ids[i])
        if lid not in slots:
            (again if lid in seen else new).append(i)
            seen.add(lid)
    if new:
        # augmenting leaves the pose and mast entries as they are: one Jacobian pass for all
        x = buf.x
        z_new = z[new]
        z_new[:, 0], R_new = R.new_landmarks(z_new[:, 0])  # with a range noise that grows: estimated, not read
        m, G_z, G_pose, G_mast = camera_model.g_jacobians_batch(z_new, x[sensor[:6]], x[sensor[6:]], geom)
        start = augment(buf, sensor, m, np.concatenate([G_pose, G_mast], axis=2), G_z, R_new).start
        for j, i in enumerate(new):
            slots[int(ids[i])] = start + 3 * j
        stats.added = len(new)
    _update_known(buf, slots, ids, z, again, R, geom, gate, sensor, stats)
    stats.landmarks = len(slots)
    return stats


def _update_known(buf: StateBuffer, slots: dict, ids, z, which: list, R: "ReadingNoise", geom, gate, sensor,
                  stats: FrameStats):
    """The stacked, gated update (:func:`update_stacked`) with readings ``which`` of landmarks
    already in the state; their counts are added to ``stats``."""
    if not which:
        return
    x = buf.x
    js = np.array([slots[int(ids[i])] for i in which])
    lm_idx = js[:, None] + np.arange(3)  # (k, 3) state indices of each landmark
    zh, H_pose, H_lm, H_mast = camera_model.h_jacobians_batch(x[sensor[:6]], x[lm_idx], x[sensor[6:]], geom)
    r = z[which] - zh
    r[:, 1:] = wrap_angle(r[:, 1:])  # azimuth, elevation residuals
    ok, _ = update_stacked(buf, sensor, js, np.concatenate([H_pose, H_mast], axis=2), H_lm, r, R.at(zh[:, 0]), gate)
    stats.updated += int(np.sum(ok))
    stats.rejected += len(ok) - int(np.sum(ok))


def unique_ids(ids) -> list:
    """Landmark ids as ints, each once, in the order given."""
    return list(dict.fromkeys(int(i) for i in ids))


def landmark_rows(buf: StateBuffer, slots: dict, ids):
    """``(ids (k,), means (k, 3), covariances (k, 3, 3))`` of landmarks ``ids`` (all in
    ``slots``) as the state holds them; a pending motion changes only the rover's rows, so
    the landmark blocks are current without applying it."""
    ids = np.asarray(list(ids), dtype=np.int64)
    if not len(ids):
        return ids, np.zeros((0, 3)), np.zeros((0, 3, 3))
    rows = np.array([slots[int(i)] for i in ids])[:, None] + np.arange(3)[None, :]
    return ids, buf.x[rows], buf.P[rows[:, :, None], rows[:, None, :]]


def check_health(buf: StateBuffer, where: str, full: bool = True) -> None:
    """Raise FilterDiverged if the state or variances are non-finite or a variance is
    negative (beyond round-off). ``full=False`` checks the rover block only (O(1))."""
    n = buf.n if full else 6
    x, d = buf.x[:n], np.diagonal(buf.P)[:n]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(d))):
        raise FilterDiverged(f"non-finite state or covariance after {where}")
    tol = 1e-12 * max(1.0, float(np.max(np.abs(d))))
    if np.any(d < -tol):
        raise FilterDiverged(f"negative variance (min {d.min():.3g}) after {where}")


def chi2_quantile(p: float, dof: int) -> float:
    """Chi-square quantile (numpy-free stdlib maths): bisection on the regularised lower
    incomplete gamma function P(dof/2, x/2), by its power series."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p}")
    a = dof / 2.0

    def cdf(x: float) -> float:
        y = x / 2.0
        term = total = 1.0 / a
        k = 0
        while term > 1e-17 * total and k < 10000:
            k += 1
            term *= y / (a + k)
            total += term
        return math.exp(a * math.log(y) - y - math.lgamma(a)) * total if y > 0 else 0.0

    lo, hi = 0.0, max(10.0, 10.0 * dof)
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)
