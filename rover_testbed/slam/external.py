"""Your own filter, run and scored by the testbed like the three built-in ones.

Name it to any command that takes filters as ``FILE.py:Class`` or ``package.module:Class``
(``rover-testbed slam RUN --filter my_filter.py:MyFilter``, ``run --filters
ekf,my_filter.py:MyFilter``, ``stress --filters ...``). The class needs::

    class MyFilter:
        name = "mine"          # optional: its name in tables, reports, --set and recordings
                               # (default: the class name in lower case)
        Settings = MySettings  # optional: a frozen dataclass subclassing FilterSettings
                               # (its fields are what ``--set mine.KEY=VALUE`` changes)

        def __init__(self, run, settings): ...
            # run: the Run's readings and set-up without its truth (sensor_log.SensorLog:
            # run.start_pose the known start, run.noise the readings' SDs, run.geometry,
            # run.gravity, run.imu_accel and the other raw readings; run.prior_map, a
            # surveyed landmark map, if its prior_map_sd setting asks for one); settings:
            # an instance of Settings

        def predict(self, dt, v, omega, spans): ...
            # one filter step (settings.period s, or the part of one before/after a camera
            # frame), as sub-steps, one per piece of a 20 Hz reading: lengths dt (n,) s,
            # encoder speeds v (n,) m/s (the four wheels' mean), gyro rates omega (n, 3)
            # rad/s in the rover frame; spans (n, 2) s or None: the lengths of the gyro
            # reading [:, 0] and of the encoder reading [:, 1] that each sub-step is a
            # piece of (50 ms, or less at the start: rover_testbed.slam.motion.StepInput),
            # for the noise of a piece; may be ignored

        def update(self, mast, ids, z): ...
            # one camera frame: the mast reading [pan, tilt] (2,) rad (noisy: SD
            # run.noise.mast, one error shared by the frame's readings), landmark ids (m,)
            # (known association), readings z (m, 3) [range m, azimuth rad, elevation rad]
            # from the optical centre in the camera frame C (rover_testbed.camera_model:
            # h() and h_jacobians_batch() are the camera model, with its Jacobians);
            # may return how many of the m readings it used (default: all); the
            # report's readings_used adds them up

        # either method may also take a keyword argument t: then it gets the time (s) at
        # the end of the step, or of the frame (a frame at a step's end comes after it)

        def pose_estimate(self): ...
            # the rover pose now, [x, y, z, roll, pitch, yaw] (6,) in G (m, rad, Z-Y-X
            # Euler), and its (6, 6) covariance: read after every filter step

        # optional
        def prepare(self, steps): ...
            # once, before the first predict (on a Run's events, not on a live source's):
            # every step's inputs ahead (rover_testbed.slam.motion.StepInput: t_start,
            # t_end, dt, v, omega, spans), in the order predict gets them, to compute
            # what does not depend on the estimate in one pass (motion_increments)
        def landmarks(self): ...
            # ids (k,), positions (k, 3) in G (m), covariances (k, 3, 3): the map now
        n_landmarks: int       # landmarks in the filtered state now (default 0)
        features_added: int    # landmarks inserted into the state so far (default: the
                               # most n_landmarks has been)
        rejected: int          # readings a gate of yours rejected so far (default 0)

The filter's time is its methods' time (``pose_estimate`` included), as for the built-in
filters. A pose or map that is not finite ends the run as diverged, as a built-in filter's
bad numbers do (or raise :class:`~.ekf_core.FilterDiverged` with the reason); any other
exception (``SystemExit`` too) stops the command with the traceback of the filter's own
code and one line, and so does a broken contract (a pose of the wrong shape, a landmark id
the Run does not have), with the line alone. A file's folder goes first on ``sys.path``
while it loads, as for a script, so it can import modules beside it (by their bare names:
a name the process already holds from another file is that one); those it imports are
hashed with it (its ``sha256``, in Estimates and stress plans) and run from the bytes
hashed, read again at every load; the installed packages they import are recorded by
version (``packages``, :func:`imported_packages`). The Run it gets has no truth in it,
and its arrays are read-only; the readings its methods get are copies of their own (a
filter may change them: the next filter gets the Run's). ``examples/dead_reckoning.py``
in the checkout is a complete one.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import importlib
import numbers
import os
import re
import sys
import time
import traceback
import types
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from ..errors import InputError, UserFilterFailed, is_finite_number, not_a_file, safe_str, short_repr
from ..paths import resolved
from .ekf_core import FilterDiverged, FrameStats
from .events import PredictEvent
from .motion import StepInput
from .sensor_log import SensorLog
from .settings import MAX_SETTING, build_settings, check_period, make_settings

NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,39}")
# the recording's own entities under world/ (viz/recording.py): a filter's would overwrite them
RESERVED_NAMES = frozenset({"truth", "landmarks", "readings", "terrain", "planned_path", "chi2_95"})


@dataclasses.dataclass(frozen=True)
class FilterSettings:
    """The settings every filter has; subclass it (a frozen dataclass) to add your own and
    extend :meth:`validate` (raise :class:`~rover_testbed.errors.InputError`). These fields
    are checked whether or not your ``validate`` calls this one."""

    period: float = 0.2  # s, filter period (Table 1): a pose is scored at the end of each
    # m: a surveyed landmark map for a localisation filter (run.prior_map, the true map with
    # this SD of error per axis, its own for each noise seed); None: no map (SLAM)
    prior_map_sd: float | None = None

    def validate(self) -> None:
        check_period(self.period)
        sd = self.prior_map_sd
        if sd is not None and not (is_finite_number(sd) and 0.0 <= sd <= MAX_SETTING):
            raise InputError(f"filter setting 'prior_map_sd' = {sd!r}: must be within 0 to {MAX_SETTING:g} m, or none "
                             "for no prior map")

    @classmethod
    def guarded_settings(cls, settings) -> "FilterSettings":
        """:func:`~.settings.make_settings` for a user's Settings: what its own code raises,
        but InputError and Ctrl-C, becomes UserFilterFailed with its traceback; the period is
        checked; values JSON cannot hold (what Estimates and reports store) are refused."""
        import json

        if isinstance(settings, Mapping):  # --set values: of the fields' types, before its own code sees them
            settings = _typed_values(cls, settings)
        try:
            out = build_settings(cls, settings)
        except (InputError, KeyboardInterrupt):
            raise
        except BaseException as exc:
            raise UserFilterFailed(f"filter settings {cls.__name__} raised {type(exc).__name__}: {safe_str(exc)}",
                                   _user_trace(exc)) from None
        FilterSettings.validate(out)
        values = out  # what the message shows, as a table once it is one
        try:
            values = dataclasses.asdict(out)  # what the Estimates record (runner.py)
            # as UTF-8 text (a lone surrogate is not), read back with as many keys (1 and "1" are one)
            text = json.dumps(values, allow_nan=False, ensure_ascii=False)
            text.encode("utf-8")
            same = _key_count(json.loads(text)) == _key_count(values)
        except (TypeError, ValueError, RecursionError):  # UnicodeEncodeError is a ValueError
            same = False
        if not same:
            raise InputError(f"filter settings {cls.__name__}: {short_repr(values, 300)} holds a value JSON cannot "
                             "store as it is (not a finite number, a valid string, a bool or None; lists and tables "
                             "of them, nested a few deep, with string keys that stay distinct)") from None
        return out


def _key_count(value) -> int:
    """The keys of all the tables in a JSON-like value, counted without recursion."""
    count, todo = 0, [value]
    while todo:
        v = todo.pop()
        if isinstance(v, dict):
            count += len(v)
            todo += list(v.values())
        elif isinstance(v, (list, tuple)):
            todo += list(v)
    return count


_TAKES = {bool: "true or false", int: "an integer", float: "a number", str: 'a string (in JSON quotes: \'"text"\')',
          tuple: "a list (JSON: [1, 2])"}


def _field_kinds(cls) -> dict:
    """Field name -> ``(kind, optional)`` for the Settings fields annotated as one of the
    plain kinds of ``_TAKES`` (``tuple[...]`` too), or that, or None; others are unchecked."""
    import types
    import typing

    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: nothing to check against
        return {}
    out = {}
    for f in dataclasses.fields(cls):
        hint = hints.get(f.name)
        args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        kinds = [typing.get_origin(a) or a for a in args if a is not type(None)]
        if len(kinds) == 1 and kinds[0] in _TAKES:
            out[f.name] = (kinds[0], len(kinds) < len(args))
    return out


_BASE_FIELDS = frozenset(f.name for f in dataclasses.fields(FilterSettings))  # ours: their types are not the user's


def _typed_values(cls, values: Mapping) -> dict:
    """``values`` for fields of Settings ``cls``, each of its field's annotated type (a bool
    for a bool, an integer for an int, a number for a float, a string for a str, a list
    for a tuple, made a tuple); none only where the annotation allows None. Fields of other
    annotations, and unknown names (:func:`~.settings.build_settings` refuses them), pass."""
    out = dict(values)
    kinds = _field_kinds(cls)
    for key, value in values.items():
        if key not in kinds:
            continue
        kind, optional = kinds[key]
        if value is None:
            if not optional:
                fix = "" if key in _BASE_FIELDS else f", or annotate it '{kind.__name__} | None'"
                raise InputError(f"filter setting '{key}' = none: {cls.__name__}.{key} is not optional; give "
                                 f"{_TAKES[kind]}{fix}")
            continue
        if kind is tuple and isinstance(value, list):
            out[key] = value = tuple(value)
        if kind in (int, float):  # numpy's numbers too (from Python), never a bool
            ok = isinstance(value, numbers.Integral if kind is int else numbers.Real) and not isinstance(value, bool)
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise InputError(f"filter setting '{key}' = {value!r}: {cls.__name__}.{key} takes {_TAKES[kind]}")
    return out


def is_spec(text: str) -> bool:
    """Whether a filter given on the command line names a class (``FILE.py:Class``,
    ``module:Class``) rather than a built-in filter."""
    return ":" in text


# name -> its adapter class (which holds its spec and hash): filled by register_class, read
# through registered_class / registered_spec; forked workers inherit it. A
# name registered again (the file edited, or another class of that name) is replaced: one
# command's filters are checked apart.
_REGISTERED: dict[str, type] = {}
MAX_COUNT = 2**62  # a count beyond this is a bug (int64 must hold it)
SYMMETRY_TOL = 1e-6  # relative: far above round-off, far below a covariance computed wrong
MAX_POSE = 1e7  # m or rad: a pose beyond this has diverged (the scenarios' coordinates stay within it)
# the methods a filter needs, and the arguments each takes after self
SIGNATURES = {"__init__": ("run", "settings"), "predict": ("dt", "v", "omega", "spans"),
              "update": ("mast", "ids", "z"), "pose_estimate": ()}
REQUIRED = tuple(m for m in SIGNATURES if m != "__init__")  # every class has an __init__
OPTIONAL_SIGNATURES = {"prepare": ("steps",)}  # checked where the class has them
TIMED = ("predict", "update")  # the methods that may take the time as a keyword t
COUNTERS = ("n_landmarks", "features_added", "rejected", "landmarks", "prepare")  # optional members


def register_filter(spec, builtin_names=(), sha256: str | None = None) -> str:
    """Load the class that ``spec`` names (``FILE.py:Class``, ``module:Class``, or the class
    itself), check it, and make it a filter under its name, which is returned. A file is
    read again if it changed since it was last loaded; with ``sha256`` its source must be
    that (a stress test's cases run the code its plan recorded)."""
    if isinstance(spec, type):
        return register_class(spec, f"{spec.__module__}:{spec.__qualname__}", builtin_names)
    target, _, cls_name = spec.rpartition(":")
    if not target or not cls_name.isidentifier():
        raise InputError(f"filter '{spec}': expected FILE.py:Class or package.module:Class")
    resolved, module, digest = _import_target(spec, target, sha256)
    user_cls = getattr(module, cls_name, None)
    if not isinstance(user_cls, type):
        raise InputError(f"filter '{spec}': {target} has no class '{cls_name}'")
    if digest is None:  # a module's class: the file it is defined in (a package may import it from another)
        digest = _module_digest_of(sys.modules.get(user_cls.__module__))
        _check_unchanged(spec, target, digest, sha256)
    return register_class(user_cls, f"{resolved}:{cls_name}", builtin_names, spec, digest)


def _check_unchanged(spec: str, where: str, digest: str, sha256: str | None) -> None:
    """UserFilterFailed if ``sha256`` is given and is not ``digest``."""
    if sha256 is not None and digest != sha256:
        raise UserFilterFailed(f"filter '{spec}': {where} changed since this stress test started (its plan "
                               f"holds the code of SHA-256 {sha256[:12]}..., the file now {digest[:12]}...); put "
                               "the old code back to finish it, or use another folder")


def name_fault(name, taken=()) -> str | None:
    """Why ``name`` cannot name a filter's Estimates (a filter's own, or ``slam --label``):
    its form, a name in ``taken`` (the built-in filters'), or one the recording uses; None
    if it can."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        return "must be a letter, then up to 39 letters, digits, '_' or '-'"
    if name in taken:
        return "is a built-in filter's"
    if name in RESERVED_NAMES:
        return f"names part of the recording ({', '.join(sorted(RESERVED_NAMES))})"
    return None


def register_class(user_cls: type, resolved: str, builtin_names=(), spec: str | None = None,
                   digest: str | None = None) -> str:
    """Check ``user_cls`` and register it as a filter under its name (returned);
    ``resolved`` identifies it (a file's absolute path or a module, then ``:Class``),
    ``digest`` is its source file's SHA-256 (None: looked up). What the class's own code
    raises while it is looked at (a metaclass's, a descriptor's) is UserFilterFailed."""
    try:
        return _register_class(user_cls, resolved, builtin_names, resolved if spec is None else spec, digest)
    except (InputError, UserFilterFailed, KeyboardInterrupt):
        raise
    except Exception as exc:
        raise UserFilterFailed(f"filter '{spec or resolved}': looking at its class raised {type(exc).__name__}: "
                               f"{safe_str(exc)}", _user_trace(exc)) from None


def _register_class(user_cls: type, resolved: str, builtin_names, spec: str, digest: str | None) -> str:
    cls_name = user_cls.__name__
    missing = [m for m in REQUIRED if not callable(getattr(user_cls, m, None))]
    if missing:
        raise InputError(f"filter '{spec}': class {cls_name} has no method {', '.join(missing)}; a filter needs "
                         f"{', '.join(REQUIRED)} (see rover_testbed/slam/external.py)")
    timed = {method for method, args in SIGNATURES.items() if _check_signature(spec, user_cls, method, args)}
    for method, args in OPTIONAL_SIGNATURES.items():
        if _on_class(user_cls, method):
            if not callable(getattr(user_cls, method)):
                raise InputError(f"filter '{spec}': {cls_name}.{method} is not a method")
            _check_signature(spec, user_cls, method, args)
    name = getattr(user_cls, "name", None)
    name = cls_name.lower() if name is None else name
    fault = name_fault(name, builtin_names)
    if fault:
        raise InputError(f"filter '{spec}': its name {name!r} {fault}; set the class's 'name' to another")
    settings_cls = getattr(user_cls, "Settings", FilterSettings)
    _check_settings(spec, cls_name, settings_cls)
    known = _REGISTERED.get(name)
    if known is None or known.user_class is not user_cls:
        _REGISTERED[name] = type(f"External_{name}", (ExternalFilter,), {
            "name": name, "Settings": settings_cls, "user_class": user_cls, "spec": resolved, "timed": frozenset(timed),
            "on_class": frozenset(m for m in COUNTERS if _on_class(user_cls, m)),
            "sha256": _module_digest_of(sys.modules.get(user_cls.__module__)) if digest is None else digest,
            "packages": _packages_of(sys.modules.get(user_cls.__module__))})
    return name


def _check_signature(spec: str, user_cls: type, method: str, args) -> bool:
    """InputError unless ``user_cls.method`` takes ``args`` by position (after ``self``,
    for a plain method; the class's constructor for ``__init__``), and maybe a keyword
    ``t`` too: returns whether it takes ``t`` (the time, for :data:`TIMED`)."""
    import inspect

    raw = inspect.getattr_static(user_cls, method, None)
    bound = method == "__init__" or isinstance(raw, (staticmethod, classmethod))
    try:
        sig = inspect.signature(user_cls if method == "__init__" else getattr(user_cls, method))
    except (TypeError, ValueError):  # a builtin without a signature: nothing to check
        return False
    params = sig.parameters.values()
    timed = method in TIMED and any(p.kind is p.VAR_KEYWORD or (p.name == "t" and p.kind in (
        p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)) for p in params)
    extra = {"t": 0.0} if timed else {}
    try:
        sig.bind(*args, **extra) if bound else sig.bind(None, *args, **extra)  # None for self
    except TypeError:
        shown = ", ".join(args if bound else ("self",) + args)
        raise InputError(f"filter '{spec}': {user_cls.__name__}.{method}{sig} must take ({shown})"
                         + (", and t as a keyword if it takes t" if method in TIMED else "")) from None
    return timed


def _check_settings(spec: str, cls_name: str, settings_cls) -> None:
    """InputError unless ``settings_cls`` is a FilterSettings dataclass whose defaults
    make valid, JSON-able settings."""
    if not (isinstance(settings_cls, type) and issubclass(settings_cls, FilterSettings)
            and "__dataclass_fields__" in vars(settings_cls)):  # decorated itself: its fields are fields
        raise InputError(f"filter '{spec}': {cls_name}.Settings must be a @dataclasses.dataclass(frozen=True) "
                         "subclassing rover_testbed.slam.external.FilterSettings")
    try:
        make_settings(settings_cls)
    except InputError as exc:
        raise InputError(f"filter '{spec}': {cls_name}.Settings' defaults: {exc}; give every field a default: a "
                         "finite number, a string, a bool or None") from None


def registered_class(name: str):
    """The adapter class of a registered filter, or None."""
    return _REGISTERED.get(name)


def registered_spec(name: str) -> str | None:
    """The spec (a file's absolute path, or a module, then ``:Class``) a filter was
    registered from, or None for one that was not."""
    adapter = _REGISTERED.get(name)
    return None if adapter is None else adapter.spec


def _packages_of(module) -> dict:
    """:func:`imported_packages` of a user's module: found when a file was loaded, else
    (a module by name) from its source file ({} without one)."""
    known = getattr(module, "_rover_testbed_packages", None)
    if known is not None:
        return known
    path = getattr(module, "__file__", None)
    try:
        return imported_packages([Path(path).read_bytes()]) if path else {}
    except OSError:
        return {}


def _module_digest_of(module) -> str:
    """SHA-256 of a module's source file ("unknown" without one)."""
    path = getattr(module, "__file__", None)
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else "unknown"
    except OSError:
        return "unknown"


def _import_target(spec: str, target: str, sha256: str | None = None):
    """``(what identifies it, module, its source's SHA-256)`` for a spec's file path or
    module name (None for a module: the caller hashes its class's file). A file is run from
    the bytes that were hashed, once they are known to be ``sha256`` if that is given,
    with its folder first on ``sys.path`` while it runs (as Python does for a script) so
    that it can import the modules beside it; those it imports (:func:`_siblings`) are
    hashed with it and run from their hashed bytes too, read again at every load."""
    if not (target.endswith(".py") or "/" in target or "\\" in target):
        return target, _import_module(spec, target), None
    path = resolved(Path(target).expanduser())
    if path.is_dir():
        raise InputError(f"filter '{spec}': {target} is a folder; give FILE.py:Class with the path to your filter")
    if not path.is_file():
        odd = not_a_file(path)
        raise InputError(f"filter '{spec}': {f'{target} is {odd}' if odd else f'no file {target}'}; give FILE.py:Class "
                         "with the path to your filter")
    if path.suffix != ".py":
        raise InputError(f"filter '{spec}': {target} is not a .py file; give FILE.py:Class")
    source = path.read_bytes()
    siblings = _siblings(source, path.parent)  # {name: _Source}, found before any of it runs
    digest = _combined_digest(source, siblings)
    where = str(path) + (f" (or a module beside it that it imports: {', '.join(siblings)})" if siblings else "")
    _check_unchanged(spec, where, digest, sha256)  # before any of it runs
    key = f"rover_testbed_user_{hashlib.sha256(str(path).encode()).hexdigest()[:12]}"
    known = sys.modules.get(key)
    if known is not None and getattr(known, "_rover_testbed_digest", None) == digest:
        return str(path), known, digest
    module = types.ModuleType(key)
    module.__file__ = str(path)
    folder = str(path.parent)
    for name in siblings:  # loaded again, from the bytes just hashed
        sys.modules.pop(name, None)
    finder = _HashedSiblings(siblings)
    sys.meta_path.insert(0, finder)
    sys.path.insert(0, folder)  # taken off again: the rest of the process imports as before
    sys.modules[key] = module  # before it runs: dataclasses look their module up
    try:
        exec(compile(source, str(path), "exec"), module.__dict__)
    except BaseException as exc:
        del sys.modules[key]
        for name in siblings:  # half-run modules of a failed load are not kept
            sys.modules.pop(name, None)
        _import_failed(spec, exc)
    finally:
        sys.path.remove(folder)
        sys.meta_path.remove(finder)
    _LATER.siblings.update(siblings)
    if siblings and _LATER not in sys.meta_path:
        sys.meta_path.append(_LATER)
    module._rover_testbed_digest = digest  # read again once it or a module beside it changes
    module._rover_testbed_packages = imported_packages([source, *(src.data for src in siblings.values())], siblings)
    return str(path), module, digest


class _Source(NamedTuple):
    """A module beside a user's file: its path, its bytes, and whether it is a package's
    ``__init__.py``."""

    file: str
    data: bytes
    package: bool = False


def _siblings(source: bytes, folder: Path) -> dict:
    """``{name: _Source}`` of the modules beside a user's file that it imports: the names
    of its ``import`` statements (anywhere in it, plain names, not relative ones) that are
    packages (a folder with an ``__init__.py``: every module in it, by its dotted name) or
    ``.py`` files in its folder, and theirs in turn; found in the sources, so the same
    whatever the process has imported. A name the process already holds from another file
    (a standard module of the same name) is what the file gets, so not one of them; nor is
    rover_testbed itself (a filter in the checkout's root)."""
    found: dict = {}
    todo = [source]
    while todo:
        for name in sorted(_import_names(todo.pop())):  # a source that does not parse: running it says why
            if name in found or name == __name__.partition(".")[0]:
                continue
            package = folder / name / "__init__.py"
            file = package if package.is_file() else folder / f"{name}.py"  # a package first, as Python does
            held = getattr(sys.modules.get(name), "__file__", None)
            if not file.is_file() or (held is not None and Path(held).resolve() != file.resolve()):
                continue
            if name in sys.modules and held is None:  # a built-in module of that name
                continue
            modules = _package_modules(folder, name) if file is package else {name: _Source(str(file), b"")}
            for dotted, src in modules.items():
                try:
                    data = Path(src.file).read_bytes()
                except OSError:
                    continue
                found[dotted] = src._replace(data=data)
                todo.append(data)
    return dict(sorted(found.items()))


def _package_modules(folder: Path, name: str) -> dict:
    """``{dotted name: _Source}`` (bytes not read yet) of package ``name`` in ``folder``:
    its ``__init__.py`` files (packages) and the other ``.py`` files of folders that have
    one (a folder without it is not part of the package)."""
    out = {}
    for file in sorted((folder / name).rglob("*.py")):
        parts = file.relative_to(folder).parts
        if any(p.startswith(".") or p == "__pycache__" for p in parts):
            continue
        if not all((folder.joinpath(*parts[:i]) / "__init__.py").is_file() for i in range(1, len(parts))):
            continue
        is_init = parts[-1] == "__init__.py"
        dotted = ".".join(parts[:-1] if is_init else parts[:-1] + (file.stem,))
        out[dotted] = _Source(str(file), b"", is_init)
    return out


def _combined_digest(source: bytes, siblings: dict) -> str:
    """The SHA-256 of a user's file, or with modules beside it that it imports, of its own
    and theirs (a package's ``__init__.py`` marked so)."""
    own = hashlib.sha256(source).hexdigest()
    if not siblings:
        return own
    parts = [f"{own}\n"] + [f"{name}{'/' if src.package else ''}:{hashlib.sha256(src.data).hexdigest()}\n"
                            for name, src in siblings.items()]
    return hashlib.sha256("".join(parts).encode()).hexdigest()


@functools.lru_cache(maxsize=64)
def _import_names(source: bytes) -> frozenset[str]:
    """The top-level names a source's ``import`` statements name (not relative ones);
    cached, as a load reads them for the siblings and again for the packages."""
    import ast

    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return frozenset()
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.partition(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module.partition(".")[0])
    return frozenset(names)


@functools.lru_cache(maxsize=1)
def _distributions_of() -> dict:
    """Top-level import name -> the installed distributions that provide it."""
    from importlib import metadata

    return metadata.packages_distributions()


def imported_packages(sources, local=()) -> dict:
    """``{distribution: version}`` of the installed packages that the ``sources`` (bytes)
    import: the standard library, rover_testbed and the ``local`` module names (the
    modules beside a user's file, hashed with it) left out, and names no installed
    distribution provides (a module found on ``sys.path`` only) too. What a user's filter
    runs on beyond its own code: numpy, scipy, ..."""
    from importlib import metadata

    names = set().union(*(_import_names(src) for src in sources)) if sources else set()
    names -= set(sys.stdlib_module_names) | {__name__.partition(".")[0]} | {n.partition(".")[0] for n in local}
    out = {}
    for name in names:
        for dist in _distributions_of().get(name, ()):
            try:
                version = metadata.version(dist)
            except metadata.PackageNotFoundError:
                continue
            out[dist] = version if isinstance(version, str) else "unknown"  # metadata without a Version
    return dict(sorted(out.items()))


class _HashedSiblings:
    """A meta-path finder: a user's sibling modules are made from the bytes that were
    hashed (not from a cached .pyc, nor from a file edited since). First on the path while
    the user's file runs; afterwards :data:`_LATER`, last on the path (so it shadows no
    installed module), serves them to an import inside a method, when the file's folder is
    no longer on ``sys.path``: the siblings of the filter loaded last, where two share a
    name. A package keeps its folder as its ``__path__``, so what is not hashed in it (a
    compiled extension, a folder without ``__init__.py``, data files) is found as usual."""

    def __init__(self, siblings: dict):
        self.siblings = siblings

    def find_spec(self, name, path=None, target=None):
        import importlib.util

        if name not in self.siblings:
            return None
        src = self.siblings[name]
        spec = importlib.util.spec_from_loader(name, _BytesLoader(src.file, src.data), origin=src.file,
                                               is_package=src.package)
        if src.package:
            spec.submodule_search_locations = [str(Path(src.file).parent)]
        return spec


_LATER = _HashedSiblings({})  # every loaded filter's siblings, for imports inside their methods


class _BytesLoader:
    def __init__(self, file: str, data: bytes):
        self.file, self.data = file, data

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        module.__file__ = self.file
        exec(compile(self.data, self.file, "exec"), module.__dict__)


def _import_module(spec: str, target: str):
    try:
        return importlib.import_module(target)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == target or target.startswith(exc.name + ".")):
            raise InputError(f"filter '{spec}': no module {exc.name}; give FILE.py:Class, or install or add to "
                             "PYTHONPATH the package it is in") from None
        _import_failed(spec, exc)
    except BaseException as exc:
        _import_failed(spec, exc)


def _import_failed(spec: str, exc: BaseException):
    if isinstance(exc, KeyboardInterrupt):  # Ctrl-C while it imports
        raise exc
    hint = ""
    if isinstance(exc, TypeError) and "non-frozen dataclass from a frozen one" in safe_str(exc):
        hint = "; FilterSettings is frozen: decorate your Settings with @dataclasses.dataclass(frozen=True)"
    elif isinstance(exc, ImportError) and "attempted relative import" in safe_str(exc):
        hint = "; a filter file is loaded as a script is: import a module beside it by its name (import helper)"
    raise UserFilterFailed(f"filter '{spec}': importing it raised {type(exc).__name__}: {safe_str(exc)}{hint}",
                           _user_trace(exc)) from None


_IMPORTLIB = str(Path(importlib.__file__).parent)


def _user_trace(exc: BaseException) -> str:
    """The traceback of ``exc`` from the first frame that is not ours or the import
    machinery's: the user's code."""
    tb = exc.__traceback__
    while tb is not None and _not_theirs(tb.tb_frame.f_code.co_filename):
        tb = tb.tb_next  # None when no frame is theirs (a syntax error: the exception says where)
    return "".join(traceback.format_exception(type(exc), exc, tb))


_PACKAGE = os.path.join(str(Path(__file__).resolve().parents[1]), "")  # rover_testbed/, with its separator


def _not_theirs(filename: str) -> bool:
    """A frame of ours, of the import machinery or of generated code (a dataclass's __init__)."""
    return filename.startswith((_PACKAGE, "<frozen", "<string>", _IMPORTLIB))


class ExternalFilter:
    """The runner's filter interface (:mod:`.runner`) over a user's class (``user_class``).

    The filter gets the Run as a :class:`~.sensor_log.SensorLog` (no truth) and copies of
    the readings (one that writes to them cannot change what the next filter reads). What breaks the interface's contract (a pose of the wrong shape, a
    landmark id the Run does not have) raises UserFilterFailed, as the filter's own
    exceptions do: never InputError, which a stress test would save as a failed case of
    its world. A pose or map that is not finite, or a pose beyond ``MAX_POSE``, is
    divergence."""

    name = "external"
    Settings = FilterSettings
    user_class: type = object
    spec = ""  # where it was loaded from: a file's absolute path or a module, then :Class
    sha256 = "unknown"  # of the file its class was loaded from
    packages: dict = {}  # {distribution: version} of what its code imports (imported_packages); not mutated
    timed: frozenset = frozenset()  # of TIMED: the user's methods that take the time t
    on_class: frozenset = frozenset()  # of COUNTERS: those its class defines (an instance may set them too)
    takes_time = True  # the runner passes t= to predict and update_frame (runner.py)

    def __init__(self, user, run_landmarks: int):
        self.user = user
        self.run_landmarks = run_landmarks  # ids are 0 .. run_landmarks - 1
        self.readings_used = 0
        self._most = 0
        self.own_time = 0.0  # s, in the user's methods (but landmarks()): the runner's clock for it

    @classmethod
    def from_run(cls, run, settings=None):
        s = make_settings(cls.Settings, settings)
        try:  # a copy: what it does to its settings cannot change the runner's (the period)
            user = cls._guarded(cls.user_class, "__init__()", SensorLog.of(run, s.prior_map_sd), copy.copy(s))
        except FilterDiverged as exc:  # outside the runner's steps: not a result with steps
            raise cls._divergence_outside_steps("__init__()", exc) from None
        return cls(user, len(run.landmarks))

    @classmethod
    def _divergence_outside_steps(cls, what: str, exc: FilterDiverged) -> UserFilterFailed:
        """FilterDiverged raised where no step can end as diverged (construction, a count)."""
        return UserFilterFailed(f"filter '{cls.name}': {cls.user_class.__name__}.{what} raised FilterDiverged: "
                                f"{safe_str(exc)}", _user_trace(exc))

    @classmethod
    def _guarded(cls, method, what: str, *args):
        """``method(*args)``; what it raises, but divergence and Ctrl-C, becomes
        UserFilterFailed (SystemExit too: a filter does not end the command)."""
        try:
            return method(*args)
        except (FilterDiverged, KeyboardInterrupt):
            raise
        except BaseException as exc:
            raise UserFilterFailed(f"filter '{cls.name}': {cls.user_class.__name__}.{what} raised "
                                   f"{type(exc).__name__}: {safe_str(exc)}", _user_trace(exc)) from None

    def _call(self, method, what: str, *args):
        """:meth:`_guarded`, its time added to ``own_time``: a step's time is the time the
        filter's own code took (runner.py), not the testbed's checks of what it returned."""
        start = time.perf_counter()
        try:
            return self._guarded(method, what, *args)
        finally:
            self.own_time += time.perf_counter() - start

    def _fault(self, text: str) -> UserFilterFailed:
        return UserFilterFailed(f"filter '{self.name}': {text}")

    # -- steps ------------------------------------------------------------------------
    def prepare(self, events) -> None:
        """The user's ``prepare(steps)``, if it has one: every prediction step's inputs
        ahead (copies), in the order ``predict`` gets them, so that it can compute what
        does not depend on its estimate in one pass, as the built-in filters do."""
        if "prepare" not in self.on_class:
            return
        steps = [StepInput(ev.step.t_start, ev.step.t_end, *(None if a is None else np.array(a) for a in (
            ev.step.dt, ev.step.v, ev.step.omega, ev.step.spans))) for ev in events if isinstance(ev, PredictEvent)]
        self._call(self.user.prepare, "prepare()", steps)

    def predict(self, dt, v, omega, spans=None, t=None) -> None:
        args = (np.array(dt), np.array(v), np.array(omega), None if spans is None else np.array(spans))
        kw = {"t": t} if "predict" in self.timed else {}
        self._call(lambda: self.user.predict(*args, **kw), "predict()")

    def update_frame(self, mast, ids, z, t=None) -> FrameStats:
        args = (np.array(mast), np.array(ids), np.array(z))
        kw = {"t": t} if "update" in self.timed else {}
        used = self._call(lambda: self.user.update(*args, **kw), "update()")
        m = len(ids)
        if used is None:
            used = m
        if isinstance(used, bool) or not isinstance(used, (int, np.integer)) or not 0 <= used <= m:
            raise self._fault(f"update() returned {used!r}; return the number of the frame's {m} readings it used "
                              f"(0 to {m}), or nothing")
        self.readings_used += int(used)
        return FrameStats(updated=int(used), landmarks=self.n_landmarks)

    # -- read-outs ----------------------------------------------------------------------
    def pose_estimate(self):
        out = self._call(self.user.pose_estimate, "pose_estimate()")
        try:
            pose, cov = out
            pose, cov = np.asarray(pose), np.asarray(cov)
            ok = pose.shape == (6,) and cov.shape == (6, 6) and _real(pose) and _real(cov)
        except Exception:  # what it returned cannot even be unpacked or made an array: its objects' fault
            ok = False
        if not ok:
            raise self._fault("pose_estimate() must return a pose (6,) and its covariance (6, 6), real numbers; "
                              f"it returned {_shapes(out)}")
        pose, cov = pose.astype(float), cov.astype(float)
        if not np.all(np.isfinite(pose)):
            raise FilterDiverged("its pose estimate is not finite")
        if not np.all(np.isfinite(cov)):
            raise FilterDiverged("its pose covariance is not finite")
        if np.abs(pose).max() > MAX_POSE:
            raise FilterDiverged(f"its pose estimate is beyond {MAX_POSE:g} m or rad")
        if np.abs(cov - cov.T).max() > SYMMETRY_TOL * max(np.abs(cov).max(), np.finfo(float).tiny):
            raise self._fault("pose_estimate() returned a covariance that is not symmetric; symmetrise it "
                              "(0.5 * (P + P.T))")
        return pose, cov

    def pose_later(self):
        """The pose now (there is no cheaper token for a filter we do not know)."""
        return self.pose_estimate()

    @staticmethod
    def resolve_poses(tokens):
        return np.array([t[0] for t in tokens]), np.array([t[1] for t in tokens])

    @property
    def n_landmarks(self) -> int:
        n = self._count("n_landmarks", 0)
        self._most = max(self._most, n)
        return n

    @property
    def features_added(self) -> int:
        if self._has("features_added"):
            return self._count("features_added", 0)
        self.n_landmarks  # noqa: B018  (the default: the most it has held, read now too)
        return self._most

    @property
    def rejected(self) -> int:
        return self._count("rejected", 0)

    def _has(self, what: str) -> bool:
        """Whether the user's filter has ``what`` (of COUNTERS; looked up without running a
        property, whose own AttributeError must not read as "none"): its class's members are
        looked up once, at registration, its instance's every time."""
        return what in self.on_class or what in getattr(self.user, "__dict__", ())

    def _count(self, what: str, default: int) -> int:
        """The user's counter ``what`` (an attribute or property), or ``default`` without one."""
        if not self._has(what):
            return default
        try:
            n = self._call(lambda: getattr(self.user, what), what)
        except FilterDiverged as exc:  # read where no step can end as diverged (and a count cannot)
            raise self._divergence_outside_steps(what, exc) from None
        if n is None:
            return default
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_COUNT:
            raise self._fault(f"its {what} is {n!r}; it must be a count (an int, 0 to 2**62)")
        return int(n)

    def landmark_estimates(self):
        # untimed: the runner reads the map after every frame for the record, outside the filter's time
        method = self._guarded(lambda: getattr(self.user, "landmarks"), "landmarks") if self._has("landmarks") else None
        if not callable(method):
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
        out = self._guarded(method, "landmarks()")
        try:  # any exception of unpacking it is the returned objects' (theirs)
            ids, pos, cov = out
            ids, pos, cov = np.asarray(ids), np.asarray(pos), np.asarray(cov)
            k = len(ids)
            if k == 0:  # [], [], []: no landmarks yet
                ids, pos, cov = ids.astype(np.int64), pos.reshape(0, 3), cov.reshape(0, 3, 3)
            ok = ids.ndim == 1 and np.issubdtype(ids.dtype, np.integer) and pos.shape == (k, 3) \
                and cov.shape == (k, 3, 3) and _real(pos) and _real(cov) and len(np.unique(ids)) == k
        except Exception:
            ok = False
        if not ok:
            raise self._fault("landmarks() must return distinct integer ids (k,), positions (k, 3) and covariances "
                              "(k, 3, 3), real numbers")
        if k and (ids.min() < 0 or ids.max() >= self.run_landmarks):
            bad = ids[(ids < 0) | (ids >= self.run_landmarks)][0]
            raise self._fault(f"landmarks() gave id {bad}; the Run's landmarks are 0 to {self.run_landmarks - 1} "
                              "(the ids update() reads)")
        pos, cov = pos.astype(float), cov.astype(float)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(cov))):
            raise FilterDiverged("its landmark estimates are not finite")
        if k and np.abs(pos).max() > MAX_POSE:
            raise FilterDiverged(f"its landmark estimates are beyond {MAX_POSE:g} m")
        return ids.astype(np.int64), pos, cov

    def current_landmarks(self, ids):
        lm_ids, pos, cov = self.landmark_estimates()
        keep = np.isin(lm_ids, np.asarray(ids))
        return lm_ids[keep], pos[keep], cov[keep]


_MISSING = object()


def _on_class(user_cls: type, what: str) -> bool:
    """Whether ``user_cls`` defines ``what`` (without running a property)."""
    import inspect

    return inspect.getattr_static(user_cls, what, _MISSING) is not _MISSING


def _shapes(out) -> str:
    """What a pose_estimate() returned, in a few words: its parts' shapes and types."""
    try:
        return _described(out)
    except Exception:  # its objects' own code raised: say no more
        return f"a {type(out).__name__} that cannot be inspected"


def _described(out) -> str:
    if not isinstance(out, (tuple, list)):
        return f"a {type(out).__name__}"

    def one(part):
        try:
            a = np.asarray(part)
        except (TypeError, ValueError):
            return f"a {type(part).__name__}"
        return f"shape {a.shape} of {a.dtype}"

    return f"{len(out)} parts: " + ", ".join(one(p) for p in out[:3]) + (", ..." if len(out) > 3 else "")


def _real(a: np.ndarray) -> bool:
    """Real numbers (ints, floats, bools as numbers), not complex, strings or objects."""
    return a.dtype.kind in "iufb"
