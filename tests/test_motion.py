import numpy as np
import pytest
from fdiff import numeric_jacobian, random_pose
from synthetic import make_run

from rover_testbed.slam import motion
from rover_testbed.slam.events import FrameEvent, PredictEvent, filter_events

NOISE = motion.MotionNoise(speed_sd=0.05, slip_fraction=0.1, encoder_sd=1e-3, wheel_radius=0.2,
                           gyro_sd=1e-3, process_pos_sd=0.01, process_ang_sd=1e-3)


def test_constant_rate_matches_hand_integration():
    # level rover, constant speed and yaw rate: yaw_k = a + k b, p += dt v [cos, sin, 0] yaw_k
    v, wz, dt, n = 0.7, 0.3, 0.05, 4
    pose = np.array([1.0, -2.0, 0.5, 0.0, 0.0, 0.4])
    out, _, _ = motion.predict_pose(pose, np.full(n, dt), np.full(n, v), np.tile([0.0, 0.0, wz], (n, 1)))
    a, b = pose[5], wz * dt
    ratio = np.sin(n * b / 2) / np.sin(b / 2)  # sum_k cos/sin(a + k b) in closed form
    expect_x = pose[0] + v * dt * ratio * np.cos(a + (n - 1) * b / 2)
    expect_y = pose[1] + v * dt * ratio * np.sin(a + (n - 1) * b / 2)
    assert np.allclose(out, [expect_x, expect_y, 0.5, 0.0, 0.0, a + n * b], atol=1e-14)


def test_pitched_rover_descends():
    # positive pitch is nose down (x forward, y left, z up): Ry(p) [1, 0, 0] = [cos p, 0, -sin p]
    p, v, T = 0.2, 1.0, 0.2
    out, _, _ = motion.predict_pose(np.array([0, 0, 0, 0, p, 0.0]), np.full(4, T / 4), np.full(4, v), np.zeros((4, 3)))
    assert np.allclose(out, [v * T * np.cos(p), 0.0, -v * T * np.sin(p), 0.0, p, 0.0])


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_by_finite_differences(seed):
    rng = np.random.default_rng(seed)
    pose, n = random_pose(rng), 4
    dt, v, w = np.full(n, 0.05), rng.normal(0.5, 0.2, n), rng.normal(0.0, 0.3, (n, 3))
    _, F, G = motion.predict_pose(pose, dt, v, w)
    assert np.allclose(F, numeric_jacobian(lambda x: motion.predict_pose(x, dt, v, w)[0], pose), atol=1e-7)
    u = np.column_stack([v, w]).ravel()  # stacked inputs [v, wx, wy, wz] per sub-step

    def f_u(uu):
        uu = uu.reshape(n, 4)
        return motion.predict_pose(pose, dt, uu[:, 0], uu[:, 1:])[0]

    assert np.allclose(G, numeric_jacobian(f_u, u), atol=1e-7)


def test_noise_model():
    dt, v = np.full(4, 0.05), np.array([0.0, 0.5, 1.0, -1.0])
    sd = motion.speed_sd(v, dt, NOISE)
    enc = 0.2 * 1e-3 / (np.sqrt(2) * 0.05)
    assert np.allclose(sd, np.sqrt(0.05**2 + (0.1 * v) ** 2 + enc**2))
    Qu = motion.input_covariance(v, dt, NOISE)
    assert Qu.shape == (16, 16) and np.allclose(np.diag(Qu)[1::4], 1e-6)
    step = motion.StepInput(0.0, 0.2, dt, v, np.zeros((4, 3)))
    _, _, Q = motion.motion_step(np.zeros(6), step, NOISE)
    assert np.allclose(Q, Q.T, rtol=1e-12, atol=0.0) and np.linalg.eigvalsh(Q).min() > 0
    # yaw variance after 4 sub-steps: 4 (dt gyro)^2 + process noise (relative: the gyro's
    # share is 1e-8, which a default absolute tolerance would not see)
    assert np.isclose(Q[5, 5], 4 * (0.05 * 1e-3) ** 2 + 1e-6 * 0.2, rtol=1e-9, atol=0.0)


def test_encoder_speed_is_left_right_mean():
    t = np.array([0.05, 0.10, 0.15])
    # left wheels at 1 rad/s, right at 3 rad/s: v = r_w (1 + 3) / 2
    ang = np.column_stack([t, t, 3 * t, 3 * t])
    assert np.allclose(motion.encoder_speeds(t, ang, 0.2), 0.4)


def test_step_inputs_from_run():
    run = make_run(duration=4.0, add_noise=False)
    steps = motion.step_inputs(run, 0.2)
    assert len(steps) == 20
    for k, s in enumerate(steps):
        assert np.allclose(s.dt, 0.05) and len(s.dt) == 4
        assert np.isclose(s.t_end, 0.2 * (k + 1))
        assert np.allclose(s.v, 0.5)
        assert np.allclose(s.omega, run.imu_gyro[4 * k : 4 * k + 4])
    # integrating the steps reproduces the (kinematic) truth exactly
    pose = run.truth_pose[0]
    for s in steps:
        pose, _, _ = motion.predict_pose(pose, s.dt, s.v, s.omega)
    assert np.allclose(pose, run.truth_pose[-1], atol=1e-12)


def test_event_stream_splits_steps_at_frames():
    run = make_run(duration=6.0, add_noise=False, cam_offset=0.05, cam_period=1.0)  # frames off the 0.2 s grid
    events = list(filter_events(run, 0.2))
    times = [e.t for e in events]
    assert times == sorted(times)
    preds = [e for e in events if isinstance(e, PredictEvent)]
    frames = [e for e in events if isinstance(e, FrameEvent)]
    assert len(frames) == len(run.cam_t)
    assert np.isclose(sum(p.step.dt.sum() for p in preds), 6.0)
    recorded = [p.t for p in preds if p.record]
    assert np.allclose(recorded, 0.2 * np.arange(1, 31))
    for f in frames:  # every frame comes right after a prediction that ends at its time
        i = events.index(f)
        assert isinstance(events[i - 1], PredictEvent) and np.isclose(events[i - 1].t, f.t)
    first = preds[0]
    assert np.isclose(first.t, 0.05) and not first.record


def test_event_stream_frame_at_start_comes_first():
    run = make_run(duration=2.0, add_noise=False)  # frames at 0 and 2 s
    events = list(filter_events(run, 0.2))
    assert isinstance(events[0], FrameEvent) and events[0].t == 0.0
    assert isinstance(events[-1], FrameEvent) and isinstance(events[-2], PredictEvent) and events[-2].record


def test_batched_increments_equal_motion_step_from_zero():
    run = make_run(duration=10.0)
    steps = motion.step_inputs(run, 0.2)
    steps.append(motion.StepInput(0.0, 0.07, np.array([0.05, 0.02]), np.array([0.4, 0.5]), np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 1e-9]])))
    inc, Q = motion.motion_increments(steps, NOISE)
    for j, st in enumerate(steps):
        x, _, Qj = motion.motion_step(np.zeros(6), st, NOISE)
        np.testing.assert_allclose(inc[j], x, atol=1e-14)
        np.testing.assert_allclose(Q[j], Qj, atol=1e-16, rtol=1e-10)


def test_composing_the_increment_is_eq12_from_the_pose():
    """EKF-SLAM predicts by composing the state-free increment onto its pose: the same pose,
    F and input covariance as integrating Eq. (12) from that pose (the integration on the
    rotation does not depend on the frame); only the process noise is added in the
    increment's frame instead of G."""
    from dataclasses import replace

    from rover_testbed.geometry import compose

    quiet = replace(NOISE, process_pos_sd=0.0, process_ang_sd=0.0)
    rng = np.random.default_rng(3)
    for _ in range(5):
        pose = random_pose(rng)
        n = 4
        step = motion.StepInput(0.0, 0.2, np.full(n, 0.05), rng.uniform(0.2, 0.6, n), rng.normal(0.0, 0.3, (n, 3)))
        x_ref, F_ref, Q_ref = motion.motion_step(pose, step, quiet)
        inc, Q_inc = motion.increment_of(step.dt, step.v, step.omega, quiet)
        x, F, J = compose(pose, inc[0], jacobians=True)
        np.testing.assert_allclose(x[:3], x_ref[:3], atol=1e-12)
        np.testing.assert_allclose(np.cos(x[3:] - x_ref[3:]), 1.0, atol=1e-12)
        np.testing.assert_allclose(F, F_ref, atol=1e-10)
        np.testing.assert_allclose(J @ Q_inc[0] @ J.T, Q_ref, atol=1e-14, rtol=1e-8)


def test_a_reading_cut_into_pieces_keeps_its_variance():
    """A reading's error is one value over its interval: cutting it into pieces (a short
    filter period) must not shrink the variance it adds, as independent pieces would."""
    quiet = motion.MotionNoise(speed_sd=0.05, slip_fraction=0.1, encoder_sd=1e-3, wheel_radius=0.2, gyro_sd=1e-3,
                               process_pos_sd=0.0, process_ang_sd=0.0)
    v, w = 0.4, np.array([0.0, 0.0, 1e-9])  # straight: the Jacobian is constant over the reading
    whole = motion.StepInput(0.0, 0.05, np.array([0.05]), np.array([v]), w[None])
    dt = np.full(5, 0.01)
    cut = motion.StepInput(0.0, 0.05, dt, np.full(5, v), np.tile(w, (5, 1)), np.full((5, 2), 0.05))
    _, Q_whole = motion.motion_increments([whole], quiet)
    inc, Q_cut = motion.motion_increments([cut], quiet)
    along = [0, 3, 4, 5]  # x and the angles (the pieces' turns add a lateral term of 2e-13 m^2)
    np.testing.assert_allclose(np.diag(Q_cut[0])[along], np.diag(Q_whole[0])[along], rtol=1e-6)
    _, Q_indep = motion.motion_increments([motion.StepInput(0.0, 0.05, dt, np.full(5, v), np.tile(w, (5, 1)))], quiet)
    assert Q_indep[0][0, 0] < 0.25 * Q_whole[0][0, 0]  # what independent pieces would give


def test_the_pose_uncertainty_does_not_depend_on_the_filter_period():
    from rover_testbed.slam import run_filter

    run = make_run(duration=20.0)
    sd = {}
    for period in (0.2, 0.07, 0.01):
        est = run_filter(run, "ekf", {"period": period})
        k = int(np.argmin(np.abs(est.t - 18.2)))  # a time all three step at: 91 x 0.2 = 260 x 0.07 s
        sd[period] = np.sqrt(np.diagonal(est.pose_cov[k]))
        assert abs(est.t[k] - 18.2) < 1e-6
    for period in (0.07, 0.01):
        np.testing.assert_allclose(sd[period], sd[0.2], rtol=0.05)
    steps = motion.step_inputs(run, 0.2)  # the default period: every piece is its whole reading
    assert all(np.array_equal(st.spans, np.repeat(st.dt[:, None], 2, axis=1)) for st in steps)


@pytest.mark.parametrize("enc_hz", [15.0, 40.0])
def test_pieces_of_every_reading_add_its_own_variance(enc_hz):
    """Readings at another rate than the IMU's (a Run made elsewhere): the steps are cut at
    both readings' stamps, and the pieces of each whole reading add sigma^2 tau^2."""
    imu_t = np.arange(1, 41) * 0.05
    enc_t = np.arange(1, int(2.0 * enc_hz) + 1) / enc_hz
    edges = np.arange(0, 10) * 0.2  # steps of 0.2 s up to 1.8 s
    steps = motion.inputs_between(edges, imu_t, np.zeros((40, 3)), enc_t, np.full(len(enc_t), 0.3))
    dt = np.concatenate([st.dt for st in steps])
    var = np.concatenate([motion.input_variances(st.v, st.dt, NOISE, st.spans).reshape(-1, 4) for st in steps])
    ends = np.cumsum(dt)
    for stamps, col, sd in ((enc_t, 0, lambda tau: motion.speed_sd(0.3, tau, NOISE)), (imu_t, 1, lambda tau: 1e-3)):
        for a, b in zip(stamps[:-1], stamps[1:]):
            if b > edges[-1] + 1e-9:
                break
            inside = (ends > a + 1e-9) & (ends <= b + 1e-9)
            assert np.isclose(np.sum(var[inside, col] * dt[inside] ** 2), (sd(b - a) * (b - a)) ** 2, rtol=1e-9)
