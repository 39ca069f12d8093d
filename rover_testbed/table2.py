"""The paper's Table 2, reproduced side by side over seeds of the paper scenario.

For each seed (sensor noise; the world is the scenario's, or with ``new_worlds`` the
seed's too): simulate, run the three filters on the same Run, score them. Across seeds:
the median and the worst of each field, the body-fixed / EKF time ratio within each run,
and the Monte Carlo consistency (mean NEES per time step over the seeds, of the pose, the
position and the attitude, against the chi-square 95% bounds of that mean).

The bounds assume independent runs. In one world they are not: the guidance steers on
the true pose, so every seed drives the same trajectory with the same wheel slip, the
odometry's largest error, and only the sensor noise differs (tests/test_cli_slam.py
checks that the seeds' true trajectories are the same). ``new_worlds`` makes them
independent.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from . import __version__
from .atomic import write_together
from .config import seeded_world
from .formatting import NO_EXPONENT_BELOW, code_span, format_number
from .metrics import nees_bounds  # here, not when the table is made: an interrupt may land in a late import
from .pool import in_workers
from .progress import progress_bar

FILTER_NAMES = ("ekf", "submap", "bodyfixed")
PAPER = {
    "ekf": {"features_in_state": 700, "complexity": "∝ (700)^3", "position_error_max_m": 1.0,
            "attitude_error_max_deg": 0.5, "time_s": 69.0},
    "bodyfixed": {"features_in_state": 440, "complexity": "∝ (440)^3", "position_error_max_m": 0.5,
                  "attitude_error_max_deg": 0.5, "time_s": 41.0},
    "time_ratio_bodyfixed_over_ekf": 41.0 / 69.0,
    "landmarks": 200,
}


def world_seed_of(seed: int, world_seed: int | None, new_worlds: bool) -> int:
    """The world seed of the run of noise seed ``seed``: ``seed`` itself with ``new_worlds``
    (a world per seed, as table2 and stress make them), else the scenario's ``world_seed``."""
    return seed if new_worlds else world_seed


# fields summarised as median / worst; "worst" is the max except where _WORST says otherwise
_FIELDS = ("position_error_max_m", "position_error_max_norm_m", "position_rmse_m", "attitude_error_max_deg",
           "nees_pose_mean", "nees_pose_in_bounds_fraction", "features_in_state_cumulative",
           "features_in_state_final", "features_in_state_max", "rejected_readings", "wall_time_s",
           "step_time_ms_median")
# "min": lower is worse; a number: the value expected, the worst the farthest from it on a log
# scale (a mean pose NEES of 3 is as far from 6 as one of 12: too cautious, or too sure)
_WORST = {"nees_pose_in_bounds_fraction": "min", "nees_pose_mean": 6.0}
_TIMES = {"wall_time_s", "step_time_ms_median"}  # of full runs only: a diverged run's are of its steps so far
# Monte Carlo consistency: (entry key, run_seed's per-step series, degrees of freedom)
_MC_SERIES = (("mc_nees", "nees", 6), ("mc_nees_position", "nees_position", 3), ("mc_nees_attitude", "nees_attitude", 3))
# in each filter's entry too, under the paper's names, so that the two line up row by row
_PAPER_NAMES = {"features_in_state": "features_in_state_cumulative", "time_s": "wall_time_s"}


def run_seed(scenario, seed: int, filters=FILTER_NAMES, settings=None, timing_runs: int = 1,
             progress: bool = False) -> dict:
    """One seed: the Run's facts (:func:`~.metrics.run_facts`), summaries per filter, the
    per-step NEES series, and timings; with
    ``progress``, the simulation's and the filters' bars on a terminal (a filter's bar
    costs it about 0.4 us a frame, and a refresh every 0.5 s).

    With ``timing_runs`` > 1 the filters run that many times, interleaved, and each keeps
    its fastest run: the estimates are the same bit for bit (same Run, same settings), so
    only the times differ, and the fastest is the least disturbed by the machine."""
    import dataclasses

    from .metrics import pose_errors, run_facts, summarize
    from .sim.simulate import simulate
    from .slam import run_filter

    s = dataclasses.replace(scenario, seed=seed)
    run = simulate(s, progress=progress)
    best = {}
    for _ in range(timing_runs):
        for name in filters:
            est = run_filter(run, name, (settings or {}).get(name), progress=progress)
            if name not in best or est.wall_time < best[name].wall_time:
                best[name] = est
    out = {"seed": seed, "world_seed": run.world_seed, "mujoco": run.extra.get("mujoco_version"), "run": run_facts(run),
           "filters": {}, **{series: {} for _, series, _ in _MC_SERIES}}
    for name in filters:
        pe = pose_errors(run, best[name])
        out["filters"][name] = summarize(run, best[name], pe)
        for _, series, _ in _MC_SERIES:  # the per-step NEES series, under PoseErrors' names
            out[series][name] = getattr(pe, series).tolist()
    return out


def _stat(values, worst="max"):
    """Median and worst of the seeds' values that are defined (a filter with no steps has
    None, or a list of None per axis); None when none is. ``worst``: "max", "min", or the
    value expected (the worst is the farthest from it by ratio). For per-axis values (x, y,
    z): median and worst over the seeds of each seed's largest axis (the paper's "max
    triaxial" error), and under ``per_axis`` those of each axis."""
    per_axis = any(isinstance(v, list) for v in values)
    vals = [v for v in values if v is not None and not (isinstance(v, list) and None in v)]
    if not vals:
        none = {"median": None, "worst": None}
        return {**none, "per_axis": dict(none)} if per_axis else none
    arr = np.asarray(vals, dtype=float)
    if per_axis:  # per-axis maxima: the table's triaxial max is each seed's worst axis
        per_seed = arr.max(axis=1)  # (a median per axis, then the max, would mix axes of different seeds)
        return {"median": float(np.median(per_seed)), "worst": float(per_seed.max()),
                "per_axis": {"median": np.median(arr, axis=0).tolist(), "worst": arr.max(axis=0).tolist()}}
    if worst == "max":
        far = arr.max()
    elif worst == "min":
        far = arr.min()
    else:
        with np.errstate(divide="ignore"):  # a mean of 0 is infinitely far
            far = arr[np.argmax(np.abs(np.log(arr / worst)))]
    return {"median": float(np.median(arr)), "worst": float(far)}


def _mc_mean(v) -> str:
    """A Monte Carlo NEES mean in the table: two decimals; an exponent from 1e6 on; "-" where
    it is beyond the float range (None)."""
    return format_number(v) if v is None or abs(v) >= NO_EXPONENT_BELOW else f"{v:.2f}"


def mc_nees(series, stopped, dof: int = 6) -> dict | None:
    """Monte Carlo consistency of n runs' per-step NEES ``series`` of ``dof`` degrees of
    freedom (lists, None or nan where undefined): per step, the mean over the runs against
    the chi-square 95 % bounds of that mean, chi2(dof n) / n (independent runs). A run that
    stopped early (``stopped[i]`` true: a diverged filter keeps only the steps before it
    stopped) is left out (``left_out``) rather than cutting every run to its length. None
    when no full run is left or no step has a NEES in every one. A NEES beyond the float range
    (inf) is a NEES, outside the bounds; a mean beyond it is None."""
    full = [np.asarray(s, dtype=float) for s, gone in zip(series, stopped) if not gone and len(s)]
    if not full or len({len(s) for s in full}) != 1:  # the runs of one table share their steps
        return None
    n = len(full)
    with np.errstate(over="ignore", invalid="ignore"):  # beyond the float range: inf, as it is
        avg = np.mean(full, axis=0)
        avg = avg[~np.isnan(avg)]  # steps where a run's covariance is not positive definite have no NEES
        if not len(avg):
            return None
        mean = float(avg.mean())
    lo, hi = nees_bounds(dof, n)
    return {"mean": mean if np.isfinite(mean) else None, "bounds": [lo, hi], "dof": dof,
            "in_bounds_fraction": float(np.mean((avg >= lo) & (avg <= hi))), "runs": n,
            "left_out": len(series) - n, "steps": len(avg)}


def aggregate(results: list[dict], filters=FILTER_NAMES) -> dict:
    """Median and worst over seeds per filter and field, time ratios and MC consistency."""
    made_with = sorted({r.get("mujoco") or "not recorded" for r in results})  # one, unless Runs were mixed
    table = {"paper": PAPER, "seeds": [r["seed"] for r in results], "version": __version__,
             "mujoco": ", ".join(made_with), "filters": {}}
    for name in filters:
        rows = [r["filters"][name] for r in results]
        full = [row for row in rows if not row.get("diverged")]
        entry = {f: _stat([row.get(f) for row in (full if f in _TIMES else rows)], _WORST.get(f, "max"))
                 for f in _FIELDS}
        entry.update({paper: entry[ours] for paper, ours in _PAPER_NAMES.items()})
        entry["complexity"] = complexity(name, entry["features_in_state_max"]["worst"],
                                         max((row.get("landmarks_estimated") or 0 for row in rows), default=0))
        entry["diverged_runs"] = len(rows) - len(full)
        stopped = [bool(row.get("diverged")) for row in rows]
        for key, series, dof in _MC_SERIES:
            if all(series in r for r in results):  # a caller's results may hold the pose's only
                consistency = mc_nees([r[series][name] for r in results], stopped, dof)
                if consistency:
                    entry[key] = consistency
        table["filters"][name] = entry
    if "ekf" in filters and "bodyfixed" in filters:
        pairs = [(r["filters"]["bodyfixed"], r["filters"]["ekf"]) for r in results]
        ratios = [b["wall_time_s"] / e["wall_time_s"] for b, e in pairs  # both whole runs, with steps
                  if not (b.get("diverged") or e.get("diverged")) and b["wall_time_s"] and e["wall_time_s"]]
        if ratios:
            table["time_ratio_bodyfixed_over_ekf"] = {"median": float(np.median(ratios)), "worst": float(max(ratios)),
                                                      "runs": len(ratios)}
    return table


def complexity(name: str, n, N: int) -> str:
    """A filter's cost as the paper's complexity row states it, with the sizes of the
    table's largest run: ``n`` landmarks in the filtered state (None: no steps) and, for the
    submap filters, a join's global map of up to ``N`` landmarks (the final map's)."""
    per_update = f"O(n^2) per update, n <= {'?' if n is None else int(n)} landmarks"
    return per_update if name == "ekf" else f"{per_update}; a join O(N^2 s), N <= {N}, s landmarks shared"


def to_markdown(table: dict) -> str:
    """Table 2 as Markdown: the paper's two columns and our three (median / worst)."""
    F = table["filters"]
    names = [n for n in FILTER_NAMES if n in F]
    head = ["", "paper: standard EKF-SLAM", "paper: body-fixed + submaps"] + [f"ours: {n}" for n in names]

    def ours(field, digits=3, key=None):
        cells = []
        for n in names:
            st = F[n][field]
            med, worst = st["median"], st["worst"]
            cells.append(f"{format_number(med, digits)} / {format_number(worst, digits)}")
        return cells

    rows = [
        ["features added to the state, cumulative (Fig. 14)", "700", "440"] + ours("features_in_state_cumulative", 4),
        ["features in the filtered state, max", "-", "-"] + ours("features_in_state_max", 4),
        ["computational complexity (as the paper states it)", "∝ (700)^3", "∝ (440)^3"]
        + [F[n]["complexity"] for n in names],
        ["max triaxial position error (m)", "≤ 1", "≤ 0.5"] + ours("position_error_max_m"),
        ["max triaxial angle error (deg)", "≤ 0.5", "≤ 0.5"] + ours("attitude_error_max_deg"),
        ["time cost (s)", "69", "41"] + ours("wall_time_s"),
        ["position RMSE (m)", "-", "-"] + ours("position_rmse_m"),
        ["mean pose NEES per run (6 expected; worst: farthest from 6)", "-", "-"] + ours("nees_pose_mean"),
    ]
    no_noise, new_worlds = bool(table.get("no_noise")), bool(table.get("new_worlds"))
    seeded = ("the world" if no_noise else "sensor noise and world") if new_worlds else "sensor noise"
    noise_off = ("; every noise is off" + ("" if new_worlds else ", so every seed gives the same Run")) if no_noise else ""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    out = ["# Table 2, side by side", "",
           f"Scenario {code_span(table.get('scenario', 'paper'))}, {table.get('duration_s', 400.0):g} s, "
           + (f"one seed of {seeded} (seed {table['seeds'][0]}{noise_off}); " if len(table["seeds"]) == 1 else
              f"{len(table['seeds'])} seeds of {seeded} ({table['seeds'][0]}..{table['seeds'][-1]}{noise_off}); ")
           + "our cells are median / worst over the seeds. Times: "
           + (f"the best of {runs} interleaved runs per filter and seed. " if (runs := table.get("timing_runs", 1)) > 1
              else "one run per filter and seed. ")
           + f"Generated by `rover-testbed table2` (rover-testbed {table['version']}, MuJoCo {table['mujoco']}).", ""] + lines
    if "time_ratio_bodyfixed_over_ekf" in table:
        r = table["time_ratio_bodyfixed_over_ekf"]
        out += ["", f"Time ratio body-fixed / EKF in the same run: median {r['median']:.2f}, worst {r['worst']:.2f} "
                f"(paper: 41/69 = {PAPER['time_ratio_bodyfixed_over_ekf']:.2f})."]
    gone = {n: F[n]["diverged_runs"] for n in names if F[n]["diverged_runs"]}
    if gone:
        out += ["", "Diverged runs (" + ", ".join(f"{n}: {k}" for n, k in gone.items()) + "): their errors are over "
                "the steps before they stopped; their times, and the time ratio of their seeds, are left out."]
    out += ["", "## Consistency (Monte Carlo over the seeds)", "",
            "Per time step, the NEES averaged over the N runs against the chi-square 95% bounds of that average, "
            "chi2(dN)/N for d degrees of freedom: of the pose (d = 6), and of the position and the attitude alone "
            "(d = 3 each: a pose NEES near 6 can hide an overconfident position beside a conservative attitude). "
            "A run that stopped early (diverged) is left out. Cells: the mean over the steps, and the steps "
            "within the bounds.", "",
            (f"Each seed is a world of its own ({seeded_world(bool(table.get('heightmap')))}, and so the wheel "
             "slip): the runs are independent, as the bounds assume." if new_worlds else
             "The seeds vary the sensor noise only: every run drives the same trajectory over the same ground "
             "with the same wheel slip, the odometry's largest error, so the runs' errors are correlated and the "
             "bounds, which assume independent runs, are not a test here; the means are those of this one "
             "trajectory. `--new-worlds` makes a world per seed, for independent runs."), "",
            "| filter | pose NEES (6 expected) | position NEES (3 expected) | attitude NEES (3 expected) "
            "| runs averaged | diverged runs |", "|---|---|---|---|---|---|"]
    for n in names:
        cells = []
        for key, _, _ in _MC_SERIES:
            mc = F[n].get(key)
            cells.append(f"{_mc_mean(mc['mean'])}, {100 * mc['in_bounds_fraction']:.0f}% of {mc['steps']} in "
                         f"[{mc['bounds'][0]:.2f}, {mc['bounds'][1]:.2f}]" if mc else "- (no step has one)")
        runs = next((F[n][key]["runs"] for key, _, _ in _MC_SERIES if F[n].get(key)), 0)
        out.append(f"| {n} | " + " | ".join(cells) + f" | {runs} | {F[n]['diverged_runs']} |")
    out += ["", "Definitions: *features added* counts every insertion of a landmark into a filter's state "
            "(a submap filter re-initialises a landmark in each submap it is seen in); *features in the "
            "filtered state* is the number of landmarks the per-step update works on (the whole map for "
            "EKF-SLAM, the local submap otherwise). Counted so, EKF-SLAM's features added are at most the "
            "landmarks it sees (200 in the paper's scenario), so the paper's 700 for it must count something else that "
            "its Fig. 14 does not define: that row's paper and ours are not the same measure.", ""]
    return "\n".join(out)


def table2(scenario, seeds: int, out_dir, jobs: int = 1, progress: bool = True, settings=None,
           timing_runs: int = 1, first_seed: int = 0, new_worlds: bool = False) -> dict:
    """Run ``seeds`` seeds (``first_seed`` onwards), write ``table2.json`` and ``table2.md``
    to ``out_dir`` atomically, and return the table. ``timing_runs``: see :func:`run_seed`;
    ``new_worlds``: each seed seeds the world too (terrain, rocks, landmarks), as stress's."""
    import dataclasses

    seed_list = range(first_seed, first_seed + seeds)

    def scenario_of(seed):
        return dataclasses.replace(scenario, world_seed=world_seed_of(seed, scenario.world_seed, new_worlds))
    out_dir = Path(out_dir)
    bar = progress_bar(progress, seeds, "table2", "seed", log_lines=True)
    results = []
    try:
        if jobs > 1:
            work = [(scenario_of(seed), seed, FILTER_NAMES, settings, timing_runs) for seed in seed_list]
            for result in in_workers(_run_seed_args, work, min(jobs, seeds), what="seed"):  # in seed order
                results.append(result)
                if bar is not None:
                    bar.update(1)
        else:
            for seed in seed_list:
                results.append(run_seed(scenario_of(seed), seed, FILTER_NAMES, settings, timing_runs,
                                        progress=bar is not None))
                if bar is not None:
                    bar.update(1)
    finally:  # closed before any error is printed, so the error gets its own line
        if bar is not None:
            bar.close()
    table = aggregate(results)
    table["scenario"] = scenario.name
    table["duration_s"] = scenario.duration_s
    table["timing_runs"] = timing_runs
    table["new_worlds"] = bool(new_worlds)
    table["heightmap"] = bool(scenario.terrain.heightmap)  # its ground is the same in every world
    table["no_noise"] = scenario == scenario.without_noise()
    table["per_seed"] = [{"seed": r["seed"], "world_seed": r["world_seed"], "filters": r["filters"]} for r in results]
    text, markdown = json.dumps(table, indent=2, allow_nan=False), to_markdown(table)  # both made before either is written
    write_together([(out_dir / "table2.json", text.encode()), (out_dir / "table2.md", markdown.encode())])
    return table


def _run_seed_args(args) -> dict:
    return run_seed(*args)


__all__ = ["table2", "aggregate", "to_markdown", "run_seed", "PAPER", "FILTER_NAMES", "mc_nees"]
