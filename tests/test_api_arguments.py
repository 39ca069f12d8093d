"""The Python API's entry points refuse arguments of the wrong kind with one clear line
(InputError naming the function, the argument and how to get the right thing), as the
command line does, instead of an AttributeError from deep inside."""

import pytest

from conftest import scenario
from rover_testbed.errors import InputError
from rover_testbed.metrics import summarize
from rover_testbed.run import load_run
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import load_estimates, run_filter
from rover_testbed.viz import record, write_figures


@pytest.fixture(scope="module")
def run_est():
    run = simulate(scenario(duration_s=4.0))
    return run, run_filter(run, "ekf")


CASES = [
    (lambda r, e, d: run_filter("run.npz"), "run_filter: run: expected a Run (load_run(path), or simulate(scenario)), "
                                            "got 'run.npz'"),
    (lambda r, e, d: run_filter(e), "run_filter: run: expected a Run (load_run(path), or simulate(scenario)), got an "
                                    "Estimates"),
    (lambda r, e, d: summarize(e, r), "summarize: run: expected a Run"),
    (lambda r, e, d: summarize(r, None), "summarize: estimates: expected an Estimates (load_estimates(path), or "
                                         "run_filter(run, name)), got None"),
    (lambda r, e, d: record(r, ["ekf.npz"], rrd_path=d / "a.rrd"), "record: estimates[0]: expected an Estimates"),
    (lambda r, e, d: record(r, e, rrd_path=d / "a.rrd"), "record: estimates must be a list of Estimates (one: [est]"),
    (lambda r, e, d: record(r, [e], rrd_path=d / "a.txt"), "record: rrd_path: '"),
    (lambda r, e, d: write_figures(e, [r], d), "write_figures: run: expected a Run"),
    (lambda r, e, d: write_figures(r, [], d), "write_figures: no Estimates"),
    (lambda r, e, d: write_figures(r, [e], None), "write_figures: out_dir: expected a path (a str or pathlib.Path), "
                                                  "got None"),
    (lambda r, e, d: load_run(5), "load_run: expected a path (a str or pathlib.Path), got 5"),
    (lambda r, e, d: load_estimates(None), "load_estimates: expected a path"),
    (lambda r, e, d: e.save(d / "x.txt"), "Estimates.save: '"),
    (lambda r, e, d: r.save(d / "noext"), "Run.save: '"),
]


@pytest.mark.parametrize("call, message", CASES, ids=[m.split(":")[0] + f"-{i}" for i, (_, m) in enumerate(CASES)])
def test_a_wrong_argument_is_said_in_one_line(run_est, tmp_path, call, message):
    run, est = run_est
    with pytest.raises(InputError) as caught:
        call(run, est, tmp_path)
    text = str(caught.value)
    assert text.startswith(message) and "\n" not in text, text
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_events_of_another_period_than_the_settings_are_refused(run_est):
    """The Estimates record the settings' period: events made for another would score
    poses at other times than it says."""
    from rover_testbed.slam.events import filter_events

    run, est = run_est
    same = run_filter(run, "ekf", {"period": 0.4}, events=filter_events(run, 0.4))
    assert same.settings["period"] == 0.4 and len(same.t) == len(est.t) // 2
    for settings_period, events_period in ((0.4, 0.2), (0.2, 0.4)):
        with pytest.raises(InputError, match=f"end {events_period:g} s apart .* the settings' period is "
                                             f"{settings_period:g} s"):
            run_filter(run, "ekf", {"period": settings_period}, events=filter_events(run, events_period))
