"""Rover motion model of Eq. (12) and its Jacobians (Eqs. (19)-(24)).

State ``x_R = [x, y, z, roll, pitch, yaw]`` (m, rad) in the global frame G. One sub-step
of length ``dt`` with input ``u = [v, wx, wy, wz]`` (m/s, rad/s, body frame R)::

    p <- p + dt C_R^G(e) [v, 0, 0]       # Eq. (12), position rows
    C_R^G(e) <- C_R^G(e) Exp(dt omega)   # Eq. (12)'s e += dt S_w^G(e) omega, to first order

``v`` is the wheel-odometry speed of Eq. (1): ``v = r_w (w_L + w_R) / 2`` equals ``r_w``
times the mean rate of the four encoder angles. ``omega`` is the 3-axis gyro reading.

Departures from the paper:

* Eq. (16) writes ``T^2 a_R``: dimensionally off (NOTES.md). We integrate Eq. (12) with the
  velocity from the encoders, and Eq. (22)'s input Jacobian becomes ``dt diag(C e_x, S)``.
* Eq. (12) is applied once per filter period in the paper; we apply it on every 20 Hz
  reading (four 0.05 s sub-steps in a 0.2 s period) and chain the sub-step Jacobians:
  ``F = F_n ... F_1`` and ``G = [F_n..F_2 G_1, ..., G_n]`` (one input block per sub-step).
* The attitude rows integrate the rotation, ``C <- C Exp(dt omega)``, not the Euler
  angles: the same to first order, and frame-independent (see :func:`predict_poses`).
* Q_IMU (Eq. (24)) holds an accelerometer SD; our velocity comes from the encoders, so its
  slot holds the speed SD of :func:`speed_sd` instead.
* The filters predict by composing each step's increment (Eq. (12) from the zero pose,
  :func:`motion_increments`, computed ahead for a Run by :class:`IncrementsAhead`) onto
  their pose (:mod:`.pending_motion`); the random-walk process noise then enters in the
  increment's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import (euler_rate_matrix, euler_rate_matrix_inverse, euler_to_matrix, matrix_to_euler, skews,
                        so3_exp_and_right_jacobian, wrap_angle)

N_INPUT = 4  # [v, wx, wy, wz] per sub-step


@dataclass(frozen=True)
class MotionNoise:
    """Input and process noise of the motion model (SI units).

    * ``speed_sd`` (m/s): floor on the SD of the encoder speed. The simulator has no
      noise model for it beyond the encoder angle noise; in physics the dominant error is
      wheel slip on the terrain, which no reading reveals. It is therefore a filter
      setting, never derived from the truth.
    * ``slip_fraction``: extra speed SD proportional to ``|v|`` (slip grows with speed).
    * ``encoder_sd`` (rad): SD of one encoder angle reading (``run.noise.encoder``); the
      speed from two readings of four wheels, ``tau`` s apart, gets
      ``r_w encoder_sd / (sqrt(2) tau)``. Treated as white per reading (conservative:
      differencing errors telescope).
    * ``gyro_sd`` (rad/s): SD of one gyro reading (``run.noise.gyro``). A reading is the
      mean over its 50 ms tick of the true rate, plus noise that is white per reading.

    A reading's error is one value over its interval ``tau``: where filter steps (or camera
    frames) cut a reading into pieces, each piece of length ``dt`` gets the reading's
    variance times ``tau / dt`` (:func:`input_variances`), so that all the pieces of a
    reading together add its own ``sigma^2 tau^2`` (where the Jacobian is constant over the
    reading; the correlation between pieces in different steps is not kept, and a reading
    cut by the first or last step edge, or a step ending within a reading, is counted
    conservatively, up to ``tau / dt`` times its share). A piece that is its whole reading,
    as with the default 0.2 s period and 20 Hz readings, gets the reading's variance as it
    is.
    * ``process_pos_sd`` (m/sqrt(s)), ``process_ang_sd`` (rad/sqrt(s)): small random-walk
      process noise Q of Eq. (21), ``Q = diag(pos^2 I3, ang^2 I3) * dT``.
    """

    speed_sd: float
    slip_fraction: float
    encoder_sd: float
    wheel_radius: float
    gyro_sd: float
    process_pos_sd: float
    process_ang_sd: float


@dataclass(frozen=True)
class StepInput:
    """Inputs of one prediction over ``(t_start, t_end]``: sub-step lengths ``dt`` (n,) s,
    speeds ``v`` (n,) m/s and body rates ``omega`` (n, 3) rad/s; ``spans`` (n, 2) s: the
    intervals of the gyro and encoder readings each sub-step is a piece of (None: each
    sub-step is its whole readings; see :class:`MotionNoise`)."""

    t_start: float
    t_end: float
    dt: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    spans: np.ndarray | None = None


def substep(pose, dt: float, v: float, omega):
    """One step of Eq. (12): :func:`predict_pose` over a single sub-step.
    Returns ``(pose', F (6, 6), G (6, 4))``."""
    return predict_pose(pose, np.array([dt]), np.array([v]), np.atleast_2d(omega))


def predict_pose(pose, dt, v, omega):
    """Eq. (12) over the sub-steps of one filter period: one pose of :func:`predict_poses`.
    Returns ``(pose' (6,), F (6, 6), G (6, 4 n))``."""
    out, F, G = predict_poses(np.asarray(pose, dtype=float)[None], np.asarray(dt, dtype=float)[None],
                              np.asarray(v, dtype=float)[None], np.asarray(omega, dtype=float).reshape(1, -1, 3))
    return out[0], F[0], G[0]


def predict_poses(poses, dt, v, omega):
    """Eq. (12) over n sub-steps for k poses at once, with its Jacobians.

    ``poses`` (k, 6), sub-step lengths ``dt`` (k, n) s, speeds ``v`` (k, n) m/s, body rates
    ``omega`` (k, n, 3) rad/s. Sub-step i: ``p += dt_i C_(i-1) [v_i, 0, 0]`` (Eq. (12),
    position rows) and ``C_i = C_(i-1) Exp(dt_i w_i)``, which is Eq. (12)'s
    ``e += dt S_w^G(e) w`` to first order in dt but, unlike it, does not depend on the frame
    the pose is written in (the submap and body-fixed filters integrate in local frames and
    must agree with EKF-SLAM in G; a departure, README). With ``A_i = R_1 ... R_i`` the
    period is ``p' = p + C_0 d``, ``d = sum dt_i v_i A_(i-1) e_x``, ``C' = C_0 A_n``, and the
    Jacobians are closed-form, using the body-perturbation identity of :mod:`..geometry`
    (``C(e + de) ~= C(e)(I + [E(e) de]x)``):

    * ``dp'/de = -C_0 [d]x E(e_0)``, ``de'/de = S(e') A_n^T E(e_0)`` (Eq. (23));
    * ``dp'/dv_i = dt_i C_0 A_(i-1) e_x``;
    * ``dp'/dw_i = -dt_i C_0 [D_i]x A_i J_r(phi_i)``, ``de'/dw_i = dt_i S(e') A_n^T A_i J_r(phi_i)``,
      with ``D_i = sum_(j > i) dt_j v_j A_(j-1) e_x`` (Eq. (22), corrected).

    Returns ``(poses' (k, 6), F (k, 6, 6), G (k, 6, 4 n))``; columns ``4i:4i+4`` of G belong
    to sub-step ``i``'s input ``[v, wx, wy, wz]``. Angles stay continuous with the input
    poses (no wrapping; the filter wraps yaw).
    """
    k, n = dt.shape
    e0 = poses[:, 3:6]
    C0, E0 = euler_to_matrix(e0), euler_rate_matrix_inverse(e0)
    R, Jr = so3_exp_and_right_jacobian(dt[..., None] * omega)  # (k, n, 3, 3) each
    A = [np.broadcast_to(np.eye(3), (k, 3, 3))]
    for i in range(n):
        A.append(A[-1] @ R[:, i])
    disp = np.stack([(dt[:, i] * v[:, i])[:, None] * A[i][:, :, 0] for i in range(n)], axis=1)
    D = np.cumsum(disp[:, ::-1], axis=1)[:, ::-1]  # D[:, i] = sum_(j >= i) disp[:, j]
    C1 = C0 @ A[n]
    e1 = e0 + wrap_angle(matrix_to_euler(C1) - e0)  # the same branch as e0
    out = np.concatenate([poses[:, :3] + (C0 @ D[:, 0, :, None])[..., 0], e1], axis=1)
    S1AnT = euler_rate_matrix(e1) @ np.swapaxes(A[n], 1, 2)
    F = np.broadcast_to(np.eye(6), (k, 6, 6)).copy()
    F[:, :3, 3:] = -C0 @ skews(D[:, 0]) @ E0
    F[:, 3:, 3:] = S1AnT @ E0
    G = np.zeros((k, 6, N_INPUT * n))
    for i in range(n):
        c = N_INPUT * i
        G[:, :3, c] = dt[:, i, None] * (C0 @ A[i][:, :, :1])[..., 0]
        AJ = A[i + 1] @ Jr[:, i]
        if i + 1 < n:
            G[:, :3, c + 1 : c + 4] = -dt[:, i, None, None] * (C0 @ skews(D[:, i + 1]) @ AJ)
        G[:, 3:, c + 1 : c + 4] = dt[:, i, None, None] * (S1AnT @ AJ)
    return out, F, G


def speed_sd(v, tau, noise: MotionNoise):
    """SD (m/s) of the encoder speed(s) ``v`` over encoder interval(s) ``tau`` s: floor,
    slip and encoder-angle terms added in quadrature."""
    v, tau = np.asarray(v, dtype=float), np.asarray(tau, dtype=float)
    enc = noise.wheel_radius * noise.encoder_sd / (np.sqrt(2.0) * tau)
    return np.sqrt(noise.speed_sd**2 + (noise.slip_fraction * v) ** 2 + enc**2)


def input_variances(v, dt, noise: MotionNoise, spans=None) -> np.ndarray:
    """Variances (..., 4 n) of the inputs ``[v, wx, wy, wz]`` of each sub-step (Eq. (24)):
    independent between sub-steps, so Q_u is their diagonal. ``spans`` (..., n, 2): the
    gyro and encoder reading intervals of each sub-step (:class:`StepInput`); a piece of a
    reading gets its variance times ``span / dt`` (:class:`MotionNoise`)."""
    v, dt = np.asarray(v, dtype=float), np.asarray(dt, dtype=float)
    spans = np.repeat(dt[..., None], 2, axis=-1) if spans is None else np.asarray(spans, dtype=float)
    gyro, enc = spans[..., 0], spans[..., 1]
    var = np.empty(dt.shape + (N_INPUT,))
    # a piece held past its reading (before the first one) gets the reading's variance as it is
    var[..., 0] = speed_sd(v, enc, noise) ** 2 * np.maximum(enc / dt, 1.0)
    var[..., 1:] = noise.gyro_sd**2 * np.maximum(gyro / dt, 1.0)[..., None]
    return var.reshape(dt.shape[:-1] + (-1,))


def input_covariance(v, dt, noise: MotionNoise, spans=None) -> np.ndarray:
    """Q_u (4n, 4n) of Eq. (24)."""
    return np.diag(input_variances(v, dt, noise, spans))


def process_noise(period: float, noise: MotionNoise) -> np.ndarray:
    """Q (6, 6) of Eq. (21): random walk over ``period`` s."""
    return np.diag([noise.process_pos_sd**2] * 3 + [noise.process_ang_sd**2] * 3) * period


def motion_step(pose, step: StepInput, noise: MotionNoise):
    """Predicted pose, F (Eq. (23)) and Q_RR = G Q_u G^T + Q (Eq. (21)): Eq. (12) from
    ``pose`` itself, the reference form. The filters compose the state-free increment of
    :func:`motion_increments` onto their pose instead, which gives the same pose, F and
    ``G Q_u G^T`` (tests/test_motion.py)."""
    x, F, G = predict_pose(pose, step.dt, step.v, step.omega)
    Q = G @ input_covariance(step.v, step.dt, noise, step.spans) @ G.T + process_noise(float(np.sum(step.dt)), noise)
    return x, F, Q


def motion_increments(steps, noise: MotionNoise):
    """Eq. (12) from the zero pose for many steps at once: the motion increment of each
    step (the pose of the rover's frame at its end in the frame at its start) and its
    covariance ``G Q_u G^T + Q``. What :func:`motion_step` gives from ``np.zeros(6)``,
    vectorised over the steps: the body-fixed filter's prediction does not depend on its
    state, so it can be computed as soon as the readings are in.

    Returns ``(inc (K, 6), Q (K, 6, 6))`` in the order of ``steps``, each Q exactly
    symmetric.
    """
    K = len(steps)
    inc, Q = np.empty((K, 6)), np.empty((K, 6, 6))
    by_n: dict[int, list[int]] = {}
    for j, st in enumerate(steps):
        by_n.setdefault(len(st.dt), []).append(j)
    for n, idx in by_n.items():
        k = len(idx)
        dt = np.array([steps[j].dt for j in idx], dtype=float).reshape(k, n)
        v = np.array([steps[j].v for j in idx], dtype=float).reshape(k, n)
        w = np.array([steps[j].omega for j in idx], dtype=float).reshape(k, n, 3)
        spans = np.array([np.repeat(dt[i, :, None], 2, axis=1) if steps[j].spans is None else steps[j].spans
                          for i, j in enumerate(idx)], dtype=float).reshape(k, n, 2)
        inc[idx], _, G = predict_poses(np.zeros((k, 6)), dt, v, w)
        Q[idx] = (G * input_variances(v, dt, noise, spans)[:, None, :]) @ np.swapaxes(G, 1, 2) \
            + process_noise(1.0, noise)[None] * dt.sum(axis=1)[:, None, None]
    return inc, 0.5 * (Q + np.swapaxes(Q, 1, 2))


class IncrementsAhead:
    """The motion increments of a Run's steps (:func:`motion_increments`),
    computed ahead in one pass because they do not depend on any filter's state, and
    handed out in order: :meth:`take` checks that a step is the next one prepared, so a
    filter fed other inputs (an online source) computes its own."""

    def __init__(self, steps, noise: MotionNoise):
        self.steps = [(st.dt, st.v, st.omega, st.spans) for st in steps]
        self.inc, self.Q = motion_increments(steps, noise)
        self.next = 0

    def take(self, dt, v, omega, spans=None):
        """Index of the next prepared step if it is the step of these inputs (the same
        arrays, as the runner passes them; or copies of them, equal in every value, as a
        filter of the user's gets them), else None."""
        if self.next >= len(self.steps):
            return None
        want, given = self.steps[self.next], (dt, v, omega, spans)
        same = all(a is b for a, b in zip(want, given)) or all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in zip(want, given))
        if not same:
            return None
        self.next += 1
        return self.next - 1


def increment_of(dt, v, omega, noise: MotionNoise, spans=None):
    """One step's increment and its symmetric covariance, ``(inc (1, 6), Q (1, 6, 6))``: the
    same arithmetic as :class:`IncrementsAhead`, for inputs that were not prepared."""
    step = StepInput(0.0, float(np.sum(dt)), np.asarray(dt), np.asarray(v), np.asarray(omega),
                     None if spans is None else np.asarray(spans))
    return motion_increments([step], noise)


# -- readings -> inputs ---------------------------------------------------------------


def encoder_speeds(enc_t, enc_angles, wheel_radius: float) -> np.ndarray:
    """Speed (E,) m/s over each encoder interval ``(enc_t[i-1], enc_t[i]]``, Eq. (1):
    ``r_w`` times the mean rate of the four wheel angles (left/right mean). The first
    reading has no predecessor and takes the speed of the second interval."""
    enc_t = np.asarray(enc_t, dtype=float)
    mean_angle = np.asarray(enc_angles, dtype=float).mean(axis=1)
    if len(enc_t) < 2:
        return np.zeros(len(enc_t))
    v = np.empty(len(enc_t))
    v[1:] = wheel_radius * np.diff(mean_angle) / np.diff(enc_t)
    v[0] = v[1]
    return v


def _reading_index(stamps: np.ndarray, t_end: np.ndarray) -> np.ndarray:
    """Index of the reading that covers sub-interval ending at ``t_end``: the first stamp
    at or after it (a reading stamped t_i covers (t_{i-1}, t_i]); clamped to the last."""
    idx = np.searchsorted(stamps, t_end - 1e-9, side="left")
    return np.minimum(idx, len(stamps) - 1)


def _reading_intervals(stamps: np.ndarray) -> np.ndarray:
    """Length (s) of the interval each reading covers, ``stamps[i] - stamps[i-1]``; the
    first reading's is taken as the second's (as :func:`encoder_speeds` does its speed)."""
    if len(stamps) < 2:
        return np.ones(len(stamps))
    tau = np.empty(len(stamps))
    tau[1:] = np.diff(stamps)
    tau[0] = tau[1]
    return tau


def inputs_between(edges, imu_t, imu_gyro, enc_t, enc_speed) -> list[StepInput]:
    """StepInputs for the consecutive intervals of ``edges`` (s, increasing).

    Each interval is cut at the IMU and encoder stamps inside it; every piece takes the
    gyro reading and encoder speed that cover it (zero-order hold of the tick means), and
    the lengths of those readings' intervals (``spans``; a piece within 1 ns of its
    reading's length is the whole reading and gets that length exactly).
    """
    edges = np.asarray(edges, dtype=float)
    imu_t = np.asarray(imu_t, dtype=float)
    enc_t = np.asarray(enc_t, dtype=float)
    stamps = np.concatenate([imu_t, enc_t])  # the same stamps, as the simulator makes them: no extra cuts
    inner = stamps[(stamps > edges[0]) & (stamps < edges[-1])]
    cuts = np.unique(np.concatenate([edges, inner]))
    cuts = cuts[np.concatenate([[True], np.diff(cuts) > 1e-9])]  # stamps within 1 ns of an edge
    ends = cuts[1:]
    i_imu, i_enc = _reading_index(imu_t, ends), _reading_index(enc_t, ends)
    gyro = np.asarray(imu_gyro)[i_imu]
    speed = np.asarray(enc_speed)[i_enc]
    dt = np.diff(cuts)
    spans = np.stack([_reading_intervals(imu_t)[i_imu], _reading_intervals(enc_t)[i_enc]], axis=1)
    whole = np.abs(spans - dt[:, None]) <= 1e-9
    spans[whole] = np.broadcast_to(dt[:, None], spans.shape)[whole]
    # piece j covers (cuts[j], cuts[j+1]]; edge i sits at cuts[pos[i]]
    pos = np.searchsorted(cuts, edges - 1e-9)
    return [StepInput(float(a), float(b), dt[i0:i1], speed[i0:i1], gyro[i0:i1], spans[i0:i1])
            for a, b, i0, i1 in zip(edges[:-1], edges[1:], pos[:-1], pos[1:])]


def step_inputs(run, period: float = 0.2) -> list[StepInput]:
    """Per-filter-step inputs of a Run: steps of ``period`` s from ``run.start_time`` up to the
    last IMU/encoder reading, each cut into the 20 Hz readings' sub-steps."""
    edges = step_times(run, period)
    v = encoder_speeds(run.enc_t, run.enc_angles, run.geometry.wheel_radius)
    return inputs_between(edges, run.imu_t, run.imu_gyro, run.enc_t, v)


def step_times(run, period: float) -> np.ndarray:
    """Filter step edges ``t0, t0 + period, ...`` (s) covered by the IMU and encoder data."""
    t0, period = run.start_time, float(period)
    t_last = min(float(run.imu_t[-1]), float(run.enc_t[-1]))
    return t0 + period * np.arange(grid_steps(t0, t_last, period) + 1)


def grid_steps(t0: float, t_last: float, period: float) -> int:
    """How many filter steps of ``period`` s from ``t0`` the readings up to ``t_last`` cover
    (a step within 1e-9 of a period of its end counts): :func:`step_times`' grid is
    ``t0 + period * arange(k + 1)``."""
    return int(np.floor((t_last - t0) / period + 1e-9))
