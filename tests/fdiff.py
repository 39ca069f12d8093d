"""Test helpers: central finite differences and random poses."""

from __future__ import annotations

import numpy as np

from rover_testbed.geometry import wrap_angle


def numeric_jacobian(f, x, eps=1e-6, angle_rows=()):
    """Central-difference Jacobian of ``f`` at ``x``; rows in ``angle_rows`` are wrapped."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        diff = np.asarray(f(x + d), dtype=float) - np.asarray(f(x - d), dtype=float)
        rows = list(angle_rows)
        diff[rows] = wrap_angle(diff[rows])
        cols.append(diff / (2 * eps))
    return np.array(cols).T


def random_pose(rng, max_pitch=np.radians(60)):
    """Pose [x, y, z, roll, pitch, yaw] with pitch within +-max_pitch."""
    return np.concatenate([rng.normal(0.0, 5.0, 3), [rng.uniform(-np.pi, np.pi), rng.uniform(-max_pitch, max_pitch),
                                                      rng.uniform(-np.pi, np.pi)]])
