"""The dataset: one ``Run`` holds the truth, the readings and the scenario of a simulation.

Simulation and estimation meet only here. A Run is saved as a NumPy ``.npz`` archive with
a JSON ``meta`` entry; saving is atomic and loading validates version, fields and shapes.

Streams (times in s from the start of the run, after the rover has settled):

=====================  ==========  =========================================================
field                  shape       meaning
=====================  ==========  =========================================================
truth_t                (T,)        truth times (every IMU tick, 20 Hz, and t = 0)
truth_pos              (T, 3)      chassis origin in the global frame G (m)
truth_quat             (T, 4)      attitude C_R^G as quaternion [w, x, y, z]
truth_euler            (T, 3)      [roll, pitch, yaw] (rad, Z-Y-X), yaw wrapped to [-pi, pi)
truth_vel              (T, 3)      chassis velocity in G (m/s)
truth_omega            (T, 3)      body angular velocity in R, mean over the last tick (rad/s)
truth_wheel_angles     (T, 4)      wheel hinge angles (rad), order of ``WHEELS``
truth_mast             (T, 2)      mast [pan, tilt] (rad)
imu_t                  (K,)        IMU times (20 Hz)
imu_gyro               (K, 3)      gyro, body frame, mean over the 50 ms tick (rad/s)
imu_accel              (K, 3)      accelerometer specific force, body frame, tick mean (m/s^2)
enc_t                  (K,)        encoder times (20 Hz)
enc_angles             (K, 4)      wheel encoder angles (rad), order of ``WHEELS``
mast_t                 (F,)        mast angle reading times (one per camera frame)
mast_angles            (F, 2)      measured mast [pan, tilt] (rad)
cam_t                  (F,)        camera frame times (0.5 Hz)
cam_frame              (M,)        frame index of each reading (into cam_t)
cam_landmark           (M,)        landmark id of each reading (known association)
cam_z                  (M, 3)      reading [range (m), azimuth (rad), elevation (rad)]
landmarks              (N, 3)      true landmark positions in G (m)
path                   (P, 2)      planned path, x-y in G (m)
terrain_heights        (R, C)      terrain height grid (m); row i at y0 + i*res, col j at x0 + j*res
=====================  ==========  =========================================================

``meta`` (JSON) holds ``format_version``, ``package_version``, ``seed``, ``world_seed``,
``scenario_toml`` (the resolved scenario as TOML text), ``geometry`` (r_w, B, wheelbase,
mast offset d, stick length L_a, as read from the compiled MJCF), ``noise`` (the sensor
standard deviations the run was made with, SI units; ``range_ref`` the distance at which a
range SD that grows as the range squared is ``range``, 0 if it does not grow), ``terrain_origin`` [x0, y0] (m) and
``terrain_resolution`` (m), and ``extra``: ``mujoco_version``
(the MuJoCo release that made the Run: another one gives other trajectories),
``numpy_version`` (its noise streams), ``code_sha256`` and ``commit`` (the checkout's code,
:mod:`~.provenance`; commit only where git knows it), ``readings_occluded`` (the readings
in the camera's field of view and range that the terrain hid) and, for a scenario with a
heightmap file, ``heightmap_sha256``; Runs of earlier versions lack some of them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .camera_model import MastGeometry
from .errors import InputError, expect_instance, expect_path, is_finite_number
from .config import MAX_DURATION_S, MAX_NOISE, MAX_SEED
from .npzfile import ESTIMATES_KIND, read_npz, validate_arrays, write_npz
from .terrain import MAX_CELLS, MAX_HEIGHT_M

FORMAT_VERSION = 1
WHEELS = ("front_left", "rear_left", "front_right", "rear_right")

# field name -> (dtype kind, trailing shape, length group). Groups must share a length.
_SCHEMA: dict[str, tuple[str, tuple, str]] = {
    "truth_t": ("f", (), "T"),
    "truth_pos": ("f", (3,), "T"),
    "truth_quat": ("f", (4,), "T"),
    "truth_euler": ("f", (3,), "T"),
    "truth_vel": ("f", (3,), "T"),
    "truth_omega": ("f", (3,), "T"),
    "truth_wheel_angles": ("f", (4,), "T"),
    "truth_mast": ("f", (2,), "T"),
    "imu_t": ("f", (), "K"),
    "imu_gyro": ("f", (3,), "K"),
    "imu_accel": ("f", (3,), "K"),
    "enc_t": ("f", (), "E"),
    "enc_angles": ("f", (4,), "E"),
    "mast_t": ("f", (), "F"),
    "mast_angles": ("f", (2,), "F"),
    "cam_t": ("f", (), "F"),
    "cam_frame": ("i", (), "M"),
    "cam_landmark": ("i", (), "M"),
    "cam_z": ("f", (3,), "M"),
    "landmarks": ("f", (3,), "N"),
    "path": ("f", (2,), "P"),
    "terrain_heights": ("f", None, "-"),
}
_REMAKE = "make a new one with `rover-testbed simulate`"
MAX_RUN_S = MAX_DURATION_S + 60.0  # the longest scenario, with room
_META_KEYS = ("format_version", "package_version", "seed", "world_seed", "scenario_toml",
              "geometry", "noise", "terrain_origin", "terrain_resolution")


_EXTRA_TEXT = ("mujoco_version", "heightmap_sha256", "numpy_version", "code_sha256", "commit")  # strings where present


@dataclass(frozen=True)
class RoverGeometry:
    """Rover dimensions as read from the compiled MJCF (m)."""

    wheel_radius: float
    track_width: float
    wheelbase: float
    mast_offset: tuple[float, float, float]
    stick_length: float

    @property
    def mast(self) -> MastGeometry:
        return MastGeometry(tuple(self.mast_offset), self.stick_length)


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations the readings were made with (SI units: m, rad, m/s^2, rad/s)."""

    gyro: float
    accel: float
    encoder: float
    mast: float
    range: float
    azimuth: float
    elevation: float
    range_ref: float = 0.0  # m; 0: the range SD is ``range`` at any range; d > 0: range x (r / d)^2 (stereo)


MAX_ROVER_M = 1e3  # no rover dimension is larger (m): a bound for a Run file's geometry


@dataclass
class Run:
    """A simulated run: truth, readings and the scenario that made them (see module doc)."""

    truth_t: np.ndarray
    truth_pos: np.ndarray
    truth_quat: np.ndarray
    truth_euler: np.ndarray
    truth_vel: np.ndarray
    truth_omega: np.ndarray
    truth_wheel_angles: np.ndarray
    truth_mast: np.ndarray
    imu_t: np.ndarray
    imu_gyro: np.ndarray
    imu_accel: np.ndarray
    enc_t: np.ndarray
    enc_angles: np.ndarray
    mast_t: np.ndarray
    mast_angles: np.ndarray
    cam_t: np.ndarray
    cam_frame: np.ndarray
    cam_landmark: np.ndarray
    cam_z: np.ndarray
    landmarks: np.ndarray
    path: np.ndarray
    terrain_heights: np.ndarray
    geometry: RoverGeometry
    noise: SensorNoise
    seed: int
    world_seed: int
    scenario_toml: str
    terrain_origin: tuple[float, float]
    terrain_resolution: float
    package_version: str = ""
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)

    # -- convenience ------------------------------------------------------------------
    @property
    def truth_pose(self) -> np.ndarray:
        """(T, 6) true pose ``[x, y, z, roll, pitch, yaw]``."""
        return np.hstack([self.truth_pos, self.truth_euler])

    @property
    def start_time(self) -> float:
        """Time of the first truth sample (s): where the filters start."""
        return float(self.truth_t[0])

    @property
    def start_pose(self) -> np.ndarray:
        """(6,) the true pose at the start: the known initial pose the filters start from
        (as a user's filter does, from its :class:`~.slam.sensor_log.SensorLog`)."""
        return np.r_[self.truth_pos[0], self.truth_euler[0]].astype(float)

    @property
    def duration(self) -> float:
        return float(self.truth_t[-1])

    @functools.cached_property
    def scenario(self):
        """The :class:`~.config.Scenario` the Run was made from, parsed from its text
        (InputError if that does not parse)."""
        from .config import parse_scenario

        return parse_scenario(self.scenario_toml, "run", check=False)

    @property
    def camera_fov(self) -> tuple[float, float]:
        """The camera's full (horizontal, vertical) field of view (rad), as a filter's
        :class:`~.slam.sensor_log.SensorLog` has it."""
        return self.scenario.camera.fov_rad

    @property
    def camera_range(self) -> tuple[float, float]:
        """The camera's (min, max) range (m), as a filter's SensorLog has it."""
        return self.scenario.camera.range_limits

    @property
    def fingerprint(self) -> str:
        """A short hash of the scenario the Run was made from (its seeds included, and its
        heightmap file's contents where it has one): Estimates record it, so they can be
        matched to their Run."""
        import hashlib

        text = self.scenario_toml
        if self.extra.get("heightmap_sha256"):  # a Run from before it was recorded keeps its fingerprint
            text += f"\nheightmap_sha256 = {self.extra['heightmap_sha256']!r}"
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def frame_readings(self, k: int):
        """``(landmark_ids, z)`` of camera frame ``k``."""
        sel = self.cam_frame == k
        return self.cam_landmark[sel], self.cam_z[sel]

    # -- file I/O -----------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in _SCHEMA}

    def meta(self) -> dict:
        return {
            "format_version": self.format_version,
            "package_version": self.package_version,
            "seed": self.seed,
            "world_seed": self.world_seed,
            "scenario_toml": self.scenario_toml,
            "geometry": {k.name: getattr(self.geometry, k.name) for k in fields(RoverGeometry)},
            "noise": {k.name: getattr(self.noise, k.name) for k in fields(SensorNoise)},
            "terrain_origin": list(self.terrain_origin),
            "terrain_resolution": self.terrain_resolution,
            "extra": self.extra,
        }

    def save(self, path) -> Path:
        """Write the Run to ``path`` (.npz) atomically; returns the path."""
        path = expect_path(path, "Run.save", ".npz")
        validate_arrays(_SCHEMA, self.arrays(), str(path), _REMAKE)
        return write_npz(path, self.meta(), self.arrays())


def _check_consistency(data: dict, where: str) -> None:
    """What the schema cannot say: times run forward, the true attitude's quaternions are
    unit, and readings refer to camera frames and landmarks that exist."""
    for name in ("truth_t", "imu_t", "enc_t"):
        if len(data[name]) < 2:
            raise InputError(f"{where}: '{name}' holds {len(data[name])} samples, at least 2 are needed; "
                             f"the file is corrupt, {_REMAKE}")
    for name in ("truth_t", "imu_t", "enc_t", "cam_t", "mast_t"):
        if np.any(np.diff(data[name]) <= 0):
            raise InputError(f"{where}: '{name}' does not increase; the file is corrupt, {_REMAKE}")
    t0, t1 = float(data["truth_t"][0]), float(data["truth_t"][-1])
    if not (0.0 <= t0 and t1 <= MAX_RUN_S):
        raise InputError(f"{where}: 'truth_t' spans {t0:.6g} to {t1:.6g} s, not within 0 to {MAX_RUN_S:g} s; "
                         f"the file is corrupt, {_REMAKE}")
    for name in ("imu_t", "enc_t", "cam_t", "mast_t"):  # every reading within the truth's span
        t = data[name]
        if len(t) and (t[0] < t0 - 1e-6 or t[-1] > t1 + 1e-6):
            raise InputError(f"{where}: '{name}' spans {t[0]:.6g} to {t[-1]:.6g} s, outside the truth's {t0:.6g} to "
                             f"{t1:.6g} s; the file is corrupt, {_REMAKE}")
    rows, cols = data["terrain_heights"].shape  # at least 2 x 2: the schema checked it
    if (rows - 1) * (cols - 1) > MAX_CELLS:
        raise InputError(f"{where}: 'terrain_heights' holds {rows} x {cols} heights, more than a terrain's "
                         f"{MAX_CELLS} cells; the file is corrupt, {_REMAKE}")
    if np.max(np.abs(data["terrain_heights"])) > MAX_HEIGHT_M:
        raise InputError(f"{where}: 'terrain_heights' holds heights beyond +-{MAX_HEIGHT_M:g} m; the file is corrupt, "
                         f"{_REMAKE}")
    norm = np.linalg.norm(data["truth_quat"], axis=1)
    off = np.flatnonzero(np.abs(norm - 1.0) > 1e-6)
    if len(off):
        i = int(off[0])
        raise InputError(f"{where}: 'truth_quat' row {i} has norm {norm[i]:.6g}, not 1 (a unit quaternion); "
                         f"the file is corrupt, {_REMAKE}")
    for name, limit, of in (("cam_frame", len(data["cam_t"]), "camera frames"),
                            ("cam_landmark", len(data["landmarks"]), "landmarks")):
        ids = data[name]
        if len(ids) and (ids.min() < 0 or ids.max() >= limit):
            raise InputError(f"{where}: '{name}' refers to {of} outside 0..{limit - 1}; the file is corrupt, {_REMAKE}")


def expect_run(run, what: str) -> "Run":
    """``run``, for the Python API's arguments: InputError (naming ``what``) unless it is a
    Run."""
    return expect_instance(run, Run, what, "load_run(path), or simulate(scenario)")


def load_run(path, estimates_hint: str = "give the Run it was made from") -> Run:
    """Load and validate a Run; any problem raises InputError with one clear line.
    ``estimates_hint``: what to do with an Estimates file given instead, for the message."""
    path = expect_path(path, "load_run")
    meta, data = read_npz(path, "Run", _REMAKE, _META_KEYS, FORMAT_VERSION,
                          other_kinds={ESTIMATES_KIND: f"an Estimates file, not a Run; {estimates_hint}"})
    validate_arrays(_SCHEMA, data, str(path), _REMAKE)
    _check_consistency(data, str(path))
    try:
        geometry = RoverGeometry(**{**meta["geometry"], "mast_offset": tuple(meta["geometry"]["mast_offset"])})
        noise = SensorNoise(**meta["noise"])
        numbers = [getattr(geometry, f.name) for f in fields(RoverGeometry) if f.name != "mast_offset"]
        numbers += list(geometry.mast_offset) + [getattr(noise, f.name) for f in fields(SensorNoise)]
        if len(geometry.mast_offset) != 3 or not all(is_finite_number(v) for v in numbers):
            raise ValueError("geometry and noise must hold finite numbers (mast_offset: 3 of them)")
        sizes = [getattr(geometry, f.name) for f in fields(RoverGeometry) if f.name != "mast_offset"]
        if not (all(0 < v <= MAX_ROVER_M for v in sizes) and all(abs(v) <= MAX_ROVER_M for v in geometry.mast_offset)):
            raise ValueError(f"the rover's sizes must be within 0 to {MAX_ROVER_M:g} m (its wheels, track, "
                             "wheelbase and stick larger than 0)")
        levels = {f.name: getattr(noise, f.name) for f in fields(SensorNoise)}
        if not all(0 <= v <= MAX_NOISE for v in levels.values()):
            raise ValueError(f"noise levels must be within 0 to {MAX_NOISE:g} (SI), not {levels}")
        seeds = meta["seed"], meta["world_seed"]
        if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_SEED for v in seeds):
            raise ValueError(f"seed and world_seed must be integers within 0 to 2^63 - 1, not {seeds}")
        origin, resolution = tuple(float(v) for v in meta["terrain_origin"]), float(meta["terrain_resolution"])
        if not (isinstance(meta["scenario_toml"], str) and len(origin) == 2 and max(map(abs, origin)) <= 1e8
                and 1e-6 <= resolution <= 1e8):  # far wider than any scenario validate() accepts
            raise ValueError("scenario_toml, terrain_origin (within 1e8 m) or terrain_resolution (1e-6 to 1e8 m)")
        extra = meta.get("extra", {})
        if not isinstance(extra, dict) or not all(isinstance(extra.get(k, ""), str) for k in _EXTRA_TEXT):
            raise ValueError(f"extra must be a table, its {', '.join(_EXTRA_TEXT)} strings")
    except (TypeError, KeyError, ValueError) as exc:
        raise InputError(f"{path}: the meta entry is malformed ({type(exc).__name__}: {exc}); {_REMAKE}") from None
    return Run(
        **{k: data[k] for k in _SCHEMA},
        geometry=geometry,
        noise=noise,
        seed=seeds[0],
        world_seed=seeds[1],
        scenario_toml=meta["scenario_toml"],
        terrain_origin=origin,
        terrain_resolution=resolution,
        package_version=meta["package_version"],
        format_version=meta["format_version"],
        extra=extra,
    )
