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
filters and their settings, new worlds or not, the package, MuJoCo and numpy versions, the
SHA-256 of the checkout's code and of each filter of the user's, and the versions of the
installed packages those import) and every case
carries the plan's id and a hash of its contents: a run with another plan is refused,
and a case of another plan, or one edited, is refused rather than mixed in. The report (``stress.md``, ``stress.json`` and, with
matplotlib, ``stress.png``) is made from every case saved in the folder.
``<folder>/asked/`` records which seeds each run's shard took on, so that a report can
tell a shard that did not finish from one that never started (its request's other shards
have records) and from seeds no run asked for.

A case that fails (the rover leaves the map or the physics goes unstable on a rough world;
the filters' covariance would not fit in memory) is saved as failed, with the message, and
reported; it does not stop the others. Deleting its file makes the next run retry it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import atomic_path, check_writable, write_together
from .config import MAX_SEED, MAX_SEEDS
from .errors import InputError, OutputError, WorkerDied
from .pool import in_workers
from .progress import progress_bar
from .provenance import code_digest, git_commit, numpy_version, read_code_digest
from .sim import mujoco_version
from .stress_report import RUN_ROWS, SPREAD_ROWS, extent, make_report, reproduce_command, spread, to_markdown
from .table2 import FILTER_NAMES, run_seed, world_seed_of
from .terrain import heightmap_digest

PLAN_FILE = "plan.json"
CASES = "cases"
ASKED = "asked"  # one record per run and shard: the seeds it took on
REPORT = ("stress.json", "stress.md")
FIGURE = "stress.png"
REPORT_FILES = REPORT + (FIGURE,)  # every file a report may write
_LATER_SCORES = ("nees_position_mean", "nees_attitude_mean")  # cases of earlier versions lack them: "-"
_COUNTS = ("rejected_readings", "steps", "readings_used")  # of a filter's scores in a case: whole numbers
_DEFINED_FACTS = ("distance_m", "roll_max_deg", "pitch_max_deg", "landmarks_seen")  # never null (odometry_excess is, at 0 m)
_IDENTITY = ("scenario_toml", "filters", "settings", "new_worlds", "version", "mujoco", "filter_sources",
             "heightmap_sha256", "code_sha256", "numpy", "filter_packages")
# not in the identity: where a user's filter was found (another node's checkout may be
# elsewhere), and the git commit (for people: the code's hash tells checkouts apart)
_PLAN_TYPES = {"scenario": (str,), "duration_s": (int, float), "world_seed": (int, type(None)),
               "scenario_toml": (str,), "filters": (list,), "settings": (dict,), "new_worlds": (bool,),
               "version": (str,), "mujoco": (str,), "reproduce": (str, type(None)), "id": (str,), "digest": (str,),
               "filter_sources": (dict,), "filter_specs": (dict,), "heightmap_sha256": (str,),
               "code_sha256": (str,), "numpy": (str,), "commit": (str, type(None)), "filter_packages": (dict,)}
# recorded since the plan has held it; a folder of an earlier version lacks it (its report
# still reads); "filter_sources", "filter_specs" and "filter_packages" are there only with a
# filter of the user's (FILE.py:Class), "heightmap_sha256" only for a scenario with a heightmap file
_LATER_KEYS = ("mujoco", "filter_sources", "filter_specs", "heightmap_sha256", "code_sha256", "numpy", "commit",
               "filter_packages")
_IDENTITY_WORDS = {"scenario_toml": "scenario",
                   "filters": "filters", "settings": "--set settings", "new_worlds": "--new-worlds",
                   "version": "package version",
                   "mujoco": "MuJoCo version", "filter_sources": "your filters' code",
                   "heightmap_sha256": "the heightmap file's contents",
                   "code_sha256": "rover-testbed's code (its .py files but viz/, models/, terrains/)",
                   "numpy": "numpy version",
                   "filter_packages": "the versions of the packages your filters import"}
# identity keys that every new plan holds but folders of earlier versions lack
_RECORDED_SINCE = ("mujoco", "code_sha256", "numpy")
_RELEASE_WORDS = {"mujoco": ("MuJoCo", "another MuJoCo release simulates other trajectories"),
                  "numpy": ("numpy", "another numpy release may draw other noise")}
_CASE_NAME = re.compile(r"seed_(0|[1-9][0-9]*)\.json")  # one name per seed: no leading zeros


def filter_order(filters) -> list[str]:
    """One order for the same filters, so that ``--filters bodyfixed,ekf`` joins ``--filters
    ekf,bodyfixed`` (a case runs each filter alone on its Run) and says so in the same
    words: the built-in ones as listed, then the user's by name."""
    rank = {name: i for i, name in enumerate(FILTER_NAMES)}
    return sorted(filters, key=lambda name: (rank.get(name, len(rank)), name))


def make_plan(scenario, filters=FILTER_NAMES, settings=None, new_worlds: bool = False,
              reproduce: str | None = None) -> dict:
    """What a stress test's cases are of, JSON-able, with its ``id`` (a hash of what
    identifies it: the MuJoCo version too, so that cluster nodes with another MuJoCo do not
    mix their cases in); the filters in one order whatever the order given. ``reproduce``:
    a command that redoes one case once `` --seed N`` (and with new worlds
    `` --world-seed N``) is appended; None: the report gives none."""
    base = dataclasses.replace(scenario, seed=0, world_seed=0 if new_worlds else scenario.world_seed)
    filters = filter_order(filters)
    plan = {
        "scenario": scenario.name,
        "duration_s": scenario.duration_s,
        "world_seed": None if new_worlds else scenario.world_seed,
        "scenario_toml": base.to_toml(),
        "filters": list(filters),
        "settings": settings_not_default(settings),
        "new_worlds": bool(new_worlds),
        "version": __version__,
        "mujoco": mujoco_version(),
        "numpy": numpy_version(),  # its random streams may change between releases (provenance.py)
        "code_sha256": code_digest(),  # the version does not change with every commit
        "commit": git_commit(),
        "reproduce": reproduce,
    }
    digest = heightmap_digest(scenario.terrain.heightmap)
    if digest is not None:  # the scenario text names the file only: an edited one must not mix in
        plan["heightmap_sha256"] = digest
    sources, specs, packages = filter_sources(filters)
    if sources:  # only then: a plan of the built-in filters keeps the id it had before
        plan["filter_sources"], plan["filter_specs"], plan["filter_packages"] = sources, specs, packages
    plan["id"] = plan_id(plan)
    plan["digest"] = _digest({k: v for k, v in plan.items() if k != "digest"})
    return plan


NEES_BEYOND = float(f"{np.finfo(float).max:.6g}")  # a case file's NEES beyond the float range (JSON has no inf)


def _stored_nees(v: float) -> float | None:
    """A step's NEES as a case file keeps it: 6 significant digits; None where the step has
    none (nan); NEES_BEYOND where it is beyond the float range (inf), which averages to inf
    again (outside the bounds, :func:`..table2.mc_nees`)."""
    if np.isnan(v):
        return None
    return NEES_BEYOND if np.isinf(v) else float(f"{v:.6g}")


def settings_not_default(settings) -> dict:
    """``{filter: {key: value}}`` without the values that equal the filter's default (as its
    Settings resolve them): restating a default plans the same cases, and names the same plan
    (the scenario is compared by its resolved values too). A filter left with none is left out."""
    from .slam import filter_class
    from .slam.settings import make_settings

    out = {}
    for name, values in (settings or {}).items():
        if not values:  # None or {}: the defaults
            continue
        cls = filter_class(name).Settings
        default, given = make_settings(cls), make_settings(cls, values)  # a user's Settings has defaults (external.py)
        kept = {k: v for k, v in values.items()
                if not (type(getattr(given, k)) is type(getattr(default, k)) and getattr(given, k) == getattr(default, k))}
        if kept:
            out[name] = kept
    return out


def filter_sources(filters) -> tuple[dict, dict, dict]:
    """For the user's ``filters`` (registered from ``FILE.py:Class``): ``{name: {"class",
    "sha256"}}``, its class and its source file's hash; ``{name: spec}``, where it was
    loaded from; and ``{name: {distribution: version}}``, the installed packages its code
    imports. The plan's identity holds the first and the last, so that an edited filter, or
    one on another scipy, does not mix its cases with the old one's while the same code
    elsewhere (another node's checkout) joins; the spec tells a worker where to load it
    from. The hash covers the modules beside the file that it uses (slam/user_code.py), not
    packages or modules elsewhere: those count by their versions."""
    from .slam.external import registered_class

    adapters = {n: registered_class(n) for n in filters if registered_class(n) is not None}
    return ({n: {"class": a.user_class.__name__, "sha256": a.sha256} for n, a in adapters.items()},
            {n: a.spec for n, a in adapters.items()}, {n: dict(a.packages) for n, a in adapters.items()})


def plan_id(plan: dict) -> str:
    """A hash of what identifies a plan (its scenario, filters, settings, worlds, versions):
    two runs with the same id make the same cases. A heightmap file counts by its contents
    (``heightmap_sha256``), not its path: another node's copy elsewhere joins."""
    return _digest(_identity(plan))


def _identity(plan: dict, path_in: bool | None = None) -> dict:
    """What :func:`plan_id` hashes: the plan's identity keys, a heightmap's path left out
    (``path_in`` None: as plans that hold the code's hash do; earlier ones hashed it)."""
    identity = {k: plan[k] for k in _IDENTITY if k in plan or k not in _LATER_KEYS}
    path_in = "code_sha256" not in identity if path_in is None else path_in
    if "heightmap_sha256" in identity and not path_in:
        identity["scenario_toml"] = _without_heightmap_path(identity["scenario_toml"])
    return identity


def _known_id(plan: dict) -> bool:
    """Whether the plan's ``id`` is its identity's by either rule (a heightmap's path in it
    or not: some plans that hold the code's hash were made before the path left)."""
    return plan["id"] in (plan_id(plan), _digest(_identity(plan, path_in=True)))


def _without_heightmap_path(scenario_toml: str):
    """A scenario's TOML text as a table whose ``terrain.heightmap`` says only that there
    is a file (its contents count by their SHA-256), or the text itself if it does not
    parse (then it cannot be a plan's)."""
    import tomllib

    try:
        table = tomllib.loads(scenario_toml)
    except (tomllib.TOMLDecodeError, RecursionError):
        return scenario_toml
    if table.get("terrain", {}).get("heightmap"):
        table["terrain"]["heightmap"] = "(a file, by its SHA-256)"
    return json.loads(json.dumps(table, default=str))  # TOML dates as text: the digest is of JSON


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, allow_nan=False).encode()).hexdigest()[:16]


def case_path(folder, seed: int) -> Path:
    return Path(folder) / CASES / f"seed_{seed}.json"


def _seed_ranges(seeds) -> list[list[int]]:
    """``seeds`` as inclusive ``[first, last]`` runs: ``[0, 1, 2, 5]`` -> ``[[0, 2], [5, 5]]``."""
    ranges: list[list[int]] = []
    for seed in seeds:
        if ranges and seed == ranges[-1][1] + 1:
            ranges[-1][1] = seed
        else:
            ranges.append([seed, seed])
    return ranges


def record_asked(folder, seeds, shard: tuple[int, int]) -> None:
    """Record in ``<folder>/asked/`` that a run takes on shard ``(k, n)`` of ``seeds`` (the
    same record for the same request: a rerun or a resume adds none)."""
    record = {"seeds": _seed_ranges(seeds), "shard": list(shard)}
    with atomic_path(Path(folder) / ASKED / f"{_digest(record)}.json") as tmp:
        tmp.write_text(json.dumps(record) + "\n", encoding="utf-8")


@dataclasses.dataclass(frozen=True)
class AskedSeeds:
    """What ``<folder>/asked/`` says: ``seeds``, those some run of the folder took on
    (``None`` for a folder whose runs kept no records, an earlier version's); ``unread``,
    the records that could not be read; ``unstarted``, ``((k, n), seed ranges, its seeds)``
    for each shard k of n of a request whose other shards have a record and it none (no
    run of it started)."""

    seeds: set[int] | None
    unread: list[str]
    unstarted: list[tuple[tuple[int, int], list[list[int]], list[int]]]


def asked_seeds(folder) -> AskedSeeds:
    """Read the records of ``<folder>/asked/`` (see :class:`AskedSeeds`)."""
    records = sorted((Path(folder) / ASKED).glob("[!.]*.json"))  # not a writer's temporary .name.json.XXXX.json
    if not records:
        return AskedSeeds(None, [], [])
    asked: set[int] = set()
    unread = []
    shards_of: dict[tuple, set[int]] = {}  # (seed ranges, n) -> the k with a record
    seeds_of: dict[tuple, list[int]] = {}  # seed ranges -> the seeds
    for path in records:
        try:
            record = _strict_json(path.read_text(encoding="utf-8"))
            k, n = (int(v) for v in record["shard"])
            ranges = tuple((a, b) for a, b in record["seeds"])
            if not 0 <= k < n:
                raise ValueError(f"shard {k}/{n}")
            if not ranges or not all(type(a) is int and type(b) is int and 0 <= a <= b <= MAX_SEED
                                     for a, b in ranges) or sum(b - a + 1 for a, b in ranges) > MAX_SEEDS:
                raise ValueError("seeds: not the ranges a run writes")
        except (OSError, ValueError, TypeError, KeyError, RecursionError):
            unread.append(path.name)
            continue
        seeds = seeds_of.setdefault(ranges, [s for a, b in ranges for s in range(a, b + 1)])
        asked.update(seeds[k::n])
        shards_of.setdefault((ranges, n), set()).add(k)
    unstarted = []
    for (ranges, n), started in sorted(shards_of.items()):
        seeds = seeds_of[ranges]
        unstarted += [((k, n), [list(r) for r in ranges], seeds[k::n]) for k in range(n)
                      if k not in started and seeds[k::n]]
    return AskedSeeds(asked, unread, unstarted)


def run_case(scenario, seed: int, filters=FILTER_NAMES, settings=None, new_worlds: bool = False,
             specs=(), heightmap_sha256: str | None = None, keep_going: bool = False,
             code_sha256: str | None = None) -> dict:
    """One case: the Run's facts (:func:`~.metrics.run_facts`), each filter's scores
    (:func:`~.metrics.summarize`) and its per-step pose NEES (6 significant digits, None
    where undefined); or ``failed`` with the message of what stopped it. ``specs``: the
    user's filters to load first, ``(spec, sha256)`` each (a spawned worker has not loaded
    them; a file that changed since the plan was made stops the run). A user's filter that
    raises stops it too, named with the case (with ``keep_going``, the case is ``failed``
    with its message instead), and so does a heightmap file whose SHA-256 is no longer
    ``heightmap_sha256`` (the plan's), or a checkout whose code is not ``code_sha256``'s
    (edited since the run started: its files are read again for every case)."""
    from .errors import UserFilterFailed
    from .slam import use_filter

    for spec, sha256 in specs:
        use_filter(spec, sha256)
    if heightmap_sha256 is not None and heightmap_digest(scenario.terrain.heightmap) != heightmap_sha256:
        raise InputError(f"terrain.heightmap '{scenario.terrain.heightmap}' changed since this stress test started "
                         f"(its plan holds SHA-256 {heightmap_sha256[:12]}...); put the old file back to finish it, "
                         "or use another folder")
    if code_sha256 is not None and read_code_digest() != code_sha256:  # read now: models/ are read per case
        raise InputError("rover-testbed's code (its .py files but viz/, models/, terrains/) changed since this "
                         "stress test started; check out the code it was made with to finish it, or use another "
                         "folder")
    world = world_seed_of(seed, scenario.world_seed, new_worlds)
    case = {"seed": int(seed), "world_seed": int(world)}
    try:
        result = run_seed(dataclasses.replace(scenario, world_seed=world), seed, filters, settings)
    except InputError as exc:  # this world or this noise: the rover left the map, the physics blew up, no memory
        case["failed"] = str(exc)
        return case
    except UserFilterFailed as exc:  # the user's code: not a result of this world, unless asked to go on
        if keep_going:
            case["failed"] = exc.message
            return case
        raise UserFilterFailed(f"{exc.message} (in the case of seed {seed}, world seed {world})", exc.trace) from None
    case["run"] = result["run"]
    case["filters"] = result["filters"]
    case["nees"] = {name: [_stored_nees(v) for v in series] for name, series in result["nees"].items()}
    return case


def _run_case_unless_done(args) -> dict | None:
    """:func:`run_case`, or None if its file appeared meanwhile (another process ran it)."""
    path, *case_args = args
    return None if Path(path).is_file() else run_case(*case_args)


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"{name} is not a number")

    try:
        return json.loads(text, parse_constant=refuse)
    except RecursionError:  # nested too deeply to read: not a file of ours
        raise ValueError("nested too deeply") from None


def claim_folder(folder, plan: dict) -> None:
    """Make ``plan.json`` in ``folder`` (exclusively: of two processes starting together,
    one writes it), or check that the one there is the same plan. Raises InputError
    naming what differs."""
    path = Path(folder) / PLAN_FILE
    check_writable(folder, "the stress folder", folder=True)
    if not path.exists() and not path.is_symlink():
        _refuse_cases_without_a_plan(folder)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(plan, indent=2, allow_nan=False)
        fd, tmp = tempfile.mkstemp(prefix=f".{PLAN_FILE}.", dir=path.parent)
        try:
            try:
                with os.fdopen(fd, "w") as f:
                    f.write(text)
            except OSError as exc:  # a full disk: say which file
                raise OutputError(f"cannot write '{path}': {exc.strerror or exc}") from None
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # as a file the user made
            try:
                os.link(tmp, path)  # atomic, and fails if another process got there first
            except FileExistsError:
                pass
            except OSError:  # a file system without hard links: exclusive, if not atomic
                try:
                    with open(path, "x") as f:
                        f.write(text)
                except FileExistsError:
                    pass
        finally:
            os.unlink(tmp)
    theirs = _read_plan_written(folder)
    if theirs["id"] != plan["id"]:
        a, b = _identity(theirs, path_in=False), _identity(plan, path_in=False)  # a heightmap by its contents
        keys = [k for k in _IDENTITY if (k in a) != (k in b) or a.get(k) != b.get(k)]
        differ = [_IDENTITY_WORDS[k] + (_what_differs(a[k], b[k], k) if k in a and k in b
                                        else f" (there: {_recorded(theirs, k)}, here: {_recorded(plan, k)})")
                  for k in keys]
        older = [k for k in keys if k not in theirs and k in _RECORDED_SINCE]
        releases = [k for k in ("mujoco", "numpy") if k in keys]
        if not keys:  # the same plan, its id by an earlier rule (a heightmap's path in it)
            raise InputError(f"'{folder}' holds a stress test made by an earlier version, whose plan ids were made "
                             f"another way, so it takes no new cases (`rover-testbed stress --report-only --out "
                             f"{folder}` still reports them); use another folder")
        if older:
            fix = (f"it was made before plans recorded {' and '.join(_IDENTITY_WORDS[k] for k in older)}, so it takes "
                   f"no new cases (`rover-testbed stress --report-only --out {folder}` still reports them); use "
                   "another folder")
        elif releases:
            fix = (f"{' and '.join(_RELEASE_WORDS[k][1] for k in releases)} from the same seeds, so its cases would not "
                   f"match: use another folder, or "
                   f"{'the options it was made with in ' if len(keys) > len(releases) else ''}a venv with "
                   + " and ".join(f"{_RELEASE_WORDS[k][0]} {theirs[k]}" for k in releases))
        else:
            fix = "use another folder, or the options it was made with"
            if "filter_sources" in keys:
                fix += " and your filters' code as it was"
            if "heightmap_sha256" in keys:
                fix += " and the heightmap as it was"
            if "code_sha256" in keys:
                fix += (" and rover-testbed's code as it was" + (f" (commit {theirs['commit']})" if theirs.get("commit")
                                                                else ""))
            there, here = _package_versions(theirs), _package_versions(plan)
            wanted = [f"{d} {v}" for d, v in sorted(there.items()) if here.get(d) != v]
            if wanted:
                fix += " and a venv with " + ", ".join(wanted)
            if keys == ["filter_packages"]:  # nothing an option changes: the packages only
                fix = fix.replace("use another folder, or the options it was made with and ", "use another folder, or ")
        raise InputError(f"'{folder}' holds a stress test of another plan: {'; '.join(differ)}; {fix}")


def _read_plan_written(folder, wait_s: float = 2.0) -> dict:
    """:func:`read_plan`, waiting up to ``wait_s`` for a plan that another process is still
    writing (where the file system has no hard links, it is made empty, then written)."""
    import time

    deadline = time.monotonic() + wait_s
    while True:
        try:
            return read_plan(folder)
        except InputError as exc:
            if "(not valid JSON)" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _refuse_cases_without_a_plan(folder) -> None:
    """InputError if ``folder`` holds cases but no plan (deleted, or left behind by a copy):
    a new plan would take the folder from them, and every later run be refused."""
    saved = sum(1 for p in (Path(folder) / CASES).glob("seed_*.json")) if (Path(folder) / CASES).is_dir() else 0
    if saved:
        copy = Path(folder) / REPORT[0]
        where = (f"{copy} holds a copy of it under \"plan\": save that object as {Path(folder) / PLAN_FILE}"
                 if copy.is_file() else "restore it from where the folder was copied")
        raise InputError(f"'{folder}' holds {saved} case file{'s' if saved != 1 else ''} in {CASES}/ but no {PLAN_FILE}, "
                         f"which says what they are cases of; put it back ({where}), or use another folder")


def _recorded(plan: dict, key: str) -> str:
    """A plan's value of ``key`` as JSON, or what its absence means."""
    if key == "filter_sources":  # the filters, not their hashes
        return ", ".join(plan[key]) if key in plan else "none"
    if key in plan:
        return f"SHA-256 {plan[key][:12]}..." if key.endswith("_sha256") else json.dumps(plan[key])
    return "not recorded"


def _package_versions(plan: dict) -> dict:
    """``{distribution: version}`` that a plan's filters of the user's import (all of them)."""
    return {d: v for versions in plan.get("filter_packages", {}).values() for d, v in versions.items()}


def _what_differs(theirs, ours, key: str = "", shown: int = 3) -> str:
    """`` (there: ..., here: ...)`` for two plan values; for two scenarios, the settings
    that differ (up to ``shown``), e.g. ``duration_s 30.0 there, 31.0 here``."""
    if key == "filter_sources":  # which of the user's filters differ, not their hashes
        changed = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        return f" (changed: {', '.join(changed)})"
    if key == "filter_packages":  # the packages whose versions differ, of all filters
        there, here = _package_versions({key: theirs}), _package_versions({key: ours})
        changed = [f"{d} {there.get(d, 'absent')} there, {here.get(d, 'absent')} here"
                   for d in sorted(set(there) | set(here)) if there.get(d) != here.get(d)]
        return f" ({'; '.join(changed[:shown]) or 'the same versions, for other filters'})"
    if key in ("heightmap_sha256", "code_sha256"):
        return f" (SHA-256 there {theirs[:12]}..., here {ours[:12]}...)"
    if key != "scenario_toml" and not (isinstance(theirs, str) and isinstance(ours, str) and "\n" in theirs + ours):
        return f" (there: {json.dumps(theirs)}, here: {json.dumps(ours)})"
    import tomllib

    def flat(text, prefix=""):
        try:
            table = tomllib.loads(text) if isinstance(text, str) else text
        except (tomllib.TOMLDecodeError, RecursionError):
            return {}
        out = {}
        for key, value in table.items():
            if isinstance(value, dict):
                out.update(flat(value, f"{prefix}{key}."))
            else:
                out[f"{prefix}{key}"] = value
        return out

    a, b = flat(theirs), flat(ours)
    keys = [k for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k)]
    if not keys:
        return ""
    items = [f"{k} {json.dumps(a.get(k))} there, {json.dumps(b.get(k))} here" for k in keys[:shown]]
    return f" ({'; '.join(items)}{f'; {len(keys) - shown} more' if len(keys) > shown else ''})"


def read_plan(folder) -> dict:
    """The plan in ``folder``, checked (its fields, their types, its id)."""
    path = Path(folder) / PLAN_FILE
    if path.is_symlink() and not path.exists():
        raise InputError(f"'{path}' is a broken link; delete it")
    if path.exists() and not path.is_file():
        raise InputError(f"'{path}' is not a stress test's plan (not a file); move it out of the way")
    if not path.exists():
        _refuse_cases_without_a_plan(folder)
        raise InputError(f"'{folder}' holds no stress test (no {PLAN_FILE}); run `rover-testbed stress --out {folder}`")
    try:
        plan = _strict_json(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError, OSError):
        plan, why = None, "not valid JSON"
    else:
        why = _plan_fault(plan)
    if why:
        fix = "" if why.startswith("edited") else "; use another folder"
        raise InputError(f"'{path}' is not a stress test's plan ({why}){fix}")
    return plan


def _plan_fault(plan) -> str | None:
    if not isinstance(plan, dict):
        return "not a JSON object"
    for key, types in _PLAN_TYPES.items():
        if key not in plan and key in _LATER_KEYS:
            continue
        if key not in plan:
            return f"no '{key}'"
        if not isinstance(plan[key], types) or (bool in types) != isinstance(plan[key], bool):
            return f"'{key}' is a {type(plan[key]).__name__}"
    if not plan["filters"] or not all(isinstance(f, str) for f in plan["filters"]):
        return "'filters' is not a list of filter names"
    sources, specs = plan.get("filter_sources", {}), plan.get("filter_specs", {})
    if not all(isinstance(v, dict) and set(v) == {"class", "sha256"} and all(isinstance(x, str) for x in v.values())
               for v in sources.values()) or not set(sources) <= set(plan["filters"]):
        return "'filter_sources' is not a table of the plan's filters' class and sha256"
    if set(specs) != set(sources) or not all(isinstance(v, str) for v in specs.values()):
        return "'filter_specs' does not name a file or module for each of 'filter_sources'"
    packages = plan.get("filter_packages", {})
    if not set(packages) <= set(sources) or not all(isinstance(v, dict) and all(
            isinstance(d, str) and isinstance(version, str) for d, version in v.items()) for v in packages.values()):
        return "'filter_packages' is not a table of package versions for the plan's filters of yours"
    if not _known_id(plan) or plan["digest"] != _digest({k: v for k, v in plan.items() if k != "digest"}):
        return "edited: its id does not match its contents; restore it, or delete it and rerun with the options it was made with"
    return None


def read_cases(folder, plan: dict) -> list[dict]:
    """Every case of ``plan`` saved in ``folder``, in seed order. Raises InputError on a
    file there that is not one (another plan's case, a file renamed, a broken one)."""
    cases = []
    for path in (Path(folder) / CASES).glob("seed_*.json"):
        name = _CASE_NAME.fullmatch(path.name)
        try:
            case = _strict_json(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError):
            case, why = None, "not valid JSON"
        except OSError as exc:  # a folder, a broken link, unreadable
            case, why = None, f"cannot be read: {exc.strerror or exc}"
        else:
            why = "not named seed_<seed>.json" if name is None else _case_fault(case, int(name.group(1)), plan)
        if why:
            raise InputError(f"'{path}' is not a case of this stress test ({why}); delete it or move it out, and "
                             "rerun to redo that case")
        cases.append(case)
    return sorted(cases, key=lambda c: c["seed"])


def _case_fault(case, seed: int, plan: dict) -> str | None:
    def an_int(v):
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    if not isinstance(case, dict):
        return "not a JSON object"
    if case.get("plan") != plan["id"]:
        return f"a case of another plan ({case.get('plan')!r}, this plan is {plan['id']!r})"
    if case.get("seed") != seed or not an_int(case.get("seed")):
        return "its seed is not the one of its name"
    if case.get("world_seed") != world_seed_of(seed, plan["world_seed"], plan["new_worlds"]) or not an_int(case["world_seed"]):
        return "its world seed is not the plan's"
    if "failed" in case:
        return _digest_fault(case) if isinstance(case["failed"], str) else "'failed' is not a message"
    names = plan["filters"]
    facts = case.get("run")
    if not isinstance(facts, dict) or not all(f in facts and _number(facts[f]) for f, _, _ in RUN_ROWS):
        return "no facts of its run"
    if not all(facts[f] is not None for f in _DEFINED_FACTS) or not an_int(facts["landmarks_seen"]):
        return f"its run's facts {', '.join(_DEFINED_FACTS)} are not all numbers (landmarks_seen a count)"
    for part in ("filters", "nees"):
        value = case.get(part)
        if not isinstance(value, dict) or sorted(value) != sorted(names):
            return f"its '{part}' are not those of the filters {', '.join(names)}"
    for n in names:
        why = _scores_fault(case["filters"][n], case["nees"][n])
        if why:
            return f"{n}: {why}"
    return _digest_fault(case)


def _case_digest(case: dict) -> str:
    """The hash of a case's contents (its ``digest`` left out) as JSON reads them back: a
    user's setting may be a table with keys that are not strings, which JSON makes strings."""
    return _digest(json.loads(json.dumps({k: v for k, v in case.items() if k != "digest"}, allow_nan=False)))


def _digest_fault(case: dict) -> str | None:
    """Why a case's ``digest`` shows it edited, or None (a case of an earlier version has none)."""
    if "digest" in case and case["digest"] != _case_digest(case):
        return "edited: its digest does not match its contents"
    return None


def _number(v) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v))


def _scores_fault(scores, nees) -> str | None:
    """Why a case's scores of one filter and its NEES series cannot be reported, or None."""
    if not isinstance(scores, dict) or not isinstance(nees, list):
        return "its scores or NEES are not an object and a list"
    for field in ("position_error_max_m", "attitude_error_max_deg"):
        v = scores.get(field)
        if not (isinstance(v, list) and len(v) == 3 and all(_number(x) for x in v)):
            return f"'{field}' is not three numbers"
    for field, _ in SPREAD_ROWS:  # there, and a number, or null where the run left it undefined
        if field != "attitude_error_max_deg" and not (_number(scores.get(field)) and (
                field in scores or field in _LATER_SCORES)):
            return f"'{field}' is not a number"
    for field in _COUNTS:
        v = scores.get(field)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            return f"'{field}' is not a count"
    if not isinstance(scores.get("diverged"), bool) or not isinstance(scores.get("message"), str):
        return "'diverged' or 'message' is malformed"
    if not all(_number(v) for v in nees):
        return "its NEES series holds something other than numbers"
    return None


def stress(scenario, plan: dict, seeds, folder, jobs: int = 1, shard: tuple[int, int] = (0, 1),
           progress: bool = True, keep_going: bool = False) -> dict:
    """Run this shard's cases that ``folder`` does not hold yet, saving each as it
    finishes, and write the report (:func:`write_report`) once the folder holds every
    case of ``seeds``, or after a run of every case (``shard`` ``(0, 1)``).

    ``seeds``: an iterable of ints, the cases; ``shard``: ``(k, n)``, this run takes the
    seeds at positions k, k + n, ... Returns ``{"report": the report or None, "ran",
    "failed" (of those it ran), "already_done", "shard", "planned", "planned_done",
    "folder_cases"}``."""
    seeds, (k, n) = list(seeds), shard
    cases = Path(folder) / CASES
    if cases.is_symlink() and not cases.exists():
        raise InputError(f"'{cases}' is a broken link; delete it, or point it at a folder")
    check_writable(cases, "the stress folder", folder=True)
    claim_folder(folder, plan)
    read_cases(folder, plan)  # a broken case stops the run now, not after the work
    record_asked(folder, seeds, shard)
    mine = seeds[k::n]
    todo = [s for s in mine if not case_path(folder, s).is_file()]
    bar = progress_bar(progress, len(mine), "stress", "case", initial=len(mine) - len(todo), log_lines=True)
    specs = [(plan["filter_specs"][n], v["sha256"]) for n, v in plan.get("filter_sources", {}).items()]
    work = [(case_path(folder, s), scenario, s, plan["filters"], plan["settings"], plan["new_worlds"], specs,
             plan.get("heightmap_sha256"), keep_going, plan.get("code_sha256")) for s in todo]
    tally = {"ran": 0, "failed": 0}  # of the cases this run saved
    try:
        # a user's filter runs in a worker even with one job: code that ends its process
        # (os._exit, a crash in a C extension) is then a worker's death, said so, not a silent exit 0
        if (jobs > 1 and len(work) > 1) or (specs and work):
            _run_in_workers(folder, plan, work, jobs, bar, keep_going, tally)
        else:
            for args in work:
                _save_case(folder, _run_case_unless_done(args), plan, bar, tally)
    finally:  # closed before any error is printed, so the error gets its own line
        if bar is not None:
            bar.close()
    planned_done = sum(case_path(folder, s).is_file() for s in seeds)
    # the folder's plan, not this process's: the report is the same whichever shard writes it
    report = write_report(folder) if n == 1 or planned_done == len(seeds) else None
    return {"report": report, "ran": tally["ran"], "failed": tally["failed"], "already_done": len(mine) - len(todo), "shard": [k, n],
            "planned": len(seeds), "planned_done": planned_done,
            "folder_cases": len(list((Path(folder) / CASES).glob("seed_*.json")))}


MAX_DEATHS_IN_A_ROW = 3  # --keep-going fails a case whose worker dies, but not every case of a run


def _run_in_workers(folder, plan: dict, work: list, jobs: int, bar, keep_going: bool, tally: dict) -> None:
    """Run ``work`` (``_run_case_unless_done``'s arguments) in ``jobs`` worker processes,
    saving each case (counted in ``tally``, :func:`_save_case`). With ``keep_going``, a worker that dies on a
    case it is known to hold (one worker: the case in hand) fails that case (its file says
    how it died, and deleting it retries it) and the rest go on in a new worker; otherwise,
    and with more workers, WorkerDied stops the run."""
    left, deaths = list(work), 0
    while left:
        try:
            for case in in_workers(_run_case_unless_done, left, min(jobs, len(left)), ordered=False, resumes=True,
                                   describe=lambda w: f"the case of seed {w[2]}"):
                _save_case(folder, case, plan, bar, tally)
                deaths = 0
            return
        except WorkerDied as exc:
            if not (keep_going and exc.in_hand is not None):
                raise
            deaths += 1
            if deaths >= MAX_DEATHS_IN_A_ROW:  # not the cases' doing, most likely: a memory limit, say
                raise WorkerDied(f"{exc} ({deaths} cases in a row lost their worker: a cause other than a case's "
                                 "code? Their files say so: delete them to retry them)") from None
            path, scenario, seed = exc.in_hand[:3]
            if not Path(path).is_file():  # another process may have finished it meanwhile: its result stays
                world = world_seed_of(seed, scenario.world_seed, plan["new_worlds"])
                _save_case(folder, {"seed": int(seed), "world_seed": int(world),
                                    "failed": f"its worker process died ({exc.how or 'saying nothing'})"},
                           plan, bar, tally)
            left = [w for w in left if w is not exc.in_hand and not Path(w[0]).is_file()]


def _save_case(folder, case: dict | None, plan: dict, bar, tally: dict) -> None:
    """Save ``case`` (None: another process did) and count it in ``tally`` (``ran``, and
    ``failed`` for a failed one)."""
    if bar is not None:
        bar.update(1)
    if case is None:
        return
    case["plan"] = plan["id"]
    case["digest"] = _case_digest(case)
    with atomic_path(case_path(folder, case["seed"])) as tmp:
        tmp.write_text(json.dumps(case, allow_nan=False))
    tally["ran"] += 1
    tally["failed"] += "failed" in case


def write_report(folder, plan: dict | None = None, need_cases: bool = False) -> dict:
    """Write ``stress.json``, ``stress.md`` and (with matplotlib) ``stress.png`` into
    ``folder`` from every case of ``plan`` (by default the folder's) saved there, as one
    set; an older figure goes when none is drawn. ``need_cases``: refuse a folder without
    a case (``--report-only``: a report of nothing would replace a good one). Returns the
    report, with ``"files"``: the paths written."""
    folder = Path(folder)
    plan = read_plan(folder) if plan is None else plan
    cases = read_cases(folder, plan)
    if need_cases and not cases:
        raise InputError(f"'{folder / CASES}' holds no case of this stress test, so there is nothing to report; "
                         f"run `rover-testbed stress --out {folder}` with the plan's options first")
    report = make_report(plan, cases)
    from .viz.stress_figure import stress_figure_png

    text, markdown = json.dumps(report, indent=2, allow_nan=False), to_markdown(report)
    png = stress_figure_png(report)  # all made before any is written, and written as one set
    files = [(folder / REPORT[0], text.encode()), (folder / REPORT[1], markdown.encode())]
    files += [(folder / FIGURE, png)] if png is not None else []
    write_together(files)
    if png is None:
        (folder / FIGURE).unlink(missing_ok=True)  # a figure of other cases must not stay beside this report
    report["files"] = [str(path) for path, _ in files]
    return report


__all__ = ["make_plan", "plan_id", "run_case", "stress", "write_report", "make_report", "to_markdown", "read_cases",
           "read_plan", "claim_folder", "filter_order", "case_path", "spread", "extent", "reproduce_command"]
