"""The rover's own guidance on the true pose (not the filters): a path follower for the
wheels and a scanning schedule for the mast."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import MastConfig
from ..geometry import wrap_angle
from ..run import RoverGeometry
from .planned_path import Path2D


@dataclass
class PathFollower:
    """Time-indexed pure pursuit with heading feedback.

    The reference point moves along the path at the path's speed; the rover steers at a
    point ``lookahead`` m ahead of it and speeds up or slows down to keep pace. Skid-steer
    on rough ground turns much less than kinematics says (about 0.55 of the commanded yaw
    rate was measured), so the yaw rate closes the loop on heading.
    """

    path: Path2D
    geometry: RoverGeometry
    lookahead: float = 1.5
    k_heading: float = 1.2
    k_along: float = 0.4
    max_yaw_rate: float = 0.6
    max_accel: float = 0.3  # m/s^2: starts from rest without a jolt

    def command(self, t: float, xy: np.ndarray, yaw: float) -> tuple[float, float]:
        """Forward speed (m/s) and yaw rate (rad/s) at time ``t`` s from true x-y and yaw."""
        s_ref = self.path.speed * t
        ref = self.path.point(s_ref)
        along = float(np.dot(ref - xy, self.path.tangent(s_ref)))
        v = float(np.clip(self.path.speed + self.k_along * along, 0.0, 2.5 * self.path.speed))
        v = min(v, self.max_accel * t)
        if not self.path.loop and s_ref >= self.path.length and np.linalg.norm(ref - xy) < 0.3:
            return 0.0, 0.0
        target = self.path.point(s_ref + self.lookahead)
        desired = math.atan2(target[1] - xy[1], target[0] - xy[0])
        w = float(np.clip(self.k_heading * wrap_angle(desired - yaw), -self.max_yaw_rate, self.max_yaw_rate))
        return v, w

    def wheel_rates(self, v: float, w: float) -> np.ndarray:
        """Eq. (1) inverted: wheel rates (rad/s) [front_left, rear_left, front_right, rear_right]."""
        r, B = self.geometry.wheel_radius, self.geometry.track_width
        left = (v - w * B / 2.0) / r
        right = (v + w * B / 2.0) / r
        return np.array([left, left, right, right])


def mast_schedule(cfg: MastConfig, t) -> np.ndarray:
    """Mast set-point [pan, tilt] (rad) at time ``t`` (s): a triangle-wave pan sweep, fixed
    tilt; for an array of times, one row each (n, 2)."""
    a = math.radians(cfg.pan_amplitude_deg)
    pan = a * (2.0 / math.pi) * np.arcsin(np.sin(2.0 * math.pi * np.asarray(t, dtype=float) / cfg.pan_period_s))
    return np.stack([pan, np.full_like(pan, math.radians(cfg.tilt_deg))], axis=-1)
