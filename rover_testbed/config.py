"""Scenario settings as dataclasses, loaded from TOML and validated with clear messages.

A scenario file has top-level keys ``name``, ``description``, ``seed`` (sensor noise),
``world_seed`` (terrain and landmarks), ``duration_s``, ``gravity_m_s2`` and the tables
``[terrain]``, ``[path]``, ``[landmarks]``, ``[mast]``, ``[imu]``, ``[encoders]``,
``[mast_sensor]``, ``[camera]``. Degrees appear only here, where people type them; they
become radians where they are used (e.g. ``sim.sensors.sensor_noise``, ``sim.controller``). Every key is optional; defaults are the paper's
(Table 1). Unknown keys are errors, so a typo never passes silently.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import numbers
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError, is_finite_number, not_a_file, plain_number
from .paths import data_dir, physics_rate_hz, resolved
from .terrain import PARAM_RANGES, check_param



@dataclass
class TerrainConfig:
    """Which terrain: a preset from ``terrains/`` or a user heightmap."""

    preset: str = "paper"
    heightmap: str = ""  # .npy (metres) or 16-bit .png; overrides preset when set
    resolution_m: float = 0.25  # grid spacing of a .npy heightmap
    size_m: list = field(default_factory=list)  # [sx, sy] metric size of a .png heightmap
    height_range_m: list = field(default_factory=list)  # [lo, hi] heights of a .png's 0 and 65535
    center_m: list = field(default_factory=list)  # map centre [x, y]; default: the path's centre
    params: dict = field(default_factory=dict)  # overrides of the preset's generator parameters


@dataclass
class PathConfig:
    """The planned path the rover's own guidance follows (on the true pose)."""

    kind: str = "circle"  # circle | figure8 | waypoints
    start_m: list = field(default_factory=lambda: [100.0, 20.0])  # Table 1 initial x-y
    heading_deg: float = 0.0  # initial heading (0 = +x)
    radius_m: float = 20.0  # circle radius; figure8 lobe radius
    lap_time_s: float = 400.0  # one loop in 400 s (Table 1)
    waypoints_m: list = field(default_factory=list)  # [[x, y], ...] for kind = waypoints
    speed_m_s: float = 0.3  # waypoint-path speed


@dataclass
class LandmarkConfig:
    count: int = 200  # Table 1
    margin_m: float = 25.0  # landmarks lie within this distance of the path's bounding box
    height_m: float = 0.25  # landmark point height above the local ground (a rock top)
    rocks: bool = False  # add visual rock meshes (trimesh) at the landmarks


@dataclass
class MastConfig:
    """Mast scanning schedule: a triangle-wave pan sweep at a fixed tilt."""

    tilt_deg: float = 12.0
    pan_amplitude_deg: float = 150.0
    pan_period_s: float = 40.0


@dataclass
class ImuConfig:
    rate_hz: float = 20.0
    gyro_noise_deg_s: float = 0.02  # Table 1
    accel_noise_m_s2: float = 2.0e-3  # Table 1 ("m/s" in the paper)
    gyro_bias_deg_s: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    accel_bias_m_s2: list = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class EncoderConfig:
    rate_hz: float = 20.0
    noise_deg: float = 0.0  # quantisation-free encoders; slip is the physics' own error


@dataclass
class MastSensorConfig:
    noise_deg: float = 4.0  # Table 1, "SD of RN of control stick"


@dataclass
class CameraConfig:
    rate_hz: float = 0.5  # Table 1
    fov_deg: list = field(default_factory=lambda: [90.0, 60.0])  # [horizontal, vertical]
    range_min_m: float = 0.5
    range_max_m: float = 30.0
    range_noise_m: float = 1.0  # Table 1
    # 0: range_noise_m at any range (Table 1); d > 0: range_noise_m x (range / d)^2, as a
    # stereo pair's disparity noise makes it (a departure from the paper, off by default)
    range_noise_ref_m: float = 0.0
    azimuth_noise_deg: float = 4.0  # Table 1
    elevation_noise_deg: float = 4.0  # departure: the paper has no elevation

    @property
    def fov_rad(self) -> tuple[float, float]:
        """The full (horizontal, vertical) field of view (rad): a reading is within half of each."""
        return math.radians(self.fov_deg[0]), math.radians(self.fov_deg[1])

    @property
    def range_limits(self) -> tuple[float, float]:
        """(min, max) range of a reading (m)."""
        return float(self.range_min_m), float(self.range_max_m)


@dataclass
class Scenario:
    name: str = "paper"
    description: str = ""  # a preset says what it is; a file of yours that does not, nothing
    seed: int = 0
    world_seed: int = 0
    duration_s: float = 400.0
    gravity_m_s2: float = 9.81
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    path: PathConfig = field(default_factory=PathConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    mast: MastConfig = field(default_factory=MastConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    encoders: EncoderConfig = field(default_factory=EncoderConfig)
    mast_sensor: MastSensorConfig = field(default_factory=MastSensorConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def without_noise(self) -> "Scenario":
        """A copy with every sensor noise and bias set to zero."""
        s = copy.deepcopy(self)
        s.imu = dataclasses.replace(self.imu, gyro_noise_deg_s=0.0, accel_noise_m_s2=0.0,
                                    gyro_bias_deg_s=[0.0] * 3, accel_bias_m_s2=[0.0] * 3)
        s.encoders = dataclasses.replace(self.encoders, noise_deg=0.0)
        s.mast_sensor = dataclasses.replace(self.mast_sensor, noise_deg=0.0)
        s.camera = dataclasses.replace(self.camera, range_noise_m=0.0, azimuth_noise_deg=0.0,
                                       elevation_noise_deg=0.0)
        return s

    def to_toml(self) -> str:
        """The scenario as TOML text (what a Run stores; loads back to an equal Scenario)."""
        top, tables = [], []
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v):
                body, sub = [], []
                for g in dataclasses.fields(v):
                    w = getattr(v, g.name)
                    if isinstance(w, dict):
                        if w:
                            sub.append(f"\n[{f.name}.{g.name}]\n"
                                       + "".join(f"{_toml_key(k)} = {_toml_value(x)}\n" for k, x in w.items()))
                    else:
                        body.append(f"{g.name} = {_toml_value(w)}\n")
                tables.append(f"\n[{f.name}]\n" + "".join(body) + "".join(sub))
            else:
                top.append(f"{f.name} = {_toml_value(v)}\n")
        return "".join(top) + "".join(tables)


def _toml_key(k: str) -> str:
    """A TOML key: bare when it can be, else quoted."""
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, numbers.Integral):  # numpy's too
        return str(int(v))
    if isinstance(v, numbers.Real):
        return repr(float(v))
    if isinstance(v, str):  # a TOML basic string: JSON's escapes are TOML's, DEL aside
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _build(cls, data: dict, where: str):
    """Instantiate dataclass ``cls`` from a TOML table, checking names and types."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a table, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in known:
            raise InputError(f"{where}.{key}: unknown setting; known ones are {', '.join(known)}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, f"{where}.{key}" if where else key)
            continue
        kwargs[key] = _coerce(value, default, f"{where}.{key}" if where else key)
    return cls(**kwargs)


def _coerce(value, default, where: str):
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise InputError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, list):
            raise InputError(f"{where}: expected a list, got {value!r}")
        return value
    if isinstance(default, dict):
        if not isinstance(value, dict):
            raise InputError(f"{where}: expected a table, got {value!r}")
        return value
    return value


def _check_numbers(where: str, values, *, n: int | None = None, limit: float = 1e7):
    """``values``: ``n`` finite numbers of magnitude <= ``limit`` (1e7 m: map-grid coordinates
    such as UTM fit)."""
    if n is not None and len(values) != n:
        raise InputError(f"{where}: expected {n} numbers, got {len(values)}")
    for v in values:
        if not is_finite_number(v):
            raise InputError(f"{where}: expected numbers, got {v!r}")
        if abs(v) > limit:
            raise InputError(f"{where}: {v} is out of range; use values within +-{limit:g}")


MIN_DURATION_S = 1.0  # a few filter periods and a camera frame's worth of readings
MAX_DURATION_S = 86400.0  # a day of driving: about 8 min to simulate, a few GB at most
MAX_LANDMARKS = 100_000
MAX_SEED = 2**63 - 1  # numpy's generators take any non-negative int; a Run stores it as int64
MAX_SEEDS = 10_000  # seeds in one table2 or stress request: a few seconds each on the paper scenario
MAX_GRAVITY_M_S2 = 100.0
MAX_RANGE_M = 1e3  # a camera's range limit (the paper gives none; the default is 30 m)
MAX_NOISE = 1e3  # any noise level or bias, in its own unit (m, deg, deg/s, m/s^2)
MIN_PATH_SPEED_M_S, MAX_PATH_SPEED_M_S = 1e-3, 2.0  # the planned speed; the paper drives 0.31


def _plain_numbers(obj) -> None:
    """Turn numpy numbers and arrays (and tuples) in the (nested) dataclass ``obj`` into
    Python's numbers and lists, in place: a Run stores the scenario's values as JSON and
    TOML, which know only Python's."""
    def plain(v):
        if getattr(v, "ndim", 0) >= 1 and hasattr(v, "tolist"):  # a numpy array: [x, y], [[x, y], ...]
            v = v.tolist()
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return plain_number(v)

    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            _plain_numbers(v)
        else:
            setattr(obj, f.name, plain(v))


def _check_types(obj, where: str = "") -> None:
    """Each field of the (nested) dataclass ``obj`` of its default's type, as a scenario
    file's are checked (:func:`_coerce`): a Scenario built in Python gets the file's one-line
    errors, not a TypeError. Nothing is changed (an integer where a number goes stays one:
    the caller's scenario, and the text of it a Run or a stress plan stores, are as given)."""
    default = type(obj)()
    for f in dataclasses.fields(obj):
        v, d = getattr(obj, f.name), getattr(default, f.name)
        key = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(d):
            if not isinstance(v, type(d)):
                raise InputError(f"{key}: expected a {type(d).__name__}, got {type(v).__name__}")
            _check_types(v, key)
        else:
            _coerce(v, d, key)


def validate(s: Scenario) -> Scenario:
    """Check types and ranges; raise InputError naming the field and the fix. numpy numbers
    become Python's (in place)."""
    _plain_numbers(s)
    _check_types(s)

    def positive(where, v):
        if not v > 0:
            raise InputError(f"{where}: must be > 0, got {v}; give a positive value")

    def nonneg(where, v):
        if not v >= 0:
            raise InputError(f"{where}: must be >= 0, got {v}; noise levels are standard deviations")
        if v > MAX_NOISE:
            raise InputError(f"{where}: {v} is beyond any sensor's; use <= {MAX_NOISE:g}")

    def within(where, v, lo, hi, unit=""):
        if not lo <= v <= hi:
            raise InputError(f"{where}: must be within {lo:g} to {hi:g}{unit}, got {v}")

    for name in ("seed", "world_seed"):
        if not 0 <= getattr(s, name) <= MAX_SEED:
            raise InputError(f"{name}: must be within 0 to 2^63 - 1, got {getattr(s, name)}")
    if not MIN_DURATION_S <= s.duration_s <= MAX_DURATION_S:
        raise InputError(f"duration_s: must be within {MIN_DURATION_S:g} to {MAX_DURATION_S:g} s, got {s.duration_s}")
    positive("gravity_m_s2", s.gravity_m_s2)
    if s.gravity_m_s2 > MAX_GRAVITY_M_S2:
        raise InputError(f"gravity_m_s2: {s.gravity_m_s2} is beyond any planet's; use <= {MAX_GRAVITY_M_S2:g}")
    physics = physics_rate_hz()
    if s.imu.rate_hz > physics:
        raise InputError(f"imu.rate_hz: {s.imu.rate_hz} Hz is above the {physics:g} Hz physics rate; use <= {physics:g}")
    within("imu.rate_hz", s.imu.rate_hz, 1.0, physics, " Hz")
    within("camera.rate_hz", s.camera.rate_hz, 0.01, physics, " Hz")
    positive("encoders.rate_hz", s.encoders.rate_hz)
    if s.duration_s * s.imu.rate_hz < 2:
        raise InputError(f"duration_s: {s.duration_s} s holds fewer than 2 IMU readings at {s.imu.rate_hz} Hz; "
                         "make it longer")
    if abs(physics / s.imu.rate_hz - round(physics / s.imu.rate_hz)) > 1e-9:
        raise InputError(f"imu.rate_hz: {s.imu.rate_hz} Hz must divide the {physics:g} Hz physics rate (e.g. 10, 20, 50)")
    ticks = s.duration_s * s.imu.rate_hz
    if abs(ticks - round(ticks)) > 1e-6:  # in ticks: the simulation would round it to one, unsaid
        raise InputError(f"duration_s: {s.duration_s} s is not a whole number of IMU ticks ({1 / s.imu.rate_hz:g} s at "
                         f"{s.imu.rate_hz:g} Hz); use {math.floor(ticks) / s.imu.rate_hz:.12g} or "
                         f"{math.ceil(ticks) / s.imu.rate_hz:.12g}")
    if s.encoders.rate_hz != s.imu.rate_hz:
        raise InputError(f"encoders.rate_hz: must equal imu.rate_hz ({s.imu.rate_hz}); both are sampled on the IMU tick")
    ratio = s.imu.rate_hz / s.camera.rate_hz
    if s.camera.rate_hz > s.imu.rate_hz or abs(ratio - round(ratio)) > 1e-9:
        raise InputError(f"camera.rate_hz: {s.camera.rate_hz} Hz must divide imu.rate_hz ({s.imu.rate_hz} Hz)")
    nonneg("imu.gyro_noise_deg_s", s.imu.gyro_noise_deg_s)
    nonneg("imu.accel_noise_m_s2", s.imu.accel_noise_m_s2)
    for name in ("gyro_bias_deg_s", "accel_bias_m_s2"):
        _check_numbers(f"imu.{name}", getattr(s.imu, name), n=3, limit=MAX_NOISE)
    nonneg("encoders.noise_deg", s.encoders.noise_deg)
    nonneg("mast_sensor.noise_deg", s.mast_sensor.noise_deg)
    for where, v in (("mast_sensor.noise_deg", s.mast_sensor.noise_deg),
                     ("camera.azimuth_noise_deg", s.camera.azimuth_noise_deg),
                     ("camera.elevation_noise_deg", s.camera.elevation_noise_deg)):
        if v > 180.0:  # the filters take it as their SD, which an angle's cannot exceed (slam/settings.py)
            raise InputError(f"{where}: {v} deg is no angle's SD; use <= 180")
    c = s.camera
    nonneg("camera.range_noise_m", c.range_noise_m)
    if c.range_noise_ref_m != 0:  # 0: off; below 0.1 m every range noise would be enormous
        within("camera.range_noise_ref_m (0 for a range noise the same at any range)", c.range_noise_ref_m, 0.1,
               MAX_RANGE_M, " m")
    nonneg("camera.azimuth_noise_deg", c.azimuth_noise_deg)
    nonneg("camera.elevation_noise_deg", c.elevation_noise_deg)
    _check_numbers("camera.fov_deg", c.fov_deg, n=2)
    if not (0 < c.fov_deg[0] < 360 and 0 < c.fov_deg[1] < 180):
        raise InputError(f"camera.fov_deg: {c.fov_deg} must be within (0, 360) x (0, 180) degrees")
    within("camera.range_min_m", c.range_min_m, 0.0, MAX_RANGE_M, " m")
    within("camera.range_max_m", c.range_max_m, 0.0, MAX_RANGE_M, " m")
    if not c.range_max_m > c.range_min_m:
        raise InputError(f"camera.range_max_m: must exceed range_min_m ({c.range_min_m}), got {c.range_max_m}")
    p = s.path
    if p.kind not in ("circle", "figure8", "waypoints"):
        raise InputError(f"path.kind: unknown path '{p.kind}'; use circle, figure8 or waypoints")
    _check_path_keys(p)  # before the ranges: a key that has no effect is to be removed, not corrected
    _check_numbers("path.start_m", p.start_m, n=2)
    if not abs(p.heading_deg) <= 360:
        raise InputError(f"path.heading_deg: must be within [-360, 360], got {p.heading_deg}")
    within("path.radius_m", p.radius_m, 1.0, 1e4, " m")
    within("path.lap_time_s", p.lap_time_s, 1.0, 1e6, " s")
    within("path.speed_m_s", p.speed_m_s, MIN_PATH_SPEED_M_S, MAX_PATH_SPEED_M_S, " m/s")
    laps = {"circle": 2.0, "figure8": 4.0}  # path length over pi R
    if p.kind in laps:
        speed = laps[p.kind] * math.pi * p.radius_m / p.lap_time_s
        if not MIN_PATH_SPEED_M_S <= speed <= MAX_PATH_SPEED_M_S:
            raise InputError(f"path.lap_time_s: {p.lap_time_s} s for radius {p.radius_m} m means {speed:.3g} m/s; "
                             f"the rover drives {MIN_PATH_SPEED_M_S:g} to {MAX_PATH_SPEED_M_S:g} m/s")
    if p.kind == "waypoints":
        if len(p.waypoints_m) < 2:
            raise InputError("path.waypoints_m: a waypoint path needs at least 2 points [[x, y], ...]")
        for i, w in enumerate(p.waypoints_m):
            if not isinstance(w, (list, tuple)):
                raise InputError(f"path.waypoints_m[{i}]: expected [x, y], got {w!r}")
            _check_numbers(f"path.waypoints_m[{i}]", w, n=2)
        points = [p.start_m] + list(p.waypoints_m)  # the rover drives from the start through them
        length = sum(math.dist(a, b) for a, b in zip(points, points[1:]))
        if length < 1.0:
            raise InputError(f"path.waypoints_m: the path from path.start_m through them is {length:.3g} m long; "
                             "the rover needs at least 1 m to drive")
    if not 0 <= s.landmarks.count <= MAX_LANDMARKS:
        raise InputError(f"landmarks.count: must be within 0 to {MAX_LANDMARKS}, got {s.landmarks.count}")
    within("landmarks.margin_m", s.landmarks.margin_m, 0.0, 1e4, " m")
    within("landmarks.height_m", s.landmarks.height_m, 0.0, 100.0, " m")
    within("mast.pan_period_s", s.mast.pan_period_s, 1.0, 1e6, " s")
    if not 0 <= s.mast.pan_amplitude_deg <= 170:
        raise InputError(f"mast.pan_amplitude_deg: {s.mast.pan_amplitude_deg} must be within [0, 170] (joint range)")
    if not -45 <= s.mast.tilt_deg <= 45:
        raise InputError(f"mast.tilt_deg: {s.mast.tilt_deg} must be within [-45, 45] (joint range)")
    t = s.terrain
    _, lo, hi = PARAM_RANGES["resolution_m"]  # a heightmap's grid: the same bounds as a preset's
    within("terrain.resolution_m", t.resolution_m, lo, hi, " m")
    for name in ("center_m", "size_m", "height_range_m"):
        if getattr(t, name):
            _check_numbers(f"terrain.{name}", getattr(t, name), n=2)
    if t.heightmap and t.params:
        raise InputError(f"terrain.params: {', '.join(t.params)} set a preset's generator, but terrain.heightmap "
                         "replaces the preset; remove one of them")
    if t.size_m and not min(t.size_m) > 0:
        raise InputError(f"terrain.size_m: {t.size_m} must be positive [sx, sy] in m")
    if t.height_range_m and not t.height_range_m[0] <= t.height_range_m[1]:
        raise InputError(f"terrain.height_range_m: {t.height_range_m} must be [lo, hi] with lo <= hi, in m")
    _check_heightmap_keys(t)
    for key, value in t.params.items():  # here, before anything writes them (generate() checks them again)
        if key in PARAM_RANGES:
            check_param(f"terrain.params.{key}", value, *PARAM_RANGES[key])
    try:  # a Run stores the scenario as UTF-8 TOML: it must write and read back (no dates, no odd types)
        tomllib.loads(s.to_toml().encode("utf-8").decode("utf-8"))
    except (TypeError, UnicodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"scenario: cannot be stored with a Run ({exc}); use numbers, strings and lists") from None
    except RecursionError:
        raise InputError("scenario: cannot be stored with a Run (a value nested too deeply); use numbers, strings "
                         "and lists") from None
    return s


PATH_KEYS = {"radius_m": ("circle", "figure8"), "lap_time_s": ("circle", "figure8"),
             "waypoints_m": ("waypoints",), "speed_m_s": ("waypoints",)}  # key: the path kinds that use it


def _check_path_keys(p: PathConfig) -> None:
    """Refuse a [path] key the chosen path kind would ignore (:data:`PATH_KEYS`)."""
    default = PathConfig()
    for name, used_by in PATH_KEYS.items():
        if p.kind not in used_by and getattr(p, name) != getattr(default, name):
            raise InputError(f"path.{name}: applies to a {' or '.join(used_by)} path only and has no effect on "
                             f"path.kind = '{p.kind}'; remove it")


HEIGHTMAP_KEYS = {"size_m": ".png", "height_range_m": ".png", "resolution_m": ".npy"}  # key: the file it describes


def _check_heightmap_keys(t: TerrainConfig) -> None:
    """Refuse a [terrain] key the chosen terrain would ignore (:data:`HEIGHTMAP_KEYS`)."""
    kind = Path(t.heightmap).suffix.lower() if t.heightmap else ""
    if kind not in ("", ".png", ".npy"):
        return  # an unknown format: load_heightmap says so
    default = TerrainConfig()
    for name, used_by in HEIGHTMAP_KEYS.items():
        if getattr(t, name) != getattr(default, name) and kind != used_by:
            this = f"a {kind} heightmap" if kind else "a preset"
            # a Run of an earlier version may hold one: removing it gives that Run's terrain again
            own = f" (a preset's own is terrain.params.{name})" if not kind and name in PARAM_RANGES else ""
            raise InputError(f"terrain.{name}: applies to a {used_by} heightmap only and has no effect on {this}; "
                             f"remove it{own}")


def seeded_world(heightmap: bool) -> str:
    """What a world seed seeds, for the reports of a study with a world per seed: a
    scenario on a ``heightmap`` file keeps that ground in every world."""
    if heightmap:
        return "landmarks (the ground is the heightmap file's in every world)"
    return "terrain, rocks and landmarks"


def parse_scenario(text: str, where: str, check: bool = True, name: str | None = None) -> Scenario:
    """Scenario from TOML text; ``where`` names the source in error messages. ``check``:
    also :func:`validate` the ranges (off to read back a saved Run's scenario, which was
    valid when it was made: the ranges may have changed since). ``name``: the scenario's
    name where the text gives none (else the default's, "paper")."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{where}: not valid TOML ({exc})") from None
    except RecursionError:  # thousands of nested brackets
        raise InputError(f"{where}: not a scenario (its values are nested too deeply to read)") from None
    if name is not None:
        data.setdefault("name", name)
    try:
        scenario = _build(Scenario, data, "")
    except InputError as exc:
        raise InputError(f"{where}: {str(exc).lstrip('.')}") from None
    if not check:
        return scenario
    try:
        return validate(scenario)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def scenario_presets() -> dict[str, Path]:
    """Built-in scenario presets: name -> file."""
    return {p.stem: p for p in sorted(data_dir("scenarios").glob("*.toml"))}


def load_scenario(name_or_file: str) -> Scenario:
    """A preset name (``rover-testbed scenarios``) or a path to a ``.toml`` file."""
    if not isinstance(name_or_file, (str, os.PathLike)):
        raise InputError(f"scenario: expected a preset name or a .toml path, got {type(name_or_file).__name__}")
    name_or_file = str(name_or_file)
    presets = scenario_presets()
    if name_or_file in presets:
        path = presets[name_or_file]
    else:
        path = Path(name_or_file)
        if path.suffix != ".toml":
            raise InputError(f"--scenario: unknown preset '{name_or_file}'; use one of {', '.join(presets)} or a .toml file")
        if path.is_dir():
            raise InputError(f"--scenario: '{path}' is a folder, not a scenario file")
        if not path.is_file():
            odd = not_a_file(path)
            raise InputError(f"--scenario: '{path}' is {odd}; give a scenario file" if odd else
                             f"--scenario: no such file '{path}'")
    try:
        text = path.read_text(encoding="utf-8")  # TOML is UTF-8, whatever the locale
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read scenario ({exc})") from None
    scenario = parse_scenario(text, str(path), name=path.stem)  # a file that names none: by its file's name
    if scenario.terrain.heightmap and not Path(scenario.terrain.heightmap).is_absolute():
        scenario.terrain.heightmap = str(resolved(path.parent / scenario.terrain.heightmap))
    return scenario
