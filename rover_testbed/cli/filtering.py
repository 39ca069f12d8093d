"""The commands that run filters and show their results: ``slam``, ``run``, ``view``,
``figures``; the summary table and the JSON report."""

from __future__ import annotations

import dataclasses
import shlex
import sys
import time
from pathlib import Path

from .. import __version__
from ..errors import InputError, UserFilterFailed, one_line
from ..formatting import format_number
from .options import (check_connect, check_distinct, check_out, check_periods, load_scenario_args,
                      naming_the_scenario, parse_filter_settings, parse_filters, scenario_inputs)
from .simulation import print_sim_summary, simulate_timed


def _run_filters(run, names, settings=None, progress=False, label=None):
    """Run each filter on ``run`` (with a progress bar on a terminal if ``progress``);
    returns {name: (Estimates, summary dict)}. ``label``: the one filter's Estimates named
    so instead (``slam --label``)."""
    from ..slam import run_filter

    results = {}
    for name in names:
        est = run_filter(run, name, (settings or {}).get(name), progress=progress)
        if label is not None and label != est.filter_name:
            est = dataclasses.replace(est, filter_name=label, label_of=est.filter_name)
        results[label or name] = _scored(run, est)
    return results


def _scored(run, est):
    """``(est, its summary)``, with a warning if the filter diverged."""
    from ..metrics import summarize

    if est.diverged:
        print(f"warning: {one_line(est.message)}", file=sys.stderr)
    return est, summarize(run, est)


ONLINE_TIMES = ("online, the wall times include each step's motion, computed as it comes (offline, ahead in "
                "one batch), and the simulation between the steps disturbs the caches: compare the filters' times "
                "offline, with `rover-testbed slam` on the Run")
ONLINE_DEFAULT_SIZE = ("online, the default submap size of {names} counted the readings of the frames so far "
                       "(offline: the whole Run's), so the filters on the saved Run can differ; "
                       "--set FILTER.submap_size=N gives the same result both ways")


def _check_online_filters(text: str) -> None:
    """InputError for a user's filter in ``--filters`` (as typed) with ``--online``."""
    from ..slam.external import is_spec
    from ..slam.live_filters import ONLY_BUILT_INS

    users = [t.strip() for t in text.split(",") if is_spec(t.strip())]
    if users:
        raise InputError(f"--filters: {users[0]}: with --online, {ONLY_BUILT_INS}")


def _online_filters(names, settings, scenario):
    """The LiveFilters of ``run --online``, or InputError before the simulation for a map
    too large for memory counted over every landmark of the world (the Run's are not known
    yet)."""
    from ..slam.live_filters import LiveFilters
    from ..slam.runner import check_memory

    for name in names:
        try:
            check_memory(None, name, landmarks=scenario.landmarks.count)
        except InputError as exc:
            raise InputError(f"--online: {exc}") from None
    return LiveFilters(names, settings)


def _online_notes(online) -> list[str]:
    """What the table of an online run does not say: how its times compare, and which
    submap filters took the online default size and joined (their results may differ)."""
    guessed = [n for n in online.names if getattr(online.settings[n], "submap_size", 0) is None
               and online.steps[n].filter.glob.n_landmarks > 0]
    return [ONLINE_TIMES] + ([ONLINE_DEFAULT_SIZE.format(names=" and ".join(guessed))] if guessed else [])


def _fmt(v, digits=3):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (list, tuple)):
        return "/".join(_fmt(x, digits) for x in v)
    if isinstance(v, float):
        return format_number(v, digits)  # as the reports write it: no exponent for large values below 1e6
    return str(v)


TABLE_ROWS = (
    ("position_error_max_m", "max |pos error| x/y/z (m)"),
    ("position_error_max_norm_m", "max pos error norm (m)"),
    ("position_rmse_m", "position RMSE (m)"),
    ("attitude_error_max_deg", "max |att error| r/p/y (deg)"),
    ("nees_pose_mean", "mean pose NEES (dof 6)"),
    ("nees_pose_in_bounds_fraction", "NEES in 95% bounds"),
    ("nees_pose_undefined_steps", "steps without NEES (P not pos. def.)"),
    ("features_in_state_cumulative", "features in state (cum.)"),
    ("features_in_state_final", "landmarks in state (end)"),
    ("rejected_readings", "gated readings"),
    ("diverged", "diverged"),
    ("wall_time_s", "wall time (s)"),
    ("step_time_ms_median", "median step, most predict only (ms)"),
)


SPARSE_ROWS = {"nees_pose_undefined_steps"}  # shown only where some filter has one


def _cell(summary: dict, key: str) -> str:
    if key == "diverged" and summary.get("diverged"):  # its scores cover the steps before it stopped
        span = summary.get("duration_s")
        return f"yes: scored to {span:.1f} s" if isinstance(span, (int, float)) else "yes"
    return _fmt(summary.get(key))


def print_table(summaries: dict) -> None:
    """A summary table: one row per metric, one column per filter."""
    names = list(summaries)
    rows = [(k, label) for k, label in TABLE_ROWS if k not in SPARSE_ROWS or any(summaries[n].get(k) for n in names)]
    w0 = max(len(label) for _, label in rows)
    cols = {n: [_cell(summaries[n], k) for k, _ in rows] for n in names}
    widths = {n: max(len(n), *(len(c) for c in cols[n])) for n in names}
    print("  ".join([" " * w0] + [n.rjust(widths[n]) for n in names]))
    for i, (_, label) in enumerate(rows):
        print("  ".join([label.ljust(w0)] + [cols[n][i].rjust(widths[n]) for n in names]))


def _write_report(path, run, summaries, online_notes=None):
    """The JSON report; ``online_notes``: for filters run beside the simulation, the notes
    printed under the table (then ``"online": true`` and ``"notes"``)."""
    import json

    from ..atomic import atomic_path

    report = {"scenario": run.scenario.name, "seed": run.seed, "world_seed": run.world_seed,
              "version": __version__, "mujoco": run.extra.get("mujoco_version"), "filters": summaries}
    if online_notes is not None:
        report.update(online=True, notes=list(online_notes))
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(report, indent=2, allow_nan=False))
    print(f"wrote {path}")


def cmd_slam(args):
    from ..run import load_run

    names = parse_filters(args.filter, "--filter")
    if args.out and len(names) != 1:
        raise InputError("--out: give one --filter when writing an Estimates file")
    _check_label(args.label, names)
    settings = parse_filter_settings(args.set, names, "--filter")
    check_out(args.out, "--out", ".npz")
    check_out(args.report, "--report", ".json")
    check_distinct([(args.run, "the Run")], [(args.out, "--out"), (args.report, "--report")])
    run = load_run(args.run)
    check_periods(names, settings, run.duration)
    if args.report:  # the report names the Run's scenario: a text that does not parse fails now, not at the end
        from ..config import parse_scenario

        parse_scenario(run.scenario_toml, f"{args.run}: its scenario", check=False)
    results = _run_filters(run, names, settings, progress=not args.quiet, label=args.label)
    print_table({n: r[1] for n, r in results.items()})
    if args.out:
        next(iter(results.values()))[0].save(args.out)
        print(f"wrote {args.out}")
    if args.report:
        _write_report(args.report, run, {n: r[1] for n, r in results.items()})


def _check_label(label, names) -> None:
    """InputError unless ``label`` (None: not given) can name the one filter's Estimates:
    a filter name's form, and no other filter's name."""
    if label is None:
        return
    from ..slam import FILTERS, filter_class
    from ..slam.external import name_fault

    if len(names) != 1:
        raise InputError("--label: names one filter's Estimates; give one --filter")
    others = {n.lower() for n in FILTERS} - {names[0].lower()}  # Submap is submap on some file systems
    fault = name_fault(label) or (None if label == names[0] or (filter_class(label) is None and label.lower()
                                                                 not in others) else "is another filter's name")
    if fault:
        raise InputError(f"--label {label!r}: {fault}; choose another, e.g. {names[0]}-2")


class _LiveView:
    """Streams a simulation to a Rerun viewer while it runs (``--spawn`` / ``--connect``),
    then the filters' results once they are in."""

    def __init__(self, args, scenario):
        from ..viz import viewer

        viewer.check_one_viewer(args.spawn, args.connect)
        self.url = viewer.spawn_viewer() if args.spawn else viewer.viewer_url(args.connect)  # fail fast
        self.scenario = scenario

    def simulate(self, quiet: bool, online=None):
        """Simulate and stream; ``online``: a LiveFilters run beside it, streamed too."""
        from ..viz.live import simulate_live
        from ..viz.recording import make_blueprint, new_recording
        from ..viz.viewer import open_viewer_stream

        self.rec = new_recording()
        open_viewer_stream(self.rec, self.url, make_blueprint())
        t0 = time.perf_counter()
        run, _ = simulate_live(self.rec, self.scenario, progress=not quiet, filters=online)
        return run, time.perf_counter() - t0

    def finish(self, run, estimates, saved=None):
        """The filters' results to the viewer (the whole recording but the true pose, which
        was streamed: with ``--online`` what was streamed of the filters again, the same
        rows at the same times), then close the stream; ``saved``: the .rrd already written,
        for the message if the viewer fails."""
        from ..viz.recording import log_run
        from ..viz.viewer import flush_to_viewer

        log_run(self.rec, run, estimates, truth_series=False)
        flush_to_viewer(self.rec, self.url, saved)


def _save_run(run, path) -> None:
    run.save(path)
    print(f"wrote {path}")


def cmd_run(args):
    from ..slam.runner import check_memory

    if args.online:
        _check_online_filters(args.filters)  # before parse_filters loads (runs) a user's file
    names = parse_filters(args.filters)
    settings = parse_filter_settings(args.set, names)
    s = load_scenario_args(args)
    check_periods(names, settings, s.duration_s)  # the scenario's length is known: fail now
    check_out(args.save_run, "--save-run", ".npz")
    check_out(args.report, "--report", ".json")
    check_out(args.rrd, "--rrd", ".rrd")
    check_distinct(scenario_inputs(args, s), [(args.save_run, "--save-run"), (args.report, "--report"),
                                                (args.rrd, "--rrd")])
    check_connect(args.connect)
    online = _online_filters(names, settings, s) if args.online else None
    live = _LiveView(args, s) if (args.spawn or args.connect) else None
    with naming_the_scenario(args):
        run, wall = live.simulate(args.quiet, online) if live else simulate_timed(args, s, online)
    print_sim_summary(run, wall, filters_beside=online is not None)
    if online is None:
        check_periods(names, settings, run.duration)  # the Run's own length: ticks round the scenario's
        for name in names:  # what could still stop the filters
            check_memory(run, name)
    # a new file now, so that a user's filter that raises does not lose the simulation; over an
    # existing one only once the filters have run: a failing command replaces no file
    early = bool(args.save_run) and not Path(args.save_run).exists()
    if early:
        _save_run(run, args.save_run)
    try:
        if online is not None:
            results = {name: _scored(run, est) for name, est in online.finish(run).items()}
        else:
            results = _run_filters(run, names, settings, progress=not args.quiet)
    except UserFilterFailed as exc:
        if early:
            again = ["rover-testbed", "slam", args.save_run, "--filter", args.filters]
            again += [tok for kv in args.set or () for tok in ("--set", kv)]
            exc.message += f" (the Run is saved: `{shlex.join(again)}` runs the filters on it again)"
        raise
    if args.save_run and not early:
        _save_run(run, args.save_run)
    print_table({n: r[1] for n, r in results.items()})
    notes = _online_notes(online) if online is not None else []
    for note in notes:
        print(f"note: {note}")
    if args.report:
        _write_report(args.report, run, {n: r[1] for n, r in results.items()}, notes or None)
    estimates = [r[0] for r in results.values()]
    if args.rrd:  # every file before the viewer, which may fail or stall
        from ..viz import record

        record(run, estimates, rrd_path=args.rrd)
        print(f"wrote {args.rrd}")
    if live:
        live.finish(run, estimates, saved=args.rrd)


def _load_run_and_estimates(args):
    from ..run import load_run
    from ..slam import load_estimates

    from ..slam.estimates import check_matches_run

    run, estimates = load_run(args.run), [load_estimates(p) for p in args.estimates]
    for path, est in zip(args.estimates, estimates):  # here too, where the message can name the file
        check_matches_run(est, run, f"{path} (Estimates of '{est.filter_name}')")
    return run, estimates


def cmd_view(args):
    from ..viz import record

    check_out(args.rrd, "--rrd", ".rrd")
    check_distinct([(p, "an input") for p in [args.run, *args.estimates]], [(args.rrd, "--rrd")])
    check_connect(args.connect)
    if not (args.rrd or args.spawn or args.connect):
        raise InputError("view: give --rrd FILE.rrd, --spawn or --connect URL")
    run, estimates = _load_run_and_estimates(args)
    # the file is written before the viewer is streamed to: said then, even if the viewer
    # stalls or the streaming is interrupted
    record(run, estimates, rrd_path=args.rrd, spawn=args.spawn, connect_url=args.connect,
           camera_images=args.camera_images, progress=True,  # a bar on a terminal only
           on_saved=lambda _: print(f"wrote {args.rrd}", flush=True))


def cmd_figures(args):
    from ..viz import write_figures
    from ..viz.figures import figure_filter, remove_stale_figures

    if not args.estimates:
        raise InputError("figures: give the Run and at least one Estimates file (from `rover-testbed slam RUN "
                         "--out EST.npz`); the figures compare estimates with the truth")
    check_out(args.out, "--out", folder=True)
    run, estimates = _load_run_and_estimates(args)
    written = write_figures(run, estimates, args.out)
    for path in written:
        print(f"wrote {path}")
    for est in estimates:
        if not len(est.t):  # it stopped before its first step: nothing over time to draw
            print(f"no fig07 / fig08 for '{est.filter_name}': its Estimates have no steps"
                  + (f" (it diverged: {est.message})" if est.diverged else ""))
    in_call = {est.filter_name for est in estimates}
    for path in remove_stale_figures(args.out, written):
        name = figure_filter(path)
        print(f"removed {path} " + (f"(an earlier call's: '{name}' has no steps in this one)" if name in in_call
                                    else "(of a filter not in this call)"))
