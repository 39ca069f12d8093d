"""Rerun recordings of a Run and its filters' Estimates, on one ``sim_time`` timeline (s).

:func:`record` makes a recording stream, points it at an ``.rrd`` file and/or a viewer, and
calls :func:`log_run`; :class:`LiveLogger` logs the same entities piece by piece while a
simulation runs. Everything here only reads Runs and Estimates (and, for the optional
camera images, the MJCF rebuilt from the Run): nothing upstream depends on it.

Entity paths (S = static, T = on ``sim_time``)::

    world                                  S  ViewCoordinates RIGHT_HAND_Z_UP
    world/terrain                          S  Mesh3D, decimated, coloured by height
    world/planned_path                     S  LineStrips3D
    world/landmarks/truth                  S  Points3D (labels = landmark ids)
    world/truth/trajectory                 S  LineStrips3D (every truth tick)
    world/truth/rover                      T  Transform3D, true pose at ``truth_rate_hz``
    world/truth/rover/{chassis,wheels}     S  Boxes3D, Cylinders3D
    world/truth/rover/mast                 T  Transform3D, platform offset d and [pan, tilt]
    world/truth/rover/mast/{stick,head}    S  LineStrips3D, Boxes3D
    world/truth/rover/mast/camera          S  Transform3D to the optical centre [0, 0, L_a]
    world/truth/rover/mast/camera/fov      S  LineStrips3D: the sensor's FOV and range limits
    world/truth/rover/mast/camera/image    S+T Pinhole + EncodedImage (camera_images=True)
    world/readings/rays                    T  LineStrips3D, camera position -> each reading
    world/readings/points                  T  Points3D, each reading's 3-D point
    world/<filter>/trajectory              S  LineStrips3D
    world/<filter>/rover                   T  Transform3D, estimated pose at every step
    world/<filter>/rover/{chassis,wheels}  S  lighter body
    world/<filter>/pose_sigma3             T  Ellipsoids3D, 3-sigma position, at every step
    world/<filter>/landmarks               T  Points3D, camera frames and the last step (see below)
    world/<filter>/landmarks/sigma3        T  Ellipsoids3D, 3-sigma, as the landmarks
    plots/position_error_m/{x,y,z}/<filter>            T  Scalars [error, +3 sigma, -3 sigma]
    plots/attitude_error_deg/{roll,pitch,yaw}/<filter> T  Scalars [error, +3 sigma, -3 sigma]
    plots/pose_nees/<filter>               T  Scalars, the pose NEES
    plots/pose_nees/chi2_95                T  Scalars [lower, upper 95 % bound], once for all filters
    status                                 T  TextLog: a filter that diverged, when and why
    plots/state_size/<filter>              T  Scalars [landmarks_in_state, features_added]
    plots/step_time_ms/<filter>            T  Scalars

At each camera frame the recording shows every landmark seen by then at its latest
recorded estimate, from the Estimates' per-frame landmark record (``seen_*``: the
landmarks read in that frame, and a submap filter's whole global map after a join), so
the map fills in as the rover discovers it and its ellipsoids shrink as it is
re-observed; a landmark not read meanwhile stays where it was last recorded, though
EKF-SLAM's correlations move it with every update. At the last step the map is the
filter's final one, the one that is scored (Estimates without the per-frame record: each
final estimate, from the frame it is first seen on).
:class:`LiveLogger` logs a filter's current estimates when it is given them.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import signal
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial.transform import Rotation

from ..camera_model import g as camera_g
from ..camera_model import mast_rotation, reading_to_point
from ..errors import InputError, ViewerStalled
from ..geometry import euler_to_matrix, euler_to_quat
from ..metrics import pose_errors, truth_at

TIMELINE = "sim_time"
APP_ID = "rover_testbed"
DEFAULT_PORT = 9876
MAX_IMAGE_FOV_DEG = 170.0  # a pinhole image of a wider view is all edge
MAX_IMAGE_SIDE = 4096  # pixels
MIN_IMAGE_SIDE = 64
VIEWER_FLUSH_TIMEOUT_S = 15.0  # longest wait for a viewer to take the data
CAMERA_ENTITY = "world/truth/rover/mast/camera"
IMAGE_ENTITY = f"{CAMERA_ENTITY}/image"

TRUTH_COLOR = (40, 200, 60)
PATH_COLOR = (170, 170, 170)
LANDMARK_COLOR = (255, 210, 0)
RAY_COLOR = (80, 220, 255)
FILTER_COLORS = ((235, 80, 40), (60, 130, 235), (200, 70, 200), (240, 150, 30), (40, 190, 180))
BOUND_ALPHA = 0.45  # 3-sigma lines: the filter's colour, faded toward grey
AXES = ("x", "y", "z")
ANGLES = ("roll", "pitch", "yaw")


def filter_color(i: int) -> tuple[int, int, int]:
    return FILTER_COLORS[i % len(FILTER_COLORS)]


def _faded(c, a=BOUND_ALPHA):
    return tuple(int(round(a * v + (1 - a) * 150)) for v in c)


def _lighter(c, a=0.5):
    return tuple(int(round(v + (255 - v) * a)) for v in c)


def _times(t) -> list:
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=float))]


def _xyzw(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def _mast_quats(mast) -> np.ndarray:
    """Quaternions [x, y, z, w] of ``mast_rotation`` = Rz(pan) Ry(tilt), (n, 2) -> (n, 4)."""
    return Rotation.from_euler("ZY", np.atleast_2d(mast)).as_quat()


def decimate_indices(t, rate_hz: float) -> np.ndarray:
    """Indices of the first sample in each ``1/rate_hz`` s bucket of ``t`` (and the last)."""
    t = np.asarray(t, dtype=float)
    if len(t) == 0:
        return np.zeros(0, dtype=int)
    _, idx = np.unique(np.floor((t - t[0]) * rate_hz + 1e-6), return_index=True)
    if idx[-1] != len(t) - 1:
        idx = np.append(idx, len(t) - 1)
    return idx


def covariance_ellipsoids(cov, n_sigma: float = 3.0):
    """Half-sizes (n, 3) and rotations as quaternions [x, y, z, w] (n, 4) of the
    ``n_sigma`` ellipsoids of covariances ``cov`` (n, 3, 3): eigen-decomposition, axes
    scaled by ``n_sigma * sqrt(eigenvalue)``; negative eigenvalues (round-off) are clipped."""
    cov = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    if len(cov) == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    flip = np.linalg.det(vecs) < 0
    vecs[flip, :, 0] *= -1.0
    half = n_sigma * np.sqrt(np.clip(vals, 0.0, None))
    return half, Rotation.from_matrix(vecs).as_quat()


def terrain_colors(z) -> np.ndarray:
    """RGB (n, 3) uint8 for heights ``z``: dark brown (low) to pale sand (high)."""
    z = np.asarray(z, dtype=float)
    span = float(z.max() - z.min()) or 1.0
    u = (z - z.min()) / span
    stops = np.array([0.0, 0.35, 0.7, 1.0])
    rgb = np.array([[70, 55, 45], [135, 105, 80], [195, 165, 120], [240, 228, 200]], dtype=float)
    return np.stack([np.interp(u, stops, rgb[:, i]) for i in range(3)], axis=-1).astype(np.uint8)


def camera_settings(run):
    """``(fov (h, v) rad, (range_min, range_max) m)`` of the Run's camera, from its
    scenario; the defaults of ``CameraConfig`` if the scenario text does not parse."""
    from ..config import CameraConfig, parse_scenario

    try:
        cam = parse_scenario(run.scenario_toml, "run scenario", check=False).camera
    except InputError:
        cam = CameraConfig()
    return (math.radians(cam.fov_deg[0]), math.radians(cam.fov_deg[1])), (cam.range_min_m, cam.range_max_m)


def camera_positions(pose, mast, geometry) -> np.ndarray:
    """Optical centre(s) in G of rover pose(s) (n, 6) with mast angles (n, 2)."""
    pose, mast = np.atleast_2d(pose), np.atleast_2d(mast)
    geom = geometry.mast
    out = np.empty((len(pose), 3))
    for i in range(len(pose)):
        m_R = mast_rotation(mast[i]) @ np.array([0.0, 0.0, geom.stick_length]) + np.asarray(geom.offset)
        out[i] = pose[i, :3] + euler_to_matrix(pose[i, 3:6]) @ m_R
    return out


# -- static geometry ---------------------------------------------------------------------

def _log_rover_body(rec, path: str, geometry, color, *, mast: bool) -> None:
    """Chassis box and wheels (and, with ``mast``, the stick and camera head) under
    ``path``. Sizes come from the Run's geometry: the chassis spans the wheelbase plus a
    wheel radius, the track less a wheel radius, and the mast platform height."""
    r, B, W = geometry.wheel_radius, geometry.track_width, geometry.wheelbase
    h = max(geometry.mast_offset[2], 0.05)
    rec.log(f"{path}/chassis", rr.Boxes3D(half_sizes=[[W / 2 + r / 2, B / 2 - r / 2, h]], colors=[color],
                                          fill_mode=rr.components.FillMode.Solid), static=True)
    wheel_z = -0.75 * r  # drawn, not simulated: axles a little below the chassis floor
    centers = [[sx * W / 2, sy * B / 2, wheel_z] for sx in (1, -1) for sy in (1, -1)]
    rec.log(f"{path}/wheels", rr.Cylinders3D(lengths=[0.75 * r] * 4, radii=[r] * 4, centers=centers,
                                             rotation_axis_angles=[rr.RotationAxisAngle(axis=[1, 0, 0], degrees=90)] * 4,
                                             colors=[(45, 45, 45)] * 4, fill_mode=rr.components.FillMode.Solid),
            static=True)
    if mast:
        L = geometry.stick_length
        rec.log(f"{path}/mast/stick", rr.LineStrips3D([[[0, 0, 0], [0, 0, L]]], radii=[0.02], colors=[(180, 180, 180)]),
                static=True)
        rec.log(f"{path}/mast/head", rr.Boxes3D(centers=[[0, 0, L]], half_sizes=[[0.05, 0.12, 0.04]],
                                                colors=[(180, 180, 180)], fill_mode=rr.components.FillMode.Solid),
                static=True)
        rec.log(f"{path}/mast/camera", rr.Transform3D(translation=[0.0, 0.0, L]), static=True)


def _fov_strips(fov, range_limits, n: int = 12) -> list[np.ndarray]:
    """Line strips (camera frame, optical centre at the origin) outlining the readings'
    region: |azimuth| <= h/2, |elevation| <= v/2, range_min <= range <= range_max."""
    (h, v), (r0, r1) = fov, range_limits
    strips = []
    for R in (r0, r1):
        if R <= 0:
            continue
        az = np.linspace(-h / 2, h / 2, n)
        el = np.linspace(-v / 2, v / 2, n)
        top = reading_to_point(np.column_stack([np.full(n, R), az, np.full(n, v / 2)]))
        bottom = reading_to_point(np.column_stack([np.full(n, R), az[::-1], np.full(n, -v / 2)]))
        left = reading_to_point(np.column_stack([np.full(n, R), np.full(n, h / 2), el]))
        right = reading_to_point(np.column_stack([np.full(n, R), np.full(n, -h / 2), el[::-1]]))
        strips.append(np.vstack([right, top[::-1], left, bottom[::-1], right[:1]]))
    for a in (-h / 2, h / 2):
        for e in (-v / 2, v / 2):
            strips.append(np.vstack([np.zeros(3), reading_to_point([r1, a, e])]))
    return strips


def _log_fov(rec, fov, range_limits) -> None:
    rec.log(f"{CAMERA_ENTITY}/fov", rr.LineStrips3D(_fov_strips(fov, range_limits), radii=[0.02],
                                                     colors=[(*RAY_COLOR, 110)]), static=True)


TERRAIN_TOLERANCE_M = 0.06  # how far the drawn ground may depart from the physics' (99.9 % of points)


def mesh_step_for(heightmap, max_step: int = 4) -> int:
    """The coarsest mesh step, up to ``max_step`` grid points, whose surface is within
    ``TERRAIN_TOLERANCE_M`` of the ground at 999 of 1000 grid points: 4 on the paper's
    gentle terrain, 2 on ``rough``, 3 on ``craters``, so wheels neither float nor sink."""
    for step in range(max_step, 1, -1):
        if heightmap.decimation_error(step, 99.9) <= TERRAIN_TOLERANCE_M:
            return step
    return 1


def log_terrain(rec, heightmap, step: int | None = None) -> int:
    """The terrain surface (every ``step``-th grid point; by default :func:`mesh_step_for`)
    as a static Mesh3D; returns the number of triangles."""
    mesh = heightmap.to_trimesh(step=mesh_step_for(heightmap) if step is None else max(1, int(step)))
    rec.log("world/terrain", rr.Mesh3D(vertex_positions=mesh.vertices.astype(np.float32),
                                       triangle_indices=mesh.faces.astype(np.uint32),
                                       vertex_normals=mesh.vertex_normals.astype(np.float32),
                                       vertex_colors=terrain_colors(mesh.vertices[:, 2])), static=True)
    return int(len(mesh.faces))


def _heightmap(run):
    from ..terrain import Heightmap

    return Heightmap(np.asarray(run.terrain_heights, dtype=float), tuple(run.terrain_origin), float(run.terrain_resolution))


# -- the whole Run ------------------------------------------------------------------------

def make_blueprint(camera_images: bool = False) -> rrb.Blueprint:
    """3-D view on the left; on the right the position / attitude errors with their
    3-sigma bounds (one plot per axis, every filter), and NEES, state size and step time."""
    pos = rrb.Vertical(*[rrb.TimeSeriesView(origin=f"plots/position_error_m/{a}", name=f"{a} error (m), ±3σ")
                         for a in AXES], name="position error")
    att = rrb.Vertical(*[rrb.TimeSeriesView(origin=f"plots/attitude_error_deg/{a}", name=f"{a} error (deg), ±3σ")
                         for a in ANGLES], name="attitude error")
    nees = rrb.TimeSeriesView(origin="plots/pose_nees", name="pose NEES (6 dof) and 95% bounds")
    state = rrb.TimeSeriesView(origin="plots/state_size", name="landmarks in state / features added")
    cost = rrb.TimeSeriesView(origin="plots/step_time_ms", name="wall time per step (ms)")
    status = rrb.TextLogView(origin=STATUS_ENTITY, name="filter status")
    lower = [nees, state, cost, status]
    if camera_images:
        lower.insert(0, rrb.Spatial2DView(origin=IMAGE_ENTITY, name="mast camera"))
    view3d = rrb.Spatial3DView(origin="world", name="world (truth green, filters coloured)")
    return rrb.Blueprint(
        rrb.Horizontal(
            view3d,
            rrb.Vertical(rrb.Tabs(pos, att, active_tab=0), rrb.Tabs(*lower, active_tab=0), row_shares=[3, 2]),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def check_filter_names(estimates) -> None:
    """InputError unless each of ``estimates`` names its own filter, with a name that can
    name an entity (``world/<name>/...``)."""
    names = [e.filter_name for e in estimates]
    if len(set(names)) != len(names):
        raise InputError(f"estimates: filter names {names} repeat; each filter may appear once in a recording")
    from ..slam.external import RESERVED_NAMES

    for n in names:
        if not n or "/" in n:
            raise InputError(f"estimates: filter name '{n}' can't name an entity; use letters, digits, '_' or '-'")
        if n in RESERVED_NAMES:
            raise InputError(f"estimates: filter name '{n}' names part of the recording ({', '.join(sorted(RESERVED_NAMES))}); "
                             "rerun the filter under another name")


def log_run(rec: rr.RecordingStream, run, estimates=(), *, mesh_step: int | None = None,
            camera_images: "bool | CameraImages" = False, truth_rate_hz: float = 5.0, image_height: int = 320,
            truth_series: bool = True) -> dict:
    """Log ``run`` and each of ``estimates`` (a list of :class:`Estimates`) to ``rec``.

    Time-indexed data goes in with ``send_columns`` (one call per entity). Returns counts
    of what was logged (for tests and benchmarks). ``camera_images``: True renders the
    mast camera at every camera frame (needs EGL; InputError if it is missing, before
    anything is logged), or the :class:`CameraImages` rendered already.
    ``truth_series``: False where :func:`simulate_live` streamed the true pose already.
    """
    estimates = list(estimates)
    check_filter_names(estimates)
    counts: dict = {}
    images = camera_images if isinstance(camera_images, CameraImages) else (
        render_camera_images(run, image_height) if camera_images else None)
    fov, range_limits = camera_settings(run)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # static scene
    hm = _heightmap(run)
    counts["terrain_triangles"] = log_terrain(rec, hm, mesh_step)
    path = np.asarray(run.path, dtype=float)
    if len(path) >= 2:
        pz = hm.height_at(path[:, 0], path[:, 1]) + 0.05
        rec.log("world/planned_path", rr.LineStrips3D([np.column_stack([path, pz])], radii=[0.04], colors=[PATH_COLOR]),
                static=True)
    rec.log("world/landmarks/truth", rr.Points3D(run.landmarks, radii=[0.25], colors=[LANDMARK_COLOR],
                                                 labels=[str(i) for i in range(len(run.landmarks))], show_labels=False),
            static=True)
    rec.log("world/truth/trajectory", rr.LineStrips3D([run.truth_pos], radii=[0.05], colors=[TRUTH_COLOR]), static=True)
    _log_rover_body(rec, "world/truth/rover", run.geometry, TRUTH_COLOR, mast=True)
    _log_fov(rec, fov, range_limits)

    # true pose and mast at truth_rate_hz
    idx = decimate_indices(run.truth_t, truth_rate_hz) if truth_series else np.zeros(0, dtype=int)
    if len(idx):
        t = run.truth_t[idx]
        rec.send_columns("world/truth/rover", _times(t),
                         rr.Transform3D.columns(translation=run.truth_pos[idx], quaternion=_xyzw(run.truth_quat[idx])))
        rec.send_columns("world/truth/rover/mast", _times(t),
                         rr.Transform3D.columns(translation=np.tile(np.asarray(run.geometry.mast_offset, float),
                                                                    (len(idx), 1)),
                                                quaternion=_mast_quats(run.truth_mast[idx])))
    counts["truth_transforms"] = len(idx)

    # camera readings as rays from the true camera position
    counts["frames"] = _log_readings(rec, run)

    # per-filter 3-D entities and plots
    first_seen = landmark_first_seen(run)
    for i, est in enumerate(estimates):
        _log_estimate(rec, run, est, filter_color(i), first_seen, series_width(i))
    counts["filters"] = len(estimates)
    _log_nees_bounds(rec, estimates)
    counts["diverged"] = _log_divergences(rec, estimates)

    if images is not None:
        counts["images"] = log_camera_images(rec, run, images=images)
    return counts


NEES_BOUNDS_ENTITY = "plots/pose_nees/chi2_95"
STATUS_ENTITY = "status"


def _log_nees_bounds(rec, estimates) -> None:
    """The pose NEES's chi-square 95 % bounds, once for every filter (they share them), as
    two flat lines over the filters' time span."""
    from ..metrics import nees_bounds

    spans = [(e.t[0], e.t[-1]) for e in estimates if len(e.t)]
    if not spans:
        return
    t = np.array([min(a for a, _ in spans), max(b for _, b in spans)])
    lo, hi = nees_bounds(6)
    rec.send_columns(NEES_BOUNDS_ENTITY, _times(t), rr.Scalars.columns(scalars=np.array([[lo, hi], [lo, hi]])))
    rec.log(NEES_BOUNDS_ENTITY, rr.SeriesLines(colors=[(128, 128, 128), (128, 128, 128)], widths=[1.0, 1.0],
                                                names=["lower 95% (χ²(6))", "upper 95% (χ²(6))"]), static=True)


def _log_divergences(rec, estimates) -> int:
    """A line in the recording's log (``status``) at the last step of each filter that
    diverged, with its message, so that a frozen estimate is not taken for a still one;
    returns how many."""
    gone = [e for e in estimates if e.diverged]
    for e in gone:
        at = float(e.t[-1]) if len(e.t) else 0.0
        rec.set_time(TIMELINE, duration=at)
        rec.log(STATUS_ENTITY, rr.TextLog(f"{e.filter_name} diverged at {at:.1f} s and stopped there: {e.message}",
                                          level=rr.TextLogLevel.ERROR))
    if gone:
        rec.reset_time()
    return len(gone)


def landmark_first_seen(run) -> np.ndarray:
    """Time (s) each landmark was first read by the camera; ``inf`` if never."""
    first = np.full(len(run.landmarks), np.inf)
    if len(run.cam_landmark):
        np.minimum.at(first, np.asarray(run.cam_landmark, dtype=int), np.asarray(run.cam_t)[np.asarray(run.cam_frame, dtype=int)])
    return first


def _log_readings(rec, run) -> int:
    F = len(run.cam_t)
    if F == 0:
        return 0
    pose = truth_at(run, run.cam_t)
    mast = np.column_stack([np.interp(run.cam_t, run.truth_t, run.truth_mast[:, j]) for j in range(2)])
    cam = camera_positions(pose, mast, run.geometry)
    frame = np.asarray(run.cam_frame, dtype=int)
    order = np.argsort(frame, kind="stable")
    frame = frame[order]
    z = np.asarray(run.cam_z, dtype=float)[order]
    ends = np.empty((len(z), 3))
    for k in np.unique(frame):
        sel = frame == k
        ends[sel] = camera_g(z[sel], pose[k], mast[k], run.geometry.mast)
    lengths = np.bincount(frame, minlength=F)
    strips = np.stack([cam[frame], ends], axis=1)
    rec.send_columns("world/readings/rays", _times(run.cam_t),
                     rr.LineStrips3D.columns(strips=strips).partition(lengths))
    rec.send_columns("world/readings/points", _times(run.cam_t), rr.Points3D.columns(positions=ends).partition(lengths))
    rec.log("world/readings/rays", rr.LineStrips3D.from_fields(radii=[0.015], colors=[(*RAY_COLOR, 160)]), static=True)
    rec.log("world/readings/points", rr.Points3D.from_fields(radii=[0.12], colors=[RAY_COLOR]), static=True)
    return F


def map_over_time(run, est, first_seen):
    """The landmark map a filter's recording shows: ``(times (M,), ids, pos, cov, rows,
    counts)``, map m (at ``times[m]``) being the ``counts[m]`` records ``rows`` after
    ``sum(counts[:m])`` into the per-record ``ids`` (N,), ``pos`` (N, 3), ``cov`` (N, 3, 3).
    At each camera frame up to the filter's last step, each landmark seen by then at its
    latest estimate in the Estimates' per-frame record (without one: its final estimate,
    from the frame it is first seen on; ``first_seen``: time per landmark id); at the last
    step the final map, the one that is scored (in place of the last frame's, at the same
    time)."""
    frames = np.asarray(run.cam_t, dtype=float)
    frames = frames[frames <= est.t[-1] + 1e-9] if len(est.t) else frames[:0]
    ids, pos, cov, rows, counts = _map_at_frames(est, frames, first_seen)
    times = frames
    final = np.asarray(est.landmark_ids, dtype=int)
    if len(final) and len(frames):
        if est.t[-1] <= frames[-1] + 1e-9:  # the last frame is the last step: the final map is its map
            rows, counts, times = rows[:len(rows) - counts[-1]], counts[:-1], times[:-1]
        rows = np.r_[rows, len(ids) + np.arange(len(final))]
        ids, pos = np.r_[ids, final], np.r_[pos, est.landmark_pos]
        cov = np.r_[cov, np.asarray(est.landmark_cov, dtype=float).reshape(-1, 3, 3)]
        counts, times = np.r_[counts, len(final)], np.r_[times, est.t[-1]]
    return times, ids, pos, cov, rows, counts


def _map_at_frames(est, frames, first_seen):
    """:func:`map_over_time`'s maps at the camera frames ``frames`` (times), before the
    final map: ``(ids, pos, cov, rows, counts)``."""
    if len(est.seen_frame):
        ids, pos, cov = est.seen_landmark, est.seen_pos, est.seen_cov
        latest, rows, counts, k = {}, [], np.zeros(len(frames), dtype=np.int64), 0
        for f in range(len(frames)):
            while k < len(ids) and est.seen_frame[k] <= f:
                latest[int(ids[k])] = k
                k += 1
            rows.extend(latest.values())
            counts[f] = len(latest)
        rows = np.asarray(rows, dtype=np.int64)
    else:
        ids = np.asarray(est.landmark_ids, dtype=int)
        order = np.argsort(first_seen[ids], kind="stable")
        ids, pos, cov = ids[order], np.asarray(est.landmark_pos)[order], np.asarray(est.landmark_cov)[order]
        counts = np.searchsorted(first_seen[ids], frames + 1e-9, side="right")  # landmarks seen by each frame
        rows = np.concatenate([np.arange(m) for m in counts]) if counts.sum() else np.zeros(0, dtype=np.int64)
    return (np.asarray(ids, dtype=int), np.asarray(pos, dtype=float).reshape(-1, 3),
            np.asarray(cov, dtype=float).reshape(-1, 3, 3), rows, counts)


def _log_estimate(rec, run, est, color, first_seen, width: float = 1.5) -> None:
    name = est.filter_name
    base = f"world/{name}"
    K = len(est.t)
    light = _lighter(color)
    _log_rover_body(rec, f"{base}/rover", run.geometry, (*light, 170), mast=False)
    if K == 0:
        return
    rec.log(f"{base}/trajectory", rr.LineStrips3D([est.pose[:, :3]], radii=[0.04], colors=[color]), static=True)
    # the first estimate also from the Run's start (a filter's first step ends a period in):
    # before it the body would sit at the world origin
    lead = int(len(run.truth_t) > 0 and est.t[0] > run.truth_t[0])
    t = np.r_[run.truth_t[:1], est.t] if lead else est.t
    pose = np.r_[est.pose[:1], est.pose] if lead else est.pose
    rec.send_columns(f"{base}/rover", _times(t),
                     rr.Transform3D.columns(translation=pose[:, :3], quaternion=_xyzw(euler_to_quat(pose[:, 3:6]))))

    # the position 3-sigma ellipsoid with the body, at every step
    cov = np.r_[est.pose_cov[:1], est.pose_cov] if lead else est.pose_cov
    half, quat = covariance_ellipsoids(cov[:, :3, :3])
    rec.send_columns(f"{base}/pose_sigma3", _times(t),
                     rr.Ellipsoids3D.columns(centers=pose[:, :3], half_sizes=half, quaternions=quat))
    rec.log(f"{base}/pose_sigma3", rr.Ellipsoids3D.from_fields(colors=[color], line_radii=[0.02],
                                                                 fill_mode=rr.components.FillMode.MajorWireframe),
            static=True)
    # the landmark map at camera frames, and at the last step the filter's final map
    times, ids, pos, cov, rows, n = map_over_time(run, est, first_seen)
    if len(rows):
        half, quat = covariance_ellipsoids(cov)
        rec.send_columns(f"{base}/landmarks", _times(times),
                         rr.Points3D.columns(positions=pos[rows], labels=[str(j) for j in ids[rows]]).partition(n))
        rec.send_columns(f"{base}/landmarks/sigma3", _times(times),
                         rr.Ellipsoids3D.columns(centers=pos[rows], half_sizes=half[rows],
                                                 quaternions=quat[rows]).partition(n))
        rec.log(f"{base}/landmarks", rr.Points3D.from_fields(radii=[0.15], colors=[color], show_labels=False),
                static=True)
        rec.log(f"{base}/landmarks/sigma3",
                rr.Ellipsoids3D.from_fields(colors=[(*color, 200)], line_radii=[0.015],
                                            fill_mode=rr.components.FillMode.MajorWireframe), static=True)
    log_error_series(rec, run, est, color, width)


def series_width(i: int) -> float:
    """Line width of the ``i``-th filter's plots: wider under narrower, so that filters whose
    curves coincide (the submap and body-fixed filters often do) both show, as in the figures."""
    return 1.5 * (1.0 + 0.6 * max(0, 2 - i))


def log_error_series(rec, run, est, color, width: float = 1.5) -> None:
    """Per-step error plots of one filter (see the module doc for the entities)."""
    name = est.filter_name
    t = est.t
    if len(t) == 0:
        return
    pe = pose_errors(run, est)
    faded = _faded(color)
    err, s3 = pe.error.copy(), pe.sigma3.copy()
    err[:, 3:] = np.degrees(err[:, 3:])
    s3[:, 3:] = np.degrees(s3[:, 3:])
    for j, (group, axis) in enumerate([("position_error_m", a) for a in AXES] + [("attitude_error_deg", a) for a in ANGLES]):
        path = f"plots/{group}/{axis}/{name}"
        rec.send_columns(path, _times(t), rr.Scalars.columns(scalars=np.column_stack([err[:, j], s3[:, j], -s3[:, j]])))
        rec.log(path, rr.SeriesLines(colors=[color, faded, faded], widths=[width, 1.0, 1.0],
                                     names=[f"{name}", f"{name} +3σ", f"{name} −3σ"]), static=True)
    nees = np.where(np.isfinite(pe.nees), pe.nees, np.nan)
    rec.send_columns(f"plots/pose_nees/{name}", _times(t), rr.Scalars.columns(scalars=nees))
    rec.log(f"plots/pose_nees/{name}", rr.SeriesLines(colors=[color], widths=[width], names=[f"{name} NEES"]),
            static=True)
    rec.send_columns(f"plots/state_size/{name}", _times(t),
                     rr.Scalars.columns(scalars=np.column_stack([est.landmarks_in_state, est.features_added]).astype(float)))
    rec.log(f"plots/state_size/{name}", rr.SeriesLines(colors=[color, faded], widths=[width, width],
                                                       names=[f"{name} landmarks in state", f"{name} features added"]),
            static=True)
    rec.send_columns(f"plots/step_time_ms/{name}", _times(t), rr.Scalars.columns(scalars=1e3 * np.asarray(est.step_wall_time)))
    rec.log(f"plots/step_time_ms/{name}", rr.SeriesLines(colors=[color], names=[f"{name} step time"]), static=True)


# -- mast camera images (optional) ----------------------------------------------------------

def image_size(height: int, aspect: float) -> tuple[int, int]:
    """``(width, height)`` in pixels of an image ``height`` high with width / height
    ``aspect``, scaled so that neither side exceeds ``MAX_IMAGE_SIDE`` nor falls below
    ``MIN_IMAGE_SIDE`` (a very wide or very tall view keeps its shape)."""
    width = height * aspect
    scale = min(1.0, MAX_IMAGE_SIDE / max(width, height))
    scale = max(scale, MIN_IMAGE_SIDE / min(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


class MastCameraRenderer:
    """Renders the model's ``mast_camera`` from a Run's truth with ``mujoco.Renderer`` on
    EGL (headless), with the field of view of the Run's stereo camera: the vertical one
    as the camera's ``fovy``, the horizontal one by the image's width. The model is rebuilt
    from the Run's terrain (rocks, if the scenario had them, are not in the Run and are not
    drawn)."""

    def __init__(self, run, height: int = 320):
        import mujoco

        from ..sim.model import ModelIds, build_model

        self._mujoco = mujoco
        self.model = build_model(_heightmap(run))
        self.data = mujoco.MjData(self.model)
        ids = ModelIds.of(self.model)
        root = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "root")
        self._root = int(self.model.jnt_qposadr[root])
        self._wheels, self._mast = ids.wheel_qpos, ids.mast_qpos
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "mast_camera")
        if cam < 0:
            raise InputError("models/rover.xml: no camera named 'mast_camera'; the mast camera images need it")
        (fov_h, fov_v), _ = camera_settings(run)
        if not (fov_h < math.radians(MAX_IMAGE_FOV_DEG) and fov_v < math.radians(MAX_IMAGE_FOV_DEG)):
            raise InputError(f"camera images: a field of view of {math.degrees(fov_h):g} x {math.degrees(fov_v):g} deg "
                             f"cannot be rendered as one pinhole image; it needs both below {MAX_IMAGE_FOV_DEG:g} deg "
                             "(or leave camera images off)")
        self.model.cam_fovy[cam] = math.degrees(fov_v)
        self.fovy = fov_v
        self.width, self.height = image_size(int(height), math.tan(fov_h / 2) / math.tan(fov_v / 2))
        glob = self.model.vis.global_  # the offscreen buffer must hold the image
        glob.offwidth, glob.offheight = max(glob.offwidth, self.width), max(glob.offheight, self.height)
        self.renderer = _egl_renderer(self.model, self.height, self.width)
        self.run = run

    def render(self, t: float) -> np.ndarray:
        """RGB image (H, W, 3) uint8 of the true state at time ``t`` (s)."""
        run, d, m = self.run, self.data, self.model
        k = int(np.clip(np.searchsorted(run.truth_t, t - 1e-9), 0, len(run.truth_t) - 1))
        d.qpos[self._root:self._root + 3] = run.truth_pos[k]
        d.qpos[self._root + 3:self._root + 7] = run.truth_quat[k]
        d.qpos[self._wheels] = run.truth_wheel_angles[k]
        d.qpos[self._mast] = run.truth_mast[k]
        self._mujoco.mj_forward(m, d)
        self.renderer.update_scene(d, camera="mast_camera")
        self._add_landmarks(run.truth_pos[k])
        return self.renderer.render().copy()

    def _add_landmarks(self, centre, radius: float = 0.15, within: float = 40.0) -> None:
        """Draw the true landmarks near the rover as yellow spheres (the Run holds their
        positions, not the rock meshes)."""
        mj, scene = self._mujoco, self.renderer.scene
        near = self.run.landmarks[np.linalg.norm(self.run.landmarks[:, :2] - centre[:2], axis=1) <= within]
        size, eye, rgba = np.array([radius, 0, 0]), np.eye(3).ravel(), np.array([1.0, 0.82, 0.0, 1.0], np.float32)
        for p in near:
            if scene.ngeom >= scene.maxgeom:
                break
            mj.mjv_initGeom(scene.geoms[scene.ngeom], mj.mjtGeom.mjGEOM_SPHERE, size, p, eye, rgba)
            scene.ngeom += 1

    def close(self) -> None:
        """Free the GL context (again: nothing)."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def _egl_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` on an EGL context. MuJoCo picks its GL backend from
    ``MUJOCO_GL`` when it is first imported; if that was not ``egl``, the EGL context class
    is put in place for the construction of this one renderer."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    hint = "mast camera images need headless OpenGL (EGL): install libegl1 / a GPU driver, run with MUJOCO_GL=egl, or leave camera images off"
    try:
        import mujoco

        try:
            from mujoco.rendering.classic import gl_context  # where mujoco.Renderer takes it from (4.x, late 3.x)
        except ImportError:
            from mujoco import gl_context  # earlier 3.x (3.3)

        egl_cls = getattr(gl_context, "GLContext", None)
        if egl_cls is None or egl_cls.__module__.split(".")[1:2] != ["egl"]:
            from mujoco.egl import GLContext as egl_cls  # noqa: N813
        saved = getattr(gl_context, "GLContext", None)
        gl_context.GLContext = egl_cls
        try:
            renderer = mujoco.Renderer(model, height, width)
        finally:
            gl_context.GLContext = saved
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001  (ImportError, RuntimeError, mujoco.FatalError, EGL errors)
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{hint} ({type(exc).__name__}: {msg})") from None
    return renderer


@dataclass
class CameraImages:
    """The mast camera's view at every camera frame of a Run, as JPEG, with its pinhole:
    vertical field of view ``fovy`` (rad) and the image's ``width`` x ``height`` (pixels)."""

    fovy: float
    width: int
    height: int
    jpegs: list


def render_camera_images(run, image_height: int = 320, quality: int = 85, renderer=None,
                         progress: bool = False) -> CameraImages:
    """Render the mast camera at every camera frame (with ``renderer``, a
    :class:`MastCameraRenderer`, or a new one ``image_height`` pixels high, as wide as the
    camera's field of view makes it; closed after). ``progress``: a bar over the frames on
    a terminal (rendering takes most of a second a frame without a GPU)."""
    from PIL import Image

    from ..progress import progress_bar

    r = renderer if renderer is not None else MastCameraRenderer(run, image_height)
    bar = progress_bar(progress, len(run.cam_t), "camera images", "frame")
    try:
        jpegs = []
        for t in run.cam_t:
            buf = io.BytesIO()
            Image.fromarray(r.render(float(t))).save(buf, format="JPEG", quality=quality)
            jpegs.append(buf.getvalue())
            if bar is not None:
                bar.update(1)
        return CameraImages(r.fovy, r.width, r.height, jpegs)
    finally:
        if bar is not None:
            bar.close()
        r.close()


def log_camera_images(rec, run, image_height: int = 320, quality: int = 85, renderer=None,
                      images: CameraImages | None = None) -> int:
    """Log the mast camera's images (``images``, or rendered now as
    :func:`render_camera_images` does) with their pinhole; returns the count."""
    if images is None:
        images = render_camera_images(run, image_height, quality, renderer)
    W, H = images.width, images.height
    # in pixels: given fov_y and aspect_ratio, rr.Pinhole sets its resolution to [aspect, 1]
    rec.log(IMAGE_ENTITY, rr.Pinhole(width=W, height=H, focal_length=0.5 * H / math.tan(0.5 * images.fovy),
                                     camera_xyz=rr.ViewCoordinates.FLU, image_plane_distance=1.0), static=True)
    for t, jpeg in zip(run.cam_t, images.jpegs):
        rec.set_time(TIMELINE, duration=float(t))
        rec.log(IMAGE_ENTITY, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
    return len(images.jpegs)


# -- sinks: file, viewer ------------------------------------------------------------------------

def _probe(host: str, port: int, timeout: float) -> OSError | None:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return exc


def viewer_url(connect_url: str, timeout: float = 1.0) -> str:
    """Check that a Rerun viewer listens at ``connect_url`` (``rerun+http://host:port/proxy``,
    or ``host:port``); returns the gRPC URL. InputError (one line) if none answers within
    ``timeout`` s."""
    url = connect_url.strip()
    if "://" not in url:
        url = f"rerun+http://{url}"
    try:
        u = urlparse(url)
        host, port = u.hostname, u.port or DEFAULT_PORT
    except ValueError as exc:
        raise InputError(f"--connect {connect_url}: not a viewer URL ({exc}); use rerun+http://HOST:PORT/proxy") from None
    if u.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not host:
        raise InputError(f"--connect {connect_url}: not a viewer URL; use rerun+http://HOST:PORT/proxy")
    err = _probe(host, port, timeout)
    if err is not None:
        raise InputError(f"--connect {connect_url}: no Rerun viewer answers at {host}:{port} ({err.strerror or err}); "
                         "start one with `rerun`, or save a recording with --rrd FILE")
    scheme = "rerun+https" if u.scheme in ("rerun+https", "https") else "rerun+http"
    netloc = f"[{host}]" if ":" in host else host  # an IPv6 address
    return f"{scheme}://{netloc}:{port}{u.path or '/proxy'}"


def viewer_executable() -> str | None:
    """The ``rerun`` viewer binary: on PATH or beside this Python (a venv's bin/)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(beside) if beside.is_file() else None


def spawn_viewer(port: int = DEFAULT_PORT, timeout: float = 10.0) -> str:
    """Start a Rerun viewer (or find one already on ``port``) and return its gRPC URL.

    Fails fast with InputError, and never hangs, when there is no viewer binary, no
    display, or the viewer does not listen within ``timeout`` s.
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _probe("127.0.0.1", port, 0.5) is None:
        return url  # a viewer already listens there
    exe = viewer_executable()
    if exe is None:
        raise InputError("--spawn: the Rerun viewer `rerun` is not on PATH; `pip install rerun-sdk` provides it, "
                         "or save a recording with --rrd FILE")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError("--spawn: no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are unset); "
                         "save a recording with --rrd FILE and open it elsewhere, or --connect to a running viewer")
    proc = subprocess.Popen([exe, "--port", str(port)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, env={**os.environ, "RERUN_APP_ONLY": "true"})
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise InputError(f"--spawn: the Rerun viewer exited at once (status {proc.returncode}); "
                             "save a recording with --rrd FILE instead")
        if _probe("127.0.0.1", port, 0.3) is None:
            return url
        time.sleep(0.2)
    with contextlib.suppress(ProcessLookupError):  # gone meanwhile
        os.killpg(proc.pid, signal.SIGTERM)  # its session: `rerun` may be a script that started the binary
    raise InputError(f"--spawn: the Rerun viewer did not listen on port {port} within {timeout:.0f} s; "
                     "save a recording with --rrd FILE instead")


# the recordings with a viewer's gRPC sink not yet closed, held here: freeing one waits for its viewer
_viewer_streams: list = []


def check_one_viewer(spawn: bool, connect_url: str | None) -> None:
    """InputError if both ``--spawn`` and ``--connect`` are given."""
    if spawn and connect_url is not None:
        raise InputError("--spawn and --connect both name a viewer; choose one")


def open_viewer_stream(rec: rr.RecordingStream, url: str, blueprint) -> None:
    """Send ``rec`` to the viewer at ``url`` (from :func:`viewer_url` or
    :func:`spawn_viewer`), counted open until :func:`flush_to_viewer` closes it."""
    try:
        sink = rr.GrpcSink(url)
    except RuntimeError as exc:  # an endpoint rerun cannot parse
        raise InputError(f"viewer at {url}: {_first_line(exc)}; use rerun+http://HOST:PORT/proxy") from None
    _viewer_streams.append(rec)
    rec.set_sinks(sink, default_blueprint=blueprint)


def viewer_stream_open() -> bool:
    """Whether a viewer's stream is open: rerun-sdk waits for that viewer when the stream
    is freed and at exit, so a program leaving on an error should end with ``os._exit``."""
    return bool(_viewer_streams)


def new_recording(recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream with only the ``sim_time`` timeline (no log_time / log_tick)."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def record(run, estimates=(), rrd_path=None, spawn: bool = False, connect_url: str | None = None, *,
           mesh_step: int | None = None, camera_images: bool = False, port: int = DEFAULT_PORT,
           progress: bool = False) -> Path | None:
    """Log ``run`` and ``estimates`` to an ``.rrd`` file (written atomically), a spawned
    viewer and/or a running viewer at ``connect_url``; returns the file's path (or None).

    A viewer that is not there raises InputError before anything is logged. The file is
    written first, from a stream of its own; then the viewer's stream is logged, and a
    viewer that takes the connection but not the data raises
    :class:`~..errors.ViewerStalled` after ``VIEWER_FLUSH_TIMEOUT_S`` (its stream left
    open: rerun-sdk would wait for it on close and at exit, so a program should end
    without Python's shutdown, as the command line does with ``os._exit``). ``progress``:
    a bar over the camera images being rendered, on a terminal.
    """
    if rrd_path is None and not spawn and connect_url is None:
        raise InputError("recording: give an .rrd path, spawn=True or a connect URL; there is nowhere to send it")
    check_one_viewer(spawn, connect_url)
    from ..slam.estimates import check_matches_run

    estimates = list(estimates)
    for e in estimates:
        check_matches_run(e, run, f"recording: Estimates of '{e.filter_name}'")
    check_filter_names(estimates)  # before any stream opens (rerun warns of a stream dropped unread)
    renderer = MastCameraRenderer(run) if camera_images else None  # no EGL: said at once
    try:
        url = spawn_viewer(port) if spawn else viewer_url(connect_url) if connect_url is not None else None
        images = render_camera_images(run, renderer=renderer, progress=progress) if camera_images else None  # once
    finally:
        if renderer is not None:
            renderer.close()
    blueprint = make_blueprint(camera_images)
    from ..atomic import atomic_path

    saved = None
    if rrd_path is not None:  # the file first, in a stream of its own: a stalled viewer cannot hold it up
        rec = new_recording()
        stream = rr.binary_stream(rec)  # encoded in memory, written here: a full disk is an OSError
        rec.send_blueprint(blueprint, make_active=True, make_default=True)
        log_run(rec, run, estimates, mesh_step=mesh_step, camera_images=images or False)
        try:
            data = stream.read(flush=True, flush_timeout_sec=600.0) or b""
        except RuntimeError as exc:
            raise InputError(f"{rrd_path}: encoding the recording failed ({_first_line(exc)})") from None
        rec.disconnect()
        with atomic_path(rrd_path, suffix=".rrd") as tmp:
            tmp.write_bytes(data)
        saved = Path(rrd_path)
    if url is not None:
        rec = new_recording()
        open_viewer_stream(rec, url, blueprint)
        log_run(rec, run, estimates, mesh_step=mesh_step, camera_images=images or False)
        flush_to_viewer(rec, url, saved)
    return saved


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def flush_to_viewer(rec: rr.RecordingStream, url: str, saved=None) -> None:
    """Send what ``rec`` holds to the viewer at ``url`` and close the stream, waiting at most
    ``VIEWER_FLUSH_TIMEOUT_S`` for each. A viewer that does not take the data raises
    :class:`~..errors.ViewerStalled` and the stream is left open (closing it would wait for
    the viewer without end); ``saved``: the .rrd file already written, for the message.
    The sending runs aside, so that Ctrl-C and SIGTERM reach the caller meanwhile."""
    import threading

    kept = f"; the recording was saved to {saved}" if saved else "; save a recording with --rrd FILE instead"
    failed: list = []

    def send() -> None:
        try:
            rec.flush(timeout_sec=VIEWER_FLUSH_TIMEOUT_S)
        except RuntimeError as exc:  # a gRPC sink that broke or timed out
            failed.append(exc)
            return
        rec.disconnect()  # the flush can return once the data is in the socket; this waits for the viewer

    sender = threading.Thread(target=send, name="rerun-flush", daemon=True)
    sender.start()
    sender.join(2 * VIEWER_FLUSH_TIMEOUT_S)
    if failed:
        raise ViewerStalled(f"viewer at {url}: streaming failed ({_first_line(failed[0])}){kept}")
    if sender.is_alive():
        raise ViewerStalled(f"viewer at {url}: it took the connection but does not answer{kept}")
    _viewer_streams[:] = [r for r in _viewer_streams if r is not rec]


# -- live streaming -----------------------------------------------------------------------------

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
        _log_rover_body(rec, "world/truth/rover", geometry, TRUTH_COLOR, mast=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        _log_fov(rec, fov, range_limits)

    @classmethod
    def for_scenario(cls, rec, scenario, geometry, **kw) -> "LiveLogger":
        c = scenario.camera
        return cls(rec, geometry, fov=(math.radians(c.fov_deg[0]), math.radians(c.fov_deg[1])),
                   range_limits=(c.range_min_m, c.range_max_m), **kw)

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
            _log_rover_body(self.rec, f"world/{name}/rover", self.geometry, (*_lighter(self._colors[name]), 170), mast=False)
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
        b["quat"].append(_xyzw(truth_quat) if truth_quat is not None else _xyzw(euler_to_quat(pose[3:6])))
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
        self.rec.send_columns("world/truth/rover", _times(t),
                              rr.Transform3D.columns(translation=np.array(b["pos"]), quaternion=np.array(b["quat"])))
        mast = np.array(b["mast"])
        ok = np.all(np.isfinite(mast), axis=1)
        if ok.any():
            self.rec.send_columns("world/truth/rover/mast", _times(t[ok]),
                                  rr.Transform3D.columns(translation=np.tile(np.asarray(self.geometry.mast_offset, float), (int(ok.sum()), 1)),
                                                         quaternion=_mast_quats(mast[ok])))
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
        faded = _faded(color)
        rec.set_time(TIMELINE, duration=float(t))
        pose = np.asarray(pose, dtype=float)
        rec.log(f"world/{name}/rover", rr.Transform3D(translation=pose[:3], quaternion=_xyzw(euler_to_quat(pose[3:6]))))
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

    def sim_hook(self, tick_s: float):
        """A callable for ``simulate(..., on_tick=hook)``: reads the chassis pose and mast
        angles from MuJoCo's ``data`` after tick ``k`` (at ``k * tick_s`` s) and calls
        :meth:`on_tick`; call :meth:`flush` after ``simulate`` returns."""
        import mujoco

        state: dict = {}

        def hook(k: int, d) -> None:
            if "chassis" not in state:
                m = d.model
                state["chassis"] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "chassis")
                state["mast"] = [int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)])
                                 for j in ("mast_pan", "mast_tilt")]
            t = k * tick_s
            if not self._new_truth_bucket(t):
                return
            b = state["chassis"]
            self.on_tick(t, np.array(d.xpos[b]), d.qpos[state["mast"]], truth_quat=np.array(d.xquat[b]))

        return hook


def simulate_live(rec: rr.RecordingStream, scenario, progress: bool = False):
    """Simulate ``scenario`` while logging it to ``rec`` (a viewer or a file): the scene
    first, then the rover as it drives. Returns ``(run, logger)``; log the filters'
    results with :func:`log_run` afterwards."""
    from ..sim.model import rover_geometry
    from ..sim.simulate import build_world, simulate

    world = build_world(scenario)
    state: dict = {}

    def on_tick(k: int, d) -> None:
        if "hook" not in state:  # the rover's geometry comes from the model being simulated
            live = LiveLogger.for_scenario(rec, scenario, rover_geometry(d.model))
            live.log_scene(world.terrain, world.landmarks, world.path.points)
            state["live"], state["hook"] = live, live.sim_hook(1.0 / scenario.imu.rate_hz)
        state["hook"](k, d)

    run = simulate(scenario, progress=progress, on_tick=on_tick, world=world)
    if "live" in state:
        state["live"].flush()
    return run, state.get("live")
