"""Score Estimates against a Run's truth: errors, 3-sigma bounds, NEES, counts, timing.

Errors are ``estimate - truth`` in G (m) and in Euler angles (rad, wrapped to [-pi, pi)).
Truth (20 Hz) is interpolated linearly to the estimate times, Euler angles unwrapped
first; the grids normally coincide so this is exact there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from .geometry import wrap_angle

NEES_CONFIDENCE = 0.95  # two-sided bounds on the per-step pose NEES


def truth_at(run, t) -> np.ndarray:
    """True pose (len(t), 6) at times ``t`` (s); yaw/roll/pitch unwrapped, interpolated,
    wrapped. Times outside the truth span take the end values."""
    t = np.asarray(t, dtype=float)
    out = np.empty((len(t), 6))
    for i in range(3):
        out[:, i] = np.interp(t, run.truth_t, run.truth_pos[:, i])
        out[:, 3 + i] = wrap_angle(np.interp(t, run.truth_t, np.unwrap(run.truth_euler[:, i])))
    return out


@dataclass
class PoseErrors:
    """Per-step pose errors (K, 6), 3-sigma bounds (K, 6), the pose NEES (K,) and its
    bounds, and the NEES of the position and of the attitude alone (K,) each, 3 dof, on
    the marginal 3 x 3 blocks: a pose NEES near 6 can hide an overconfident position
    beside a conservative attitude, which these tell apart."""

    t: np.ndarray
    error: np.ndarray
    sigma3: np.ndarray
    nees: np.ndarray
    nees_bounds: tuple[float, float]
    nees_position: np.ndarray
    nees_attitude: np.ndarray

    @property
    def normalized_sq_error(self) -> np.ndarray:
        """(K, 6) ``e_i^2 / P_ii`` per axis (1 expected of a consistent filter; nan where
        the variance is not positive)."""
        var = (self.sigma3 / 3.0) ** 2
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # a variance near 0: inf, as it is
            return np.where(var > 0, self.error**2 / np.where(var > 0, var, 1.0), np.nan)


def nees_bounds(dof: int, runs: int = 1) -> tuple[float, float]:
    """Two-sided :data:`NEES_CONFIDENCE` bounds of the mean of ``runs`` independent NEES
    values of ``dof`` degrees of freedom each: chi2(dof runs) / runs."""
    alpha = 1.0 - NEES_CONFIDENCE
    lo, hi = chi2.ppf([alpha / 2, 1 - alpha / 2], dof * runs) / runs
    return float(lo), float(hi)


@np.errstate(over="ignore")  # a NEES beyond the float range is inf, as it is
def _nees(err, cov) -> np.ndarray:
    """``e^T P^-1 e`` per step for errors (K, d) and covariances (K, d, d); ``nan`` where P
    is not positive definite, ``inf`` where it is but the NEES is beyond the float range (a
    covariance near 0). All steps in one batched factorisation; step by step only when one
    of them has no Cholesky factor (a broken covariance)."""
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        pass
    else:
        a = np.linalg.solve(L, err[..., None])[..., 0]
        return np.einsum("kd,kd->k", a, a)
    out = np.full(len(err), np.nan)
    for k in range(len(err)):
        try:
            L = np.linalg.cholesky(cov[k])
        except np.linalg.LinAlgError:
            continue
        a = np.linalg.solve(L, err[k])
        out[k] = a @ a
    return out


def pose_errors(run, est) -> PoseErrors:
    """Errors of ``est.pose`` against the truth, their 3-sigma bounds and the NEES
    ``e^T P^-1 e`` per step: of the pose (6 dof), the position and the attitude (3 each)."""
    truth = truth_at(run, est.t)
    err = np.asarray(est.pose, dtype=float) - truth
    err[:, 3:] = wrap_angle(err[:, 3:])
    cov = np.asarray(est.pose_cov, dtype=float)
    var = np.diagonal(cov, axis1=1, axis2=2)
    sigma3 = 3.0 * np.sqrt(np.clip(var, 0.0, None))
    return PoseErrors(np.asarray(est.t, dtype=float), err, sigma3, _nees(err, cov), nees_bounds(6),
                      _nees(err[:, :3], cov[:, :3, :3]), _nees(err[:, 3:], cov[:, 3:, 3:]))


def landmark_errors(run, est) -> np.ndarray:
    """Final landmark position errors (N, 3) m, in the order of ``est.landmark_ids``."""
    ids = np.asarray(est.landmark_ids, dtype=int)
    if len(ids) == 0:
        return np.zeros((0, 3))
    return np.asarray(est.landmark_pos) - np.asarray(run.landmarks)[ids]


def run_facts(run) -> dict:
    """JSON-able facts of a Run: distance driven (m, along the true path in 3-D), the
    wheel odometry's distance (m, mean wheel angle x radius) and its excess over the true
    distance (a fraction: slip makes it positive), the largest roll and pitch (deg),
    camera frames, readings and landmarks seen."""
    dist = float(np.sum(np.linalg.norm(np.diff(run.truth_pos, axis=0), axis=1)))
    turned = np.mean(run.enc_angles[-1] - run.enc_angles[0]) if len(run.enc_t) else 0.0
    odometry = float(run.geometry.wheel_radius * turned)
    tilt = np.degrees(np.max(np.abs(run.truth_euler[:, :2]), axis=0)) if len(run.truth_t) else np.zeros(2)
    return {
        "distance_m": dist,
        "odometry_distance_m": odometry,
        "odometry_excess": _f(odometry / dist - 1.0) if dist > 0 else None,
        "roll_max_deg": float(tilt[0]),
        "pitch_max_deg": float(tilt[1]),
        "camera_frames": int(len(run.cam_t)),
        "readings": int(len(run.cam_z)),
        "landmarks_seen": int(len(np.unique(run.cam_landmark))),
    }


def _f(x):
    """float, or None for nan/inf (JSON-able, never NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


@np.errstate(over="ignore")
def _mean(values):
    """Mean of the defined (not nan) ``values``; None when none is, or when the mean is
    beyond the float range (a step's is inf: a covariance near 0 for its error)."""
    defined = values[~np.isnan(values)]
    return _f(defined.mean()) if len(defined) else None


def summarize(run, est, errors: PoseErrors | None = None) -> dict:
    """JSON-able scores of ``est`` on ``run``; no NaN (None where undefined, e.g. no steps).

    Keys: position_error_max_m [x, y, z], position_error_max_norm_m, position_rmse_m
    (RMS of the 3-D error norm), position_error_final_m, attitude_error_max_deg
    [roll, pitch, yaw], nees_pose_mean (over the steps that have one; None where it is beyond
    the float range), nees_pose_in_bounds_fraction
    (of all the steps: one whose covariance is not positive definite has no NEES and is not
    within the bounds), nees_pose_undefined_steps (those steps), nees_pose_bounds,
    nees_position_mean and nees_attitude_mean (3 dof each, 3 expected),
    nees_axis_mean [x, y, z, roll, pitch, yaw] (the mean of ``e_i^2 / P_ii``, 1 expected),
    landmark_error_rmse_m, landmark_error_max_m, landmarks_estimated,
    features_in_state_cumulative, features_in_state_final, features_in_state_max
    (the largest filtered state, in landmarks), readings_used, rejected_readings,
    diverged, message, steps, duration_s, wall_time_s, step_time_ms_median, filter,
    filter_source (a user's filter's file and its SHA-256, None for a built-in), settings
    (the filter's, as it ran) and label_of (the filter's own name where ``filter`` is a
    ``slam --label``, else None).
    ``errors``: its :func:`pose_errors` where the caller has them already. Raises InputError
    if ``est`` was not made from ``run``.
    """
    from .slam.estimates import expect_run_and_estimates

    expect_run_and_estimates(run, est, "summarize", one=True, matching="scoring")
    pe = pose_errors(run, est) if errors is None else errors
    K = len(pe.t)
    pos, att = pe.error[:, :3], pe.error[:, 3:]
    norm = np.linalg.norm(pos, axis=1)
    defined = pe.nees[~np.isnan(pe.nees)]  # inf: beyond the float range, outside the bounds
    lo, hi = pe.nees_bounds
    lm = np.linalg.norm(landmark_errors(run, est), axis=1)
    none3 = [None, None, None]
    return {
        "filter": est.filter_name,
        "steps": K,
        "duration_s": _f(pe.t[-1] - run.truth_t[0]) if K else 0.0,
        "position_error_max_m": [_f(v) for v in np.max(np.abs(pos), axis=0)] if K else none3,
        "position_error_max_norm_m": _f(norm.max()) if K else None,
        "position_rmse_m": _f(np.sqrt(np.mean(norm**2))) if K else None,
        "position_error_final_m": _f(norm[-1]) if K else None,
        "attitude_error_max_deg": [_f(v) for v in np.degrees(np.max(np.abs(att), axis=0))] if K else none3,
        "nees_pose_mean": _mean(pe.nees),
        "nees_pose_in_bounds_fraction": _f(np.sum((defined >= lo) & (defined <= hi)) / K) if K else None,
        "nees_pose_undefined_steps": int(K - len(defined)),
        "nees_pose_bounds": [lo, hi],
        "nees_position_mean": _mean(pe.nees_position),
        "nees_attitude_mean": _mean(pe.nees_attitude),
        "nees_axis_mean": [_mean(v) for v in pe.normalized_sq_error.T],  # None each without steps
        "landmark_error_rmse_m": _f(np.sqrt(np.mean(lm**2))) if len(lm) else None,
        "landmark_error_max_m": _f(lm.max()) if len(lm) else None,
        "landmarks_estimated": int(len(lm)),
        "features_in_state_cumulative": est.features_in_state_cumulative,
        "features_in_state_final": int(est.landmarks_in_state[-1]) if K else 0,
        "features_in_state_max": int(est.landmarks_in_state.max()) if K else 0,
        "readings_used": int(est.readings_used[-1]) if K else 0,
        "rejected_readings": int(est.rejected_readings),
        "diverged": bool(est.diverged),
        "message": est.message,
        "wall_time_s": _f(np.sum(est.step_wall_time)),
        "step_time_ms_median": _f(1e3 * np.median(est.step_wall_time)) if K else None,
        "filter_source": est.filter_source,
        "settings": dict(est.settings),  # what --set changed among them: two reports tell apart
        "label_of": est.label_of,  # the filter a --label names
    }
