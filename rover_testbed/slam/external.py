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
            # run: the Run (rover_testbed.run.Run: noise levels, rover and mast geometry,
            # run.truth_pose[0] the known start); settings: an instance of Settings

        def predict(self, dt, v, omega, spans): ...
            # one filter step (settings.period s, or the part of one before/after a camera
            # frame), as sub-steps, one per piece of a 20 Hz reading: lengths dt (n,) s,
            # encoder speeds v (n,) m/s, gyro rates omega (n, 3) rad/s in the rover frame;
            # spans (n, 2) s or None: the gyro and encoder reading each sub-step is a piece
            # of (rover_testbed.slam.motion.StepInput), for the noise; may be ignored

        def update(self, mast, ids, z): ...
            # one camera frame: mast [pan, tilt] (2,) rad, landmark ids (m,) (known
            # association), readings z (m, 3) [range m, azimuth rad, elevation rad];
            # may return how many of the m readings it used (default: all); the
            # report's readings_used adds them up

        def pose_estimate(self): ...
            # the rover pose now, [x, y, z, roll, pitch, yaw] (6,) in G (m, rad, Z-Y-X
            # Euler), and its (6, 6) covariance: read after every filter step

        # optional
        def landmarks(self): ...
            # ids (k,), positions (k, 3) in G (m), covariances (k, 3, 3): the map now
        n_landmarks: int       # landmarks in the filtered state now (default 0)
        features_added: int    # landmarks inserted into the state so far (default: the
                               # most n_landmarks has been)
        rejected: int          # readings a gate of yours rejected so far (default 0)

The filter's time is its methods' time (``pose_estimate`` included), as for the built-in
filters. A non-finite pose ends the run as diverged, as a built-in filter's bad numbers do
(or raise :class:`~.ekf_core.FilterDiverged` with the reason); any other exception stops
the command with the traceback of the filter's own code. ``examples/dead_reckoning.py``
in the checkout is a complete one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import re
import sys
import traceback
from pathlib import Path

import numpy as np

from ..errors import InputError, UserFilterFailed, is_finite_number
from .ekf_core import FilterDiverged, FrameStats
from .settings import PERIOD_RANGE_S, make_settings

NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,39}")
REQUIRED = ("predict", "update", "pose_estimate")


@dataclasses.dataclass(frozen=True)
class FilterSettings:
    """The settings every filter has; subclass it (a frozen dataclass) to add your own and
    extend :meth:`validate` (raise :class:`~rover_testbed.errors.InputError`)."""

    period: float = 0.2  # s, filter period (Table 1): a pose is scored at the end of each

    def validate(self) -> None:
        if not is_finite_number(self.period) or not PERIOD_RANGE_S[0] <= self.period <= PERIOD_RANGE_S[1]:
            raise InputError(f"filter setting 'period' = {self.period!r}: must be within {PERIOD_RANGE_S[0]:g} to "
                             f"{PERIOD_RANGE_S[1]:g} s")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def is_spec(text: str) -> bool:
    """Whether a filter given on the command line names a class (``FILE.py:Class``,
    ``module:Class``) rather than a built-in filter."""
    return ":" in text


# name -> (spec as resolved, the adapter class): filled by register_filter, read by
# filter_class; forked workers inherit it. A name registered again (the file edited, or
# another class of that name) is replaced: one command's filters are checked apart.
_REGISTERED: dict[str, tuple[str, type]] = {}


def register_filter(spec, builtin_names=()) -> str:
    """Load the class that ``spec`` names (``FILE.py:Class``, ``module:Class``, or the class
    itself), check it, and make it a filter under its name, which is returned. A file is
    read again if it changed since it was last loaded."""
    if isinstance(spec, type):
        return register_class(spec, f"{spec.__module__}:{spec.__qualname__}", builtin_names)
    target, _, cls_name = spec.rpartition(":")
    if not target or not cls_name.isidentifier():
        raise InputError(f"filter '{spec}': expected FILE.py:Class or package.module:Class")
    resolved, module = _import_target(spec, target)
    user_cls = getattr(module, cls_name, None)
    if not isinstance(user_cls, type):
        raise InputError(f"filter '{spec}': {target} has no class '{cls_name}'")
    return register_class(user_cls, f"{resolved}:{cls_name}", builtin_names, spec)


def register_class(user_cls: type, resolved: str, builtin_names=(), spec: str | None = None) -> str:
    """Check ``user_cls`` and register it as a filter under its name (returned);
    ``resolved`` identifies it (a file's absolute path or a module, then ``:Class``)."""
    spec = resolved if spec is None else spec
    cls_name = user_cls.__name__
    missing = [m for m in REQUIRED if not callable(getattr(user_cls, m, None))]
    if missing:
        raise InputError(f"filter '{spec}': class {cls_name} has no method {', '.join(missing)}; a filter needs "
                         f"{', '.join(REQUIRED)} (see rover_testbed/slam/external.py)")
    name = getattr(user_cls, "name", None)
    name = cls_name.lower() if name is None else name
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise InputError(f"filter '{spec}': its name {name!r} must be a letter, then up to 39 letters, digits, "
                         "'_' or '-'; set the class's 'name'")
    if name in builtin_names:
        raise InputError(f"filter '{spec}': its name '{name}' is a built-in filter's; set the class's 'name' to "
                         "another")
    settings_cls = getattr(user_cls, "Settings", FilterSettings)
    if not (isinstance(settings_cls, type) and issubclass(settings_cls, FilterSettings)
            and dataclasses.is_dataclass(settings_cls)):
        raise InputError(f"filter '{spec}': {cls_name}.Settings must be a dataclass subclassing "
                         "rover_testbed.slam.external.FilterSettings")
    known = _REGISTERED.get(name)
    if known is None or known[1].user_class is not user_cls:
        adapter = type(f"External_{name}", (ExternalFilter,), {"name": name, "Settings": settings_cls,
                                                              "user_class": user_cls})
        _REGISTERED[name] = (resolved, adapter)
    return name


def registered_class(name: str):
    """The adapter class of a registered filter, or None."""
    entry = _REGISTERED.get(name)
    return None if entry is None else entry[1]


def registered_spec(name: str) -> str | None:
    """The spec (a file's absolute path, or a module, then ``:Class``) a filter was
    registered from, or None for one that was not."""
    entry = _REGISTERED.get(name)
    return None if entry is None else entry[0]


def source_digest(name: str) -> str:
    """SHA-256 of the source file of a registered filter's class (what a stress test's plan
    records, so that an edited filter is not mixed with results of the old one)."""
    path = getattr(sys.modules.get(_REGISTERED[name][1].user_class.__module__), "__file__", None)
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else "unknown"


def _import_target(spec: str, target: str):
    """``(what identifies it, module)`` for a spec's file path or module name."""
    if target.endswith(".py") or "/" in target or "\\" in target:
        path = Path(target).expanduser().resolve()
        if not path.is_file():
            raise InputError(f"filter '{spec}': no file {target}; give FILE.py:Class with the path to your filter")
        key = f"rover_testbed_user_{hashlib.sha256(str(path).encode()).hexdigest()[:12]}"
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if key in sys.modules and getattr(sys.modules[key], "_rover_testbed_digest", None) == digest:
            return str(path), sys.modules[key]
        loader = importlib.util.spec_from_file_location(key, path)
        module = importlib.util.module_from_spec(loader)
        module._rover_testbed_digest = digest  # read again once the file changes
        sys.modules[key] = module  # before it runs: dataclasses look their module up
        try:
            loader.loader.exec_module(module)
        except BaseException as exc:
            del sys.modules[key]
            _import_failed(spec, exc)
        return str(path), module
    try:
        return target, importlib.import_module(target)
    except ModuleNotFoundError as exc:
        if exc.name and target.startswith(exc.name):
            raise InputError(f"filter '{spec}': no module {exc.name}; give FILE.py:Class, or install or add to "
                             "PYTHONPATH the package it is in") from None
        _import_failed(spec, exc)
    except BaseException as exc:
        _import_failed(spec, exc)


def _import_failed(spec: str, exc: BaseException):
    if isinstance(exc, (KeyboardInterrupt, SystemExit)):
        raise exc
    raise UserFilterFailed(f"filter '{spec}': importing it raised {type(exc).__name__}: {exc}",
                           _user_trace(exc)) from None


def _user_trace(exc: BaseException) -> str:
    """The traceback of ``exc`` from the first frame that is not ours or the import
    machinery's: the user's code."""
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None and (
            tb.tb_frame.f_code.co_filename == __file__ or tb.tb_frame.f_code.co_filename.startswith("<frozen")):
        tb = tb.tb_next
    return "".join(traceback.format_exception(type(exc), exc, tb))


class ExternalFilter:
    """The runner's filter interface (:mod:`.runner`) over a user's class (``user_class``).
    What breaks the interface's contract (a pose of the wrong shape, say) raises
    UserFilterFailed, as the filter's own exceptions do: never InputError, which a stress
    test would save as a failed case of its world."""

    name = "external"
    Settings = FilterSettings
    user_class: type = object

    def __init__(self, user):
        self.user = user
        self.readings_used = 0
        self._most = 0

    @classmethod
    def from_run(cls, run, settings=None):
        s = make_settings(cls.Settings, settings)
        return cls(cls._call(cls.user_class, "__init__", run, s))

    @classmethod
    def _call(cls, method, what: str, *args):
        """``method(*args)``; what it raises, but divergence, becomes UserFilterFailed."""
        try:
            return method(*args)
        except (FilterDiverged, KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:
            raise UserFilterFailed(f"filter '{cls.name}': {cls.user_class.__name__}.{what}() raised "
                                   f"{type(exc).__name__}: {exc}", _user_trace(exc)) from None

    # -- steps ------------------------------------------------------------------------
    def prepare(self, events) -> None:
        """Nothing to compute ahead for a filter we do not know."""

    def predict(self, dt, v, omega, spans=None) -> None:
        self._call(self.user.predict, "predict", dt, v, omega, spans)

    def update_frame(self, mast, ids, z) -> FrameStats:
        used = self._call(self.user.update, "update", mast, ids, z)
        m = len(ids)
        if used is None:
            used = m
        if isinstance(used, bool) or not isinstance(used, (int, np.integer)) or not 0 <= used <= m:
            raise UserFilterFailed(f"filter '{self.name}': update() returned {used!r}; return the number of the frame's "
                             f"{m} readings it used (0 to {m}), or nothing")
        self.readings_used += int(used)
        return FrameStats(updated=int(used), landmarks=self.n_landmarks)

    # -- read-outs ----------------------------------------------------------------------
    def pose_estimate(self):
        out = self._call(self.user.pose_estimate, "pose_estimate")
        try:
            pose, cov = out
            pose, cov = np.array(pose, dtype=float), np.array(cov, dtype=float)
        except (TypeError, ValueError):
            pose = cov = None
        if pose is None or pose.shape != (6,) or cov.shape != (6, 6):
            raise UserFilterFailed(f"filter '{self.name}': pose_estimate() must return a pose (6,) and its covariance "
                             "(6, 6)")
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(cov))):
            raise FilterDiverged("its pose estimate is not finite")
        return pose, cov

    def pose_later(self):
        """The pose now (there is no cheaper token for a filter we do not know)."""
        return self.pose_estimate()

    @staticmethod
    def resolve_poses(tokens):
        return np.array([t[0] for t in tokens]), np.array([t[1] for t in tokens])

    @property
    def n_landmarks(self) -> int:
        n = getattr(self.user, "n_landmarks", 0)
        n = self._count(n, "n_landmarks")
        self._most = max(self._most, n)
        return n

    @property
    def features_added(self) -> int:
        n = getattr(self.user, "features_added", None)
        if n is None:
            self.n_landmarks  # noqa: B018  (updates the most held)
            return self._most
        return self._count(n, "features_added")

    @property
    def rejected(self) -> int:
        return self._count(getattr(self.user, "rejected", 0), "rejected")

    def _count(self, n, what: str) -> int:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise UserFilterFailed(f"filter '{self.name}': its {what} is {n!r}; it must be a count (an int >= 0)")
        return int(n)

    def landmark_estimates(self):
        if not callable(getattr(self.user, "landmarks", None)):
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
        out = self._call(self.user.landmarks, "landmarks")
        try:
            ids, pos, cov = out
            ids, pos, cov = np.asarray(ids), np.array(pos, dtype=float), np.array(cov, dtype=float)
            k = len(ids)
            ok = ids.ndim == 1 and np.issubdtype(ids.dtype, np.integer) and pos.shape == (k, 3) \
                and cov.shape == (k, 3, 3) and len(np.unique(ids)) == k
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise UserFilterFailed(f"filter '{self.name}': landmarks() must return distinct integer ids (k,), positions "
                             "(k, 3) and covariances (k, 3, 3)")
        return ids.astype(np.int64), pos.reshape(-1, 3), cov.reshape(-1, 3, 3)

    def current_landmarks(self, ids):
        lm_ids, pos, cov = self.landmark_estimates()
        keep = np.isin(lm_ids, np.asarray(ids))
        return lm_ids[keep], pos[keep], cov[keep]
