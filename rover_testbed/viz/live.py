"""Live streaming: a simulation (and filters) logged to Rerun piece by piece while it runs,
with the entities of :func:`~.recording.log_run` (see that module for the list)."""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from ..camera_model import g as camera_g
from ..geometry import euler_to_quat
from .scene import (ANGLES, AXES, LANDMARK_COLOR, PATH_COLOR, RAY_COLOR, TIMELINE, TRUTH_COLOR, camera_positions,
                    covariance_ellipsoids, faded_color, filter_color, lighter_color, log_fov, log_rover_body,
                    log_terrain, mast_quats, time_column, xyzw)

class LiveLogger:
    """Log a simulation (and filters) to Rerun while it runs, with the entities of
    :func:`log_run`.

    ``LiveLogger(rec, geometry, fov=..., range_limits=...)``, then :meth:`log_scene` once
    (terrain, path, landmarks), and as the simulation goes: :meth:`on_tick` (true pose and
    mast; decimated to ``truth_rate_hz``), :meth:`on_frame` (camera readings),
    :meth:`on_estimate` (a filter step; errors if the true pose is given) and
    :meth:`on_landmarks` (a filter's current map); :meth:`flush` at the end. :meth:`sim_hook`
    adapts it to ``simulate(..., on_tick=...)``. True poses go out in batches every
    ``batch_s`` s of sim time; trajectories are re-logged every ``trail_every_s`` s.
    """

    def __init__(self, rec: rr.RecordingStream, geometry, *, fov=(math.radians(90), math.radians(60)),
                 range_limits=(0.5, 30.0), truth_rate_hz: float = 5.0, batch_s: float = 5.0,
                 trail_every_s: float = 10.0):
        self.rec, self.geometry = rec, geometry
        self.truth_rate_hz, self.batch_s, self.trail_every_s = truth_rate_hz, batch_s, trail_every_s
        self._truth_bucket = -1  # last 1/truth_rate_hz bucket logged
        self._buf: dict[str, list] = {"t": [], "pos": [], "quat": [], "mast": []}
        self._flushed_t = -np.inf
        self._trails: dict[str, list] = {"truth": []}
        self._trail_logged: dict[str, float] = {}
        self._colors: dict[str, tuple] = {}
        self._last_t: dict[str, float] = {}
        self._maps: dict[str, dict] = {}  # each filter's latest landmark estimates, by id (on_filter_frame)
        log_rover_body(rec, "world/truth/rover", geometry, TRUTH_COLOR, mast=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log_fov(rec, fov, range_limits)

    @classmethod
    def for_scenario(cls, rec, scenario, geometry, **kw) -> "LiveLogger":
        c = scenario.camera
        return cls(rec, geometry, fov=c.fov_rad, range_limits=c.range_limits, **kw)

    def log_scene(self, heightmap=None, landmarks=None, path=None, mesh_step: int | None = None) -> None:
        rec = self.rec
        if heightmap is not None:
            log_terrain(rec, heightmap, mesh_step)
        if landmarks is not None and len(landmarks):
            rec.log("world/landmarks/truth", rr.Points3D(landmarks, radii=[0.25], colors=[LANDMARK_COLOR]), static=True)
        if path is not None and len(path) >= 2:
            path = np.asarray(path, dtype=float)
            z = heightmap.height_at(path[:, 0], path[:, 1]) + 0.05 if heightmap is not None else np.zeros(len(path))
            rec.log("world/planned_path", rr.LineStrips3D([np.column_stack([path[:, :2], z])], radii=[0.04],
                                                           colors=[PATH_COLOR]), static=True)

    def _color(self, name: str):
        if name not in self._colors:
            self._colors[name] = filter_color(len(self._colors))
            log_rover_body(self.rec, f"world/{name}/rover", self.geometry, (*lighter_color(self._colors[name]), 170), mast=False)
        return self._colors[name]

    def _bucket(self, t: float) -> int:
        return int(math.floor(t * self.truth_rate_hz + 1e-6))

    def _new_truth_bucket(self, t: float) -> bool:
        return self._bucket(t) > self._truth_bucket

    def on_tick(self, t: float, truth_pose, truth_mast=None, truth_quat=None) -> None:
        """True pose ``[x, y, z, roll, pitch, yaw]`` (or ``[x, y, z]`` and ``truth_quat`` [w, x, y, z])
        and mast ``[pan, tilt]`` at time ``t`` (s); kept once in each ``1/truth_rate_hz`` s and
        sent in batches every ``batch_s`` s of sim time (``send_columns``: cheap)."""
        if not self._new_truth_bucket(t):
            return
        self._truth_bucket = self._bucket(t)
        pose = np.asarray(truth_pose, dtype=float)
        b = self._buf
        b["t"].append(float(t))
        b["pos"].append(pose[:3].copy())
        b["quat"].append(xyzw(truth_quat) if truth_quat is not None else xyzw(euler_to_quat(pose[3:6])))
        b["mast"].append(np.asarray(truth_mast, dtype=float) if truth_mast is not None else np.full(2, np.nan))
        self._trails["truth"].append(pose[:3].copy())
        if t - self._flushed_t >= self.batch_s - 1e-9:
            self._flush(final=False)

    def flush(self) -> None:
        """Send the buffered true poses and the trajectories as they stand (call it when
        the simulation ends)."""
        self._flush(final=True)
        for name, color in self._colors.items():
            if self._trails.get(name):
                self._log_trail(name, f"world/{name}/trajectory", self._last_t[name], color)

    def _flush(self, final: bool) -> None:
        b = self._buf
        if not b["t"]:
            if final and self._flushed_t > -np.inf:
                self._log_trail("truth", "world/truth/trajectory", self._flushed_t, TRUTH_COLOR)
            return
        t = np.array(b["t"])
        self.rec.send_columns("world/truth/rover", time_column(t),
                              rr.Transform3D.columns(translation=np.array(b["pos"]), quaternion=np.array(b["quat"])))
        mast = np.array(b["mast"])
        ok = np.all(np.isfinite(mast), axis=1)
        if ok.any():
            self.rec.send_columns("world/truth/rover/mast", time_column(t[ok]),
                                  rr.Transform3D.columns(translation=np.tile(np.asarray(self.geometry.mast_offset, float), (int(ok.sum()), 1)),
                                                         quaternion=mast_quats(mast[ok])))
        self._flushed_t = float(t[-1])
        for v in b.values():
            v.clear()
        if final or self._flushed_t - self._trail_logged.get("truth", -np.inf) >= self.trail_every_s - 1e-9:
            self._log_trail("truth", "world/truth/trajectory", self._flushed_t, TRUTH_COLOR)

    def _log_trail(self, key: str, entity: str, t: float, color) -> None:
        pts = self._trails.get(key, [])
        if len(pts) >= 2:
            self.rec.set_time(TIMELINE, duration=float(t))
            self.rec.log(entity, rr.LineStrips3D([np.array(pts)], radii=[0.05], colors=[color]))
            self._trail_logged[key] = t

    def on_frame(self, t: float, truth_pose, truth_mast, ids, z) -> None:
        """A camera frame: readings ``z`` (M, 3) of landmarks ``ids`` drawn as rays from the
        camera at the true pose and mast angles."""
        rec = self.rec
        rec.set_time(TIMELINE, duration=float(t))
        pose = np.asarray(truth_pose, dtype=float)
        cam = camera_positions(pose, truth_mast, self.geometry)[0]
        z = np.atleast_2d(np.asarray(z, dtype=float)).reshape(-1, 3)
        ends = camera_g(z, pose, np.asarray(truth_mast, dtype=float), self.geometry.mast) if len(z) else np.zeros((0, 3))
        rec.log("world/readings/rays", rr.LineStrips3D([[cam, e] for e in ends], radii=[0.015], colors=[(*RAY_COLOR, 160)]))
        rec.log("world/readings/points", rr.Points3D(ends, radii=[0.12], colors=[RAY_COLOR],
                                                     labels=[str(int(i)) for i in ids], show_labels=False))

    def on_estimate(self, name: str, t: float, pose, pose_cov, *, truth_pose=None, landmarks_in_state=None,
                    features_added=None, step_wall_time=None) -> None:
        """One filter step: its pose (and, with ``truth_pose``, the error plots)."""
        rec = self.rec
        color = self._color(name)
        faded = faded_color(color)
        rec.set_time(TIMELINE, duration=float(t))
        pose = np.asarray(pose, dtype=float)
        rec.log(f"world/{name}/rover", rr.Transform3D(translation=pose[:3], quaternion=xyzw(euler_to_quat(pose[3:6]))))
        self._last_t[name] = float(t)
        self._trails.setdefault(name, []).append(pose[:3].copy())
        if t - self._trail_logged.get(name, -np.inf) >= self.trail_every_s - 1e-9:
            self._log_trail(name, f"world/{name}/trajectory", t, color)
            rec.set_time(TIMELINE, duration=float(t))
        if truth_pose is not None:
            from ..geometry import wrap_angle

            err = pose - np.asarray(truth_pose, dtype=float)
            err[3:] = np.degrees(wrap_angle(err[3:]))
            s3 = 3.0 * np.sqrt(np.clip(np.diag(pose_cov), 0.0, None))
            s3[3:] = np.degrees(s3[3:])
            for j, (group, axis) in enumerate([("position_error_m", a) for a in AXES] + [("attitude_error_deg", a) for a in ANGLES]):
                rec.log(f"plots/{group}/{axis}/{name}", rr.Scalars([err[j], s3[j], -s3[j]]),
                        rr.SeriesLines(colors=[color, faded, faded], names=[name, f"{name} +3σ", f"{name} −3σ"]))
        if landmarks_in_state is not None and features_added is not None:
            rec.log(f"plots/state_size/{name}", rr.Scalars([float(landmarks_in_state), float(features_added)]))
        if step_wall_time is not None:
            rec.log(f"plots/step_time_ms/{name}", rr.Scalars([1e3 * float(step_wall_time)]))

    def on_landmarks(self, name: str, t: float, ids, pos, cov) -> None:
        """A filter's current landmark estimates with 3-sigma ellipsoids (call it at camera
        frames, not every step: it is the bulk of a recording)."""
        rec = self.rec
        color = self._color(name)
        rec.set_time(TIMELINE, duration=float(t))
        half, quat = covariance_ellipsoids(cov)
        rec.log(f"world/{name}/landmarks", rr.Points3D(pos, radii=[0.15], colors=[color],
                                                       labels=[str(int(i)) for i in ids], show_labels=False))
        rec.log(f"world/{name}/landmarks/sigma3", rr.Ellipsoids3D(centers=pos, half_sizes=half, quaternions=quat,
                                                                  colors=[(*color, 200)], line_radii=[0.015],
                                                                  fill_mode=rr.components.FillMode.MajorWireframe))

    def on_filter_frame(self, name: str, t: float, ids, pos, cov) -> None:
        """A filter's estimates of a camera frame's landmarks (``ids``): its map as it
        stands, the landmarks of earlier frames with their latest estimates, is logged with
        :meth:`on_landmarks`."""
        known = self._maps.setdefault(name, {})
        for i, p, c in zip(np.asarray(ids).tolist(), np.asarray(pos, dtype=float), np.asarray(cov, dtype=float)):
            known[int(i)] = (p, c)
        ids = np.array(list(known), dtype=np.int64)
        self.on_landmarks(name, t, ids, np.array([v[0] for v in known.values()]).reshape(-1, 3),
                          np.array([v[1] for v in known.values()]).reshape(-1, 3, 3))

    def sim_hook(self, tick_s: float):
        """A callable for ``simulate(..., on_tick=hook)``: reads the chassis pose and mast
        angles from MuJoCo's ``data`` after tick ``k`` (at ``k * tick_s`` s) and calls
        :meth:`on_tick`; call :meth:`flush` after ``simulate`` returns."""
        from ..sim.model import ModelIds

        state: dict = {}

        def hook(k: int, d) -> None:
            if "ids" not in state:
                state["ids"] = ModelIds.of(d.model)  # the simulator's own look-up
            t = k * tick_s
            if not self._new_truth_bucket(t):
                return
            ids = state["ids"]
            self.on_tick(t, np.array(d.xpos[ids.chassis]), d.qpos[ids.mast_qpos],
                         truth_quat=np.array(d.xquat[ids.chassis]))

        return hook


def simulate_live(rec: rr.RecordingStream, scenario, progress: bool = False, filters=None):
    """Simulate ``scenario`` while logging it to ``rec`` (a viewer or a file): the scene
    first, then the rover as it drives. ``filters``: a
    :class:`~rover_testbed.slam.live_filters.LiveFilters` to run beside the simulation, its
    estimates logged as they come (each step's errors against the true pose at the step's
    time, interpolated between ticks as :func:`~rover_testbed.metrics.truth_at` does; the
    landmarks at each camera frame, as estimated now). Returns ``(run, logger)``; log the
    filters' results with :func:`log_run` afterwards (``truth_series=False``): the
    whole recording, what was streamed of it again."""
    from types import SimpleNamespace

    from ..geometry import matrix_to_euler
    from ..metrics import truth_at
    from ..sim.model import ModelIds, rover_geometry
    from ..sim.simulate import build_world, simulate

    world = build_world(scenario)
    tick_s = 1.0 / scenario.imu.rate_hz
    state: dict = {}
    truth: dict[str, list] = {"pos": [], "euler": []}  # of every tick so far, for the filters' errors

    def on_tick(k: int, d) -> None:
        if "hook" not in state:  # the rover's geometry comes from the model being simulated
            live = LiveLogger.for_scenario(rec, scenario, rover_geometry(d.model))
            live.log_scene(world.terrain, world.landmarks, world.path.points)
            state["live"], state["hook"], state["ids"] = live, live.sim_hook(tick_s), ModelIds.of(d.model)
            dt = d.model.opt.timestep  # the tick as the simulation counts it, for the Run's truth times
            state["tick"] = int(round(1.0 / (scenario.imu.rate_hz * dt))) * dt
        state["hook"](k, d)
        if filters is not None:
            body = state["ids"].chassis
            truth["pos"].append(np.array(d.xpos[body]))
            truth["euler"].append(matrix_to_euler(d.xmat[body].reshape(3, 3)))

    def truth_of_step(t: float) -> np.ndarray:
        """The true pose at ``t``, from the two ticks around it (all ticks up to t are in)."""
        tick = state["tick"]
        k = min(max(int(math.ceil(t / tick - 1e-9)), 1), len(truth["pos"]) - 1)
        ticks = SimpleNamespace(truth_t=np.arange(k - 1, k + 1) * tick, truth_pos=np.array(truth["pos"][k - 1 : k + 1]),
                                truth_euler=np.array(truth["euler"][k - 1 : k + 1]))
        return truth_at(ticks, [t])[0]

    callbacks = None if filters is None else (filters.on_step, filters.on_frame)  # the caller's, called too
    if filters is not None:
        def on_step(name, t, pose, cov, n_lm, added, wall):
            state["live"].on_estimate(name, t, pose, cov, truth_pose=truth_of_step(t), landmarks_in_state=n_lm,
                                      features_added=added, step_wall_time=wall)
            if callbacks[0] is not None:
                callbacks[0](name, t, pose, cov, n_lm, added, wall)

        def on_frame(*args):
            state["live"].on_filter_frame(*args)
            if callbacks[1] is not None:
                callbacks[1](*args)

        filters.on_step, filters.on_frame = on_step, on_frame
    try:
        run = simulate(scenario, progress=progress, on_tick=on_tick, world=world, readings=filters)
    finally:
        if filters is not None:
            filters.on_step, filters.on_frame = callbacks
    if "live" in state:
        state["live"].flush()
    return run, state.get("live")
