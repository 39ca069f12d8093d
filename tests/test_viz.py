"""Rerun recordings (read back with rerun's own reader), viewer failures, and figures."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from conftest import scenario
from rover_testbed.camera_model import mast_rotation
from rover_testbed.errors import InputError
from rover_testbed.geometry import quat_to_matrix
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import run_filter
from rover_testbed.viz import camera_images as vc
from rover_testbed.viz import live as vl
from rover_testbed.viz import recording as vr
from rover_testbed.viz import scene as vs
from rover_testbed.viz import viewer as vv
from rover_testbed.viz import record, write_figures
from test_cli import _fails


@pytest.fixture(scope="module")
def short():
    s = scenario(duration_s=20.0)
    run = simulate(s)
    return run, run_filter(run, "ekf")


@pytest.fixture(scope="module")
def recorded(short, tmp_path_factory):
    run, est = short
    strict = rr.strict_mode()
    rr.set_strict_mode(True)  # bad data raises instead of logging a warning
    try:
        path = record(run, [est], tmp_path_factory.mktemp("rrd") / "run.rrd")
    finally:
        rr.set_strict_mode(strict)
    return path, read_rrd(path)


def read_rrd(path):
    """entity path -> {"static": [record batches], "temporal": [record batches]}."""
    out: dict = {}
    for chunk in RrdReader(path).stream():
        kind = "static" if chunk.is_static else "temporal"
        out.setdefault(chunk.entity_path, {"static": [], "temporal": []})[kind].append(chunk.to_record_batch())
    return out


def column(data, entity, component, kind="temporal"):
    """All rows of ``component`` of ``entity`` (Python lists), sorted by sim_time when temporal."""
    rows, times = [], []
    for b in data[entity][kind]:
        if component not in b.schema.names:
            continue
        rows += b.column(component).to_pylist()
        if kind == "temporal":
            times += b.column(vs.TIMELINE).cast("int64").to_pylist()
    if kind == "temporal":
        rows = [r for _, r in sorted(zip(times, rows), key=lambda x: x[0])]
        times.sort()
    return rows, np.array(times) * 1e-9


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def viewer_that_never_reads():
    """A listener on this machine that accepts connections (up to 5, kept in ``held``) and
    never reads from them: a stalled viewer. Yields ``(port, held)``."""
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(5)
    held: list = []
    threading.Thread(target=lambda: [held.append(server.accept()) for _ in range(5)], daemon=True).start()
    try:
        yield server.getsockname()[1], held
    finally:
        server.close()


def ends_within(proc: subprocess.Popen, seconds: float):
    """``(stdout, stderr)`` of ``proc`` once it ends; if it has not ended after ``seconds``
    (a hang, e.g. waiting on a stalled viewer) it is killed and the test fails."""
    try:
        return proc.communicate(timeout=seconds)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"the command did not end within {seconds} s: {proc.args[3:]}")


# -- the recording ---------------------------------------------------------------------------

def test_a_nees_beyond_the_float_range_is_said_in_the_log_not_left_a_silent_gap(short, tmp_path):
    import copy

    run, est = short
    tiny = copy.deepcopy(est)
    tiny.filter_name = "tiny"
    tiny.pose_cov[3:] = 1e-320 * np.eye(6)  # mm errors: e^2 / P beyond 1e308
    data = read_rrd(record(run, [tiny], tmp_path / "r.rrd"))
    ((text,),), t = column(data, "/status", "TextLog:text")
    assert text == (f"tiny's pose NEES is beyond the float range at {len(est.t) - 3} of its {len(est.t)} steps, from "
                    f"{est.t[3]:.1f} s (a covariance near 0 for its error; outside the bounds): not drawn")
    assert t[0] == pytest.approx(est.t[3])


def test_a_diverged_filter_is_said_so_and_the_nees_bounds_come_once(short, tmp_path):
    import copy

    run, est = short
    gone = copy.deepcopy(est)
    gone.filter_name, gone.diverged, gone.message = "gone", True, "pose covariance not finite"
    data = read_rrd(record(run, [est, gone], tmp_path / "r.rrd"))
    ((text,),), t = column(data, "/status", "TextLog:text")
    assert text == f"gone's estimate stops at its last step, {est.t[-1]:.1f} s: diverged: pose covariance not finite"
    again = copy.deepcopy(gone)
    again.message = "gone diverged at t = 1.200 s: boom"  # the runner's message names the time once
    ((said,),), _ = column(read_rrd(record(run, [again], tmp_path / "r2.rrd")), "/status", "TextLog:text")
    assert said == f"gone's estimate stops at its last step, {est.t[-1]:.1f} s: gone diverged at t = 1.200 s: boom"
    assert t[0] == pytest.approx(est.t[-1])
    from rover_testbed.metrics import nees_bounds

    rows, t = column(data, "/plots/pose_nees/chi2_95", "Scalars:scalars")
    np.testing.assert_allclose(rows, [nees_bounds(6)] * 2)
    assert t.tolist() == pytest.approx([est.t[0], est.t[-1]])
    rows, _ = column(data, "/plots/pose_nees/ekf", "Scalars:scalars")
    assert all(len(r) == 1 for r in rows)  # the NEES alone: the bounds are the shared entity's
    widths = [column(data, f"/plots/position_error_m/x/{n}", "SeriesLines:widths", "static")[0][0][0]
              for n in ("ekf", "gone")]
    assert widths[0] > widths[1]  # the first filter's line under the second's: coinciding curves both show


def test_fig9s_trace_is_the_maps_as_the_recording_draws_it(short):
    from rover_testbed.viz.figures import map_trace_over_time

    run, est = short
    t, trace = map_trace_over_time(run, est)
    np.testing.assert_allclose(t, run.cam_t)  # the last frame is the last step here: it takes the final map
    first = est.seen_frame == 0
    assert trace[0] == pytest.approx(np.trace(est.seen_cov[first], axis1=1, axis2=2).sum())
    assert trace[-1] == pytest.approx(np.trace(est.landmark_cov, axis1=1, axis2=2).sum())
    latest = {int(i): k for k, i in enumerate(est.seen_landmark) if est.seen_frame[k] <= 1}  # by frame 1
    by_then = est.seen_cov[list(latest.values())]
    assert len(latest) > first.sum() and trace[1] == pytest.approx(np.trace(by_then, axis1=1, axis2=2).sum())


def test_a_run_ending_between_frames_gets_the_final_map_at_its_last_step(tmp_path):
    run = simulate(scenario(duration_s=21.0))  # frames every 2 s up to 20 s, steps to 21 s
    est = run_filter(run, "ekf")
    data = read_rrd(record(run, [est], tmp_path / "r.rrd"))
    pts, t = column(data, "/world/ekf/landmarks", "Points3D:positions")
    assert len(pts) == len(run.cam_t) + 1 and t[-1] == pytest.approx(21.0) and t[-2] == pytest.approx(run.cam_t[-1])
    np.testing.assert_allclose(np.reshape(pts[-1], (-1, 3)), est.landmark_pos, rtol=1e-6, atol=1e-5)
    labels, _ = column(data, "/world/ekf/landmarks", "Points3D:labels")
    assert labels[-1] == [str(i) for i in est.landmark_ids]


def test_recording_holds_scene_and_has_no_warnings(short, recorded):
    run, est = short
    path, data = recorded
    assert path.stat().st_size > 100_000
    assert not [e for e in data if "warn" in e.lower()], "rerun logged warnings into the recording"
    assert RrdReader(path).blueprints(), "no blueprint in the recording"

    (tri,), _ = column(data, "/world/terrain", "Mesh3D:triangle_indices", "static")
    (verts,), _ = column(data, "/world/terrain", "Mesh3D:vertex_positions", "static")
    R, C = (np.array(run.terrain_heights.shape) + 3) // 4
    assert len(verts) == R * C and len(tri) == 2 * (R - 1) * (C - 1)

    (lm,), _ = column(data, "/world/landmarks/truth", "Points3D:positions", "static")
    np.testing.assert_allclose(lm, run.landmarks, atol=1e-4)
    (truth,), _ = column(data, "/world/truth/trajectory", "LineStrips3D:strips", "static")
    assert len(truth[0]) == len(run.truth_t)
    (traj,), _ = column(data, "/world/ekf/trajectory", "LineStrips3D:strips", "static")
    assert len(traj[0]) == len(est.t)
    (planned,), _ = column(data, "/world/planned_path", "LineStrips3D:strips", "static")
    assert len(planned[0]) == len(run.path)


def test_recording_time_series_rows(short, recorded):
    run, est = short
    _, data = recorded
    K, F = len(est.t), len(run.cam_t)
    # true pose decimated to 5 Hz (101 rows for 20 s), estimates at every filter step
    rows, t = column(data, "/world/truth/rover", "Transform3D:translation")
    assert len(rows) == int(run.duration * 5) + 1 and t[0] == 0.0 and t[-1] == pytest.approx(run.duration)
    rows, _ = column(data, "/world/truth/rover/mast", "Transform3D:quaternion")
    assert len(rows) == int(run.duration * 5) + 1
    rows, t = column(data, "/world/ekf/rover", "Transform3D:translation")
    assert len(rows) == K + 1  # the first estimate from t = 0 too: not at the world origin before it
    np.testing.assert_allclose(t, np.r_[0.0, est.t], atol=1e-9)
    np.testing.assert_allclose(np.reshape(rows[:2], (2, 3)), est.pose[[0, 0], :3])
    # the plotted errors and 3-sigma bounds, against the truth at each step's tick
    tick = run.truth_t[1] - run.truth_t[0]
    at = np.rint(est.t / tick).astype(int)
    truth = np.column_stack([run.truth_pos[at], run.truth_euler[at]])
    want = est.pose - truth
    want[:, 3:] = np.degrees((want[:, 3:] + np.pi) % (2 * np.pi) - np.pi)
    sigma3 = 3 * np.sqrt(np.diagonal(est.pose_cov, axis1=1, axis2=2))
    sigma3[:, 3:] = np.degrees(sigma3[:, 3:])
    for j, (group, a) in enumerate([("position_error_m", a) for a in "xyz"]
                                   + [("attitude_error_deg", a) for a in ("roll", "pitch", "yaw")]):
        rows, t = column(data, f"/plots/{group}/{a}/ekf", "Scalars:scalars")
        assert len(rows) == K and all(len(r) == 3 for r in rows)
        err, hi, lo = np.array(rows).T
        np.testing.assert_allclose(t, est.t, atol=1e-9)
        np.testing.assert_allclose(err, want[:, j], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(hi, sigma3[:, j], rtol=1e-6)
        np.testing.assert_allclose(lo, -hi)
    rows, _ = column(data, "/plots/pose_nees/ekf", "Scalars:scalars")
    e = want.copy()
    e[:, 3:] = np.radians(e[:, 3:])
    nees = np.einsum("ki,ki->k", e, np.linalg.solve(est.pose_cov, e[..., None])[..., 0])
    np.testing.assert_allclose(np.ravel(rows), nees, rtol=1e-6)
    rows, _ = column(data, "/plots/state_size/ekf", "Scalars:scalars")
    assert np.array(rows)[-1].tolist() == [est.landmarks_in_state[-1], est.features_added[-1]]
    rows, _ = column(data, "/plots/step_time_ms/ekf", "Scalars:scalars")
    assert len(rows) == K

    # readings: one row per camera frame, one ray per reading
    rays, t = column(data, "/world/readings/rays", "LineStrips3D:strips")
    assert len(rays) == F and sum(len(r) for r in rays) == len(run.cam_z)
    np.testing.assert_allclose(t, run.cam_t, atol=1e-9)

    # the landmark map and its 3-sigma ellipsoids at camera frames, all of them at the end:
    # the filter's final map (the last frame is the last step here, so it takes that row)
    ell, _ = column(data, "/world/ekf/landmarks/sigma3", "Ellipsoids3D:half_sizes")
    pts, t = column(data, "/world/ekf/landmarks", "Points3D:positions")
    assert est.t[-1] == pytest.approx(run.cam_t[-1]) and t[-1] == pytest.approx(est.t[-1])
    assert len(ell) == F and len(ell[-1]) == len(est.landmark_ids) == len(pts[-1])
    np.testing.assert_allclose(np.reshape(pts[-1], (-1, 3)), est.landmark_pos, rtol=1e-6, atol=1e-5)
    assert [len(e) for e in ell] == sorted(len(e) for e in ell)  # the map only grows
    (mode,), _ = column(data, "/world/ekf/landmarks/sigma3", "Ellipsoids3D:fill_mode", "static")
    assert mode == [rr.components.FillMode.MajorWireframe.value]
    # the pose ellipsoid moves with the body: at every step, where the estimate is
    pose_ell, t = column(data, "/world/ekf/pose_sigma3", "Ellipsoids3D:centers")
    assert len(pose_ell) == K + 1
    np.testing.assert_allclose(t, np.r_[0.0, est.t], atol=1e-9)
    np.testing.assert_allclose(np.reshape(pose_ell, (-1, 3))[1:], est.pose[:, :3], rtol=1e-6, atol=1e-4)


def test_rays_end_at_the_landmarks_without_noise(tmp_path):
    run = simulate(scenario(duration_s=6.0).without_noise())
    path = record(run, [], tmp_path / "quiet.rrd")
    data = read_rrd(path)
    rays, _ = column(data, "/world/readings/rays", "LineStrips3D:strips")
    ends = np.array([seg[1] for frame in rays for seg in frame])
    order = np.argsort(run.cam_frame, kind="stable")
    assert len(ends) == len(order) > 0
    np.testing.assert_allclose(ends, run.landmarks[run.cam_landmark[order]], atol=2e-3)  # float32 storage


def test_mast_quaternions_and_ellipsoids():
    mast = np.array([[0.3, -0.2], [-2.5, 0.7], [0.0, 0.0]])
    for m, q in zip(mast, vs.mast_quats(mast)):
        np.testing.assert_allclose(quat_to_matrix(np.r_[q[3], q[:3]]), mast_rotation(m), atol=1e-12)
    rng = np.random.default_rng(1)
    A = rng.standard_normal((5, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(3)
    half, quat = vs.covariance_ellipsoids(cov)
    for c, h, q in zip(cov, half, quat):
        Rm = quat_to_matrix(np.r_[q[3], q[:3]])
        np.testing.assert_allclose(Rm @ np.diag((h / 3) ** 2) @ Rm.T, c, atol=1e-10)


def test_ellipsoids_of_covariances_near_the_float_range_are_finite():
    """A user's filter may give a finite covariance whose symmetrised sum overflows: the
    axes still come out, their half-sizes capped at MAX_HALF_SIZE_M."""
    half, quat = vs.covariance_ellipsoids(np.stack([np.full((3, 3), 1e308), 1e308 * np.eye(3), 1e-320 * np.eye(3)]))
    assert np.all(np.isfinite(half)) and np.all(np.isfinite(quat))
    assert half[0].max() == half[1].min() == vs.MAX_HALF_SIZE_M  # (the sum overflowed: eigh raised)
    np.testing.assert_allclose(half[2], 3 * np.sqrt(1e-320), rtol=1e-3)  # subnormal, not lost


def test_a_run_on_a_heightmap_of_one_cell_records(tmp_path):
    """The smallest heightmap a scenario takes (2 x 2 heights) simulates, loads and is
    drawn: no mesh step coarser than the grid is tried (one indexed past its edge)."""
    from rover_testbed.cli import main
    from rover_testbed.terrain import Heightmap

    one = Heightmap(np.zeros((2, 2)), (0.0, 0.0), 40.0)
    assert one.decimation_error(2) == np.inf and vs.mesh_step_for(one) == 1
    np.save(tmp_path / "h2.npy", np.zeros((2, 2)))
    (tmp_path / "h2.toml").write_text('name = "h2"\nduration_s = 4.0\n[path]\nradius_m = 3.0\n[terrain]\n'
                                      'heightmap = "h2.npy"\nresolution_m = 40.0\n[landmarks]\ncount = 20\n')
    run, est, rrd = tmp_path / "r.npz", tmp_path / "e.npz", tmp_path / "v.rrd"
    assert main(["simulate", "--scenario", str(tmp_path / "h2.toml"), "--out", str(run), "--quiet"]) == 0
    assert main(["slam", str(run), "--out", str(est), "--quiet"]) == 0
    assert main(["view", str(run), str(est), "--rrd", str(rrd)]) == 0 and rrd.stat().st_size > 0


def test_live_logger_while_simulating(tmp_path):
    s = scenario(duration_s=4.0)
    rec = vr.new_recording()
    out = tmp_path / "live.rrd"
    rec.save(str(out))
    run, live = vl.simulate_live(rec, s)
    for k, t in enumerate(run.cam_t):
        ids, z = run.frame_readings(k)
        i = int(np.searchsorted(run.truth_t, t))
        live.on_frame(t, run.truth_pose[i], run.truth_mast[i], ids, z)
    est = run_filter(run, "ekf")
    for k, t in enumerate(est.t):
        i = int(np.searchsorted(run.truth_t, t - 1e-9))
        live.on_estimate("ekf", t, est.pose[k], est.pose_cov[k], truth_pose=run.truth_pose[i],
                         landmarks_in_state=est.landmarks_in_state[k], features_added=est.features_added[k])
    live.on_landmarks("ekf", est.t[-1], est.landmark_ids, est.landmark_pos, est.landmark_cov)
    live.flush()
    rec.flush()
    rec.disconnect()
    data = read_rrd(out)
    rows, t = column(data, "/world/truth/rover", "Transform3D:translation")
    assert len(rows) == 4.0 * 5 + 1  # the first tick, then every 0.2 s
    np.testing.assert_allclose(rows[-1][0], run.truth_pos[-1], atol=1e-4)
    assert len(column(data, "/world/truth/rover/mast", "Transform3D:quaternion")[0]) == len(rows)
    trail, _ = column(data, "/world/truth/trajectory", "LineStrips3D:strips")
    assert len(trail[-1][0]) == len(rows)
    assert len(column(data, "/plots/position_error_m/x/ekf", "Scalars:scalars")[0]) == len(est.t)
    assert len(column(data, "/world/readings/rays", "LineStrips3D:strips")[0]) == len(run.cam_t)
    assert len(column(data, "/world/ekf/landmarks/sigma3", "Ellipsoids3D:half_sizes")[0][-1]) == len(est.landmark_ids)


# -- viewers: fail fast, never hang ------------------------------------------------------------

def bounded_viewer_calls(monkeypatch):
    """What can wait on a viewer, watched: the probes' timeouts (s) are recorded, and
    opening a stream to a viewer or starting one fails the test. Returns the timeouts."""
    probes: list = []
    real_probe = vv._probe

    def probe(host, port, timeout):
        probes.append(timeout)
        return real_probe(host, port, timeout)

    def never(*args, **kwargs):
        raise AssertionError("a viewer's stream was opened or a viewer started")

    monkeypatch.setattr(vv, "_probe", probe)
    monkeypatch.setattr(vv.rr, "GrpcSink", never)
    monkeypatch.setattr(vv.subprocess, "Popen", never)
    return probes


def test_connect_to_unreachable_viewer_fails_fast(short, monkeypatch):
    """Refused before any stream opens (which could wait on the viewer), after one probe
    of at most a second; a URL that names no viewer without any probe."""
    run, est = short
    probes = bounded_viewer_calls(monkeypatch)
    with pytest.raises(InputError, match="no Rerun viewer answers"):
        record(run, [est], connect_url=f"rerun+http://127.0.0.1:{free_port()}/proxy")
    assert len(probes) == 1 and 0 < probes[0] <= 1.0
    with pytest.raises(InputError, match="not a viewer URL"):
        record(run, [est], connect_url="ftp://somewhere")
    assert len(probes) == 1


def test_an_ipv6_viewer_url_keeps_its_brackets():
    try:
        server = socket.socket(socket.AF_INET6)
        server.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    with server:
        server.listen(1)
        port = server.getsockname()[1]
        url = vv.viewer_url(f"rerun+http://[::1]:{port}/proxy")
    assert url == f"rerun+http://[::1]:{port}/proxy"
    rr.GrpcSink(url)  # rerun takes it (without the brackets: "empty host")
    with pytest.raises(InputError, match="empty host; use rerun"):
        vv.open_viewer_stream(vr.new_recording(), f"rerun+http://::1:{port}/proxy", None)
    assert not vv.viewer_stream_open()


def test_spawn_without_display_or_binary_fails_fast(short, monkeypatch):
    run, _ = short
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    probes = bounded_viewer_calls(monkeypatch)  # refused before a viewer starts
    monkeypatch.setattr(vv, "viewer_executable", lambda: "/usr/bin/rerun")
    with pytest.raises(InputError, match="--spawn: no display"):
        record(run, [], spawn=True, port=free_port())
    monkeypatch.setattr(vv, "viewer_executable", lambda: None)
    with pytest.raises(InputError, match="not on PATH"):
        record(run, [], spawn=True, port=free_port())
    assert len(probes) == 2 and max(probes) <= 1.0  # whether one already listens on the port


def test_a_live_stream_sends_the_true_pose_once(tmp_path):
    """`run --connect` streams the truth as it simulates, then the filters' results: the
    truth is not sent a second time with them."""
    rec = vr.new_recording()
    rec.save(str(tmp_path / "live.rrd"))
    run, _ = vl.simulate_live(rec, scenario(duration_s=6.0))
    counts = vr.log_run(rec, run, [run_filter(run, "ekf")], truth_series=False)
    rec.flush()
    rec.disconnect()
    assert counts["truth_transforms"] == 0
    rows, t = column(read_rrd(tmp_path / "live.rrd"), "/world/truth/rover", "Transform3D:translation")
    assert len(t) > 20 and len(np.unique(t)) == len(t)
    # from t = 0 where the rover starts, not at the origin until the first tick
    assert t[0] == 0.0 and np.allclose(rows[0], run.truth_pos[0], atol=1e-6)


def test_an_empty_connect_url_is_refused(capsys):
    for cmd in (["run", "--duration", "2", "--connect", ""], ["view", "x.npz", "--connect", " "]):
        _fails(capsys, cmd, None, "--connect: the URL is empty")


@contextlib.contextmanager
def running_server():
    """A Rerun gRPC server (``rerun --serve-grpc``) on a free port, yielded; the test is
    skipped where it cannot start."""
    exe = vv.viewer_executable()
    if exe is None:
        pytest.skip("no rerun binary")
    port = free_port()
    # in a session of its own: `rerun` may be a Python script that starts the real binary,
    # and terminating the script alone would leave the server running after the tests
    proc = subprocess.Popen([exe, "--serve-grpc", "--port", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 10
        while vv._probe("127.0.0.1", port, 0.2) is not None:
            if time.monotonic() > deadline or proc.poll() is not None:
                pytest.skip("rerun --serve-grpc did not start")
            time.sleep(0.1)
        yield port
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while vv._probe("127.0.0.1", port, 0.2) is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert vv._probe("127.0.0.1", port, 0.2) is not None, "the server outlived the test"


def test_connect_to_a_running_server(short, tmp_path):
    run, est = short
    with running_server() as port:
        out = record(run, [est], tmp_path / "both.rrd", connect_url=f"127.0.0.1:{port}")
        assert out.is_file() and out.stat().st_size > 100_000


def test_camera_images_or_a_clear_error(short, monkeypatch):
    import mujoco

    run, _ = short
    rec = vr.new_recording()
    rec.memory_recording()

    def broken(*a, **k):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded")

    with monkeypatch.context() as m:  # no EGL: one line, before anything is logged
        m.setattr(mujoco, "Renderer", broken)
        with pytest.raises(InputError, match="EGL") as exc:
            vc.log_camera_images(rec, run)
        assert "\n" not in str(exc.value)
    try:
        renderer = vc.MastCameraRenderer(run, 72)
    except InputError as exc:
        assert "EGL" in str(exc) and "\n" not in str(exc)
        pytest.skip("no EGL on this machine: the images themselves are not checked")
    # the image spans the stereo camera's field of view (90 x 60 deg by default)
    (fov_h, fov_v), _ = vc.camera_settings(run)
    assert renderer.fovy == fov_v and renderer.width == round(72 * np.tan(fov_h / 2) / np.tan(fov_v / 2))
    assert vc.log_camera_images(rec, run, renderer=renderer) == len(run.cam_t)


def test_the_camera_pinhole_is_in_the_images_pixels(tmp_path):
    """The frustum and the 2-D view take their size from the pinhole: it must be the
    images' own (rr.Pinhole given fov_y and aspect_ratio would make it [aspect, 1])."""
    import io
    import math

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.zeros((32, 48, 3), np.uint8)).save(buf, format="JPEG")
    images = vc.CameraImages(math.radians(60.0), 48, 32, [buf.getvalue()] * 2)
    rec = vr.new_recording()
    rec.save(tmp_path / "cam.rrd")
    assert vc.log_camera_images(rec, dataclasses.make_dataclass("R", [("cam_t", object)])(np.array([0.0, 2.0])),
                                images=images) == 2
    rec.flush()
    rec.disconnect()
    data = read_rrd(tmp_path / "cam.rrd")
    (res,), _ = column(data, "/" + vs.IMAGE_ENTITY, "Pinhole:resolution", "static")
    (K,), _ = column(data, "/" + vs.IMAGE_ENTITY, "Pinhole:image_from_camera", "static")
    assert res == [[48.0, 32.0]]
    f = 16.0 / math.tan(math.radians(30.0))  # half the height over tan(half the vertical view)
    np.testing.assert_allclose(np.reshape(K, (3, 3)).T, [[f, 0, 24], [0, f, 16], [0, 0, 1]], rtol=1e-6)


# -- figures -------------------------------------------------------------------------------------

def test_write_figures(short, tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    run, est = short
    paths = write_figures(run, [est], tmp_path / "figs")
    names = {p.name for p in paths}
    assert {"fig05_trajectory_3d.png", "fig06_map_ekf.png", "fig07_position_error_ekf.png",
            "fig08_attitude_error_ekf.png", "fig09_landmark_cov_trace.png", "fig13_pose_sigma.png",
            "fig14_features_in_state.png", "nees.png"} <= names
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", p
        assert len(data) > 20_000, p
        with Image.open(p) as im:
            px = np.asarray(im.convert("RGB"))
        assert px.shape[0] > 400 and px.shape[1] > 600
        rgb = (px[..., 0].astype(np.uint32) << 16) | (px[..., 1].astype(np.uint32) << 8) | px[..., 2]
        assert len(np.unique(rgb)) > 50, f"{p.name} is nearly a single colour"
    assert not list((tmp_path / "figs").glob(".*")), "temporary files left behind"


def test_a_covariance_near_the_float_range_plots_its_sigma_without_overflow(short, tmp_path):
    """sqrt(var x + var y) overflowed (a numpy warning on stderr) for variances near 1e308."""
    pytest.importorskip("matplotlib")
    import warnings

    from matplotlib.figure import Figure

    from rover_testbed.viz import figures

    _, est = short
    huge = dataclasses.replace(est, pose_cov=np.broadcast_to(1e308 * np.eye(6), est.pose_cov.shape).copy())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, png = figures._fig_pose_sigma(Figure, [huge], tmp_path / "sigma.png")
    assert png.startswith(b"\x89PNG")


def test_the_figures_draw_the_estimates_data(short, tmp_path, monkeypatch):
    """Figs. 7, 8 and 14 plot the filter's own numbers: each axis's error and 3-sigma lines
    are the scored errors (metrics.pose_errors), the state-size steps the Estimates'."""
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from rover_testbed.metrics import pose_errors
    from rover_testbed.viz import figures

    made = []

    class Kept(Figure):  # the figures write_figures draws, kept to look into
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(figures, "_mpl", lambda: Kept)
    run, est = short
    paths = write_figures(run, [est], tmp_path / "figs")
    drawn = {p.name: fig for p, fig in zip(paths, made)}
    pe = pose_errors(run, est)
    for name, cols, scale in (("fig07_position_error_ekf.png", range(3), 1.0),
                              ("fig08_attitude_error_ekf.png", range(3, 6), np.degrees(1.0))):
        for ax, j in zip(drawn[name].axes, cols):
            upper, lower, error = ax.lines[:3]
            np.testing.assert_allclose(error.get_xdata(), est.t)
            np.testing.assert_allclose(error.get_ydata(), pe.error[:, j] * scale)
            np.testing.assert_allclose(upper.get_ydata(), pe.sigma3[:, j] * scale)
            np.testing.assert_allclose(lower.get_ydata(), -pe.sigma3[:, j] * scale)
            assert np.ptp(error.get_ydata()) > 0  # not a flat line
    # Fig. 13: horizontal position, height and yaw SDs, each from its own diagonal entries
    sd = np.sqrt(np.diagonal(est.pose_cov, axis1=1, axis2=2))
    for ax, want in zip(drawn["fig13_pose_sigma.png"].axes,
                        (np.hypot(sd[:, 0], sd[:, 1]), sd[:, 2], np.degrees(sd[:, 5]))):
        np.testing.assert_allclose(ax.lines[0].get_xdata(), est.t)
        np.testing.assert_allclose(ax.lines[0].get_ydata(), want)
    added, in_state = drawn["fig14_features_in_state.png"].axes[0].lines[:2]
    np.testing.assert_array_equal(added.get_ydata(), est.features_added)
    np.testing.assert_array_equal(in_state.get_ydata(), est.landmarks_in_state)
    # Fig. 5: the truth drawn over the estimates and thinner, or their lines would hide it
    lines = drawn["fig05_trajectory_3d.png"].axes[0].lines
    truth = [ln for ln in lines if ln.get_label() == "truth"]
    estimates = [ln for ln in lines if ln.get_label() == est.filter_name]
    assert len(truth) == 1 and len(estimates) == 1
    np.testing.assert_allclose(truth[0].get_data_3d()[0], run.truth_pos[:, 0])
    assert truth[0].get_zorder() > estimates[0].get_zorder() and truth[0].get_linewidth() < estimates[0].get_linewidth()


def test_a_landmark_covariance_without_a_positive_trace_is_said_not_drawn(short, tmp_path):
    """A user filter's broken landmark covariances (negative definite) on Fig. 9's log axis:
    left out and counted in the legend, with no matplotlib warning."""
    pytest.importorskip("matplotlib")
    import warnings

    run, est = short
    broken = dataclasses.replace(est, filter_name="broken", landmark_cov=-np.asarray(est.landmark_cov))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_figures(run, [broken], tmp_path / "one")  # none positive: a linear axis
        write_figures(run, [est, broken], tmp_path / "two")
    assert (tmp_path / "two" / "fig09_landmark_cov_trace.png").is_file()


def test_coinciding_filters_both_show_and_a_folder_holds_one_set(short, tmp_path):
    """Two filters with the same curves (the submap and body-fixed filters often agree to
    a few mm) must both be visible; a later call's folder holds only its own filters."""
    pytest.importorskip("matplotlib")
    from PIL import Image

    from rover_testbed.viz.figures import FILTER_COLORS

    run, est = short
    twin = dataclasses.replace(est, filter_name="twin")
    out = tmp_path / "figs"
    write_figures(run, [est, twin], out)
    for name in ("nees.png", "fig13_pose_sigma.png", "fig09_landmark_cov_trace.png"):
        with Image.open(out / name) as im:
            px = np.asarray(im.convert("RGB")).astype(int)
        for i in (0, 1):
            rgb = np.array([int(FILTER_COLORS[i][k:k + 2], 16) for k in (1, 3, 5)])
            assert (np.abs(px - rgb).sum(axis=2) < 40).sum() > 100, (name, i)  # both colours drawn, not hidden
    (out / "notes.png").write_bytes(b"mine")
    # a user's files with a figure's name: not written here, so they stay
    (out / "fig07_position_error_notes.png").write_bytes(b"mine")
    with Image.open(out / "fig07_position_error_twin.png") as im:  # a PNG of another program's
        im.save(out / "fig08_attitude_error_sketch.png")
    from rover_testbed.viz.figures import remove_stale_figures

    written = write_figures(run, [est], out)
    assert len(list(out.glob("*twin*"))) == 3  # written alone, the folder keeps the others
    assert [p.name for p in remove_stale_figures(out, written)] == [
        "fig06_map_twin.png", "fig07_position_error_twin.png", "fig08_attitude_error_twin.png"]
    assert not list(out.glob("*twin*")) and (out / "notes.png").read_bytes() == b"mine"
    assert (out / "fig07_position_error_notes.png").read_bytes() == b"mine"
    assert (out / "fig08_attitude_error_sketch.png").is_file()


def test_a_full_disk_leaves_the_old_figure_set_whole(short, tmp_path, monkeypatch):
    """A write that fails part-way (the disk fills on the fourth figure) replaces none of a
    set written before and leaves no temporary file."""
    import errno
    from pathlib import Path

    pytest.importorskip("matplotlib")
    run, est = short
    folder = tmp_path / "figs"
    old = {p.name: p.read_bytes() for p in write_figures(run, [est], folder)}
    est2 = dataclasses.replace(est, pose=est.pose + 1.0)  # a different set of figures
    calls, write_bytes = [], Path.write_bytes

    def fills_up(self, data):
        calls.append(self)
        if len(calls) == 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        return write_bytes(self, data)

    monkeypatch.setattr(Path, "write_bytes", fills_up)
    with pytest.raises(InputError, match="No space left"):
        write_figures(run, [est2], folder)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == old
    calls.clear()  # into a new folder: the folders made for the set go again
    with pytest.raises(InputError, match="No space left"):
        write_figures(run, [est2], tmp_path / "new" / "figs")
    assert not (tmp_path / "new").exists()


def test_figures_need_matplotlib(short, tmp_path, monkeypatch):
    run, est = short
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    import re
    import shlex

    from rover_testbed.paths import REPO_ROOT

    # this interpreter's pip, from this checkout: a plain `pip` may be another Python's
    hint = f"{shlex.quote(sys.executable)} -m pip install -e {shlex.quote(f'{REPO_ROOT}[figures]')}"
    with pytest.raises(InputError, match=re.escape(hint)):
        write_figures(run, [est], tmp_path)


def test_the_recorded_map_is_the_filter_map_of_each_frame(short):
    """Frame by frame, every landmark seen by then at its latest estimate: the same landmarks
    as the final-estimate fallback shows, but their ellipsoids shrink as they are re-observed."""
    import dataclasses

    run, est = short
    frames = np.asarray(run.cam_t)[: est.seen_frame.max() + 1]
    first_seen = vr.landmark_first_seen(run)
    ids, pos, cov, rows, counts = vr._map_at_frames(est, frames, first_seen)
    half, _ = vs.covariance_ellipsoids(cov)
    empty = dict(seen_frame=est.seen_frame[:0], seen_landmark=est.seen_landmark[:0], seen_pos=est.seen_pos[:0],
                 seen_cov=est.seen_cov[:0])
    f_ids, _, _, f_rows, f_counts = vr._map_at_frames(dataclasses.replace(est, **empty), frames, first_seen)
    assert np.array_equal(counts, f_counts) and counts[-1] > 0
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    for f in range(len(frames)):
        shown = ids[rows[starts[f] : starts[f] + counts[f]]]
        assert sorted(shown) == sorted(f_ids[f_rows[starts[f] : starts[f] + counts[f]]])
    last = rows[starts[-1] :]  # each landmark's latest row
    first_rows = {int(ids[k]): k for k in range(len(ids) - 1, -1, -1)}
    shrunk = [np.prod(half[k]) < np.prod(half[first_rows[int(ids[k])]]) for k in last
              if first_rows[int(ids[k])] != k]
    assert len(shrunk) > 5 and np.mean(shrunk) > 0.8
    latest = {int(lid): k for k, lid in enumerate(est.seen_landmark)}  # by the end: each one's last row
    assert sorted(last) == sorted(latest.values())


def test_a_viewer_that_takes_the_connection_but_not_the_data(short, tmp_path):
    """A listener that accepts and never reads: the command gives up after the flush timeout
    with one line and exit 2 (rerun's gRPC client would otherwise wait without end), and the
    .rrd file asked for is written whole first."""
    run, _ = short
    run.save(tmp_path / "run.npz")
    code = ("import sys; import rover_testbed.viz.viewer as v; v.VIEWER_FLUSH_TIMEOUT_S = 1.0; "
            "from rover_testbed.cli import main; sys.exit(main(sys.argv[1:]))")
    with viewer_that_never_reads() as (port, _):
        proc = subprocess.Popen([sys.executable, "-c", code, "view", str(tmp_path / "run.npz"), "--connect",
                                 f"rerun+http://127.0.0.1:{port}/proxy", "--rrd", str(tmp_path / "v.rrd")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = ends_within(proc, 60)  # not the flush timeout's wait without end
    assert proc.returncode == 2
    lines = [ln for ln in err.splitlines() if ln.startswith("rover-testbed:")]
    # the flush may time out, or pass with the data in the socket and the close then wait
    assert len(lines) == 1 and ("streaming failed" in lines[0] or "does not answer" in lines[0])
    assert "saved to" in lines[0]
    assert out.splitlines()[-1] == f"wrote {tmp_path / 'v.rrd'}"  # as without a viewer
    assert (tmp_path / "v.rrd").stat().st_size > 100_000
    assert not list(tmp_path.glob(".v.rrd.*"))


def test_view_says_the_file_is_written_before_it_streams(short, tmp_path):
    """Ctrl-C while `view` waits on a viewer: the .rrd file it wrote first was said."""
    run, _ = short
    run.save(tmp_path / "run.npz")
    with viewer_that_never_reads() as (port, _):
        proc = subprocess.Popen([sys.executable, "-m", "rover_testbed.cli", "view", str(tmp_path / "run.npz"),
                                 "--connect", str(port), "--rrd", str(tmp_path / "v.rrd")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        assert proc.stdout.readline() == f"wrote {tmp_path / 'v.rrd'}\n"  # a bare port: this machine's
        proc.send_signal(signal.SIGINT)  # streaming to a viewer that never reads (15 s before it gives up)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and err.strip() == "rover-testbed: interrupted", err
    assert (tmp_path / "v.rrd").stat().st_size > 100_000


def test_a_viewer_url_names_a_port_and_an_endpoint_rerun_takes():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    with server:
        server.listen(16)  # probed once per URL, never accepted
        port = server.getsockname()[1]
        for given, want in ((f"127.0.0.1:{port}/", "/proxy"), (f"http://127.0.0.1:{port}", "/proxy"),
                            (f"rerun+http://127.0.0.1:{port}/relay/", "/relay"), (str(port), "/proxy")):
            url = vv.viewer_url(given)
            assert url == f"rerun+http://127.0.0.1:{port}{want}", given
            rr.GrpcSink(url)  # rerun takes it
        for given, match in ((f"127.0.0.1:{port}/bogus", "ends in /proxy or /relay, not '/bogus'"),
                             (f"127.0.0.1:{port}/proxy?x=1", "not '/proxy\\?x=1'"),
                             ("127.0.0.1:0", "port 0 names no viewer"), ("-1", "-1: not a port"),
                             ("+9876", "not a port")):
            with pytest.raises(InputError, match=match):
                vv.viewer_url(given)


def test_an_error_or_ctrl_c_with_a_stalled_viewer_ends_at_once(tmp_path):
    """With a viewer's stream open, rerun-sdk would wait for the viewer when the stream is
    freed: an error, Ctrl-C or SIGTERM must still end the command with its one line."""
    # the viewer's flush wait made far longer than the test waits: waiting on the viewer
    # at all fails the test (ends_within), however busy the machine
    patient = "import rover_testbed.viz.viewer as v; v.VIEWER_FLUSH_TIMEOUT_S = 1e4; "
    cli = "from rover_testbed.cli import main; sys.exit(main(sys.argv[1:]))"
    no_memory = ("import os, sys; real = os.sysconf; os.sysconf = lambda n: 10 if n == 'SC_PHYS_PAGES' else real(n); "
                 + patient + cli)
    run = [sys.executable, "-c", "import sys; " + patient + cli, "run", "--filters", "ekf", "--quiet", "--connect"]
    with viewer_that_never_reads() as (port, held):
        run.append(f"127.0.0.1:{port}")
        proc = subprocess.Popen([sys.executable, "-c", no_memory] + run[3:] + ["--duration", "3"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stdout.readline().startswith("simulated 3.0 s")  # streamed: the error comes next
        _, err = ends_within(proc, 60)
        assert proc.returncode == 2, err
        assert err.strip().count("\n") == 0 and "GiB for the covariance" in err
        for sig, code, line in ((signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")):
            connected = len(held)
            p = subprocess.Popen(run + ["--duration", "300"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                 text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
            deadline = time.monotonic() + 30  # until it streams to the viewer (not a fixed wait: a busy machine)
            while len(held) == connected and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)  # simulating, streaming to the viewer
            p.send_signal(sig)
            _, err = ends_within(p, 60)
            assert p.returncode == code, err
            assert err.strip() == f"rover-testbed: {line}"


def test_camera_images_under_another_gl_backend_say_which(short, tmp_path):
    """MUJOCO_GL=osmesa: EGL is refused in one line that names the platform set (MuJoCo's
    own message leaves it as an unfilled '{!r}'), and nothing is written."""
    run, _ = short
    run.save(tmp_path / "run.npz")
    proc = subprocess.run([sys.executable, "-m", "rover_testbed.cli", "view", str(tmp_path / "run.npz"), "--rrd",
                           str(tmp_path / "v.rrd"), "--camera-images"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"})
    err = proc.stderr.strip()
    assert proc.returncode == 2 and "\n" not in err and err.startswith("rover-testbed: error: mast camera images need")
    assert "{!r}" not in err and "PYOPENGL_PLATFORM environment variable is set to 'osmesa'" in err, err
    assert not (tmp_path / "v.rrd").exists()


def test_camera_images_of_a_wide_or_impossible_field_of_view(short, monkeypatch):
    """A view wider than the offscreen buffer's default renders at its own width; one too
    wide for a pinhole image is refused with one line."""
    run, _ = short
    monkeypatch.setattr(vc, "camera_settings", lambda run: ((np.radians(200), np.radians(60)), (0.5, 30.0)))
    with pytest.raises(InputError, match="below 170 deg"):  # refused before any GL context is made
        vc.MastCameraRenderer(run, 320)
    # a very wide or very tall view keeps its shape within the size limits
    aspect = np.tan(np.radians(169) / 2) / np.tan(np.radians(30))
    w, h = vc.image_size(320, aspect)
    assert w == vc.MAX_IMAGE_SIDE and abs(w / h - aspect) < 0.01 * aspect
    w, h = vc.image_size(320, 1 / aspect)
    assert w == vc.MIN_IMAGE_SIDE and h <= vc.MAX_IMAGE_SIDE
    monkeypatch.setattr(vc, "camera_settings", lambda run: ((np.radians(120), np.radians(60)), (0.5, 30.0)))
    try:
        r = vc.MastCameraRenderer(run, 320)
    except InputError as exc:
        if "EGL" not in str(exc):
            raise
        pytest.skip("no EGL here")
    assert (r.width, r.height) == (960, 320) and r.render(float(run.cam_t[0])).shape == (320, 960, 3)
    r.close()
