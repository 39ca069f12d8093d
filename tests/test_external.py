"""A user's own filter (``FILE.py:Class``, rover_testbed/slam/external.py), run and scored
like the built-in ones; examples/dead_reckoning.py is one."""

import json
import textwrap

import numpy as np
import pytest

from rover_testbed.cli import main
from rover_testbed.geometry import wrap_angle
from rover_testbed.metrics import summarize
from rover_testbed.paths import REPO_ROOT
from rover_testbed.slam import load_estimates, run_filter
from rover_testbed.slam.events import FrameEvent, filter_events

from test_cli import _fails

DEAD_RECKONING = f"{REPO_ROOT / 'examples' / 'dead_reckoning.py'}:DeadReckoning"


@pytest.fixture(scope="module")
def short_run():
    from rover_testbed.config import load_scenario
    from rover_testbed.sim.simulate import simulate

    s = load_scenario("paper")
    s.duration_s = 30.0
    return simulate(s)


@pytest.fixture(scope="module")
def run_file(tmp_path_factory, short_run):
    out = tmp_path_factory.mktemp("external") / "run.npz"
    short_run.save(out)
    return out


def _filter_file(tmp_path, body, name="mine.py"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(body))
    return path


def test_dead_reckoning_is_ekf_slam_without_the_camera(short_run):
    """Odometry alone through the plugin interface equals EKF-SLAM fed no camera frame:
    the same motion model, composed step by step there and pending here."""
    events = [ev for ev in filter_events(short_run, 0.2) if not isinstance(ev, FrameEvent)]
    ekf = run_filter(short_run, "ekf", events=events)
    dr = run_filter(short_run, DEAD_RECKONING, events=events)
    assert dr.filter_name == "deadreckoning" and not dr.diverged
    np.testing.assert_array_equal(dr.t, ekf.t)
    d = dr.pose - ekf.pose
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.abs(d).max() < 1e-9
    np.testing.assert_allclose(dr.pose_cov, ekf.pose_cov, rtol=1e-7, atol=1e-15)
    assert np.all(np.diff(np.trace(dr.pose_cov[:, :3, :3], axis1=1, axis2=2)) > 0)  # odometry only grows


def test_dead_reckoning_with_the_camera_ignores_it(short_run):
    dr = run_filter(short_run, DEAD_RECKONING)
    s = summarize(short_run, dr)
    assert s["readings_used"] == 0 and s["rejected_readings"] == 0 and s["features_in_state_cumulative"] == 0
    assert len(dr.landmark_ids) == 0 and len(dr.seen_landmark) == 0
    assert np.isfinite(s["nees_pose_mean"]) and s["position_error_max_norm_m"] > 0


WRAPPED_EKF = """
    from rover_testbed.slam.ekf import EkfSlam
    from rover_testbed.slam.settings import EkfSettings


    class WrappedEkf:
        "EKF-SLAM behind the plugin interface: its landmarks and counts go through it too."
        name = "wrapped"

        def __init__(self, run, settings):
            self.ekf = EkfSlam.from_run(run, EkfSettings(period=settings.period))

        def predict(self, dt, v, omega, spans):
            self.ekf.predict(dt, v, omega, spans)

        def update(self, mast, ids, z):
            st = self.ekf.update_frame(mast, ids, z)
            return st.added + st.updated

        def pose_estimate(self):
            return self.ekf.pose_estimate()

        def landmarks(self):
            return self.ekf.landmark_estimates()

        n_landmarks = property(lambda self: self.ekf.n_landmarks)
        features_added = property(lambda self: self.ekf.features_added)
        rejected = property(lambda self: self.ekf.rejected)
"""


def test_a_wrapped_ekf_gives_ekf_slams_estimates(short_run, tmp_path):
    """Every part of the Estimates goes through the interface unchanged: poses, the
    per-frame landmark record, the final map, the counters."""
    path = _filter_file(tmp_path, WRAPPED_EKF)
    ekf = run_filter(short_run, "ekf")
    own = run_filter(short_run, f"{path}:WrappedEkf")
    assert own.filter_name == "wrapped"
    np.testing.assert_allclose(own.pose, ekf.pose, rtol=0, atol=1e-9)
    np.testing.assert_allclose(own.pose_cov, ekf.pose_cov, rtol=1e-7, atol=1e-15)
    for field in ("landmarks_in_state", "features_added", "readings_used", "seen_frame", "seen_landmark",
                  "landmark_ids"):
        np.testing.assert_array_equal(getattr(own, field), getattr(ekf, field), err_msg=field)
    np.testing.assert_allclose(own.seen_pos, ekf.seen_pos, atol=1e-9)
    np.testing.assert_allclose(own.landmark_cov, ekf.landmark_cov, rtol=1e-7, atol=1e-15)
    assert own.rejected_readings == ekf.rejected_readings


def test_own_filter_on_the_command_line(run_file, tmp_path, capsys):
    """`slam` and `run` take FILE.py:Class beside the built-in names; `--set` uses its name;
    the Estimates it writes view, export and plot like the others'."""
    rep, est_path = tmp_path / "r.json", tmp_path / "dr.npz"
    assert main(["slam", str(run_file), "--filter", f"ekf,{DEAD_RECKONING}", "--report", str(rep), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "deadreckoning" in out.splitlines()[0]
    report = json.loads(rep.read_text())
    assert set(report["filters"]) == {"ekf", "deadreckoning"}
    loose = tmp_path / "loose.npz"
    assert main(["slam", str(run_file), "--filter", DEAD_RECKONING, "--out", str(est_path), "--quiet"]) == 0
    assert main(["slam", str(run_file), "--filter", DEAD_RECKONING, "--out", str(loose), "--quiet",
                 "--set", "deadreckoning.speed_sd=0.2"]) == 0
    tight, wide = load_estimates(est_path), load_estimates(loose)
    assert tight.settings["speed_sd"] == 0.05 and wide.settings["speed_sd"] == 0.2
    assert wide.pose_cov[-1, 0, 0] > 2 * tight.pose_cov[-1, 0, 0]
    tum = tmp_path / "dr.tum"
    assert main(["export", str(est_path), "--out", str(tum)]) == 0
    np.testing.assert_allclose(np.loadtxt(tum)[:, 1:4], tight.pose[:, :3], atol=1e-8)
    rrd = tmp_path / "dr.rrd"
    assert main(["view", str(run_file), str(est_path), "--rrd", str(rrd)]) == 0
    assert rrd.stat().st_size > 0
    capsys.readouterr()
    _fails(capsys, ["slam", str(run_file), "--filter", DEAD_RECKONING, "--set", "deadreckoning.bogus=1"],
           match="unknown filter setting(s) bogus")
    _fails(capsys, ["slam", str(run_file), "--filter", DEAD_RECKONING, "--set", "deadreckoning.speed_sd=-1"],
           match="'speed_sd' = -1")


GOOD = """
    import numpy as np

    class Mine:
        def __init__(self, run, settings):
            pass

        def predict(self, dt, v, omega, spans):
            pass

        def update(self, mast, ids, z):
            pass

        def pose_estimate(self):
            return np.zeros(6), np.eye(6)
"""


@pytest.mark.parametrize("body, cls, match", [
    (None, "Mine", "no file"),
    (GOOD, "Other", "has no class 'Other'"),
    (GOOD.replace("def update", "def upd"), "Mine", "has no method update"),
    (GOOD.replace("class Mine:", "class Mine:\n        name = 'ekf'"), "Mine", "is a built-in filter's"),
    (GOOD.replace("class Mine:", "class Mine:\n        name = 'a/b'"), "Mine", "its name 'a/b' must be"),
    (GOOD.replace("class Mine:", "class Mine:\n        Settings = dict"), "Mine", "must be a dataclass subclassing"),
    (GOOD.replace("return np.zeros(6), np.eye(6)", "return np.zeros(3), np.eye(3)"), "Mine",
     "must return a pose (6,) and its covariance (6, 6)"),
    (GOOD.replace("pass\n\n        def pose", "return 99\n\n        def pose"), "Mine", "update() returned 99"),
], ids=["no-file", "no-class", "no-method", "builtin-name", "bad-name", "bad-settings", "bad-pose", "bad-count"])
def test_bad_filter_is_one_line(run_file, tmp_path, capsys, body, cls, match):
    path = tmp_path / "absent.py" if body is None else _filter_file(tmp_path, body, f"f_{cls}_{len(body)}.py")
    rep = tmp_path / "r.json"
    _fails(capsys, ["slam", str(run_file), "--filter", f"{path}:{cls}", "--report", str(rep)], rep, match=match)


def test_bad_spec_and_module(capsys, run_file):
    for spec, match in (("nosuchpackage.filters:Mine", "no module nosuchpackage"), ("x.py:", "expected FILE.py:Class"),
                        ("nope", "unknown filter 'nope'")):
        _fails(capsys, ["slam", str(run_file), "--filter", spec], match=match)


def test_filter_that_raises_shows_its_own_traceback(run_file, tmp_path, capsys):
    """A bug in the user's filter: its traceback (its own frames only), then one line, exit 2."""
    path = _filter_file(tmp_path, GOOD.replace("def update(self, mast, ids, z):\n            pass",
                                               "def update(self, mast, ids, z):\n            return ids[99]"), "buggy.py")
    rep = tmp_path / "r.json"
    rep.write_text("GOOD")
    assert main(["slam", str(run_file), "--filter", f"{path}:Mine", "--report", str(rep), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback") and "buggy.py\", line 12, in update" in err and "IndexError" in err
    assert "rover_testbed" not in err.split("IndexError")[0].replace(str(path), "")  # none of our frames
    assert err.strip().splitlines()[-1].startswith("rover-testbed: error: filter 'mine': Mine.update() raised IndexError")
    assert rep.read_text() == "GOOD"
    broken = _filter_file(tmp_path, "def oops(:\n", "broken.py")
    assert main(["slam", str(run_file), "--filter", f"{broken}:Mine"]) == 2
    err = capsys.readouterr().err
    assert "SyntaxError" in err and "broken.py" in err and err.strip().splitlines()[-1].startswith(
        "rover-testbed: error: filter ") and "importing it raised SyntaxError" in err


def test_non_finite_pose_is_divergence(short_run, tmp_path):
    path = _filter_file(tmp_path, GOOD.replace("def predict(self, dt, v, omega, spans):\n            pass",
                                               "def predict(self, dt, v, omega, spans):\n            self.bad = True")
                        .replace("return np.zeros(6), np.eye(6)",
                                 "return np.full(6, np.nan if getattr(self, 'bad', False) else 0.0), np.eye(6)"),
                        "nan.py")
    est = run_filter(short_run, f"{path}:Mine")
    assert est.diverged and "pose estimate is not finite" in est.message and len(est.t) == 0


def test_two_classes_may_not_share_a_name(run_file, tmp_path, capsys):
    a = _filter_file(tmp_path, GOOD.replace("class Mine:", "class Mine:\n        name = 'twin'"), "a.py")
    b = _filter_file(tmp_path, GOOD.replace("class Mine:", "class Mine:\n        name = 'twin'"), "b.py")
    _fails(capsys, ["slam", str(run_file), "--filter", f"{a}:Mine,{b}:Mine"],
           match=f"'{a}:Mine' and '{b}:Mine' are both filters named 'twin'")
    # the same class typed twice runs once
    assert main(["slam", str(run_file), "--filter", f"{a}:Mine,{tmp_path}/./a.py:Mine", "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines()[0].split() == ["twin"]


def test_an_edited_filter_file_is_read_again(short_run, tmp_path):
    """In one Python session (a notebook), the file's new code runs: not a stale copy."""
    path = _filter_file(tmp_path, GOOD, "edited.py")
    first = run_filter(short_run, f"{path}:Mine")
    path.write_text(path.read_text().replace("np.eye(6)", "2 * np.eye(6)"))
    second = run_filter(short_run, f"{path}:Mine")
    assert first.pose_cov[0, 0, 0] == 1.0 and second.pose_cov[0, 0, 0] == 2.0


def test_a_class_object_is_a_filter(short_run):
    """From Python the class itself will do."""
    import importlib.util

    loader = importlib.util.spec_from_file_location("dead_reckoning_example", DEAD_RECKONING.rpartition(":")[0])
    module = importlib.util.module_from_spec(loader)
    import sys

    sys.modules["dead_reckoning_example"] = module
    loader.loader.exec_module(module)
    est = run_filter(short_run, module.DeadReckoning)
    assert est.filter_name == "deadreckoning" and len(est.t) == 150


def test_stress_with_own_filter_records_its_source(tmp_path, capsys):
    """A stress test of a user's filter: its cases score it; the plan records its file's
    hash, so an edited filter does not mix its cases with the old one's; the worst case's
    command names the file by its absolute path."""
    src = tmp_path / "dr.py"
    src.write_text((REPO_ROOT / "examples" / "dead_reckoning.py").read_text())
    folder = tmp_path / "stress"
    argv = ["stress", "--seeds", "2", "--jobs", "2", "--filters", f"ekf,{src}:DeadReckoning", "--out", str(folder),
            "--duration", "10", "--quiet"]
    assert main(argv) == 0
    plan = json.loads((folder / "plan.json").read_text())
    assert plan["filters"] == ["ekf", "deadreckoning"]
    assert plan["filter_sources"]["deadreckoning"]["spec"] == f"{src.resolve()}:DeadReckoning"
    report = json.loads((folder / "stress.json").read_text())
    assert report["completed"] == 2 and len(report["filters"]["deadreckoning"]["worst_cases"]) == 2
    assert f"--filters ekf,{src.resolve()}:DeadReckoning" in report["filters"]["deadreckoning"]["worst_cases"][0][
        "reproduce"]
    capsys.readouterr()
    src.write_text(src.read_text() + "\n# edited\n")
    _fails(capsys, argv[:2] + ["3"] + argv[3:], match="your filters' code (changed: deadreckoning)")
    # a spawned worker (macOS) loads the filter from the plan: run_case with the specs alone
    from rover_testbed.stress import run_case
    from rover_testbed.config import load_scenario

    s = load_scenario("rough")
    s.duration_s = 10.0
    case = run_case(s, 0, ["deadreckoning"], {}, False, [f"{src.resolve()}:DeadReckoning"])
    assert case["filters"]["deadreckoning"]["steps"] == 50
