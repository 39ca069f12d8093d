"""Planned paths as arc-length-parameterised polylines with a reference speed."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import PathConfig
from ..errors import InputError
from ..terrain import Heightmap


@dataclass
class Path2D:
    """Polyline ``points`` (P, 2) in G (m) travelled at ``speed`` (m/s); ``loop`` paths wrap."""

    points: np.ndarray
    speed: float
    loop: bool

    def __post_init__(self):
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def _wrap(self, s):
        return np.mod(s, self.length) if self.loop else np.clip(s, 0.0, self.length)

    def point(self, s) -> np.ndarray:
        s = self._wrap(s)
        return np.array([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])])

    def tangent(self, s) -> np.ndarray:
        d = self.point(s + 0.05) - self.point(s - 0.05)
        return d / max(np.linalg.norm(d), 1e-12)


def _arc(center, radius, theta0, sweep, n):
    th = theta0 + np.linspace(0.0, sweep, n)
    return np.column_stack([center[0] + radius * np.cos(th), center[1] + radius * np.sin(th)])


def build_path(cfg: PathConfig) -> Path2D:
    """The planned path of a scenario: ``circle`` (one loop in ``lap_time_s``, turning left
    from ``start_m`` at ``heading_deg``), ``figure8`` (a left lobe then a right lobe through
    the start) or ``waypoints`` (from the start through each waypoint at ``speed_m_s``)."""
    start = np.asarray(cfg.start_m, dtype=float)
    h = math.radians(cfg.heading_deg)
    left = np.array([-math.sin(h), math.cos(h)])
    R = cfg.radius_m
    if cfg.kind == "circle":
        pts = _arc(start + R * left, R, h - math.pi / 2, 2 * math.pi, 721)
        return Path2D(pts, 2 * math.pi * R / cfg.lap_time_s, loop=True)
    if cfg.kind == "figure8":
        a = _arc(start + R * left, R, h - math.pi / 2, 2 * math.pi, 721)
        b = _arc(start - R * left, R, h + math.pi / 2, -2 * math.pi, 721)
        return Path2D(np.vstack([a, b[1:]]), 4 * math.pi * R / cfg.lap_time_s, loop=True)
    pts = np.vstack([start, np.asarray(cfg.waypoints_m, dtype=float)])
    return Path2D(pts, cfg.speed_m_s, loop=False)


def check_path_in_map(path: Path2D, hm: Heightmap, margin: float = 3.0) -> None:
    """Raise InputError when the path comes within ``margin`` m of the map's edge."""
    inside = hm.contains(path.points, margin)
    if not np.all(inside):
        bad = path.points[np.argmin(inside)]
        lo = np.asarray(hm.origin)
        hi = lo + np.asarray(hm.size)
        raise InputError(
            f"path: point ({bad[0]:.1f}, {bad[1]:.1f}) m leaves the map x [{lo[0]:.1f}, {hi[0]:.1f}], "
            f"y [{lo[1]:.1f}, {hi[1]:.1f}] (keep {margin} m from the edge); shrink the path, move "
            f"path.start_m or terrain.center_m, or enlarge the terrain's size_m"
        )
