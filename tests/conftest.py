import os

import pytest

from rover_testbed.config import load_scenario
from rover_testbed.sim.simulate import simulate

LONG = os.environ.get("ROVER_TESTBED_LONG") == "1"


@pytest.fixture(scope="session")
def paper_run():
    """The paper scenario, full length (400 s of physics, a few seconds of wall time)."""
    return simulate(load_scenario("paper"))


@pytest.fixture(scope="session")
def quiet_run():
    """60 s of the paper scenario with every noise off."""
    s = load_scenario("paper").without_noise()
    s.duration_s = 60.0
    return simulate(s)


def scenario(name="paper", **overrides):
    s = load_scenario(name)
    for key, value in overrides.items():
        obj = s
        *parts, last = key.split("__")
        for p in parts:
            obj = getattr(obj, p)
        setattr(obj, last, value)
    return s
