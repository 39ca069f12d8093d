"""`scripts/compare_runs.py`: how far two Runs of the same seeds drive apart."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rover_testbed.errors import InputError

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"
sys.path.insert(0, str(SCRIPTS))
import compare_runs  # noqa: E402


def test_a_run_against_itself_and_against_a_moved_copy(quiet_run):
    same = compare_runs.compare(quiet_run, quiet_run)
    assert same["position_diff_max_m"] == 0.0 and same["attitude_diff_max_deg"] == [0.0, 0.0, 0.0]
    pos, euler = quiet_run.truth_pos.copy(), quiet_run.truth_euler.copy()
    k = len(pos) // 2
    pos[k] += [0.03, 0.04, 0.0]  # 5 cm at one tick
    euler[-1, 2] += 2 * np.pi - 1e-3  # the same yaw but 1 mrad, a turn away: 0.057 deg, not 360
    moved = dataclasses.replace(quiet_run, truth_pos=pos, truth_euler=euler)
    d = compare_runs.compare(quiet_run, moved)
    assert d["position_diff_max_m"] == pytest.approx(0.05) and d["at_s"] == quiet_run.truth_t[k]
    assert d["attitude_diff_max_deg"] == [0.0, 0.0, pytest.approx(np.degrees(1e-3))]
    other_seed = dataclasses.replace(quiet_run, scenario_toml=quiet_run.scenario_toml.replace("seed = 0", "seed = 1", 1))
    with pytest.raises(InputError, match="different scenarios or seeds"):
        compare_runs.compare(quiet_run, other_seed)


def test_the_command_prints_its_lines_and_refuses_a_missing_file(quiet_run, tmp_path):
    quiet_run.save(tmp_path / "a.npz")
    done = subprocess.run([sys.executable, str(SCRIPTS / "compare_runs.py"), str(tmp_path / "a.npz"),
                           str(tmp_path / "a.npz")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "true position: up to 0 m apart" in done.stdout, done.stderr
    done = subprocess.run([sys.executable, str(SCRIPTS / "compare_runs.py"), str(tmp_path / "a.npz"),
                           str(tmp_path / "nope.npz")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "nope.npz" in done.stderr
