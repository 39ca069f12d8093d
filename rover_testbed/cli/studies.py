"""The commands over many seeds: ``table2`` (the paper's Table 2) and ``stress``."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from ..errors import InputError, NoResult
from .options import (MAX_TIMING_RUNS, check_out, check_periods, check_seeds_and_jobs, load_scenario_args,
                      naming_the_scenario, parse_filter_settings, parse_filters, seed_list)


def cmd_table2(args):
    from ..table2 import table2

    check_seeds_and_jobs(args.seeds, args.jobs)
    if not 1 <= args.timing_runs <= MAX_TIMING_RUNS:
        raise InputError(f"--timing-runs: must be 1 to {MAX_TIMING_RUNS}, got {args.timing_runs}")
    if args.new_worlds and args.world_seed is not None:
        raise InputError("--world-seed and --new-worlds: a world per seed takes the seed's number; choose one")
    s = load_scenario_args(args)
    first = seed_list(s.seed, args.seeds).start  # --seed, else the scenario's (0 for the presets)
    check_out(args.out, "--out", folder=True)
    for name in ("table2.json", "table2.md"):
        check_out(Path(args.out) / name, "--out")
    with naming_the_scenario(args):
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

    match = re.fullmatch(r"(\d{1,20})/(\d{1,20})", text, re.ASCII)  # bounded: int() refuses 4300 digits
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
    from ..slam.external import registered_spec

    cmd += ["--filters", ",".join(registered_spec(n) or n for n in names)]  # a user's filter by its absolute path
    for item in settings_items or []:
        cmd += ["--set", item]
    return shlex.join(cmd)


def cmd_stress(args):
    from ..pool import default_jobs
    from ..slam.external import registered_spec
    from ..stress import ASKED, PLAN_FILE, REPORT_FILES, filter_order, make_plan, stress, write_report

    check_out(args.out, "--out", folder=True)
    if args.report_only:
        given = [t.partition("=")[0] for t in args.argv if t.startswith("--")]
        given = list(dict.fromkeys(t for t in given if t not in ("--out", "--quiet", "--report-only")))
        if given:
            raise InputError(f"--report-only reads the folder and runs nothing: drop {', '.join(given)}")
        for name in REPORT_FILES:
            check_out(Path(args.out) / name, "--out")
        report = write_report(args.out, need_cases=True)
        _print_stress(report)
        _note_missing_seeds(args.out, report["seeds"])
        _refuse_no_result(report, args.out)
        return report
    jobs = default_jobs() if args.jobs is None else args.jobs
    check_seeds_and_jobs(args.seeds, jobs)
    shard = _parse_shard(args.shard, args.seeds)
    if args.new_worlds and args.world_seed is not None:
        raise InputError("--world-seed and --new-worlds: a world per case takes the case's seed; choose one")
    names = parse_filters(args.filters)
    settings = parse_filter_settings(args.set, names)
    s = load_scenario_args(args)
    check_periods(names, settings, s.duration_s)
    seeds = seed_list(s.seed, args.seeds)
    for name in (PLAN_FILE, *REPORT_FILES):
        check_out(Path(args.out) / name, "--out")
    check_out(Path(args.out) / ASKED, "--out", folder=True)  # before the plan is written (stress() checks cases/)
    if args.no_noise and not args.new_worlds:
        print("note: --no-noise in one world makes every case the same run; add --new-worlds for other ground",
              file=sys.stderr)
    if args.keep_going and not any(registered_spec(n) for n in names):
        print("note: --keep-going changes nothing here: it is for filters of your own (FILE.py:Class); a built-in "
              "filter's failure in a case is that case's result already", file=sys.stderr)
    plan = make_plan(s, names, settings, args.new_worlds, _reproduce_prefix(args, filter_order(names), args.set))
    # a case that fails to simulate is a result, reported: the errors that stop this are the folder's, named by it
    result = stress(s, plan, seeds, args.out, jobs=jobs, shard=shard, progress=not args.quiet,
                    keep_going=args.keep_going)
    _print_stress(result["report"], result, args.out)
    _refuse_no_result(result["report"], args.out)
    return result


def _refuse_no_result(report, folder) -> None:
    """NoResult (exit status 1) for a report none of whose cases completed."""
    if report is not None and report["cases"] and not report["completed"]:
        raise NoResult(f"no case of the stress test completed: all {report['cases']} failed ("
                       f"{Path(folder) / 'stress.md'} lists why)")


def _note_missing_seeds(folder, seeds, shown: int = 10) -> None:
    """Notes on stderr naming the seeds without a case file: those a run took on (a shard
    that did not finish, or still runs), those of a shard that no run of started while
    other shards of its request did, and those between the cases that no run asked for."""
    from ..stress import asked_seeds

    def listed(missing) -> str:
        more = f" and {len(missing) - shown} more" if len(missing) > shown else ""
        return f"seed{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing[:shown]))}{more}"

    have = set(seeds)
    gaps = [s for s in range(min(have), max(have) + 1) if s not in have] if have else []
    asked = asked_seeds(folder)
    if asked.unread:
        print(f"note: {', '.join(asked.unread)} in {Path(folder) / 'asked'} "
              f"{'is' if len(asked.unread) == 1 else 'are'} not a record of the seeds a run asked for; left out of "
              "the notes below", file=sys.stderr)
    if asked.seeds is None:  # runs of an earlier version kept no record
        if gaps:
            print(f"note: no case of {listed(gaps)} (between {min(have)} and {max(have)}): a shard that did not "
                  "finish, or seeds no run asked for? The report is of the cases there are", file=sys.stderr)
        return
    unfinished = sorted(asked.seeds - have)
    if unfinished:
        print(f"note: no case yet of {listed(unfinished)}, which a run took on: it did not finish, or still runs "
              "(rerunning its command resumes it). The report is of the cases there are", file=sys.stderr)
    unstarted = set()
    for (k, n), ranges, shard_seeds in asked.unstarted:
        missing = [s for s in shard_seeds if s not in have and s not in asked.seeds]
        if missing:
            unstarted.update(missing)
            request = " ".join(f"--seed {a} --seeds {b - a + 1}" for a, b in ranges) if len(ranges) == 1 else (
                "seeds " + ", ".join(f"{a}-{b}" for a, b in ranges))
            print(f"note: no case of {listed(missing)}: shard {k}/{n} of {request}, which other shards of it "
                  f"recorded, has no record of its own: no run of it started (run it with --shard {k}/{n} and "
                  "the other shards' options)", file=sys.stderr)
    never = [s for s in gaps if s not in asked.seeds and s not in unstarted]
    if never:
        print(f"note: no case of {listed(never)} (between {min(have)} and {max(have)}): no run asked for "
              f"{'it' if len(never) == 1 else 'them'}", file=sys.stderr)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _print_stress(report, run=None, folder=None) -> None:
    """The report (if there is one), then what this run did and what is left."""
    from ..stress import to_markdown

    if report is not None:
        print(to_markdown(report))
    if run is not None:
        k, n = run["shard"]
        failed = f" ({run['failed']} failed: the report's Failed cases)" if run.get("failed") else ""
        line = f"ran {_plural(run['ran'], 'case')}{failed}, {run['already_done']} already done"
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
            from ..paths import extra_install_hint

            print(f"no stress.png: the figure needs matplotlib ({extra_install_hint('figures')})")
