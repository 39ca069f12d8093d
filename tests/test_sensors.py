"""Sensors: readings against the camera model, gyro against the body rate, occlusion."""

import math

import mujoco
import numpy as np
import pytest

from rover_testbed import camera_model
from rover_testbed.config import load_scenario
from rover_testbed.geometry import wrap_angle
from rover_testbed.sim.model import ModelIds, build_model
from rover_testbed.sim.sensors import StereoCamera
from rover_testbed.terrain import Heightmap, generate


def _truth_index(run, t):
    return np.rint(np.asarray(t) / (run.truth_t[1] - run.truth_t[0])).astype(int)


def test_noise_free_readings_equal_the_camera_model_at_the_true_pose(quiet_run):
    run = quiet_run
    assert len(run.cam_z) > 100
    idx = _truth_index(run, run.cam_t)
    pose = run.truth_pose[idx]
    mast = run.truth_mast[idx]
    for k in range(len(run.cam_t)):
        ids, z = run.frame_readings(k)
        if len(ids) == 0:
            continue
        zh = camera_model.h(pose[k], run.landmarks[ids], mast[k], run.geometry.mast)
        err = z - zh
        err[:, 1:] = wrap_angle(err[:, 1:])
        assert np.abs(err).max() < 1e-9
    # the noise-free mast readings are the true mast angles
    np.testing.assert_allclose(run.mast_angles, mast, atol=1e-12)


def test_noise_free_gyro_turns_the_true_attitude_tick_by_tick(quiet_run):
    """A gyro reading stamped t is the mean body rate over the tick that ends at t: its
    rotation over the tick is the true one (mj_step's own gyro, of the state before each
    step, would be a physics step late: a residual of 1e-4 rad a tick on this terrain)."""
    from scipy.spatial.transform import Rotation

    run = quiet_run
    tick = run.imu_t[0] - run.truth_t[0]
    attitude = Rotation.from_quat(run.truth_quat[:, [1, 2, 3, 0]])
    turned = (attitude[:-1].inv() * attitude[1:]).as_rotvec()  # each tick's true rotation, chassis frame
    assert np.abs(turned - run.imu_gyro * tick).max() < 1e-6
    np.testing.assert_allclose(run.imu_gyro, run.truth_omega[1:], atol=1e-9)
    assert np.abs(run.imu_gyro[:, 2]).max() > 0.01  # the rover does turn
    # encoders with zero noise are the true wheel angles
    np.testing.assert_allclose(run.enc_angles, run.truth_wheel_angles[1:], atol=1e-12)


def test_noise_free_accelerometer_changes_the_true_velocity_tick_by_tick(quiet_run):
    """A tick's mean specific force, turned into G at mid-tick, plus gravity, is the true
    velocity change over the tick (MuJoCo's own accelerometer, the acceleration before the
    implicit integrator's damping, is off by up to 0.1 m/s^2 a tick here, 50x the noise)."""
    from scipy.spatial.transform import Rotation, Slerp

    run = quiet_run
    tick = run.imu_t[0] - run.truth_t[0]
    mid = Slerp(run.truth_t, Rotation.from_quat(run.truth_quat[:, [1, 2, 3, 0]]))(run.truth_t[:-1] + tick / 2)
    gravity = np.array([0.0, 0.0, -9.81])
    residual = mid.apply(run.imu_accel) + gravity - np.diff(run.truth_vel, axis=0) / tick
    assert np.abs(residual).max() < 5e-3  # the turn within a tick, about 1e-3 here
    assert np.abs(run.imu_accel[:, 2]).mean() == pytest.approx(9.81, abs=0.05)  # gravity's reaction, up


def test_the_imu_site_must_be_where_the_readings_assume():
    from rover_testbed.sim.simulate import check_imu_site

    m = build_model(generate("flat", 0, (0.0, 0.0)))
    ids = ModelIds.of(m)
    check_imu_site(m, ids)
    m.site_quat[ids.imu_site] = [np.cos(0.1), np.sin(0.1), 0.0, 0.0]  # turned about x: readings in other axes
    with pytest.raises(ValueError, match="imu site"):
        check_imu_site(m, ids)


def test_reading_noise_has_the_configured_spread(paper_run):
    run = paper_run
    idx = _truth_index(run, run.cam_t)
    pose = run.truth_pose[idx][run.cam_frame]
    mast = run.truth_mast[idx][run.cam_frame]
    zh = np.array([camera_model.h(p, run.landmarks[i], mm, run.geometry.mast)
                   for p, i, mm in zip(pose, run.cam_landmark, mast)])
    err = run.cam_z - zh
    err[:, 1:] = wrap_angle(err[:, 1:])
    sd = err.std(axis=0)
    assert sd[0] == pytest.approx(1.0, rel=0.1)
    assert sd[1] == pytest.approx(math.radians(4.0), rel=0.1)
    assert sd[2] == pytest.approx(math.radians(4.0), rel=0.1)
    mast_err = wrap_angle(run.mast_angles - run.truth_mast[idx])
    assert mast_err.std() == pytest.approx(math.radians(4.0), rel=0.15)
    gyro_err = run.imu_gyro - run.truth_omega[1:]
    assert gyro_err.std() == pytest.approx(math.radians(0.02), rel=0.1)


def test_a_stereo_pairs_range_noise_grows_as_the_range_squared():
    """With ``camera.range_noise_ref_m`` = d the range SD is range_noise_m x (r / d)^2; the
    angles' noise is unchanged, and so are the noise draws (the same seed, scaled)."""
    from rover_testbed.sim.simulate import simulate

    s = load_scenario("paper")
    s.duration_s = 60.0
    plain = simulate(s)
    s.camera.range_noise_ref_m = 10.0
    run = simulate(s)
    np.testing.assert_array_equal(run.cam_landmark, plain.cam_landmark)  # the same readings, other range noise
    idx = _truth_index(run, run.cam_t)[run.cam_frame]
    zh = np.array([camera_model.h(run.truth_pose[i], run.landmarks[j], run.truth_mast[i], run.geometry.mast)
                   for i, j in zip(idx, run.cam_landmark)])
    scale = (zh[:, 0] / 10.0) ** 2
    np.testing.assert_allclose((run.cam_z[:, 0] - zh[:, 0]) / scale, plain.cam_z[:, 0] - zh[:, 0], atol=1e-9)
    assert np.std((run.cam_z[:, 0] - zh[:, 0]) / scale) == pytest.approx(1.0, rel=0.1)
    np.testing.assert_array_equal(run.cam_z[:, 1:], plain.cam_z[:, 1:])
    assert run.noise.range_ref == 10.0 and plain.noise.range_ref == 0.0


def test_readings_respect_field_of_view_and_range(paper_run):
    run = paper_run
    idx = _truth_index(run, run.cam_t)[run.cam_frame]
    zh = np.array([camera_model.h(run.truth_pose[i], run.landmarks[j], run.truth_mast[i], run.geometry.mast)
                   for i, j in zip(idx, run.cam_landmark)])
    assert zh[:, 0].min() >= 0.5 and zh[:, 0].max() <= 30.0
    assert np.abs(zh[:, 1]).max() <= math.radians(45.0) + 1e-12
    assert np.abs(zh[:, 2]).max() <= math.radians(30.0) + 1e-12


def _ridge_camera():
    x = np.arange(0, 161) * 0.25 - 20.0
    H = np.zeros((161, 161))
    H[:, np.abs(x - 10.0) < 1.0] = 3.0  # a 3 m ridge across x = 10 m
    hm = Heightmap(H, (-20.0, -20.0), 0.25)
    landmarks = np.array([[20.0, 0.0, 0.25],  # behind the ridge
                          [6.0, 2.0, 0.25],  # in plain view, same side
                          [14.0, 3.0, 5.0]])  # behind the ridge, but high enough to be seen
    cam = StereoCamera(landmarks, hm, (math.radians(90), math.radians(60)), (0.5, 30.0), np.zeros(3))
    return cam


def test_landmark_behind_a_ridge_is_not_reported_one_in_plain_view_is():
    cam = _ridge_camera()
    eye = np.array([0.0, 0.0, 1.5])
    ids, z = cam.true_readings(eye, np.eye(3))
    assert 0 not in ids
    assert 1 in ids
    assert 2 in ids
    assert cam.occluded == 1  # counted for the Run (extra["readings_occluded"])
    # from the ridge top the hidden one is visible too
    ids, _ = cam.true_readings(np.array([10.0, 0.0, 4.5]), np.eye(3))
    assert set(ids) >= {0, 2} and cam.occluded == 1


def _rough_ground_for_rays():
    """The rough heightfield in a compiled model, the rover out of the way, and what
    ``mj_ray`` needs to hit only the terrain: ``(hm, m, d, group, geomid)``."""
    hm = generate("rough", 3, (0.0, 0.0))
    m = build_model(hm)
    d = mujoco.MjData(m)
    ids = ModelIds.of(m)
    d.qpos[0:3] = [0, 0, 100]
    mujoco.mj_forward(m, d)
    m.geom_group[ids.terrain_geom] = 5
    return hm, m, d, np.array([0, 0, 0, 0, 0, 1], np.uint8), np.zeros(1, np.int32)


def test_terrain_occlusion_agrees_with_mj_ray():
    hm, m, d, group, geomid = _rough_ground_for_rays()
    rng = np.random.default_rng(0)
    agree, decisive, n = 0, 0, 400
    for _ in range(n):
        e = np.r_[rng.uniform(-40, 40, 2), 0.0]
        e[2] = hm.height_at(e[0], e[1]) + 1.5
        t = np.r_[e[:2] + rng.uniform(-25, 25, 2), 0.0]
        t[2] = hm.height_at(t[0], t[1]) + 0.25
        ours = hm.line_of_sight(e, t[None])[0]
        v = t - e
        L = np.linalg.norm(v)
        dist = mujoco.mj_ray(m, d, e, v / L, group, 1, -1, geomid)
        theirs = dist < 0 or dist > L - 0.3
        agree += ours == theirs
        if dist < 0 or abs(dist - (L - 0.3)) > 1.0:  # far from grazing: must agree exactly
            decisive += 1
            assert ours == theirs, f"eye {e}, target {t}: mj_ray {dist:.3f} of {L:.3f} m"
    assert decisive > 0.8 * n
    assert agree / n >= 0.99


def test_camera_noise_on_a_landmark_does_not_depend_on_the_other_landmarks():
    """The noise on landmark i in frame f depends on (seed, f, i) alone: with more landmarks
    in the world (some in view), the readings of the common ones are the same bit for bit;
    another frame, or another seed, draws other noise."""
    from rover_testbed.sim.sensors import NoiseStreams

    base = _ridge_camera()
    more = StereoCamera(np.vstack([base.landmarks, [[5.0, -2.0, 0.25], [8.0, 1.0, 0.5]]]), base.terrain, base.fov,
                        base.range_limits, np.array([1.0, 0.07, 0.07]))
    base.sigma = more.sigma
    eye = np.array([0.0, 0.0, 1.5])
    ids, z = base.read(eye, np.eye(3), NoiseStreams(4).camera_frame(3))
    ids_more, z_more = more.read(eye, np.eye(3), NoiseStreams(4).camera_frame(3))
    assert len(ids_more) == len(ids) + 2  # the two extra landmarks are in view
    common = np.isin(ids_more, ids)
    assert np.array_equal(ids_more[common], ids) and np.array_equal(z_more[common], z)
    for other in (NoiseStreams(4).camera_frame(4), NoiseStreams(5).camera_frame(3)):
        assert not np.any(base.read(eye, np.eye(3), other)[1] == z)


def test_height_at_is_the_heightfield_mujoco_collides_with():
    """Straight down onto the rough heightfield at random points, ``mj_ray`` meets the ground
    at ``height_at``."""
    hm, m, d, group, geomid = _rough_ground_for_rays()
    xy = np.random.default_rng(1).uniform(-40, 40, (300, 2))
    top = 50.0
    hit = np.array([top - mujoco.mj_ray(m, d, np.r_[p, top], np.array([0.0, 0.0, -1.0]), group, 1, -1, geomid)
                    for p in xy])
    np.testing.assert_allclose(hm.height_at(xy[:, 0], xy[:, 1]), hit, atol=1e-6)


def test_camera_noise_is_keyed_by_landmark_not_by_place_in_view():
    """With the first landmark in view moved out of range, the next one's reading keeps its
    noise bit for bit (a stream drawn in view order would hand it the first one's draw)."""
    from rover_testbed.sim.sensors import NoiseStreams

    base = _ridge_camera()
    base.sigma = np.array([1.0, 0.07, 0.07])
    near_cut = StereoCamera(base.landmarks, base.terrain, base.fov, (7.0, 30.0), base.sigma)  # landmark 1 out of range
    eye = np.array([0.0, 0.0, 1.5])
    ids, z = base.read(eye, np.eye(3), NoiseStreams(4).camera_frame(3))
    ids_cut, z_cut = near_cut.read(eye, np.eye(3), NoiseStreams(4).camera_frame(3))
    assert ids.tolist() == [1, 2] and ids_cut.tolist() == [2]
    assert np.array_equal(z[1], z_cut[0])


def test_range_limits_are_kept():
    cam = _ridge_camera()
    cam.landmarks = np.array([[0.3, 0.0, 1.5], [0.7, 0.0, 1.5], [29.0, 0.0, 1.5], [31.0, 0.0, 1.5]])
    ids, _ = cam.true_readings(np.array([0.0, 0.0, 1.5]), np.eye(3))
    assert ids.tolist() == [1]  # 0.3 m is under the 0.5 m minimum; the ridge hides 29 m; 31 m is over 30 m


def test_encoder_and_accelerometer_noise_have_their_configured_spread():
    """Noise on and off give the same physics, so the readings' difference is the noise
    (the presets leave the encoders noiseless: set here as a user's scenario would)."""
    from conftest import scenario

    from rover_testbed.sim.simulate import simulate

    noisy = simulate(scenario(encoders__noise_deg=0.5, duration_s=10.0))
    quiet = simulate(scenario(encoders__noise_deg=0.5, duration_s=10.0).without_noise())
    np.testing.assert_array_equal(noisy.truth_pos, quiet.truth_pos)
    assert noisy.noise.encoder == pytest.approx(math.radians(0.5))
    assert (noisy.enc_angles - quiet.enc_angles).std() == pytest.approx(math.radians(0.5), rel=0.1)
    assert (noisy.imu_accel - quiet.imu_accel).std() == pytest.approx(0.002, rel=0.1)  # paper: 0.002 m/s^2
