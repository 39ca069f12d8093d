"""The paper's claims (Table 2) on the paper scenario, in physics.

Marked ``long``: CI runs two seeds; ``ROVER_TESTBED_LONG=1`` runs five (the issue's
"seed 0 and at least 4 more"). ``rover-testbed table2 --seeds 20`` gives the full table.
"""

import dataclasses

import numpy as np
import pytest

from rover_testbed.config import load_scenario
from rover_testbed.metrics import summarize
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import run_filter
from rover_testbed.slam.submap_size import default_submap_size

from conftest import LONG

SEEDS = range(5) if LONG else range(2)


@pytest.fixture(scope="module", params=SEEDS)
def scores(request, paper_run):
    run = paper_run if request.param == 0 else simulate(dataclasses.replace(load_scenario("paper"), seed=request.param))
    out = {}
    for name in ("ekf", "submap", "bodyfixed"):
        est = run_filter(run, name)
        out[name] = summarize(run, est)
    # a local map joins once it holds the submap size: one frame's readings can overshoot it
    out["local_bound"] = default_submap_size(run) + int(np.bincount(run.cam_frame).max())
    return out


@pytest.mark.long
@pytest.mark.parametrize("name, max_position_m, max_angle_deg", [
    ("ekf", 1.0, 0.5),  # Table 2, standard EKF-SLAM
    ("bodyfixed", 0.5, 0.5),  # Table 2, body-fixed SLAM with submaps
])
def test_table2_accuracy_claims(scores, name, max_position_m, max_angle_deg):
    s = scores[name]
    assert not s["diverged"]
    assert max(s["position_error_max_m"]) < max_position_m
    assert max(s["attitude_error_max_deg"]) < max_angle_deg


@pytest.mark.long
def test_submap_filters_filter_fewer_features_than_ekf(scores):
    for name in ("submap", "bodyfixed"):
        n = scores[name]["features_in_state_max"]
        assert n <= scores["local_bound"]
        assert n < scores["ekf"]["features_in_state_max"] / 2
