"""Trajectories in standard formats, so other tools (evo and the like) can read them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path


def write_tum(path, t, pos, quat_wxyz) -> Path:
    """TUM format: one line ``t x y z qx qy qz qw`` per pose (s, m, unit quaternion)."""
    q = np.asarray(quat_wxyz)
    rows = np.column_stack([t, pos, q[:, 1], q[:, 2], q[:, 3], q[:, 0]])
    path = Path(path)
    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, fmt="%.9f", header="t x y z qx qy qz qw", comments="# ")
    return path
