"""The report of a stress test (:mod:`.stress`): its cases summarised per filter (the
spread of each score over the cases, the diverged runs, the Monte Carlo NEES, the worst
cases with the command that redoes each), the runs' facts and the failed cases, as JSON
(:func:`make_report`) and as Markdown (:func:`to_markdown`)."""

from __future__ import annotations

import numpy as np

from . import __version__
from .config import seeded_world
from .formatting import code_span, format_number
from .table2 import mc_nees

WORST_CASES = 3  # listed per filter in the report
# the filters' scores summarised over the cases as median / 90th percentile / worst (largest)
SPREAD_ROWS = (("position_error_max_norm_m", "max position error, 3-D (m)"),
               ("position_error_final_m", "final position error, 3-D (m)"),
               ("position_rmse_m", "position RMSE (m)"),
               ("attitude_error_max_deg", "max attitude error, worst axis (deg)"),
               ("nees_pose_mean", "mean pose NEES of a run (6 expected)"),
               ("nees_position_mean", "mean position NEES of a run (3 expected)"),
               ("nees_attitude_mean", "mean attitude NEES of a run (3 expected)"),
               ("rejected_readings", "readings the gate rejected in a run"),
               ("wall_time_s", "filter wall time per run (s)"))
# facts of the runs as min / median / max: (field, label, scale of the printed number)
RUN_ROWS = (("distance_m", "distance driven (m)", 1.0),
            ("odometry_excess", "wheel odometry's excess over the true distance (slip), %", 100.0),
            ("roll_max_deg", "max roll (deg)", 1.0),
            ("pitch_max_deg", "max pitch (deg)", 1.0),
            ("landmarks_seen", "landmarks seen", 1.0))


def _percentiles(values, named: dict) -> dict:
    """``{name: percentile q}`` of the values that are defined; None for each when none is."""
    vals = np.asarray([v for v in values if v is not None], dtype=float)
    return {k: float(np.percentile(vals, q)) if len(vals) else None for k, q in named.items()}


def spread(values) -> dict:
    """Median, 90th percentile and worst (largest) of the values that are defined."""
    return _percentiles(values, {"median": 50, "p90": 90, "worst": 100})


def extent(values) -> dict:
    """Smallest, median and largest of the values that are defined: for facts of the
    runs, where neither end is the worse."""
    return _percentiles(values, {"min": 0, "median": 50, "max": 100})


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
              "run": {f: extent([c["run"].get(f) for c in done]) for f, _, _ in RUN_ROWS}, "filters": {}}
    for name in plan["filters"]:
        rows = [c["filters"][name] for c in done]
        entry = {f: spread([_score(r, f) for r in rows]) for f, _ in SPREAD_ROWS}
        axes = [r["position_error_max_m"] for r in rows if None not in r.get("position_error_max_m", [None])]
        entry["position_error_max_m_median"] = np.median(axes, axis=0).tolist() if axes else [None] * 3
        entry["diverged_runs"] = int(sum(bool(r.get("diverged")) for r in rows))
        entry["mc_nees"] = mc_nees([c["nees"][name] for c in done], [bool(r.get("diverged")) for r in rows])
        entry["worst_cases"] = _worst_cases(plan, done, name)
        report["filters"][name] = entry
    report["per_case"] = [{k: c[k] for k in ("seed", "world_seed", "run", "filters", "failed") if k in c}
                          for c in cases]
    return report


def _worst_cases(plan: dict, done: list[dict], name: str) -> list[dict]:
    """Filter ``name``'s ``WORST_CASES`` worst completed cases: the diverged ones first (its
    error covers only the steps before it stopped; one that stopped at its first step has
    none, and ranks first), then by max position error."""
    def rank(c):
        scores = c["filters"][name]
        err = scores["position_error_max_norm_m"]
        return not scores.get("diverged"), -np.inf if err is None else -err

    ranked = sorted((c for c in done if c["filters"][name].get("diverged")
                     or c["filters"][name]["position_error_max_norm_m"] is not None), key=rank)
    return [{"seed": c["seed"], "world_seed": c["world_seed"],
             "position_error_max_norm_m": c["filters"][name]["position_error_max_norm_m"],
             "nees_pose_mean": c["filters"][name].get("nees_pose_mean"),
             "diverged": bool(c["filters"][name].get("diverged")),
             "message": c["filters"][name].get("message", ""),
             "reproduce": reproduce_command(plan, c)} for c in ranked[:WORST_CASES]]


def reproduce_command(plan: dict, case: dict) -> str | None:
    """The command line that redoes ``case`` as one ``rover-testbed run`` (None if the
    plan has no command)."""
    if plan["reproduce"] is None:
        return None
    seeds = f" --seed {case['seed']}" + (f" --world-seed {case['world_seed']}" if plan["new_worlds"] else "")
    return plan["reproduce"] + seeds


def _cells(stats: dict, keys, scale: float = 1.0) -> str:
    return " / ".join("-" if stats[k] is None else format_number(scale * stats[k]) for k in keys)


def _seed_span(seeds) -> str:
    if not seeds:
        return "no seeds"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"seeds {seeds[0]}..{seeds[-1]}"
    return f"{len(seeds)} seeds from {seeds[0]} to {seeds[-1]}, with gaps"


def to_markdown(report: dict) -> str:
    """The report as Markdown: the runs, the filters' spreads, consistency, worst cases."""
    plan, scores = report["plan"], report["filters"]
    names = list(scores)
    worlds = (f"each case in its own world ({seeded_world('heightmap_sha256' in plan)} seeded by the case's seed)"
              if plan["new_worlds"] else f"all in the scenario's world (world seed {plan['world_seed']})")
    out = [f"# Stress test: {code_span(plan['scenario'])}, {plan['duration_s']:g} s, {report['cases']} cases", "",
           f"{report['cases']} cases ({_seed_span(report['seeds'])}), {worlds}; {report['completed']} completed, "
           f"{len(report['failed'])} failed. Cells: median / 90th percentile / worst over the completed cases (a "
           "diverged run's scores cover its steps before it stopped; it ranks first among the worst cases). "
           f"Generated by `rover-testbed stress` (rover-testbed {report['version']}, MuJoCo {plan.get('mujoco', 'not recorded')}).", ""]
    if report["completed"]:
        facts = report["run"]
        out += ["## The runs", "", "| | min / median / max |", "|---|---|"]
        out += [f"| {label} | {_cells(facts[f], ('min', 'median', 'max'), scale)} |" for f, label, scale in RUN_ROWS]
        out += ["", "## The filters", "", "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
                "| diverged runs | " + " | ".join(f"{scores[n]['diverged_runs']} of {report['completed']}"
                                                 for n in names) + " |"]
        out += [f"| {label} | " + " | ".join(_cells(scores[n][f], ("median", "p90", "worst")) for n in names) + " |"
                for f, label in SPREAD_ROWS]
        out.append("| max position error per axis, x / y / z (m), median | "
                   + " | ".join(" / ".join(format_number(v) for v in scores[n]["position_error_max_m_median"]) for n in names)
                   + " |")
        out += ["", "## Consistency (Monte Carlo over the cases)", "",
                "Per time step, the pose NEES averaged over the N completed cases, against the chi-square 95 % "
                "bounds of that average, chi2(6N)/N; a case that stopped early (diverged) is left out of it.", "",
                "| filter | mean NEES | 95 % bounds | steps within bounds | cases averaged |", "|---|---|---|---|---|"]
        for n in names:
            mc = scores[n]["mc_nees"]
            gone = scores[n]["diverged_runs"]
            if gone == report["completed"]:
                why = "every case diverged (left out)"
            elif gone:
                why = f"{gone} of the cases diverged (left out); no step has a NEES in all the others"
            else:
                why = "no step has a NEES in every case"
            out.append(f"| {n} | {format_number(mc['mean'])} | [{mc['bounds'][0]:.2f}, {mc['bounds'][1]:.2f}] | "
                       f"{100 * mc['in_bounds_fraction']:.0f} % of {mc['steps']} | {mc['runs']} |" if mc
                       else f"| {n} | - | - | {why} | 0 |")
        out += ["", "## Worst cases", "", "Diverged cases first, then by max position error; the command redoes the case.", "",
                "| filter | seed | world seed | max position error (m) | mean NEES | diverged | command |",
                "|---|---|---|---|---|---|---|"]
        for n in names:
            for w in scores[n]["worst_cases"]:
                command = code_span(w["reproduce"], table_cell=True) if w["reproduce"] else "-"
                out.append(f"| {n} | {w['seed']} | {w['world_seed']} | {format_number(w['position_error_max_norm_m'])} | "
                           f"{format_number(w['nees_pose_mean'])} | {'yes' if w['diverged'] else 'no'} | {command} |")
    else:
        out += ["No case has completed yet."]
    if report["failed"]:
        out += ["", "## Failed cases", "", "Delete a case's file in `cases/` and rerun to retry it.", ""]
        out += [f"- seed {f['seed']} (world seed {f['world_seed']}): {' '.join(f['message'].split())}"
                for f in report["failed"]]
    return "\n".join(out) + "\n"


__all__ = ["SPREAD_ROWS", "RUN_ROWS", "WORST_CASES", "spread", "extent", "make_report", "reproduce_command",
           "to_markdown"]
