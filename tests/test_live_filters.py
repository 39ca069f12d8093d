"""Filters beside a running simulation (slam/live_events.py, slam/live_filters.py): the
same events as offline, the same Estimates, a live view of them, and ``run --online``."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import scenario
from rover_testbed.cli import main
from rover_testbed.errors import InputError
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import run_filter
from rover_testbed.slam.events import FrameEvent, PredictEvent, filter_events
from rover_testbed.slam.live_events import LiveEvents, frame_event
from rover_testbed.slam.live_filters import LiveFilters
from rover_testbed.slam.submap_size import ReadingsSoFar, readings_per_frame
from test_cli import _fails

# the paper's; frames off the grid; one tick; steps off the ticks (and frames off the grid); shorter than a tick
PERIODS = (0.2, 0.3, 0.05, 0.07, 0.02, 0.01)
TICK = 0.05  # s, the IMU's at 20 Hz


class EventRecorder:
    """A readings listener that makes the live events of several filter periods, noting
    when each came out (the tick's time) and how many readings each source held."""

    def start(self, run):
        self.sources = {p: (LiveEvents(run.start_time, p, run.geometry.wheel_radius), []) for p in PERIODS}
        self.when = {p: [] for p in PERIODS}
        self.held = {p: 0 for p in PERIODS}

    def tick(self, t, gyro, enc_angles, frame):
        ev = None if frame is None else frame_event(frame)
        for p, (source, out) in self.sources.items():
            new = source.push(t, gyro, enc_angles, ev)
            out += new
            self.when[p] += [t] * len(new)
            self.held[p] = max(self.held[p], len(source._t))


def same_event(a, b) -> bool:
    if type(a) is not type(b) or a.t != b.t:
        return False
    if isinstance(a, FrameEvent):
        return a.index == b.index and all(np.array_equal(x, y) for x, y in ((a.mast, b.mast), (a.ids, b.ids), (a.z, b.z)))
    sa, sb = a.step, b.step
    return (a.record == b.record and (sa.t_start, sa.t_end) == (sb.t_start, sb.t_end)
            and all(np.array_equal(x, y) for x, y in ((sa.dt, sb.dt), (sa.v, sb.v), (sa.omega, sb.omega),
                                                      (sa.spans, sb.spans))))


@pytest.mark.parametrize("duration", [13.0, 1.0])  # 1 s: the shortest Run, whose last step ends at its end
def test_live_events_are_the_finished_runs_events_bit_for_bit(duration):
    rec = EventRecorder()
    run = simulate(scenario(duration_s=duration), readings=rec)
    for period, (source, live) in rec.sources.items():
        live = live + source.close()
        offline = list(filter_events(run, period))
        assert len(live) == len(offline), period
        assert all(same_event(a, b) for a, b in zip(offline, live)), period
        # each filter step as soon as the reading at its end is in (and the second reading,
        # which gives the first its speed), and the readings held bounded
        for ev, t in zip(live, rec.when[period]):
            if isinstance(ev, PredictEvent) and ev.record:
                due = max(TICK * np.ceil(ev.t / TICK - 1e-6), 2 * TICK)
                assert abs(t - due) < 1e-9, (period, ev.t, t)
        assert rec.held[period] <= 3 * max(period, TICK) / TICK + 3, period  # not the Run's 20 a second
    if duration > 1:
        for period, (_, live) in rec.sources.items():
            assert any(isinstance(ev, PredictEvent) and not ev.record for ev in live) == (period in (0.3, 0.07))


def test_live_events_refuse_readings_apart_or_out_of_order():
    source = LiveEvents(0.0, 0.2, 0.2)
    with pytest.raises(ValueError, match="together"):
        source.push(0.05, np.ones(3))
    for k in range(1, 6):
        source.push(0.05 * k, np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="out of time order"):
        source.push(0.05, np.ones(3), np.ones(4))
    for t in (0.1, 0.2):  # their step (to 0.2 s) was handed out
        late = FrameEvent(t, 0, np.zeros(2), np.zeros(0, np.int32), np.zeros((0, 3)))
        with pytest.raises(ValueError, match=f"camera frame at {t} s"):
            source.push(0.3, np.ones(3), np.ones(4), late)


class Clocked:
    """A readings listener passing the readings on to ``inner``, keeping the tick's time."""

    def __init__(self, inner):
        self.inner, self.now = inner, None

    def start(self, run):
        self.inner.start(run)

    def tick(self, t, gyro, enc_angles, frame):
        self.now = t
        self.inner.tick(t, gyro, enc_angles, frame)


@pytest.fixture(scope="module")
def online():
    """60 s of the paper scenario with the three filters beside it (submaps of 20, the
    body-fixed filter at its own period) and what the live view was given, with the tick
    at which each step's estimate came out."""
    settings = {"submap": {"submap_size": 20}, "bodyfixed": {"submap_size": 20, "period": 0.3}}
    steps, frames = [], []
    live = LiveFilters(["ekf", "submap", "bodyfixed"], settings, on_step=lambda *a: steps.append(a + (clock.now,)),
                       on_frame=lambda *a: frames.append(a))
    clock = Clocked(live)
    run = simulate(scenario(duration_s=60.0), readings=clock)
    return run, settings, live.finish(run), steps, frames


@pytest.mark.parametrize("name", ["ekf", "submap", "bodyfixed"])
def test_filters_beside_the_simulation_give_the_offline_estimates(online, name):
    run, settings, estimates, _, _ = online
    offline, live = run_filter(run, name, settings.get(name)), estimates[name]
    for field in ("t", "pose", "pose_cov", "landmarks_in_state", "features_added", "readings_used", "landmark_ids",
                  "landmark_pos", "landmark_cov", "seen_frame", "seen_landmark", "seen_pos", "seen_cov"):
        assert np.array_equal(getattr(offline, field), getattr(live, field)), field
    assert live.settings == offline.settings and live.run_fingerprint == run.fingerprint
    assert np.all(live.step_wall_time > 0)
    if name != "ekf":
        assert live.landmarks_in_state.max() < offline.features_added[-1]  # submaps were joined


def test_the_live_view_gets_each_step_and_frame_as_the_estimates_have_them(online):
    run, _, estimates, steps, frames = online
    for name, est in estimates.items():
        mine = [s for s in steps if s[0] == name]
        assert [s[1] for s in mine] == est.t.tolist()
        assert np.array_equal(np.array([s[2] for s in mine]), est.pose)
        assert np.array_equal(np.array([s[3] for s in mine]), est.pose_cov)
        assert [s[4] for s in mine] == est.landmarks_in_state.tolist()
        # each as soon as its frames are in: in the tick its end falls in, not a step later
        assert all(abs(s[-1] - TICK * np.ceil(s[1] / TICK - 1e-6)) < 1e-9 for s in mine), name
        seen = [f for f in frames if f[0] == name]
        assert len(seen) == len(run.cam_t)
        assert np.array_equal(np.concatenate([f[2] for f in seen]), est.seen_landmark)


def test_the_online_default_submap_size_counts_the_frames_so_far():
    so_far = ReadingsSoFar()
    assert so_far.value == 0.0
    for n in (5, 0, 9, 7, 1):
        so_far.add(n)
    assert so_far.value == 6.0  # the frames with readings: 1, 5, 7, 9
    run = simulate(scenario(duration_s=30.0))
    live = LiveFilters(["submap"])
    run_live = simulate(scenario(duration_s=30.0), readings=live)
    est = live.finish(run_live)["submap"]
    flt = live.steps["submap"].filter
    assert flt._per_frame.value == readings_per_frame(run)  # every frame's median, once they are in
    assert est.features_added[-1] > flt.submap_size > 10  # it joined, at the frames rule's size


def test_only_built_in_filters_run_beside_the_simulation(capsys):
    with pytest.raises(InputError, match="only the built-in filters"):
        LiveFilters(["ekf", "examples/dead_reckoning.py:DeadReckoning"])
    spec = "examples/dead_reckoning.py:DeadReckoning"
    _fails(capsys, ["run", "--online", "--duration", "2", "--filters", f"ekf,{spec}"], None,
           f"--filters: {spec}: with --online, only the built-in filters")


def test_run_online_refuses_a_map_too_large_before_it_simulates(capsys):
    err = _fails(capsys, ["run", "--online", "--duration", "2", "--landmarks", "20000", "--filters", "submap"], None,
                 "--online: filter 'submap': 20000 landmarks in the world")
    assert "scenario" not in err and "run the filters on the finished Run" in err


def test_live_filters_refuse_a_filter_named_twice_or_settings_for_one_not_named():
    with pytest.raises(InputError, match="named more than once"):
        LiveFilters(["ekf", "bodyfixed", "ekf"])
    with pytest.raises(InputError, match="settings for 'bodyfixd', not among the filters"):
        LiveFilters(["ekf", "bodyfixed"], {"bodyfixd": {"submap_size": 10}})


@pytest.mark.parametrize("other", ["seed", "shorter"])
def test_live_filters_finish_refuses_a_run_other_than_the_one_simulated(other):
    live = LiveFilters(["ekf"])
    simulate(scenario(duration_s=4.0), readings=live)
    wrong = simulate(scenario(duration_s=4.0, seed=7) if other == "seed" else scenario(duration_s=3.0))
    with pytest.raises(InputError, match="not the one simulated beside these filters"):
        live.finish(wrong)


def test_a_live_filters_object_runs_one_simulation_after_another():
    live = LiveFilters(["ekf"])
    first = simulate(scenario(duration_s=4.0), readings=live)
    a = live.finish(first)["ekf"]
    second = simulate(scenario(duration_s=6.0), readings=live)
    b = live.finish(second)["ekf"]
    assert np.array_equal(a.pose, run_filter(first, "ekf").pose) and np.array_equal(b.pose, run_filter(second, "ekf").pose)
    with pytest.raises(RuntimeError, match="no simulation to finish"):
        live.finish(second)
    with pytest.raises(InputError, match="no filter step fits"):
        simulate(scenario(duration_s=2.0), readings=LiveFilters(["ekf"], {"ekf": {"period": 3.0}}))


def test_a_filter_that_diverges_online_diverges_as_offline():
    class BadGyro:
        """Passes the readings on, the gyro NaN at tick 100 (t = 5 s)."""

        def __init__(self, inner):
            self.inner = inner

        def start(self, run):
            self.inner.start(run)

        def tick(self, t, gyro, enc_angles, frame):
            if gyro is not None and abs(t - 5.0) < 1e-9:
                gyro = np.full(3, np.nan)
            self.inner.tick(t, gyro, enc_angles, frame)

    live = LiveFilters(["ekf", "bodyfixed"], {"bodyfixed": {"submap_size": 20}})
    run = simulate(scenario(duration_s=12.0), readings=BadGyro(live))
    online = live.finish(run)
    run.imu_gyro[99] = np.nan  # the reading at t = 5 s
    for name, est in online.items():
        offline = run_filter(run, name, live.settings[name])
        assert est.diverged and offline.diverged and est.message == offline.message
        assert np.array_equal(est.t, offline.t) and np.array_equal(est.pose, offline.pose)


def test_run_online_prints_the_table_and_says_when_the_default_size_can_differ(tmp_path, capsys):
    import json

    report = tmp_path / "r.json"
    assert main(["run", "--online", "--duration", "40", "--quiet", "--filters", "ekf,bodyfixed",
                 "--report", str(report)]) == 0
    out = capsys.readouterr().out
    assert "max pos error norm" in out and "note: online, the default submap size of bodyfixed" in out
    assert "the filters beside it included" in out
    saved = json.loads(report.read_text())
    assert saved["online"] is True and any("default submap size of bodyfixed" in n for n in saved["notes"])
    assert main(["run", "--online", "--duration", "40", "--quiet", "--filters", "ekf,bodyfixed",
                 "--set", "bodyfixed.submap_size=30"]) == 0
    out = capsys.readouterr().out
    assert "default submap size" not in out and "note: online, the wall times" in out
    assert main(["run", "--online", "--duration", "10", "--quiet", "--filters", "bodyfixed"]) == 0
    assert "default submap size" not in capsys.readouterr().out  # no submap joined in 10 s: no difference


def test_the_filters_estimates_stream_live_while_the_rover_drives(tmp_path):
    from rover_testbed.metrics import pose_errors
    from rover_testbed.viz import live as vl
    from rover_testbed.viz import recording as vr
    from test_viz import column, read_rrd

    rec = vr.new_recording()
    rec.save(str(tmp_path / "live.rrd"))
    # a period shorter than a tick; the heading crosses +-180 deg on the way
    mine = []
    filters = LiveFilters(["ekf", "bodyfixed"], {"bodyfixed": {"submap_size": 20, "period": 0.02}},
                          on_step=lambda *a: mine.append(a[0]))
    run, logger = vl.simulate_live(rec, scenario(duration_s=20.0, path__heading_deg=175.0), filters=filters)
    estimates = filters.finish(run)
    rec.flush()
    assert np.ptp(run.truth_euler[:, 2]) > np.pi  # the yaw wrapped
    assert len(mine) == sum(len(e.t) for e in estimates.values()) and filters.on_step is not None  # still the caller's
    rec.disconnect()
    data = read_rrd(tmp_path / "live.rrd")
    for name, est in estimates.items():
        rows, t = column(data, f"/world/{name}/rover", "Transform3D:translation")
        np.testing.assert_allclose(t, est.t, atol=1e-9)
        np.testing.assert_allclose(np.array(rows).reshape(-1, 3), est.pose[:, :3], atol=1e-4)  # float32 in the file
        want = pose_errors(run, est).error
        for j, path in enumerate([f"position_error_m/{a}" for a in "xyz"] + [f"attitude_error_deg/{a}" for a in
                                                                             ("roll", "pitch", "yaw")]):
            errors, _ = column(data, f"/plots/{path}/{name}", "Scalars:scalars")
            scale = 1.0 if j < 3 else 180.0 / np.pi
            np.testing.assert_allclose([e[0] for e in errors], scale * want[:, j], atol=1e-9, err_msg=path)
        maps, _ = column(data, f"/world/{name}/landmarks", "Points3D:positions")
        assert len(maps) == len(run.cam_t)  # the map at every frame
        assert len(maps[0]) == len(run.frame_readings(0)[0])
        assert len(maps[-1]) == len(np.unique(est.seen_landmark))


def test_run_online_to_a_running_viewer_ends_cleanly(tmp_path, capsys):
    from test_viz import running_server

    rrd = tmp_path / "online.rrd"
    with running_server() as port:
        assert main(["run", "--online", "--duration", "6", "--quiet", "--filters", "ekf,submap",
                     "--connect", f"127.0.0.1:{port}", "--rrd", str(rrd)]) == 0
    assert "max pos error norm" in capsys.readouterr().out and rrd.stat().st_size > 100_000


def test_time_between_the_calls_is_not_the_filters(monkeypatch):
    """A step's wall time counts the filter's calls only: a clock that the event source
    moves on by 1 s an event, and nothing else, gives steps of no time."""
    import types

    from rover_testbed.slam import filter_steps

    now = [0.0]
    monkeypatch.setattr(filter_steps, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))
    run = simulate(scenario(duration_s=4.0))

    def slow_source():
        for ev in filter_events(run, 0.2):
            now[0] += 1.0  # the source's own time (a simulation, a reader)
            yield ev

    est = run_filter(run, "ekf", events=slow_source())
    assert len(est.t) == 20 and np.all(est.step_wall_time == 0.0)
