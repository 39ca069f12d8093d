"""A user's own filter (``FILE.py:Class``, rover_testbed/slam/external.py), run and scored
like the built-in ones; examples/dead_reckoning.py is one."""

import dataclasses
import hashlib
import json
import re
import sys
import textwrap

import numpy as np
import pytest

from rover_testbed.cli import main
from rover_testbed.geometry import wrap_angle
from rover_testbed.metrics import summarize
from rover_testbed.paths import REPO_ROOT
from rover_testbed.run import load_run as load_run_file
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


def test_dead_reckoning_prepared_ahead_is_dead_reckoning_step_by_step(short_run, monkeypatch):
    """Its prepare() computes every step's increment in one pass, and every predict takes
    its step from there (the inputs it gets are copies); fed the events one by one (an
    online source: nothing prepared) it computes each as it comes: the same poses."""
    from rover_testbed.slam import motion
    from rover_testbed.slam.events import PredictEvent

    taken, real_take = [], motion.IncrementsAhead.take
    monkeypatch.setattr(motion.IncrementsAhead, "take", lambda self, *a: taken.append(real_take(self, *a)) or taken[-1])
    ahead = run_filter(short_run, DEAD_RECKONING)
    steps = sum(isinstance(ev, PredictEvent) for ev in filter_events(short_run, 0.2))
    assert taken == list(range(steps))  # each prepared step, in order, none missed
    online = run_filter(short_run, DEAD_RECKONING, events=iter(list(filter_events(short_run, 0.2))))
    np.testing.assert_allclose(ahead.pose, online.pose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ahead.pose_cov, online.pose_cov, rtol=1e-12, atol=1e-18)


def test_dead_reckoning_with_the_camera_ignores_it(short_run):
    dr = run_filter(short_run, DEAD_RECKONING)
    s = summarize(short_run, dr)
    assert s["readings_used"] == 0 and s["rejected_readings"] == 0 and s["features_in_state_cumulative"] == 0
    assert len(dr.landmark_ids) == 0 and len(dr.seen_landmark) == 0
    assert np.isfinite(s["nees_pose_mean"]) and s["position_error_max_norm_m"] > 0


MAP_LOCALISATION = f"{REPO_ROOT / 'examples' / 'map_localisation.py'}:MapLocalisation"


def test_a_prior_map_is_the_true_one_with_its_sd_of_error(short_run, tmp_path):
    """`prior_map_sd` gives a filter a surveyed map: the true landmarks with that SD of
    Gaussian error per axis, the same for the same Run, another for another noise seed;
    without it there is none."""
    from rover_testbed.slam.sensor_log import SensorLog

    assert SensorLog.of(short_run).prior_map is None
    a, b = SensorLog.of(short_run, 0.5), SensorLog.of(short_run, 0.5)
    np.testing.assert_array_equal(a.prior_map, b.prior_map)
    err = a.prior_map - short_run.landmarks
    assert a.prior_map_sd == 0.5 and abs(err.std() - 0.5) < 0.05 and abs(err.mean()) < 0.05  # 600 draws
    other = dataclasses.replace(short_run, seed=short_run.seed + 1)
    assert not np.allclose(SensorLog.of(other, 0.5).prior_map, a.prior_map)
    with pytest.raises(ValueError):
        a.prior_map[0, 0] = 1.0  # read-only


def test_map_localisation_uses_the_prior_map(run_file, capsys):
    """The example localises on the prior map: on 150 s of the paper circle, well closer to
    the truth than dead reckoning on the same readings (0.18 against 0.42 m), and about
    consistent (mean NEES 5.2)."""
    from rover_testbed.config import load_scenario
    from rover_testbed.sim.simulate import simulate

    s = load_scenario("paper")
    s.duration_s = 150.0
    run = simulate(s)
    dr = summarize(run, run_filter(run, DEAD_RECKONING))
    on_map = summarize(run, run_filter(run, MAP_LOCALISATION, {"prior_map_sd": 0.05}))
    assert on_map["readings_used"] > 0 and on_map["position_error_max_norm_m"] < 0.6 * dr["position_error_max_norm_m"]
    assert 3 < on_map["nees_pose_mean"] < 9
    _fails(capsys, ["slam", str(run_file), "--filter", MAP_LOCALISATION, "--set", "maploc.prior_map_sd=none"],
           match="map localisation needs a map")
    _fails(capsys, ["slam", str(run_file), "--filter", DEAD_RECKONING, "--set", "deadreckoning.prior_map_sd=-1"],
           match="'prior_map_sd' = -1: must be within 0 to 1e+06 m")


WRAPPED_EKF = """
    from dataclasses import dataclass

    from rover_testbed.slam.external import FilterSettings
    from rover_testbed.slam.ekf import EkfSlam
    from rover_testbed.slam.settings import EkfSettings


    class WrappedEkf:
        "EKF-SLAM behind the plugin interface: its landmarks and counts go through it too."
        name = "wrapped"

        @dataclass(frozen=True)
        class Settings(EkfSettings, FilterSettings):
            pass

        def __init__(self, run, settings):
            self.ekf = EkfSlam.from_run(run, settings)  # --set wrapped.speed_sd=... reaches it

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
    # its settings are EKF-SLAM's: a changed one reaches the wrapped filter, as it does ekf
    loose = run_filter(short_run, f"{path}:WrappedEkf", {"speed_sd": 1.0})
    assert loose.settings["speed_sd"] == 1.0
    np.testing.assert_allclose(loose.pose, run_filter(short_run, "ekf", {"speed_sd": 1.0}).pose, rtol=0, atol=1e-9)
    assert np.abs(loose.pose - ekf.pose).max() > 1e-3


def test_a_wrapper_passing_its_steps_to_the_wrapped_prepare_is_told_why_not(short_run, tmp_path):
    """prepare(steps) gets StepInputs, without the frames the built-in filters' prepare
    needs: passing them on raised nothing and prepared nothing."""
    from rover_testbed.errors import UserFilterFailed

    path = _filter_file(tmp_path, WRAPPED_EKF.replace(
        "        def pose_estimate(self):", "        def prepare(self, steps):\n            self.ekf.prepare(steps)\n\n"
        "        def pose_estimate(self):"))
    with pytest.raises(UserFilterFailed, match="prepare.. takes the filter events .* not StepInput"):
        run_filter(short_run, f"{path}:WrappedEkf")


def test_a_wrapped_ekf_on_a_stereo_run_takes_the_camera_limits_from_its_sensor_log(tmp_path):
    """A stereo range noise needs the camera's range limits for new landmarks: a user's filter
    that builds EKF-SLAM from its SensorLog (no scenario text) gets them from it."""
    from conftest import scenario
    from rover_testbed.sim.simulate import simulate

    run = simulate(scenario("stereo", duration_s=20.0))
    own = run_filter(run, f"{_filter_file(tmp_path, WRAPPED_EKF)}:WrappedEkf")
    np.testing.assert_allclose(own.pose, run_filter(run, "ekf").pose, rtol=0, atol=1e-9)


def test_own_filter_on_the_command_line(run_file, tmp_path, capsys):
    """`slam` and `run` take FILE.py:Class beside the built-in names; `--set` uses its name;
    the Estimates it writes view, export and plot like the others'."""
    rep, est_path = tmp_path / "r.json", tmp_path / "dr.npz"
    assert main(["slam", str(run_file), "--filter", f"ekf,{DEAD_RECKONING}", "--report", str(rep), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "deadreckoning" in out.splitlines()[0]
    report = json.loads(rep.read_text())
    assert set(report["filters"]) == {"ekf", "deadreckoning"}
    digest = hashlib.sha256((REPO_ROOT / "examples" / "dead_reckoning.py").read_bytes()).hexdigest()
    from importlib.metadata import version

    # which code made the scores, and the installed packages it imports (numpy only)
    source = {"spec": DEAD_RECKONING, "sha256": digest, "packages": {"numpy": version("numpy")}}
    assert report["filters"]["deadreckoning"]["filter_source"] == source
    assert report["filters"]["ekf"]["filter_source"] is None
    loose = tmp_path / "loose.npz"
    assert main(["slam", str(run_file), "--filter", DEAD_RECKONING, "--out", str(est_path), "--quiet"]) == 0
    assert main(["slam", str(run_file), "--filter", DEAD_RECKONING, "--out", str(loose), "--quiet",
                 "--set", "deadreckoning.speed_sd=0.2"]) == 0
    tight, wide = load_estimates(est_path), load_estimates(loose)
    assert tight.filter_source == source
    assert tight.settings["speed_sd"] == 0.05 and wide.settings["speed_sd"] == 0.2
    assert wide.pose_cov[-1, 0, 0] > 2 * tight.pose_cov[-1, 0, 0]
    tum = tmp_path / "dr.tum"
    assert main(["export", str(est_path), "--out", str(tum)]) == 0
    np.testing.assert_allclose(np.loadtxt(tum)[:, 1:4], tight.pose[:, :3], atol=1e-8)
    rrd = tmp_path / "dr.rrd"
    assert main(["view", str(run_file), str(est_path), "--rrd", str(rrd)]) == 0
    assert rrd.stat().st_size > 0
    figs = tmp_path / "figs"
    assert main(["figures", str(run_file), str(est_path), "--out", str(figs)]) == 0
    assert (figs / "fig06_map_deadreckoning.png").stat().st_size > 0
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


SETTINGS_NO_DEFAULT = """import dataclasses
    from rover_testbed.slam.external import FilterSettings


    @dataclasses.dataclass(frozen=True, kw_only=True)
    class S(FilterSettings):
        gain: float


    class Mine:
        Settings = S"""
SETTINGS_ARRAY = SETTINGS_NO_DEFAULT.replace("gain: float", "gain: object = 1j")


@pytest.mark.parametrize("body, cls, match", [
    (None, "Mine", "no file"),
    (GOOD, "Other", "has no class 'Other'"),
    (GOOD.replace("def update", "def upd"), "Mine", "has no method update"),
    (GOOD.replace("class Mine:", "class Mine:\n        name = 'ekf'"), "Mine", "is a built-in filter's"),
    (GOOD.replace("class Mine:", "class Mine:\n        name = 'a/b'"), "Mine", "its name 'a/b' must be"),
    (GOOD.replace("class Mine:", "class Mine:\n        Settings = dict"), "Mine", "must be a @dataclasses.dataclass(frozen=True) subclassing"),
    (GOOD.replace("return np.zeros(6), np.eye(6)", "return np.zeros(3), np.eye(3)"), "Mine",
     "must return a pose (6,) and its covariance (6, 6)"),
    (GOOD.replace("pass\n\n        def pose", "return 99\n\n        def pose"), "Mine", "update() returned 99"),
    (GOOD.replace("class Mine:", "class Mine:\n        n_landmarks = 2**70"), "Mine", "its n_landmarks is 1180591620717411303424"),
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT), "Mine", "Settings' defaults: filter settings S:"),
    (GOOD.replace("class Mine:", SETTINGS_ARRAY), "Mine", "holds a value JSON cannot store as it is"),
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float", "gain: int = 10**5000")), "Mine",
     "(a dict that cannot be printed) holds a value JSON cannot store"),  # its repr raises
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace(
        "gain: float", "gain: dict = dataclasses.field(default_factory=lambda: {1: 'a', '1': 'b'})")), "Mine",
     "holds a value JSON cannot store as it is"),  # two keys that JSON makes one
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float", "gain: str = '\\ud800'")), "Mine",
     "holds a value JSON cannot store as it is"),  # a lone surrogate: not UTF-8
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float", "gain: dict = dataclasses.field("
                                                             "default_factory=lambda: functools.reduce(lambda a, _: "
                                                             "{'a': a}, range(5000), 1))")
                  .replace("import dataclasses", "import dataclasses\n    import functools")), "Mine",
     "holds a value JSON cannot store as it is"),  # too deep to copy
    (GOOD.replace("def update(self, mast, ids, z):", "def update(self, mast):"), "Mine",
     "Mine.update(self, mast) must take (self, mast, ids, z)"),
    (GOOD.replace("class Mine:", "class Mine:\n        def landmarks(self):\n"
                                 "            return [-1], np.zeros((1, 3)), np.eye(3)[None]\n"), "Mine",
     "landmarks() gave id -1; the Run's landmarks are 0 to 199"),
    (GOOD.replace("class Mine:", "class Mine:\n        def landmarks(self):\n"
                                 "            return [200], np.zeros((1, 3)), np.eye(3)[None]\n"), "Mine",
     "landmarks() gave id 200; the Run's landmarks are 0 to 199"),  # one past the last
    (GOOD.replace("class Mine:", "class Mine:\n        def landmarks(self):\n"
                                 "            return [4, 4], np.zeros((2, 3)), np.stack([np.eye(3)] * 2)\n"), "Mine",
     "landmarks() must return distinct integer ids"),
    (GOOD.replace("class Mine:", "class Mine:\n        rejected = -3"), "Mine",
     "its rejected is -3; it must be a count (an int, 0 to 2**62) (in the final read-out, after t = 30.000 s)"),
    (GOOD.replace("return np.zeros(6), np.eye(6)", "return np.zeros(6) * 1j, np.eye(6)"), "Mine", "real numbers"),
    (GOOD.replace("class Mine:", "class Mine:\n        name = 'truth'"), "Mine", "its name 'truth' names part of the "
     "recording"),
    (GOOD.replace("np.eye(6)", "np.eye(6) + np.triu(np.ones((6, 6)), 1)"), "Mine", "covariance that is not symmetric"),
    (GOOD.replace("class Mine:", "class Mine:\n        def landmarks(self):\n"
                                 "            return [1], np.zeros((1, 3)), (np.eye(3) + np.triu(np.ones((3, 3)), 1))[None]\n"),
     "Mine", "landmarks() returned a covariance that is not symmetric"),
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("@dataclasses.dataclass(frozen=True, kw_only=True)\n    ", "")
                  .replace("gain: float", "gain: float = 1.0")), "Mine", "must be a @dataclasses.dataclass(frozen=True)"),
    (GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float", "period: float = 0.0\n\n"
                                                             "        def validate(self):\n            pass")),
     "Mine", "filter setting 'period' = 0.0: must be within 0.001 to 10000 s"),
    (GOOD.replace("class Mine:", "class Mine:\n        def prepare(self):\n            pass\n"), "Mine",
     "Mine.prepare(self) must take (self, steps)"),
    (GOOD.replace("class Mine:", "class Mine:\n        prepare = 3\n"), "Mine", "Mine.prepare is not a method"),
], ids=["no-file", "no-class", "no-method", "builtin-name", "bad-name", "bad-settings", "bad-pose", "bad-count",
        "huge-count", "settings-no-default", "settings-array", "settings-huge-int", "settings-colliding-keys",
        "settings-lone-surrogate", "settings-too-deep", "bad-signature", "landmark-id", "landmark-id-past-the-last",
        "landmark-ids-repeated", "bad-rejected", "complex-pose",
        "reserved-name", "asymmetric-cov", "asymmetric-landmark-cov", "settings-undecorated", "period-unchecked-by-its-validate",
        "prepare-signature", "prepare-not-a-method"])
def test_bad_filter_is_one_line(run_file, tmp_path, capsys, body, cls, match):
    path = tmp_path / "absent.py" if body is None else _filter_file(tmp_path, body, f"f_{cls}_{len(body)}.py")
    rep = tmp_path / "r.json"
    _fails(capsys, ["slam", str(run_file), "--filter", f"{path}:{cls}", "--report", str(rep)], rep, match=match)


def test_settings_not_frozen_say_so(run_file, tmp_path, capsys):
    """Python refuses the class itself (at import), with its own words: the line adds ours."""
    body = GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("frozen=True, kw_only=True", "kw_only=True")
                        .replace("gain: float", "gain: float = 1.0"))
    path = _filter_file(tmp_path, body, "unfrozen.py")
    assert main(["slam", str(run_file), "--filter", f"{path}:Mine"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "cannot inherit non-frozen dataclass from a frozen one; FilterSettings is frozen: decorate your " \
           "Settings with @dataclasses.dataclass(frozen=True)" in last
    (tmp_path / "helper.py").write_text("X = 1\n")
    path = _filter_file(tmp_path, GOOD.replace("class Mine:", "from . import helper\n\n    class Mine:"), "rel.py")
    assert main(["slam", str(run_file), "--filter", f"{path}:Mine"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(
        "a filter file is loaded as a script is: import a module beside it by its name (import helper)")


def test_bad_spec_and_module(capsys, run_file, tmp_path, monkeypatch):
    (tmp_path / "mine.txt").write_text(GOOD)
    monkeypatch.chdir(tmp_path)
    for spec, match in (("nosuchpackage.filters:Mine", "no module nosuchpackage"), ("x.py:", "expected FILE.py:Class"),
                        ("nope", "unknown filter 'nope'"), (f"{tmp_path}/mine.txt:Mine", "is not a .py file"),
                        (f"{tmp_path}:Mine", "is a folder"),
                        ("mine.txt:Mine", "mine.txt is not a .py file"),  # a file here, not a module 'mine'
                        ("a" * 300 + ".x:C", "no module " + "a" * 300 + ";")):  # a name no file system takes
        _fails(capsys, ["slam", str(run_file), "--filter", spec], match=match)


def test_a_package_filter_and_its_missing_import(capsys, run_file, tmp_path, monkeypatch):
    """module:Class from a package on sys.path; a module it imports that is missing is its
    fault, shown with its traceback, even where that module's name begins the package's."""
    pkg = tmp_path / "pkgs" / "rover_filters"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "mine.py").write_text(textwrap.dedent(GOOD))
    (pkg / "broken.py").write_text("import rover_f\n" + textwrap.dedent(GOOD))
    monkeypatch.syspath_prepend(str(tmp_path / "pkgs"))
    assert main(["slam", str(run_file), "--filter", "rover_filters.mine:Mine", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["slam", str(run_file), "--filter", "rover_filters.broken:Mine", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "broken.py\", line 1, in <module>" in err and "importlib" not in err
    assert err.strip().splitlines()[-1].endswith("importing it raised ModuleNotFoundError: No module named 'rover_f'")


def test_a_filter_file_imports_the_modules_beside_it(short_run, tmp_path):
    """While it loads; then its folder leaves sys.path (a glob.py there must not shadow the
    standard library's for the rest of the process)."""
    import sys

    (tmp_path / "sib").mkdir()
    (tmp_path / "sib" / "helpers.py").write_text("import numpy as np\n\ndef cov():\n    return 3 * np.eye(6)\n")
    path = _filter_file(tmp_path / "sib", GOOD.replace("import numpy as np", "import numpy as np\n    import helpers")
                        .replace("np.eye(6)", "helpers.cov()"), "mine_sib.py")
    est = run_filter(short_run, f"{path}:Mine")
    assert est.pose_cov[0, 0, 0] == 3.0
    assert str(tmp_path / "sib") not in sys.path


def test_the_modules_beside_it_are_part_of_its_code(short_run, tmp_path, capsys):
    """A module beside the filter's file that it uses (through another one too; names of
    their own: modules are shared by name in a process) is hashed
    with it and read again when it changes: its Estimates' source changes, a Python session
    runs the new code, and a stress test of the old one refuses it."""
    import time

    folder = tmp_path / "two"
    folder.mkdir()
    (folder / "scale_two.py").write_text("FACTOR = 3.0\n")
    (folder / "helpers_two.py").write_text("import numpy as np\nfrom scale_two import FACTOR\n\n\n"
                                       "def cov():\n    return FACTOR * np.eye(6)\n")
    path = _filter_file(folder, GOOD.replace("import numpy as np", "import numpy as np\n    from helpers_two import cov")
                        .replace("np.eye(6)", "cov()"), "uses.py")
    spec = f"{path}:Mine"
    first = run_filter(short_run, spec)
    assert first.pose_cov[0, 0, 0] == 3.0
    own = hashlib.sha256(path.read_bytes()).hexdigest()
    assert first.filter_source["sha256"] != own  # its own bytes and its modules'
    stress = ["stress", "--seeds", "1", "--filters", spec, "--out", str(tmp_path / "st"), "--duration", "3", "--quiet"]
    assert main(stress) == 0
    time.sleep(0.01)
    (folder / "scale_two.py").write_text("FACTOR = 5.0\n")  # two imports away
    second = run_filter(short_run, spec)
    assert second.pose_cov[0, 0, 0] == 5.0 and second.filter_source["sha256"] != first.filter_source["sha256"]
    capsys.readouterr()
    assert main(stress[:2] + ["2"] + stress[3:]) == 2
    assert "holds a stress test of another plan: your filters' code (changed: mine)" in capsys.readouterr().err


def test_a_package_beside_it_is_part_of_its_code_and_runs_from_the_bytes_hashed(short_run, tmp_path):
    """``from mylib.gain import SCALE`` with ``mylib/`` beside the file: every module of the
    package is hashed (an edit deep in it changes the filter's hash and is run), relative
    imports inside it work, and a folder without ``__init__.py`` is not part of it."""
    from rover_testbed.slam.user_code import _siblings

    folder = tmp_path / "pk"
    (folder / "mylib_pk" / "inner").mkdir(parents=True)
    (folder / "mylib_pk" / "loose").mkdir()
    (folder / "mylib_pk" / "__init__.py").write_text("from .inner.gain import SCALE\n")
    (folder / "mylib_pk" / "inner" / "__init__.py").write_text("")
    (folder / "mylib_pk" / "inner" / "gain.py").write_text("SCALE = 3.0\n")
    (folder / "mylib_pk" / "loose" / "notes.py").write_text("X = 1\n")
    (folder / "mylib_pk" / "__init__.py").write_text("from .inner.gain import SCALE\nfrom .loose import notes\n")
    path = _filter_file(folder, GOOD.replace("import numpy as np", "import numpy as np\n    from mylib_pk import SCALE")
                        .replace("np.eye(6)", "SCALE * np.eye(6)"), "uses_pk.py")
    assert list(_siblings(path.read_bytes(), folder)) == ["mylib_pk", "mylib_pk.inner", "mylib_pk.inner.gain"]
    first = run_filter(short_run, f"{path}:Mine")
    assert first.pose_cov[0, 0, 0] == 3.0
    assert sys.modules["mylib_pk.loose.notes"].X == 1  # the package's folder is its __path__: found as usual
    (folder / "mylib_pk" / "inner" / "gain.py").write_text("SCALE = 5.0\n")
    (folder / "mylib_pk" / "inner" / "__pycache__").mkdir(exist_ok=True)  # a stale cache is never read
    second = run_filter(short_run, f"{path}:Mine")
    assert second.pose_cov[0, 0, 0] == 5.0 and second.filter_source["sha256"] != first.filter_source["sha256"]
    (folder / "mylib_pk" / "loose" / "notes.py").write_text("X = 2\n")  # a namespace folder: found, not hashed
    assert run_filter(short_run, f"{path}:Mine").filter_source == second.filter_source


def test_a_module_beside_it_imported_inside_a_method_is_found_and_hashed(short_run, tmp_path):
    """An import inside a method runs after the file has loaded, when its folder is no
    longer on sys.path: it gets the hashed bytes all the same."""
    folder = tmp_path / "lazy"
    folder.mkdir()
    (folder / "lazy_gain.py").write_text("K = 4.0\n")
    body = GOOD.replace("            return np.zeros(6), np.eye(6)",
                        "            import lazy_gain\n            return np.zeros(6), lazy_gain.K * np.eye(6)")
    assert body != GOOD
    path = _filter_file(folder, body, "uses_lazy.py")
    first = run_filter(short_run, f"{path}:Mine")
    assert first.pose_cov[0, 0, 0] == 4.0
    (folder / "lazy_gain.py").write_text("K = 6.0\n")
    second = run_filter(short_run, f"{path}:Mine")
    assert second.pose_cov[0, 0, 0] == 6.0 and second.filter_source["sha256"] != first.filter_source["sha256"]


def test_a_module_two_filters_share_is_read_fresh_and_hashed_alike(short_run, tmp_path):
    """Two filters beside one module of constants (values without a module of their own):
    each load runs the module's bytes as they are now (an edit between the two loads is
    seen by the second, and by the first when next named), and each filter's hash is the
    same whichever was loaded first."""
    from rover_testbed.slam.user_code import _siblings

    folder = tmp_path / "shared"
    folder.mkdir()
    (folder / "consts_shared.py").write_text("K = 3.0\n")
    specs = []
    for cls in ("FA", "FB"):
        body = GOOD.replace("import numpy as np", "import numpy as np\n    from consts_shared import K").replace(
            "class Mine:", f"class {cls}:").replace("np.eye(6)", "K * np.eye(6)")
        specs.append(f"{_filter_file(folder, body, cls.lower() + '.py')}:{cls}")
    a1 = run_filter(short_run, specs[0])
    (folder / "consts_shared.py").write_text("K = 7.0\n")
    b1 = run_filter(short_run, specs[1])
    a2 = run_filter(short_run, specs[0])
    assert (a1.pose_cov[0, 0, 0], b1.pose_cov[0, 0, 0], a2.pose_cov[0, 0, 0]) == (3.0, 7.0, 7.0)
    b2 = run_filter(short_run, specs[1])  # loaded after the other this time: the same hash
    assert b2.filter_source == b1.filter_source and a2.filter_source != a1.filter_source
    # imports of a package (rover_testbed.slam.external beside slam/'s files) are no siblings
    assert _siblings(b"from rover_testbed.slam.external import FilterSettings\nimport os\n",
                     REPO_ROOT / "rover_testbed" / "slam") == {}


def test_static_methods_and_a_package_class_hash(tmp_path, monkeypatch):
    """A static predict is a method like any; a package's class is hashed by the file it is
    defined in, not the package's __init__.py that imports it."""
    import hashlib

    from rover_testbed.slam import use_filter
    from rover_testbed.slam.external import registered_class

    body = GOOD.replace("def predict(self, dt, v, omega, spans):", "@staticmethod\n        def predict(dt, v, omega, spans):")
    assert use_filter(f"{_filter_file(tmp_path, body, 'static.py')}:Mine") == "mine"
    pkg = tmp_path / "pk" / "mypkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .impl import Mine\n")
    (pkg / "impl.py").write_text(textwrap.dedent(GOOD))
    monkeypatch.syspath_prepend(str(tmp_path / "pk"))
    name = use_filter("mypkg:Mine")
    assert registered_class(name).sha256 == hashlib.sha256((pkg / "impl.py").read_bytes()).hexdigest()


def test_set_values_a_filter_cannot_keep(run_file, tmp_path, capsys):
    """Not finite, or not a number, string, bool or none: refused before any work."""
    path = _filter_file(tmp_path, GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float",
                                                                                          "gain: object = 1.0")),
                        "loose.py")
    for value in ("NaN", "Infinity", "-1e400"):
        _fails(capsys, ["slam", str(run_file), "--filter", f"{path}:Mine", "--set", f"mine.gain={value}"],
               match="--set mine: filter settings S: {'period': 0.2, 'prior_map_sd': None, 'gain': ")
    assert main(["slam", str(run_file), "--filter", f"{path}:Mine", "--set", 'mine.gain="fast"', "--quiet"]) == 0


TYPED_SETTINGS = """import dataclasses
    from rover_testbed.slam.external import FilterSettings


    @dataclasses.dataclass(frozen=True)
    class S(FilterSettings):
        count: int = 3
        flag: bool = True
        mode: str = "a"
        ks: tuple[int, ...] = (1, 2)
        gain: float = 1.0
        cap: float | None = None
        anything: object = 0


    class Mine:
        Settings = S
"""


def test_a_nested_settings_is_named_with_its_filters_class(run_file, tmp_path, capsys):
    body = GOOD.replace("class Mine:", "class Mine:\n        import dataclasses\n"
                        "        from rover_testbed.slam.external import FilterSettings\n\n"
                        "        @dataclasses.dataclass(frozen=True)\n"
                        "        class Settings(FilterSettings):\n            gain: float = 1.0\n")
    spec = f"{_filter_file(tmp_path, body, 'nested.py')}:Mine"
    _fails(capsys, ["slam", str(run_file), "--filter", spec, "--set", 'mine.gain="x"'],
           match="Mine.Settings.gain takes a number")
    _fails(capsys, ["slam", str(run_file), "--filter", spec, "--set", "mine.gain=none"],
           match="Mine.Settings.gain is not optional")


def test_set_values_must_be_of_the_fields_types(run_file, tmp_path, capsys):
    """`--set` on a user's Settings: each value of its field's annotated type, before any
    of its code runs; a list for a tuple becomes a tuple, an integer passes for a float."""
    path = _filter_file(tmp_path, GOOD.replace("class Mine:", TYPED_SETTINGS), "typed.py")
    spec = f"{path}:Mine"
    for value, match in (("count=2.5", "S.count takes an integer"), ("count=true", "S.count takes an integer"),
                         ('flag="no"', "S.flag takes true or false"), ("mode=3", "S.mode takes a string"),
                         ("ks=3", "S.ks takes a list"), ("gain=none", "S.gain is not optional"),
                         ('gain="x"', "S.gain takes a number")):
        _fails(capsys, ["slam", str(run_file), "--filter", spec, "--set", f"mine.{value}"], match=match)
    _fails(capsys, ["slam", str(run_file), "--filter", spec, "--set", "mine.period=none"],
           match="S.period is not optional; give a number")  # ours: no annotation of theirs to change
    _fails(capsys, ["slam", str(run_file), "--filter", spec, "--set", "mine.mode=fast"],
           match="""'fast' is not a value: give a number, true or false, none, or a string in JSON quotes ('"fast"')""")
    s = run_filter(load_run_file(run_file), spec, {"count": np.int64(4), "ks": [4, 5], "gain": np.float32(2),
                                                    "cap": None, "anything": "x"}).settings
    assert (s["count"], s["ks"], s["gain"], s["cap"], s["anything"]) == (4, (4, 5), 2, None, "x")  # a tuple, as its field
    est = tmp_path / "e.npz"
    assert main(["slam", str(run_file), "--filter", spec, "--set", "mine.cap=0.5", "--set", "mine.ks=[7]",
                 "--out", str(est), "--quiet"]) == 0
    assert load_estimates(est).settings["cap"] == 0.5


@pytest.mark.parametrize("change, last", [
    (("def update(self, mast, ids, z):\n            pass", "def update(self, mast, ids, z):\n            raise SystemExit(0)"),
     "Mine.update() raised SystemExit: 0"),
    (("class Mine:", "class Mine:\n        n_landmarks = property(lambda self: 1 / 0)"),
     "Mine.n_landmarks raised ZeroDivisionError: division by zero"),
    (("def __init__(self, run, settings):\n            pass",
      "def __init__(self, run, settings):\n            from rover_testbed.slam.ekf_core import FilterDiverged\n"
      "            raise FilterDiverged('at the start')"), "Mine.__init__() raised FilterDiverged: at the start"),
    (("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float", "gain: float = 1.0\n\n"
                                                 "        def validate(self):\n            self.nothing.here")),
     "filter settings S raised AttributeError"),
    (("class Mine:", SETTINGS_NO_DEFAULT.replace("gain: float", "gain: float = 1.0\n\n"
                                                 "        def __post_init__(self):\n            raise SystemExit(4)")),
     "filter settings S raised SystemExit: 4"),
    (("class Mine:", "class Mine:\n        import dataclasses\n"
                     "        from rover_testbed.slam.external import FilterSettings\n\n"
                     "        @dataclasses.dataclass(frozen=True)\n"
                     "        class Settings(FilterSettings):\n"
                     "            def validate(self):\n                raise KeyError('oops')\n"),
     "filter settings Mine.Settings raised KeyError: 'oops'"),  # a nested Settings: named by its filter's class
    (("class Mine:", "class Mine:\n        landmarks = property(lambda self: {}['x'])"),
     "Mine.landmarks raised KeyError: 'x'"),
    (("def __init__(self, run, settings):\n            pass",
      "def __init__(self, run, settings):\n            run.cam_z[0] += 0.5"),
     "Mine.__init__() raised ValueError: output array is read-only"),
    (("class Mine:", "class Mine:\n        n_landmarks = property(lambda self: self.idz)"),
     "Mine.n_landmarks raised AttributeError: 'Mine' object has no attribute 'idz'"),
    (("class Mine:", "class Mine:\n        landmarks = property(lambda self: self.idz)"),
     "Mine.landmarks raised AttributeError"),
], ids=["system-exit", "property-raises", "diverged-at-start", "validate-raises", "post-init-exits", "nested-settings",
        "landmarks-property-raises", "run-is-read-only", "counter-attribute-error", "landmarks-attribute-error"])
def test_what_a_filter_raises_is_its_traceback_and_one_line(run_file, tmp_path, capsys, change, last):
    path = _filter_file(tmp_path, GOOD.replace(*change), "raises.py")
    rep = tmp_path / "r.json"
    assert main(["slam", str(run_file), "--filter", f"{path}:Mine", "--report", str(rep), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert last in err.splitlines()[-1] and err.splitlines()[-1].startswith("rover-testbed: error: ")
    assert "rover_testbed/" not in err  # none of our frames
    assert not rep.exists()


PROBE = """
    import numpy as np

    class Probe:
        calls = []  # (method, t, ...) in the order the testbed made them

        def __init__(self, run, settings):
            Probe.run = run

        def prepare(self, steps):
            Probe.prepared = [(s.t_end, s.dt.copy()) for s in steps]

        def predict(self, dt, v, omega, spans, t):
            Probe.calls.append(("predict", t, float(np.sum(dt))))

        def update(self, mast, ids, z, *, t):
            Probe.calls.append(("update", t, len(ids)))

        def pose_estimate(self):
            return np.array(Probe.run.start_pose), np.eye(6)
"""


def test_a_filter_gets_the_readings_and_their_times_not_the_truth(short_run, tmp_path):
    """The Run a user's filter gets has the readings, the set-up and the known start, and
    none of the truth (nor the seeds and scenario it could be simulated again from); a
    method that takes ``t`` gets each event's time, exactly."""
    from rover_testbed.run import Run
    from rover_testbed.slam.external import registered_class

    run_filter(short_run, f"{_filter_file(tmp_path, PROBE, 'probe.py')}:Probe")
    probe = registered_class("probe").user_class
    log = probe.run
    hidden = [f for f in Run.__dataclass_fields__ if f.startswith("truth")] + [
        "landmarks", "terrain_heights", "path", "scenario_toml", "seed", "world_seed", "extra", "truth_pose"]
    assert not [name for name in hidden if hasattr(log, name)]
    for name in ("imu_t", "imu_gyro", "imu_accel", "enc_t", "enc_angles", "mast_t", "mast_angles", "cam_t",
                 "cam_frame", "cam_landmark", "cam_z"):
        np.testing.assert_array_equal(getattr(log, name), getattr(short_run, name), err_msg=name)
    np.testing.assert_array_equal(log.start_pose, short_run.truth_pose[0])
    assert not any(a.flags.writeable for a in (log.start_pose, *log.readings.values()))  # every array read-only
    log.imu_gyro.flags.writeable = True  # a copy of its own: what it writes there reaches no Run
    log.imu_gyro[:] = 99.0
    assert not np.any(short_run.imu_gyro == 99.0)
    with pytest.raises(AttributeError, match="for the known start, use run.start_pose and run.start_time"):
        log.truth_pose
    assert log.start_time == short_run.truth_t[0] and log.duration == short_run.duration
    assert log.noise == short_run.noise and log.geometry == short_run.geometry
    assert log.gravity == 9.81 and log.n_landmarks == len(short_run.landmarks)
    assert log.camera_fov == pytest.approx((np.radians(90.0), np.radians(60.0))) and log.camera_range == (0.5, 30.0)
    expected = [("update", ev.t, len(ev.ids)) if isinstance(ev, FrameEvent) else ("predict", ev.t, ev.step.t_end -
                ev.step.t_start) for ev in filter_events(short_run, 0.2)]
    assert [c[:2] for c in probe.calls] == [e[:2] for e in expected]  # the times exactly, in order
    np.testing.assert_allclose([c[2] for c in probe.calls], [e[2] for e in expected], atol=1e-12)
    assert {c[1] for c in probe.calls if c[0] == "update"} == set(short_run.cam_t[short_run.cam_t <= short_run.duration])
    # prepare(steps): every step's inputs ahead, in the order predict gets them
    assert [t for t, _ in probe.prepared] == [c[1] for c in probe.calls if c[0] == "predict"]
    np.testing.assert_allclose([dt.sum() for _, dt in probe.prepared], [c[2] for c in probe.calls if c[0] == "predict"])


def test_a_filters_time_is_its_own_codes(short_run, tmp_path, monkeypatch):
    """A step's wall time is the time in the filter's own methods, measured around each
    call (predict, update, pose_estimate), and nothing else: not the testbed's checks, nor
    the map read after each frame for the record (as for the built-in filters). With a
    clock that advances 1 s at every reading, each timed call adds exactly 1 s."""
    from rover_testbed.slam import external

    body = GOOD.replace("class Mine:", "class Mine:\n        def landmarks(self):\n            return [], [], []\n")
    spec = f"{_filter_file(tmp_path, body, 'counted.py')}:Mine"
    run_filter(short_run, spec)  # loaded and registered before the clock is replaced
    ticks = iter(range(10**9))
    monkeypatch.setattr(external.time, "perf_counter", lambda: float(next(ticks)))
    est = run_filter(short_run, spec)
    monkeypatch.undo()
    events = list(filter_events(short_run, 0.2))
    calls = len(events) + len(est.t)  # a predict or an update per event, a pose_estimate per step
    assert est.step_wall_time.sum() == calls and est.step_wall_time.min() >= 2.0  # a predict and a read-out


def test_the_table_says_what_a_score_leaves_out(run_file, tmp_path, capsys):
    """A filter whose covariance stops being positive definite at 10 s, and one whose pose
    turns NaN at 20 s: the table counts the steps without NEES and says to when a diverged
    filter was scored (its scores would otherwise look like a whole run's)."""
    timed = GOOD.replace("def predict(self, dt, v, omega, spans):\n            pass",
                         "def predict(self, dt, v, omega, spans, t):\n            self.t = t")
    bad_cov = _filter_file(tmp_path, timed.replace("return np.zeros(6), np.eye(6)",
                                                   "return np.zeros(6), np.diag([-1.0 if self.t > 10 else 1.0] + [1.0] * 5)")
                           .replace("class Mine:", "class Mine:\n        name = 'badcov'"), "badcov.py")
    gone = _filter_file(tmp_path, timed.replace("return np.zeros(6), np.eye(6)",
                                                "return np.full(6, np.nan if self.t > 20 else 0.0), np.eye(6)")
                        .replace("class Mine:", "class Mine:\n        name = 'gone'"), "gone.py")
    assert main(["slam", str(run_file), "--filter", f"ekf,{bad_cov}:Mine,{gone}:Mine", "--quiet"]) == 0
    captured = capsys.readouterr()
    rows = {cells[0]: cells[1:] for line in captured.out.splitlines()[1:]
            if (cells := re.split(r"\s{2,}", line.strip()))}
    assert rows["steps without NEES (P not pos. def.)"] == ["0", "100", "0"]  # of 30 s: the steps after 10 s
    assert rows["diverged"] == ["no", "no", "yes: scored to 20.0 s"]
    assert "gone diverged at t = 20.200 s: its pose estimate is not finite" in captured.err
    ekf_only = main(["slam", str(run_file), "--filter", "ekf", "--quiet"])
    assert ekf_only == 0 and "without NEES" not in capsys.readouterr().out  # shown only where there is one


@pytest.mark.parametrize("change, last", [
    (("return np.zeros(6), np.eye(6)", "return Bad()"), "pose_estimate() must return a pose (6,) and its covariance"),
    (("return np.zeros(6), np.eye(6)", "return Odd(), Odd()"), "pose_estimate() must return a pose (6,)"),
    (("def update(self, mast, ids, z):\n            pass", "def update(self, mast, ids, z):\n            raise Mute()"),
     "Mine.update() raised Mute: (a Mute that cannot be printed)"),
    (("def update(self, mast, ids, z):\n            pass",
      "def update(self, mast, ids, z):\n            raise ValueError('one\\ntwo\\n  three')"),
     "Mine.update() raised ValueError: one two three"),
    (("class Mine:", "class Mine(metaclass=Meta):"), "looking at its class raised RuntimeError: no Settings"),
], ids=["unpacking-raises", "array-raises", "str-raises", "multi-line-message", "metaclass-raises"])
def test_what_its_objects_raise_is_its_fault_in_one_line(run_file, tmp_path, capsys, change, last):
    """The objects a filter returns, its exceptions and its class run its own code: what
    that raises is one line (exit 2), never a traceback through ours."""
    helpers = textwrap.dedent("""
        class Bad:
            def __iter__(self):
                return 1 / 0

        class Odd:
            def __array__(self, *args, **kwargs):
                raise RuntimeError("no array")

        class Mute(Exception):
            def __str__(self):
                raise RuntimeError("no words")

        class Meta(type):
            def __getattr__(cls, name):
                if name == "Settings":
                    raise RuntimeError("no Settings")
                raise AttributeError(name)
    """)
    path = _filter_file(tmp_path, GOOD.replace(*change).replace("class Mine", helpers.replace("\n", "\n    ")
                                                                + "\n    class Mine", 1), "odd.py")
    rc = main(["slam", str(run_file), "--filter", f"{path}:Mine", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and last in err[-1] and err[-1].startswith("rover-testbed: error: filter ")
    assert not any("rover_testbed/" in line for line in err)


def test_what_it_does_to_its_settings_stays_its_own(short_run, tmp_path):
    """The filter gets a copy of its settings: forcing a frozen field (the period) there
    cannot change the steps the testbed runs it at."""
    path = _filter_file(tmp_path, GOOD.replace("def __init__(self, run, settings):\n            pass",
                                               "def __init__(self, run, settings):\n"
                                               "            object.__setattr__(settings, 'period', float('nan'))"),
                        "forcing.py")
    est = run_filter(short_run, f"{path}:Mine")
    np.testing.assert_allclose(np.diff(est.t), 0.2)
    assert est.settings["period"] == 0.2


def test_a_filter_cannot_change_the_readings_of_the_next(short_run, tmp_path):
    path = _filter_file(tmp_path, GOOD.replace("def update(self, mast, ids, z):\n            pass",
                                               "def update(self, mast, ids, z):\n            mast += 0.5\n"
                                               "            z[:] = 0\n            ids[:] = 0")
                        .replace("def predict(self, dt, v, omega, spans):\n            pass",
                                 "def predict(self, dt, v, omega, spans):\n            v *= 2"), "vandal.py")
    alone = run_filter(short_run, "ekf")
    run_filter(short_run, f"{path}:Mine")
    after = run_filter(short_run, "ekf")
    np.testing.assert_array_equal(after.pose, alone.pose)


@pytest.mark.parametrize("change, why", [
    (("class Mine:", "class Mine:\n        def landmarks(self):\n"
                     "            return [3], np.full((1, 3), np.nan), np.eye(3)[None]\n"),
     "its landmark estimates are not finite"),
    (("return np.zeros(6), np.eye(6)", "return np.full(6, 1e308), np.eye(6)"), "beyond 1e+07 m or rad"),
    (("class Mine:", "class Mine:\n        def landmarks(self):\n"
                     "            return [3], np.full((1, 3), 2e8), np.eye(3)[None]\n"),
     "its landmark estimates are beyond 1e+07 m"),
], ids=["nan-landmark", "huge-pose", "far-landmark"])
def test_bad_numbers_are_divergence(short_run, tmp_path, change, why):
    est = run_filter(short_run, f"{_filter_file(tmp_path, GOOD.replace(*change), 'div.py')}:Mine")
    assert est.diverged and why in est.message


def test_no_landmarks_yet_is_an_empty_map(short_run, tmp_path):
    path = _filter_file(tmp_path, GOOD.replace("class Mine:", "class Mine:\n        def landmarks(self):\n"
                                                              "            return [], [], []\n"), "empty.py")
    est = run_filter(short_run, f"{path}:Mine")
    assert not est.diverged and len(est.landmark_ids) == 0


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
    first_frame = np.sort(load_run_file(run_file).cam_t)[0]
    assert err.strip().endswith(f"(at t = {first_frame:.3f} s)")  # when, for its author
    assert rep.read_text() == "GOOD"
    broken = _filter_file(tmp_path, "def oops(:\n", "broken.py")
    assert main(["slam", str(run_file), "--filter", f"{broken}:Mine"]) == 2
    err = capsys.readouterr().err
    assert "SyntaxError" in err and "broken.py\", line 1" in err and err.strip().splitlines()[-1].startswith(
        "rover-testbed: error: filter ") and "importing it raised SyntaxError" in err
    assert "rover_testbed/" not in err.replace(str(tmp_path), "")


def test_a_failing_filter_keeps_a_new_run_and_says_how_to_rerun_the_filters(tmp_path, capsys):
    """`run --save-run` to a new file writes the Run before the filters (it replaces
    nothing): a user's filter that then raises is told the `slam` command that runs the
    filters again on it without simulating, and that command does so."""
    import shlex

    path = _filter_file(tmp_path, GOOD.replace("def update(self, mast, ids, z):\n            pass",
                                               "def update(self, mast, ids, z):\n            return ids[99]"), "buggy.py")
    saved = tmp_path / "my run.npz"  # a space: the command is quoted for a shell
    assert main(["run", "--duration", "5", "--save-run", str(saved), "--filters", f"ekf,{path}:Mine",
                 "--set", "ekf.speed_sd=0.1", "--quiet"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Mine.update() raised IndexError" in last and "the Run is saved: `" in last
    again = shlex.split(last.split("`")[1])
    assert again[:3] == ["rover-testbed", "slam", str(saved)] and again[-2:] == ["--set", "ekf.speed_sd=0.1"]
    assert main(again[1:] + ["--quiet"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == last.split(" (the Run is saved")[0]


def test_a_failing_filter_leaves_the_saved_run_alone(tmp_path, capsys):
    """`run --save-run` over an existing file writes the Run once the filters have run: a
    user's filter that raises stops the command before it replaces the file there."""
    path = _filter_file(tmp_path, GOOD.replace("def update(self, mast, ids, z):\n            pass",
                                               "def update(self, mast, ids, z):\n            return ids[99]"), "buggy.py")
    saved = tmp_path / "run.npz"
    saved.write_bytes(b"GOOD")
    assert main(["run", "--duration", "5", "--save-run", str(saved), "--report", str(tmp_path / "r.json"),
                 "--filters", f"ekf,{path}:Mine", "--quiet"]) == 2
    assert "Mine.update() raised IndexError" in capsys.readouterr().err.strip().splitlines()[-1]
    assert saved.read_bytes() == b"GOOD" and not (tmp_path / "r.json").exists()


def test_its_settings_are_recorded_as_fields_whatever_its_to_dict(short_run, tmp_path):
    path = _filter_file(tmp_path, GOOD.replace("class Mine:", SETTINGS_NO_DEFAULT.replace(
        "gain: float", "gain: float = 2.0\n\n        def to_dict(self):\n            return [1]")), "todict.py")
    assert run_filter(short_run, f"{path}:Mine").settings == {"period": 0.2, "prior_map_sd": None, "gain": 2.0}


def test_a_pose_bad_from_the_first_step_diverges_at_that_step(short_run, tmp_path):
    path = _filter_file(tmp_path, GOOD.replace("return np.zeros(6), np.eye(6)", "return np.full(6, np.nan), np.eye(6)"),
                        "nan0.py")
    est = run_filter(short_run, f"{path}:Mine")
    assert est.diverged and est.message.startswith("mine diverged at t = 0.200 s")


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


def test_a_class_object_is_a_filter(short_run, monkeypatch):
    """From Python the class itself will do."""
    import importlib.util

    loader = importlib.util.spec_from_file_location("dead_reckoning_example", DEAD_RECKONING.rpartition(":")[0])
    module = importlib.util.module_from_spec(loader)
    import sys

    monkeypatch.setitem(sys.modules, "dead_reckoning_example", module)
    loader.loader.exec_module(module)
    est = run_filter(short_run, module.DeadReckoning)
    assert est.filter_name == "deadreckoning" and len(est.t) == 150


def test_stress_with_own_filter_records_its_source(tmp_path, capsys):
    """A stress test of a user's filter: its cases score it; the plan records its file's
    hash, so an edited filter does not mix its cases with the old one's (before the run or
    during it), while the same code at another path (another node's checkout) joins; the
    worst case's command names the file by its absolute path."""
    src = tmp_path / "dr.py"
    src.write_text((REPO_ROOT / "examples" / "dead_reckoning.py").read_text())
    folder = tmp_path / "stress"

    def argv(path, seeds=2):
        return ["stress", "--seeds", str(seeds), "--jobs", "2", "--filters", f"ekf,{path}:DeadReckoning",
                "--out", str(folder), "--duration", "10", "--quiet"]

    assert main(argv(src)) == 0
    plan = json.loads((folder / "plan.json").read_text())
    assert plan["filters"] == ["ekf", "deadreckoning"]
    assert plan["filter_specs"] == {"deadreckoning": f"{src.resolve()}:DeadReckoning"}
    assert plan["filter_sources"]["deadreckoning"]["class"] == "DeadReckoning"
    report = json.loads((folder / "stress.json").read_text())
    assert report["completed"] == 2 and len(report["filters"]["deadreckoning"]["worst_cases"]) == 2
    assert f"--filters ekf,{src.resolve()}:DeadReckoning" in report["filters"]["deadreckoning"]["worst_cases"][0][
        "reproduce"]
    moved = tmp_path / "elsewhere" / "dr.py"
    moved.parent.mkdir()
    moved.write_text(src.read_text())
    assert main(argv(moved, 3)) == 0  # the same code elsewhere adds a case
    assert "ran 1 case, 2 already done" in capsys.readouterr().out
    src.write_text(src.read_text() + "\n# edited\n")
    _fails(capsys, argv(src, 4), match="your filters' code (changed: deadreckoning)")
    # a worker loads the filter from the plan's spec, and only the code the plan holds
    from rover_testbed.config import load_scenario
    from rover_testbed.errors import UserFilterFailed
    from rover_testbed.stress import run_case

    s = load_scenario("rough")
    s.duration_s = 10.0
    spec = f"{moved.resolve()}:DeadReckoning"
    case = run_case(s, 0, ["deadreckoning"], {}, False, [(spec, plan["filter_sources"]["deadreckoning"]["sha256"])])
    assert case["filters"]["deadreckoning"]["steps"] == 50
    marker = tmp_path / "EDITED_CODE_RAN"
    src.write_text(src.read_text() + f"\nopen({str(marker)!r}, 'w').write('yes')\n")
    with pytest.raises(UserFilterFailed, match="changed since this stress test started"):
        run_case(s, 0, ["deadreckoning"], {}, False, [(f"{src.resolve()}:DeadReckoning", plan["filter_sources"][
            "deadreckoning"]["sha256"])])
    assert not marker.exists()  # refused before any of the new code ran


def test_the_packages_a_filter_imports_are_the_installed_ones_it_names():
    """Its imports' distributions and versions: not the standard library, rover_testbed,
    the modules beside it, nor a name no installed distribution provides."""
    from importlib.metadata import version

    from rover_testbed.slam.user_code import imported_packages

    source = b"import os, json\nimport numpy as np\nfrom scipy.linalg import cho_factor\nimport helper\n" \
             b"from rover_testbed.geometry import compose\nimport not_a_package_anywhere\nfrom . import rel\n"
    assert imported_packages([source], local={"helper"}) == {"numpy": version("numpy"), "scipy": version("scipy")}
    assert imported_packages([b"import helper\n", b"import scipy.linalg\n"]) == {"scipy": version("scipy")}
    assert imported_packages([b"def broken(:\n"]) == {}


def test_a_stress_plan_holds_the_versions_of_the_packages_its_filters_import(tmp_path, capsys, monkeypatch):
    """A node with another scipy would run a filter that imports it on other code: its
    cases are another plan's, and the refusal names the package."""
    from importlib.metadata import version

    from rover_testbed.slam.external import registered_class

    src = tmp_path / "drs.py"
    src.write_text((REPO_ROOT / "examples" / "dead_reckoning.py").read_text() + "\nimport json\nimport scipy.linalg\n")
    folder = tmp_path / "stress"
    argv = ["stress", "--seeds", "1", "--filters", f"{src}:DeadReckoning", "--out", str(folder), "--duration", "5",
            "--quiet"]
    assert main(argv) == 0
    plan = json.loads((folder / "plan.json").read_text())
    ours = {"numpy": version("numpy"), "scipy": version("scipy")}
    assert plan["filter_packages"] == {"deadreckoning": ours}
    report = json.loads((folder / "stress.json").read_text())
    assert report["plan"]["filter_packages"] == plan["filter_packages"]
    monkeypatch.setattr(registered_class("deadreckoning"), "packages", {**ours, "scipy": "0.0.1"})
    err = _fails(capsys, argv, match=f"packages your filters import (scipy {ours['scipy']} there, 0.0.1 here)")
    assert err.endswith(f"; use another folder, or a venv with scipy {ours['scipy']}")  # no option changes it


def _second_case_fails(tmp_path, statement: str, name: str):
    """A filter file whose __init__ runs ``statement`` from its second call on (the cases
    run in seed order with one job: the second case's), marked by a file."""
    marker = tmp_path / "first_case_ran"
    return _filter_file(tmp_path, GOOD.replace("def __init__(self, run, settings):\n            pass",
                                               "def __init__(self, run, settings):\n"
                                               f"            if os.path.exists({str(marker)!r}):\n"
                                               f"                {statement}\n"
                                               f"            open({str(marker)!r}, 'w').close()")
                        .replace("import numpy as np", "import os\n    import numpy as np"), name)


def test_a_filter_that_fails_in_a_stress_case_names_the_case(tmp_path, capsys):
    path = _second_case_fails(tmp_path, "raise RuntimeError('only on one seed')", "seedfail.py")
    rc = main(["stress", "--seeds", "2", "--jobs", "1", "--filters", f"{path}:Mine", "--out", str(tmp_path / "s"),
               "--duration", "10", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "seedfail.py\", line 8, in __init__" in err
    assert err.strip().splitlines()[-1] == ("rover-testbed: error: filter 'mine': Mine.__init__() raised RuntimeError: "
                                            "only on one seed (in the case of seed 1, world seed 0)")
    assert not (tmp_path / "s" / "cases" / "seed_1.json").exists()
    # --keep-going: the case fails with the filter's message, the run goes on and is reported
    rc = main(["stress", "--seeds", "2", "--jobs", "1", "--filters", f"{path}:Mine", "--out", str(tmp_path / "s"),
               "--duration", "10", "--quiet", "--keep-going"])
    assert rc == 0
    case = json.loads((tmp_path / "s" / "cases" / "seed_1.json").read_text())
    assert case["failed"] == "filter 'mine': Mine.__init__() raised RuntimeError: only on one seed"
    assert "only on one seed" in (tmp_path / "s" / "stress.md").read_text()


def test_a_filter_that_ends_the_process_in_a_stress_case_is_a_failure_not_a_silent_success(tmp_path, capsys):
    """With one job a user's filter runs in a worker all the same: its os._exit(0) is a
    worker's death (exit status 2, the cases so far kept), not a run that stops with 0."""
    path = _filter_file(tmp_path, GOOD.replace("def update(self, mast, ids, z):\n            pass",
                                               "def update(self, mast, ids, z):\n            os._exit(0)")
                        .replace("import numpy as np", "import os\n    import numpy as np"), "ender.py")
    err = _fails(capsys, ["stress", "--seeds", "2", "--jobs", "1", "--filters", f"ekf,{path}:Mine", "--out",
                          str(tmp_path / "s"), "--duration", "10", "--quiet"],
                 match="a worker process died (it ended by itself, exit status 0, with work in hand")
    assert err.endswith("on the case of seed 0; the cases finished so far are kept, so rerunning resumes; "
                        "rerun the command")


def test_keep_going_fails_a_case_whose_worker_died_and_goes_on(tmp_path, capsys):
    """With --keep-going (and one job, where the case in hand is known) a filter that ends
    its process on one case fails that case, saying how, and the other cases run."""
    path = _second_case_fails(tmp_path, "os._exit(0)", "ender2.py")
    args = ["stress", "--seeds", "2", "--jobs", "1", "--filters", f"ekf,{path}:Mine", "--out", str(tmp_path / "s"),
            "--duration", "10", "--quiet", "--keep-going"]
    assert main(args) == 0
    case = json.loads((tmp_path / "s" / "cases" / "seed_1.json").read_text())
    assert case["failed"].startswith("its worker process died (it ended by itself, exit status 0")
    assert "filters" in json.loads((tmp_path / "s" / "cases" / "seed_0.json").read_text())
    assert "its worker process died" in (tmp_path / "s" / "stress.md").read_text()


def test_keep_going_stops_when_case_after_case_loses_its_worker(tmp_path, capsys):
    """Workers that die on every case are not the cases' doing (a memory limit, say): after
    a few in a row the run stops, rather than failing every case."""
    path = _filter_file(tmp_path, GOOD.replace("def __init__(self, run, settings):\n            pass",
                                               "def __init__(self, run, settings):\n            os._exit(0)")
                        .replace("import numpy as np", "import os\n    import numpy as np"), "always.py")
    err = _fails(capsys, ["stress", "--seeds", "5", "--jobs", "1", "--filters", f"{path}:Mine", "--out",
                          str(tmp_path / "s"), "--duration", "10", "--quiet", "--keep-going"],
                 match="(3 cases in a row lost their worker: a cause other than a case's code?")
    assert "on the case of seed 2;" in err
    assert sorted(p.name for p in (tmp_path / "s" / "cases").iterdir()) == ["seed_0.json", "seed_1.json"]


def test_the_set_settings_message_is_unchanged_by_the_sources(tmp_path, capsys):
    """A stress folder made with other --set settings says which, as before."""
    folder = tmp_path / "s"
    base = ["stress", "--seeds", "1", "--filters", "ekf", "--out", str(folder), "--duration", "10", "--quiet"]
    assert main(base + ["--set", "ekf.speed_sd=0.1"]) == 0
    capsys.readouterr()
    _fails(capsys, base + ["--set", "ekf.speed_sd=0.2"],
           match='--set settings (there: {"ekf": {"speed_sd": 0.1}}, here: {"ekf": {"speed_sd": 0.2}})')


def test_a_filter_that_diverges_or_fails_in_prepare_is_handled_as_in_its_steps(short_run, tmp_path):
    """prepare() is the filter's work too: FilterDiverged there is a diverged run, any other
    exception the user's failure, named with the time."""
    from rover_testbed.errors import UserFilterFailed

    diverges = PROBE.replace("            Probe.prepared = [(s.t_end, s.dt.copy()) for s in steps]",
                             "            from rover_testbed.slam.ekf_core import FilterDiverged\n"
                             "            raise FilterDiverged('no motion for this run')")
    est = run_filter(short_run, f"{_filter_file(tmp_path, diverges, 'prep_diverges.py')}:Probe")
    assert est.diverged and len(est.t) == 0
    assert est.message.endswith("diverged at t = 0.000 s: no motion for this run")
    fails = PROBE.replace("            Probe.prepared = [(s.t_end, s.dt.copy()) for s in steps]",
                          "            raise ValueError('bad steps')")
    with pytest.raises(UserFilterFailed, match=r"bad steps.*\(at t = 0\.000 s\)"):
        run_filter(short_run, f"{_filter_file(tmp_path, fails, 'prep_fails.py')}:Probe")
