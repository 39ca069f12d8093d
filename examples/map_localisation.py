"""Localisation on a surveyed map: a filter of your own that uses the testbed's prior map.

The pose alone is estimated (6 states), from the odometry as in ``dead_reckoning.py`` and
from the camera's readings of landmarks whose positions come from a surveyed map
(``run.prior_map``: the true map with ``prior_map_sd`` m of error per axis, which the
filter knows). Not the paper's SLAM: the map is not estimated, so its error is not
reduced; it is added to the readings' noise, frame by frame, as if independent (it is
not: the same landmark's error comes back, so with a coarse map the filter is
overconfident). ::

    .venv/bin/rover-testbed run --filters ekf,examples/map_localisation.py:MapLocalisation
    .venv/bin/rover-testbed run --filters examples/map_localisation.py:MapLocalisation \\
        --set maploc.prior_map_sd=0.05

The update stacks a frame's readings: ``z = h(x, m, mast)`` (``rover_testbed.camera_model``)
with ``R = R_z + H_mast R_mast H_mast^T + H_m (sd^2 I) H_m^T``, the mast angles' and the
map's errors carried by their Jacobians (one mast error shared by the frame, one map error
per landmark), and a chi-square gate on each reading's NIS, as the built-in filters'.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from dead_reckoning import DeadReckoning, DeadReckoningSettings  # beside this file
from scipy.linalg import block_diag
from scipy.stats import chi2

from rover_testbed.camera_model import h_jacobians_batch
from rover_testbed.errors import InputError
from rover_testbed.geometry import wrap_angle
from rover_testbed.slam.ekf_core import ReadingNoise
from rover_testbed.slam.settings import ANGLE_SD_FLOOR, RANGE_SD_FLOOR


@dataclasses.dataclass(frozen=True)
class MapLocalisationSettings(DeadReckoningSettings):
    """Dead reckoning's settings, a surveyed map by default (``prior_map_sd`` m, FilterSettings)
    and the gate."""

    prior_map_sd: float | None = 0.5  # m per axis: the map this filter localises on
    gate_probability: float = 0.999  # of the chi-square gate on a frame's NIS

    def validate(self) -> None:
        super().validate()
        if self.prior_map_sd is None:
            raise InputError("filter setting 'prior_map_sd' = none: map localisation needs a map; give its SD in m")
        if not 0.0 < self.gate_probability < 1.0:
            raise InputError(f"filter setting 'gate_probability' = {self.gate_probability!r}: must be in (0, 1)")


class MapLocalisation(DeadReckoning):
    """Pose EKF: dead reckoning's prediction, a stacked camera update on the prior map."""

    name = "maploc"
    Settings = MapLocalisationSettings

    def __init__(self, run, settings: MapLocalisationSettings):
        super().__init__(run, settings)
        self.map, self.map_var = run.prior_map, run.prior_map_sd**2
        self.geom = run.geometry.mast
        nz = run.noise  # at least the built-in filters' floors: a noise-free Run keeps S invertible
        R_z = np.diag([max(nz.range, RANGE_SD_FLOOR), max(nz.azimuth, ANGLE_SD_FLOOR),
                       max(nz.elevation, ANGLE_SD_FLOOR)]) ** 2
        # a stereo range noise (nz.range_ref > 0) grows with the range: taken at the predicted one
        self.reading_noise = ReadingNoise(R_z, nz.range_ref, RANGE_SD_FLOOR)
        self.R_mast = max(nz.mast, ANGLE_SD_FLOOR) ** 2 * np.eye(2)
        self.gate = chi2.ppf(settings.gate_probability, 3)  # on each reading's NIS, as the built-in filters
        self.rejected = 0

    def _stacked(self, mast, ids, z):
        """Residuals ``r`` (3k,), ``H`` (3k, 6), ``R`` (3k, 3k) and ``S`` of a frame's readings."""
        k = len(ids)
        z_hat, H_pose, H_m, H_mast = h_jacobians_batch(self.x, self.map[ids], mast, self.geom)
        H = H_pose.reshape(3 * k, 6)
        H_mast = H_mast.reshape(3 * k, 2)
        H_map = block_diag(*H_m)
        R_z = self.reading_noise.at(z_hat[:, 0])  # (3, 3) for all, or one (k, 3, 3) each
        R_z = np.kron(np.eye(k), R_z) if R_z.ndim == 2 else block_diag(*R_z)
        R = R_z + H_mast @ self.R_mast @ H_mast.T + self.map_var * H_map @ H_map.T
        r = z - z_hat
        r[:, 1:] = wrap_angle(r[:, 1:])
        return r.ravel(), H, R, H @ self.P @ H.T + R

    def update(self, mast, ids, z):
        if len(ids) == 0:
            return 0
        r, H, R, S = self._stacked(mast, ids, z)
        k = len(ids)
        blocks = S.reshape(k, 3, k, 3)[np.arange(k), :, np.arange(k), :]  # each reading's own 3 x 3 S
        nis = np.einsum("ki,kij,kj->k", r.reshape(k, 3), np.linalg.inv(blocks), r.reshape(k, 3))
        keep = nis <= self.gate
        self.rejected += int(np.sum(~keep))
        if not keep.any():
            return 0
        if not keep.all():  # the frame again, without the readings the gate rejected
            r, H, R, S = self._stacked(mast, ids[keep], z[keep])
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ r
        self.x[3:] = wrap_angle(self.x[3:])
        A = np.eye(6) - K @ H
        self.P = A @ self.P @ A.T + K @ R @ K.T  # Joseph form: symmetric and positive in round-off
        self.P = 0.5 * (self.P + self.P.T)
        return int(np.sum(keep))
