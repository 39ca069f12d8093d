"""Join order on the paper scenario: the paper's sequential map joining against a
divide-and-conquer order (Paz, Tardos and Neira, "Divide and Conquer: EKF SLAM in O(n)",
IEEE T-RO 2008), for the body-fixed filter: arithmetic of the joins, wall time against
EKF-SLAM's, and accuracy.

    .venv/bin/python scripts/bench_join_order.py [--seeds N] [--repeat R]

Sequential (the paper's, Sec. 4.3): every finished submap joins the global map, so each
join costs O(N^2 s) in the global map's N entries for s shared landmarks. Divide and
conquer: finished submaps are kept as maps of their own (each in its start frame, its end
pose as its base, independent of the others) and a map joins the one before it when that
one holds no more submaps than it (a binary counter; the global map, with the initial
pose's prior, is the first): fewer joins into the big map, at the price of larger ones.
The rover pose in G composes the global base with every pending map's base and the local
pose (the maps are independent); the final map folds the pending maps in. The same
join (:meth:`rover_testbed.slam.joining.GlobalMap.join`) does every merge. A benchmark
variant, not a filter: its per-frame landmark record is left empty.

The final read-out runs after a run's timed part; it joins the last submap (both orders)
and folds the pending maps in (divide and conquer), so its joins are counted and its time
added to every filter's wall time here.

Reports counts, ratios and errors; never asserts on time. Run it on a quiet machine.
"""

from __future__ import annotations

import dataclasses

import rover_testbed  # noqa: F401  first: single-threaded BLAS, as the CLI runs
import numpy as np
from bench_arithmetic import KERNELS, READ_OUT, count
from bench_common import Parser, positive_int, run_main
from bench_filters import instrumented, read_out_of

from rover_testbed.config import load_scenario
from rover_testbed.geometry import compose_gaussian
from rover_testbed.metrics import summarize
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import FILTERS, run_filter
from rover_testbed.slam.bodyfixed import BASE, BodyFixedSlam
from rover_testbed.slam.ekf_core import StateBuffer
from rover_testbed.slam.joining import GlobalMap

TREE = "bodyfixed_tree"


def merge(a: GlobalMap, b: GlobalMap) -> GlobalMap:
    """Join map ``b`` (in the frame of ``a``'s base, its own base its end pose) into ``a``."""
    a.join(b.base.copy(), b.ids, b.x[6:].reshape(-1, 3), b.P)
    return a


def as_map(pose, ids, landmarks, P) -> GlobalMap:
    """A submap in its start frame (``pose``, ``ids``, ``landmarks`` (k, 3) and their joint
    covariance ``P``, as ``_local_map`` gives them) as a map of its own: the end pose its base."""
    out = GlobalMap(pose, P[:6, :6])
    out.buf = StateBuffer(np.r_[pose, np.ravel(landmarks)], P)
    out.ids = [int(i) for i in ids]
    return out


class TreeJoinBodyFixed(BodyFixedSlam):
    """The body-fixed filter with divide-and-conquer joins (see the module's docstring)."""

    name = TREE
    _pending: list  # [(map, submaps in it)], oldest first, after the global map

    def __init__(self, *args, **kwargs):
        self._pending, self._glob_submaps, self._base_cache = [], 0, None
        super().__init__(*args, **kwargs)

    def _join_if_full(self, readings: int) -> None:
        self._count_frame(readings)
        if self.n_landmarks < self.submap_size:
            return
        self._pending.append((as_map(*self._local_map()), 1))
        while self._pending:
            (m, count_m) = self._pending[-1]
            if len(self._pending) >= 2 and self._pending[-2][1] <= count_m:
                prev, count_prev = self._pending[-2]
                self._pending[-2:] = [(merge(prev, m), count_prev + count_m)]
            elif self._glob_submaps <= count_m:
                self._pending.pop()
                merge(self.glob, m)
                self._glob_submaps += count_m
            else:
                break
        self._base_cache = None
        in_maps = set(self.glob.ids).union(*(m.ids for m, _ in self._pending))  # the whole map's landmarks
        self._start_next_submap(len(in_maps))

    def _base_in_g(self):
        """The current submap's base in G with its covariance: the global base composed
        with every pending map's (all independent); changes only at a join."""
        if self._base_cache is not None:
            return self._base_cache
        pose, cov = self.glob.base[None].copy(), self.glob.base_cov[None].copy()
        for m, _ in self._pending:
            pose, cov = compose_gaussian(pose, cov, m.base[None].copy(), m.base_cov[None].copy())
        self._base_cache = (pose[0], cov[0])
        return self._base_cache

    def _anchor_parts(self):
        P = self.buf.P
        pose, cov = self._base_in_g()
        return pose.copy(), cov.copy(), self.buf.x[BASE].copy(), P[BASE, BASE].copy()

    def landmark_estimates(self):
        """The global map with the pending maps and the current submap folded in (a copy)."""
        saved = self.glob
        self.glob = saved.copy(room=3 * (sum(m.n_landmarks for m, _ in self._pending) + self.n_landmarks))
        try:
            for m, _ in self._pending:
                merge(self.glob, m)  # reads m, leaves it as it was
            return super().landmark_estimates()
        finally:
            self.glob = saved

    def current_landmarks(self, ids):
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))


def best_wall_and_joins(run, name: str, repeat: int) -> tuple[float, float]:
    """``(wall, joins)`` of the fastest of ``repeat`` runs of filter ``name`` (s): its wall
    time with its final read-out's, and the time that same run spent in joins (the
    read-out's too), so that ``wall - joins`` is one run's time without them."""
    best = (np.inf, 0.0)
    for _ in range(repeat):
        with instrumented([read_out_of(name), (GlobalMap, "join")]) as (spent, _):
            wall = run_filter(run, name).wall_time + spent.get("landmark_estimates", 0.0)
        best = min(best, (wall, spent.get("join", 0.0)))
    return best


def main(argv=None):
    ap = Parser(doc=__doc__)
    ap.add_argument("--seeds", type=positive_int, default=5, help="noise seeds 0..N-1 of the paper scenario (default: 5)")
    ap.add_argument("--repeat", type=positive_int, default=3, help="runs of each filter; the fastest is kept")
    args = ap.parse_args(argv)
    FILTERS[TREE] = TreeJoinBodyFixed  # for this process only: run_filter finds it by name
    kernels = KERNELS + [READ_OUT, (TreeJoinBodyFixed, "landmark_estimates")]
    names = ("ekf", "bodyfixed", TREE)
    print(f"== join order, paper scenario ({args.seeds} seeds; wall time the fastest of {args.repeat}; joins and "
          "wall times include the final read-out) ==")
    print("| seed | filter | joins | join Mflop | total Mflop | flop ratio | wall s | wall ratio | ratio without "
          "the joins | max triaxial position error m | final landmark RMSE m |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = {n: [] for n in names}
    base = load_scenario("paper")
    for seed in range(args.seeds):
        run = simulate(dataclasses.replace(base, seed=seed))
        run_filter(run, "ekf")  # warm-up
        out = {}
        for n in names:
            flops, _, calls, _ = count(run, n, kernels=kernels, through_read_out=True)
            score = summarize(run, run_filter(run, n))
            wall, join_s = best_wall_and_joins(run, n, args.repeat)  # the joins' time from the same run
            out[n] = (sum(flops.values()), flops.get("join", 0), calls.get("join", 0), wall, join_s,
                      max(score["position_error_max_m"]), score["landmark_error_rmse_m"])
        ekf_flops, ekf_wall = out["ekf"][0], out["ekf"][3]
        for n in names:
            total, joins_f, joins, wall, join_s, err, lm = out[n]
            rows[n].append((total / ekf_flops, wall / ekf_wall, (wall - join_s) / ekf_wall, err))
            print(f"| {seed} | {n} | {joins} | {joins_f / 1e6:.0f} | {total / 1e6:.0f} | {total / ekf_flops:.2f} | "
                  f"{wall:.3f} | {wall / ekf_wall:.2f} | {(wall - join_s) / ekf_wall:.2f} | {err:.3f} | {lm:.3f} |")
    print("\nmedians over seeds:")
    for n in names[1:]:
        med = np.median(np.array(rows[n]), axis=0)
        print(f"- {n}: flop ratio {med[0]:.2f}, wall ratio {med[1]:.2f} ({med[2]:.2f} without the joins), max triaxial "
              f"position error {med[3]:.3f} m")


if __name__ == "__main__":
    run_main(main)
