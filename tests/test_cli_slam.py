"""`slam`, `run` and `table2` on the command line, and their bad-input cases."""

import dataclasses
import json

import numpy as np
import pytest

from rover_testbed.cli import main
from rover_testbed.slam import load_estimates

from test_cli import _fails

REPORT_FIELDS = ("position_error_max_m", "position_error_max_norm_m", "position_rmse_m", "attitude_error_max_deg",
                 "nees_pose_mean", "nees_pose_in_bounds_fraction", "features_in_state_cumulative",
                 "features_in_state_final", "rejected_readings", "diverged", "wall_time_s", "step_time_ms_median")


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("slam") / "run.npz"
    assert main(["simulate", "--duration", "30", "--quiet", "--out", str(out)]) == 0
    return out


def test_slam_writes_estimates_and_report(run_file, tmp_path, capsys):
    est_path, rep = tmp_path / "ekf.npz", tmp_path / "r.json"
    assert main(["slam", str(run_file), "--filter", "ekf", "--out", str(est_path), "--report", str(rep)]) == 0
    out = capsys.readouterr().out
    assert "max pos error norm" in out and "ekf" in out
    est = load_estimates(est_path)
    assert est.filter_name == "ekf" and len(est.t) == 150
    report = json.loads(rep.read_text())
    assert report["scenario"] == "paper" and report["seed"] == 0 and "version" in report
    fields = report["filters"]["ekf"]
    for key in REPORT_FIELDS:
        assert key in fields, key
    assert len(fields["position_error_max_m"]) == 3 and fields["diverged"] is False
    # estimates export to TUM
    tum = tmp_path / "ekf.tum"
    assert main(["export", str(est_path), "--format", "tum", "--out", str(tum)]) == 0
    rows = np.loadtxt(tum)
    np.testing.assert_allclose(rows[:, 1:4], est.pose[:, :3], atol=1e-8)


def test_run_compares_the_three_filters(tmp_path, capsys):
    rep = tmp_path / "r.json"
    assert main(["run", "--duration", "20", "--quiet", "--filters", "ekf,submap,bodyfixed", "--report", str(rep)]) == 0
    out = capsys.readouterr().out
    for name in ("ekf", "submap", "bodyfixed"):
        assert name in out
    report = json.loads(rep.read_text())
    assert set(report["filters"]) == {"ekf", "submap", "bodyfixed"}


def test_table2_writes_markdown_and_json(tmp_path, capsys):
    out = tmp_path / "t2"
    assert main(["table2", "--seeds", "2", "--duration", "20", "--quiet", "--out", str(out)]) == 0
    table = json.loads((out / "table2.json").read_text())
    assert set(table["filters"]) == {"ekf", "submap", "bodyfixed"}
    assert table["paper"]["ekf"]["time_s"] == 69.0
    st = table["filters"]["bodyfixed"]["position_error_max_m"]
    assert len(st["per_axis"]["median"]) == 3 and st["worst"] >= st["median"]
    per_seed = [max(r["filters"]["bodyfixed"]["position_error_max_m"]) for r in table["per_seed"]]
    assert (st["median"], st["worst"]) == (float(np.median(per_seed)), max(per_seed))  # each seed's worst axis first
    assert 0 < table["time_ratio_bodyfixed_over_ekf"]["median"]
    assert len(table["filters"]["ekf"]["mc_nees"]["bounds"]) == 2
    md = (out / "table2.md").read_text()
    assert "| max triaxial position error (m) | ≤ 1 | ≤ 0.5 |" in md
    assert "one run per filter and seed" in md
    import mujoco

    assert table["mujoco"] == mujoco.__version__ and f"MuJoCo {mujoco.__version__})" in md  # what made its Runs


def test_table2_in_one_world_or_a_world_per_seed(tmp_path, capsys):
    """In one world the guidance drives every seed along the same true trajectory (it
    steers on the truth), so the runs share their slip and the Monte Carlo bounds are said
    not to be a test; --new-worlds gives every seed its world, and the table says the runs
    are independent. Position and attitude have their own Monte Carlo NEES, 3 dof each."""
    from rover_testbed.config import load_scenario
    from rover_testbed.metrics import nees_bounds
    from rover_testbed.sim.simulate import simulate

    s = load_scenario("paper")
    s.duration_s = 8.0
    a, b = simulate(s), simulate(dataclasses.replace(s, seed=1))
    assert np.array_equal(a.truth_pos, b.truth_pos) and not np.array_equal(a.cam_z, b.cam_z)
    assert not np.array_equal(a.truth_pos, simulate(dataclasses.replace(s, seed=1, world_seed=1)).truth_pos)
    tables = {}
    for flag in ([], ["--new-worlds"]):
        out = tmp_path / ("new" if flag else "one")
        assert main(["table2", "--seeds", "2", "--seed", "3", "--duration", "8", "--quiet", "--out", str(out), *flag]) == 0
        tables[bool(flag)] = (json.loads((out / "table2.json").read_text()), (out / "table2.md").read_text())
    one, md_one = tables[False]
    new, md_new = tables[True]
    assert [r["world_seed"] for r in one["per_seed"]] == [s.world_seed] * 2 and one["new_worlds"] is False
    assert [r["world_seed"] for r in new["per_seed"]] == [3, 4] and new["new_worlds"] is True
    assert "are not a test here" in md_one and "seeds of sensor noise (3..4)" in md_one
    assert "the runs are independent" in md_new and "seeds of sensor noise and world (3..4)" in md_new
    for key, dof in (("mc_nees", 6), ("mc_nees_position", 3), ("mc_nees_attitude", 3)):
        mc = new["filters"]["ekf"][key]
        assert mc["dof"] == dof and mc["bounds"] == pytest.approx(list(nees_bounds(dof, 2)))
    row = next(line for line in md_new.splitlines() if line.startswith("| ekf |"))
    assert f"{new['filters']['ekf']['mc_nees_position']['mean']:.2f}, " in row
    _fails(capsys, ["table2", "--new-worlds", "--world-seed", "2", "--out", str(tmp_path / "x")], None,
           "--world-seed and --new-worlds")


def test_table2_with_worker_processes_gives_the_same_table(tmp_path):
    from rover_testbed.config import load_scenario
    from rover_testbed.table2 import table2

    s = load_scenario("paper")
    s.duration_s = 12.0

    def untimed(table):
        return [{name: {k: v for k, v in f.items() if "time" not in k} for name, f in r["filters"].items()}
                for r in table["per_seed"]]

    alone = table2(s, 3, tmp_path / "one", jobs=1, progress=False)
    pooled = table2(s, 3, tmp_path / "two", jobs=2, progress=False)
    assert pooled["seeds"] == alone["seeds"] == [0, 1, 2]
    assert untimed(pooled) == untimed(alone)


def test_table2_timing_runs_give_the_same_estimates(tmp_path):
    from rover_testbed.config import load_scenario
    from rover_testbed.table2 import run_seed

    s = load_scenario("paper")
    s.duration_s = 20.0
    once, thrice = run_seed(s, 0), run_seed(s, 0, timing_runs=3)
    for name in ("ekf", "submap", "bodyfixed"):
        a, b = once["filters"][name], thrice["filters"][name]
        assert a["position_error_max_m"] == b["position_error_max_m"]  # deterministic: same estimates
        assert a["nees_pose_mean"] == b["nees_pose_mean"]
        assert once["nees"][name] == thrice["nees"][name]


def test_unknown_filter(run_file, capsys, tmp_path):
    _fails(capsys, ["slam", str(run_file), "--filter", "kalman", "--out", str(tmp_path / "e.npz")], tmp_path / "e.npz", "kalman")
    _fails(capsys, ["run", "--filters", "ekf,nope", "--report", str(tmp_path / "r.json")], tmp_path / "r.json", "nope")


def test_run_of_the_wrong_version(run_file, capsys, tmp_path):
    with np.load(run_file) as npz:
        items = {k: npz[k] for k in npz.files}
    meta = json.loads(str(items["meta"]))
    meta["format_version"] = 0
    bad = tmp_path / "old.npz"
    np.savez(bad, **dict(items, meta=np.array(json.dumps(meta))))
    _fails(capsys, ["slam", str(bad), "--out", str(tmp_path / "e.npz")], tmp_path / "e.npz", "version 0")


def test_corrupt_estimates_file(capsys, tmp_path):
    bad = tmp_path / "est.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    _fails(capsys, ["export", str(bad), "--format", "tum", "--out", str(tmp_path / "e.tum")], tmp_path / "e.tum")
    _fails(capsys, ["table2", "--seeds", "0", "--out", str(tmp_path / "t")], None, "--seeds")
    _fails(capsys, ["table2", "--timing-runs", "0", "--out", str(tmp_path / "t")], None, "--timing-runs")


def test_run_records_and_view_and_figures(tmp_path, capsys):
    rrd, run_path = tmp_path / "r.rrd", tmp_path / "run.npz"
    assert main(["run", "--duration", "10", "--quiet", "--filters", "ekf", "--rrd", str(rrd), "--save-run", str(run_path)]) == 0
    assert rrd.stat().st_size > 100_000
    est = tmp_path / "ekf.npz"
    assert main(["slam", str(run_path), "--filter", "ekf", "--out", str(est)]) == 0
    rrd2 = tmp_path / "v.rrd"
    assert main(["view", str(run_path), str(est), "--rrd", str(rrd2)]) == 0
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(rrd2)).stream()}
    assert "/world/ekf/trajectory" in paths and "/world/terrain" in paths
    out = tmp_path / "figs"
    assert main(["figures", str(run_path), str(est), "--out", str(out)]) == 0
    assert len(list(out.glob("*.png"))) >= 7


def test_viewer_flags_fail_fast_without_a_viewer(tmp_path, capsys, monkeypatch):
    """On ports where nothing listens: --spawn first looks for a viewer on its port (9876,
    where the user's own viewer may be open: the run would stream to it, and to a listener
    that does not read, wait), so the test gives it a free one."""
    from test_viz import free_port

    from rover_testbed.viz import viewer

    monkeypatch.setattr(viewer.spawn_viewer, "__defaults__", (free_port(), *viewer.spawn_viewer.__defaults__[1:]))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    _fails(capsys, ["run", "--duration", "2", "--spawn", "--rrd", str(tmp_path / "r.rrd")], tmp_path / "r.rrd", "--spawn")
    _fails(capsys, ["run", "--duration", "2", "--connect", f"rerun+http://127.0.0.1:{free_port()}/proxy"], None,
           "--connect")
    _fails(capsys, ["run", "--duration", "2", "--rrd", str(tmp_path / "r.txt")], None, "--rrd")


def test_filter_settings_on_the_command_line(run_file, tmp_path, capsys):
    from rover_testbed.run import load_run

    rep, est = tmp_path / "r.json", tmp_path / "e.npz"
    assert main(["slam", str(run_file), "--filter", "submap", "--set", "submap.submap_size=12",
                 "--set", "submap.gate_probability=none", "--report", str(rep), "--out", str(est)]) == 0
    settings = load_estimates(est).settings  # what the filter ran with
    assert settings["submap_size"] == 12 and settings["gate_probability"] is None and settings["period"] == 0.2
    fields = json.loads(rep.read_text())["filters"]["submap"]
    per_frame = np.bincount(load_run(run_file).cam_frame).max()  # a submap closes on the frame that fills it
    assert fields["features_in_state_max"] <= 12 + per_frame
    _fails(capsys, ["slam", str(run_file), "--filter", "submap", "--set", "submap.submap_size=0"], None, "submap_size")
    _fails(capsys, ["slam", str(run_file), "--filter", "ekf", "--set", "ekf.nope=1"], None, "nope")
    _fails(capsys, ["slam", str(run_file), "--filter", "ekf", "--set", "submap.submap_size=3"], None, "submap")
    _fails(capsys, ["slam", str(run_file), "--filter", "ekf", "--set", "ekf.speed_sd=fast"], None, "fast")


def test_mc_nees_leaves_out_a_run_that_stopped_early():
    """A diverged filter keeps only the steps before it stopped: its short series is left
    out, instead of cutting every run to its length (which once made 273 read 7)."""
    from scipy.stats import chi2

    from rover_testbed.table2 import mc_nees

    full = [np.linspace(5.0, 7.0, 50), np.linspace(6.0, 8.0, 50)]
    mc = mc_nees(full + [np.full(10, 1e6)], [False, False, True])
    assert (mc["runs"], mc["left_out"], mc["steps"]) == (2, 1, 50)
    assert mc["mean"] == pytest.approx(np.mean(full))
    assert mc["bounds"] == pytest.approx(list(chi2.ppf([0.025, 0.975], 12) / 2))
    assert mc_nees([[], []], [False, False]) is None
    # a run that stopped is left out even when every run stopped
    assert mc_nees([np.full(10, 6.0), np.full(20, 1e6)], [False, True])["runs"] == 1
    assert mc_nees([np.full(20, 1e6)], [True]) is None


def test_mc_nees_counts_a_nees_beyond_the_float_range_outside_the_bounds():
    """A step's NEES beyond the float range (inf; a stress case file's 1.79769e+308) is a
    NEES, outside the bounds, not a step without one (None, nan); a mean beyond the float
    range is None (JSON has no inf); no numpy warning."""
    import json
    import warnings

    from rover_testbed.stress import NEES_BEYOND, _stored_nees
    from rover_testbed.table2 import mc_nees

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mc = mc_nees([[np.inf, 6.0, None], [6.0, 6.0, 6.0]], [False, False])
        assert (mc["steps"], mc["in_bounds_fraction"], mc["mean"]) == (2, 0.5, None)
        stored = [_stored_nees(v) for v in (np.inf, np.nan, 6.123456789)]
        assert stored == [NEES_BEYOND, None, 6.12346] and np.isfinite(NEES_BEYOND)
        mc = mc_nees([[stored[0], 6.0], [1e307, 6.0]], [False, False])  # finite values whose mean overflows
        assert (mc["steps"], mc["in_bounds_fraction"], mc["mean"]) == (2, 0.5, None)
        json.dumps(mc, allow_nan=False)


def test_mc_nees_counts_the_steps_within_both_bounds_and_skips_steps_without_a_nees():
    """Two runs, five steps; per-step means 1 (below chi2(12)/2's 2.20), 6 (within), 6,
    50 (above 11.67) and one step a run has no NEES for (nan): left out of the mean and
    the steps, 2 of the 4 others within the bounds."""
    from rover_testbed.table2 import mc_nees

    a = np.array([0.5, 5.0, 7.0, 40.0, np.nan])
    b = np.array([1.5, 7.0, 5.0, 60.0, 6.0])
    mc = mc_nees([a, b], [False, False])
    assert (mc["runs"], mc["steps"], mc["dof"]) == (2, 4, 6)
    assert 1.0 < mc["bounds"][0] < 6.0 < mc["bounds"][1] < 50.0
    assert mc["mean"] == pytest.approx((1.0 + 6.0 + 6.0 + 50.0) / 4)
    assert mc["in_bounds_fraction"] == 0.5


def _hand_results():
    """Three seeds' hand-made scores of two filters: body-fixed's worst axis is x (1, 3, 2 m),
    its in-bounds fraction 0.9, 0.5, 0.7, its mean NEES 5, 2.5, 10, its time 1, 3, 2 s against
    EKF-SLAM's 4 s."""
    out = []
    for seed, (err, frac, t_bf, nees) in enumerate([(1.0, 0.9, 1.0, 5.0), (3.0, 0.5, 3.0, 2.5), (2.0, 0.7, 2.0, 10.0)]):
        bf = {"position_error_max_norm_m": err, "nees_pose_in_bounds_fraction": frac, "wall_time_s": t_bf,
              "nees_pose_mean": nees,
              "position_error_max_m": [err, 0.1, 0.1], "attitude_error_max_deg": [0.3, 0.2, 0.1],
              "features_in_state_max": 10}
        ekf = dict(bf, wall_time_s=4.0, position_error_max_m=[9.0, 9.0, 9.0], attitude_error_max_deg=[8.0, 8.0, 8.0])
        bf["landmarks_estimated"] = (120, 150, 90)[seed]  # the complexity row names the largest final map
        out.append({"seed": seed, "filters": {"bodyfixed": bf, "ekf": ekf},
                    "nees": {"bodyfixed": [6.0, 6.0], "ekf": [6.0, 6.0]}})
    return out


def test_table2_aggregates_median_and_worst_and_puts_them_in_their_rows():
    from scipy.stats import chi2

    from rover_testbed.table2 import aggregate, to_markdown

    table = aggregate(_hand_results(), filters=("ekf", "bodyfixed"))
    bf = table["filters"]["bodyfixed"]
    assert bf["position_error_max_norm_m"] == {"median": 2.0, "worst": 3.0}
    assert bf["nees_pose_in_bounds_fraction"] == {"median": 0.7, "worst": 0.5}  # lower is worse
    assert bf["nees_pose_mean"] == {"median": 5.0, "worst": 2.5}  # farthest from 6: 2.4x below it, 10 is 1.7x above
    assert table["time_ratio_bodyfixed_over_ekf"] == {"median": 0.5, "worst": 0.75, "runs": 3}
    assert bf["time_s"] == bf["wall_time_s"] == {"median": 2.0, "worst": 3.0}  # the paper's name too
    assert bf["features_in_state"] == bf["features_in_state_cumulative"]
    assert bf["complexity"] == "O(n^2) per update, n <= 10 landmarks; a join O(N^2 s), N <= 150, s landmarks shared"
    assert bf["mc_nees"]["bounds"] == pytest.approx(list(chi2.ppf([0.025, 0.975], 18) / 3))
    rows = {line.split(" | ")[0]: line.split(" | ")[3:] for line in to_markdown(table).splitlines()}
    assert rows["| max triaxial position error (m)"] == ["9 / 9", "2 / 3 |"]  # the ekf, bodyfixed columns
    assert rows["| max triaxial angle error (deg)"] == ["8 / 8", "0.3 / 0.3 |"]


def test_table2_writes_a_monte_carlo_nees_beyond_the_float_range():
    """aggregate() takes a caller's results too: a NEES whose mean is beyond the float range
    (None) or huge is written, not a TypeError or 16 digits."""
    from rover_testbed.table2 import aggregate, to_markdown

    results = _hand_results()
    for r, v in zip(results, (np.inf, 6.0, 6.0)):
        r["nees"]["bodyfixed"] = [v, 6.0]
        r["nees"]["ekf"] = [3e15, 3e15]
    table = aggregate(results, filters=("ekf", "bodyfixed"))
    assert table["filters"]["bodyfixed"]["mc_nees"]["mean"] is None
    text = to_markdown(table)
    assert "| bodyfixed | -, 50% of 2 in [" in text and "| ekf | 3e+15, 0% of 2 in [" in text


def test_a_diverged_run_is_left_out_of_the_times_and_the_ratio():
    from rover_testbed.table2 import aggregate, to_markdown

    results = _hand_results()
    results[1]["filters"]["bodyfixed"]["diverged"] = True  # its 3 s are of the steps before it stopped
    table = aggregate(results, filters=("ekf", "bodyfixed"))
    bf = table["filters"]["bodyfixed"]
    assert table["time_ratio_bodyfixed_over_ekf"] == {"median": 0.375, "worst": 0.5, "runs": 2}
    assert bf["wall_time_s"] == {"median": 1.5, "worst": 2.0} and bf["diverged_runs"] == 1
    assert bf["position_error_max_norm_m"] == {"median": 2.0, "worst": 3.0}  # its errors so far still count
    assert "Diverged runs (bodyfixed: 1)" in to_markdown(table)


def test_new_worlds_on_a_heightmap_say_the_ground_stays():
    """A world per seed changes a heightmap scenario's landmarks only: table2 and stress
    say so rather than claim other terrain."""
    from rover_testbed.stress_report import make_report, to_markdown as stress_markdown
    from rover_testbed.table2 import aggregate, to_markdown

    table = dict(aggregate(_hand_results(), filters=("ekf", "bodyfixed")), new_worlds=True)
    assert "world of its own (terrain, rocks and landmarks, and so the wheel slip)" in to_markdown(table)
    table["heightmap"] = True
    assert "world of its own (landmarks (the ground is the heightmap file's in every world), and so" in to_markdown(table)
    plan = {"scenario": "hm", "duration_s": 2.0, "world_seed": None, "new_worlds": True, "filters": [],
            "reproduce": None}
    assert "(terrain, rocks and landmarks seeded by" in stress_markdown(make_report(plan, []))
    plan["heightmap_sha256"] = "0" * 64
    assert "the ground is the heightmap file's in every world" in stress_markdown(make_report(plan, []))



def test_one_seed_is_said_as_one():
    from rover_testbed.table2 import aggregate, to_markdown

    one = _hand_results()[:1]
    table = aggregate(one, filters=("ekf", "bodyfixed"))
    assert f"one seed of sensor noise (seed {one[0]['seed']}); our cells" in to_markdown(table)


def test_timing_runs_keep_each_filters_fastest_run(monkeypatch):
    """With three timing runs taking 3, 1 and 2 s, the table's time is the 1 s run's."""
    import dataclasses

    from conftest import scenario

    from rover_testbed import slam
    from rover_testbed.table2 import run_seed

    real, scripted = slam.run_filter, iter([3.0, 1.0, 2.0])

    def timed(*args, **kwargs):
        est = real(*args, **kwargs)
        return dataclasses.replace(est, step_wall_time=np.full(len(est.t), next(scripted) / len(est.t)))

    monkeypatch.setattr(slam, "run_filter", timed)
    out = run_seed(scenario(duration_s=4.0), 0, ("ekf",), timing_runs=3)
    assert out["filters"]["ekf"]["wall_time_s"] == pytest.approx(1.0)


def test_table2_with_a_worker_that_dies_says_so_in_one_line(tmp_path, capsys, monkeypatch):
    """A dead worker stops table2 at once (it has nothing to resume), and the line blames
    the worker, not the scenario."""
    import os
    import signal

    from rover_testbed import table2 as table2_mod

    real = table2_mod.run_seed

    def dies_on_seed_1(scenario, seed, *rest, **kwargs):  # forked workers inherit the patch
        if seed == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(scenario, seed, *rest, **kwargs)

    monkeypatch.setattr(table2_mod, "run_seed", dies_on_seed_1)
    out = tmp_path / "t2"
    err = _fails(capsys, ["table2", "--seeds", "2", "--jobs", "2", "--duration", "4", "--quiet", "--out", str(out)],
                 match="rover-testbed: error: a worker process died (killed by SIGKILL")
    assert "before every seed was done" in err and "resumes" not in err
    assert not out.exists()


def test_a_label_compares_one_filter_under_two_settings(tmp_path, capsys):
    """figures and view refuse two Estimates of one name: --label names one of them."""
    run, loose, plain, rep = (tmp_path / n for n in ("r.npz", "loose.npz", "plain.npz", "r.json"))
    assert main(["simulate", "--duration", "6", "--landmarks", "50", "--out", str(run), "--quiet"]) == 0
    assert main(["slam", str(run), "--out", str(plain), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["slam", str(run), "--label", "ekf-loose", "--set", "ekf.speed_sd=0.2", "--out", str(loose),
                 "--report", str(rep), "--quiet"]) == 0
    assert "ekf-loose" in capsys.readouterr().out.splitlines()[0]
    report = json.loads(rep.read_text())["filters"]
    assert list(report) == ["ekf-loose"] and report["ekf-loose"]["settings"]["speed_sd"] == 0.2
    assert report["ekf-loose"]["label_of"] == "ekf"  # which filter ran
    assert load_estimates(loose).filter_name == "ekf-loose" and load_estimates(loose).label_of == "ekf"
    assert load_estimates(plain).label_of is None
    assert main(["view", str(run), str(plain), str(loose), "--rrd", str(tmp_path / "v.rrd")]) == 0
    for label, why in (("submap", "another filter's name"), ("BodyFixed", "another filter's name"),
                       ("a b", "a letter, then"), ("truth", "part of the recording")):
        _fails(capsys, ["slam", str(run), "--label", label], None, why)
    _fails(capsys, ["slam", str(run), "--filter", "ekf,submap", "--label", "x"], None, "give one --filter")
