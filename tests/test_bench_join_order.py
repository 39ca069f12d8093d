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
    # before folding, the pending maps' overlaps are not fused: the pose is no better known
    assert np.trace(tree.pose_cov[-1][:3, :3]) >= np.trace(seq.pose_cov[-1][:3, :3])

    kernels = KERNELS + [READ_OUT, (bench_join_order.TreeJoinBodyFixed, "landmark_estimates")]
    flops_seq, _, _, _ = count(paper_run, "bodyfixed", kernels=kernels)
    flops_tree, _, _, _ = count(paper_run, tree_filter, kernels=kernels)
    assert flops_tree["join"] < 0.8 * flops_seq["join"]
