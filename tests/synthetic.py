"""A small kinematic ``Run`` for filter tests (not the physics simulator).

The truth is Eq. (12) stepped at the 20 Hz readings, in the filters' discretisation
(``p += dt C [v, 0, 0]``, then ``C <- C Exp(dt omega)``) but written here apart from their
code (scipy's rotations), so a noise-free run is matched to round-off by a correct filter
and a wrong motion model (``slam/motion.py``) shows. The rover drives a
circle (a loop closes after ``2 pi radius / speed`` s) with small roll/pitch oscillations;
readings come from ``camera_model.h`` with FOV and range gating.
"""

from __future__ import annotations

import numpy as np

from rover_testbed import camera_model, geometry
from rover_testbed.run import Run, RoverGeometry, SensorNoise
from scipy.spatial.transform import Rotation

GEOMETRY = RoverGeometry(wheel_radius=0.2, track_width=0.9, wheelbase=0.8,
                         mast_offset=(0.35, 0.0, 0.125), stick_length=1.0)
NOISE = SensorNoise(gyro=np.radians(0.05), accel=2e-3, encoder=1e-3, mast=np.radians(1.0),
                    range=0.05, azimuth=np.radians(0.5), elevation=np.radians(0.5))


def _integrate(pose0, dt: float, v, omega) -> np.ndarray:
    """Poses (n + 1, 6) [x, y, z, roll, pitch, yaw] from ``pose0`` over n ticks of ``dt`` s
    at speeds ``v`` (n,) m/s along the body x axis and body rates ``omega`` (n, 3) rad/s:
    each tick moves by ``dt v`` along the body x axis of its start, then turns by
    ``Exp(dt omega)`` in the body frame (Z-Y-X Euler angles, yaw wrapped)."""
    p, att = np.array(pose0[:3], dtype=float), Rotation.from_euler("ZYX", pose0[5:2:-1])
    out = [np.array(pose0, dtype=float)]
    for vi, wi in zip(v, omega):
        p = p + dt * vi * att.as_matrix()[:, 0]
        att = att * Rotation.from_rotvec(dt * np.asarray(wi))
        yaw, pitch, roll = att.as_euler("ZYX")
        out.append(np.r_[p, roll, pitch, yaw])
    poses = np.array(out)
    poses[:, 5] = geometry.wrap_angle(poses[:, 5])
    return poses


def make_run(duration=60.0, n_landmarks=40, radius=4.0, speed=0.5, add_noise=True, seed=0,
             noise: SensorNoise = NOISE, cam_period=2.0, cam_offset=0.0, max_range=8.0,
             fov_az=np.radians(35), fov_el=np.radians(30), slip=0.0) -> Run:
    """Synthetic Run. ``noise`` is what the Run's meta declares; ``add_noise=False`` makes
    the readings exact anyway. ``slip``: the true speed is ``(1 - slip)`` times the
    encoder speed (a bias no reading reveals)."""
    rng_world = np.random.default_rng(seed)  # landmarks: the same world with or without noise
    rng = np.random.default_rng([seed, 1])  # sensor noise
    dt = 0.05
    n = int(round(duration / dt))
    imu_t = dt * np.arange(1, n + 1)
    truth_t = np.concatenate([[0.0], imu_t])
    # inputs of tick i over (t_{i-1}, t_i]
    wz = speed / radius
    omega = np.column_stack([0.05 * np.sin(2 * np.pi * imu_t / 7.0), 0.04 * np.cos(2 * np.pi * imu_t / 5.0),
                             np.full(n, wz)])
    v_enc = np.full(n, speed)
    poses = _integrate(np.array([2.0, 1.0, 0.3, 0.0, 0.02, 0.3]), dt, (1.0 - slip) * v_enc, omega)

    # encoders: skid-steer split of Eq. (1); the mean of the four is v / r_w
    r_w, B = GEOMETRY.wheel_radius, GEOMETRY.track_width
    rate_l, rate_r = (v_enc - wz * B / 2) / r_w, (v_enc + wz * B / 2) / r_w
    ang_l, ang_r = np.cumsum(rate_l * dt), np.cumsum(rate_r * dt)
    enc = np.column_stack([ang_l, ang_l, ang_r, ang_r])
    gyro = omega.copy()
    if add_noise:
        gyro += rng.normal(0.0, noise.gyro, gyro.shape)
        enc += rng.normal(0.0, noise.encoder, enc.shape)

    # landmarks around the circle
    centre = poses[0, :2] + radius * np.array([-np.sin(poses[0, 5]), np.cos(poses[0, 5])])
    ang = rng_world.uniform(-np.pi, np.pi, n_landmarks)
    rad = radius + rng_world.uniform(1.0, 3.0, n_landmarks) * rng_world.choice([-1, 1], n_landmarks)
    landmarks = np.column_stack([centre[0] + rad * np.cos(ang), centre[1] + rad * np.sin(ang),
                                 rng_world.uniform(-0.5, 0.5, n_landmarks)])

    mast_of = lambda t: np.column_stack([0.9 * np.sin(2 * np.pi * np.asarray(t) / 12.0), np.full(np.shape(t), 0.35)])
    truth_mast = mast_of(truth_t)
    cam_t = np.arange(cam_offset, duration + 1e-9, cam_period)
    frames, lm_ids, zs, mast_read = [], [], [], []
    for k, tc in enumerate(cam_t):
        i = int(round(tc / dt))
        assert abs(truth_t[i] - tc) < 1e-9, "camera frames must fall on truth ticks"
        mast = mast_of([tc])[0]
        z = camera_model.h(poses[i], landmarks, mast, GEOMETRY.mast)
        vis = np.flatnonzero((z[:, 0] < max_range) & (np.abs(z[:, 1]) < fov_az) & (np.abs(z[:, 2]) < fov_el))
        zk = z[vis]
        if add_noise:
            zk = zk + rng.normal(0.0, 1.0, zk.shape) * [noise.range, noise.azimuth, noise.elevation]
        frames.append(np.full(len(vis), k))
        lm_ids.append(vis)
        zs.append(zk.reshape(-1, 3))
        mast_read.append(mast + (rng.normal(0.0, noise.mast, 2) if add_noise else 0.0))

    vel = np.gradient(poses[:, :3], truth_t, axis=0)
    return Run(
        truth_t=truth_t, truth_pos=poses[:, :3], truth_quat=geometry.euler_to_quat(poses[:, 3:]),
        truth_euler=poses[:, 3:], truth_vel=vel, truth_omega=np.vstack([omega[:1], omega]),
        truth_wheel_angles=np.vstack([np.zeros(4), enc]), truth_mast=truth_mast,
        imu_t=imu_t, imu_gyro=gyro, imu_accel=np.tile([0.0, 0.0, 9.81], (n, 1)),
        enc_t=imu_t.copy(), enc_angles=enc,
        mast_t=cam_t.copy(), mast_angles=np.array(mast_read), cam_t=cam_t,
        cam_frame=np.concatenate(frames).astype(np.int64), cam_landmark=np.concatenate(lm_ids).astype(np.int64),
        cam_z=np.concatenate(zs), landmarks=landmarks, path=poses[:, :2].copy(),
        terrain_heights=np.zeros((2, 2)), geometry=GEOMETRY, noise=noise, seed=seed, world_seed=seed,
        scenario_toml="# synthetic kinematic test run\n", terrain_origin=(0.0, 0.0), terrain_resolution=1.0,
    )


def feed(flt, events):
    """Step filter ``flt`` through filter ``events`` as the runner does (a camera frame
    updates, a step predicts), yielding each event after it is applied, with the frame's
    ``FrameStats`` (None for a step)."""
    from rover_testbed.slam.events import FrameEvent

    for ev in events:
        if isinstance(ev, FrameEvent):
            yield ev, flt.update_frame(ev.mast, ev.ids, ev.z)
        else:
            flt.predict(ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans)
            yield ev, None
