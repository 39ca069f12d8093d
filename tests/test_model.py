"""The MJCF rover: geometry read from the model, stable contact, attitude from contact."""

import math

import mujoco
import numpy as np
import pytest

from rover_testbed.geometry import matrix_to_euler
from rover_testbed.paths import physics_rate_hz
from rover_testbed.sim.model import ModelIds, build_model, rover_geometry
from rover_testbed.sim.simulate import place_rover
from rover_testbed.terrain import generate


def _settled_attitude(preset, yaw, params=None, seconds=3.0):
    hm = generate(preset, 0, (0.0, 0.0), params)
    m = build_model(hm)
    d = mujoco.MjData(m)
    ids = ModelIds.of(m)
    place_rover(m, d, ids, hm, (0.0, 0.0), yaw)
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    return np.degrees(matrix_to_euler(d.xmat[ids.chassis].reshape(3, 3)))


def test_geometry_is_read_from_the_compiled_model():
    m = build_model(generate("flat", 0, (0, 0)))
    g = rover_geometry(m)
    assert g.wheel_radius == pytest.approx(0.2)  # Table 1
    assert 0.5 < g.track_width < 1.5 and 0.3 < g.wheelbase < 1.5
    assert g.stick_length > 0.3 and g.mast_offset[2] > 0
    # change the model, and the geometry follows: no constants repeated in code
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "mast_platform")
    m.body_pos[body] = [0.1, 0.2, 0.3]
    assert rover_geometry(m).mast_offset == pytest.approx((0.1, 0.2, 0.3))
    assert 1.0 / m.opt.timestep == pytest.approx(physics_rate_hz())  # what scenarios are checked against


@pytest.mark.parametrize("change", ["rotated site", "tilted platform", "pan axis", "tilt hinge off its origin",
                                    "camera off the stick"])
def test_a_mast_that_camera_model_cannot_describe_is_refused(change):
    m = build_model(generate("flat", 0, (0, 0)))
    body = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "camera")
    q = [np.cos(0.1), np.sin(0.1), 0.0, 0.0]
    if change == "rotated site":
        m.site_quat[site] = q
    elif change == "tilted platform":
        m.body_quat[body("mast_platform")] = q
    elif change == "pan axis":
        m.jnt_axis[m.body_jntadr[body("mast_pan")]] = [0, 1, 0]
    elif change == "tilt hinge off its origin":
        m.jnt_pos[m.body_jntadr[body("mast_tilt")]] = [0.0, 0.0, 0.05]
    else:
        m.site_pos[site][0] = 0.05
    with pytest.raises(ValueError, match="as camera_model assumes"):
        rover_geometry(m)


def test_wheels_stay_in_contact_while_skid_turning_on_flat_ground():
    hm = generate("flat", 0, (0.0, 0.0))
    m = build_model(hm)
    d = mujoco.MjData(m)
    ids = ModelIds.of(m)
    place_rover(m, d, ids, hm, (0.0, 0.0), 0.0)
    for _ in range(400):
        mujoco.mj_step(m, d)
    steps = 2000  # 10 s of a tight turn: left pair slow, right pair fast
    gaps, accel = [], []
    for _ in range(steps):
        d.ctrl[ids.wheel_act] = [0.5, 0.5, 3.0, 3.0]
        mujoco.mj_step(m, d)
        # height of each wheel's lowest point above the ground under it
        gaps.append([d.geom_xpos[g][2] - m.geom_size[g][0] - hm.height_at(*d.geom_xpos[g][:2]) for g in ids.wheel_geoms])
        accel.append(d.sensordata[ids.accel_adr:ids.accel_adr + 3].copy())
    assert d.qvel[5] > 0.15, "the rover should skid-turn left"
    gaps = np.array(gaps)
    # MuJoCo's default solimp chatters at ~40 Hz here: wheels a third of the time off the ground
    assert np.mean(gaps > 0.002) == 0.0, f"wheels off the ground (> 2 mm) {np.mean(gaps > 0.002, axis=0)}"
    # and single-step accelerometer spikes of 20 m/s^2; the soft contact keeps them small
    accel = np.array(accel[200:])
    dev = np.abs(accel - accel.mean(axis=0)).max()
    assert dev < 8.0, f"accelerometer spike {dev:.1f} m/s^2"


def test_pitch_facing_up_a_10_degree_slope():
    roll, pitch, _ = _settled_attitude("slope", 0.0, {"slope_deg": 10.0})
    assert abs(pitch) == pytest.approx(10.0, abs=0.5)
    assert pitch < 0  # nose up is negative pitch (rotation about +y turns x down)
    assert abs(roll) < 0.5


def test_roll_facing_across_a_10_degree_slope():
    roll, pitch, _ = _settled_attitude("slope", math.pi / 2, {"slope_deg": 10.0})
    assert abs(roll) == pytest.approx(10.0, abs=0.5)
    assert abs(pitch) < 0.5
