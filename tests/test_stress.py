"""`rover-testbed stress`: cases over seeds and worlds, shards, resuming, the report."""

import json
import shlex

import pytest

from rover_testbed import stress as stress_mod
from rover_testbed.cli import main
from rover_testbed.errors import InputError

from test_cli import _fails

SHORT = ["--duration", "10", "--quiet"]  # 10 s of the rough circle: 5 camera frames a case
TIMES = ("wall_time_s", "step_time_ms_median")  # the only scores that differ between runs


def _cases(folder):
    """The folder's cases, the wall times taken out."""
    cases = {}
    for path in sorted((folder / "cases").glob("seed_*.json")):
        case = json.loads(path.read_text())
        for scores in case.get("filters", {}).values():
            for key in TIMES:
                scores.pop(key)
        cases[path.name] = case
    return cases


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """Three cases, a world each, in one run with two worker processes."""
    folder = tmp_path_factory.mktemp("stress") / "whole"
    assert main(["stress", "--seeds", "3", "--new-worlds", "--jobs", "2", "--out", str(folder), *SHORT]) == 0
    return folder


def test_shards_give_the_same_cases_as_one_run(whole, tmp_path, capsys):
    folder = tmp_path / "shards"
    assert main(["stress", "--seeds", "3", "--new-worlds", "--jobs", "1", "--shard", "1/2", "--out", str(folder),
                 *SHORT]) == 0
    assert sorted(p.name for p in (folder / "cases").iterdir()) == ["seed_1.json"]  # its share: index 1 of 0, 1, 2
    assert "2 of the 3 cases of --seeds are not done yet" in capsys.readouterr().out
    assert main(["stress", "--seeds", "3", "--new-worlds", "--jobs", "1", "--shard", "0/2", "--out", str(folder),
                 *SHORT]) == 0
    assert _cases(folder) == _cases(whole)  # bit for bit, whoever ran them
    report = json.loads((folder / "stress.json").read_text())
    assert report["seeds"] == [0, 1, 2] and report["completed"] == 3 and report["failed"] == []
    worlds = {json.loads((folder / "cases" / f"seed_{s}.json").read_text())["run"]["distance_m"] for s in range(3)}
    assert len(worlds) == 3  # other ground in every case: other distances driven


def test_report_spreads_and_worst_cases_redo_the_case(whole, tmp_path):
    report = json.loads((whole / "stress.json").read_text())
    cases = [json.loads((whole / "cases" / f"seed_{s}.json").read_text()) for s in range(3)]
    for name in ("ekf", "submap", "bodyfixed"):
        entry = report["filters"][name]
        errors = sorted(c["filters"][name]["position_error_max_norm_m"] for c in cases)
        assert entry["position_error_max_norm_m"]["median"] == errors[1]
        assert entry["position_error_max_norm_m"]["worst"] == errors[2]
        assert [w["position_error_max_norm_m"] for w in entry["worst_cases"]] == errors[::-1]
        assert entry["mc_nees"]["runs"] == 3 and entry["diverged_runs"] == 0
    worst = report["filters"]["bodyfixed"]["worst_cases"][0]
    argv = shlex.split(worst["reproduce"])[1:] + ["--quiet", "--report", str(tmp_path / "r.json")]
    assert argv[argv.index("--world-seed") + 1] == argv[argv.index("--seed") + 1] == str(worst["seed"])
    assert main(argv) == 0
    redone = json.loads((tmp_path / "r.json").read_text())["filters"]["bodyfixed"]
    assert redone["position_error_max_norm_m"] == worst["position_error_max_norm_m"]
    text = (whole / "stress.md").read_text()
    assert "| diverged runs | 0 of 3 |" in text and worst["reproduce"] in text
    assert (whole / "stress.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_rerun_resumes_and_more_seeds_reuse_the_cases(whole, tmp_path, monkeypatch):
    folder = tmp_path / "more"
    folder.mkdir()
    (folder / "cases").mkdir()
    for path in (whole / "cases").iterdir():
        (folder / "cases" / path.name).write_bytes(path.read_bytes())
    (folder / "plan.json").write_bytes((whole / "plan.json").read_bytes())
    ran = []
    real = stress_mod.run_case
    monkeypatch.setattr(stress_mod, "run_case", lambda scenario, seed, *a: ran.append(seed) or real(scenario, seed, *a))
    assert main(["stress", "--seeds", "4", "--new-worlds", "--jobs", "1", "--out", str(folder), *SHORT]) == 0
    assert ran == [3]
    assert json.loads((folder / "stress.json").read_text())["seeds"] == [0, 1, 2, 3]


def test_a_failed_simulation_is_reported_and_the_others_run(tmp_path, monkeypatch, capsys):
    real = stress_mod.run_seed

    def run_seed(scenario, seed, *args):
        if seed == 1:
            raise InputError("the rover left the terrain at t = 3.0 s")
        return real(scenario, seed, *args)

    monkeypatch.setattr(stress_mod, "run_seed", run_seed)
    folder = tmp_path / "failing"
    assert main(["stress", "--seeds", "3", "--filters", "ekf", "--jobs", "1", "--out", str(folder), *SHORT]) == 0
    report = json.loads((folder / "stress.json").read_text())
    assert (report["cases"], report["completed"]) == (3, 2)
    assert report["failed"] == [{"seed": 1, "world_seed": 0, "message": "the rover left the terrain at t = 3.0 s"}]
    assert "- seed 1 (world seed 0): the rover left the terrain" in capsys.readouterr().out
    assert report["filters"]["ekf"]["mc_nees"]["runs"] == 2


def test_another_plan_in_the_folder_is_refused(whole, tmp_path, capsys):
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--filters", "ekf", "--out", str(whole), *SHORT],
                 match="holds a stress test of another plan")
    assert "filters" in err and "scenario_toml" not in err
    err = _fails(capsys, ["stress", "--seeds", "3", "--out", str(whole), *SHORT], match="another plan")
    assert "new_worlds" in err


def test_a_world_seed_with_new_worlds_is_refused(tmp_path, capsys):
    _fails(capsys, ["stress", "--new-worlds", "--world-seed", "3", "--out", str(tmp_path / "s"), *SHORT],
           match="--world-seed and --new-worlds")
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("shard", ["2/2", "1", "a/b", "-1/3", "0/0"])
def test_bad_shard(tmp_path, capsys, shard):
    _fails(capsys, ["stress", "--shard", shard, "--out", str(tmp_path / "s"), *SHORT], match="--shard:")
    assert not (tmp_path / "s").exists()


def test_report_only_needs_a_stress_folder_and_refuses_a_broken_case(whole, tmp_path, capsys):
    _fails(capsys, ["stress", "--report-only", "--out", str(tmp_path)], match="holds no stress test")
    folder = tmp_path / "broken"
    folder.mkdir()
    (folder / "plan.json").write_bytes((whole / "plan.json").read_bytes())
    (folder / "cases").mkdir()
    (folder / "cases" / "seed_5.json").write_text('{"seed": 5')  # cut short by something other than us
    _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match="seed_5.json' is not a stress-test case")
    assert not (folder / "stress.json").exists()


def test_without_matplotlib_the_report_has_no_figure_and_says_so(whole, tmp_path, monkeypatch, capsys):
    import shutil
    import sys

    folder = tmp_path / "copy"
    shutil.copytree(whole, folder)
    (folder / "stress.png").unlink()
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails as if not installed
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    assert "no stress.png: the figure needs matplotlib" in capsys.readouterr().out
    assert not (folder / "stress.png").exists() and (folder / "stress.md").exists()
