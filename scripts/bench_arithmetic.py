"""The arithmetic each filter does on the paper scenario, counted kernel by kernel, and
the flop rate each reaches: what the body-fixed / EKF time ratio would be at equal flop
rates, and how much faster per flop the body-fixed filter would have to run to go below.

    .venv/bin/python scripts/bench_arithmetic.py [--seed S] [--sizes 30,54,80,120,180] [--landmarks N]

Every product whose cost grows with the state is counted from the shapes it runs with,
as the code runs it (a multiply-add is 2 flops; ``V @ V.T`` is the symmetric rank-k
product numpy hands to BLAS syrk, ``n (n + 1) k``); what is O(1) or O(k) in the readings
(camera Jacobians, pose compositions) is left out, so each filter's count is a lower
bound on its work. The gain multiplies H by its blocks (the sensor columns and one 3 x 3
block per reading), as the code does. Before each join the body-fixed filter carries its
local map into the submap's base frame (``_local_map``: two block passes over its
covariance, O(m^2)); the submap filter's local map is already in that frame. At the same flop rate, wall times would be in the
ratio of the counts: for body-fixed / EKF to go below its flop ratio, the body-fixed filter would have
to run its arithmetic faster per flop than EKF-SLAM does. The per-kernel rates (exclusive
time) are a check on the counts: none may exceed the machine's peak, printed first.
Reports ratios and rates; never asserts on time. Run it on a quiet machine.
"""

from __future__ import annotations

import dataclasses
import time

import rover_testbed  # noqa: F401  first: single-threaded BLAS, as the CLI runs
import numpy as np
from bench_common import Parser, positive_ints, run_main
from bench_filters import instrumented

from rover_testbed.cli.options import validated
from rover_testbed.config import load_scenario
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import bodyfixed, ekf_core, joining, joining_filter, run_filter

KERNELS = [(ekf_core, "predict_block"), (ekf_core, "update_stacked"), (ekf_core, "correct"),
           (ekf_core, "augment"), (bodyfixed.BodyFixedSlam, "_compound"), (bodyfixed.BodyFixedSlam, "_local_map"),
           (joining.GlobalMap, "join")]
# (a join calls correct through its own import, not patched: its correction stays in the join)
# the final read-out joins the last submap into a copy of the map, after the timed run
READ_OUT = (joining_filter.JoiningFilter, "landmark_estimates")
NAMES = ("ekf", "submap", "bodyfixed")


def _block_diag_rows(k: int, cols: int) -> int:
    """:func:`ekf_core.block_diag_rows` on (6 + 3k) x cols: a 6 x 6 and k 3 x 3 blocks."""
    return 2 * 36 * cols + k * 2 * 9 * cols


def _syrk(n: int, k: int) -> int:
    return n * (n + 1) * k


def join_shares(args) -> tuple[int, int]:
    """``(s, k)`` of a join: the submap's landmarks the global map already holds, of its k."""
    glob, lm_ids = args[0], [int(i) for i in args[2]]
    known = set(glob.ids)
    return sum(1 for i in lm_ids if i in known), len(lm_ids)


def kernel_flops(name: str, args, kwargs=None) -> int:
    """Flops of one call of kernel ``name`` with ``args`` and ``kwargs`` (before it runs)."""
    if name == "predict_block":  # rows = F P[r, :], P_rr = rows[:, r] F^T
        buf, r = args[0], args[1]
        d = r.stop - r.start
        return 2 * d * d * buf.n + 2 * d**3
    if name == "update_stacked":  # B = P H^T and S = H B by H's blocks, chol(S)
        buf, sensor, slots = args[0], args[1], args[2]
        m = 3 * len(slots)
        c = len(sensor) + 3  # H's nonzeros in a row
        return 2 * buf.n * c * m + 2 * m * c * m + m**3 // 3
    if name == "correct":  # V = B L^-T (trsm), x += V a, P -= V V^T (syrk, then the subtraction)
        n, k = args[1].shape
        return n * k * k + 2 * n * k + _syrk(n, k) + n * n
    if name == "augment":  # cross = G P[idx, :], P_mm = cross[:, idx] G^T
        buf, idx, m = args[0], args[1], args[2]
        q = len(np.asarray(m).reshape(-1, 3))
        return 2 * 3 * q * len(idx) * buf.n + 2 * 3 * q * len(idx) * 3 * q
    if name == "_compound":  # A = T P_ei + U P_ii / 2; T P_ee by its blocks, then by T^T (every 3-column
        # group by Ct^T, the base's two redone by J_b); + A U^T (rank 6); + its transpose
        flt = args[0]
        if not (kwargs or {}).get("after_update") and flt.motion.empty:  # nothing to move: it returns at once
            return 0
        n, k = flt.buf.n - 8, len(flt.slots)
        return (_block_diag_rows(k, 6) + 2 * n * 36 + _block_diag_rows(k, n) + 2 * 9 * n * n // 3 + 2 * 36 * n
                + 2 * n * 6 * n + n * n)
    if name == "_local_map":  # A P_mm A^T by A's blocks, twice: J_inv, a 3 x 3 per landmark and the
        # (3k, 6) block under J_inv (its product and its addition), on (6 + 3k) columns
        flt = args[0]
        k = len(flt.slots)
        mv = 6 + 3 * k
        return 2 * (_block_diag_rows(k, mv) + 2 * 3 * k * 6 * mv + 3 * k * mv)
    if name == "join":  # transform the submap (Eqs. 50-55), then the constraint filter (Eqs. 56-62)
        N = args[0].buf.n
        s, k = join_shares(args)
        mv = 6 + 3 * k
        flops = 2 * mv * 36 + 2 * mv * 6 * mv + 2 * _block_diag_rows(k, mv) + 2 * mv * 6 * (N - 6)
        if s:
            n, c = N + 3 * (k - s), 3 * s  # the state after the new landmarks are appended; constraints
            flops += n * c + c**3 // 3 + n * c * c + 2 * n * c + _syrk(n, c) + n * n
        return flops
    raise KeyError(name)


def count(run, name: str, settings=None, kernels=None, through_read_out: bool = False):
    """``(flops, seconds, calls)`` per kernel of one run of filter ``name`` (exclusive
    times), up to the final read-out, which runs after the timed part of a run (through it
    with ``through_read_out``), and the ``(s, k)`` of each join (:func:`join_shares`).
    ``kernels``: the (owner, name) pairs to instrument, ``KERNELS`` and the read-out by
    default (a variant filter adds its own read-out, named as ``READ_OUT``'s)."""
    flops: dict[str, int] = {}
    calls: dict[str, int] = {}
    shares: list[tuple[int, int]] = []
    at_read_out: dict[str, float] = {}

    def add(kernel, args, kwargs):
        if kernel == READ_OUT[1]:
            if not through_read_out:
                at_read_out.update(spent)
        elif not at_read_out:
            flops[kernel] = flops.get(kernel, 0) + kernel_flops(kernel, args, kwargs)
            calls[kernel] = calls.get(kernel, 0) + 1
            if kernel == "join":
                shares.append(join_shares(args))

    with instrumented(KERNELS + [READ_OUT] if kernels is None else kernels, exclusive=True, before=add) as (spent, _):
        run_filter(run, name, settings)
    return flops, dict(at_read_out or spent), calls, shares


def best_wall(run, name: str, settings=None, repeat: int = 3) -> float:
    """The fastest of ``repeat`` runs of filter ``name`` (s), without its final landmark
    read-out, which a run's wall time leaves out."""
    return min(run_filter(run, name, settings).wall_time for _ in range(repeat))


def peak_rate() -> float:
    """GFlop/s of a 1000 x 1000 dgemm, best of 5: what one core can do at best."""
    a = np.random.default_rng(0).random((1000, 1000))
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    return 2e-9 * 1000**3 / best


def main(argv=None):
    ap = Parser(doc=__doc__)
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the paper scenario's Run (default: 0)")
    ap.add_argument("--sizes", type=positive_ints, default="30,54,80,120,180",
                    help="submap sizes for the body-fixed sweep, comma-separated")
    ap.add_argument("--landmarks", type=int, help="landmarks in the paper scenario (default: its 200)")
    args = ap.parse_args(argv)
    sizes = args.sizes
    scenario = dataclasses.replace(load_scenario("paper"), seed=args.seed)
    if args.landmarks is not None:
        scenario.landmarks.count = args.landmarks
    scenario = validated(scenario, args)  # before any work; a bad option named as typed
    print(f"peak: {peak_rate():.0f} GFlop/s (1000 x 1000 dgemm, one core)")
    run = simulate(scenario)
    run_filter(run, "ekf")  # warm-up

    print(f"\n== arithmetic per kernel (paper scenario, {scenario.landmarks.count} landmarks, seed {args.seed}; "
          "Mflop, and GFlop/s in its own time) ==")
    kernels = [k for _, k in KERNELS]
    print("| filter | " + " | ".join(kernels) + " | total Mflop | vs ekf | wall s (best of 3) | vs ekf | GFlop/s |")
    print("|---" * (len(kernels) + 6) + "|")
    totals, walls, shares = {}, {}, {}
    for name in NAMES:
        flops, spent, _, shares[name] = count(run, name)
        totals[name], walls[name] = sum(flops.values()), best_wall(run, name)
        cells = [f"{flops[k] / 1e6:.0f} ({1e-9 * flops[k] / spent[k]:.1f})" if flops.get(k) else "-" for k in kernels]
        print(f"| {name} | " + " | ".join(cells) + f" | {totals[name] / 1e6:.0f} | {totals[name] / totals['ekf']:.2f} | "
              f"{walls[name]:.3f} | {walls[name] / walls['ekf']:.2f} | {1e-9 * totals[name] / walls[name]:.1f} |")

    later = shares["bodyfixed"][1:]  # the first join starts the global map: nothing shared
    if later:
        s, k = zip(*later)
        print(f"\nbody-fixed's joins after the first: {min(s)}-{max(s)} of the submap's {min(k)}-{max(k)} landmarks "
              f"already in the global map (median {np.median(np.array(s) / np.array(k)):.0%})")

    print("\n== body-fixed against the submap size: arithmetic and wall time relative to EKF-SLAM ==")
    print("| submap size | joins | local Mflop | join Mflop | flop ratio | wall ratio |")
    print("|---|---|---|---|---|---|")
    for size in sizes:
        settings = {"submap_size": size}
        flops, _, calls, _ = count(run, "bodyfixed", settings)
        total = sum(flops.values())
        print(f"| {size} | {calls.get('join', 0)} | {(total - flops.get('join', 0)) / 1e6:.0f} | "
              f"{flops.get('join', 0) / 1e6:.0f} | {total / totals['ekf']:.2f} | "
              f"{best_wall(run, 'bodyfixed', settings) / walls['ekf']:.2f} |")


if __name__ == "__main__":
    run_main(main)
