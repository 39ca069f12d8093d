"""Driving: the path follower, and attitude that comes from wheel contact."""

import numpy as np
import pytest

from rover_testbed.sim.simulate import simulate

from conftest import scenario


def _cross_track(run, center=(100.0, 40.0), radius=20.0):
    return np.linalg.norm(run.truth_pos[:, :2] - np.asarray(center), axis=1) - radius


def test_paper_circle_is_followed_within_1m_rms(paper_run):
    err = _cross_track(paper_run)
    assert np.sqrt(np.mean(err**2)) < 1.0
    # one loop in 400 s: the rover ends where it started, having driven the circumference
    dist = np.sum(np.linalg.norm(np.diff(paper_run.truth_pos[:, :2], axis=0), axis=1))
    assert abs(dist - 2 * np.pi * 20.0) < 3.0
    assert np.linalg.norm(paper_run.truth_pos[-1, :2] - paper_run.truth_pos[0, :2]) < 2.0


def test_attitude_stays_level_on_flat_ground_while_driving():
    run = simulate(scenario("flat", duration_s=60.0))
    assert np.degrees(np.abs(run.truth_euler[:, :2])).max() < 0.5
    assert np.linalg.norm(run.truth_pos[-1] - run.truth_pos[0]) > 10.0


def test_attitude_varies_on_rough_ground():
    run = simulate(scenario("rough", duration_s=100.0))
    sd = np.degrees(run.truth_euler[:, :2].std(axis=0))
    assert np.all(sd > 2.0), f"roll/pitch std {sd} deg"
    assert np.sqrt(np.mean(_cross_track(run) ** 2)) < 1.0


def test_wheel_odometry_slips_on_rough_ground():
    """The encoder-derived speed differs from the true speed: slip is kept, not hidden."""
    run = simulate(scenario("rough", duration_s=60.0).without_noise())
    r = run.geometry.wheel_radius
    v_odo = r * np.diff(run.enc_angles.mean(axis=1)) / np.diff(run.enc_t)
    v_true = np.linalg.norm(np.diff(run.truth_pos, axis=0), axis=1)[1:] / np.diff(run.enc_t)
    rel = np.abs(v_odo - v_true)[200:] / np.maximum(v_true[200:], 0.05)
    assert np.median(rel) > 0.005


def test_figure8_returns_to_its_start():
    run = simulate(scenario("figure8"), progress=False)
    assert np.linalg.norm(run.truth_pos[-1, :2] - run.truth_pos[0, :2]) < 2.0
    assert np.ptp(run.truth_pos[:, 1]) > 40.0  # two 12 m lobes either side of the start


def test_traverse_drives_straight_onto_new_ground():
    """The exploration preset: 0.3 m/s along +x, landmarks first seen all along the way."""
    run = simulate(scenario("traverse", duration_s=60.0))
    assert abs(run.truth_pos[-1, 0] - run.truth_pos[0, 0] - 18.0) < 1.5  # 60 s at 0.3 m/s
    assert np.abs(run.truth_pos[:, 1]).max() < 0.5
    first_seen = {}
    for frame, lid in zip(run.cam_frame, run.cam_landmark):
        first_seen.setdefault(int(lid), run.cam_t[frame])
    assert np.mean(np.array(list(first_seen.values())) > 30.0) > 0.2  # the map still grows halfway


def test_mast_holds_its_set_point(paper_run):
    """The mast servos follow the schedule: gravity on the stick and camera does not bend
    the tilt away from it (with kp 60 it drooped 4 deg), and the pan sweep does not lag."""
    from rover_testbed.sim.controller import mast_schedule

    s = scenario("paper")
    want = np.array([mast_schedule(s.mast, t) for t in paper_run.truth_t])
    err = np.degrees(np.abs(paper_run.truth_mast - want))
    assert err[:, 1].max() < 0.5 and err[:, 0].max() < 0.5


def test_a_physics_blowup_is_an_error_not_a_reset(capfd):
    """MuJoCo resets MjData to the model's initial pose on a huge velocity (finite again):
    the run must stop with one error, not carry on from the reset pose."""
    import mujoco
    import pytest

    from rover_testbed.errors import InputError

    def kick(k, d):
        if k == 40:  # t = 2 s: a stand-in for a solver blow-up
            d.qvel[0] = 1e11

    with pytest.raises(InputError, match=r"physics went unstable at t = 2\.05 s \(MuJoCo: .*QVEL"):
        simulate(scenario("traverse", duration_s=5.0), on_tick=kick)
    assert capfd.readouterr().out == ""  # MuJoCo's own print went into the error
    assert mujoco.get_mju_user_warning() is None  # its handler restored


def test_the_follower_starts_from_rest_at_its_acceleration_limit():
    """Speed ramps at max_accel from t = 0, however far behind the reference point the rover
    is; later the along-path feedback may go up to 2.5 x the path speed."""
    from rover_testbed.run import RoverGeometry
    from rover_testbed.sim.controller import PathFollower
    from rover_testbed.sim.planned_path import Path2D

    path = Path2D(np.array([[0.0, 0.0], [100.0, 0.0]]), speed=0.5, loop=False)
    follower = PathFollower(path, RoverGeometry(0.2, 0.8, 1.0, (0.0, 0.0, 0.5), 0.3))
    for t in (0.0, 0.1, 0.5, 1.0):
        v, w = follower.command(t, np.array([-2.0, 0.0]), 0.0)  # 2 m behind: the feedback asks for more
        assert v == pytest.approx(follower.max_accel * t) and w == 0.0
    v, _ = follower.command(20.0, np.array([0.0, 0.0]), 0.0)  # 10 m behind, long after the start
    assert v == pytest.approx(2.5 * path.speed)
