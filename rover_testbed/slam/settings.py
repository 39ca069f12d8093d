"""Filter settings: dataclasses in SI units, built from a mapping with clear errors.

Human-facing files may use degrees; converting them is the config loader's job, at the
edge. Inside, every angle is in rad and every SD in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Mapping

from ..errors import InputError, is_finite_number, plain_number


@dataclass(frozen=True)
class EkfSettings:
    """Settings of the standard EKF-SLAM (and the shared parts of the submap filters).

    ``None`` means "take it from the Run's ``noise`` (the SD the readings were made with)".
    """

    period: float = 0.2  # s, filter period (Table 1)
    speed_sd: float = 0.05  # m/s, floor on the encoder-speed SD (wheel slip, see motion.py)
    slip_fraction: float = 0.1  # extra speed SD per unit |v| (slip grows with speed)
    process_pos_sd: float = 0.002  # m/sqrt(s), random-walk process noise on position
    # rad/sqrt(s), random-walk process noise on attitude: the gyro's own noise is the
    # attitude's input noise already; 1e-4 had been the largest term of the attitude
    # covariance (its NEES 1.2 of 3 over 20 worlds), 1e-5 leaves it consistent (README, Table 2)
    process_ang_sd: float = 1e-5
    init_pos_sd: float = 1e-3  # m, SD of the (known) initial position
    init_ang_sd: float = 1e-4  # rad, SD of the (known) initial attitude
    gate_probability: float | None = 0.999  # chi-square gate on the NIS; None: no gate
    gyro_sd: float | None = None  # rad/s per reading
    encoder_sd: float | None = None  # rad per encoder angle reading
    mast_sd: float | None = None  # rad on each of pan and tilt
    range_sd: float | None = None  # m; with a range noise that grows with the range (noise.range_ref), the SD there
    azimuth_sd: float | None = None  # rad
    elevation_sd: float | None = None  # rad

    def validate(self) -> None:
        for f in fields(EkfSettings):  # subclasses check the fields they add
            val = getattr(self, f.name)
            if val is None and f.name in _OPTIONAL:
                continue
            if not is_finite_number(val):
                raise InputError(f"filter setting '{f.name}' = {val!r}: expected a finite number")
            if f.name == "period":
                check_period(val)
            elif not 0 <= val <= MAX_SETTING:
                raise InputError(f"filter setting '{f.name}' = {val!r}: must be within 0 to {MAX_SETTING:g} "
                                 "(SI units: m, rad, s)")
        for name in ANGLE_SDS:
            val = getattr(self, name)
            if val is not None and val > math.pi:
                raise InputError(f"filter setting '{name}' = {val!r}: an angle's SD above pi rad (180 deg) is no "
                                 "uncertainty a linearised filter can carry; use at most pi (the settings are in rad)")
        for name, floor in READING_SD_FLOORS.items():
            val = getattr(self, name)
            if val is not None and val < floor:
                raise InputError(f"filter setting '{name}' = {val!r}: below the {floor:g} (m or rad) a filter needs "
                                 "(a reading without noise makes its innovation covariance singular); use at least "
                                 f"{floor:g}, or none for the Run's own")
        if self.gate_probability is not None and not 0.0 < self.gate_probability < 1.0:
            raise InputError(f"filter setting 'gate_probability' = {self.gate_probability!r}: must be in (0, 1), or none to disable the gate")


# The least noise a filter assumes on a camera or mast reading (no paper equation covers
# noise-free readings: a landmark's first re-observation would have a singular innovation
# covariance); far below the paper's 1 m and 4 deg. A Run's own SD below it is raised to
# it (ekf.py); a setting below it is refused.
RANGE_SD_FLOOR = 1e-3  # m
ANGLE_SD_FLOOR = 1e-4  # rad, on azimuth, elevation and the mast angles
READING_SD_FLOORS = {"range_sd": RANGE_SD_FLOOR, "azimuth_sd": ANGLE_SD_FLOOR, "elevation_sd": ANGLE_SD_FLOOR,
                     "mast_sd": ANGLE_SD_FLOOR}
ANGLE_SDS = ("init_ang_sd", "mast_sd", "azimuth_sd", "elevation_sd")  # rad: at most pi
PERIOD_RANGE_S = (1e-3, 1e4)  # a filter period outside this is a typo, not a design
MAX_SETTING = 1e6  # no SD or fraction in SI units is this large; squares must stay finite
_OPTIONAL = {"gate_probability", "gyro_sd", "encoder_sd", "mast_sd", "range_sd", "azimuth_sd", "elevation_sd"}


def check_period(period) -> None:
    """InputError unless ``period`` (s) is a finite number within PERIOD_RANGE_S."""
    if not is_finite_number(period) or not PERIOD_RANGE_S[0] <= period <= PERIOD_RANGE_S[1]:
        raise InputError(f"filter setting 'period' = {period!r}: must be within {PERIOD_RANGE_S[0]:g} to "
                         f"{PERIOD_RANGE_S[1]:g} s")


def make_settings(cls, settings=None):
    """``settings`` as an instance of dataclass ``cls``: None (defaults), an instance, or a
    mapping of field names (unknown names raise InputError). Validated. A class with a
    ``guarded_settings`` class method (a user's Settings, :mod:`.user_settings`) is built by it."""
    settings = {} if settings is None else settings
    guarded = getattr(cls, "guarded_settings", None)
    return guarded(settings) if guarded is not None else build_settings(cls, settings)


def settings_of_filter(cls, settings=None):
    """:func:`make_settings` where a caller picks a filter by name (``run_filter``,
    ``LiveFilters``): an instance of a subclass of ``cls`` with settings ``cls`` lacks
    (SubmapSettings given to EKF-SLAM) is refused, as a mapping with them is: the Estimates
    would record settings the filter never read. (A filter's own code may hand its
    subclass on: a user's ``Settings(EkfSettings, FilterSettings)`` to ``EkfSlam.from_run``.)"""
    if isinstance(settings, cls) and type(settings) is not cls:
        extra = sorted({f.name for f in fields(settings)} - {f.name for f in fields(cls)})
        if extra:
            raise InputError(f"filter settings {type(settings).__name__}: {', '.join(extra)} is not a setting of this "
                             f"filter ({cls.__name__}); give a {cls.__name__} or a mapping")
    return make_settings(cls, settings)


def build_settings(cls, settings):
    """:func:`make_settings`'s work: ``settings`` (an instance or a mapping) as a validated ``cls``."""
    if isinstance(settings, cls):
        out = settings
    elif isinstance(settings, Mapping):
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise InputError(f"unknown filter setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        try:
            out = cls(**{k: plain_number(v) for k, v in settings.items()})
        except TypeError as exc:  # a user's Settings with a field that has no default
            raise InputError(f"filter settings {cls.__name__}: {exc}") from None
    else:
        raise InputError(f"filter settings must be a mapping or {cls.__name__}, got {type(settings).__name__}")
    out.validate()
    return out
