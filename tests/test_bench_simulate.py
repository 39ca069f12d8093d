"""`scripts/bench_simulate.py` on a scenario it cannot time occlusion in."""

import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def test_a_scenario_without_landmarks_in_range_is_reported_not_a_traceback(tmp_path):
    (tmp_path / "none.toml").write_text('name = "none"\nduration_s = 2.0\n[landmarks]\ncount = 0\n')
    done = subprocess.run([sys.executable, str(SCRIPTS / "bench_simulate.py"), "--repeat", "1", "--scenario",
                           str(tmp_path / "none.toml")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and not done.stderr, done.stderr
    assert "not timed: no landmark within the camera's range" in done.stdout
