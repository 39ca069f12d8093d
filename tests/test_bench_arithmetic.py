"""`scripts/bench_arithmetic.py` counts what its docstring says: every block product a
filter runs on its covariance happens inside a kernel whose flops it counts."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import bench_arithmetic  # noqa: E402
from rover_testbed.slam import ekf_core, run_filter  # noqa: E402


def test_every_block_product_of_the_body_fixed_filter_is_in_a_counted_kernel(quiet_run, monkeypatch):
    depth, outside = [0], []
    for owner, attr in bench_arithmetic.KERNELS + [bench_arithmetic.READ_OUT]:
        def wrapped(*args, _f=getattr(owner, attr), **kwargs):
            depth[0] += 1
            try:
                return _f(*args, **kwargs)
            finally:
                depth[0] -= 1

        monkeypatch.setattr(owner, attr, wrapped)
    real = ekf_core.block_diag_rows

    def spy(J, C, M, below=None):
        if not depth[0]:
            outside.append(M.shape)
        return real(J, C, M, below)

    monkeypatch.setattr(ekf_core, "block_diag_rows", spy)
    est = run_filter(quiet_run, "bodyfixed", {"submap_size": 20})
    assert est.features_added[-1] > 40  # more than two submaps' worth: joins ran
    assert outside == []  # e.g. the local map carried into its base frame before each join


def test_the_local_map_before_each_join_is_counted(quiet_run):
    flops, _, calls, _ = bench_arithmetic.count(quiet_run, "bodyfixed", {"submap_size": 20})
    assert calls["join"] >= 2 and calls["_local_map"] == calls["join"]  # in the run, before the read-out
    assert flops["_local_map"] > 0
