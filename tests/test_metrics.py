import copy
import json

import numpy as np
import pytest
from synthetic import make_run

from rover_testbed.geometry import euler_to_quat, wrap_angle
from rover_testbed.metrics import pose_errors, summarize, truth_at
from rover_testbed.slam.estimates import Estimates

DELTA = np.array([0.1, -0.2, 0.3, 0.01, -0.02, 0.03])
SIG = np.array([0.1, 0.1, 0.3, 0.01, 0.02, 0.03])  # DELTA / SIG = [1, -2, 1, 1, -1, 1]: NEES 9


@pytest.fixture(scope="module")
def run():
    return make_run(duration=4.0, add_noise=False)


def hand_estimates(run, t, delta=DELTA, sig=SIG):
    truth = truth_at(run, t)
    pose = truth + delta
    pose[:, 5] = wrap_angle(pose[:, 5]) + 2 * np.pi  # an unwrapped yaw must still score right
    K = len(t)
    return Estimates(
        filter_name="hand", t=np.asarray(t, float), pose=pose, pose_cov=np.tile(np.diag(sig**2), (K, 1, 1)),
        landmarks_in_state=np.arange(K), features_added=np.arange(K) * 2, readings_used=np.arange(K) * 3,
        step_wall_time=np.full(K, 0.002), landmark_ids=np.array([0, 2]),
        landmark_pos=run.landmarks[[0, 2]] + [[0.3, 0.4, 0.0], [0.0, 0.0, -1.0]],
        landmark_cov=np.tile(np.eye(3), (2, 1, 1)), rejected_readings=4,
    )


def test_truth_interpolation_unwraps_angles(run):
    r = copy.deepcopy(run)
    r.truth_euler[:, 2] = wrap_angle(np.pi - 0.5 + 0.02 * np.arange(len(r.truth_t)))  # crosses +-pi
    t = np.array([0.025, 1.525, 2.0])
    expect = wrap_angle(np.pi - 0.5 + 0.02 * t / 0.05)
    assert np.allclose(wrap_angle(truth_at(r, t)[:, 5] - expect), 0.0, atol=1e-12)
    assert np.allclose(truth_at(r, t)[:, 0], np.interp(t, r.truth_t, r.truth_pos[:, 0]))
    # on the grid the truth is taken as is
    assert np.allclose(truth_at(r, r.truth_t[[3, 7]]), r.truth_pose[[3, 7]])


def test_pose_errors_on_hand_case(run):
    t = np.array([0.2, 0.4, 0.625, 1.0])  # one time off the truth grid
    pe = pose_errors(run, hand_estimates(run, t))
    assert np.allclose(pe.error, DELTA, atol=1e-12)
    assert np.allclose(pe.sigma3, 3 * SIG)
    assert np.allclose(pe.nees, 9.0)
    assert pe.nees_bounds[0] < 9.0 < pe.nees_bounds[1]


def test_a_variance_near_zero_is_an_infinite_normalised_error_without_a_warning(run):
    import warnings

    t = np.array([0.2, 0.4, 0.625, 1.0])
    est = hand_estimates(run, t)
    est.pose_cov[:, 0, 0] = 1e-320  # subnormal: e^2 / var overflows
    pe = pose_errors(run, est)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.all(np.isinf(pe.normalized_sq_error[:, 0]))


def test_position_and_attitude_nees_tell_apart_what_the_pose_nees_averages(run):
    """DELTA / SIG = [1, -2, 1 | 1, -1, 1]: position NEES 6, attitude 3, pose 9, and per
    axis the squares; a correlated block is scored with its off-diagonal terms. Then a
    position twice as sure as its errors allow beside an attitude far too unsure: the pose
    NEES is the 6 expected, only the parts show what is wrong."""
    t = np.array([0.2, 0.4, 0.625, 1.0])
    pe = pose_errors(run, hand_estimates(run, t))
    assert np.allclose(pe.nees_position, 6.0) and np.allclose(pe.nees_attitude, 3.0)
    assert np.allclose(pe.normalized_sq_error, (DELTA / SIG) ** 2)
    est = hand_estimates(run, t)
    est.pose_cov[:, 0, 1] = est.pose_cov[:, 1, 0] = 0.5 * SIG[0] * SIG[1]  # x and y correlated
    est.pose_cov[:, 0, 3] = est.pose_cov[:, 3, 0] = 0.3 * SIG[0] * SIG[3]  # and x with roll
    est.pose_cov[:, 3, 4] = est.pose_cov[:, 4, 3] = -0.6 * SIG[3] * SIG[4]  # and roll with pitch
    pe = pose_errors(run, est)
    e, P = DELTA[:3], est.pose_cov[0, :3, :3]
    assert np.allclose(pe.nees_position, e @ np.linalg.solve(P, e))
    e, P = DELTA[3:], est.pose_cov[0, 3:, 3:]
    assert np.allclose(pe.nees_attitude, e @ np.linalg.solve(P, e))
    assert not np.allclose(pe.nees_attitude, 3.0)  # the correlation counts
    assert np.allclose(pe.nees, DELTA @ np.linalg.solve(est.pose_cov[0], DELTA))
    tilted = np.r_[np.abs(DELTA[:3]) / np.sqrt(2.0), 100.0 * np.abs(DELTA[3:])]  # 2 per position axis, ~0 else
    s = summarize(run, hand_estimates(run, t, sig=tilted))
    assert np.isclose(s["nees_pose_mean"], 6.0, atol=1e-3) and np.isclose(s["nees_position_mean"], 6.0)
    assert np.isclose(s["nees_attitude_mean"], 3e-4)
    assert np.allclose(s["nees_axis_mean"], [2, 2, 2, 1e-4, 1e-4, 1e-4])


def test_summarize_on_hand_case(run):
    t = 0.2 * np.arange(1, 11)
    est = hand_estimates(run, t)
    est.pose[5:, 0] += 0.9  # steps 5..9: x error 1.0 = 10 sigma, NEES 9 + 99 = 108
    s = summarize(run, est)
    json.dumps(s, allow_nan=False)
    assert np.allclose(s["position_error_max_m"], [1.0, 0.2, 0.3])
    assert np.isclose(s["position_error_max_norm_m"], np.linalg.norm([1.0, 0.2, 0.3]))
    n_small, n_big = np.linalg.norm(DELTA[:3]), np.linalg.norm([1.0, 0.2, 0.3])
    assert np.isclose(s["position_rmse_m"], np.sqrt((n_small**2 + n_big**2) / 2))
    assert np.allclose(s["attitude_error_max_deg"], np.degrees(DELTA[3:].__abs__()))
    assert np.isclose(s["nees_pose_mean"], (9.0 + 108.0) / 2)
    assert s["nees_pose_in_bounds_fraction"] == 0.5
    assert np.isclose(s["landmark_error_max_m"], 1.0) and np.isclose(s["landmark_error_rmse_m"], np.sqrt((0.25 + 1) / 2))
    assert s["features_in_state_cumulative"] == 18 and s["features_in_state_final"] == 9
    assert s["rejected_readings"] == 4 and s["diverged"] is False
    assert np.isclose(s["wall_time_s"], 0.02) and np.isclose(s["step_time_ms_median"], 2.0)


def test_a_nees_beyond_the_float_range_is_infinite_not_undefined(run):
    """A positive definite covariance near 0 (1e-311 I) for a real error: the NEES is beyond
    the float range, inf, which is no step "without a NEES" (P is positive definite), lies
    outside the bounds, and leaves no finite mean; no numpy warning."""
    import warnings

    t = 0.2 * np.arange(1, 11)
    est = hand_estimates(run, t)
    est.pose_cov[5:] = 1e-311 * np.eye(6)  # half the steps: e^2 / P of 1e309 and more
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pe = pose_errors(run, est)
        s = summarize(run, est)
    assert np.all(np.isinf(pe.nees[5:])) and np.allclose(pe.nees[:5], 9.0)
    assert s["nees_pose_undefined_steps"] == 0 and s["nees_pose_mean"] is None
    assert s["nees_pose_in_bounds_fraction"] == 0.5
    json.dumps(s, allow_nan=False)


def test_steps_without_a_nees_are_counted_and_not_within_the_bounds(run):
    """A covariance that is not positive definite (a filter's bug) has no NEES: the mean is
    over the other steps, the in-bounds fraction over all of them, and the count is said."""
    t = 0.2 * np.arange(1, 11)
    est = hand_estimates(run, t)  # NEES 9 on every step, within the bounds
    est.pose_cov[2:, 0, 0] = -1.0  # 8 of 10 steps: a negative variance
    s = summarize(run, est)
    assert s["nees_pose_undefined_steps"] == 8 and np.isclose(s["nees_pose_mean"], 9.0)
    assert s["nees_pose_in_bounds_fraction"] == 0.2
    assert summarize(run, hand_estimates(run, t))["nees_pose_undefined_steps"] == 0
    est.pose_cov[:, 0, 0] = -1.0  # none has a NEES: no mean, and none of the steps within the bounds
    s = summarize(run, est)
    assert s["nees_pose_mean"] is None and s["nees_pose_in_bounds_fraction"] == 0.0
    est = hand_estimates(run, t)
    est.pose_cov[7:, 5, 5] = -1.0  # 3 steps: a negative yaw variance; their position NEES is still defined
    s = summarize(run, est)
    assert s["nees_pose_undefined_steps"] == 3 and np.isclose(s["nees_position_mean"], 6.0)


def test_a_nees_below_the_lower_bound_is_not_within_the_bounds(run):
    """A covariance 10 times too wide (in SD) has a pose NEES of 9 / 100, below the lower
    bound (1.24 for 6 dof): too cautious is outside the bounds as too sure is."""
    t = 0.2 * np.arange(1, 11)
    est = hand_estimates(run, t)
    est.pose_cov[:4] *= 100.0  # 4 of 10 steps
    s = summarize(run, est)
    lo, hi = s["nees_pose_bounds"]
    assert 0.09 < lo < 9.0 < hi
    assert s["nees_pose_in_bounds_fraction"] == 0.6


def test_summarize_without_steps_has_no_nan(run):
    est = hand_estimates(run, np.zeros(0))
    est.diverged, est.message = True, "ekf diverged at t = 0.000 s: test"
    s = summarize(run, est)
    json.dumps(s, allow_nan=False)
    assert s["position_rmse_m"] is None and s["position_error_max_m"] == [None] * 3 and s["diverged"]


def test_to_tum_order(run, tmp_path):
    est = hand_estimates(run, np.array([0.2, 0.4]))
    rows = np.loadtxt(est.to_tum(tmp_path / "traj.tum"))
    assert rows.shape == (2, 8)
    q = euler_to_quat(est.pose[:, 3:])  # [w, x, y, z]
    assert np.allclose(rows[:, 0], est.t) and np.allclose(rows[:, 1:4], est.pose[:, :3])
    assert np.allclose(rows[:, 4:7], q[:, 1:]) and np.allclose(rows[:, 7], q[:, 0])


def test_truth_interpolates_across_the_yaw_wrap(run):
    """Between a sample at pi - 0.02 and the next, stored as -pi, the truth is pi - 0.01:
    interpolating the stored angles would give about 0."""
    r = copy.deepcopy(run)
    r.truth_euler[:, 2] = wrap_angle(np.pi - 0.5 + 0.02 * np.arange(len(r.truth_t)))
    t = np.array([r.truth_t[24] + 0.5 * (r.truth_t[25] - r.truth_t[24])])
    assert abs(r.truth_euler[25, 2] + np.pi) < 1e-9  # the two samples straddle the wrap
    assert abs(wrap_angle(truth_at(r, t)[0, 5] - (np.pi - 0.01))) < 1e-12


def test_the_max_error_per_axis_is_of_the_magnitudes(run):
    est = hand_estimates(run, 0.2 * np.arange(1, 5))
    est.pose[0, 1] += 0.3  # the y error is +0.1 at the first step and -0.2 at the others
    assert np.allclose(summarize(run, est)["position_error_max_m"], [0.1, 0.2, 0.3])


def test_nees_with_a_correlated_covariance(run):
    est = hand_estimates(run, 0.2 * np.arange(1, 5))
    A = np.random.default_rng(0).normal(size=(6, 6)) * 0.1 + np.eye(6) * 0.05
    est.pose_cov[:] = A @ A.T
    pe = pose_errors(run, est)
    want = [e @ np.linalg.solve(P, e) for e, P in zip(pe.error, est.pose_cov)]
    assert np.allclose(pe.nees, want, rtol=1e-10)


def test_nees_bounds_are_the_two_sided_95_percent_interval(run):
    from scipy.stats import chi2

    pe = pose_errors(run, hand_estimates(run, np.array([0.2])))
    assert pe.nees_bounds == pytest.approx(tuple(chi2.ppf([0.025, 0.975], 6)))


def test_run_facts_on_a_run_of_known_motion():
    """The synthetic loop drives 0.5 m/s by its encoders and slips 20 %: the truth covers
    0.4 m/s x 20 s; the encoders count from their first tick (0.05 s), 0.5 m/s x 19.95 s.
    Roll and pitch are the largest magnitudes (the pitch's is a negative one here)."""
    from rover_testbed.metrics import run_facts

    r = make_run(duration=20.0, add_noise=False, slip=0.2)
    facts = run_facts(r)
    assert facts["distance_m"] == pytest.approx(0.4 * 20.0, rel=1e-6)
    assert facts["odometry_distance_m"] == pytest.approx(0.5 * 19.95, rel=1e-9)
    assert facts["odometry_excess"] == pytest.approx(0.5 * 19.95 / (0.4 * 20.0) - 1.0, rel=1e-6)
    roll, pitch = np.abs(r.truth_euler[:, 0]), np.abs(r.truth_euler[:, 1])
    assert r.truth_euler[np.argmax(pitch), 1] < 0  # the case an unsigned max would miss
    assert facts["roll_max_deg"] == pytest.approx(np.degrees(roll.max()))
    assert facts["pitch_max_deg"] == pytest.approx(np.degrees(pitch.max()))
    assert (facts["camera_frames"], facts["readings"]) == (len(r.cam_t), len(r.cam_z)) and len(r.cam_t) == 11  # 0..20 s
    assert facts["landmarks_seen"] == len(set(r.cam_landmark.tolist())) < facts["readings"]  # each once
    json.dumps(facts, allow_nan=False)
