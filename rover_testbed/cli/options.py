"""What several commands share: the scenario options, the output-path and filter-name
checks that run before any work, and the checks of seed and job counts."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from ..atomic import check_writable
from ..config import MAX_SEEDS
from ..errors import InputError, OutputError
from ..paths import resolved


def use_terrain_preset(s, preset: str) -> None:
    """Put terrain preset ``preset`` in scenario ``s`` in place of its terrain: its own
    heightmap goes (with the keys that describe it), and of its ``terrain.params`` those
    the new preset takes stay."""
    import dataclasses

    from ..config import HEIGHTMAP_KEYS, TerrainConfig
    from ..terrain import params_for

    default = TerrainConfig()
    s.terrain = dataclasses.replace(s.terrain, preset=preset, heightmap="",
                                    params=params_for(preset, s.terrain.params),
                                    **{key: getattr(default, key) for key in HEIGHTMAP_KEYS})


def load_scenario_args(args):
    from ..config import load_scenario

    s = load_scenario(args.scenario)
    if getattr(args, "terrain", None) is not None:
        use_terrain_preset(s, args.terrain)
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
    return validated(s, args)


def validated(s, args):
    """``s`` validated, where a scenario option (``args``) made it wrong: that option named
    as typed (``--duration: ...``)."""
    from ..config import validate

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
def naming_the_scenario(args):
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


def check_out(path, option: str, suffix: str | tuple | None = None, folder: bool = False) -> None:
    """Fail now, before any work, on an output ``path`` that is wrong or cannot be written
    (None: the option was not given). ``suffix``: the extension it must have (or one of
    several), so that a slip of the keyboard cannot overwrite a file of another kind."""
    if path is None:
        return
    if not str(path).strip():  # Path("") would be the working folder
        raise InputError(f"{option}: the path is empty; give a {'folder' if folder else 'file'} name")
    if not folder and str(path).endswith(("/", os.sep)):  # Path() drops the slash: it would write the file
        raise InputError(f"{option}: '{path}' ends in a slash, which names a folder; give a file path")
    suffixes = (suffix,) if isinstance(suffix, str) else suffix
    if suffixes and Path(path).suffix not in suffixes:
        raise InputError(f"{option}: '{path}' must end in {' or '.join(suffixes)}")
    check_writable(path, option, folder)


def check_distinct(inputs, outputs) -> None:
    """Fail if an output path names an input or another output (it would destroy it).
    ``inputs``, ``outputs``: (path or None, option) pairs."""
    seen = {resolved(path): what for path, what in inputs if path is not None}
    for path, option in outputs:
        if path is None:
            continue
        key = resolved(path)
        if key in seen:
            raise InputError(f"{option}: '{path}' is also {seen[key]}; give another file name")
        seen[key] = option


def scenario_inputs(args, s) -> list:
    """The files scenario ``s`` was read from, for :func:`check_distinct`: the scenario
    file (a preset's too), and its heightmap or terrain preset file."""
    from ..config import scenario_presets
    from ..terrain import terrain_presets

    scenario = scenario_presets().get(args.scenario, args.scenario)
    terrain = s.terrain.heightmap or terrain_presets().get(s.terrain.preset)
    return [(scenario, "the scenario file"), (terrain, "the scenario's terrain file")]


def parse_filters(text: str, option: str = "--filters") -> list[str]:
    """Filter names from ``text``, comma-separated: built-in names, or a user's filter as
    ``FILE.py:Class`` / ``module:Class`` (loaded now; its name in the list)."""
    from ..slam import CHOOSE, use_filter
    from ..slam.external import registered_spec

    names = [n.strip() for n in text.split(",")]
    if "" in names:  # a name typed over, or a stray comma
        raise InputError(f"{option}: an empty filter name in '{text}'; {CHOOSE} (comma-separated)")
    given: dict[str, tuple[str, str]] = {}  # name -> (as typed, the class it is)
    counts: dict[str, int] = {}
    for n in names:
        try:
            name = use_filter(n)
        except InputError as exc:
            raise InputError(f"{option}: {exc}") from None
        which = registered_spec(name) or name
        counts[name] = counts.get(name, 0) + 1
        first, known = given.setdefault(name, (n, which))
        if known != which:
            raise InputError(f"{option}: '{first}' and '{n}' are both filters named '{name}'; name one class "
                             "one way (FILE.py:Class or module:Class), or set one class's 'name' to another")
    twice = sorted(name for name in given if counts[name] > 1)
    if twice:  # a filter named twice runs once
        print(f"note: {option} names {', '.join(twice)} more than once; each filter runs once", file=sys.stderr)
    return list(given)


MAX_SET_NESTING = 32  # lists within lists in a --set value: far more than a setting needs


def _nesting(value) -> int:
    """How deeply lists and objects nest in a JSON value (0 for a number), without recursion."""
    deepest, todo = 0, [(value, 0)]
    while todo:
        v, depth = todo.pop()
        if isinstance(v, (list, dict)):
            deepest = max(deepest, depth + 1)
            todo += [(x, depth + 1) for x in (v.values() if isinstance(v, dict) else v)]
    return deepest


def parse_filter_settings(items, names, option: str = "--filters") -> dict:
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
            if _nesting(value) > MAX_SET_NESTING:  # deep enough to overflow what copies or prints it
                raise RecursionError
        except RecursionError:
            raise InputError(f"--set {key}=...: the value is nested too deeply; give a number, a string or a "
                             "short list") from None
        except json.JSONDecodeError:
            try:  # numbers JSON does not spell: .2, 1., +0.1
                value = float(text)
            except ValueError:
                raise InputError(f"--set {item}: '{text}' is not a value: give a number, true or false, none, or a "
                                 f"string in JSON quotes ('\"{text}\"')") from None
        given = out.setdefault(flt, {})
        if name in given and json.dumps(given[name]) != json.dumps(value):  # true is not 1
            raise InputError(f"--set {key}: given twice, as {given[name]!r} and {value!r}; give it once")
        given[name] = value
    from ..slam import filter_class
    from ..slam.settings import make_settings

    for flt, values in out.items():  # now, before anything is simulated or written
        try:
            make_settings(filter_class(flt).Settings, values)
        except InputError as exc:
            raise InputError(f"--set {flt}: {exc}") from None
    return out


def check_periods(names, settings, duration: float) -> None:
    """Fail if a filter's period leaves no filter step in ``duration`` s."""
    from ..slam import filter_class
    from ..slam.runner import period_too_long
    from ..slam.settings import make_settings

    for name in names:
        period = make_settings(filter_class(name).Settings, settings.get(name)).period
        if period > duration:
            raise InputError(f"--set {name}: {period_too_long(period, duration)}")


MAX_JOBS = 256  # worker processes, one machine's worth


MAX_TIMING_RUNS = 100  # the best of 3 already steadies a time on a busy machine


def check_seeds_and_jobs(seeds: int, jobs: int) -> None:
    if not 1 <= seeds <= MAX_SEEDS:
        raise InputError(f"--seeds: must be 1 to {MAX_SEEDS}, got {seeds}")
    if not 1 <= jobs <= MAX_JOBS:
        raise InputError(f"--jobs: must be 1 to {MAX_JOBS}, got {jobs}")


def seed_list(first: int, count: int) -> range:
    """Seeds ``first`` .. ``first + count - 1``; InputError past the largest seed."""
    from ..config import MAX_SEED

    if first + count - 1 > MAX_SEED:
        raise InputError(f"--seed: seeds {first}..{first + count - 1} go beyond 2^63 - 1; start lower")
    return range(first, first + count)


def check_connect(url) -> None:
    if url is not None and not url.strip():
        raise InputError("--connect: the URL is empty; give the viewer's, e.g. rerun+http://127.0.0.1:9876/proxy")
