"""What a user's filter reads of a Run: the readings, the sensors' set-up and the known
start, without the truth (:class:`SensorLog`).

The built-in filters read the same things of a Run: the start pose (the paper's known
initial position), the noise levels and the geometry. A filter that is handed the Run
itself could score itself on the true trajectory or the true landmark map; this log leaves
out ``truth_*``, ``landmarks``, the terrain, the planned path, the seeds and the
scenario text (from which the truth can be simulated again). It is not a sandbox: code in
the same process can find the Run by other means. It keeps a testbed's scores honest
by default, not against a filter written to cheat.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..run import RoverGeometry, SensorNoise

PRIOR_MAP_STREAM = 0x6D6170  # "map": the prior map's own random stream, apart from the sensors'
# the Run's reading streams a filter gets, by their names in the Run (run.py documents each)
READINGS = ("imu_t", "imu_gyro", "imu_accel", "enc_t", "enc_angles", "mast_t", "mast_angles",
            "cam_t", "cam_frame", "cam_landmark", "cam_z")


@dataclasses.dataclass(frozen=True)
class SensorLog:
    """A Run's readings and the sensors' set-up (times in s from the Run's start, SI units;
    every array read-only).

    ``start_time`` (s) and ``start_pose`` (6,) ``[x, y, z, roll, pitch, yaw]`` in G (m, rad,
    Z-Y-X Euler): the known start, where the built-in filters begin; ``duration`` (s);
    ``geometry`` (wheel radius, track, wheelbase, mast offset and stick length, m);
    ``noise``: the SDs the readings were made with (gyro rad/s, accel m/s^2, encoder rad,
    mast rad, range m, azimuth and elevation rad; ``range_ref`` m: 0, the range SD is
    ``range`` at any range; d > 0, it is ``range`` x (r / d)^2); ``gravity`` (m/s^2, the scenario's);
    ``camera_fov`` (horizontal, vertical, rad: |azimuth| and |elevation| within half of each) and
    ``camera_range`` (min, max, m): the limits every reading's true value was within;
    ``n_landmarks``: landmark ids are 0 to n_landmarks - 1. Then the whole log of the
    readings, under their names in the Run: ``imu_t`` (K,), ``imu_gyro`` (K, 3) rad/s
    and ``imu_accel`` (K, 3) m/s^2 (specific force) in the rover frame, each the mean
    over the 50 ms before its time; ``enc_t`` (E,), ``enc_angles`` (E, 4) rad
    (front-left, rear-left, front-right, rear-right); ``mast_t`` (F,), ``mast_angles``
    (F, 2) [pan, tilt] rad; ``cam_t`` (F,), and per reading ``cam_frame`` (M,) (index
    into cam_t), ``cam_landmark`` (M,) and ``cam_z`` (M, 3) [range, azimuth, elevation].
    The filter's methods are handed the same readings in time order with their times;
    the log holds the later ones too, which a causal filter leaves alone. ``prior_map``
    (n_landmarks, 3) m in G and ``prior_map_sd`` (m): a surveyed landmark map and its
    error's SD, when the filter's ``prior_map_sd`` setting asks for one (else None)."""

    start_time: float
    start_pose: np.ndarray
    duration: float
    geometry: RoverGeometry
    noise: SensorNoise
    gravity: float
    n_landmarks: int
    camera_fov: tuple  # (horizontal, vertical) rad
    camera_range: tuple  # (min, max) m
    readings: dict  # name in READINGS -> its array: each is an attribute too (log.imu_accel)
    prior_map: np.ndarray | None = None  # (n_landmarks, 3) m in G, row = landmark id: a surveyed map
    prior_map_sd: float | None = None  # m per axis, its error's SD (None: no map)

    def __getattr__(self, name: str):
        readings = object.__getattribute__(self, "readings")
        if name in readings:
            return readings[name]
        hint = "; for the known start, use run.start_pose and run.start_time" if name.startswith("truth") else ""
        raise AttributeError(f"a filter's Run has no '{name}' (it has the readings {', '.join(READINGS)}, "
                             f"as attributes and in readings, frame_readings(), start_time, start_pose, duration, "
                             f"geometry, noise, gravity, n_landmarks, camera_fov, camera_range, prior_map and "
                             f"prior_map_sd; no truth){hint}")

    def __dir__(self):
        return [*super().__dir__(), *READINGS]

    @classmethod
    def of(cls, run, prior_map_sd: float | None = None) -> "SensorLog":
        """The log of ``run``: read-only copies of its readings (a filter cannot change what
        the filters after it read) and of its start pose; with ``prior_map_sd`` (m), a
        surveyed map: the true landmarks with independent Gaussian errors of that SD per
        axis, drawn from the Run's seeds (the same for the same Run, another for another
        noise seed, so a Monte Carlo over seeds varies the map's error too). Not a paper
        model: for localisation filters on a known map, which the paper's SLAM has not."""

        def frozen(a):  # a copy (a view's base would be the Run's own array), read-only
            out = np.array(a)
            out.flags.writeable = False
            return out

        start = run.start_pose
        start.flags.writeable = False
        gravity = run.scenario.gravity_m_s2
        prior = None
        if prior_map_sd is not None:
            rng = np.random.default_rng([run.seed, run.world_seed, PRIOR_MAP_STREAM])
            # one standard-normal draw scaled by the SD: maps of two SDs err alike, in proportion
            prior = frozen(run.landmarks + abs(prior_map_sd) * rng.standard_normal(np.shape(run.landmarks)))
        return cls(prior_map=prior, prior_map_sd=prior_map_sd, start_time=run.start_time, start_pose=start, duration=float(run.duration),
                   geometry=run.geometry, noise=run.noise, gravity=float(gravity), n_landmarks=len(run.landmarks),
                   camera_fov=run.camera_fov, camera_range=run.camera_range,
                   readings={name: frozen(getattr(run, name)) for name in READINGS})

    def frame_readings(self, k: int):
        """``(landmark_ids, z)`` of camera frame ``k``, as :meth:`Run.frame_readings`."""
        sel = self.cam_frame == k
        return self.cam_landmark[sel], self.cam_z[sel]
