"""Stress tests: the filters over many cases of a scenario (rough terrain by default), on
one machine or spread over the jobs of a cluster.

A case is one seed: it seeds the sensor noise and, with ``new_worlds``, the world too
(terrain relief, rocks and landmarks), so that every case drives on other ground. Each
case is simulated, filtered and scored on its own and saved as
``<folder>/cases/seed_<seed>.json`` (written atomically), which makes a stress test

- resumable: a run that stops (Ctrl-C, a batch job's time limit) redoes only the cases
  not saved;
- splittable with no coordination: any number of processes, on one machine or on many
  that share the folder, each take the cases of their shard (``index % n == k`` in the
  seed list), and a case's result does not depend on who ran it;
- extendable: a run with more seeds reuses the cases done.

The folder's ``plan.json`` fixes what the cases are of (the scenario but its seeds, the
filters and their settings, new worlds or not, the package version); a run with another
plan is refused rather than mixed in. The report (``stress.md``, ``stress.json`` and, with
matplotlib, ``stress.png``) is made from every case saved in the folder.

A case that fails (the rover leaves the map or the physics goes unstable on a rough world;
the filters' covariance would not fit in memory) is saved as failed, with the message, and
reported; it does not stop the others.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import atomic_path
from .errors import InputError
from .pool import pool_deaf_to_interrupts
from .progress import progress_bar
from .table2 import FILTER_NAMES, mc_nees, run_seed

PLAN_FILE = "plan.json"
CASES = "cases"
WORST_CASES = 3  # listed per filter in the report
# scores summarised over the cases as median / 90th percentile / worst (the largest)
SPREAD_FIELDS = ("position_error_max_norm_m", "position_error_final_m", "position_rmse_m",
                 "attitude_error_max_deg", "nees_pose_mean", "rejected_readings", "wall_time_s")
RUN_FIELDS = ("distance_m", "odometry_excess", "roll_max_deg", "pitch_max_deg", "landmarks_seen")
_IDENTITY = ("scenario_toml", "filters", "settings", "new_worlds", "version")


def make_plan(scenario, filters=FILTER_NAMES, settings=None, new_worlds: bool = False,
              reproduce: str | None = None) -> dict:
    """What a stress test's cases are of, JSON-able. ``reproduce``: a command that redoes
    one case once `` --seed N`` (and with new worlds `` --world-seed N``) is appended."""
    base = dataclasses.replace(scenario, seed=0, world_seed=0 if new_worlds else scenario.world_seed)
    return {
        "scenario": scenario.name,
        "duration_s": scenario.duration_s,
        "world_seed": None if new_worlds else scenario.world_seed,
        "scenario_toml": base.to_toml(),
        "filters": list(filters),
        "settings": {k: v for k, v in (settings or {}).items() if v},
        "new_worlds": bool(new_worlds),
        "version": __version__,
        "reproduce": reproduce or shlex.join(["rover-testbed", "run", "--scenario", scenario.name]),
    }


def case_path(folder, seed: int) -> Path:
    return Path(folder) / CASES / f"seed_{seed}.json"


def run_case(scenario, seed: int, filters=FILTER_NAMES, settings=None, new_worlds: bool = False) -> dict:
    """One case: the Run's facts (:func:`~.metrics.run_facts`), each filter's scores
    (:func:`~.metrics.summarize`) and its per-step pose NEES (6 significant digits, None
    where undefined); or ``failed`` with the simulation's message."""
    world = seed if new_worlds else scenario.world_seed
    case = {"seed": int(seed), "world_seed": int(world)}
    try:
        result = run_seed(dataclasses.replace(scenario, world_seed=world), seed, filters, settings)
    except InputError as exc:  # this world or this noise: the rover left the map, the physics blew up, no memory
        case["failed"] = str(exc)
        return case
    case["run"] = result["run"]
    case["filters"] = result["filters"]
    case["nees"] = {name: [float(f"{v:.6g}") if np.isfinite(v) else None for v in series]
                    for name, series in result["nees"].items()}
    return case


def _run_case_args(args) -> dict:
    return run_case(*args)


def claim_folder(folder, plan: dict) -> None:
    """Write ``plan.json`` into ``folder``, or check that the one there is the same plan.
    Raises InputError naming what differs."""
    path = Path(folder) / PLAN_FILE
    if not path.exists():
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(plan, indent=2, allow_nan=False))
    theirs = read_plan(folder)  # again after writing: another shard may have written first
    differ = [k for k in _IDENTITY if theirs.get(k) != plan[k]]
    if differ:
        raise InputError(f"--out: '{folder}' holds a stress test of another plan (its {', '.join(differ)} "
                         "differ); give another --out, or the options it was made with")


def read_plan(folder) -> dict:
    path = Path(folder) / PLAN_FILE
    if not path.is_file():
        raise InputError(f"'{folder}' holds no stress test (no {PLAN_FILE}); run `rover-testbed stress --out {folder}`")
    try:
        plan = json.loads(path.read_text())
        missing = [k for k in _IDENTITY if k not in plan]
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
        missing = ["its JSON"]
    if missing:
        raise InputError(f"'{path}' is not a stress test's plan ({missing[0]} missing); give another --out")
    return plan


def read_cases(folder) -> list[dict]:
    """Every case saved in ``folder``, in seed order. Raises InputError on a file there
    that is not a case."""
    cases = []
    for path in (Path(folder) / CASES).glob("seed_*.json"):
        try:
            case = json.loads(path.read_text())
            good = isinstance(case, dict) and "seed" in case and ("failed" in case or "filters" in case)
        except (json.JSONDecodeError, UnicodeDecodeError):
            good = False
        if not good:
            raise InputError(f"'{path}' is not a stress-test case; delete it, and rerun to redo that case")
        cases.append(case)
    return sorted(cases, key=lambda c: c["seed"])


def stress(scenario, plan: dict, seeds, folder, jobs: int = 1, shard=(0, 1), progress: bool = True) -> dict:
    """Run this shard's cases of ``seeds`` that ``folder`` does not hold yet, saving each as
    it finishes, then write the report of every case there (:func:`write_report`) and
    return it, with ``"this_run"``: what this call ran and found done."""
    k, n = shard
    claim_folder(folder, plan)
    mine = list(seeds)[k::n]
    todo = [s for s in mine if not case_path(folder, s).is_file()]
    bar = progress_bar(progress, len(mine), "stress", "case")
    if bar is not None:
        bar.update(len(mine) - len(todo))
    work = [(scenario, s, plan["filters"], plan["settings"], plan["new_worlds"]) for s in todo]
    try:
        if jobs > 1 and len(work) > 1:
            with pool_deaf_to_interrupts(min(jobs, len(work))) as pool:
                for case in pool.imap_unordered(_run_case_args, work):
                    _save_case(folder, case, bar)
        else:
            for args in work:
                _save_case(folder, run_case(*args), bar)
    finally:  # closed before any error is printed, so the error gets its own line
        if bar is not None:
            bar.close()
    out = write_report(folder)
    out["this_run"] = {"ran": len(todo), "already_done": len(mine) - len(todo), "shard": [k, n],
                       "planned": len(list(seeds)),
                       "planned_done": sum(case_path(folder, s).is_file() for s in seeds)}
    return out


def _save_case(folder, case: dict, bar) -> None:
    with atomic_path(case_path(folder, case["seed"])) as tmp:
        tmp.write_text(json.dumps(case, allow_nan=False))
    if bar is not None:
        bar.update(1)


def spread(values) -> dict:
    """Median, 90th percentile and worst (largest) of the values that are defined; None
    for each when none is."""
    vals = np.asarray([v for v in values if v is not None], dtype=float)
    if not len(vals):
        return {"median": None, "p90": None, "worst": None}
    return {"median": float(np.median(vals)), "p90": float(np.percentile(vals, 90)), "worst": float(vals.max())}


def extent(values) -> dict:
    """Smallest, median and largest of the values that are defined (None for each when
    none is): for facts of the runs, where neither end is the worse."""
    vals = np.asarray([v for v in values if v is not None], dtype=float)
    if not len(vals):
        return {"min": None, "median": None, "max": None}
    return {"min": float(vals.min()), "median": float(np.median(vals)), "max": float(vals.max())}


def _score(row: dict, field: str):
    v = row.get(field)
    if isinstance(v, list):  # per axis: the worst axis
        v = None if None in v else max(v)
    return v


def make_report(plan: dict, cases: list[dict]) -> dict:
    """The report of ``cases`` (JSON-able): per filter the spread of its scores, its
    diverged runs, the Monte Carlo NEES and its worst cases; the runs' facts; the failed
    cases."""
    done = [c for c in cases if "failed" not in c]
    report = {"plan": plan, "version": __version__, "cases": len(cases), "completed": len(done),
              "seeds": [c["seed"] for c in cases],
              "failed": [{"seed": c["seed"], "world_seed": c["world_seed"], "message": c["failed"]}
                         for c in cases if "failed" in c],
              "run": {f: extent([c["run"].get(f) for c in done]) for f in RUN_FIELDS}, "filters": {}}
    for name in plan["filters"]:
        rows = [c["filters"][name] for c in done]
        entry = {f: spread([_score(r, f) for r in rows]) for f in SPREAD_FIELDS}
        axes = [r["position_error_max_m"] for r in rows if None not in r["position_error_max_m"]]
        entry["position_error_max_m_median"] = np.median(axes, axis=0).tolist() if axes else [None] * 3
        entry["diverged_runs"] = int(sum(bool(r.get("diverged")) for r in rows))
        entry["mc_nees"] = mc_nees([c["nees"][name] for c in done])
        ranked = sorted((c for c in done if _score(c["filters"][name], "position_error_max_norm_m") is not None),
                        key=lambda c: -c["filters"][name]["position_error_max_norm_m"])
        entry["worst_cases"] = [{"seed": c["seed"], "world_seed": c["world_seed"],
                                 "position_error_max_norm_m": c["filters"][name]["position_error_max_norm_m"],
                                 "nees_pose_mean": c["filters"][name]["nees_pose_mean"],
                                 "diverged": c["filters"][name]["diverged"], "message": c["filters"][name]["message"],
                                 "reproduce": reproduce_command(plan, c)} for c in ranked[:WORST_CASES]]
        report["filters"][name] = entry
    report["per_case"] = [{k: c[k] for k in ("seed", "world_seed", "run", "filters", "failed") if k in c}
                          for c in cases]
    return report


def reproduce_command(plan: dict, case: dict) -> str:
    """The command line that redoes ``case`` as one ``rover-testbed run``."""
    extra = ["--seed", str(case["seed"])] + (["--world-seed", str(case["world_seed"])] if plan["new_worlds"] else [])
    return plan["reproduce"] + " " + shlex.join(extra)


def _cell(st: dict, digits: int = 3, keys=("median", "p90", "worst"), scale: float = 1.0) -> str:
    return " / ".join("-" if st[k] is None else f"{scale * st[k]:.{digits}g}" for k in keys)


def to_markdown(report: dict) -> str:
    """The report as Markdown: the runs, the filters' spreads, consistency, worst cases."""
    plan, F = report["plan"], report["filters"]
    names = list(F)
    seeds = report["seeds"]
    worlds = ("each case in its own world (terrain, rocks and landmarks seeded by the case's seed)"
              if plan["new_worlds"] else f"all in the scenario's world (world seed {plan['world_seed']})")
    span = f"seeds {seeds[0]}..{seeds[-1]}" if seeds else "no seeds"
    out = [f"# Stress test: `{plan['scenario']}`, {plan['duration_s']:g} s, {report['cases']} cases", "",
           f"{report['cases']} cases ({span}), {worlds}; {report['completed']} completed, "
           f"{len(report['failed'])} failed. Cells: median / 90th percentile / worst over the "
           f"completed cases. Generated by `rover-testbed stress` (rover-testbed {report['version']}).", ""]
    R = report["run"]
    if report["completed"]:
        out += ["## The runs", "",
                "| | min / median / max |", "|---|---|"]
        run_rows = [("distance_m", "distance driven (m)", 1.0),
                    ("odometry_excess", "wheel odometry's excess over the true distance (slip), %", 100.0),
                    ("roll_max_deg", "max roll (deg)", 1.0), ("pitch_max_deg", "max pitch (deg)", 1.0),
                    ("landmarks_seen", "landmarks seen", 1.0)]
        out += [f"| {label} | {_cell(R[f], keys=('min', 'median', 'max'), scale=scale)} |"
                for f, label, scale in run_rows] + [""]
        labels = [("position_error_max_norm_m", "max position error, 3-D (m)"),
                  ("position_error_final_m", "final position error, 3-D (m)"),
                  ("position_rmse_m", "position RMSE (m)"),
                  ("attitude_error_max_deg", "max attitude error, worst axis (deg)"),
                  ("nees_pose_mean", "mean pose NEES of a run (6 expected)"),
                  ("rejected_readings", "readings the gate rejected in a run"),
                  ("wall_time_s", "filter wall time per run (s)")]
        out += ["## The filters", "", "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
                "| diverged runs | " + " | ".join(f"{F[n]['diverged_runs']} of {report['completed']}" for n in names)
                + " |"]
        out += [f"| {label} | " + " | ".join(_cell(F[n][field]) for n in names) + " |" for field, label in labels]
        out.append("| max position error per axis, x / y / z (m), median | "
                   + " | ".join(" / ".join("-" if v is None else f"{v:.3g}" for v in F[n]["position_error_max_m_median"])
                                for n in names) + " |")
        out += ["", "## Consistency (Monte Carlo over the cases)", "",
                "Per time step, the pose NEES averaged over the N completed cases, against the chi-square 95 % "
                "bounds of that average, chi2(6N)/N.", "",
                "| filter | mean NEES | 95 % bounds | steps within bounds |", "|---|---|---|---|"]
        for n in names:
            mc = F[n]["mc_nees"]
            if mc:
                out.append(f"| {n} | {mc['mean']:.3g} | [{mc['bounds'][0]:.2f}, {mc['bounds'][1]:.2f}] | "
                           f"{100 * mc['in_bounds_fraction']:.0f} % |")
        out += ["", "## Worst cases", "", "By max position error; the command redoes the case.", "",
                "| filter | seed | world seed | max position error (m) | mean NEES | diverged | command |",
                "|---|---|---|---|---|---|---|"]
        for n in names:
            for w in F[n]["worst_cases"]:
                nees = "-" if w["nees_pose_mean"] is None else f"{w['nees_pose_mean']:.3g}"
                out.append(f"| {n} | {w['seed']} | {w['world_seed']} | {w['position_error_max_norm_m']:.3g} | "
                           f"{nees} | {'yes' if w['diverged'] else 'no'} | `{w['reproduce']}` |")
    if report["failed"]:
        out += ["", "## Failed cases", ""]
        out += [f"- seed {f['seed']} (world seed {f['world_seed']}): {f['message']}" for f in report["failed"]]
    return "\n".join(out) + "\n"


def write_report(folder) -> dict:
    """Write ``stress.json``, ``stress.md`` and (with matplotlib) ``stress.png`` into
    ``folder`` from every case saved there, atomically; return the report, with
    ``"files"``: the paths written."""
    folder = Path(folder)
    report = make_report(read_plan(folder), read_cases(folder))
    text, markdown = json.dumps(report, indent=2, allow_nan=False), to_markdown(report)  # both before either is written
    files = [folder / "stress.json", folder / "stress.md"]
    with atomic_path(files[0]) as tmp:
        tmp.write_text(text)
    with atomic_path(files[1]) as tmp:
        tmp.write_text(markdown)
    from .viz.stress_figure import write_stress_figure

    figure = write_stress_figure(report, folder / "stress.png")
    report["files"] = [str(p) for p in files + ([figure] if figure else [])]
    return report


__all__ = ["make_plan", "run_case", "stress", "write_report", "make_report", "to_markdown", "read_cases",
           "read_plan", "claim_folder", "case_path", "spread", "extent", "reproduce_command"]
