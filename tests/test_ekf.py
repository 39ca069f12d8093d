import copy
import json

import numpy as np
import pytest
from synthetic import make_run

from rover_testbed import camera_model
from rover_testbed.errors import InputError
from rover_testbed.geometry import wrap_angle
from rover_testbed.metrics import summarize
from rover_testbed.slam import FILTERS, EkfSlam, run_filter
from rover_testbed.slam import ekf_core as core
from rover_testbed.slam.events import FrameEvent, filter_events


@pytest.fixture(scope="module")
def noisy():
    return make_run(add_noise=True, seed=3)


@pytest.fixture(scope="module")
def noisy_est(noisy):
    return run_filter(noisy, "ekf")


def filter_at(run, t_stop):
    """An EKF driven through the events of ``run`` up to ``t_stop`` (s), and the next frame."""
    flt = EkfSlam.from_run(run)
    for ev in filter_events(run, 0.2):
        if ev.t > t_stop and isinstance(ev, FrameEvent):
            return flt, ev
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
    raise AssertionError("no frame after t_stop")


def test_noise_free_run_matches_truth():
    run = make_run(add_noise=False)
    est = run_filter(run, "ekf")
    assert not est.diverged and len(est.t) == 300
    truth = np.interp(est.t, run.truth_t, run.truth_pos[:, 0])
    assert np.max(np.abs(est.pose[:, 0] - truth)) < 1e-9
    s = summarize(run, est)
    assert s["position_error_max_norm_m"] < 1e-9 and max(s["attitude_error_max_deg"]) < 1e-9
    assert s["landmark_error_max_m"] < 1e-9
    assert s["features_in_state_cumulative"] == len(np.unique(run.cam_landmark)) == s["landmarks_estimated"]


def test_noisy_loop_is_consistent_and_sigma_drops_at_revisit(noisy, noisy_est):
    est = noisy_est
    s = summarize(noisy, est)
    assert not est.diverged and s["rejected_readings"] == 0
    assert s["position_error_max_norm_m"] < 0.2
    assert 2.0 < s["nees_pose_mean"] < 12.0
    sigma = np.sqrt(est.pose_cov[:, 0, 0] + est.pose_cov[:, 1, 1])
    before = sigma[(est.t > 20) & (est.t < 48)].max()  # loop closes at 2 pi 4 / 0.5 = 50 s
    after = sigma[est.t > 52]
    assert after.max() < 0.8 * before
    # the covariance grows between frames (prediction) and never drops without a frame
    frames = set(np.round(noisy.cam_t, 6))
    for k in range(1, len(est.t)):
        if not any(est.t[k - 1] < f <= est.t[k] + 1e-9 for f in frames):
            assert sigma[k] >= sigma[k - 1]


def test_covariance_stays_symmetric_psd(noisy):
    flt = EkfSlam.from_run(noisy)
    for ev in filter_events(noisy, 0.2):
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
            assert np.array_equal(flt.P, flt.P.T)
            assert np.linalg.eigvalsh(flt.P).min() > -1e-12
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
            assert np.array_equal(flt.P, flt.P.T)  # exactly, with no symmetrising pass
    assert flt.n_landmarks == len(np.unique(noisy.cam_landmark))


@pytest.mark.parametrize("name, prepared", [("ekf", True), ("ekf", False), ("submap", True)])
def test_prediction_deferred_to_the_next_frame_equals_step_by_step(noisy, name, prepared):
    """The steps' increments are composed among themselves and applied to the state when
    it is next used; reading ``P`` after every step applies them one by one, as Eqs.
    (17)-(24) do. Both give the same estimates, pose read-outs included, to round-off (the
    submap filter: its local EKF)."""
    def drive(every_step: bool):
        flt = FILTERS[name].from_run(noisy, {} if name == "ekf" else {"submap_size": 10})
        events = list(filter_events(noisy, 0.2))
        if prepared:
            flt.prepare(events)
        tokens = []
        for ev in events:
            if isinstance(ev, FrameEvent):
                flt.update_frame(ev.mast, ev.ids, ev.z)
            else:
                flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
                if every_step:
                    (flt if name == "ekf" else flt.local).P  # noqa: B018  (applies the pending motion now)
                tokens.append(flt.pose_later())
        return flt, *flt.resolve_poses(tokens)

    lazy, pose_lazy, cov_lazy = drive(False)
    eager, pose_eager, cov_eager = drive(True)
    assert len(eager._anchors) > 5 * len(lazy._anchors)  # one application a step, not a frame
    assert np.abs(pose_lazy - pose_eager).max() < 1e-9
    assert np.max(np.linalg.norm(cov_lazy - cov_eager, axis=(1, 2)) / np.linalg.norm(cov_eager, axis=(1, 2))) < 1e-9
    (ids_a, m_a, c_a), (ids_b, m_b, c_b) = lazy.landmark_estimates(), eager.landmark_estimates()
    assert np.array_equal(ids_a, ids_b) and np.abs(m_a - m_b).max() < 1e-9
    assert np.abs(c_a - c_b).max() <= 1e-9 * np.abs(c_b).max()


def test_pose_read_out_is_the_state_and_follows_writes_to_it(noisy):
    flt, frame = filter_at(noisy, 20.0)
    flt.update_frame(frame.mast, frame.ids, frame.z)
    pose, cov = flt.pose_estimate()  # nothing pending after a frame: the rover block itself
    assert np.array_equal(pose, flt.buf.x[:6]) and np.array_equal(cov, flt.buf.P[:6, :6])
    before = flt.pose_later()
    flt.x[0] += 1.0  # a write through the documented view
    poses, _ = flt.resolve_poses([before, flt.pose_later()])
    assert poses[1, 0] - poses[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert flt.pose[0] == poses[1, 0]


def test_gate_rejects_injected_outlier(noisy, noisy_est):
    bad = copy.deepcopy(noisy)
    # a re-observation late in the run: its landmark is already in the state
    seen = set()
    for i, lid in enumerate(bad.cam_landmark):
        if lid in seen and bad.cam_t[bad.cam_frame[i]] > 30:
            break
        seen.add(lid)
    bad.cam_z[i, 0] += 3.0  # 60 sigma in range
    est = run_filter(bad, "ekf")
    assert est.rejected_readings == noisy_est.rejected_readings + 1
    # a rejected reading leaves no trace: the same as a run without it, to round-off (the
    # frame's products have one reading fewer, and BLAS may then round them another way:
    # equal bit for bit on some CPUs' kernels, 1e-15 apart on others)
    dropped = copy.deepcopy(noisy)
    for name in ("cam_frame", "cam_landmark", "cam_z"):
        setattr(dropped, name, np.delete(getattr(dropped, name), i, axis=0))
    np.testing.assert_allclose(est.pose, run_filter(dropped, "ekf").pose, rtol=0, atol=1e-12)
    ungated = run_filter(bad, "ekf", {"gate_probability": None})
    assert ungated.rejected_readings == 0
    assert np.abs(ungated.pose[:, :3] - noisy_est.pose[:, :3]).max() > 0.01  # it would have pulled the pose


def dense_update(x, P, H, r, R):
    """Textbook EKF update with the full (m, n) Jacobian, Joseph form: the reference."""
    S = H @ P @ H.T + R
    W = P @ H.T @ np.linalg.inv(S)
    IKH = np.eye(len(x)) - W @ H
    return x + W @ r, IKH @ P @ IKH.T + W @ R @ W.T


def frame_update_at(run, t_stop):
    """The re-read landmarks of the first frame after ``t_stop`` on the EKF of :func:`filter_at`,
    its mast reading in: ``(flt, frame, old, js, r, H_sensor, H_lm, H, zh)``, ``old`` the
    frame's readings of landmarks in the state, at ``js``; residuals ``r``; the Jacobian's
    blocks and the full ``H`` of the textbook update; the predicted readings ``zh``. The
    filter's pending motion is applied (``flt.x``)."""
    flt, frame = filter_at(run, t_stop)
    core.begin_frame(flt.buf, frame.mast, flt.mast_var)
    old = [i for i, lid in enumerate(frame.ids) if int(lid) in flt.slots]
    x0 = flt.x
    js = np.array([flt.slots[int(frame.ids[i])] for i in old])
    zh, H_pose, H_lm, H_mast = camera_model.h_jacobians_batch(x0[:6], x0[js[:, None] + np.arange(3)], x0[6:8],
                                                              flt.geom)
    r = frame.z[old] - zh
    r[:, 1:] = wrap_angle(r[:, 1:])
    H = np.zeros((3 * len(old), len(x0)))
    for k, j in enumerate(js):
        H[3 * k : 3 * k + 3, :6], H[3 * k : 3 * k + 3, 6:8], H[3 * k : 3 * k + 3, j : j + 3] = H_pose[k], H_mast[k], H_lm[k]
    return flt, frame, old, js, r, np.concatenate([H_pose, H_mast], axis=2), H_lm, H, zh


def test_block_update_equals_dense_reference(noisy):
    """A frame's stacked block-sparse update (real residuals, several landmarks) equals the
    textbook update with the full Jacobian."""
    flt, _, old, js, r, H_s, H_lm, H, _ = frame_update_at(noisy, 30.0)
    assert len(old) >= 2
    x_ref, P_ref = dense_update(flt.x, flt.P, H, r.ravel(), np.kron(np.eye(len(old)), flt.R))
    ok, _ = core.update_stacked(flt.buf, core.SENSOR, js, H_s, H_lm, r, flt.R)
    assert ok.all()
    assert np.allclose(flt.x, x_ref, rtol=0, atol=1e-12)
    assert np.allclose(flt.P, P_ref, rtol=0, atol=1e-12)


def test_a_range_noise_that_grows_with_the_range_is_taken_at_the_predicted_range(noisy):
    """With a stereo pair's range noise (``ReadingNoise.range_ref``) each reading has its own
    R: the stacked update equals the dense one with those R's, and a frame's update takes
    them at the landmarks' predicted ranges, not the read ones (which would weight readings
    that came out short the most)."""
    from scipy.linalg import block_diag

    noise = core.ReadingNoise(np.diag([1.0, 0.07, 0.07]) ** 2, range_ref=10.0, floor=0.01)
    np.testing.assert_array_equal(core.ReadingNoise(noise.R).at([5.0, 30.0]), noise.R)  # range_ref 0: one R
    R = noise.at([5.0, 20.0, 0.1])
    np.testing.assert_allclose(np.sqrt(R[:, 0, 0]), [0.25, 4.0, 0.01])  # (r / 10)^2, floored
    assert np.all(R[:, 1:, 1:] == noise.R[1:, 1:])
    flt, frame, old, js, r, H_s, H_lm, H, zh = frame_update_at(noisy, 30.0)
    before = copy.deepcopy(flt.buf)
    Rs = noise.at(zh[:, 0])
    x_ref, P_ref = dense_update(flt.x, flt.P, H, r.ravel(), block_diag(*Rs))
    ok, _ = core.update_stacked(flt.buf, core.SENSOR, js, H_s, H_lm, r, Rs)
    assert ok.all() and np.allclose(flt.x, x_ref, rtol=0, atol=1e-12) and np.allclose(flt.P, P_ref, rtol=0, atol=1e-12)
    ids, z = frame.ids[old], frame.z[old]  # the frame's re-read landmarks through observe: the same update
    core.observe(before, dict(flt.slots), ids, z, noise, flt.geom, None)
    np.testing.assert_allclose(before.x, x_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(before.P, P_ref, rtol=0, atol=1e-12)
    assert not np.allclose(noise.at(z[:, 0]), Rs)  # at the read ranges it would have differed


def test_a_new_landmarks_range_is_its_posterior_given_the_reading():
    """With a range noise that grows with the range, a new landmark starts at the mean and
    variance of its range given the reading (the true range within the camera's limits, a
    prior density growing as the range): checked against a brute-force posterior on a fine
    grid in range; with a range noise the same at any range, the reading and R as they are."""
    R = np.diag([1.0, 0.07, 0.07]) ** 2
    ranges, R_new = core.ReadingNoise(R, 0.0).new_landmarks(np.array([5.0, 40.0]))
    np.testing.assert_array_equal(ranges, [5.0, 40.0])
    assert R_new is R or np.array_equal(R_new, R)
    noise = core.ReadingNoise(R, range_ref=10.0, floor=0.01, limits=(0.5, 30.0))
    read = np.array([2.0, 12.0, 21.0, 29.0, 34.0])
    mean, R_new = noise.new_landmarks(read)
    r = np.linspace(0.5, 30.0, 200_001)  # the reference: dense in range itself
    sd = np.maximum(0.01, (r / 10.0) ** 2)
    for k, z in enumerate(read):
        w = r * np.exp(-0.5 * ((z - r) / sd) ** 2) / sd
        w /= w.sum()
        m = np.sum(w * r)
        assert mean[k] == pytest.approx(m, abs=5e-3)
        assert np.sqrt(R_new[k, 0, 0]) == pytest.approx(np.sqrt(np.sum(w * (r - m) ** 2)), rel=2e-2, abs=5e-3)
        np.testing.assert_array_equal(R_new[k, 1:, 1:], R[1:, 1:])
    assert mean[-1] < 30.0 and mean[2] > 21.0  # within the limits; a reading is likelier short of a far one
    unbounded = core.ReadingNoise(R, range_ref=10.0, floor=0.01)  # no range limit: the reading as it is
    mean, R_new = unbounded.new_landmarks(read)
    np.testing.assert_array_equal(mean, read)
    np.testing.assert_array_equal(R_new, unbounded.at(read))


def test_block_predict_and_augment_equal_dense_reference(noisy):
    flt, frame = filter_at(noisy, 20.0)
    n, x0, P0 = flt.buf.n, flt.x.copy(), flt.P.copy()
    rng = np.random.default_rng(0)
    F, Q = np.eye(6) + 0.1 * rng.normal(size=(6, 6)), 1e-3 * np.eye(6)
    Ff, Qf = np.eye(n), np.zeros((n, n))
    Ff[:6, :6], Qf[:6, :6] = F, Q
    core.predict_block(flt.buf, core.ROVER, x0[:6] + 1.0, F, Q)
    assert np.allclose(flt.P, Ff @ P0 @ Ff.T + Qf, atol=1e-12)
    # augmentation: [x; g(x_s, z)] with J = [I; G_s on the sensor columns]
    P1 = flt.P.copy()
    G_s, G_z, m = rng.normal(size=(3, 8)), rng.normal(size=(3, 3)), rng.normal(size=3)
    J = np.vstack([np.eye(n), np.zeros((3, n))])
    J[n:, :8] = G_s
    Pref = J @ P1 @ J.T
    Pref[n:, n:] += G_z @ flt.R @ G_z.T
    s = core.augment(flt.buf, core.SENSOR, m, G_s, G_z, flt.R)
    assert s == slice(n, n + 3) and np.allclose(flt.x[n:], m)
    assert np.allclose(flt.P, Pref, atol=1e-12)


def test_frame_update_accounts_for_shared_mast_error(noisy):
    """With zero residuals (z = h(x)) nothing is relinearised, so the sequential updates
    with the mast in the state must equal one stacked update whose R has the mast
    cross-terms, and differ from a stacked update that ignores them."""
    flt, frame = filter_at(noisy, 30.0)
    old = [int(i) for i in frame.ids if int(i) in flt.slots]
    assert len(old) >= 2
    x0, P0 = flt.x.copy(), flt.P.copy()
    n, m = len(x0), len(old)
    H, Hm = np.zeros((3 * m, n)), np.zeros((3 * m, 2))
    z = []
    for k, lid in enumerate(old):
        j = flt.slots[lid]
        zh, H_pose, H_lm, H_mast = camera_model.h_jacobians(x0[:6], x0[j : j + 3], frame.mast, flt.geom)
        H[3 * k : 3 * k + 3, :6], H[3 * k : 3 * k + 3, j : j + 3], Hm[3 * k : 3 * k + 3] = H_pose, H_lm, H_mast
        z.append(zh)
    flt.gate = None
    flt.update_frame(frame.mast, np.array(old), np.array(z))
    R_white = np.kron(np.eye(m), flt.R)
    keep = np.r_[0:6, 8:n]
    _, P_ref = dense_update(x0[keep], P0[np.ix_(keep, keep)], H[:, keep], np.zeros(3 * m),
                            R_white + flt.mast_var * Hm @ Hm.T)
    assert np.allclose(flt.P[np.ix_(keep, keep)], P_ref, atol=1e-10)
    assert np.allclose(flt.x[keep], x0[keep])
    per_reading = np.kron(np.eye(m), np.ones((3, 3))) * (Hm @ Hm.T)  # drops the cross-reading terms
    _, P_naive = dense_update(x0[keep], P0[np.ix_(keep, keep)], H[:, keep], np.zeros(3 * m),
                              R_white + flt.mast_var * per_reading)
    assert not np.allclose(P_naive, P_ref, atol=1e-8)


def test_divergence_returns_partial_result_without_nan(noisy):
    bad = copy.deepcopy(noisy)
    bad.imu_gyro[200, 2] = np.nan  # t = 10.05 s
    est = run_filter(bad, "ekf")
    assert est.diverged and "diverged at t = 10.200" in est.message and "predict" in est.message
    assert len(est.t) == 50 and np.all(np.isfinite(est.pose))
    s = summarize(bad, est)
    json.dumps(s, allow_nan=False)
    assert s["diverged"] and s["steps"] == 50


def test_settings_and_registry_errors(noisy):
    assert FILTERS["ekf"] is EkfSlam
    with pytest.raises(InputError, match="unknown filter 'nope'"):
        run_filter(noisy, "nope")
    with pytest.raises(InputError, match="unknown filter setting"):
        run_filter(noisy, "ekf", {"speed_sdd": 0.1})
    with pytest.raises(InputError, match="'speed_sd'"):
        run_filter(noisy, "ekf", {"speed_sd": -1.0})
    with pytest.raises(InputError, match="'gate_probability'"):
        run_filter(noisy, "ekf", {"gate_probability": 1.5})
    with pytest.raises(InputError, match="'init_ang_sd' = 1000000.0: an angle's SD above pi rad"):
        run_filter(noisy, "ekf", {"init_ang_sd": 1e6})
    from rover_testbed.slam.joining_filter import SubmapSettings

    with pytest.raises(InputError, match="SubmapSettings: submap_size is not a setting of this filter"):
        run_filter(noisy, "ekf", SubmapSettings(submap_size=10))
    assert run_filter(noisy, "bodyfixed", SubmapSettings(submap_size=10)).settings["submap_size"] == 10


def test_chi2_quantile_matches_scipy():
    from scipy.stats import chi2

    for dof in (1, 2, 3, 6):
        for p in (0.025, 0.95, 0.999):
            assert np.isclose(core.chi2_quantile(p, dof), chi2.ppf(p, dof), rtol=1e-9)


def test_health_check_refuses_a_negative_variance_or_a_non_finite_state():
    """A variance below zero beyond round-off (relative to the largest) or a NaN / inf in the
    state or on the diagonal stops the filter; round-off below zero does not. ``full=False``
    looks at the rover block only."""
    def buf_with(i, value, where="P"):
        buf = core.StateBuffer(np.zeros(11), np.diag(np.full(11, 4.0)))
        if where == "P":
            buf.P[i, i] = value
        else:
            buf.x[i] = value
        return buf

    core.check_health(buf_with(9, -1e-12), "test")  # -1e-12 of a largest variance 4: round-off
    for value, match in ((-1e-6, "negative variance"), (-4.0, "negative variance"), (np.nan, "non-finite"),
                         (np.inf, "non-finite")):
        with pytest.raises(core.FilterDiverged, match=match):
            core.check_health(buf_with(9, value), "test")
        with pytest.raises(core.FilterDiverged, match=match):
            core.check_health(buf_with(2, value), "test", full=False)
        core.check_health(buf_with(9, value), "test", full=False)  # a landmark's: not looked at
    with pytest.raises(core.FilterDiverged, match="non-finite state or covariance after test"):
        core.check_health(buf_with(10, np.nan, where="x"), "test")


def test_an_azimuth_residual_across_plus_minus_pi_is_wrapped():
    """A camera that sees behind it (a field of view wider than 180 deg): a landmark
    predicted at azimuth pi - 0.005 and read at -pi + 0.005 is 0.01 rad off, not 2 pi. The
    update equals that of the same reading written as pi + 0.005, and the gate takes it."""
    geom = camera_model.MastGeometry((0.35, 0.0, 0.125), 1.0)
    centre = np.array(geom.offset) + [0.0, 0.0, geom.stick_length]
    landmark = centre + 5.0 * np.array([np.cos(np.pi - 0.005), np.sin(np.pi - 0.005), 0.0])
    R = np.diag([0.1, 0.01, 0.01]) ** 2

    def update(azimuth):
        buf = core.StateBuffer(np.r_[np.zeros(8), landmark], np.diag(np.r_[np.full(6, 1e-4), 1e-4, 1e-4, 0.01, 0.01, 0.01]))
        stats = core.observe(buf, {0: 8}, [0], np.array([[5.0, azimuth, 0.0]]), R, geom, core.chi2_quantile(0.999, 3))
        return buf, stats

    across, stats = update(-np.pi + 0.005)
    same, _ = update(np.pi + 0.005)
    assert (stats.updated, stats.rejected) == (1, 0)
    np.testing.assert_allclose(across.x, same.x, atol=1e-12)
    np.testing.assert_allclose(across.P, same.P, atol=1e-15)
    assert np.abs(across.x[8:] - landmark).max() < 0.1  # a small correction, not one of 2 pi


def test_update_raises_on_non_positive_definite_innovation():
    for gate in (None, 16.0):  # by the Cholesky factor of S, or by the gate's per-reading factors
        buf = core.StateBuffer(np.zeros(11), np.eye(11) * 1e-6)
        with pytest.raises(core.FilterDiverged, match="not positive definite"):
            core.update_stacked(buf, core.SENSOR, [8], np.zeros((1, 3, 8)), np.eye(3)[None], np.ones((1, 3)),
                                -np.eye(3), gate)


def test_nis_by_cholesky_matches_a_solver():
    from rover_testbed.slam.ekf_core import FilterDiverged, _nis3

    rng = np.random.default_rng(4)
    A = rng.normal(size=(20, 3, 3))
    S, r = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(3), rng.normal(size=(20, 3))
    want = [r[i] @ np.linalg.solve(S[i], r[i]) for i in range(20)]
    np.testing.assert_allclose(_nis3(S, r), want, rtol=1e-9)
    for bad in (-np.eye(3), np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, -1.0])):  # det < 0, then det > 0
        S_bad = S.copy()
        S_bad[7] = bad  # one indefinite covariance among good ones
        with pytest.raises(FilterDiverged):
            _nis3(S_bad, r)
    # a non-finite S is refused too: LAPACK passes NaN through, and an infinite variance
    # on the diagonal factorises (to a finite, wrong NIS)
    for bad in (np.diag([np.inf, 1.0, 1.0]), np.full((3, 3), np.nan)):
        S_bad = S.copy()
        S_bad[3] = bad
        with pytest.raises(FilterDiverged, match="non-finite"):
            _nis3(S_bad, r)
    # tiny and huge but valid covariances give the right NIS (no determinant to underflow)
    for scale in (1e-150, 1e150):
        np.testing.assert_allclose(_nis3(S * scale, r * np.sqrt(scale)), want, rtol=1e-9)


def test_a_new_landmark_read_twice_in_a_frame_uses_both_readings(noisy):
    """Augmented from the first reading, updated with the second: about the mean of the two
    readings' landmark positions, and less uncertain than from one (the range and angle
    noise average out; the shared mast and pose errors do not)."""
    z0 = noisy.cam_z[noisy.cam_frame == 0][0]
    lid = int(noisy.cam_landmark[noisy.cam_frame == 0][0])
    mast = noisy.mast_angles[0]
    z1, z2 = z0 + [0.02, 0.002, 0.0], z0 - [0.02, 0.002, 0.0]

    def landmark(ids, z):
        flt = EkfSlam.from_run(noisy)
        stats = flt.update_frame(mast, np.array(ids), np.array(z))
        _, pos, cov = flt.landmark_estimates()
        return stats, pos[0], cov[0]

    _, m1, cov1 = landmark([lid], [z1])
    _, m2, _ = landmark([lid], [z2])
    stats, m, cov = landmark([lid, lid], [z1, z2])
    assert (stats.added, stats.updated, stats.rejected, stats.landmarks) == (1, 1, 0, 1)
    assert np.linalg.norm(m - 0.5 * (m1 + m2)) < 0.05 * np.linalg.norm(m1 - m2)
    assert np.linalg.eigvalsh(cov1 - cov).min() > -1e-12 and np.trace(cov) < 0.85 * np.trace(cov1)


def test_the_gate_takes_a_reading_just_inside_and_refuses_one_just_outside():
    """With S = I the NIS is |r|^2: 0.99 and 1.01 of the gate fall on either side of it."""
    import math

    gate = core.chi2_quantile(0.999, 3)
    buf = core.StateBuffer(np.zeros(11), np.zeros((11, 11)))
    r = np.array([[math.sqrt(0.99 * gate), 0, 0], [math.sqrt(1.01 * gate), 0, 0]])
    ok, nis = core.update_stacked(buf, np.arange(8), [8, 8], np.zeros((2, 3, 8)), np.zeros((2, 3, 3)), r, np.eye(3),
                                  gate)
    assert ok.tolist() == [True, False] and np.allclose(nis, [0.99 * gate, 1.01 * gate])


@pytest.mark.parametrize("name", ["ekf", "submap", "bodyfixed"])
def test_the_gate_is_the_chi_square_quantile_of_three_dof(name):
    from scipy.stats import chi2

    run = make_run(duration=4.0, add_noise=False)
    flt = FILTERS[name].from_run(run, {"gate_probability": 0.99})
    gate = flt.gate if name == "ekf" else flt._template.gate
    assert gate == pytest.approx(chi2.ppf(0.99, 3), rel=1e-9)


def test_state_buffer_deep_copy_keeps_the_state_not_the_work_arrays():
    import copy

    buf = core.StateBuffer(np.arange(3.0), np.diag([1.0, 2.0, 3.0]), capacity=10)
    buf.scratch()[:] = 7.0
    out = copy.deepcopy(buf)
    assert out.n == 3 and np.array_equal(out.x, buf.x) and np.array_equal(out.P, buf.P)
    assert out._P.shape == buf._P.shape  # the same capacity: the same strides for BLAS
    assert out._scratch == [None, None]
    out.P[0, 0] = 5.0
    assert buf.P[0, 0] == 1.0  # independent
