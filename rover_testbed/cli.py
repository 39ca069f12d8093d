"""Command line: ``rover-testbed simulate | scenarios | export | terrain | ...``.

A thin layer over the library. Bad input raises :class:`InputError` anywhere below; here it
becomes one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import shlex
import sys
import time
from pathlib import Path

from . import __version__
from .atomic import check_writable
from .errors import InputError, OutputError, UserFilterFailed, ViewerStalled, WorkerDied, one_line


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        # whole option names only: the commands read which options were typed (args.argv),
        # and an abbreviation such as --ou for --out would pass unrecognised there
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2; main() prints the program's name
        command = self.prog.removeprefix("rover-testbed").strip()
        raise InputError(f"{command + ': ' if command else ''}{message} (see --help)")


def _use_terrain_preset(s, preset: str) -> None:
    """Put terrain preset ``preset`` in scenario ``s`` in place of its terrain: its own
    heightmap goes (with the keys that describe it), and of its ``terrain.params`` those
    the new preset takes stay."""
    import dataclasses

    from .config import HEIGHTMAP_KEYS, TerrainConfig
    from .terrain import params_for

    default = TerrainConfig()
    s.terrain = dataclasses.replace(s.terrain, preset=preset, heightmap="",
                                    params=params_for(preset, s.terrain.params),
                                    **{key: getattr(default, key) for key in HEIGHTMAP_KEYS})


def _load_scenario_args(args):
    from .config import load_scenario, validate

    s = load_scenario(args.scenario)
    if getattr(args, "terrain", None) is not None:
        _use_terrain_preset(s, args.terrain)
    if getattr(args, "seed", None) is not None:
        s.seed = args.seed
    if getattr(args, "world_seed", None) is not None:
        s.world_seed = args.world_seed
    if getattr(args, "duration", None) is not None:
        s.duration_s = args.duration
    if getattr(args, "landmarks", None) is not None:
        s.landmarks.count = args.landmarks
    if getattr(args, "no_noise", False):
        s = s.without_noise()
    try:
        return validate(s)
    except InputError as exc:  # the scenario file was valid: an option made it wrong, named as typed
        text = str(exc)
        for key, option in _OPTION_OF_FIELD.items():
            if text.startswith(f"{key}:") and getattr(args, option[2:].replace("-", "_"), None) is not None:
                raise InputError(f"{option}: {text[len(key) + 1:].strip()}") from None
        raise InputError(f"command line: {text}") from None


# the scenario fields the scenario options set, for their errors
_OPTION_OF_FIELD = {"duration_s": "--duration", "landmarks.count": "--landmarks", "world_seed": "--world-seed",
                    "seed": "--seed"}


@contextlib.contextmanager
def _naming_the_scenario(args):
    """Errors that building or simulating the scenario's world raises (a terrain
    parameter, a heightmap, a path off the map, the physics) name the scenario they
    come from, as the errors in reading it do."""
    try:
        yield
    except OutputError:  # a file that could not be written: no fault of the scenario's
        raise
    except InputError as exc:
        source = args.scenario if str(args.scenario).endswith(".toml") else f"scenario '{args.scenario}'"
        raise InputError(f"{source}: {exc}") from None


def _check_out(path, option: str, suffix: str | tuple | None = None, folder: bool = False) -> None:
    """Fail now, before any work, on an output ``path`` that is wrong or cannot be written
    (None: the option was not given). ``suffix``: the extension it must have (or one of
    several), so that a slip of the keyboard cannot overwrite a file of another kind."""
    if path is None:
        return
    if not str(path).strip():  # Path("") would be the working folder
        raise InputError(f"{option}: the path is empty; give a {'folder' if folder else 'file'} name")
    suffixes = (suffix,) if isinstance(suffix, str) else suffix
    if suffixes and Path(path).suffix not in suffixes:
        raise InputError(f"{option}: '{path}' must end in {' or '.join(suffixes)}")
    check_writable(path, option, folder)


def _check_distinct(inputs, outputs) -> None:
    """Fail if an output path names an input or another output (it would destroy it).
    ``inputs``, ``outputs``: (path or None, option) pairs."""
    seen = {Path(path).resolve(): what for path, what in inputs if path is not None}
    for path, option in outputs:
        if path is None:
            continue
        key = Path(path).resolve()
        if key in seen:
            raise InputError(f"{option}: '{path}' is also {seen[key]}; give another file name")
        seen[key] = option


def _scenario_inputs(args, s) -> list:
    """The files scenario ``s`` was read from, for :func:`_check_distinct`: the scenario
    file (a preset's too), and its heightmap or terrain preset file."""
    from .config import scenario_presets
    from .terrain import terrain_presets

    scenario = scenario_presets().get(args.scenario, args.scenario)
    terrain = s.terrain.heightmap or terrain_presets().get(s.terrain.preset)
    return [(scenario, "the scenario file"), (terrain, "the scenario's terrain file")]


def _simulate(args, s):
    from .sim.simulate import simulate

    t0 = time.perf_counter()
    run = simulate(s, progress=not args.quiet)
    wall = time.perf_counter() - t0
    return run, wall


def _print_sim_summary(run, wall):
    from .metrics import run_facts

    f = run_facts(run)
    hidden = run.extra.get("readings_occluded")
    hidden = f" (the terrain hid {hidden} more)" if isinstance(hidden, int) else ""  # not in older Runs
    print(f"simulated {run.duration:.1f} s, drove {f['distance_m']:.1f} m, {f['camera_frames']} camera frames, "
          f"{f['readings']} readings{hidden}, {f['landmarks_seen']}/{len(run.landmarks)} landmarks seen, "
          f"{run.duration / wall:.0f}x real time ({wall:.2f} s wall)")


def cmd_simulate(args):
    s = _load_scenario_args(args)
    _check_out(args.out, "--out", ".npz")
    out = Path(args.out)
    _check_distinct(_scenario_inputs(args, s), [(out, "--out")])
    with _naming_the_scenario(args):
        run, wall = _simulate(args, s)
    run.save(out)
    _print_sim_summary(run, wall)
    print(f"wrote {out}")


def cmd_scenarios(args):
    from .config import load_scenario, scenario_presets
    from .terrain import load_preset_spec, terrain_presets

    print("scenarios (--scenario NAME, or a .toml file):")
    for name in scenario_presets():
        s = load_scenario(name)
        default = "  (default)" if name == "paper" else ""
        print(f"  {name:<10} {s.description}{default}")
    print("terrain presets (--terrain NAME):")
    for name in terrain_presets():
        print(f"  {name:<10} {load_preset_spec(name).get('description', '')}")


def cmd_export(args):
    if args.format != "tum":
        raise InputError(f"--format: unknown format '{args.format}'; use tum")
    _check_out(args.out, "--out", (".txt", ".tum"))
    _check_distinct([(args.file, "the input file")], [(args.out, "--out")])
    path = Path(args.file)
    if args.truth:
        from .run import load_run

        from .export import write_tum

        run = load_run(path, estimates_hint="drop --truth to export its estimated trajectory")
        write_tum(args.out, run.truth_t, run.truth_pos, run.truth_quat)
    else:
        from .slam.estimates import load_estimates

        load_estimates(path, run_hint="add --truth to export its true trajectory").to_tum(args.out)
    print(f"wrote {args.out}")


def cmd_terrain(args):
    from .config import load_scenario
    from .sim.simulate import build_world
    from .terrain import export_terrain

    _check_out(args.out, "--out")
    out = Path(args.out)
    if out.suffix.lower() not in (".obj", ".ply", ".glb", ".npy"):
        raise InputError(f"--out: unknown format '{out.suffix}'; use .obj, .ply, .glb or .npy")
    s = load_scenario(args.scenario)
    # the scenario's own files, its heightmap too even where a preset replaces it here
    _check_distinct(_scenario_inputs(args, s), [(out, "--out")])
    own = f"its heightmap {s.terrain.heightmap}" if s.terrain.heightmap else f"the '{s.terrain.preset}' preset"
    given = any(a == "--scenario" or a.startswith("--scenario=") for a in getattr(args, "argv", ()))
    other = given and (bool(s.terrain.heightmap) or s.terrain.preset != args.preset)
    _use_terrain_preset(s, args.preset)
    if args.world_seed is not None:
        s.world_seed = args.world_seed
    with _naming_the_scenario(args):
        world = build_world(s)  # validates s (the --world-seed too)
    export_terrain(world.terrain, out)
    hm = world.terrain
    print(f"wrote {out}: {hm.shape[1]} x {hm.shape[0]} grid at {hm.resolution} m, "
          f"x from {hm.origin[0]:.1f} m, y from {hm.origin[1]:.1f} m")
    if other:  # what simulate drives on is another ground: say so, the file is not that
        print(f"note: this is the '{args.preset}' preset placed as scenario '{s.name}' places its terrain; "
              f"`simulate` drives on {own} (or on this one with --terrain {args.preset})")


def _parse_filters(text: str, option: str = "--filters") -> list[str]:
    """Filter names from ``text``, comma-separated: built-in names, or a user's filter as
    ``FILE.py:Class`` / ``module:Class`` (loaded now; its name in the list)."""
    from .slam import CHOOSE, use_filter
    from .slam.external import registered_spec

    names = [n.strip() for n in text.split(",")]
    if "" in names:  # a name typed over, or a stray comma
        raise InputError(f"{option}: an empty filter name in '{text}'; {CHOOSE} (comma-separated)")
    given: dict[str, tuple[str, str]] = {}  # name -> (as typed, the class it is)
    for n in names:
        try:
            name = use_filter(n)
        except InputError as exc:
            raise InputError(f"{option}: {exc}") from None
        which = registered_spec(name) or name
        first, known = given.setdefault(name, (n, which))
        if known != which:
            raise InputError(f"{option}: '{first}' and '{n}' are both filters named '{name}'; name one class "
                             "one way (FILE.py:Class or module:Class), or set one class's 'name' to another")
    return list(given)  # a filter named twice runs once


def _parse_filter_settings(items, names, option: str = "--filters") -> dict:
    """``--set FILTER.KEY=VALUE`` options -> {filter: {key: value}}: values are numbers in
    SI units, or ``none`` for the settings that take it (a reading SD: the Run's own; the
    gate: off; the submap size: its default rule); a user's filter may take JSON too
    (``true``, ``"text"``). Checked here, before any work, by the filter's Settings."""
    import json

    out: dict[str, dict] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        flt, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise InputError(f"--set {item}: expected FILTER.KEY=VALUE, e.g. --set submap.submap_size=80")
        if flt not in names:
            raise InputError(f"--set {item}: filter '{flt}' is not among {option} ({', '.join(names)})")
        try:
            value = None if text.strip().lower() == "none" else json.loads(text)
        except RecursionError:
            raise InputError(f"--set {key}=...: the value is nested too deeply; give a number, a string or a "
                             "short list") from None
        except json.JSONDecodeError:
            try:  # numbers JSON does not spell: .2, 1., +0.1
                value = float(text)
            except ValueError:
                raise InputError(f"--set {item}: '{text}' is not a value: give a number, true or false, none, or a "
                                 f"string in JSON quotes ('\"{text}\"')") from None
        out.setdefault(flt, {})[name] = value
    from .slam import filter_class
    from .slam.settings import make_settings

    for flt, values in out.items():  # now, before anything is simulated or written
        try:
            make_settings(filter_class(flt).Settings, values)
        except InputError as exc:
            raise InputError(f"--set {flt}: {exc}") from None
    return out


def _check_periods(names, settings, duration: float) -> None:
    """Fail if a filter's period leaves no filter step in ``duration`` s."""
    from .slam import filter_class
    from .slam.runner import period_too_long
    from .slam.settings import make_settings

    for name in names:
        period = make_settings(filter_class(name).Settings, settings.get(name)).period
        if period > duration:
            raise InputError(f"--set {name}: {period_too_long(period, duration)}")


def _run_filters(run, names, settings=None, progress=False):
    """Run each filter on ``run`` (with a progress bar on a terminal if ``progress``);
    returns {name: (Estimates, summary dict)}."""
    from .metrics import summarize
    from .slam import run_filter

    results = {}
    for name in names:
        est = run_filter(run, name, (settings or {}).get(name), progress=progress)
        results[name] = (est, summarize(run, est))
        if est.diverged:
            print(f"warning: {one_line(est.message)}", file=sys.stderr)
    return results


def _fmt(v, digits=3):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (list, tuple)):
        return "/".join(_fmt(x, digits) for x in v)
    if isinstance(v, float):
        return f"{v:.{digits}g}"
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


def _write_report(path, run, summaries):
    import json

    from .atomic import atomic_path
    from .config import parse_scenario

    scenario = parse_scenario(run.scenario_toml, "run", check=False)
    report = {"scenario": scenario.name, "seed": run.seed, "world_seed": run.world_seed,
              "version": __version__, "mujoco": run.extra.get("mujoco_version"), "filters": summaries}
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(report, indent=2))
    print(f"wrote {path}")


def cmd_slam(args):
    from .run import load_run

    names = _parse_filters(args.filter, "--filter")
    if args.out and len(names) != 1:
        raise InputError("--out: give one --filter when writing an Estimates file")
    settings = _parse_filter_settings(args.set, names, "--filter")
    _check_out(args.out, "--out", ".npz")
    _check_out(args.report, "--report", ".json")
    _check_distinct([(args.run, "the Run")], [(args.out, "--out"), (args.report, "--report")])
    run = load_run(args.run)
    _check_periods(names, settings, run.duration)
    if args.report:  # the report names the Run's scenario: a text that does not parse fails now, not at the end
        from .config import parse_scenario

        parse_scenario(run.scenario_toml, f"{args.run}: its scenario", check=False)
    results = _run_filters(run, names, settings, progress=not args.quiet)
    print_table({n: r[1] for n, r in results.items()})
    if args.out:
        results[names[0]][0].save(args.out)
        print(f"wrote {args.out}")
    if args.report:
        _write_report(args.report, run, {n: r[1] for n, r in results.items()})


def _check_connect(url) -> None:
    if url is not None and not url.strip():
        raise InputError("--connect: the URL is empty; give the viewer's, e.g. rerun+http://127.0.0.1:9876/proxy")


class _LiveView:
    """Streams a simulation to a Rerun viewer while it runs (``--spawn`` / ``--connect``),
    then the filters' results once they are in."""

    def __init__(self, args, scenario):
        from .viz import viewer

        viewer.check_one_viewer(args.spawn, args.connect)
        self.url = viewer.spawn_viewer() if args.spawn else viewer.viewer_url(args.connect)  # fail fast
        self.scenario = scenario

    def simulate(self, quiet: bool):
        from .viz.live import simulate_live
        from .viz.recording import make_blueprint, new_recording
        from .viz.viewer import open_viewer_stream

        self.rec = new_recording()
        open_viewer_stream(self.rec, self.url, make_blueprint())
        t0 = time.perf_counter()
        run, _ = simulate_live(self.rec, self.scenario, progress=not quiet)
        return run, time.perf_counter() - t0

    def finish(self, run, estimates, saved=None):
        """The filters' results to the viewer, then close the stream; ``saved``: the .rrd
        already written, for the message if the viewer fails."""
        from .viz.recording import log_run
        from .viz.viewer import flush_to_viewer

        log_run(self.rec, run, estimates, truth_series=False)  # streamed as it was simulated
        flush_to_viewer(self.rec, self.url, saved)


def _save_run(run, path) -> None:
    run.save(path)
    print(f"wrote {path}")


def cmd_run(args):
    from .slam.runner import check_memory

    names = _parse_filters(args.filters)
    settings = _parse_filter_settings(args.set, names)
    s = _load_scenario_args(args)
    _check_periods(names, settings, s.duration_s)  # the scenario's length is known: fail now
    _check_out(args.save_run, "--save-run", ".npz")
    _check_out(args.report, "--report", ".json")
    _check_out(args.rrd, "--rrd", ".rrd")
    _check_distinct(_scenario_inputs(args, s), [(args.save_run, "--save-run"), (args.report, "--report"),
                                                (args.rrd, "--rrd")])
    _check_connect(args.connect)
    live = _LiveView(args, s) if (args.spawn or args.connect) else None
    with _naming_the_scenario(args):
        run, wall = live.simulate(args.quiet) if live else _simulate(args, s)
    _print_sim_summary(run, wall)
    _check_periods(names, settings, run.duration)  # the Run's own length: ticks round the scenario's
    for name in names:  # what could still stop the filters
        check_memory(run, name)
    # a new file now, so that a user's filter that raises does not lose the simulation; over an
    # existing one only once the filters have run: a failing command replaces no file
    early = bool(args.save_run) and not Path(args.save_run).exists()
    if early:
        _save_run(run, args.save_run)
    try:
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
    if args.report:
        _write_report(args.report, run, {n: r[1] for n, r in results.items()})
    estimates = [r[0] for r in results.values()]
    if args.rrd:  # every file before the viewer, which may fail or stall
        from .viz import record

        record(run, estimates, rrd_path=args.rrd)
        print(f"wrote {args.rrd}")
    if live:
        live.finish(run, estimates, saved=args.rrd)


def _load_run_and_estimates(args):
    from .run import load_run
    from .slam import load_estimates

    from .slam.estimates import check_matches_run

    run, estimates = load_run(args.run), [load_estimates(p) for p in args.estimates]
    for path, est in zip(args.estimates, estimates):  # here too, where the message can name the file
        check_matches_run(est, run, f"{path} (Estimates of '{est.filter_name}')")
    return run, estimates


def cmd_view(args):
    from .viz import record

    _check_out(args.rrd, "--rrd", ".rrd")
    _check_distinct([(p, "an input") for p in [args.run, *args.estimates]], [(args.rrd, "--rrd")])
    _check_connect(args.connect)
    if not (args.rrd or args.spawn or args.connect):
        raise InputError("view: give --rrd FILE.rrd, --spawn or --connect URL")
    run, estimates = _load_run_and_estimates(args)
    try:  # the file is written before the viewer is streamed to: said even when the viewer stalls
        record(run, estimates, rrd_path=args.rrd, spawn=args.spawn, connect_url=args.connect,
               camera_images=args.camera_images, progress=True)  # a bar on a terminal only
    except ViewerStalled:
        if args.rrd:
            print(f"wrote {args.rrd}")
        raise
    if args.rrd:
        print(f"wrote {args.rrd}")


def cmd_figures(args):
    from .viz import write_figures
    from .viz.figures import remove_stale_figures

    if not args.estimates:
        raise InputError("figures: give the Run and at least one Estimates file (from `rover-testbed slam RUN "
                         "--out EST.npz`); the figures compare estimates with the truth")
    _check_out(args.out, "--out", folder=True)
    run, estimates = _load_run_and_estimates(args)
    written = write_figures(run, estimates, args.out)
    for path in written:
        print(f"wrote {path}")
    for est in estimates:
        if not len(est.t):  # it stopped before its first step: nothing over time to draw
            print(f"no fig07 / fig08 for '{est.filter_name}': its Estimates have no steps"
                  + (f" (it diverged: {est.message})" if est.diverged else ""))
    for path in remove_stale_figures(args.out, written):
        print(f"removed {path} (of a filter not in this call)")


MAX_SEEDS = 10_000  # a few seconds each on the paper scenario: the Monte Carlo of a long day
MAX_JOBS = 256  # worker processes, one machine's worth
MAX_TIMING_RUNS = 100  # the best of 3 already steadies a time on a busy machine


def _check_seeds_and_jobs(seeds: int, jobs: int) -> None:
    if not 1 <= seeds <= MAX_SEEDS:
        raise InputError(f"--seeds: must be 1 to {MAX_SEEDS}, got {seeds}")
    if not 1 <= jobs <= MAX_JOBS:
        raise InputError(f"--jobs: must be 1 to {MAX_JOBS}, got {jobs}")


def _seed_list(first: int, count: int) -> range:
    """Seeds ``first`` .. ``first + count - 1``; InputError past the largest seed."""
    from .config import MAX_SEED

    if first + count - 1 > MAX_SEED:
        raise InputError(f"--seed: seeds {first}..{first + count - 1} go beyond 2^63 - 1; start lower")
    return range(first, first + count)


def cmd_table2(args):
    from .table2 import table2

    _check_seeds_and_jobs(args.seeds, args.jobs)
    if not 1 <= args.timing_runs <= MAX_TIMING_RUNS:
        raise InputError(f"--timing-runs: must be 1 to {MAX_TIMING_RUNS}, got {args.timing_runs}")
    if args.new_worlds and args.world_seed is not None:
        raise InputError("--world-seed and --new-worlds: a world per seed takes the seed's number; choose one")
    s = _load_scenario_args(args)
    first = _seed_list(s.seed, args.seeds).start  # --seed, else the scenario's (0 for the presets)
    _check_out(args.out, "--out", folder=True)
    for name in ("table2.json", "table2.md"):
        _check_out(Path(args.out) / name, "--out")
    with _naming_the_scenario(args):
        table = table2(s, args.seeds, args.out, jobs=args.jobs, progress=not args.quiet,
                       timing_runs=args.timing_runs, first_seed=first, new_worlds=args.new_worlds)
    out = Path(args.out)
    print((out / "table2.md").read_text())
    print(f"wrote {out / 'table2.md'} and {out / 'table2.json'}")
    return table


MAX_SHARDS = 100_000


def _parse_shard(text: str, seeds: int) -> tuple[int, int]:
    """``--shard K/N`` -> (K, N), 0 <= K < N <= ``seeds``."""
    import re

    match = re.fullmatch(r"(\d+)/(\d+)", text, re.ASCII)
    k, n = (int(match.group(1)), int(match.group(2))) if match else (None, None)
    if match is None or not 0 <= k < n <= MAX_SHARDS:
        raise InputError(f"--shard: '{text}' must be K/N with 0 <= K < N <= --seeds, e.g. 0/4 for the first "
                         "of 4 shards")
    if n > seeds:
        raise InputError(f"--shard {text}: {n} shards of {seeds} cases leave some shards nothing to run; "
                         f"use N <= --seeds ({seeds})")
    return k, n


def _reproduce_prefix(args, names, settings_items) -> str:
    """``rover-testbed run`` with the scenario options of ``args``: a stress case's command
    once its seeds are appended. A scenario file is named by its absolute path, so the
    command works from any folder."""
    scenario = str(Path(args.scenario).resolve()) if args.scenario.endswith(".toml") else args.scenario
    cmd = ["rover-testbed", "run", "--scenario", scenario]
    for option in ("terrain", "duration", "landmarks"):
        if getattr(args, option) is not None:
            cmd += [f"--{option}", str(getattr(args, option))]
    if args.world_seed is not None and not args.new_worlds:
        cmd += ["--world-seed", str(args.world_seed)]
    if args.no_noise:
        cmd.append("--no-noise")
    from .slam.external import registered_spec

    cmd += ["--filters", ",".join(registered_spec(n) or n for n in names)]  # a user's filter by its absolute path
    for item in settings_items or []:
        cmd += ["--set", item]
    return shlex.join(cmd)


def cmd_stress(args):
    from .pool import default_jobs
    from .slam.external import registered_spec
    from .stress import PLAN_FILE, REPORT_FILES, make_plan, stress, write_report

    _check_out(args.out, "--out", folder=True)
    if args.report_only:
        given = [t.partition("=")[0] for t in args.argv if t.startswith("--")]
        given = list(dict.fromkeys(t for t in given if t not in ("--out", "--quiet", "--report-only")))
        if given:
            raise InputError(f"--report-only reads the folder and runs nothing: drop {', '.join(given)}")
        for name in REPORT_FILES:
            _check_out(Path(args.out) / name, "--out")
        report = write_report(args.out, need_cases=True)
        _print_stress(report)
        _note_missing_seeds(args.out, report["seeds"])
        return report
    jobs = default_jobs() if args.jobs is None else args.jobs
    _check_seeds_and_jobs(args.seeds, jobs)
    shard = _parse_shard(args.shard, args.seeds)
    if args.new_worlds and args.world_seed is not None:
        raise InputError("--world-seed and --new-worlds: a world per case takes the case's seed; choose one")
    names = _parse_filters(args.filters)
    settings = _parse_filter_settings(args.set, names)
    s = _load_scenario_args(args)
    _check_periods(names, settings, s.duration_s)
    seeds = _seed_list(s.seed, args.seeds)
    for name in (PLAN_FILE, *REPORT_FILES):
        _check_out(Path(args.out) / name, "--out")
    if args.no_noise and not args.new_worlds:
        print("note: --no-noise in one world makes every case the same run; add --new-worlds for other ground",
              file=sys.stderr)
    if args.keep_going and not any(registered_spec(n) for n in names):
        print("note: --keep-going changes nothing here: it is for filters of your own (FILE.py:Class); a built-in "
              "filter's failure in a case is that case's result already", file=sys.stderr)
    plan = make_plan(s, names, settings, args.new_worlds, _reproduce_prefix(args, names, args.set))
    # a case that fails to simulate is a result, reported: the errors that stop this are the folder's, named by it
    result = stress(s, plan, seeds, args.out, jobs=jobs, shard=shard, progress=not args.quiet,
                    keep_going=args.keep_going)
    _print_stress(result["report"], result, args.out)
    return result


def _note_missing_seeds(folder, seeds, shown: int = 10) -> None:
    """Notes on stderr naming the seeds without a case file: those a run took on (a shard
    that did not finish, or still runs) and those between the cases that no run asked for."""
    from .stress import asked_seeds

    def listed(missing) -> str:
        more = f" and {len(missing) - shown} more" if len(missing) > shown else ""
        return f"seed{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing[:shown]))}{more}"

    have = set(seeds)
    gaps = [s for s in range(min(have), max(have) + 1) if s not in have] if have else []
    asked, unread = asked_seeds(folder)
    if unread:
        print(f"note: {', '.join(unread)} in {Path(folder) / 'asked'} {'is' if len(unread) == 1 else 'are'} not a "
              "record of the seeds a run asked for; left out of the notes below", file=sys.stderr)
    if asked is None:  # runs of an earlier version kept no record
        if gaps:
            print(f"note: no case of {listed(gaps)} (between {min(have)} and {max(have)}): a shard that did not "
                  "finish, or seeds no run asked for? The report is of the cases there are", file=sys.stderr)
        return
    unfinished = sorted(asked - have)
    if unfinished:
        print(f"note: no case yet of {listed(unfinished)}, which a run took on: it did not finish, or still runs "
              "(rerunning its command resumes it). The report is of the cases there are", file=sys.stderr)
    never = [s for s in gaps if s not in asked]
    if never:
        print(f"note: no case of {listed(never)} (between {min(have)} and {max(have)}): no run asked for "
              f"{'it' if len(never) == 1 else 'them'}", file=sys.stderr)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _print_stress(report, run=None, folder=None) -> None:
    """The report (if there is one), then what this run did and what is left."""
    from .stress import to_markdown

    if report is not None:
        print(to_markdown(report))
    if run is not None:
        k, n = run["shard"]
        line = f"ran {_plural(run['ran'], 'case')}, {run['already_done']} already done"
        line += f" (shard {k}/{n}, counted from 0)" if n > 1 else ""
        missing = run["planned"] - run["planned_done"]
        if missing:
            one = missing == 1
            line += (f"; {missing} of the {run['planned']} cases of --seeds {'is' if one else 'are'} not done yet"
                     + ((": another shard runs it" if one else ": other shards run them") + " if run with the same "
                        "--seed and --seeds" if n > 1 else "")
                     + f". Once {'it is' if one else 'they are'}, `rover-testbed stress --report-only --out "
                     f"{shlex.quote(str(folder))}` writes the report")
        if report is not None and run["folder_cases"] > run["planned"]:
            line += f"; the report covers all {run['folder_cases']} cases in the folder, more than --seeds asks"
        print(line)
    if report is not None:
        print("wrote " + " and ".join(report["files"]))
        if report["completed"] and not any(f.endswith(".png") for f in report["files"]):
            from .paths import extra_install_hint

            print(f"no stress.png: the figure needs matplotlib ({extra_install_hint('figures')})")


def _add_scenario_args(p, *, duration=True, scenario="paper"):
    p.add_argument("--scenario", default=scenario, help=f"preset name or scenario .toml (default: {scenario})")
    p.add_argument("--terrain", help="terrain preset, overriding the scenario's")
    p.add_argument("--seed", type=int, help="sensor-noise seed (default: the scenario's)")
    p.add_argument("--world-seed", type=int, help="terrain and landmark seed (default: the scenario's)")
    if duration:
        p.add_argument("--duration", type=float, help="simulated time in s (default: the scenario's)")
    p.add_argument("--landmarks", type=int, help="number of landmarks (default: the scenario's)")
    p.add_argument("--no-noise", action="store_true", help="switch every sensor noise and bias off")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_run_and_estimates_args(p):
    p.add_argument("run", help="a Run file (.npz)")
    p.add_argument("estimates", nargs="*", help="Estimates files (.npz) to show with it")


def _add_set_arg(p):
    p.add_argument("--set", action="append", metavar="FILTER.KEY=VALUE",
                   help="a filter setting in SI units, e.g. submap.submap_size=80 or ekf.speed_sd=0.1 (repeatable)")


def _add_viewer_args(p):
    p.add_argument("--rrd", help="write a Rerun recording (.rrd)")
    p.add_argument("--spawn", action="store_true", help="open a Rerun viewer and stream to it")
    p.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer (rerun+http://HOST:PORT/proxy)")


class _VersionAction(argparse.Action):
    """``--version``: this package's version and the MuJoCo release its physics runs on
    (looked up only when asked: --help works without MuJoCo)."""

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib import metadata

        try:
            physics = f"MuJoCo {metadata.version('mujoco')}"
        except metadata.PackageNotFoundError:
            physics = "MuJoCo not installed"
        print(f"rover-testbed {__version__} ({physics})")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rover-testbed", description="MuJoCo physics testbed for planetary-rover SLAM filters.")
    parser.add_argument("--version", action=_VersionAction, nargs=0, help="show the version and MuJoCo's, and exit")
    # not required=True: argparse would report a missing command before an unknown option
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate a scenario and write a Run (.npz)")
    _add_scenario_args(p)
    p.add_argument("--out", default="run.npz", help="Run file to write (default: run.npz)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("slam", help="run a filter on a Run; print the scores")
    p.add_argument("run", help="a Run file (.npz)")
    p.add_argument("--filter", default="ekf", help="filter name, or several comma-separated (default: ekf)")
    p.add_argument("--out", help="Estimates file to write (.npz)")
    p.add_argument("--report", help="JSON report to write")
    _add_set_arg(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_slam)

    p = sub.add_parser("run", help="simulate, run the filters on that Run, print a summary table")
    _add_scenario_args(p)
    p.add_argument("--filters", default="ekf,submap,bodyfixed", help="comma-separated filter names (default: all three)")
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--save-run", help="also write the Run (.npz)")
    _add_set_arg(p)
    _add_viewer_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="record a Run and its Estimates for the Rerun viewer",
                       usage="%(prog)s RUN [EST ...] [--rrd FILE.rrd] [--spawn | --connect URL] [--camera-images] "
                             "(at least one of --rrd, --spawn, --connect)")
    _add_run_and_estimates_args(p)
    _add_viewer_args(p)
    p.add_argument("--camera-images", action="store_true", help="render the mast camera's view at each frame (slow; needs EGL)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("figures", help="PNG figures like the paper's Figs. 5-14", usage="%(prog)s RUN EST [EST ...] [--out DIR]")
    _add_run_and_estimates_args(p)
    p.add_argument("--out", default="figures", help="output folder (default: figures)")
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("table2", help="the paper's Table 2 over seeds, all three filters, side by side")
    _add_scenario_args(p)
    p.add_argument("--seeds", type=int, default=5, help="number of noise seeds: S..S+N-1, S from --seed or the scenario (default: 5)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default: 1, for fair timings)")
    p.add_argument("--timing-runs", type=int, default=1,
                   help="time each filter as the best of this many interleaved runs (default: 1)")
    p.add_argument("--new-worlds", action="store_true",
                   help="a world per seed (terrain, rocks, landmarks: the wheel slip differs too), so that the runs "
                        "are independent, as the Monte Carlo NEES bounds assume (default: the scenario's one world)")
    p.add_argument("--out", default="table2", help="output folder for table2.md and table2.json (default: table2)")
    p.set_defaults(func=cmd_table2)

    p = sub.add_parser("stress", help="the filters over many seeds, rough terrain by default: resumable, in shards "
                                      "for a cluster")
    _add_scenario_args(p, scenario="rough")
    p.add_argument("--seeds", type=int, default=20, help="number of cases: seeds S..S+N-1, S from --seed or the "
                                                         "scenario (default: 20)")
    p.add_argument("--new-worlds", action="store_true",
                   help="a world (terrain, rocks, landmarks) per case, seeded by its seed; else the scenario's world")
    p.add_argument("--filters", default="ekf,submap,bodyfixed", help="comma-separated filter names (default: all three)")
    _add_set_arg(p)
    p.add_argument("--jobs", type=int, help="worker processes (default: the cores, at most 4)")
    p.add_argument("--shard", default="0/1", help="K/N: run share K (counted from 0) of N equal shares of the cases, e.g. one per "
                                                  "cluster job, all writing to one --out (default: 0/1, all)")
    p.add_argument("--out", default="stress", help="folder for the cases and the report (default: stress); "
                                                   "a rerun resumes there")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: rewrite the report from the cases in --out (after the shards are done)")
    p.add_argument("--keep-going", action="store_true",
                   help="a filter of yours (FILE.py:Class) that raises in a case fails that case, with its message, "
                        "instead of stopping the run (with --jobs 1, also one that ends its worker process)")
    p.set_defaults(func=cmd_stress)

    p = sub.add_parser("scenarios", help="list the scenario and terrain presets")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("export", help="write a trajectory in TUM format")
    p.add_argument("file", help="a Run (.npz, with --truth) or an Estimates file")
    p.add_argument("--truth", action="store_true", help="export the Run's true trajectory")
    p.add_argument("--format", default="tum", help="output format (tum)")
    p.add_argument("--out", required=True, help="file to write")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("terrain", help="export a terrain preset as a mesh or height grid")
    p.add_argument("preset", help="terrain preset name")
    p.add_argument("--out", required=True, help="FILE.obj, .ply, .glb or .npy")
    p.add_argument("--scenario", default="paper", help="scenario that places the map (default: paper)")
    p.add_argument("--world-seed", type=int, help="terrain seed (default: the scenario's)")
    p.set_defaults(func=cmd_terrain)
    parser.commands = list(sub.choices)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM (a batch scheduler's time limit, ``kill``), handled as Ctrl-C is."""


def _terminated(signum, frame):
    raise Terminated


def main(argv=None) -> int:
    import os
    import signal

    # rerun-sdk's own log lines (a stream dropped, a slow flush) would break the one line an
    # error gets; it reads this when first imported, which the commands do lazily
    os.environ.setdefault("RUST_LOG", "error")
    try:
        previous = signal.signal(signal.SIGTERM, _terminated)
    except ValueError:  # not the main thread: signals are the host program's business
        return _main(argv)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _attach_dash_values(argv: list) -> list:
    """``--shard -1/2`` -> ``--shard=-1/2``: argparse takes a value that starts with a dash
    and is not a plain number (negative numbers, as in ``--seed -1``, it passes on) for an
    option and answers "expected one argument", instead of letting ``--shard``'s own check
    say what K/N must be."""
    out = list(argv)
    for i in range(len(out) - 1):
        if out[i] == "--shard" and re.match(r"-[0-9]", out[i + 1] or ""):
            out[i : i + 2] = [f"--shard={out[i + 1]}", None]
    return [tok for tok in out if tok is not None]


def _resumes(args) -> str:
    """What a stress run that stopped keeps (its cases so far), for its interrupt line."""
    if getattr(args, "command", None) == "stress" and not getattr(args, "report_only", True):
        return "; the cases finished so far are kept: rerun the same command to resume"
    return ""


def _main(argv) -> int:
    args = None
    try:
        parser = build_parser()
        argv = list(sys.argv[1:] if argv is None else argv)
        args = parser.parse_args(_attach_dash_values(argv))
        args.argv = argv  # as typed: which options were given
        if args.command is None:
            parser.error(f"give a command: {', '.join(parser.commands)}")
        args.func(args)
    # each handler leaves from inside its except block: see _leave
    except ViewerStalled as exc:  # rerun's gRPC client would wait for the viewer without end
        return _leave(2, f"error: {exc}", hard=True)
    except (InputError, WorkerDied) as exc:
        return _leave(2, f"error: {exc}")
    except UserFilterFailed as exc:  # a bug in the user's filter: its traceback, then the line
        print(exc.trace, end="", file=sys.stderr)
        return _leave(2, f"error: {exc}")
    except BrokenPipeError:  # the reader of our output went away (`| head`): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return _leave(1, "")
    except OSError as exc:  # a file the checks up front could not foresee (a full disk, a vanished folder)
        where = f"'{exc.filename}': " if exc.filename else ""
        return _leave(2, f"error: {where}{exc.strerror or exc}")
    except MemoryError:
        return _leave(2, "error: out of memory; reduce --duration, --landmarks or the terrain's size")
    except Terminated:
        return _leave(143, "terminated" + _resumes(args))
    except KeyboardInterrupt:
        return _leave(130, "interrupted" + _resumes(args))
    except BaseException as exc:  # a bug of ours or rerun's: its traceback, and no wait for a viewer
        if isinstance(exc, ImportError) and (fault := _mujoco_import_fault()) is not None:
            return _leave(2, f"error: {fault}")  # MuJoCo itself does not import: not a bug of ours
        if not _viewer_stream_open():
            raise
        import traceback

        traceback.print_exc()
        return _leave(1, "", hard=True)
    return 0


def _mujoco_import_fault() -> str | None:
    """One line for a MuJoCo that cannot be imported, with the command that repairs it in
    this interpreter; None if it imports."""
    try:
        import mujoco  # noqa: F401  (tried again: a module whose import failed is not kept)
    except ImportError as exc:
        fault = exc
    else:
        return None
    from .paths import REPO_ROOT

    pip = f"{shlex.quote(sys.executable)} -m pip"
    if isinstance(fault, ModuleNotFoundError) and fault.name == "mujoco":
        return f"MuJoCo is not installed in this environment; install rover-testbed's dependencies: {pip} install -e {shlex.quote(str(REPO_ROOT))}"
    why = str(fault).strip().splitlines()[0] if str(fault).strip() else type(fault).__name__
    why = re.split(r"\.?\s+Repair\b", why)[0].rstrip(":.")  # its own fix is the one below
    return f"MuJoCo cannot be imported ({why}); repair this environment with {pip} install {_mujoco_reinstall()}"


def _mujoco_reinstall() -> str:
    """pip's arguments that reinstall this environment's MuJoCo at its own release (MuJoCo 4
    split its package in three: a MuJoCo 3 upgraded in place lacks mujoco-core); where pip
    records no MuJoCo release, the range rover-testbed asks for."""
    from importlib import metadata

    try:
        release = metadata.version("mujoco")
        major = int(release.split(".")[0])
    except (metadata.PackageNotFoundError, ValueError):
        try:
            ours = [r for r in metadata.requires("rover-testbed") or [] if re.match(r"mujoco\b(?!-)", r)]
        except metadata.PackageNotFoundError:  # run from a source tree, not installed
            ours = []
        return f"--force-reinstall {shlex.quote(ours[0] if ours else 'mujoco')}"
    if major >= 4:
        return "--force-reinstall --no-deps " + " ".join(f"{p}=={release}" for p in ("mujoco", "mujoco-core", "mujoco-studio"))
    return f"--force-reinstall mujoco=={release}"


def _leave(code: int, line: str, hard: bool = False) -> int:
    """Say ``line`` (if any) and return ``code``; with a Rerun viewer's stream still open
    (or ``hard``), end the process here with ``os._exit``: rerun-sdk waits for that viewer
    when the stream is freed (as the traceback that holds it goes, at the end of the except
    block) and at exit, without end if the viewer took the connection but not the data."""
    import os

    if line:
        print(f"rover-testbed: {one_line(line)}", file=sys.stderr)
    if hard or _viewer_stream_open():
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError):  # a reader gone (BrokenPipeError): nothing more to say
                stream.flush()
        os._exit(code)
    return code


def _viewer_stream_open() -> bool:
    viewer = sys.modules.get("rover_testbed.viz.viewer")  # not imported: no stream
    return viewer is not None and viewer.viewer_stream_open()


if __name__ == "__main__":
    sys.exit(main())
