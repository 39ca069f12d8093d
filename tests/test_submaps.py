"""Local submaps and body-fixed SLAM: joining, robocentric compounding, bounded state."""

import numpy as np
import pytest

from rover_testbed.geometry import compose, compose_point, compose_points, inverse, inverse_compose_points
from rover_testbed.metrics import pose_errors
from rover_testbed.slam import run_filter
from rover_testbed.slam.bodyfixed import BASE, BodyFixedSlam
from rover_testbed.slam.joining import GlobalMap
from rover_testbed.slam.submap import SubmapSlam

from synthetic import make_run


def _spd(rng, n, scale):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.2 * np.eye(n))


def _pose_cov(Ppos):
    """6x6 pose covariance with the given position block and exactly known attitude."""
    P = np.zeros((6, 6))
    P[:3, :3] = Ppos
    return P


def test_joining_two_submaps_equals_one_linear_gaussian_estimate():
    """Translation-only submaps (attitude known exactly): joining is linear, and the joined
    map must equal the batch least-squares estimate over both submaps."""
    rng = np.random.default_rng(3)
    b0, S0 = np.array([1.0, 2.0, 0.5]), _spd(rng, 3, 0.01)
    m_true = rng.uniform(-5, 5, (4, 3))
    d1, d2 = np.array([3.0, 1.0, 0.1]), np.array([2.0, -1.0, 0.0])
    # submap 1 (base p0): rover end d1, landmarks 0, 1, 2; submap 2 (base p0 + d1): d2, landmarks 1, 2, 3
    P1, P2 = _spd(rng, 12, 0.05), _spd(rng, 12, 0.05)
    y1 = np.concatenate([d1, (m_true[:3] - b0).ravel()]) + rng.multivariate_normal(np.zeros(12), P1)
    y2 = np.concatenate([d2, (m_true[1:] - b0 - d1).ravel()]) + rng.multivariate_normal(np.zeros(12), P2)

    def local(y, P):
        cov = np.zeros((6 + 9, 6 + 9))
        cov[:3, :3], cov[:3, 6:], cov[6:, :3], cov[6:, 6:] = P[:3, :3], P[:3, 3:], P[3:, :3], P[3:, 3:]
        return np.r_[y[:3], 0, 0, 0], y[3:].reshape(3, 3), cov

    g = GlobalMap(np.r_[b0, 0, 0, 0], _pose_cov(S0))
    pose, lm, cov = local(y1, P1)
    g.join(pose, [0, 1, 2], lm, cov)
    pose, lm, cov = local(y2, P2)
    g.join(pose, [1, 2, 3], lm, cov)

    # batch: theta = [p0, d1, d2, m0..m3] (21); prior on p0, the two submaps as measurements
    I = np.eye(3)

    def block(rows):
        A = np.zeros((len(rows) * 3, 21))
        for r, terms in enumerate(rows):
            for col, sign in terms:
                A[3 * r : 3 * r + 3, 3 * col : 3 * col + 3] += sign * I
        return A

    A0 = block([[(0, 1)]])
    A1 = block([[(1, 1)], [(3, 1), (0, -1)], [(4, 1), (0, -1)], [(5, 1), (0, -1)]])
    A2 = block([[(2, 1)], [(4, 1), (0, -1), (1, -1)], [(5, 1), (0, -1), (1, -1)], [(6, 1), (0, -1), (1, -1)]])
    A = np.vstack([A0, A1, A2])
    W = np.linalg.inv(np.block([[S0, np.zeros((3, 24))], [np.zeros((12, 3)), P1, np.zeros((12, 12))],
                                [np.zeros((12, 15)), P2]]))
    y = np.concatenate([b0, y1, y2])
    info = A.T @ W @ A
    theta = np.linalg.solve(info, A.T @ W @ y)
    cov_theta = np.linalg.inv(info)
    T = block([[(0, 1), (1, 1), (2, 1)], [(3, 1)], [(4, 1)], [(5, 1)], [(6, 1)]])  # base, m0..m3
    want, want_cov = T @ theta, T @ cov_theta @ T.T

    ids, pos, lcov = g.landmark_estimates()
    assert list(ids) == [0, 1, 2, 3] and g.n_landmarks == 4  # duplicates removed
    got = np.concatenate([g.base[:3], pos.ravel()])
    rows = np.r_[0:3, 6:18]
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(g.P[np.ix_(rows, rows)], want_cov, atol=1e-9)
    assert g.fused == 2


@pytest.fixture(scope="module")
def quiet():
    return make_run(duration=60.0, add_noise=False)


@pytest.fixture(scope="module")
def noisy():
    return make_run(duration=60.0, seed=2)


@pytest.mark.parametrize("name", ["submap", "bodyfixed"])
def test_noise_free_submap_filters_reproduce_the_truth(quiet, name):
    est = run_filter(quiet, name, {"submap_size": 8})
    assert not est.diverged
    err = pose_errors(quiet, est)
    assert np.abs(err.error).max() < 1e-6
    assert est.landmarks_in_state.max() < 8 + 10  # bounded by the submap size (plus one frame)
    ids, pos, _ = est.landmark_ids, est.landmark_pos, est.landmark_cov
    np.testing.assert_allclose(pos, quiet.landmarks[ids], atol=1e-6)
    assert len(np.unique(ids)) == len(ids) == len(np.unique(quiet.cam_landmark))


def test_bodyfixed_global_pose_is_the_composition_of_its_parts(noisy):
    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10})
    from rover_testbed.slam.events import FrameEvent, filter_events

    checked = 0
    for ev in filter_events(noisy, 0.2):
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
            pose, cov = flt.pose_estimate()
            want = compose(flt.glob.base, inverse(flt.buf.x[BASE]))
            np.testing.assert_allclose(pose, want, atol=1e-12)
            # landmarks in the rover frame, carried to G, sit where the joined map puts them
            ids, m_R = flt.landmarks_in_rover_frame()
            if ids:
                m_G = np.array([compose_point(pose, m) for m in m_R])
                assert np.abs(m_G - noisy.landmarks[ids]).max() < 0.5
                checked += 1
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega)
    assert checked > 10 and flt.glob.joins >= 2


def test_submap_pose_tokens_are_the_base_composed_with_the_local_pose(noisy):
    """Tokens taken between frames, across joins and after mid-segment reads of the local
    EKF resolve to X_B ⊕ x_R^S of that moment (the local motion applied to a copy)."""
    import copy

    from rover_testbed.geometry import compose_gaussian
    from rover_testbed.slam.events import FrameEvent, filter_events

    flt = SubmapSlam.from_run(noisy, {"submap_size": 10})
    events = list(filter_events(noisy, 0.2))
    flt.prepare(events)
    tokens, want = [], []
    for i, ev in enumerate(events):
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega)
            if i % 11 == 5:
                flt.local.x  # noqa: B018  (applies the local motion mid-segment)
        if i % 3 == 0:
            tokens.append(flt.pose_later())
            local = copy.deepcopy(flt.local)
            pose, cov = compose_gaussian(flt.glob.base[None], flt.glob.base_cov[None], local.x[None, :6],
                                         local.P[None, :6, :6])
            want.append((pose[0], cov[0]))
    poses, covs = flt.resolve_poses(tokens)
    assert flt.glob.joins >= 2 and len(tokens) > 100
    for (p, c), got_p, got_c in zip(want, poses, covs):
        assert np.abs(got_p - p).max() < 1e-12
        assert np.linalg.norm(got_c - c) <= 1e-12 * np.linalg.norm(c)


def test_submap_filters_agree_with_each_other_and_with_ekf(noisy):
    ekf = run_filter(noisy, "ekf")
    sub = run_filter(noisy, "submap", {"submap_size": 10})
    bf = run_filter(noisy, "bodyfixed", {"submap_size": 10})
    for est in (sub, bf):
        assert not est.diverged
        assert est.t.shape == ekf.t.shape
        err = pose_errors(noisy, est)
        assert np.abs(err.error[:, :3]).max() < 0.2
    # the same information, linearised at different points: nearly the same answer, with
    # nearly the same covariances (measured 3e-4 relative; a wrong Jacobian in the
    # body-fixed filter's conversion to its base frame gives 0.3 to 1.4)
    assert np.abs(sub.pose - bf.pose).max() < 0.02
    rel = lambda a, b: np.linalg.norm(a - b, axis=(1, 2)) / np.linalg.norm(a, axis=(1, 2))  # noqa: E731
    assert rel(sub.pose_cov[1:], bf.pose_cov[1:]).max() < 0.01
    assert np.array_equal(sub.landmark_ids, bf.landmark_ids)
    assert rel(sub.landmark_cov, bf.landmark_cov).max() < 0.01
    # fewer landmarks in the filtered state than EKF-SLAM, and more submaps than one
    assert sub.landmarks_in_state.max() < ekf.landmarks_in_state.max()
    assert sub.features_added[-1] > ekf.features_added[-1]  # re-initialised per submap


def test_submap_without_joins_matches_ekf(noisy):
    ekf = run_filter(noisy, "ekf")
    sub = run_filter(noisy, "submap", {"submap_size": 10_000})
    assert np.abs(sub.pose - ekf.pose).max() < 0.01
    np.testing.assert_allclose(sub.landmark_pos, ekf.landmark_pos, atol=0.02)


def test_batched_point_transforms_and_their_jacobians():
    """Many points at once: the values of the definitions, and finite-difference Jacobians."""
    from fdiff import numeric_jacobian

    from rover_testbed.geometry import euler_to_matrix

    rng = np.random.default_rng(0)
    a = np.r_[rng.normal(size=3), rng.uniform(-0.5, 0.5, 3)]
    P = rng.normal(size=(5, 3))
    C = euler_to_matrix(a[3:])
    for fn, value in ((compose_points, lambda aa, p: aa[:3] + euler_to_matrix(aa[3:]) @ p),
                      (inverse_compose_points, lambda aa, p: euler_to_matrix(aa[3:]).T @ (p - aa[:3]))):
        out, J_a, J_p = fn(a, P)
        np.testing.assert_allclose(J_p, C if fn is compose_points else C.T, atol=1e-15)
        for i in range(len(P)):
            np.testing.assert_allclose(out[i], value(a, P[i]), atol=1e-12)
            np.testing.assert_allclose(J_a[i], numeric_jacobian(lambda x: value(x, P[i]), a), atol=1e-7)
            np.testing.assert_allclose(J_p, numeric_jacobian(lambda x: value(a, x), P[i]), atol=1e-7)


def test_submap_size_setting_is_validated(noisy):
    from rover_testbed.errors import InputError

    with pytest.raises(InputError, match="submap_size"):
        SubmapSlam.from_run(noisy, {"submap_size": 0})


@pytest.mark.parametrize("name", ["ekf", "submap", "bodyfixed"])
def test_filters_give_the_same_result_online_and_offline(noisy, name):
    """Offline, the state-free motion increments are computed ahead in one batch; online
    (events from a live source) one at a time: bit-for-bit the same estimates."""
    from rover_testbed.slam.events import filter_events

    settings = {} if name == "ekf" else {"submap_size": 10}
    offline = run_filter(noisy, name, settings)
    online = run_filter(noisy, name, settings, events=filter_events(noisy, 0.2))
    assert np.array_equal(offline.pose, online.pose)
    assert np.array_equal(offline.pose_cov, online.pose_cov)
    assert np.array_equal(offline.landmark_pos, online.landmark_pos)


def test_bodyfixed_covariance_stays_exactly_symmetric(noisy):
    from rover_testbed.slam.events import FrameEvent, filter_events

    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10})
    for ev in filter_events(noisy, 0.2):
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega)
        assert np.array_equal(flt.buf.P, flt.buf.P.T)
        assert np.array_equal(flt.glob.P, flt.glob.P.T)


def test_bodyfixed_leaves_the_prepared_path_cleanly(noisy):
    """Moving the map into the rover frame between frames (a mid-segment read of the
    landmarks) takes the filter off the increments prepared ahead; it composes them step
    by step instead. The estimate is the same to first order: the next update linearises
    in another frame, so they differ at second order (measured: 1e-6 m, 2e-5 relative)."""
    from rover_testbed.slam.events import FrameEvent, PredictEvent, filter_events

    def run(interrupt: bool):
        flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10})
        events = list(filter_events(noisy, 0.2))
        flt.prepare(events)
        poses = []
        for i, ev in enumerate(events):
            if isinstance(ev, FrameEvent):
                flt.update_frame(ev.mast, ev.ids, ev.z)
            else:
                flt.predict(ev.step.dt, ev.step.v, ev.step.omega)
                if interrupt and i % 7 == 3:
                    flt.landmarks_in_rover_frame()  # compounds mid-segment
                if isinstance(ev, PredictEvent) and ev.record:
                    poses.append(flt.pose_estimate())
        return flt, poses

    plain, p_plain = run(False)
    cut, p_cut = run(True)
    assert plain._prepared.ahead.next == cut._prepared.ahead.next == len(plain._prepared.ahead.dt)
    for (a, Pa), (b, Pb) in zip(p_plain, p_cut):
        assert np.abs(a - b).max() < 1e-4
        assert np.linalg.norm(Pa - Pb) < 1e-3 * np.linalg.norm(Pa)
    assert np.abs(plain.landmark_estimates()[1] - cut.landmark_estimates()[1]).max() < 1e-4
