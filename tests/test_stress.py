"""`rover-testbed stress`: cases over seeds and worlds, shards, resuming, the report."""

import json
import shlex

import numpy as np
import pytest

from rover_testbed import stress as stress_mod
from rover_testbed import stress_report
from rover_testbed.cli import main
from rover_testbed.config import load_scenario
from rover_testbed.errors import InputError
from rover_testbed.formatting import format_number

from test_cli import _fails

SHORT = ["--duration", "10", "--quiet"]  # 10 s of the rough circle: 5 camera frames a case
TIMES = ("wall_time_s", "step_time_ms_median")  # the only scores that differ between runs


def _cases(folder):
    """The folder's cases, the wall times (and the digest, a hash with them) taken out."""
    cases = {}
    for path in sorted((folder / "cases").glob("seed_*.json")):
        case = json.loads(path.read_text())
        case.pop("digest")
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


def test_a_filter_that_diverged_at_its_first_step_ranks_first_among_the_worst(whole):
    """Its case has no position error (no step scored) but is the worst there is: listed
    first, with "-" for the error, not left out of the worst cases."""
    plan = json.loads((whole / "plan.json").read_text())
    cases = [json.loads(p.read_text()) for p in sorted((whole / "cases").glob("seed_*.json"))]
    cases[1]["filters"]["ekf"].update(diverged=True, message="bad numbers", position_error_max_norm_m=None)
    worst = stress_mod.make_report(plan, cases)["filters"]["ekf"]["worst_cases"]
    assert [w["seed"] for w in worst][:1] == [1] and len(worst) == 3
    assert worst[0]["position_error_max_norm_m"] is None and worst[0]["diverged"]
    assert "| ekf | 1 | 1 | - |" in stress_mod.to_markdown(stress_mod.make_report(plan, cases))


def test_a_file_where_the_stress_folder_keeps_its_records_is_refused_before_the_plan(tmp_path, capsys):
    folder = tmp_path / "st"
    folder.mkdir()
    (folder / "asked").write_text("not a folder")
    _fails(capsys, ["stress", "--seeds", "1", "--out", str(folder), *SHORT], match=f"'{folder / 'asked'}' is a file")
    assert sorted(p.name for p in folder.iterdir()) == ["asked"]  # no plan.json written


def test_a_case_whose_settings_have_keys_json_makes_strings_keeps_its_digest(tmp_path, capsys):
    """A user's setting may be a table keyed by numbers (mixed with strings, too): the case's
    hash is of what JSON reads back, so the case is not refused as edited (nor fails to hash)."""
    from rover_testbed.paths import REPO_ROOT

    (tmp_path / "dk.py").write_text(f"""import dataclasses
import sys
sys.path.insert(0, {str(REPO_ROOT / 'examples')!r})
from dead_reckoning import DeadReckoning, DeadReckoningSettings


@dataclasses.dataclass(frozen=True)
class KeyedSettings(DeadReckoningSettings):
    weights: dict = dataclasses.field(default_factory=lambda: {{10: 1.0, 2: 2.0, "a": 3.0}})


class DK(DeadReckoning):
    name = "dk"
    Settings = KeyedSettings
""")
    folder = tmp_path / "st"
    argv = ["stress", "--seeds", "1", "--filters", f"{tmp_path / 'dk.py'}:DK", "--out", str(folder), *SHORT]
    assert main(argv) == 0
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    case = json.loads((folder / "cases" / "seed_0.json").read_text())
    assert case["filters"]["dk"]["settings"]["weights"] == {"10": 1.0, "2": 2.0, "a": 3.0}


def test_a_scenario_name_cannot_break_the_markdown(tmp_path):
    """A scenario's name is free text, and its file's path goes into the worst cases'
    commands: in stress.md and table2.md each is one code span on one line, and a "|" in a
    table cell is escaped."""
    from rover_testbed.formatting import code_span

    assert code_span("rough") == "`rough`"
    assert code_span("evil | name `x` \n## injected") == "`` evil | name `x`  ## injected ``"
    assert code_span("a``b") == "``` a``b ```" and "\n" not in code_span("x\r\ny")
    assert code_span("a|b", table_cell=True) == "`a\\|b`"
    scenario = tmp_path / "s|x.toml"
    scenario.write_text('name = "evil | name `x`\\n## injected"\nduration_s = 4.0\n[landmarks]\ncount = 30\n')
    assert main(["stress", "--scenario", str(scenario), "--seeds", "1", "--filters", "ekf", "--out",
                 str(tmp_path / "st"), "--quiet"]) == 0
    md = (tmp_path / "st" / "stress.md").read_text().splitlines()
    assert md[0] == "# Stress test: `` evil | name `x` ## injected ``, 4 s, 1 cases"
    row = next(line for line in md if line.startswith("| ekf | 0 |"))
    assert "s\\|x.toml" in row and row.count(" | ") == 6  # the cell's "|" escaped: seven cells
    assert main(["table2", "--scenario", str(scenario), "--seeds", "1", "--out", str(tmp_path / "t2")]) == 0
    assert "Scenario `` evil | name `x` ## injected ``, 4 s" in (tmp_path / "t2" / "table2.md").read_text()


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


def test_a_filter_diverged_in_every_case_says_so_where_its_monte_carlo_nees_would_be(tmp_path, monkeypatch):
    from rover_testbed.slam import FILTERS
    from rover_testbed.slam.ekf_core import FilterDiverged

    def boom(self, *args, **kwargs):
        raise FilterDiverged("x")

    monkeypatch.setattr(FILTERS["ekf"], "update_frame", boom)  # its steps before the first frame have a NEES
    folder = tmp_path / "gone"
    assert main(["stress", "--seeds", "2", "--filters", "ekf,bodyfixed", "--jobs", "1", "--out", str(folder), *SHORT]) == 0
    report = json.loads((folder / "stress.json").read_text())
    assert report["filters"]["ekf"]["mc_nees"] is None and report["filters"]["ekf"]["diverged_runs"] == 2
    assert report["filters"]["bodyfixed"]["mc_nees"]["runs"] == 2
    assert "| ekf | - | - | every case diverged (left out) | 0 |" in (folder / "stress.md").read_text()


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
    assert 'filters (there: ["ekf", "submap", "bodyfixed"], here: ["ekf"])' in err
    err = _fails(capsys, ["stress", "--seeds", "3", "--out", str(whole), *SHORT], match="another plan")
    assert "--new-worlds (there: true, here: false)" in err
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), "--duration", "11", "--quiet"],
                 match="another plan")
    assert "scenario (duration_s 10.0 there, 11.0 here);" in err
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), "--set", "ekf.speed_sd=0.06",
                          *SHORT], match="another plan")
    assert '--set settings (there: {}, here: {"ekf": {"speed_sd": 0.06}})' in err


def test_a_default_restated_with_set_is_the_same_plan(whole, capsys):
    assert main(["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), "--set", "ekf.speed_sd=0.05",
                 "--set", "bodyfixed.submap_size=none", *SHORT]) == 0
    assert "ran 0 cases, 3 already done" in capsys.readouterr().out
    from rover_testbed.config import load_scenario
    from rover_testbed.stress import make_plan

    paper = load_scenario("paper")
    assert make_plan(paper, settings={"ekf": None, "submap": {}})["id"] == make_plan(paper)["id"]  # run_filter's "defaults"
    assert make_plan(paper, settings={"ekf": {"speed_sd": 0.06}})["settings"] == {"ekf": {"speed_sd": 0.06}}


@pytest.mark.parametrize("patched, key, name, why", [
    ("mujoco_version", "mujoco", "MuJoCo", "another MuJoCo release simulates other trajectories"),
    # numpy's Generator keeps its streams only within a release
    ("numpy_version", "numpy", "numpy", "another numpy release may draw other noise"),
])
def test_a_node_with_another_release_does_not_join_the_folder(whole, capsys, monkeypatch, patched, key, name, why):
    """The same seeds give other trajectories on another MuJoCo, other noise on another
    numpy: its cases are not mixed in."""
    import mujoco

    plan = json.loads((whole / "plan.json").read_text())
    assert (plan["mujoco"], plan["numpy"]) == (mujoco.__version__, np.__version__)
    monkeypatch.setattr(stress_mod, patched, lambda: "1.0.0")
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), *SHORT], match="another plan")
    assert f'{name} version (there: "{plan[key]}", here: "1.0.0"); {why}' in err
    assert err.endswith(f"use another folder, or a venv with {name} {plan[key]}")
    other = "numpy_version" if patched == "mujoco_version" else "mujoco_version"
    monkeypatch.setattr(stress_mod, other, lambda: "1.0.0")  # both: both said
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), *SHORT], match="another plan")
    assert "another MuJoCo release simulates other trajectories and another numpy release may draw other noise" in err
    assert err.endswith(f"a venv with MuJoCo {plan['mujoco']} and numpy {plan['numpy']}")


def test_a_checkout_with_other_code_does_not_join_the_folder(whole, tmp_path, capsys, monkeypatch):
    """The package version does not change with every commit: the code's own hash is in the
    plan's identity (an edited terrain preset, a changed filter), and the commit is there for
    people to read; a worker whose checkout changed since the run started stops it."""
    import shutil

    from rover_testbed.provenance import code_digest

    whole = shutil.copytree(whole, tmp_path / "copy")  # its plan is edited below
    plan = json.loads((whole / "plan.json").read_text())

    assert plan["code_sha256"] == code_digest() and len(plan["code_sha256"]) == 64
    theirs = dict(plan, commit="0123456789ab")  # whatever git said where the tests run (maybe none)
    theirs["digest"] = stress_mod._digest({k: v for k, v in theirs.items() if k != "digest"})
    (whole / "plan.json").write_text(json.dumps(theirs, indent=2))
    assert stress_mod.read_plan(whole)["id"] == plan["id"]  # the commit is not in the identity
    monkeypatch.setattr(stress_mod, "code_digest", lambda: "f" * 64)
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), *SHORT], match="another plan")
    assert f"rover-testbed's code (its .py files but viz/, models/, terrains/) (SHA-256 there {plan['code_sha256'][:12]}..., here ffffffffffff...)" in err
    assert err.endswith("use another folder, or the options it was made with and rover-testbed's code as it was "
                        "(commit 0123456789ab)")
    with pytest.raises(InputError, match="rover-testbed's code .* changed since this stress test started"):
        stress_mod.run_case(load_scenario("flat"), 1, ["ekf"], code_sha256="0" * 64)  # the files now are not those


def test_a_folder_of_a_version_that_did_not_record_mujoco_still_reports_and_is_not_extended(whole, tmp_path, capsys):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(whole, old)
    plan = json.loads((old / "plan.json").read_text())
    del plan["mujoco"]
    plan["id"] = stress_mod.plan_id(plan)
    plan["digest"] = stress_mod._digest({k: v for k, v in plan.items() if k != "digest"})
    (old / "plan.json").write_text(json.dumps(plan))
    for path in (old / "cases").glob("seed_*.json"):
        case = json.loads(path.read_text())
        case["plan"] = plan["id"]
        del case["digest"]  # an earlier version's case has none
        path.write_text(json.dumps(case))
    assert main(["stress", "--report-only", "--out", str(old)]) == 0
    assert "MuJoCo not recorded" in (old / "stress.md").read_text()
    err = _fails(capsys, ["stress", "--seeds", "3", "--new-worlds", "--out", str(old), *SHORT], match="another plan")
    assert 'MuJoCo version (there: not recorded, here: "' in err and "takes no new cases" in err and "--report-only" in err


def test_position_and_attitude_nees_are_reported_and_cases_from_before_them_still_read(whole, tmp_path):
    import shutil

    md = (whole / "stress.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| mean position NEES of a run (3 expected)"))
    cases = [json.loads(p.read_text()) for p in (whole / "cases").glob("seed_*.json")]
    median = np.median([c["filters"]["ekf"]["nees_position_mean"] for c in cases])
    assert row.split(" | ")[1].startswith(format_number(median) + " / "), row
    old = shutil.copytree(whole, tmp_path / "old")
    for path in (old / "cases").glob("seed_*.json"):
        case = json.loads(path.read_text())
        for scores in case["filters"].values():
            del scores["nees_position_mean"], scores["nees_attitude_mean"]
        del case["digest"]  # an earlier version's case has none
        path.write_text(json.dumps(case))
    assert main(["stress", "--report-only", "--out", str(old)]) == 0
    row = next(line for line in (old / "stress.md").read_text().splitlines()
               if line.startswith("| mean attitude NEES of a run"))
    assert set(row.strip("|").split("|")[1:]) == {" - / - / - "}, row


def test_keep_going_without_a_filter_of_ones_own_says_it_changes_nothing(whole, capsys):
    assert main(["stress", "--seeds", "3", "--new-worlds", "--out", str(whole), "--keep-going", *SHORT]) == 0
    assert "note: --keep-going changes nothing here: it is for filters of your own" in capsys.readouterr().err


def test_a_world_seed_with_new_worlds_is_refused(tmp_path, capsys):
    _fails(capsys, ["stress", "--new-worlds", "--world-seed", "3", "--out", str(tmp_path / "s"), *SHORT],
           match="--world-seed and --new-worlds")
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("shard", ["2/2", "1", "a/b", "-1/3", "0/0", " 0/2", "+0/+2", "1_0/20", "\u0660/\u0662",
                                   "0/" + "9" * 5000])  # past int()'s 4300-digit limit
def test_bad_shard(tmp_path, capsys, shard):
    _fails(capsys, ["stress", f"--shard={shard}", "--out", str(tmp_path / "s"), *SHORT], match="must be K/N")
    assert not (tmp_path / "s").exists()


def test_dash_shard_as_a_separate_word_gets_the_shard_message(tmp_path, capsys):
    # argparse alone would answer "expected one argument" for `--shard -1/3`
    _fails(capsys, ["stress", "--shard", "-1/3", "--out", str(tmp_path / "s"), *SHORT], match="must be K/N")


def test_more_shards_than_cases_is_refused(tmp_path, capsys):
    _fails(capsys, ["stress", "--seeds", "3", "--shard", "1/5", "--out", str(tmp_path / "s"), *SHORT],
           match="use N <= --seeds (3)")


def _copy(whole, folder):
    import shutil

    shutil.copytree(whole, folder)
    return folder


def test_report_only_needs_a_stress_folder_and_takes_no_run_options(whole, tmp_path, capsys):
    _fails(capsys, ["stress", "--report-only", "--out", str(tmp_path)], match="holds no stress test")
    err = _fails(capsys, ["stress", "--report-only", "--seeds", "5", "--shard=0/2", "--out", str(whole)],
                 match="--report-only reads the folder and runs nothing")
    assert "drop --seeds, --shard" in err
    err = _fails(capsys, ["stress", "--report-only", "--seeds", "20", "--out", str(whole)],  # the default, but given
                 match="drop --seeds")


def test_report_only_without_cases_keeps_the_report_there(whole, tmp_path, capsys):
    import shutil

    folder = tmp_path / "gone"
    shutil.copytree(whole, folder)
    shutil.rmtree(folder / "cases")
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match="holds no case of this stress test")
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before


@pytest.mark.parametrize("name, text, why", [
    ("seed_5.json", '{"seed": 5', "not valid JSON"),  # cut short by something other than us
    ("seed_5.json", '{"seed": NaN}', "not valid JSON"),
    ("seed_5.json", '[5]', "not a JSON object"),
    ("seed_0.json", None, "its seed is not the one of its name"),  # seed_1's case, renamed
    ("seed_01.json", None, "not named seed_<seed>.json"),  # a second copy of seed 1
    ("seed_1.json", "other world", "its world seed is not the plan's"),
    ("seed_1.json", "other plan", "a case of another plan"),
    ("seed_1.json", "no scores", "its 'filters' are not those of the filters ekf, submap, bodyfixed"),
    ("seed_1.json", "text score", "ekf: 'position_error_max_norm_m' is not a number"),
    ("seed_1.json", "two axes", "ekf: 'position_error_max_m' is not three numbers"),
    ("seed_1.json", "text nees", "bodyfixed: its NEES series holds something other than numbers"),
    ("seed_1.json", "no facts", "no facts of its run"),
    ("seed_1.json", "no nees field", "ekf: 'nees_pose_mean' is not a number"),
    ("seed_1.json", "half a reading", "ekf: 'rejected_readings' is not a count"),
    ("seed_1.json", "negative steps", "ekf: 'steps' is not a count"),
    ("seed_1.json", "no distance", "its run's facts distance_m, roll_max_deg, pitch_max_deg, landmarks_seen are not"),
    ("seed_1.json", "better score", "edited: its digest does not match its contents"),  # a valid case, changed
    ("seed_1.json", "failed", "edited: its digest does not match its contents"),
    ("seed_x.json", "{}", "not named seed_<seed>.json"),
    ("seed_5.json", "folder", "cannot be read"),
])
def test_a_file_in_cases_that_is_not_a_case_of_the_plan_is_refused(whole, tmp_path, capsys, name, text, why):
    folder = _copy(whole, tmp_path / "broken")
    case = json.loads((whole / "cases" / "seed_1.json").read_text())
    if text is None:
        text = json.dumps(case)
    elif text == "other plan":
        text = json.dumps({**case, "plan": "0123456789abcdef"})
    elif text == "no scores":
        text = json.dumps({**case, "filters": {"ekf": case["filters"]["ekf"]}})
    elif text == "other world":
        text = json.dumps({**case, "world_seed": 77})
    elif text in ("text score", "two axes"):
        field, value = ("position_error_max_norm_m", "big") if text == "text score" else ("position_error_max_m", [1, 2])
        case["filters"]["ekf"][field] = value
        text = json.dumps(case)
    elif text == "text nees":
        case["nees"]["bodyfixed"][3] = "a"
        text = json.dumps(case)
    elif text == "no facts":
        text = json.dumps({**case, "run": {}})
    elif text in ("no nees field", "half a reading", "negative steps"):
        scores = case["filters"]["ekf"]
        if text == "no nees field":
            del scores["nees_pose_mean"]  # null is "undefined"; a missing field is not a case of ours
        else:
            scores.update({"rejected_readings": 1.5} if text == "half a reading" else {"steps": -5})
        text = json.dumps(case)
    elif text == "no distance":
        text = json.dumps({**case, "run": {**case["run"], "distance_m": None}})
    elif text == "better score":
        case["filters"]["bodyfixed"]["position_error_max_norm_m"] /= 2
        text = json.dumps(case)
    elif text == "failed":
        text = json.dumps({k: case[k] for k in ("seed", "world_seed", "plan", "digest")} | {"failed": "it failed"})
    if text == "folder":
        (folder / "cases" / name).mkdir()
    else:
        (folder / "cases" / name).write_text(text)
    before = (folder / "stress.json").read_bytes()
    err = _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match=f"{name}' is not a case of this stress")
    assert why in err
    assert (folder / "stress.json").read_bytes() == before
    # a run finds it before any work, not after
    err = _fails(capsys, ["stress", "--seeds", "4", "--new-worlds", "--out", str(folder), *SHORT], match=why)
    assert not (folder / "cases" / "seed_3.json").exists()


def test_an_edited_plan_is_refused(whole, tmp_path, capsys):
    folder = _copy(whole, tmp_path / "edited")
    plan = json.loads((folder / "plan.json").read_text())
    (folder / "plan.json").write_text(json.dumps({**plan, "new_worlds": False}))
    _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match="edited: its id does not match")
    (folder / "plan.json").write_text(json.dumps({**plan, "reproduce": "rm -rf ~"}))  # outside the id, but checked
    _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match="edited: its id does not match")
    (folder / "plan.json").write_text(json.dumps({**plan, "filters": 1}))
    _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match="'filters' is a int")
    (folder / "plan.json").write_text('"scenario_toml filters settings new_worlds version"')
    _fails(capsys, ["stress", "--report-only", "--out", str(folder)], match="not a JSON object")


def test_without_matplotlib_the_report_has_no_figure_and_says_so(whole, tmp_path, monkeypatch, capsys):
    import sys

    folder = _copy(whole, tmp_path / "copy")  # its stress.png, of these cases, must go with the new report
    (folder / "cases" / "seed_2.json").unlink()
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails as if not installed
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    assert "no stress.png: the figure needs matplotlib" in capsys.readouterr().out
    assert not (folder / "stress.png").exists() and (folder / "stress.md").exists()


def test_sigterm_stops_the_run_with_one_line_and_no_workers_left(tmp_path):
    """A batch scheduler's time limit: SIGTERM to the parent alone, mid-run; the cases
    saved so far stay, and a rerun finishes the rest."""
    import os
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "term"
    cmd = [sys.executable, "-m", "rover_testbed.cli", "stress", "--seeds", "50", "--duration", "20", "--jobs", "2",
           "--out", str(folder)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 120
    while not list(folder.glob("cases/seed_*.json")):  # until the first case is saved: the run is under way
        assert proc.poll() is None, proc.communicate()[1].decode()
        assert time.monotonic() < deadline, "no case saved in 120 s"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and err.decode() == ("rover-testbed: terminated; the cases finished so far are kept: "
                                                       "rerun the same command to resume\n")

    def survivors():
        return subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True).stdout.split()

    deadline = time.monotonic() + 10
    while survivors() and time.monotonic() < deadline:  # the workers end on their parent's death
        time.sleep(0.05)
    assert survivors() == []  # the workers went with the parent
    assert not (folder / "stress.json").exists()
    done = len(list((folder / "cases").glob("seed_*.json")))
    assert 1 <= done < 50 and not [p for p in (folder / "cases").iterdir() if p.name.startswith(".")]


def test_a_worker_that_dies_stops_the_run_with_one_line(tmp_path, capsys, monkeypatch):
    """A worker killed mid-case (the out-of-memory killer) ends the run with one line
    instead of a wait for ever; the other cases are kept and a rerun does only the lost one."""
    import os
    import signal

    real = stress_mod.run_case

    def dies_on_seed_1(scenario, seed, *rest):  # forked workers inherit the patch
        if seed == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(scenario, seed, *rest)

    monkeypatch.setattr(stress_mod, "run_case", dies_on_seed_1)
    folder = tmp_path / "dies"
    args = ["stress", "--seeds", "3", "--jobs", "2", "--out", str(folder), *SHORT]
    err = _fails(capsys, args, match="a worker process died (killed by SIGKILL: out of memory?)")
    assert "rerunning resumes" in err
    assert not (folder / "cases" / "seed_1.json").exists() and not (folder / "stress.json").exists()
    monkeypatch.setattr(stress_mod, "run_case", real)
    assert main(args) == 0
    assert sorted(p.name for p in (folder / "cases").glob("seed_*.json")) == [f"seed_{i}.json" for i in range(3)]


def test_a_folder_that_cannot_take_cases_is_refused_before_any_work(tmp_path, capsys):
    folder = tmp_path / "k"
    folder.mkdir()
    (folder / "cases").write_text("")
    err = _fails(capsys, ["stress", "--seeds", "2", "--out", str(folder), *SHORT], match="is a file, not a folder")
    assert "cases" in err and sorted(p.name for p in folder.iterdir()) == ["cases"]  # no plan.json either


def test_report_numbers_have_no_exponent_where_a_reader_would_not_expect_one():
    assert [format_number(v) for v in (3811.4, 999.7, -999.7, 12.345, 0.05123, None)] == \
        ["3811", "1000", "-1000", "12.3", "0.0512", "-"]
    assert format_number(10150.0, 4) == "10150" and format_number(1121, 4) == "1121"  # Table 2's counts
    # an overconfident filter's NEES: digits that are its own, not 16 or 302 of them
    assert [format_number(v) for v in (999_999.0, 2.807899157592159e15, -1e302)] == ["999999", "2.81e+15", "-1e+302"]
    assert format_number(999_999.6) == format_number(1e6) == "1e+06"  # the rounded value decides
    from rover_testbed.cli.filtering import _fmt  # the run table's cells, alike

    assert [_fmt(v) for v in (12345.6, 0.0512345, [1.5, 2000.4], None, True)] == ["12346", "0.0512", "1.5/2000", "-",
                                                                                  "yes"]


def test_spreads_and_the_worst_axis():
    assert stress_report.spread(list(range(1, 12))) == {"median": 6.0, "p90": 10.0, "worst": 11.0}
    assert stress_report.spread([None, 2.0]) == {"median": 2.0, "p90": 2.0, "worst": 2.0}
    assert stress_report.extent([3.0, 1.0, 2.0]) == {"min": 1.0, "median": 2.0, "max": 3.0}
    assert stress_report._score({"attitude_error_max_deg": [0.1, 0.5, 0.2]}, "attitude_error_max_deg") == 0.5


def test_the_figure_counts_a_diverged_run_as_beyond_every_value():
    """A diverged run's scores cover only its steps before it stopped: in the figure's
    distribution it never arrives, so the curve ends at the fraction that did not diverge."""
    from rover_testbed.viz.stress_figure import distribution

    def case(err, diverged=False):
        return {"filters": {"mine": {"position_error_max_norm_m": err, "diverged": diverged}}}

    x, y, label = distribution([case(0.4), case(0.01, True), case(0.2), case(0.3)], "mine", "position_error_max_norm_m")
    np.testing.assert_array_equal(x, [0.2, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(y, [0.0, 0.25, 0.5, 0.75])
    assert label == "mine (1 of 4 diverged)"
    x, y, label = distribution([case(0.4), case(0.2)], "mine", "position_error_max_norm_m")
    assert y[-1] == 1.0 and label == "mine"
    x, y, label = distribution([case(0.4), case(None), case(0.1, True)], "mine", "position_error_max_norm_m")
    assert y[-1] == 1 / 3 and label == "mine (1 of 3 diverged, 1 without one)"


def test_the_figure_writes_large_and_small_ticks_short():
    """An overconfident filter's NEES spans 1e4 and more: 10000 and 20000 side by side ran
    into each other."""
    from rover_testbed.viz.stress_figure import tick_label

    assert [tick_label(v) for v in (0.0005, 0.001, 0.5, 20.0, 5000.0, 1e4, 2e4, 5e6)] == \
        ["5e-4", "0.001", "0.5", "20", "5000", "1e4", "2e4", "5e6"]


def test_the_same_heightmap_at_another_path_joins_the_folder(tmp_path, capsys):
    """A cluster node with its own copy of the data: the heightmap counts by its contents."""
    heights = 0.1 * np.add.outer(np.sin(np.linspace(0, 6, 120)), np.cos(np.linspace(0, 6, 120)))
    for node in ("a", "b"):
        (tmp_path / node).mkdir()
        np.save(tmp_path / node / "h.npy", heights)
        (tmp_path / node / "s.toml").write_text('name = "hm"\nduration_s = 2.0\n[terrain]\nheightmap = "h.npy"\n'
                                                '[landmarks]\ncount = 30\n')
    folder = tmp_path / "st"
    for k, node in enumerate("ab"):  # the cases fail (the path leaves this small map): that is their result
        rc = main(["stress", "--scenario", str(tmp_path / node / "s.toml"), "--filters", "ekf", "--seeds", "2",
                   "--shard", f"{k}/2", "--out", str(folder), "--quiet"])
        assert rc == (1 if k else 0)  # the last writes the report: no case completed, exit status 1
        if k == 0:  # what this run did says its case failed
            assert "ran 1 case (1 failed: the report's Failed cases), 0 already done" in capsys.readouterr().out
    assert sorted(p.name for p in (folder / "cases").iterdir()) == ["seed_0.json", "seed_1.json"]
    assert "error: no case of the stress test completed: all 2 failed (" in capsys.readouterr().err
    assert main(["stress", "--report-only", "--out", str(folder)]) == 1
    capsys.readouterr()
    (tmp_path / "b" / "s.toml").write_text('name = "hm"\nduration_s = 3.0\n[terrain]\nheightmap = "h.npy"\n'
                                           '[landmarks]\ncount = 30\n')
    err = _fails(capsys, ["stress", "--scenario", str(tmp_path / "b" / "s.toml"), "--filters", "ekf", "--seeds", "3",
                          "--out", str(folder), "--quiet"], match="another plan")
    assert "scenario (duration_s 2.0 there, 3.0 here);" in err and "terrain.heightmap" not in err
    # a preset's terrain against the heightmap's: the scenario differs, and says how
    (tmp_path / "c.toml").write_text('name = "hm"\nduration_s = 2.0\n[terrain]\npreset = "flat"\n'
                                     '[landmarks]\ncount = 30\n')
    err = _fails(capsys, ["stress", "--scenario", str(tmp_path / "c.toml"), "--filters", "ekf", "--seeds", "1",
                          "--out", str(folder), "--quiet"], match="another plan")
    assert 'terrain.heightmap "(a file, by its SHA-256)" there, "" here' in err


def test_a_plan_being_written_by_another_process_is_waited_for(whole, tmp_path):
    """Where the file system has no hard links, a starting shard makes plan.json empty and
    then writes it: one starting at that moment reads it once written, not as broken."""
    import threading

    folder = tmp_path / "racing"
    folder.mkdir()
    (folder / "plan.json").write_text("")
    text = (whole / "plan.json").read_text()
    writer = threading.Timer(0.3, lambda: (folder / "plan.json").write_text(text))
    writer.start()
    try:
        assert stress_mod._read_plan_written(folder)["id"] == json.loads(text)["id"]
    finally:
        writer.join()
    (folder / "plan.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):  # one that stays broken is said so, after the wait
        stress_mod._read_plan_written(folder, wait_s=0.2)


def _with_the_old_id_rule(folder, plan: dict) -> None:
    """Write ``plan`` into ``folder`` with its id as 927c5fd made it (a heightmap's path in
    it), and its cases as that plan's."""
    plan["id"] = stress_mod._digest({k: plan[k] for k in stress_mod._IDENTITY
                                     if k in plan or k not in stress_mod._LATER_KEYS})
    plan["digest"] = stress_mod._digest({k: v for k, v in plan.items() if k != "digest"})
    (folder / "plan.json").write_text(json.dumps(plan))
    for path in (folder / "cases").glob("seed_*.json"):
        case = dict(json.loads(path.read_text()), plan=plan["id"])
        case.pop("digest", None)  # that version's cases had none
        path.write_text(json.dumps(case))


def test_a_heightmap_plan_of_an_earlier_version_still_reports(tmp_path, capsys):
    """Plans made before the code's hash was in them hashed the heightmap's path into their
    id: their rule is kept for them, so such a folder still reports (and takes no new cases)."""
    np.save(tmp_path / "h.npy", np.zeros((60, 60)))
    (tmp_path / "s.toml").write_text('name = "hm"\nduration_s = 2.0\n[path]\nradius_m = 4.0\n[terrain]\n'
                                     'heightmap = "h.npy"\n[landmarks]\ncount = 20\n')  # a circle on the small map
    folder = tmp_path / "st"
    base = ["stress", "--scenario", str(tmp_path / "s.toml"), "--filters", "ekf", "--out", str(folder), "--quiet"]
    assert main(base + ["--seeds", "1"]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    for key in ("code_sha256", "numpy", "commit"):  # as 927c5fd wrote it, with its id rule
        del plan[key]
    _with_the_old_id_rule(folder, plan)
    assert stress_mod.read_plan(folder)["id"] == plan["id"]
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    capsys.readouterr()
    err = _fails(capsys, base + ["--seeds", "2"], match="another plan")
    assert "terrain.heightmap" not in err and "takes no new cases" in err
    assert "here: SHA-256 " in err  # a hash it did not record: short
    # one made between the two rules: the code's hash in it, its id with the heightmap's path
    plan = json.loads((folder / "plan.json").read_text())
    plan.update(code_sha256="0" * 64, numpy="0", commit=None)
    _with_the_old_id_rule(folder, plan)
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0


def test_cases_without_a_plan_are_not_taken_over(whole, tmp_path, capsys):
    """A folder whose plan.json went (deleted, not copied): a run of other options must not
    write its own plan there, which would make every case another plan's."""
    import shutil

    folder = shutil.copytree(whole, tmp_path / "copy")
    (folder / "plan.json").unlink()
    for cmd in (["stress", "--out", str(folder), "--quiet"], ["stress", "--report-only", "--out", str(folder)]):
        err = _fails(capsys, cmd, match="holds 3 case files in cases/ but no plan.json")
        assert f"{folder / 'stress.json'} holds a copy of it under \"plan\"" in err
    assert not (folder / "plan.json").exists()
    (folder / "plan.json").write_text(json.dumps(json.loads((folder / "stress.json").read_text())["plan"]))
    assert main(["stress", "--seeds", "3", "--new-worlds", "--out", str(folder), *SHORT]) == 0  # as it was


def test_report_only_tells_an_unfinished_shard_from_seeds_no_run_asked_for(whole, tmp_path, capsys):
    """Every run records the seeds its shard takes on: a seed taken on without a case is a
    shard that did not finish; one between the cases that no run took on was never asked."""
    import shutil

    folder = shutil.copytree(whole, tmp_path / "copy")
    assert len(list((folder / "asked").glob("*.json"))) == 1  # one run of seeds 0..2, whole
    (folder / "cases" / "seed_1.json").unlink()
    moved = json.loads((folder / "cases" / "seed_2.json").read_text())
    moved["seed"] = moved["world_seed"] = 5  # a case of seed 5, as if a run of --seed 5 had made it
    moved["digest"] = stress_mod._case_digest(moved)
    (folder / "cases" / "seed_5.json").write_text(json.dumps(moved))
    capsys.readouterr()
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    err = capsys.readouterr().err
    assert "note: no case yet of seed 1, which a run took on: it did not finish, or still runs" in err
    assert "note: no case of seeds 3, 4 (between 0 and 5): no run asked for them" in err
    assert "seed 2" not in err and "seed 5" not in err
    # another shard of the same seeds: a record of its own; a rerun of it: none more
    for _ in range(2):
        assert main(["stress", "--seeds", "3", "--new-worlds", "--shard", "1/2", "--out", str(folder), *SHORT]) == 0
        assert len(list((folder / "asked").glob("*.json"))) == 2
    (folder / "asked" / "broken.json").write_text("{")
    (folder / "asked" / ".0123abcd.json.x1y2z3.json").write_text("")  # a writer's temporary file: not a record
    shutil.rmtree(folder / "cases")
    (folder / "cases").mkdir()
    shutil.copy(whole / "cases" / "seed_0.json", folder / "cases")
    shutil.copy(whole / "cases" / "seed_2.json", folder / "cases")
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    err = capsys.readouterr().err
    assert "broken.json in " in err and "not a record" in err and "no case yet of seed 1," in err
    assert ".0123abcd" not in err
    shutil.rmtree(folder / "asked")  # a folder of an earlier version: no records, the question as before
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    assert "note: no case of seed 1 (between 0 and 2): a shard that did not finish, or seeds no run asked for?" in (
        capsys.readouterr().err)


@pytest.mark.parametrize("seeds", [[[0, 10**12]], [[5, 0]], [[0, 5.5]], [[0, True]], [], [[-3, 5]]])
def test_a_record_of_asked_seeds_no_run_writes_is_not_read(whole, tmp_path, capsys, seeds):
    """A hand-written record: a trillion seeds (which would fill the memory), a range
    reversed, of fractions, booleans, none, negative: noted as not a record, not used."""
    import shutil

    folder = shutil.copytree(whole, tmp_path / "copy")
    (folder / "asked" / "zz.json").write_text(json.dumps({"seeds": seeds, "shard": [0, 3]}))
    capsys.readouterr()
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    err = capsys.readouterr().err
    assert "zz.json in " in err and "is not a record of the seeds a run asked for" in err
    assert "shard 1/3" not in err and "shard 2/3" not in err


def test_report_only_names_a_shard_that_never_started(whole, tmp_path, capsys):
    """Shards 0/3 and 1/3 of seeds 0..2 ran, 2/3 never did: its seed is named with the
    shard that owns it, not as a seed no run asked for."""
    import shutil

    folder = shutil.copytree(whole, tmp_path / "copy")
    shutil.rmtree(folder / "asked")
    (folder / "cases" / "seed_2.json").unlink()
    for k in (0, 1):  # their cases are there already: each run only records its shard
        assert main(["stress", "--seeds", "3", "--new-worlds", "--shard", f"{k}/3", "--out", str(folder), *SHORT]) == 0
    moved = json.loads((folder / "cases" / "seed_1.json").read_text())
    moved["seed"] = moved["world_seed"] = 4  # a case beyond the gap, as if a run of --seed 4 had made it
    moved["digest"] = stress_mod._case_digest(moved)
    (folder / "cases" / "seed_4.json").write_text(json.dumps(moved))
    capsys.readouterr()
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    err = capsys.readouterr().err
    assert ("note: no case of seed 2: shard 2/3 of --seed 0 --seeds 3, which other shards of it recorded, has no "
            "record of its own: no run of it started") in err
    assert "no case of seed 3 (between 0 and 4): no run asked for it" in err  # 2 is not among these
    assert "no case yet" not in err
    assert main(["stress", "--seeds", "3", "--new-worlds", "--shard", "2/3", "--out", str(folder), *SHORT]) == 0
    capsys.readouterr()
    assert main(["stress", "--report-only", "--out", str(folder)]) == 0
    assert "shard 2/3" not in capsys.readouterr().err


def test_an_edited_heightmap_is_another_plan_and_another_run(tmp_path, capsys):
    """A scenario names its heightmap by path: the file's SHA-256 is in the stress plan's
    identity and in the Run's fingerprint, so an edited file neither mixes its cases in
    nor lets Estimates of the old ground be scored against a Run of the new."""
    from rover_testbed.config import load_scenario
    from rover_testbed.run import load_run

    heights = tmp_path / "h.npy"
    np.save(heights, np.zeros((200, 200)))
    scenario = tmp_path / "s.toml"
    scenario.write_text('name = "flatmap"\nduration_s = 3.0\n[terrain]\nheightmap = "h.npy"\n[landmarks]\ncount = 50\n')
    folder = tmp_path / "st"
    base = ["stress", "--scenario", str(scenario), "--filters", "ekf", "--out", str(folder), "--quiet"]
    assert main(base + ["--seeds", "1"]) == 0
    run_a, est_a = tmp_path / "a.npz", tmp_path / "a_ekf.npz"
    assert main(["simulate", "--scenario", str(scenario), "--out", str(run_a), "--quiet"]) == 0
    assert main(["slam", str(run_a), "--out", str(est_a), "--quiet"]) == 0
    x = np.linspace(0.0, 6.0, 200)
    np.save(heights, 0.2 * np.add.outer(np.sin(x), np.cos(x)))
    capsys.readouterr()
    assert main(base + ["--seeds", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds a stress test of another plan: the heightmap file's contents (SHA-256 there" in err
    assert err.endswith("and the heightmap as it was")
    with pytest.raises(InputError, match="changed since this stress test started"):  # a case's worker checks too
        stress_mod.run_case(load_scenario(str(scenario)), 1, ["ekf"],
                            heightmap_sha256=json.loads((folder / "plan.json").read_text())["heightmap_sha256"])
    plan = json.loads((folder / "plan.json").read_text())  # as a plan made before it held the heightmap's hash
    for key in ("heightmap_sha256", "code_sha256", "numpy", "commit"):  # and the code's: they came in that order
        del plan[key]
    plan["id"] = stress_mod.plan_id(plan)
    plan["digest"] = stress_mod._digest({k: v for k, v in plan.items() if k != "digest"})
    (folder / "plan.json").write_text(json.dumps(plan))
    assert main(base + ["--seeds", "2"]) == 2
    err = capsys.readouterr().err
    assert "the heightmap file's contents (there: not recorded" in err
    assert "made before plans recorded rover-testbed's code (its .py files but viz/, models/, terrains/) and numpy version" in err
    assert "takes no new cases" in err
    run_b = tmp_path / "b.npz"
    assert main(["simulate", "--scenario", str(scenario), "--out", str(run_b), "--quiet"]) == 0
    a, b = load_run(run_a), load_run(run_b)
    assert a.scenario_toml == b.scenario_toml and a.fingerprint != b.fingerprint
    _fails(capsys, ["figures", str(run_b), str(est_a), "--out", str(tmp_path / "f")], None,
           "made from another Run (its scenario or heightmap differs)")


def test_a_worker_that_ends_itself_is_said_so(tmp_path, capsys, monkeypatch):
    """Code that ends its worker with os._exit(0) mid-case: the line says so, not the
    SIGTERM the other workers were stopped with."""
    import os

    real = stress_mod.run_case

    def exits_on_seed_1(scenario, seed, *rest):  # forked workers inherit the patch
        if seed == 1:
            os._exit(0)
        return real(scenario, seed, *rest)

    monkeypatch.setattr(stress_mod, "run_case", exits_on_seed_1)
    args = ["stress", "--seeds", "3", "--jobs", "2", "--out", str(tmp_path / "ends"), *SHORT]
    _fails(capsys, args, match="a worker process died (one ended by itself, exit status 0, with work in hand")


def test_the_same_filters_in_another_order_are_the_same_stress_test(tmp_path, capsys):
    """--filters submap,ekf resumes a folder made with --filters ekf,submap: a case runs each
    filter alone on its Run, so the order changes no result; the plan keeps one order."""
    folder = tmp_path / "order"
    assert main(["stress", "--seeds", "1", "--filters", "submap,ekf", "--out", str(folder), *SHORT]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    assert plan["filters"] == ["ekf", "submap"] and "--filters ekf,submap" in plan["reproduce"]  # said alike
    report = (folder / "stress.json").read_bytes()
    capsys.readouterr()
    assert main(["stress", "--seeds", "1", "--filters", "ekf,submap", "--out", str(folder), *SHORT]) == 0
    assert "ran 0 cases, 1 already done" in capsys.readouterr().out
    assert json.loads((folder / "plan.json").read_text()) == plan and (folder / "stress.json").read_bytes() == report


def test_a_case_whose_file_appeared_meanwhile_is_not_run_again(tmp_path):
    """Two processes on one folder: the worker's last look before it runs a case finds the
    other's file and runs nothing (a scenario of None would fail if it ran)."""
    done = tmp_path / "seed_3.json"
    done.write_text("{}")
    assert stress_mod._run_case_unless_done((done, None, 3)) is None
    with pytest.raises(AttributeError):  # the file absent: it does run the case
        stress_mod._run_case_unless_done((tmp_path / "seed_4.json", None, 4))


def test_the_record_of_asked_seeds_keeps_seeds_with_gaps(tmp_path):
    """Seeds given through the Python API need not be one range: 0-2, 5, 9-10 are recorded
    as those ranges and read back as those seeds, each shard its own share."""
    seeds = [0, 1, 2, 5, 9, 10]
    stress_mod.record_asked(tmp_path, seeds, (1, 2))
    (record,) = (tmp_path / "asked").glob("*.json")
    assert json.loads(record.read_text())["seeds"] == [[0, 2], [5, 5], [9, 10]]
    asked = stress_mod.asked_seeds(tmp_path)
    assert asked.seeds == {1, 5, 10} and asked.unread == []
    assert asked.unstarted == [((0, 2), [[0, 2], [5, 5], [9, 10]], [0, 2, 9])]
