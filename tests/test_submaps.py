"""Local submaps and body-fixed SLAM: joining, robocentric compounding, bounded state."""

import numpy as np
import pytest

from rover_testbed.geometry import compose, compose_point, compose_points, inverse
from rover_testbed.metrics import pose_errors
from rover_testbed.slam import run_filter
from rover_testbed.slam.bodyfixed import BASE, BodyFixedSlam
from rover_testbed.slam.joining import GlobalMap
from rover_testbed.slam.submap import SubmapSlam

from synthetic import feed, make_run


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


def test_join_with_rotated_frames_equals_the_dense_constraint_filter():
    """Base and submap both rotated (non-zero roll, pitch, yaw): the in-place join equals the
    textbook one: the dense state [X_B, old landmarks, submap pose, submap landmarks],
    moved into G with a finite-difference Jacobian (Eqs. (50)-(55)), the constraint filter
    of Eqs. (56)-(62) on the shared landmarks, and the duplicates dropped."""
    from fdiff import numeric_jacobian

    from rover_testbed.geometry import wrap_angle

    rng = np.random.default_rng(1)
    XB, old_lm = np.r_[1.0, 2.0, 0.3, 0.2, -0.3, 1.1], rng.normal(0.0, 4.0, (4, 3))
    PG = _spd(rng, 18, 0.02)
    g = GlobalMap(XB, PG[:6, :6])
    s = g.buf.grow(12)  # the old landmarks 0..3 with the joint covariance PG
    g.buf.x[s], g.buf.P[...] = old_lm.ravel(), PG
    g.ids = [0, 1, 2, 3]
    pose_s, lm_s, PL = np.r_[2.0, -1.0, 0.1, 0.05, 0.1, 0.7], rng.normal(0.0, 3.0, (4, 3)), _spd(rng, 18, 0.01)
    g.join(pose_s, [2, 3, 7, 8], lm_s, PL)  # landmarks 2, 3 shared; 7, 8 new

    def to_global(X):
        xb, r, m = X[:6], X[18:24], X[24:].reshape(4, 3)
        return np.r_[compose(xb, r), X[6:18], np.array([compose_point(xb, p) for p in m]).ravel()]

    X = np.r_[XB, old_lm.ravel(), pose_s, lm_s.ravel()]
    P = np.zeros((36, 36))
    P[:18, :18], P[18:, 18:] = PG, PL
    J = numeric_jacobian(to_global, X, angle_rows=(3, 4, 5))
    Y, PY = to_global(X), J @ P @ J.T
    C = np.zeros((6, 30))  # old copy minus new copy of landmarks 2 and 3
    for row, (old, new) in enumerate([(2, 0), (3, 1)]):
        C[3 * row : 3 * row + 3, 6 + 3 * old : 9 + 3 * old] = np.eye(3)
        C[3 * row : 3 * row + 3, 18 + 3 * new : 21 + 3 * new] = -np.eye(3)
    S = C @ PY @ C.T
    W = PY @ C.T @ np.linalg.inv(S)
    Yc, Pc = Y - W @ C @ Y, PY - W @ S @ W.T
    keep = np.r_[0:18, 24:30]  # the new copies of 2 and 3 drop out
    want, want_P = Yc[keep], Pc[np.ix_(keep, keep)]
    want[5] = wrap_angle(want[5])
    assert g.ids == [0, 1, 2, 3, 7, 8] and g.fused == 2
    np.testing.assert_allclose(g.x, want, atol=1e-8)
    np.testing.assert_allclose(g.P, want_P, atol=1e-9 * np.abs(want_P).max())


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
    # per step, not a running maximum: a step whose frame joins a full submap counts it at its
    # full size, and the next step's count starts again from the new, smaller submap
    assert est.landmarks_in_state.max() >= 8
    assert np.any(np.diff(est.landmarks_in_state) < 0)
    ids, pos, _ = est.landmark_ids, est.landmark_pos, est.landmark_cov
    np.testing.assert_allclose(pos, quiet.landmarks[ids], atol=1e-6)
    assert len(np.unique(ids)) == len(ids) == len(np.unique(quiet.cam_landmark))


def test_bodyfixed_global_pose_is_the_composition_of_its_parts(noisy):
    """After every frame the read-out is ``X_B ⊕ (⊖ ^R X_B)`` (base in G, the base seen from
    the rover), its covariance the two parts' (uncorrelated, Eq. (39)) carried through that
    map by finite differences; the rover-frame landmarks carried to G lie at the truth
    (measured: within 0.17 m, with 1 m range noise)."""
    from fdiff import numeric_jacobian

    from rover_testbed.slam.events import FrameEvent, filter_events

    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10})
    checked = 0
    for ev in filter_events(noisy, 0.2):
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
            pose, cov = flt.pose_estimate()
            parts = np.r_[flt.glob.base, flt.buf.x[BASE]]
            np.testing.assert_allclose(pose, compose(parts[:6], inverse(parts[6:])), atol=1e-12)
            J = numeric_jacobian(lambda p: compose(p[:6], inverse(p[6:])), parts, angle_rows=(3, 4, 5))
            J_B, J_R = J[:, :6], J[:, 6:]
            want_cov = J_B @ flt.glob.base_cov @ J_B.T + J_R @ flt.buf.P[BASE, BASE] @ J_R.T
            assert np.linalg.norm(cov - want_cov) <= 1e-6 * np.linalg.norm(want_cov)
            # landmarks in the rover frame, carried to G, sit where the joined map puts them
            ids, m_R = flt.landmarks_in_rover_frame()  # after a frame: nothing pending, the map itself
            if ids:
                m_G = np.array([compose_point(pose, m) for m in m_R])
                assert np.abs(m_G - noisy.landmarks[ids]).max() < 0.3
                checked += 1
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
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
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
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
    """One submap that never fills is EKF-SLAM in the start pose's frame, composed with the
    start pose on read-out: the same estimates up to linearisation round-off (measured:
    3e-7 m, 7e-7 m and 1.3e-5 relative on the landmark covariances)."""
    ekf = run_filter(noisy, "ekf")
    sub = run_filter(noisy, "submap", {"submap_size": 10_000})
    assert np.abs(sub.pose - ekf.pose).max() < 1e-5
    np.testing.assert_allclose(sub.landmark_pos, ekf.landmark_pos, atol=1e-5)
    rel = np.linalg.norm(sub.landmark_cov - ekf.landmark_cov, axis=(1, 2)) / np.linalg.norm(ekf.landmark_cov, axis=(1, 2))
    assert rel.max() < 1e-4
    rel = np.linalg.norm(sub.pose_cov[1:] - ekf.pose_cov[1:], axis=(1, 2)) / np.linalg.norm(ekf.pose_cov[1:], axis=(1, 2))
    assert rel.max() < 1e-4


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
    from rover_testbed.slam.events import filter_events

    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10})
    for _ in feed(flt, filter_events(noisy, 0.2)):
        assert np.array_equal(flt.buf.P, flt.buf.P.T)
        assert np.array_equal(flt.glob.P, flt.glob.P.T)


def _prepared_bodyfixed(run, after_predict=None):
    """A body-fixed filter (submaps of 10) through ``run``'s events, its motion prepared
    ahead; ``after_predict(flt, i, event)`` is called after each prediction."""
    from rover_testbed.slam.events import filter_events

    flt = BodyFixedSlam.from_run(run, {"submap_size": 10})
    events = list(filter_events(run, 0.2))
    flt.prepare(events)
    for i, (ev, stats) in enumerate(feed(flt, events)):
        if stats is None and after_predict is not None:
            after_predict(flt, i, ev)
    return flt


def test_reading_the_rover_frame_map_leaves_the_filter_as_it_was(noisy):
    """Between frames (motion pending) the landmarks in the rover frame are read without
    moving the map: the run's estimates are bit-identical with and without such reads."""
    seen = []
    plain = _prepared_bodyfixed(noisy)
    read = _prepared_bodyfixed(noisy, lambda flt, i, ev: seen.append(flt.landmarks_in_rover_frame()) if i % 7 == 3
                               else None)
    assert sum(len(ids) for ids, _ in seen) > 20
    np.testing.assert_array_equal(plain.pose_estimate()[0], read.pose_estimate()[0])
    np.testing.assert_array_equal(plain.buf.P, read.buf.P)
    assert read._prepared.ahead.next == len(read._prepared.ahead.steps)  # never left the prepared path


def test_copied_inputs_still_take_the_prepared_steps(noisy):
    """The increments computed ahead are found by the step's inputs: the same arrays, or
    copies of equal values (a deep-copied event list), but not other inputs of the same
    sub-step lengths."""
    import copy

    from rover_testbed.slam.events import FrameEvent, filter_events

    events = list(filter_events(noisy, 0.2))
    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10})
    flt.prepare(events)
    for _ in feed(flt, copy.deepcopy(events)):
        pass
    ahead = flt._prepared.ahead
    assert ahead.next == len(ahead.steps)
    step = [ev.step for ev in events if not isinstance(ev, FrameEvent)][1]  # the second prepared step
    ahead.next = 1
    assert ahead.take(step.dt.copy(), step.v + 0.1, step.omega, step.spans) is None and ahead.next == 1
    assert ahead.take(step.dt, step.v + 0.1, step.omega, step.spans) is None and ahead.next == 1  # dt itself too
    assert ahead.take(step.dt, step.v, step.omega, step.spans) == 1


def test_bodyfixed_leaves_the_prepared_path_cleanly(noisy):
    """Moving the map into the rover frame between frames (a mid-segment read of the
    landmarks) takes the filter off the increments prepared ahead; it composes them step
    by step instead. The estimate is the same to first order: the next update linearises
    in another frame, so they differ at second order (measured: 1e-6 m, 2e-5 relative)."""

    def run(interrupt: bool):
        poses = []

        def after(flt, i, ev):
            if interrupt and i % 7 == 3:
                flt._compound()  # mid-segment, as a read-out of the live map would
            if ev.record:
                poses.append(flt.pose_estimate())

        return _prepared_bodyfixed(noisy, after), poses

    plain, p_plain = run(False)
    cut, p_cut = run(True)
    assert plain._prepared.ahead.next == cut._prepared.ahead.next == len(plain._prepared.ahead.steps)
    for (a, Pa), (b, Pb) in zip(p_plain, p_cut):
        assert np.abs(a - b).max() < 1e-4
        assert np.linalg.norm(Pa - Pb) < 1e-3 * np.linalg.norm(Pa)
    assert np.abs(plain.landmark_estimates()[1] - cut.landmark_estimates()[1]).max() < 1e-4


@pytest.mark.parametrize("name", ["ekf", "submap", "bodyfixed"])
def test_filters_are_consistent_over_seeds(name):
    """Monte Carlo NEES over 8 seeds of the synthetic loop: its mean over the steps lies
    within the chi-square 95 % bounds of one step's 8-run mean (3.8 to 8.6), which a
    covariance twice too large (NEES about 2.2) or three times too small (13) misses.
    Measured: 4.3
    for EKF-SLAM and 4.2 for the submap filters (slightly conservative: the process noise
    is added on top of the synthetic motion's exact model)."""
    from rover_testbed.metrics import pose_errors
    from rover_testbed.table2 import mc_nees

    settings = {} if name == "ekf" else {"submap_size": 10}
    series, stopped = [], []
    for seed in range(10, 18):
        run = make_run(seed=seed)
        est = run_filter(run, name, settings)
        series.append(pose_errors(run, est).nees)
        stopped.append(est.diverged)
    mc = mc_nees(series, stopped)
    lo, hi = mc["bounds"]
    assert mc["runs"] == 8 and lo < mc["mean"] < hi


@pytest.mark.parametrize("name", ["submap", "bodyfixed"])
def test_landmark_read_outs_mid_segment_leave_the_filter_as_it_was(noisy, name):
    """Reading the landmarks between frames (motion pending) must not apply that motion to
    the live local map: the run's estimates stay the same bit for bit."""
    from rover_testbed.slam import FILTERS
    from rover_testbed.slam.events import FrameEvent, filter_events

    def run(read: bool):
        flt = FILTERS[name].from_run(noisy, {"submap_size": 10})
        events = list(filter_events(noisy, 0.2))
        flt.prepare(events)
        reads = 0
        for i, ev in enumerate(events):
            if isinstance(ev, FrameEvent):
                flt.update_frame(ev.mast, ev.ids, ev.z)
            else:
                flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
                if read and i % 7 == 3 and flt.n_landmarks:
                    flt.landmark_estimates()
                    reads += 1
        return flt.pose_estimate(), flt.landmark_estimates(), reads

    (pose_a, cov_a), lm_a, _ = run(False)
    (pose_b, cov_b), lm_b, reads = run(True)
    assert reads > 20
    assert np.array_equal(pose_a, pose_b) and np.array_equal(cov_a, cov_b)
    for a, b in zip(lm_a, lm_b):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("name", ["ekf", "submap", "bodyfixed"])
def test_the_per_frame_landmark_record_is_the_map_during_the_run(quiet, noisy, name):
    """After every frame, the estimates of the landmarks it read: at the truth without noise;
    with noise, uncertain at first sight and more certain by the end; for EKF-SLAM the last
    frame's rows are its final estimates."""
    settings = {} if name == "ekf" else {"submap_size": 8}
    est = run_filter(quiet, name, settings)
    for f in range(len(quiet.cam_t)):  # every landmark a frame read is in its rows, once
        rows = est.seen_landmark[est.seen_frame == f]
        assert len(set(rows)) == len(rows) and set(quiet.cam_landmark[quiet.cam_frame == f]) <= set(rows)
    if name == "ekf":
        assert np.array_equal(est.seen_frame, quiet.cam_frame)  # those alone
    else:  # and after a join, the whole global map it moved
        assert len(est.seen_frame) > len(quiet.cam_frame)
    np.testing.assert_allclose(est.seen_pos, quiet.landmarks[est.seen_landmark], atol=1e-6)

    est = run_filter(noisy, name, settings)
    first = {}
    for k, lid in enumerate(est.seen_landmark):
        first.setdefault(int(lid), k)
    trace = np.trace(est.seen_cov, axis1=1, axis2=2)
    later = [k for k in range(len(trace)) if first[int(est.seen_landmark[k])] != k]
    assert np.median(trace[later]) < 0.8 * np.median(trace[list(first.values())])
    if name == "ekf":
        last = est.seen_frame == est.seen_frame.max()
        at = np.searchsorted(est.landmark_ids, est.seen_landmark[last])
        np.testing.assert_array_equal(est.seen_pos[last], est.landmark_pos[at])


def test_bodyfixed_landmarks_in_the_base_frame_are_those_it_joins(noisy):
    """The per-landmark read-out of the body-fixed local map (O(k)) equals the rows of the
    whole local map in its base frame that a join takes (O(n^2))."""
    from rover_testbed.slam.events import FrameEvent, filter_events

    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10_000})
    events = [ev for ev in filter_events(noisy, 0.2) if ev.t <= 30.5]
    for ev in events:  # frames and predictions in order, to just after the frame at 30 s
        (flt.update_frame(ev.mast, ev.ids, ev.z) if isinstance(ev, FrameEvent)
         else flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans))
    assert not flt.motion.empty  # read mid-segment: no compounding needed for it
    ids = sorted(flt.slots, key=flt.slots.get)
    pos, cov = flt._local_landmarks_in_base(ids)
    _, ids_joined, m_base, P_base = flt._local_map()  # compounds first
    assert ids_joined == ids
    np.testing.assert_allclose(pos, m_base, atol=1e-12)
    blocks = np.array([P_base[6 + 3 * j : 9 + 3 * j, 6 + 3 * j : 9 + 3 * j] for j in range(len(ids))])
    np.testing.assert_allclose(cov, blocks, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("name", ["submap", "bodyfixed"])
def test_a_landmark_in_both_maps_reads_as_its_own_join(noisy, name):
    """The read-out of a landmark held in the local and the global map is what joining a
    submap of that landmark alone (with the rover pose) would give: the constraint filter
    of Eqs. (56)-(60) for one landmark."""
    from rover_testbed.slam import FILTERS
    from rover_testbed.slam.events import FrameEvent, filter_events

    flt = FILTERS[name].from_run(noisy, {"submap_size": 10})
    checked = 0
    for ev in filter_events(noisy, 0.2):
        if not isinstance(ev, FrameEvent):
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
            continue
        flt.update_frame(ev.mast, ev.ids, ev.z)
        glob_slots = flt.glob.slots()
        both = [int(i) for i in ev.ids if int(i) in flt._local_slots() and int(i) in glob_slots]
        if not both:
            continue
        ids, pos, cov = flt.current_landmarks(both)
        rover, local_ids, m_base, P_base = flt._local_map()
        for k, lid in enumerate(ids):
            if lid not in both:
                continue
            j = local_ids.index(lid)
            rows = np.r_[0:6, 6 + 3 * j : 9 + 3 * j]
            alone = flt.glob.copy(room=3)
            alone.join(rover, [lid], m_base[j : j + 1], P_base[np.ix_(rows, rows)])
            g_ids, g_pos, g_cov = alone.landmark_estimates()
            at = list(g_ids).index(lid)
            np.testing.assert_allclose(pos[k], g_pos[at], atol=1e-12)
            np.testing.assert_allclose(cov[k], g_cov[at], atol=1e-12 * np.abs(g_cov[at]).max())
            checked += 1
    assert checked > 30


@pytest.fixture(scope="module")
def loop30():
    return make_run(add_noise=True, seed=3, duration=30.0)


@pytest.mark.parametrize("size", [8, 10, 13])
def test_a_local_map_joins_as_soon_as_it_holds_submap_size(loop30, size):
    from rover_testbed.slam.events import FrameEvent, filter_events

    flt = SubmapSlam.from_run(loop30, {"submap_size": size})
    joins = 0
    for ev in filter_events(loop30, 0.2):
        if isinstance(ev, FrameEvent):
            before = flt.glob.joins
            stats = flt.update_frame(ev.mast, ev.ids, ev.z)
            assert (flt.glob.joins - before == 1) == (stats.landmarks >= size)
            joins += flt.glob.joins - before
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
    assert joins >= 2


def test_a_local_landmark_read_out_carries_the_base_uncertainty():
    """``current_landmarks`` of a landmark only in the local map: ``X_B ⊕ m^B`` with both
    covariances carried (what the recording draws), the base's share not negligible."""
    from rover_testbed.slam.events import FrameEvent, filter_events

    run = make_run(add_noise=True, seed=3)
    flt = SubmapSlam.from_run(run, {"submap_size": 10})
    for ev in filter_events(run, 0.2):
        if isinstance(ev, FrameEvent):
            flt.update_frame(ev.mast, ev.ids, ev.z)
            local_only = [i for i in flt.local.slots if i not in flt.glob.slots()]
            if flt.glob.joins >= 2 and local_only:
                break
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
    ids, _, cov = flt.current_landmarks(local_only)
    k = len(local_only)
    assert ids[:k].tolist() == local_only
    m_B, cov_B = flt._local_landmarks_in_base(local_only)
    _, J, C = compose_points(flt.glob.base, m_B)
    base_part = J @ flt.glob.base_cov @ np.swapaxes(J, 1, 2)
    want = base_part + C @ cov_B @ C.T
    assert np.abs(cov[:k] - want).max() < 1e-12 * np.abs(want).max()
    assert np.abs(base_part).max() > 1e-3 * np.abs(want).max()


@pytest.fixture(scope="module")
def stereo_run():
    """The paper circle with a stereo pair's range noise: 1 m at 10 m, 9 m at 30 m."""
    from conftest import scenario
    from rover_testbed.sim.simulate import simulate

    return simulate(scenario("stereo"))


@pytest.mark.parametrize("name", ["ekf", "submap"])
def test_a_stereo_pairs_range_noise_keeps_the_filters_consistent(stereo_run, name):
    """With a range SD that grows as the range squared the filters take a re-read reading's
    R at its landmark's predicted range and start a new landmark at its range's posterior:
    consistent (at the read ranges, the submap filter's position NEES was 40 and its error
    1.2 m over this run; the body-fixed filter's shares its local maps and joins)."""
    from rover_testbed.metrics import summarize

    assert stereo_run.noise.range_ref == 10.0
    scores = summarize(stereo_run, run_filter(stereo_run, name))
    assert scores["nees_position_mean"] < 4.0 and scores["nees_attitude_mean"] < 4.0
    assert scores["position_error_max_norm_m"] < 0.5


def test_bodyfixed_compounding_is_the_dense_jacobian_product(noisy):
    """Eqs. (70)-(74) after a frame's update (the increment correlated with the map): the
    moved mean is ``⊖x ⊕ ^R X`` of every element and the moved covariance ``J P J^T`` with
    J the finite-difference Jacobian of that map w.r.t. [increment, ^R X_B, ^R m], the
    increment's and mast's rows then zero. Checks the O(n^2) block arithmetic of
    ``_compound`` against the textbook product."""
    from fdiff import numeric_jacobian

    from rover_testbed.geometry import inverse_compose, inverse_compose_point
    from rover_testbed.slam.bodyfixed import FIRST_LANDMARK
    from rover_testbed.slam.events import filter_events

    flt = BodyFixedSlam.from_run(noisy, {"submap_size": 10_000})
    before = []
    compound = flt._compound

    def spy(after_update=False):
        before.append((flt.buf.x.copy(), flt.buf.P.copy()))
        compound(after_update)

    flt._compound = spy
    for _ in feed(flt, (ev for ev in filter_events(noisy, 0.2) if ev.t <= 12.5)):
        pass
    x0, P0 = before[-1]
    k = (len(x0) - FIRST_LANDMARK) // 3
    assert k >= 5 and np.abs(P0[FIRST_LANDMARK:, :6]).max() > 0  # landmarks correlated with the increment

    def moved(y):  # y = [increment, ^R X_B, ^R m_1..m_k]
        inc = y[:6]
        return np.concatenate([inverse_compose(inc, y[6:12])]
                              + [inverse_compose_point(inc, y[12 + 3 * i: 15 + 3 * i]) for i in range(k)])

    keep = np.r_[0:6, 8:len(x0)]  # the mast angles are not moved (and leave the state)
    y0 = x0[keep]
    J = numeric_jacobian(moved, y0, eps=1e-6, angle_rows=[3, 4, 5])
    want = J @ P0[np.ix_(keep, keep)] @ J.T
    np.testing.assert_allclose(flt.buf.x[8:], moved(y0), atol=1e-12)
    got = flt.buf.P[8:, 8:]
    assert np.abs(got - want).max() < 1e-7 * np.abs(want).max()
    assert np.abs(flt.buf.P[:8]).max() == 0 and np.abs(flt.buf.P[:, :8]).max() == 0


def test_the_default_submap_size_grows_as_the_square_root_of_readings_times_global_map():
    from rover_testbed.slam.submap_size import GROWTH, MIN_SUBMAP_SIZE, grown_submap_size

    # the frames rule (its floor, 3 frames of r readings) up to N = 9 r / GROWTH^2 landmarks
    assert grown_submap_size(18.0, 0) == 54
    assert grown_submap_size(18.0, int(9 * 18 / GROWTH**2)) == 54
    # then ceil(GROWTH sqrt(r N)): 4x the landmarks, 2x the size
    big = grown_submap_size(18.0, 2000)
    assert big == int(np.ceil(GROWTH * np.sqrt(18.0 * 2000))) > 54
    assert grown_submap_size(18.0, 8000) in (2 * big - 1, 2 * big)
    assert grown_submap_size(18.0, 2200) == 180  # 179.1 rounded up: the size reached, not one short
    assert grown_submap_size(0.0, 8000) == MIN_SUBMAP_SIZE  # no readings: the floor


@pytest.mark.parametrize("name", ["submap", "bodyfixed"])
def test_each_submap_takes_the_default_rule_for_the_global_map_it_starts_with(loop30, monkeypatch, name):
    """With the default setting a submap's threshold is set when it starts, from the global
    map then (GROWTH raised here so that a short run's small map reaches the growth); a
    number set stays every submap's threshold."""
    from rover_testbed.slam import FILTERS
    from rover_testbed.slam import submap_size as submap
    from rover_testbed.slam.events import filter_events

    monkeypatch.setattr(submap, "GROWTH", 3.0)
    floor, r = submap.default_submap_size(loop30), submap.readings_per_frame(loop30)
    for settings in ({}, {"submap_size": floor}):
        flt = FILTERS[name].from_run(loop30, settings)
        sizes, joins = [flt.submap_size], 0
        for _, stats in feed(flt, filter_events(loop30, 0.2)):
            if stats is not None and flt.glob.joins > joins:
                joins = flt.glob.joins
                sizes.append(flt.submap_size)
                want = submap.grown_submap_size(r, flt.glob.n_landmarks) if not settings else floor
                assert flt.submap_size == want
        assert len(sizes) >= 3 and sizes[0] == floor
        assert (max(sizes) > floor) == (not settings), sizes


def test_on_the_paper_scenario_every_submap_keeps_the_frames_rule(paper_run):
    """GROWTH leaves the paper scenario's default (its measured best) as it was: every
    submap's threshold is 3 frames' worth of readings."""
    from rover_testbed.slam import submap_size as size
    from rover_testbed.slam.submap import SubmapSlam

    flt = SubmapSlam.from_run(paper_run)
    floor, r = size.default_submap_size(paper_run), size.readings_per_frame(paper_run)
    assert flt.submap_size == floor
    assert size.grown_submap_size(r, len(np.unique(paper_run.cam_landmark))) == floor
