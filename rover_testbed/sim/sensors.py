"""Synthetic sensors: noise, and the stereo camera's field of view, range limits and
terrain occlusion. Noise comes from seeded ``numpy.random.Generator`` streams, one per
sensor, so switching one sensor's noise off leaves the others' draws unchanged. The
camera's noise on landmark i in frame f depends on (seed, f, i) alone, not on which other
landmarks are in the world or in view: runs that differ in landmark count, field of view,
range limits or occlusion keep common random numbers on the readings they share."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera_model import point_to_reading
from ..config import Scenario
from ..geometry import wrap_angle
from ..run import SensorNoise
from ..terrain import Heightmap


def sensor_noise(s: Scenario) -> SensorNoise:
    """The scenario's noise levels in SI units."""
    d = math.radians
    return SensorNoise(
        gyro=d(s.imu.gyro_noise_deg_s), accel=s.imu.accel_noise_m_s2, encoder=d(s.encoders.noise_deg),
        mast=d(s.mast_sensor.noise_deg), range=s.camera.range_noise_m,
        azimuth=d(s.camera.azimuth_noise_deg), elevation=d(s.camera.elevation_noise_deg),
        range_ref=s.camera.range_noise_ref_m,
    )


class NoiseStreams:
    """Independent generators for each sensor, spawned from the scenario seed."""

    def __init__(self, seed: int):
        root = np.random.SeedSequence(seed)
        imu, enc, mast, cam = root.spawn(4)
        self.imu = np.random.default_rng(imu)
        self.encoders = np.random.default_rng(enc)
        self.mast = np.random.default_rng(mast)
        self._camera_key = (root.entropy, cam.spawn_key)

    def camera_frame(self, frame: int) -> np.random.Generator:
        """The camera's generator for frame ``frame`` (counted from 0): the frame-th child
        of the camera's seed, so a frame's draws do not depend on the frames before it."""
        entropy, key = self._camera_key
        return np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=key + (frame,)))


@dataclass
class StereoCamera:
    """Range / azimuth / elevation readings of landmarks, gated by FOV, range and sight."""

    landmarks: np.ndarray  # (N, 3) in G
    terrain: Heightmap
    fov: tuple[float, float]  # full horizontal, vertical field of view (rad)
    range_limits: tuple[float, float]  # (m)
    sigma: np.ndarray  # [range (m), azimuth (rad), elevation (rad)]
    range_ref: float = 0.0  # m; > 0: the range SD is sigma[0] x (range / range_ref)^2, a stereo pair's
    occluded: int = 0  # readings in the field of view and range that the terrain hid, so far

    def true_readings(self, cam_pos: np.ndarray, cam_rot: np.ndarray):
        """Ids and noise-free readings of the visible landmarks, for a camera at ``cam_pos``
        (G) with axes ``cam_rot`` (columns: camera x, y, z in G)."""
        q = (self.landmarks - cam_pos) @ cam_rot
        z = point_to_reading(q)
        ok = (
            (z[:, 0] >= self.range_limits[0]) & (z[:, 0] <= self.range_limits[1])
            & (np.abs(z[:, 1]) <= self.fov[0] / 2) & (np.abs(z[:, 2]) <= self.fov[1] / 2)
        )
        ids = np.flatnonzero(ok)
        if len(ids):
            visible = self.terrain.line_of_sight(cam_pos, self.landmarks[ids])
            self.occluded += int(len(ids) - np.count_nonzero(visible))
            ids = ids[visible]
        return ids, z[ids]

    def read(self, cam_pos, cam_rot, rng: np.random.Generator):
        """Ids and noisy readings (azimuth and elevation wrapped). ``rng``: the frame's own
        generator (:meth:`NoiseStreams.camera_frame`); it draws a noise vector for every
        landmark in the world, and landmark i takes row i, whether or not it is seen."""
        ids, z = self.true_readings(cam_pos, cam_rot)
        sd = np.tile(np.asarray(self.sigma, dtype=float), (len(z), 1))
        if self.range_ref > 0:  # departure (an option): the paper's range noise is the same at any range
            sd[:, 0] *= (z[:, 0] / self.range_ref) ** 2
        z = z + rng.standard_normal((len(self.landmarks), 3))[ids] * sd
        z[:, 1:] = wrap_angle(z[:, 1:])
        return ids, z
