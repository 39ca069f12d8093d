"""The commands on scenarios and Runs: ``simulate``, ``scenarios``, ``export``, ``terrain``."""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import InputError
from .options import (check_distinct, check_out, load_scenario_args, naming_the_scenario, scenario_inputs,
                      use_terrain_preset, validated)


def simulate_timed(args, s, readings=None):
    """Simulate ``s`` (``readings``: filters to run beside it); returns ``(run, wall s)``."""
    from ..sim.simulate import simulate

    t0 = time.perf_counter()
    run = simulate(s, progress=not args.quiet, readings=readings)
    wall = time.perf_counter() - t0
    return run, wall


def print_sim_summary(run, wall, filters_beside: bool = False):
    """The one-line summary of a simulation (``filters_beside``: its wall time includes the
    filters run beside it)."""
    from ..metrics import run_facts

    f = run_facts(run)
    hidden = run.extra.get("readings_occluded")
    hidden = f" (the terrain hid {hidden} more)" if isinstance(hidden, int) else ""  # not in older Runs
    print(f"simulated {round(run.duration, 6)!r} s, drove {f['distance_m']:.1f} m, {f['camera_frames']} camera frames, "
          f"{f['readings']} readings{hidden}, {f['landmarks_seen']}/{len(run.landmarks)} landmarks seen, "
          f"{run.duration / wall:.0f}x real time ({wall:.2f} s wall{', the filters beside it included' if filters_beside else ''})")


def cmd_simulate(args):
    s = load_scenario_args(args)
    check_out(args.out, "--out", ".npz")
    out = Path(args.out)
    check_distinct(scenario_inputs(args, s), [(out, "--out")])
    with naming_the_scenario(args):
        run, wall = simulate_timed(args, s)
    run.save(out)
    print_sim_summary(run, wall)
    print(f"wrote {out}")


def cmd_scenarios(args):
    from ..config import load_scenario, scenario_presets
    from ..terrain import load_preset_spec, terrain_presets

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
    check_out(args.out, "--out", (".txt", ".tum"))
    check_distinct([(args.file, "the input file")], [(args.out, "--out")])
    path = Path(args.file)
    if args.truth:
        from ..run import load_run

        from ..export import write_tum

        run = load_run(path, estimates_hint="drop --truth to export its estimated trajectory")
        write_tum(args.out, run.truth_t, run.truth_pos, run.truth_quat)
    else:
        from ..slam.estimates import load_estimates

        load_estimates(path, run_hint="add --truth to export its true trajectory").to_tum(args.out)
    print(f"wrote {args.out}")


def cmd_terrain(args):
    from ..config import load_scenario
    from ..sim.simulate import build_world
    from ..terrain import export_terrain

    check_out(args.out, "--out")
    out = Path(args.out)
    if out.suffix.lower() not in (".obj", ".ply", ".glb", ".npy"):
        raise InputError(f"--out: unknown format '{out.suffix}'; use .obj, .ply, .glb or .npy")
    s = load_scenario(args.scenario)
    # the scenario's own files, its heightmap too even where a preset replaces it here
    check_distinct(scenario_inputs(args, s), [(out, "--out")])
    own = f"its heightmap {s.terrain.heightmap}" if s.terrain.heightmap else f"the '{s.terrain.preset}' preset"
    given = any(a == "--scenario" or a.startswith("--scenario=") for a in getattr(args, "argv", ()))
    other = given and args.preset is not None and (bool(s.terrain.heightmap) or s.terrain.preset != args.preset)
    if args.preset is not None:
        use_terrain_preset(s, args.preset)
    if args.world_seed is not None:
        s.world_seed = args.world_seed
        validated(s, args)  # a --world-seed out of range named as typed
    with naming_the_scenario(args):
        world = build_world(s)
    export_terrain(world.terrain, out)
    hm = world.terrain
    print(f"wrote {out}: {hm.shape[1]} x {hm.shape[0]} grid at {hm.resolution} m, "
          f"x from {hm.origin[0]:.1f} m, y from {hm.origin[1]:.1f} m")
    if other:  # what simulate drives on is another ground: say so, the file is not that
        print(f"note: this is the '{args.preset}' preset placed as scenario '{s.name}' places its terrain; "
              f"`simulate` drives on {own} (or on this one with --terrain {args.preset})")
