"""Benchmarks of the filters: wall time on the paper scenario, the EKF update cost as the
state grows, per-step cost against map size (denser maps on the paper's circle: growth; a
longer exploration traverse: explore), and the submap size threshold (with the landmarks
read over consecutive frames, which its default's growth rests on).

    .venv/bin/python scripts/bench_filters.py [all|paper|breakdown|update|growth|explore|submap]
        [--seeds N] [--repeat R] [--plot PNG]

Reports per-step costs and ratios; never asserts on time. Run it on a quiet machine: the
2-core machines here share cores, and a second busy process inflates every number.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path

import rover_testbed  # noqa: F401  first: single-threaded BLAS, as the CLI runs
import numpy as np

from bench_common import Parser, positive_int, run_main

from rover_testbed.atomic import atomic_path, check_writable
from rover_testbed.paths import extra_install_hint
from rover_testbed.config import load_scenario
from rover_testbed.metrics import summarize
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import run_filter
from rover_testbed.slam import ekf_core as core
from rover_testbed.slam.ekf import EkfSlam


def bench_paper(seeds: int, repeat: int = 3):
    """Whole-run filter wall time on the paper scenario, and body-fixed / EKF.

    Each seed's filters run ``repeat`` times, interleaved, and each keeps its fastest run
    (the least disturbed by other work on the machine); the ratio is taken per seed."""
    print(f"== paper scenario: filter wall time (400 s, 200 landmarks; best of {repeat}, interleaved) ==")
    base = load_scenario("paper")
    names = ("ekf", "submap", "bodyfixed")
    rows = []
    for seed in range(seeds):
        run = simulate(dataclasses.replace(base, seed=seed))
        best = {n: np.inf for n in names}
        for _ in range(repeat):
            for n in names:
                best[n] = min(best[n], run_filter(run, n).wall_time)
        rows.append(best)
        steps = len(run_filter(run, "ekf").t)
        print(f"seed {seed}: " + ", ".join(f"{n} {t:.3f} s ({1e3 * t / steps:.3f} ms/step)" for n, t in best.items())
              + f"; bodyfixed/ekf {best['bodyfixed'] / best['ekf']:.2f}, submap/ekf {best['submap'] / best['ekf']:.2f}")
    paper = {"ekf": " (paper: 69 s)", "bodyfixed": " (paper: 41 s)"}  # Table 2; the paper times no submap filter alone
    for n in names:
        print(f"{n:9s} median {np.median([r[n] for r in rows]):.3f} s{paper.get(n, '')}")
    ratios = [r["bodyfixed"] / r["ekf"] for r in rows]
    print(f"bodyfixed/ekf median {np.median(ratios):.2f}, range {min(ratios):.2f}-{max(ratios):.2f} (paper 0.59)")


def bench_update(sizes=(100, 200, 400, 800), repeats=30):
    """Median cost of one frame update (10 re-observed landmarks) at n landmarks in state."""
    print("== EKF update cost vs state size (one frame, 10 re-observed landmarks) ==")
    from rover_testbed.camera_model import MastGeometry
    from rover_testbed.slam.motion import MotionNoise

    geom = MastGeometry((0.35, 0.0, 0.125), 1.0)
    noise = MotionNoise(0.05, 0.1, 0.0, 0.2, 3e-4, 0.002, 1e-4)
    R = np.diag([1.0, 0.07, 0.07]) ** 2
    rng = np.random.default_rng(0)
    prev = None
    for n in sizes:
        flt = EkfSlam(np.zeros(6), np.eye(6) * 1e-4, geom, noise, R, 0.07**2, gate=None)
        pts = np.column_stack([rng.uniform(2, 25, n), rng.uniform(-10, 10, n), rng.uniform(-1, 1, n)])
        from rover_testbed.camera_model import h

        mast = np.array([0.0, 0.2])
        z = h(np.zeros(6), pts, mast, geom)
        for lo in range(0, n, 50):  # augment in frames of 50
            flt.update_frame(mast, np.arange(lo, min(lo + 50, n)), z[lo : lo + 50])
        ids = np.arange(10)
        costs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            core.begin_frame(flt.buf, mast, flt.mast_var)
            core.observe(flt.buf, flt.slots, ids, z[:10], flt.R, flt.geom, None)
            costs.append(time.perf_counter() - t0)
        med = np.median(costs)
        growth = f", x{med / prev[1]:.1f} for x{n / prev[0]:.0f} landmarks" if prev else ""
        print(f"n = {n:4d} landmarks (state {8 + 3 * n}): {1e3 * med:.2f} ms per frame update{growth}")
        prev = (n, med)


@contextlib.contextmanager
def _timed_joins():
    """While active, GlobalMap.join logs ``(start, duration, global landmarks after)`` of
    every join (perf_counter, s) to the list it yields."""
    from rover_testbed.slam.joining import GlobalMap

    join, log = GlobalMap.join, []

    def timed(self, *args):
        t0 = time.perf_counter()
        join(self, *args)
        log.append((t0, time.perf_counter() - t0, self.n_landmarks))

    GlobalMap.join = timed
    try:
        yield log
    finally:
        GlobalMap.join = join


def _run_logging_joins(run, name, settings, log):
    """``run_filter`` with the time each camera frame spent in joins logged: returns the
    Estimates, the per-step wall time without the joins (s) and the joins of the run (the
    entries of ``log`` made in its camera frames). The final read-out's join, after the
    timed part of the run, is in ``log`` but not among the run's joins."""
    from rover_testbed import slam
    from rover_testbed.slam.events import frame_events

    cls = slam.FILTERS[name]
    per_frame, in_run = [], []

    class Logged(cls):
        def update_frame(self, *args):
            n0 = len(log)
            out = super().update_frame(*args)
            per_frame.append(sum(d for _, d, _ in log[n0:]))
            in_run.extend(log[n0:])
            return out

    slam.FILTERS[name] = Logged
    try:
        est = run_filter(run, name, settings)
    finally:
        slam.FILTERS[name] = cls
    local = est.step_wall_time.copy()
    for frame, spent in zip(frame_events(run), per_frame):  # the frames in the order they ran
        if spent:
            local[min(int(np.searchsorted(est.t, frame.t - 1e-9)), len(local) - 1)] -= spent
    return est, local, in_run


def bench_growth(counts=(200, 800, 2000), durations=(400.0, 400.0, 100.0), fixed_size=54, plot=None, repeat=1,
                 scenario="paper"):
    """Per-step cost of each filter as the map grows (paper scenario, more landmarks).

    The map grows twice: over a run (landmarks accumulate), and with the density. Columns:
    mean per-step cost in the first and the last quarter of the run, all in and without
    the joins ("local": the filtering the submap size bounds), and the joins of the run
    apart, with the global map's size at the last one, and then the final read-out's join
    (the last submap joined into a copy of the map, after the timed run: in no other column). Each submap filter runs with the default size
    rule (three camera frames' worth of readings, so it grows with the density, and more for
    a submap that starts with a large global map) and with
    the paper scenario's default size ``fixed_size`` at every density; a frame's readings
    can overshoot the threshold, so the local map is bounded by the size plus one frame.
    The 2000-landmark run is cut to 100 s: EKF-SLAM's frame update is O(N^2) in a state of
    up to 3000 entries there. ``plot``: also write a figure of the per-step costs over each
    run to that PNG path. ``repeat``: runs of each case, the fastest kept. ``scenario``: the
    preset whose landmark count and duration each case sets (see :func:`bench_explore`).
    Returns the curves: (panel title, filter label, t, all-in and local step costs)."""
    print(f"== per-step cost as the map grows ({scenario} scenario; ms per 0.2 s step, first / last quarter of the "
          f"run; fastest of {repeat}) ==")
    print("| landmarks | run | filter | submap size | filtered state max (lm) | all in | local (no joins) | "
          "joins in the run | ms per join, mean (last, global lm after it) | read-out join ms | total s | vs ekf |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    with _timed_joins() as log:
        curves = []  # (panel title, label, t, all-in step cost, local step cost) for the figure
        for count, duration in zip(counts, durations):
            s = load_scenario(scenario)
            s.landmarks.count = count
            s.duration_s = duration
            run = simulate(s)
            panel = f"{count} landmarks" + (f", {duration:.0f} s" if len(set(counts)) < len(counts) else "")
            ekf_total = None
            cases = [("ekf", None), ("submap", None), ("bodyfixed", None), ("submap", fixed_size), ("bodyfixed", fixed_size)]
            for name, size in cases:
                best = None
                for _ in range(repeat):  # keep the least disturbed run (the estimates are the same)
                    log.clear()
                    est, local, in_run = _run_logging_joins(run, name, {} if size is None else {"submap_size": size},
                                                            log)
                    if best is None or est.wall_time < best[0].wall_time:
                        best = est, local, in_run, log[len(in_run):]
                est, local, joins_log, read_out = best
                first, last = est.t <= 0.25 * duration, est.t > 0.75 * duration

                def ms(x, sel):
                    return f"{1e3 * x[sel].mean():.2f}"

                if joins_log:
                    joins = (f"{len(joins_log)} | {1e3 * np.mean([d for _, d, _ in joins_log]):.1f} "
                             f"({1e3 * joins_log[-1][1]:.1f}, {joins_log[-1][2]})")
                else:
                    joins = "- | -"
                joins += f" | {1e3 * sum(d for _, d, _ in read_out):.1f}" if read_out else " | -"
                size_txt = "-" if name == "ekf" else (f"{size}" if size else "default")
                ekf_total = est.wall_time if name == "ekf" else ekf_total
                print(f"| {count} | {duration:.0f} s | {name} | {size_txt} | {est.landmarks_in_state.max()} | "
                      f"{ms(est.step_wall_time, first)} / {ms(est.step_wall_time, last)} | "
                      f"{ms(local, first)} / {ms(local, last)} | {joins} | {est.wall_time:.1f} | "
                      f"{est.wall_time / ekf_total:.2f} |")
                curves.append((panel, f"{name}" + ("" if size_txt in ("-", "default") else f", size {size}"),
                               est.t, est.step_wall_time, local))
    if plot:
        _plot_growth(curves, plot)
    return curves


def bench_explore(durations=(500.0, 1000.0, 2000.0), fixed_size=200, plot=None, repeat=1):
    """:func:`bench_growth` on the exploration traverse (``scenarios/traverse.toml``): the
    map grows with the distance driven (150, 300 and 600 m), as in the large-scale
    exploration the paper is about. The submap filters run
    with the default size and with ``fixed_size``. ``plot``: a figure of each filter's
    time so far against the distance driven, on the longest run."""
    curves = bench_growth(counts=(1600,) * len(durations), durations=durations, fixed_size=fixed_size,
                          repeat=repeat, scenario="traverse")
    if plot:
        _plot_cumulative([c for c in curves if c[0] == curves[-1][0]], plot, speed=load_scenario("traverse").path.speed_m_s)


def _plot_cumulative(curves, path, speed):
    """Each filter's wall time so far (s) against the distance driven (m, ``speed`` m/s
    times the run time): one line per filter and size, from one run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colors = {"ekf": "tab:red", "submap": "tab:blue", "bodyfixed": "tab:green"}
    for _, label, t, allin, _ in curves:
        name = label.split(",")[0]
        ax.plot(speed * t, np.cumsum(allin), color=colors[name], ls=":" if "size" in label else "-",
                label=label if "size" in label or name == "ekf" else f"{label}, default size")
    ax.set_xlabel("distance driven (m)")
    ax.set_ylabel("filter wall time so far (s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"Exploration traverse, {curves[0][0]} (scripts/bench_filters.py explore)", fontsize=10)
    fig.tight_layout()
    _save_png(fig, path)


def _save_png(fig, path) -> None:
    with atomic_path(Path(path), suffix=".png") as tmp:  # creates the folder; no half-written figure
        fig.savefig(tmp, format="png", dpi=110)
    print(f"wrote {path}")


def _plot_growth(curves, path, window=50):
    """Per-step cost over the run (moving mean over ``window`` steps), one panel per case
    (``curves``' panel titles): EKF-SLAM and the body-fixed filter all in, and the
    body-fixed filter's local cost (joins taken out) with the default size and with the
    fixed one (dashed, dotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(dict.fromkeys(c[0] for c in curves))  # in the order they ran
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.8), squeeze=False)

    def smooth(y):
        w = min(window, len(y))
        return np.convolve(1e3 * y, np.ones(w) / w, mode="valid"), w

    for ax, panel in zip(axes[0], panels):
        for c, label, t, allin, local in curves:
            if c != panel or label.startswith("submap"):
                continue
            styles = [(allin, "-", label)]
            if label.startswith("bodyfixed"):
                fixed = "size" in label
                styles = [] if fixed else styles
                styles.append((local, ":" if fixed else "--", f"{label}, no joins"))
            for y, ls, name in styles:
                ys, w = smooth(y)
                ax.plot(t[w - 1:], ys, ls=ls, color="tab:red" if label == "ekf" else "tab:green", label=name)
        ax.set_yscale("log")
        ax.set_title(panel)
        ax.set_xlabel("run time (s)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(f"ms per 0.2 s step (mean of {window})")
    axes[0][-1].legend(fontsize=8, loc="lower right")
    fig.suptitle("Per-step cost as the map grows (paper scenario; scripts/bench_filters.py growth)")
    fig.tight_layout()
    _save_png(fig, path)


def bench_submap(sizes=(15, 30, 50, 80, 120, 200), seeds=3):
    """Total cost and accuracy against the submap size threshold (Paz and Neira, 2006)."""
    print("== submap size threshold: cost and accuracy (paper scenario) ==")
    from rover_testbed.slam.submap_size import default_submap_size

    base = load_scenario("paper")
    runs = [simulate(dataclasses.replace(base, seed=seed)) for seed in range(seeds)]
    print(f"default (3 frames' worth of readings r; more only for a global map of more than 9 r / 0.81 landmarks): "
          f"{default_submap_size(runs[0])}")
    for name in ("submap", "bodyfixed"):
        for k in sizes:
            wall, err, nees = [], [], []
            for run in runs:
                est = run_filter(run, name, {"submap_size": k})
                s = summarize(run, est)
                wall.append(est.wall_time)
                err.append(max(s["position_error_max_m"]))
                nees.append(s["nees_pose_mean"])
            print(f"{name:9s} size {k:3d}: wall {np.median(wall):.2f} s, max axis error {np.median(err):.3f} m, "
                  f"NEES {np.median(nees):.1f} (median of {seeds} seeds)")


def bench_sightings(frames=(1, 3, 5, 10, 20, 40, 80)):
    """The law behind the default size's growth (:func:`rover_testbed.slam.submap_size.grown_submap_size`):
    the distinct landmarks read over F consecutive camera frames against ``r sqrt(F)``, for
    r readings a frame (median over the Run's frames), on the paper circle and the traverse."""
    from rover_testbed.slam.submap_size import readings_per_frame

    print("== distinct landmarks read over F consecutive frames (median over the run), against r sqrt(F) ==")
    for scenario in ("paper", "traverse"):
        run = simulate(load_scenario(scenario))
        r = readings_per_frame(run)
        per_frame = [set(run.cam_landmark[run.cam_frame == f].tolist()) for f in range(len(run.cam_t))]
        cells = []
        for F in frames:
            distinct = np.median([len(set().union(*per_frame[f:f + F])) for f in range(len(per_frame) - F + 1)])
            cells.append(f"F = {F}: {distinct:.0f} ({distinct / (r * np.sqrt(F)):.2f})")
        print(f"{scenario:8s} r = {r:.0f}: " + ", ".join(cells))


def read_out_of(name: str) -> tuple[type, str]:
    """``(class, "landmark_estimates")``: the final landmark read-out filter ``name`` runs,
    for :func:`instrumented`; the outermost one only (a variant's may call its parent's)."""
    from rover_testbed.slam import FILTERS

    return next(c for c in FILTERS[name].__mro__ if "landmark_estimates" in vars(c)), "landmark_estimates"


@contextlib.contextmanager
def instrumented(funcs, exclusive: bool = False, before=None):
    """While active, every call of the functions ``funcs`` ((owner, attribute name) pairs)
    is timed; yields ``(spent, calls)``: seconds and calls per attribute name.
    ``exclusive``: a call's time leaves out that of the instrumented calls inside it.
    ``before(name, args, kwargs)`` runs before each call (outside the timing)."""
    spent, calls, saved, inner = {}, {}, [], [0.0]  # inner: instrumented time inside the open call
    for owner, attr in funcs:
        original = getattr(owner, attr)
        saved.append((owner, attr, original))

        def timed(*args, _f=original, _k=attr, **kwargs):
            if before is not None:
                before(_k, args, kwargs)
            outer, inner[0] = inner[0], 0.0
            t0 = time.perf_counter()
            try:
                return _f(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                spent[_k] = spent.get(_k, 0.0) + dt - (inner[0] if exclusive else 0.0)
                calls[_k] = calls.get(_k, 0) + 1
                inner[0] = outer + dt

        setattr(owner, attr, timed)
    try:
        yield spent, calls
    finally:
        for owner, attr, original in reversed(saved):
            setattr(owner, attr, original)


def bench_breakdown(seed: int = 0):
    """Where each filter's time goes on the paper scenario: total and mean time per call
    of its steps (increments ahead, prediction, camera frame, the pending motion applied,
    compounding, join, the shared frame update),
    timed by wrapping those methods for one run of each filter, up to its final read-out
    (which runs after the run's timed part: a submap filter's last join is left out)."""
    print("== paper scenario: where the time goes (one run per filter, times per call) ==")
    from rover_testbed.slam import bodyfixed, ekf, ekf_core, joining, submap

    targets = {
        "ekf": [(ekf.EkfSlam, "prepare"), (ekf.EkfSlam, "predict"), (ekf.EkfSlam, "update_frame"),
                (ekf.EkfSlam, "_apply_motion"), (ekf_core, "observe")],
        "submap": [(submap.SubmapSlam, "prepare"), (submap.SubmapSlam, "predict"), (submap.SubmapSlam, "update_frame"),
                   (ekf.EkfSlam, "_apply_motion"), (ekf_core, "observe"), (joining.GlobalMap, "join")],
        "bodyfixed": [(bodyfixed.BodyFixedSlam, "prepare"), (bodyfixed.BodyFixedSlam, "predict"),
                      (bodyfixed.BodyFixedSlam, "update_frame"), (ekf_core, "observe"),
                      (bodyfixed.BodyFixedSlam, "_compound"), (joining.GlobalMap, "join")],
    }
    run = simulate(dataclasses.replace(load_scenario("paper"), seed=seed))
    for name, funcs in targets.items():
        at_read_out = {}  # spent and calls as the final read-out begins

        def before(kernel, args, kwargs):
            if kernel == "landmark_estimates" and not at_read_out:
                at_read_out.update(spent=dict(spent), calls=dict(calls))

        with instrumented(funcs + [read_out_of(name)], before=before) as (spent, calls):
            run_filter(run, name)  # warm-up
            spent.clear()
            calls.clear()
            at_read_out.clear()
            total = run_filter(run, name).wall_time
        spent, calls = at_read_out["spent"], at_read_out["calls"]
        parts = ", ".join(f"{k} {1e3 * spent[k]:.0f} ms ({calls[k]} x {1e6 * spent[k] / calls[k]:.1f} us)"
                          for k in spent)
        print(f"{name:9s} {total:.3f} s: {parts}")


def main(argv=None):
    ap = Parser(doc=__doc__)
    ap.add_argument("what", nargs="?", default="all",
                    choices=["all", "paper", "breakdown", "update", "growth", "explore", "submap"])
    ap.add_argument("--seeds", type=positive_int,
                    help="noise seeds in 'paper' and 'submap' (default: 3)")
    ap.add_argument("--repeat", type=positive_int,
                    help="runs per filter and seed in 'paper', per case in 'growth' and 'explore', the fastest kept "
                         "(default: 3)")
    ap.add_argument("--plot", metavar="PNG", help="'growth' or 'explore': also write a figure of the per-step costs")
    args = ap.parse_args(argv)
    if args.seeds is not None and args.what not in ("all", "paper", "submap"):
        ap.error(f"--seeds: only 'paper' and 'submap' run several seeds, not '{args.what}'")
    if args.repeat is not None and args.what in ("breakdown", "update", "submap"):
        ap.error(f"--repeat: only 'paper', 'growth' and 'explore' repeat their runs, not '{args.what}'")
    seeds = 3 if args.seeds is None else args.seeds
    repeat = 3 if args.repeat is None else args.repeat
    if args.plot is not None:
        if args.what not in ("growth", "explore"):
            ap.error("--plot draws the 'growth' or the 'explore' figure; use it with one of them")
        if not args.plot.lower().endswith(".png"):
            ap.error(f"--plot: '{args.plot}' must end in .png")
        check_writable(args.plot, "--plot")
        try:  # before the work, not after it
            import matplotlib  # noqa: F401
        except ImportError:
            ap.error(f"--plot needs matplotlib: {extra_install_hint('figures')}")
    if args.what in ("all", "paper"):
        bench_paper(seeds, repeat)
    if args.what in ("all", "breakdown"):
        bench_breakdown()
    if args.what in ("all", "update"):
        bench_update()
    if args.what in ("all", "growth"):
        bench_growth(plot=args.plot, repeat=repeat)
    if args.what in ("all", "explore"):
        bench_explore(plot=args.plot, repeat=repeat)
    if args.what in ("all", "submap"):
        bench_sightings()
        bench_submap(seeds=seeds)


if __name__ == "__main__":
    run_main(main)
