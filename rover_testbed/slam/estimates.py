"""``Estimates``: what a filter produced from a Run, in one shape for every filter.

Per filter step k (every ``period`` s, after that step's camera frames):

=======================  ==========  ====================================================
field                    shape       meaning
=======================  ==========  ====================================================
t                        (K,)        step time (s, Run clock)
pose                     (K, 6)      [x, y, z, roll, pitch, yaw] of the rover in G (m, rad)
pose_cov                 (K, 6, 6)   its covariance
landmarks_in_state       (K,)        landmarks in the filtered state in step k: the most
                                     any of its frames' updates worked on (a submap
                                     that joins in the step counts at its full size)
features_added           (K,)        cumulative features counter (below) after step k
readings_used            (K,)        cumulative readings that entered the state
step_wall_time           (K,)        wall time spent on step k, its frames included (s)
landmark_ids             (N,)        ids of the landmarks estimated at the end
landmark_pos             (N, 3)      their positions in G (m)
landmark_cov             (N, 3, 3)   their covariances
seen_frame               (S,)        camera frame (index into the Run's ``cam_t``) ...
seen_landmark            (S,)        ... a landmark it read (or, after a join, any) ...
seen_pos                 (S, 3)      ... its position in G right after that frame (m)
seen_cov                 (S, 3, 3)   ... and its covariance then
=======================  ==========  ====================================================

The ``seen_*`` rows are the map as the filter held it during the run (for a recording
that shows the map converge): after every frame, the estimates of the landmarks that
frame read (for a submap filter, after a join, of every landmark of the global map too),
frame by frame in order (``current_landmarks`` of the filters).

**Cumulative features counter** (``features_added``, Fig. 14 / Table 2 "features in
state"): the running count of landmark insertions into the filter's state vector, i.e.
of augmentations (Eqs. (29)-(31)). Every time a landmark's 3-D position is appended to a
state vector (global map or a local submap) the counter goes up by one; it never goes
down (fusing or dropping duplicates does not subtract). For standard EKF-SLAM with known
association it equals the number of distinct landmarks seen so far; a submap filter that
re-initialises a landmark in each submap counts it once per submap. ``landmarks_in_state``
is the instantaneous state size, the other curve one may want for Fig. 14.

Meta: ``filter_name``, ``settings`` (the filter's settings as a dict), ``diverged`` with
``message``, ``rejected_readings`` (gate rejections), ``run_seed``, ``run_world_seed`` and
``run_fingerprint`` (of the Run it was made from), ``package_version``, ``label_of`` (the
filter's own name where ``filter_name`` is a ``slam --label``, else None), and for a user's
filter ``filter_source``: ``{"spec": its absolute FILE.py:Class or module:Class, "sha256":
of the file its class is in, "packages": {distribution: version} of the installed packages
its code imports}`` (which version of the code made it; None for a built-in; Estimates
written before "packages" was recorded lack it).
A diverged result holds the steps before the failure.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError, expect_instance, expect_path
from ..export import write_tum
from ..geometry import euler_to_quat
from ..npzfile import ESTIMATES_KIND, check_meta, read_npz, validate_arrays, write_npz

FORMAT_VERSION = 2  # 2: the per-frame landmark record (seen_*); version 1 files load without it
# field -> (dtype kind, trailing shape, length group)
_SCHEMA = {
    "t": ("f", (), "K"),
    "pose": ("f", (6,), "K"),
    "pose_cov": ("f", (6, 6), "K"),
    "landmarks_in_state": ("i", (), "K"),
    "features_added": ("i", (), "K"),
    "readings_used": ("i", (), "K"),
    "step_wall_time": ("f", (), "K"),
    "landmark_ids": ("i", (), "N"),
    "landmark_pos": ("f", (3,), "N"),
    "landmark_cov": ("f", (3, 3), "N"),
    "seen_frame": ("i", (), "S"),
    "seen_landmark": ("i", (), "S"),
    "seen_pos": ("f", (3,), "S"),
    "seen_cov": ("f", (3, 3), "S"),
}
_REMAKE = "make a new one with `rover-testbed slam RUN --out FILE`"
# a filter's name, as Estimates, reports and recordings use it (a user's filter, slam --label)
NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,39}")
# the recording's own entities under world/ (viz/recording.py): a filter's would overwrite them
RESERVED_NAMES = frozenset({"truth", "landmarks", "readings", "terrain", "planned_path", "chi2_95"})
MAX_POSE = 1e7  # m or rad: a pose beyond this has diverged (the scenarios' coordinates stay within it)
MAX_ESTIMATE = 10 * MAX_POSE  # m or rad: beyond it, a filter had diverged before it could have written them
_META = ("format_version", "kind", "filter_name", "settings", "diverged", "message", "rejected_readings")


@dataclass
class Estimates:
    """A filter's output over a Run (see module doc for every field)."""

    filter_name: str
    t: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    landmarks_in_state: np.ndarray
    features_added: np.ndarray
    readings_used: np.ndarray
    step_wall_time: np.ndarray
    landmark_ids: np.ndarray
    landmark_pos: np.ndarray
    landmark_cov: np.ndarray
    settings: dict = field(default_factory=dict)
    diverged: bool = False
    message: str = ""
    rejected_readings: int = 0
    run_seed: int | None = None
    run_world_seed: int | None = None
    run_fingerprint: str | None = None
    package_version: str = __version__
    filter_source: dict | None = None
    label_of: str | None = None  # the filter's own name, where filter_name is a label (slam --label)
    seen_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    seen_landmark: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    seen_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    seen_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))

    @property
    def features_in_state_cumulative(self) -> int:
        """Final value of the cumulative features counter (0 for no steps)."""
        return int(self.features_added[-1]) if len(self.features_added) else 0

    @property
    def wall_time(self) -> float:
        """Total filter wall time (s)."""
        return float(np.sum(self.step_wall_time))

    def arrays(self) -> dict:
        return {k: getattr(self, k) for k in _SCHEMA}

    def meta(self) -> dict:
        return {"format_version": FORMAT_VERSION, "kind": ESTIMATES_KIND, "filter_name": self.filter_name,
                "settings": self.settings, "diverged": bool(self.diverged), "message": self.message,
                "rejected_readings": int(self.rejected_readings), "run_seed": self.run_seed,
                "run_world_seed": self.run_world_seed, "run_fingerprint": self.run_fingerprint,
                "package_version": self.package_version, "filter_source": self.filter_source,
                "label_of": self.label_of}

    def save(self, path) -> Path:
        """Write to ``path`` (.npz) atomically; returns the path."""
        path = expect_path(path, "Estimates.save", ".npz")
        validate_arrays(_SCHEMA, self.arrays(), str(path), _REMAKE)
        return write_npz(path, self.meta(), self.arrays())

    def to_tum(self, path) -> Path:
        """Trajectory in TUM format ``t x y z qx qy qz qw`` (one line per step), atomic."""
        return write_tum(path, self.t, self.pose[:, :3], euler_to_quat(self.pose[:, 3:6]).reshape(-1, 4))


def expect_run_and_estimates(run, estimates, what: str, one: bool = False, matching: str | None = None):
    """For the Python API: ``run`` a Run and ``estimates`` an Estimates (``one``) or a list
    of them (a single one given for a list is refused: ``[est]``), each made from ``run``
    (:func:`check_matches_run`, its message led by ``matching``, else ``what``); returns
    the estimates (a list, unless ``one``). InputError, naming ``what``, otherwise."""
    from ..run import expect_run

    expect_run(run, f"{what}: run")
    hint = "load_estimates(path), or run_filter(run, name)"
    if one:
        out = [expect_instance(estimates, Estimates, f"{what}: estimates", hint)]
    elif isinstance(estimates, (Estimates, str, bytes)) or not hasattr(estimates, "__iter__"):
        raise InputError(f"{what}: estimates must be a list of Estimates (one: [est]; {hint}), got "
                         f"{type(estimates).__name__}")
    else:
        out = list(estimates)
        for i, e in enumerate(out):
            expect_instance(e, Estimates, f"{what}: estimates[{i}]", hint)
    for e in out:
        check_matches_run(e, run, f"{matching or what}: Estimates of '{e.filter_name}'")
    return out[0] if one else out


def load_estimates(path, run_hint: str = "pass it to `rover-testbed slam` instead") -> Estimates:
    """Load and validate an Estimates file; any problem raises InputError (one line).
    ``run_hint``: what to do with a Run given instead, for the message."""
    path = expect_path(path, "load_estimates")
    meta, data = read_npz(path, "Estimates", _REMAKE)
    if meta.get("kind") != ESTIMATES_KIND:
        raise InputError(f"{path}: not an Estimates file (is it a Run? {run_hint})")
    schema = _SCHEMA
    if meta.get("format_version") == 1:  # before the per-frame landmark record
        schema = {k: v for k, v in _SCHEMA.items() if not k.startswith("seen_")}
        meta = dict(meta, format_version=FORMAT_VERSION)
    check_meta(meta, path, "Estimates", _REMAKE, _META, FORMAT_VERSION)
    validate_arrays(schema, data, str(path), _REMAKE)
    if np.any(np.diff(data["t"]) <= 0):
        raise InputError(f"{path}: its times 't' do not increase; the file is corrupt, {_REMAKE}")
    for name in ("pose", "landmark_pos", "seen_pos"):  # a filter's numbers beyond any map have diverged
        if name in data and len(data[name]) and np.max(np.abs(data[name])) > MAX_ESTIMATE:
            raise InputError(f"{path}: '{name}' holds values beyond {MAX_ESTIMATE:g} (m or rad); the file is corrupt, "
                             f"{_REMAKE}")
    name = meta.get("filter_name")
    if not (isinstance(name, str) and NAME_PATTERN.fullmatch(name)):
        raise InputError(f"{path}: its filter name {name!r} is not a filter's (a letter, then up to 39 letters, "
                         f"digits, '_' or '-'); the file is corrupt, {_REMAKE}")

    def seed(key):
        v = meta.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise ValueError(f"{key} = {v!r}")
        return v

    try:
        if not isinstance(meta["settings"], dict) or not isinstance(meta["rejected_readings"], int):
            raise ValueError("settings or rejected_readings")
        if not isinstance(meta["diverged"], bool):
            raise ValueError(f"diverged = {meta['diverged']!r}")
        source = meta.get("filter_source")
        if source is not None and not _is_filter_source(source):
            raise ValueError(f"filter_source = {source!r}")
        label_of = meta.get("label_of")
        if label_of is not None and not isinstance(label_of, str):
            raise ValueError(f"label_of = {label_of!r}")
        fingerprint = meta.get("run_fingerprint")
        if fingerprint is not None and not isinstance(fingerprint, str):
            raise ValueError(f"run_fingerprint = {fingerprint!r}")
        return Estimates(
            filter_name=str(meta["filter_name"]), settings=dict(meta["settings"]), diverged=bool(meta["diverged"]),
            message=str(meta["message"]), rejected_readings=int(meta["rejected_readings"]),
            run_seed=seed("run_seed"), run_world_seed=seed("run_world_seed"), run_fingerprint=fingerprint,
            package_version=str(meta.get("package_version", "")), filter_source=source, label_of=label_of,
            **{k: data[k] for k in schema},
        )
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: the meta entry is malformed ({exc}); {_REMAKE}") from None


def check_matches_run(est: Estimates, run, where) -> None:
    """Raise InputError unless ``est`` could have come from ``run``: the same noise seed
    (when recorded), times within the Run, landmark ids the Run has. Figures and
    recordings index the Run with the Estimates, so a mismatch must stop them first."""
    remedy = "pass the Run the filter ran on"
    for what, theirs, ours in (("seed", est.run_seed, run.seed), ("world seed", est.run_world_seed, run.world_seed)):
        if theirs is not None and int(theirs) != int(ours):
            raise InputError(f"{where}: made from a Run with {what} {theirs}, not this Run's {what} {ours}; {remedy}")
    if est.run_fingerprint is not None and est.run_fingerprint != run.fingerprint:
        raise InputError(f"{where}: made from another Run (its scenario or heightmap differs); {remedy}")
    t0, t1 = float(run.truth_t[0]), float(run.truth_t[-1])
    if len(est.t) and (est.t[0] < t0 - 1e-6 or est.t[-1] > t1 + 1e-6):
        raise InputError(f"{where}: its times {est.t[0]:.1f}-{est.t[-1]:.1f} s lie outside the Run's "
                         f"{t0:.1f}-{t1:.1f} s; {remedy}")
    ids = np.concatenate([est.landmark_ids, est.seen_landmark])
    bad = ids[(ids < 0) | (ids >= len(run.landmarks))]
    if len(bad):
        raise InputError(f"{where}: estimates landmark {int(bad[0])}, but the Run has landmarks 0.."
                         f"{len(run.landmarks) - 1}; {remedy}")
    frames = est.seen_frame
    if len(frames) and (frames.min() < 0 or frames.max() >= len(run.cam_t) or np.any(np.diff(frames) < 0)):
        raise InputError(f"{where}: its per-frame landmark record names camera frames the Run does not have "
                         f"(0..{len(run.cam_t) - 1}, in order); {remedy}")


def _is_filter_source(source) -> bool:
    """``{"spec": str, "sha256": str[, "packages": {str: str}]}``."""
    packages = source.get("packages", {}) if isinstance(source, dict) else None
    return (isinstance(source, dict) and all(isinstance(source.get(k), str) for k in ("spec", "sha256"))
            and isinstance(packages, dict) and all(isinstance(k, str) and isinstance(v, str)
                                                   for k, v in packages.items()))
