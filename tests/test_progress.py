"""Progress where stderr is not a terminal (a cluster job's log): plain lines, now and then."""

import io

from rover_testbed import progress
from rover_testbed.progress import LOG_INTERVAL_S, LogLines, progress_bar


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_a_log_gets_a_line_a_minute_with_the_time_left_from_this_runs_own_rate():
    clock, out = Clock(), io.StringIO()
    bar = LogLines(40, "stress", "case", initial=10, clock=clock, stream=out)  # 10 done before: a resumed run
    clock.t += 30
    bar.update()
    assert out.getvalue() == ""  # none in the first minute
    clock.t += LOG_INTERVAL_S
    bar.update(2)  # 3 done in 90 s: 27 left take 810 s
    assert out.getvalue() == "stress: 13/40 cases (32 %), 0:01:30 elapsed, about 0:13:30 left\n"
    clock.t += 10
    bar.update()
    assert out.getvalue().count("\n") == 1  # not again within the minute
    clock.t += 5
    bar.close()  # after a line, a last one
    assert out.getvalue().splitlines()[-1] == "stress: 14/40 cases (35 %), 0:01:45 elapsed, about 0:11:22 left"


def test_a_short_run_writes_no_line():
    clock, out = Clock(), io.StringIO()
    bar = LogLines(3, "table2", "seed", clock=clock, stream=out)
    for _ in range(3):
        clock.t += 5
        bar.update()
    bar.close()
    assert out.getvalue() == ""


def test_lines_only_where_stderr_is_not_a_terminal_and_only_when_asked(monkeypatch):
    monkeypatch.setattr(progress, "_is_terminal", lambda stream: False)
    assert isinstance(progress_bar(True, 5, "stress", "case", log_lines=True), LogLines)
    assert progress_bar(False, 5, "stress", "case", log_lines=True) is None  # --quiet
    bar = progress_bar(True, 5, "simulate", "tick")  # a tqdm bar that tqdm keeps off a log
    assert not isinstance(bar, LogLines) and bar.disable
    bar.close()
    monkeypatch.setattr(progress, "_is_terminal", lambda stream: True)
    bar = progress_bar(True, 5, "stress", "case", initial=2, log_lines=True)
    assert not isinstance(bar, LogLines) and bar.n == 2  # tqdm counts the rate from there
    bar.close()


def test_hours_are_carried_out_of_the_minutes_and_a_finished_run_has_no_time_left():
    clock, out = Clock(), io.StringIO()
    bar = LogLines(4, "table2", "seed", clock=clock, stream=out)
    clock.t += 3600 + 15 * 60 + 7  # 1 h 15 min 7 s for the first seed
    bar.update()
    assert out.getvalue() == "table2: 1/4 seeds (25 %), 1:15:07 elapsed, about 3:45:21 left\n"
    clock.t += 3 * 4507
    bar.update(3)
    bar.close()
    assert out.getvalue().splitlines()[-1] == "table2: 4/4 seeds (100 %), 5:00:28 elapsed"
