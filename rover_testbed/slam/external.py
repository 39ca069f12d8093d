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
version (``packages``, :func:`.user_code.imported_packages`). The Run it gets has no truth in it,
and its arrays are read-only; the readings its methods get are copies of their own (a
filter may change them: the next filter gets the Run's). ``examples/dead_reckoning.py``
in the checkout is a complete one.
"""

from __future__ import annotations

import copy
import sys
import time

import numpy as np

from ..errors import InputError, UserFilterFailed, safe_str
from .ekf_core import FilterDiverged, FrameStats
from .estimates import MAX_POSE, NAME_PATTERN, RESERVED_NAMES
from .events import PredictEvent
from .motion import StepInput
from .sensor_log import SensorLog
from .settings import make_settings
from .user_code import check_unchanged, import_target, module_digest_of, packages_of, user_trace
from .user_settings import FilterSettings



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
    resolved, module, digest = import_target(spec, target, sha256)
    user_cls = getattr(module, cls_name, None)
    if not isinstance(user_cls, type):
        raise InputError(f"filter '{spec}': {target} has no class '{cls_name}'")
    if digest is None:  # a module's class: the file it is defined in (a package may import it from another)
        digest = module_digest_of(sys.modules.get(user_cls.__module__))
        check_unchanged(spec, target, digest, sha256)
    return register_class(user_cls, f"{resolved}:{cls_name}", builtin_names, spec, digest)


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
                               f"{safe_str(exc)}", user_trace(exc)) from None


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
            "sha256": module_digest_of(sys.modules.get(user_cls.__module__)) if digest is None else digest,
            "packages": packages_of(sys.modules.get(user_cls.__module__))})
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
                                f"{safe_str(exc)}", user_trace(exc))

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
                                   f"{type(exc).__name__}: {safe_str(exc)}", user_trace(exc)) from None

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
        if not _symmetric(cov):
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
        if k and not _symmetric(cov):
            raise self._fault("landmarks() returned a covariance that is not symmetric; symmetrise each "
                              "(0.5 * (P + P.T))")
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


def _symmetric(cov: np.ndarray) -> bool:
    """Each (.., d, d) matrix of ``cov`` symmetric within SYMMETRY_TOL of its largest entry."""
    scale = np.maximum(np.abs(cov).max(axis=(-2, -1)), np.finfo(float).tiny)
    return bool(np.all(np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(-2, -1)) <= SYMMETRY_TOL * scale))


def _real(a: np.ndarray) -> bool:
    """Real numbers (ints, floats, bools as numbers), not complex, strings or objects."""
    return a.dtype.kind in "iufb"


__all__ = ["FilterSettings", "ExternalFilter", "register_filter", "register_class", "registered_class",
           "registered_spec", "name_fault", "is_spec", "NAME_PATTERN", "RESERVED_NAMES", "MAX_POSE"]
