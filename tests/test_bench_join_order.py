"""The join-order benchmark's divide-and-conquer variant (scripts/bench_join_order.py)
computes what the README quotes it for: the same final map as sequential joining, with
fewer joins into the global map and less join arithmetic."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import bench_join_order  # noqa: E402
from rover_testbed.slam import FILTERS, run_filter  # noqa: E402


@pytest.fixture
def tree_filter(monkeypatch):
    monkeypatch.setitem(FILTERS, bench_join_order.TREE, bench_join_order.TreeJoinBodyFixed)
    return bench_join_order.TREE


def test_divide_and_conquer_gives_the_sequential_final_map_with_less_join_arithmetic(paper_run, tree_filter):
    from bench_arithmetic import KERNELS, READ_OUT, count

    seq, tree = run_filter(paper_run, "bodyfixed"), run_filter(paper_run, tree_filter)
    assert not seq.diverged and not tree.diverged
    np.testing.assert_array_equal(tree.landmark_ids, seq.landmark_ids)
    assert np.abs(tree.landmark_pos - seq.landmark_pos).max() < 0.01  # m: the same fusions, other linearisation points
    sd_seq, sd_tree = (np.sqrt(np.trace(e.landmark_cov, axis1=1, axis2=2)) for e in (seq, tree))
    assert np.abs(sd_tree / sd_seq - 1).max() < 0.01
    # before folding, the pending maps' overlaps are not fused: the pose is no better known,
    # but it is the same pose (the pending maps' bases composed in), within the errors
    assert np.trace(tree.pose_cov[-1][:3, :3]) >= np.trace(seq.pose_cov[-1][:3, :3])
    assert np.abs(tree.pose[:, :3] - seq.pose[:, :3]).max() < 0.5  # m; 0.19-0.25 over seeds 0-4
    assert np.abs(tree.pose[:, 3:] - seq.pose[:, 3:]).max() < np.radians(0.5)

    # the joins counted through the final read-out, where the pending maps fold in
    kernels = KERNELS + [READ_OUT, (bench_join_order.TreeJoinBodyFixed, "landmark_estimates")]
    flops_seq, _, calls_seq, _ = count(paper_run, "bodyfixed", kernels=kernels, through_read_out=True)
    flops_tree, _, calls_tree, _ = count(paper_run, tree_filter, kernels=kernels, through_read_out=True)
    assert calls_tree["join"] == calls_seq["join"]  # as many merges, fewer of them into the big map
    assert flops_tree["join"] < 0.9 * flops_seq["join"]  # 0.80 on seed 0


def test_the_join_time_taken_off_is_that_of_the_run_whose_wall_time_is_kept(quiet_run, monkeypatch):
    """The ratio without the joins takes off the joins' time of the fastest run, not another's."""
    import time

    from rover_testbed.slam.joining import GlobalMap

    runs, join = [0], GlobalMap.join
    real_run_filter = bench_join_order.run_filter

    def counted(*args, **kwargs):
        runs[0] += 1
        return real_run_filter(*args, **kwargs)

    def slow_in_the_first_run(self, *args):
        if runs[0] == 1:
            time.sleep(0.3)  # that run is the slower by far: its joins must not be taken off the other
        return join(self, *args)

    monkeypatch.setattr(bench_join_order, "run_filter", counted)
    monkeypatch.setattr(GlobalMap, "join", slow_in_the_first_run)
    wall, joins = bench_join_order.best_wall_and_joins(quiet_run, "bodyfixed", repeat=2)
    assert runs[0] == 2 and 0 < joins < 0.3 and joins < wall


def test_divide_and_conquer_takes_the_default_size_rule_of_the_whole_map(tree_filter, monkeypatch):
    """With the default setting each submap's threshold grows with the map's landmarks (the
    global map and the pending maps together), as the sequential filter's does with its
    global map, so both orders go through the same thresholds (GROWTH raised: a short
    run's map is small)."""
    from rover_testbed.slam import submap_size
    from rover_testbed.slam.events import filter_events
    from synthetic import feed, make_run

    run = make_run(add_noise=True, seed=3, duration=60.0)  # 5 joins, some while a map is pending
    monkeypatch.setattr(submap_size, "GROWTH", 2.0)
    sizes = {}
    for name in ("bodyfixed", tree_filter):
        flt, seen = FILTERS[name].from_run(run), []
        for _ in feed(flt, filter_events(run, 0.2)):
            if not seen or flt.submap_size != seen[-1]:
                seen.append(flt.submap_size)
        sizes[name] = seen
    assert len(sizes["bodyfixed"]) >= 4  # the threshold grew three times at least
    assert sizes[tree_filter] == sizes["bodyfixed"]
