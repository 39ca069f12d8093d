"""`scripts/bench_filters.py` reports what its columns say: the joins of a run are those
in its timed part, not the final read-out's (after it)."""

import re
import sys
from pathlib import Path

import numpy as np
import pytest

from rover_testbed.config import load_scenario
from rover_testbed.sim.simulate import simulate

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import bench_arithmetic  # noqa: E402
import bench_filters  # noqa: E402


@pytest.fixture(scope="module")
def run_50():
    """50 s of the paper scenario without noise: 3 joins, and a 4th in the final read-out."""
    s = load_scenario("paper").without_noise()
    s.duration_s = 50.0
    return simulate(s)


def test_growth_counts_the_joins_of_the_run_and_the_read_out_s_apart(quiet_run):
    with bench_filters._timed_joins() as log:
        est, local, in_run = bench_filters._run_logging_joins(quiet_run, "bodyfixed", {"submap_size": 1000}, log)
        assert in_run == [] and len(log) == 1  # no join in the run; the read-out joins its one submap
        np.testing.assert_array_equal(local, est.step_wall_time)
        log.clear()
        est, local, in_run = bench_filters._run_logging_joins(quiet_run, "bodyfixed", {"submap_size": 20}, log)
    _, _, calls, _ = bench_arithmetic.count(quiet_run, "bodyfixed", {"submap_size": 20})
    assert len(in_run) == calls["join"] >= 2 and log[: len(in_run)] == in_run
    np.testing.assert_allclose(est.step_wall_time.sum() - local.sum(), sum(d for _, d, _ in in_run), rtol=1e-9)


def test_breakdown_leaves_the_final_read_out_out(run_50, monkeypatch, capsys):
    monkeypatch.setattr(bench_filters, "simulate", lambda scenario: run_50)
    bench_filters.bench_breakdown()
    out = capsys.readouterr().out
    for name in ("submap", "bodyfixed"):
        _, _, calls, _ = bench_arithmetic.count(run_50, name)
        _, _, with_read_out, _ = bench_arithmetic.count(run_50, name, through_read_out=True)
        assert with_read_out["join"] == calls["join"] + 1  # the case: the read-out joins a submap
        line = next(ln for ln in out.splitlines() if ln.startswith(name))
        assert calls["join"] >= 1 and f"join {{}} ms ({calls['join']} x" in re.sub(r"join \d+ ms", "join {} ms", line)
