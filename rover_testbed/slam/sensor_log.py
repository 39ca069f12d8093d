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
    mast rad, range m, azimuth and elevation rad); ``gravity`` (m/s^2, the scenario's);
    ``n_landmarks``: landmark ids are 0 to n_landmarks - 1. Then the whole log of the
    readings, under their names in the Run: ``imu_t`` (K,), ``imu_gyro`` (K, 3) rad/s
    and ``imu_accel`` (K, 3) m/s^2 (specific force) in the rover frame, each the mean
    over the 50 ms before its time; ``enc_t`` (E,), ``enc_angles`` (E, 4) rad
    (front-left, rear-left, front-right, rear-right); ``mast_t`` (F,), ``mast_angles``
    (F, 2) [pan, tilt] rad; ``cam_t`` (F,), and per reading ``cam_frame`` (M,) (index
    into cam_t), ``cam_landmark`` (M,) and ``cam_z`` (M, 3) [range, azimuth, elevation].
    The filter's methods are handed the same readings in time order with their times;
    the log holds the later ones too, which a causal filter leaves alone."""

    start_time: float
    start_pose: np.ndarray
    duration: float
    geometry: RoverGeometry
    noise: SensorNoise
    gravity: float
    n_landmarks: int
    readings: dict  # name in READINGS -> its array: each is an attribute too (log.imu_accel)

    def __getattr__(self, name: str):
        readings = object.__getattribute__(self, "readings")
        if name in readings:
            return readings[name]
        hint = "; for the known start, use run.start_pose and run.start_time" if name.startswith("truth") else ""
        raise AttributeError(f"a filter's Run has no '{name}' (it has the readings {', '.join(READINGS)}, "
                             f"start_time, start_pose, duration, geometry, noise, gravity and n_landmarks; no truth){hint}")

    def __dir__(self):
        return [*super().__dir__(), *READINGS]

    @classmethod
    def of(cls, run) -> "SensorLog":
        """The log of ``run``: read-only copies of its readings (a filter cannot change what
        the filters after it read) and of its start pose."""
        from ..config import parse_scenario

        def frozen(a):  # a copy (a view's base would be the Run's own array), read-only
            out = np.array(a)
            out.flags.writeable = False
            return out

        start = run.start_pose
        start.flags.writeable = False
        gravity = parse_scenario(run.scenario_toml, "run", check=False).gravity_m_s2
        return cls(start_time=run.start_time, start_pose=start, duration=float(run.duration),
                   geometry=run.geometry, noise=run.noise, gravity=float(gravity), n_landmarks=len(run.landmarks),
                   readings={name: frozen(getattr(run, name)) for name in READINGS})

    def frame_readings(self, k: int):
        """``(landmark_ids, z)`` of camera frame ``k``, as :meth:`Run.frame_readings`."""
        sel = self.cam_frame == k
        return self.cam_landmark[sel], self.cam_z[sel]
