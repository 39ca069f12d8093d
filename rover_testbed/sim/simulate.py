"""The physics loop: scenario -> MuJoCo simulation -> Run."""

from __future__ import annotations

import contextlib
import math
import re
import sys
from dataclasses import dataclass

import mujoco
import numpy as np

from .. import __version__
from ..config import Scenario, validate
from ..errors import InputError
from ..geometry import euler_to_quat, matrix_to_euler, quat_to_matrix
from ..progress import progress_bar
from ..provenance import code_digest, git_commit, numpy_version
from ..run import Run
from ..terrain import Heightmap, generate, heightmap_digest, load_heightmap, place_landmarks, rock_meshes
from . import mujoco_version
from .controller import PathFollower, mast_schedule
from .model import ModelIds, build_model, rover_geometry
from .planned_path import Path2D, build_path, check_path_in_map
from .sensors import NoiseStreams, StereoCamera, sensor_noise

SETTLE_S = 2.0  # the rover settles on its wheels for this long before t = 0


def check_imu_site(m: mujoco.MjModel, ids: ModelIds) -> None:
    """ValueError unless the IMU site sits at the chassis origin, unrotated: the gyro is then
    the free joint's angular velocity (chassis frame) and the accelerometer the chassis
    origin's specific force in the chassis axes, as the simulation reads them."""
    if (m.site_bodyid[ids.imu_site] != ids.chassis or np.any(m.site_pos[ids.imu_site])
            or not np.allclose(m.site_quat[ids.imu_site], [1.0, 0.0, 0.0, 0.0])):
        raise ValueError("models/rover.xml: the imu site must sit in body chassis, at its origin and unrotated, "
                         "as the simulation's IMU readings assume")


@dataclass
class World:
    """What a scenario builds before the physics runs."""

    terrain: Heightmap
    path: Path2D
    landmarks: np.ndarray
    rocks: object = None  # trimesh.Trimesh of the rock meshes, when the scenario asks for them


def build_world(s: Scenario) -> World:
    """Terrain, planned path (checked against the map) and landmarks of scenario ``s``
    (validated first: InputError naming the field)."""
    validate(s)
    path = build_path(s.path)
    center = s.terrain.center_m or list(0.5 * (path.points.min(axis=0) + path.points.max(axis=0)))
    t = s.terrain
    if t.heightmap:
        hm = load_heightmap(t.heightmap, center, t.resolution_m, t.size_m, t.height_range_m)
    else:
        hm = generate(t.preset, s.world_seed, center, t.params)
    check_path_in_map(path, hm)
    rng = np.random.default_rng([s.world_seed, 0x1A2D])
    lo = path.points.min(axis=0) - s.landmarks.margin_m
    hi = path.points.max(axis=0) + s.landmarks.margin_m
    landmarks = place_landmarks(hm, rng, s.landmarks.count, lo, hi, s.landmarks.height_m)
    rocks = rock_meshes(landmarks, rng, s.landmarks.height_m) if s.landmarks.rocks else None
    return World(hm, path, landmarks, rocks)


def place_rover(m, d, ids: ModelIds, hm: Heightmap, xy, yaw: float) -> None:
    """Put the rover at x-y with heading ``yaw``, wheels just above the ground."""
    d.qpos[:] = m.qpos0
    d.qvel[:] = 0.0
    ground = hm.height_at(xy[0], xy[1])
    d.qpos[0:3] = [xy[0], xy[1], ground + 0.45]
    d.qpos[3:7] = euler_to_quat([0.0, 0.0, yaw])
    mujoco.mj_forward(m, d)
    # lift until no wheel sits below the terrain under it
    lowest = min(d.geom_xpos[g][2] - m.geom_size[g][0] - hm.height_at(*d.geom_xpos[g][:2]) for g in ids.wheel_geoms)
    if lowest < 0.02:
        d.qpos[2] += 0.02 - lowest
    mujoco.mj_forward(m, d)


UNSTABLE_HINT = "check gravity_m_s2 and the terrain's slopes"
# MuJoCo answers a NaN, Inf or huge qpos / qvel / qacc by resetting MjData to the model's
# initial pose (finite, so an isfinite test never sees it) and counting a warning
_BLOWUP_WARNINGS = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                          mujoco.mjtWarning.mjWARN_BADQACC))


def _blew_up(d) -> bool:
    """Whether the physics has gone unstable since ``d`` was made: non-finite positions,
    or a reset MuJoCo made for bad positions, velocities or accelerations."""
    return any(d.warning[w].number for w in _BLOWUP_WARNINGS) or not np.all(np.isfinite(d.qpos))


MAX_GROUND_GAP_M = 5.0  # the chassis is never this far from the ground while driving


def _check_on_ground(terrain, pos, t: float) -> None:
    """Raise InputError if the rover has left the map or the ground (the physics blew up:
    a step too large for the gravity, or a slope it slid off)."""
    if not terrain.contains(pos[None, :2])[0]:
        # the planned path keeps 3 m from the edge (check_path_in_map): the rover went off course
        raise InputError(f"the rover left the terrain at t = {t:.1f} s (x, y = {pos[0]:.1f}, {pos[1]:.1f} m), off "
                         f"its planned path, which stays on the map: it slid or was thrown; {UNSTABLE_HINT}")
    gap = float(pos[2] - terrain.height_at(pos[0], pos[1]))
    if abs(gap) > MAX_GROUND_GAP_M:
        raise InputError(f"physics went unstable at t = {t:.1f} s: the rover is {gap:.3g} m from the ground; "
                         f"{UNSTABLE_HINT}")


@contextlib.contextmanager
def _mujoco_warnings():
    """Collect MuJoCo's warnings (it prints them otherwise) into the list yielded; after a
    simulation that succeeds, they are printed to stderr, one line each (after one that
    fails, its error is the one line)."""
    said: list[str] = []
    before = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(said.append)
    try:
        yield said
    finally:
        mujoco.set_mju_user_warning(before)
    for msg in said:
        print(f"MuJoCo: {msg}", file=sys.stderr)


def _unstable(what: str, said: list, hint: str = UNSTABLE_HINT) -> InputError:
    """The error for a physics blow-up, with MuJoCo's own words if it said any: the
    warning of its reset (bad qpos / qvel / qacc) before any other."""
    resets = [msg for msg in said if re.search(r"\bQ(POS|VEL|ACC)\b", msg)]
    first = (resets or said or [""])[0]
    # MuJoCo's "Time = ..." counts the settling before t = 0 too: left out
    why = f" (MuJoCo: {re.sub(r' Time = [^ ]*$', '', first).rstrip('.')})" if first else ""
    return InputError(f"{what}{why}; {hint}")


def simulate(s: Scenario, progress: bool = False, on_tick=None, world: World | None = None,
             readings=None) -> Run:
    """Run scenario ``s`` in physics and return the Run.

    Every IMU tick (50 ms at 20 Hz, 10 physics steps of 5 ms) the guidance sets the wheel
    and mast commands from the true pose; the IMU reports the mean of its sensors over the
    tick (single-step accelerometer readings carry contact spikes); the encoders report the
    wheel angles. Every camera tick the camera reports its visible landmarks and the mast
    sensor its angles. ``on_tick(k, data)`` is called after each tick ``k`` if given (before
    ``readings.tick``, so a live view has the true pose of a tick before any filter's
    estimate of it), and once before the first with ``k = 0`` (the initial state). ``world``:
    the scenario's :func:`build_world`, if the caller has built it already.
    ``readings``: a listener that gets the readings as they are made (filters running
    beside the simulation, :mod:`~rover_testbed.slam.live_filters`): ``readings.start(run)``
    once, with the Run as it stands at t = 0 (its truth at the start, camera frame 0), then
    ``readings.tick(t, gyro, enc_angles, frame)`` for the start (``gyro`` and
    ``enc_angles`` None) and after each tick, ``frame`` that tick's camera frame as
    ``(t, index, mast (2,), ids (m,), z (m, 3))`` or None. Raises InputError for a
    scenario that does not validate.
    """
    with _mujoco_warnings() as said:
        return _simulate(s, progress, on_tick, world, said, readings)


def _simulate(s: Scenario, progress: bool, on_tick, world: World | None, said: list, readings=None) -> Run:
    """:func:`simulate`'s work; ``said`` collects MuJoCo's warnings."""
    digest = heightmap_digest(s.terrain.heightmap)  # of the file as it is read now
    if world is None:
        world = build_world(s)  # validates s
    else:
        validate(s)
    m = build_model(world.terrain, s.gravity_m_s2, world.rocks)
    d = mujoco.MjData(m)
    ids = ModelIds.of(m)
    geom = rover_geometry(m)
    dt = m.opt.timestep
    steps = int(round(1.0 / (s.imu.rate_hz * dt)))
    tick = steps * dt
    n_ticks = int(round(s.duration_s / tick))
    cam_every = int(round(s.imu.rate_hz / s.camera.rate_hz))
    follower = PathFollower(world.path, geom)
    noise = sensor_noise(s)
    streams = NoiseStreams(s.seed)
    camera = StereoCamera(world.landmarks, world.terrain, s.camera.fov_rad, s.camera.range_limits,
                          np.array([noise.range, noise.azimuth, noise.elevation]), noise.range_ref)
    gyro_bias = np.radians(s.imu.gyro_bias_deg_s)
    accel_bias = np.asarray(s.imu.accel_bias_m_s2, dtype=float)

    heading = world.path.tangent(0.0)
    place_rover(m, d, ids, world.terrain, world.path.points[0], math.atan2(heading[1], heading[0]))
    d.ctrl[ids.mast_act] = mast_schedule(s.mast, 0.0)
    d.qpos[ids.mast_qpos] = d.ctrl[ids.mast_act]
    for _ in range(int(round(SETTLE_S / dt))):
        mujoco.mj_step(m, d)
    mujoco.mj_kinematics(m, d)
    if _blew_up(d):
        raise _unstable("terrain: the rover could not settle at the start (physics went unstable)", said,
                        "choose a gentler start")

    T = n_ticks + 1
    truth = {k: np.empty((T,) + sh) for k, sh in (
        ("pos", (3,)), ("quat", (4,)), ("euler", (3,)), ("vel", (3,)), ("omega", (3,)), ("wheel", (4,)), ("mast", (2,)))}
    imu_gyro, imu_accel, enc = np.empty((n_ticks, 3)), np.empty((n_ticks, 3)), np.empty((n_ticks, 4))
    cam_t, mast_meas, cam_frame, cam_id, cam_z = [], [], [], [], []
    wheel0 = d.qpos[ids.wheel_qpos].copy()

    def record(k, omega_mean):
        truth["pos"][k] = d.xpos[ids.chassis]
        truth["quat"][k] = d.xquat[ids.chassis]
        truth["euler"][k] = matrix_to_euler(d.xmat[ids.chassis].reshape(3, 3))
        truth["vel"][k] = d.qvel[0:3]
        truth["omega"][k] = omega_mean
        truth["wheel"][k] = d.qpos[ids.wheel_qpos] - wheel0
        truth["mast"][k] = d.qpos[ids.mast_qpos]

    def camera_frame(k):
        cam_pos = d.site_xpos[ids.camera_site].copy()
        cam_rot = d.site_xmat[ids.camera_site].reshape(3, 3).copy()
        lm, z = camera.read(cam_pos, cam_rot, streams.camera_frame(len(cam_t)))
        cam_t.append(k * tick)
        mast_meas.append(d.qpos[ids.mast_qpos] + streams.mast.standard_normal(2) * noise.mast)
        cam_frame.append(np.full(len(lm), len(cam_t) - 1, dtype=np.int32))
        cam_id.append(lm.astype(np.int32))
        cam_z.append(z)

    # no wall time in the Run: the same seeds give the same file, byte for byte (the CLI prints it)
    extra = {"mujoco_version": mujoco_version(), "numpy_version": numpy_version(),
             "code_sha256": code_digest(), "readings_occluded": 0}
    commit = git_commit()
    if commit is not None:  # for people: which checkout made it
        extra["commit"] = commit
    if digest is not None:  # the scenario names its heightmap by path: its contents tell Runs apart
        extra["heightmap_sha256"] = digest

    def make_run(n: int) -> Run:
        """The Run of the first ``n`` ticks."""
        t = np.arange(n + 1) * tick
        return Run(
            truth_t=t, truth_pos=truth["pos"][: n + 1], truth_quat=truth["quat"][: n + 1],
            truth_euler=truth["euler"][: n + 1], truth_vel=truth["vel"][: n + 1], truth_omega=truth["omega"][: n + 1],
            truth_wheel_angles=truth["wheel"][: n + 1], truth_mast=truth["mast"][: n + 1],
            imu_t=t[1:].copy(), imu_gyro=imu_gyro[:n], imu_accel=imu_accel[:n],
            enc_t=t[1:].copy(), enc_angles=enc[:n],
            mast_t=np.array(cam_t), mast_angles=np.array(mast_meas).reshape(-1, 2),
            cam_t=np.array(cam_t), cam_frame=np.concatenate(cam_frame), cam_landmark=np.concatenate(cam_id),
            cam_z=np.concatenate(cam_z).reshape(-1, 3),
            landmarks=world.landmarks, path=world.path.points,
            terrain_heights=world.terrain.heights.astype(np.float32),
            geometry=geom, noise=noise, seed=s.seed, world_seed=s.world_seed, scenario_toml=s.to_toml(),
            terrain_origin=tuple(world.terrain.origin), terrain_resolution=world.terrain.resolution,
            package_version=__version__, extra={**extra, "readings_occluded": camera.occluded},
        )

    def last_frame():
        """The last camera frame made, as ``readings.tick`` gets it."""
        f = len(cam_t) - 1
        return cam_t[f], f, mast_meas[f], cam_id[f], cam_z[f]

    record(0, d.qvel[3:6])
    camera_frame(0)
    if on_tick is not None:
        on_tick(0, d)  # the initial state: a live view draws the rover where it starts
    if readings is not None:
        readings.start(make_run(0))
        readings.tick(0.0, None, None, last_frame())
    bar = progress_bar(progress, n_ticks, f"simulate {s.name}", "tick")
    ground_every = max(1, int(round(1.0 / tick)))  # check the rover is on the ground once a second
    check_imu_site(m, ids)
    gravity = np.array(m.opt.gravity)
    vel, quat = np.empty((steps + 1, 3)), np.empty((steps, 4))  # a tick's velocities (G) and attitudes
    substeps = dt * np.arange(1, steps + 1)
    try:
        for k in range(1, T):
            t_start = (k - 1) * tick
            yaw = math.atan2(d.xmat[ids.chassis][3], d.xmat[ids.chassis][0])
            v, w = follower.command(t_start, d.xpos[ids.chassis][:2], yaw)
            d.ctrl[ids.wheel_act] = follower.wheel_rates(v, w)
            mast_set = mast_schedule(s.mast, t_start + substeps)  # a servo's set-point ramps, step by step
            om = np.zeros(3)
            vel[0] = d.qvel[0:3]
            for i in range(steps):
                d.ctrl[ids.mast_act] = mast_set[i]
                quat[i] = d.qpos[3:7]  # the attitude the step starts from (d.xmat lags it by the step)
                mujoco.mj_step(m, d)
                # mj_step evaluates its sensors before it integrates: its gyro would be the
                # rate before the step, while the attitude turns at the rate after it
                # (semi-implicit Euler), and its accelerometer the acceleration before the
                # implicit integrator's damping, not the velocity change the step makes. So
                # both are read from the step itself: the rate after it, and the specific
                # force (v_after - v_before) / dt - g in the chassis frame the step started
                # in; a tick's means turn the attitude and change the velocity as the truth does
                vel[i + 1] = d.qvel[0:3]
                om += d.qvel[3:6]  # the free joint's angular velocity, in the chassis frame
            force = np.diff(vel, axis=0) / dt - gravity  # (steps, 3) in G
            acc = np.einsum("nji,nj->i", quat_to_matrix(quat), force)  # each in its step's chassis axes, summed
            mujoco.mj_kinematics(m, d)  # frames of the integrated state, for truth and camera
            if _blew_up(d):
                raise _unstable(f"physics went unstable at t = {k * tick:.2f} s", said)
            record(k, om / steps)
            imu_gyro[k - 1] = om / steps + gyro_bias + streams.imu.standard_normal(3) * noise.gyro
            imu_accel[k - 1] = acc / steps + accel_bias + streams.imu.standard_normal(3) * noise.accel
            enc[k - 1] = truth["wheel"][k] + streams.encoders.standard_normal(4) * noise.encoder
            if k % ground_every == 0 or k == T - 1:
                _check_on_ground(world.terrain, d.xpos[ids.chassis], k * tick)
            if k % cam_every == 0:
                camera_frame(k)
            if on_tick is not None:
                on_tick(k, d)
            if readings is not None:
                readings.tick(k * tick, imu_gyro[k - 1], enc[k - 1], last_frame() if k % cam_every == 0 else None)
            if bar is not None and k % 20 == 0:
                bar.update(20)
    finally:  # closed before any error is printed, so the error gets its own line
        if bar is not None:
            bar.close()

    return make_run(n_ticks)
