"""Rerun recordings of a Run and its filters' Estimates, on one ``sim_time`` timeline (s).

:func:`record` makes a recording stream, points it at an ``.rrd`` file and/or a viewer, and
calls :func:`log_run`; :class:`~.live.LiveLogger` logs the same entities piece by piece while
a simulation runs. Everything here only reads Runs and Estimates (and, for the optional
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
    status                                 T  TextLog: a filter that diverged, when and why; one whose
                                              NEES is beyond the float range (not drawn)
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

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..camera_model import g as camera_g
from ..errors import InputError, expect_path
from ..geometry import euler_to_quat
from ..metrics import pose_errors, truth_at
from .camera_images import CameraImages, MastCameraRenderer, log_camera_images, render_camera_images
from .scene import (ANGLES, APP_ID, AXES, IMAGE_ENTITY, LANDMARK_COLOR, PATH_COLOR, RAY_COLOR, TIMELINE, TRUTH_COLOR,
                    camera_positions, camera_settings, covariance_ellipsoids, decimate_indices, faded_color,
                    filter_color, heightmap_of, lighter_color, log_fov, log_rover_body, log_terrain, mast_quats,
                    time_column, xyzw)
from .viewer import (DEFAULT_PORT, check_one_viewer, first_line, flush_to_viewer, open_viewer_stream, spawn_viewer,
                     viewer_url)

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
    from ..slam.estimates import RESERVED_NAMES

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
    hm = heightmap_of(run)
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
    log_rover_body(rec, "world/truth/rover", run.geometry, TRUTH_COLOR, mast=True)
    log_fov(rec, fov, range_limits)

    # true pose and mast at truth_rate_hz
    idx = decimate_indices(run.truth_t, truth_rate_hz) if truth_series else np.zeros(0, dtype=int)
    if len(idx):
        t = run.truth_t[idx]
        rec.send_columns("world/truth/rover", time_column(t),
                         rr.Transform3D.columns(translation=run.truth_pos[idx], quaternion=xyzw(run.truth_quat[idx])))
        rec.send_columns("world/truth/rover/mast", time_column(t),
                         rr.Transform3D.columns(translation=np.tile(np.asarray(run.geometry.mast_offset, float),
                                                                    (len(idx), 1)),
                                                quaternion=mast_quats(run.truth_mast[idx])))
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
    rec.send_columns(NEES_BOUNDS_ENTITY, time_column(t), rr.Scalars.columns(scalars=np.array([[lo, hi], [lo, hi]])))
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
        why = e.message if "diverged" in e.message else f"diverged: {e.message}"  # the runner's names the time
        rec.log(STATUS_ENTITY, rr.TextLog(f"{e.filter_name}'s estimate stops at its last step, {at:.1f} s: {why}",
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
    rec.send_columns("world/readings/rays", time_column(run.cam_t),
                     rr.LineStrips3D.columns(strips=strips).partition(lengths))
    rec.send_columns("world/readings/points", time_column(run.cam_t), rr.Points3D.columns(positions=ends).partition(lengths))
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
    light = lighter_color(color)
    log_rover_body(rec, f"{base}/rover", run.geometry, (*light, 170), mast=False)
    if K == 0:
        return
    rec.log(f"{base}/trajectory", rr.LineStrips3D([est.pose[:, :3]], radii=[0.04], colors=[color]), static=True)
    # the first estimate also from the Run's start (a filter's first step ends a period in):
    # before it the body would sit at the world origin
    lead = int(len(run.truth_t) > 0 and est.t[0] > run.truth_t[0])
    t = np.r_[run.truth_t[:1], est.t] if lead else est.t
    pose = np.r_[est.pose[:1], est.pose] if lead else est.pose
    rec.send_columns(f"{base}/rover", time_column(t),
                     rr.Transform3D.columns(translation=pose[:, :3], quaternion=xyzw(euler_to_quat(pose[:, 3:6]))))

    # the position 3-sigma ellipsoid with the body, at every step
    cov = np.r_[est.pose_cov[:1], est.pose_cov] if lead else est.pose_cov
    half, quat = covariance_ellipsoids(cov[:, :3, :3])
    rec.send_columns(f"{base}/pose_sigma3", time_column(t),
                     rr.Ellipsoids3D.columns(centers=pose[:, :3], half_sizes=half, quaternions=quat))
    rec.log(f"{base}/pose_sigma3", rr.Ellipsoids3D.from_fields(colors=[color], line_radii=[0.02],
                                                                 fill_mode=rr.components.FillMode.MajorWireframe),
            static=True)
    # the landmark map at camera frames, and at the last step the filter's final map
    times, ids, pos, cov, rows, n = map_over_time(run, est, first_seen)
    if len(rows):
        half, quat = covariance_ellipsoids(cov)
        rec.send_columns(f"{base}/landmarks", time_column(times),
                         rr.Points3D.columns(positions=pos[rows], labels=[str(j) for j in ids[rows]]).partition(n))
        rec.send_columns(f"{base}/landmarks/sigma3", time_column(times),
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
    faded = faded_color(color)
    err, s3 = pe.error.copy(), pe.sigma3.copy()
    err[:, 3:] = np.degrees(err[:, 3:])
    s3[:, 3:] = np.degrees(s3[:, 3:])
    for j, (group, axis) in enumerate([("position_error_m", a) for a in AXES] + [("attitude_error_deg", a) for a in ANGLES]):
        path = f"plots/{group}/{axis}/{name}"
        rec.send_columns(path, time_column(t), rr.Scalars.columns(scalars=np.column_stack([err[:, j], s3[:, j], -s3[:, j]])))
        rec.log(path, rr.SeriesLines(colors=[color, faded, faded], widths=[width, 1.0, 1.0],
                                     names=[f"{name}", f"{name} +3σ", f"{name} −3σ"]), static=True)
    nees = np.where(np.isfinite(pe.nees), pe.nees, np.nan)
    rec.send_columns(f"plots/pose_nees/{name}", time_column(t), rr.Scalars.columns(scalars=nees))
    beyond = np.flatnonzero(np.isinf(pe.nees))
    if len(beyond):  # no point of the plot can show it: said in the log, where a gap would read as no NEES
        rec.set_time(TIMELINE, duration=float(t[beyond[0]]))
        rec.log(STATUS_ENTITY, rr.TextLog(f"{name}'s pose NEES is beyond the float range at {len(beyond)} of its "
                                          f"{len(t)} steps, from {t[beyond[0]]:.1f} s (a covariance near 0 for its "
                                          "error; outside the bounds): not drawn", level=rr.TextLogLevel.WARN))
        rec.reset_time()
    rec.log(f"plots/pose_nees/{name}", rr.SeriesLines(colors=[color], widths=[width], names=[f"{name} NEES"]),
            static=True)
    rec.send_columns(f"plots/state_size/{name}", time_column(t),
                     rr.Scalars.columns(scalars=np.column_stack([est.landmarks_in_state, est.features_added]).astype(float)))
    rec.log(f"plots/state_size/{name}", rr.SeriesLines(colors=[color, faded], widths=[width, width],
                                                       names=[f"{name} landmarks in state", f"{name} features added"]),
            static=True)
    rec.send_columns(f"plots/step_time_ms/{name}", time_column(t), rr.Scalars.columns(scalars=1e3 * np.asarray(est.step_wall_time)))
    rec.log(f"plots/step_time_ms/{name}", rr.SeriesLines(colors=[color], names=[f"{name} step time"]), static=True)



# -- sinks: file, viewer ------------------------------------------------------------------------

def new_recording(recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream with only the ``sim_time`` timeline (no log_time / log_tick)."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def record(run, estimates=(), rrd_path=None, spawn: bool = False, connect_url: str | None = None, *,
           mesh_step: int | None = None, camera_images: bool = False, port: int = DEFAULT_PORT,
           progress: bool = False, on_saved=None) -> Path | None:
    """Log ``run`` and ``estimates`` to an ``.rrd`` file (written atomically), a spawned
    viewer and/or a running viewer at ``connect_url``; returns the file's path (or None).

    A viewer that is not there raises InputError before anything is logged. The file is
    written first, from a stream of its own; then the viewer's stream is logged, and a
    viewer that takes the connection but not the data raises
    :class:`~..errors.ViewerStalled` after ``VIEWER_FLUSH_TIMEOUT_S`` (its stream left
    open: rerun-sdk would wait for it on close and at exit, so a program should end
    without Python's shutdown, as the command line does with ``os._exit``). ``progress``:
    a bar over the camera images being rendered, on a terminal. ``on_saved(path)``: called
    once the file is written, before any viewer is streamed to (so a caller can say so even
    when the streaming is interrupted).
    """
    if rrd_path is None and not spawn and connect_url is None:
        raise InputError("recording: give an .rrd path, spawn=True or a connect URL; there is nowhere to send it")
    check_one_viewer(spawn, connect_url)
    from ..slam.estimates import expect_run_and_estimates

    estimates = expect_run_and_estimates(run, estimates, "record", matching="recording")
    rrd_path = None if rrd_path is None else expect_path(rrd_path, "record: rrd_path", ".rrd")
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
            raise InputError(f"{rrd_path}: encoding the recording failed ({first_line(exc)})") from None
        rec.disconnect()
        # freed here, before the file is said to be written: a Ctrl-C that lands in a
        # stream's __del__ is lost (Python ignores exceptions there), so none may run after
        del rec, stream
        with atomic_path(rrd_path, suffix=".rrd") as tmp:
            tmp.write_bytes(data)
        saved = Path(rrd_path)
        if on_saved is not None:
            on_saved(saved)
    if url is not None:
        rec = new_recording()
        open_viewer_stream(rec, url, blueprint)
        log_run(rec, run, estimates, mesh_step=mesh_step, camera_images=images or False)
        flush_to_viewer(rec, url, saved)
    return saved

