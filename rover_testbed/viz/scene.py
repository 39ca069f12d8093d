"""What every Rerun recording of a Run shares, file or live: the ``sim_time`` timeline,
entity names, colours, and the static scene (terrain mesh, rover body, the camera's field
of view), with the small conversions the loggers use (quaternions as Rerun wants them,
covariance ellipsoids, camera positions)."""

from __future__ import annotations

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from ..camera_model import mast_rotation, reading_to_point
from ..errors import InputError
from ..geometry import euler_to_matrix

TIMELINE = "sim_time"
APP_ID = "rover_testbed"
CAMERA_ENTITY = "world/truth/rover/mast/camera"
IMAGE_ENTITY = f"{CAMERA_ENTITY}/image"

TRUTH_COLOR = (40, 200, 60)
PATH_COLOR = (170, 170, 170)
LANDMARK_COLOR = (255, 210, 0)
RAY_COLOR = (80, 220, 255)
FILTER_COLORS = ((235, 80, 40), (60, 130, 235), (200, 70, 200), (240, 150, 30), (40, 190, 180))
BOUND_ALPHA = 0.45  # 3-sigma lines: the filter's colour, faded toward grey
AXES = ("x", "y", "z")
ANGLES = ("roll", "pitch", "yaw")



def filter_color(i: int) -> tuple[int, int, int]:
    return FILTER_COLORS[i % len(FILTER_COLORS)]


def faded_color(c, a=BOUND_ALPHA):
    return tuple(int(round(a * v + (1 - a) * 150)) for v in c)


def lighter_color(c, a=0.5):
    return tuple(int(round(v + (255 - v) * a)) for v in c)


def time_column(t) -> list:
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=float))]


def xyzw(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def mast_quats(mast) -> np.ndarray:
    """Quaternions [x, y, z, w] of ``mast_rotation`` = Rz(pan) Ry(tilt), (n, 2) -> (n, 4)."""
    return Rotation.from_euler("ZY", np.atleast_2d(mast)).as_quat()


def decimate_indices(t, rate_hz: float) -> np.ndarray:
    """Indices of the first sample in each ``1/rate_hz`` s bucket of ``t`` (and the last)."""
    t = np.asarray(t, dtype=float)
    if len(t) == 0:
        return np.zeros(0, dtype=int)
    _, idx = np.unique(np.floor((t - t[0]) * rate_hz + 1e-6), return_index=True)
    if idx[-1] != len(t) - 1:
        idx = np.append(idx, len(t) - 1)
    return idx


MAX_HALF_SIZE_M = 1e7  # an ellipsoid's half-size drawn at most (the coordinates' own limit)


def covariance_ellipsoids(cov, n_sigma: float = 3.0):
    """Half-sizes (n, 3) and rotations as quaternions [x, y, z, w] (n, 4) of the
    ``n_sigma`` ellipsoids of covariances ``cov`` (n, 3, 3): eigen-decomposition, axes
    scaled by ``n_sigma * sqrt(eigenvalue)``; negative eigenvalues (round-off) are clipped.
    Each covariance is scaled to its largest entry first, so that a finite one near the
    float range (a user's filter's) does not overflow; half-sizes are drawn at most
    ``MAX_HALF_SIZE_M``."""
    cov = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    if len(cov) == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    scale = np.abs(cov).max(axis=(1, 2))
    scale = np.where(scale > 0, scale, 1.0)
    unit = cov / scale[:, None, None]
    vals, vecs = np.linalg.eigh(0.5 * (unit + np.swapaxes(unit, 1, 2)))
    flip = np.linalg.det(vecs) < 0
    vecs[flip, :, 0] *= -1.0
    half = n_sigma * np.sqrt(np.clip(vals, 0.0, None)) * np.sqrt(scale)[:, None]
    return np.minimum(half, MAX_HALF_SIZE_M), Rotation.from_matrix(vecs).as_quat()


def terrain_colors(z) -> np.ndarray:
    """RGB (n, 3) uint8 for heights ``z``: dark brown (low) to pale sand (high)."""
    z = np.asarray(z, dtype=float)
    span = float(z.max() - z.min()) or 1.0
    u = (z - z.min()) / span
    stops = np.array([0.0, 0.35, 0.7, 1.0])
    rgb = np.array([[70, 55, 45], [135, 105, 80], [195, 165, 120], [240, 228, 200]], dtype=float)
    return np.stack([np.interp(u, stops, rgb[:, i]) for i in range(3)], axis=-1).astype(np.uint8)


def camera_settings(run):
    """``(fov (h, v) rad, (range_min, range_max) m)`` of the Run's camera, from its
    scenario; the defaults of ``CameraConfig`` if the scenario text does not parse."""
    from ..config import CameraConfig

    try:
        return run.camera_fov, run.camera_range
    except InputError:
        return CameraConfig().fov_rad, CameraConfig().range_limits


def camera_positions(pose, mast, geometry) -> np.ndarray:
    """Optical centre(s) in G of rover pose(s) (n, 6) with mast angles (n, 2)."""
    pose, mast = np.atleast_2d(pose), np.atleast_2d(mast)
    geom = geometry.mast
    out = np.empty((len(pose), 3))
    for i in range(len(pose)):
        m_R = mast_rotation(mast[i]) @ np.array([0.0, 0.0, geom.stick_length]) + np.asarray(geom.offset)
        out[i] = pose[i, :3] + euler_to_matrix(pose[i, 3:6]) @ m_R
    return out


# -- static geometry ---------------------------------------------------------------------

def log_rover_body(rec, path: str, geometry, color, *, mast: bool) -> None:
    """Chassis box and wheels (and, with ``mast``, the stick and camera head) under
    ``path``. Sizes come from the Run's geometry: the chassis spans the wheelbase plus a
    wheel radius, the track less a wheel radius, and the mast platform height."""
    r, B, W = geometry.wheel_radius, geometry.track_width, geometry.wheelbase
    h = max(geometry.mast_offset[2], 0.05)
    rec.log(f"{path}/chassis", rr.Boxes3D(half_sizes=[[W / 2 + r / 2, B / 2 - r / 2, h]], colors=[color],
                                          fill_mode=rr.components.FillMode.Solid), static=True)
    wheel_z = -0.75 * r  # drawn, not simulated: axles a little below the chassis floor
    centers = [[sx * W / 2, sy * B / 2, wheel_z] for sx in (1, -1) for sy in (1, -1)]
    rec.log(f"{path}/wheels", rr.Cylinders3D(lengths=[0.75 * r] * 4, radii=[r] * 4, centers=centers,
                                             rotation_axis_angles=[rr.RotationAxisAngle(axis=[1, 0, 0], degrees=90)] * 4,
                                             colors=[(45, 45, 45)] * 4, fill_mode=rr.components.FillMode.Solid),
            static=True)
    if mast:
        L = geometry.stick_length
        rec.log(f"{path}/mast/stick", rr.LineStrips3D([[[0, 0, 0], [0, 0, L]]], radii=[0.02], colors=[(180, 180, 180)]),
                static=True)
        rec.log(f"{path}/mast/head", rr.Boxes3D(centers=[[0, 0, L]], half_sizes=[[0.05, 0.12, 0.04]],
                                                colors=[(180, 180, 180)], fill_mode=rr.components.FillMode.Solid),
                static=True)
        rec.log(f"{path}/mast/camera", rr.Transform3D(translation=[0.0, 0.0, L]), static=True)


def _fov_strips(fov, range_limits, n: int = 12) -> list[np.ndarray]:
    """Line strips (camera frame, optical centre at the origin) outlining the readings'
    region: |azimuth| <= h/2, |elevation| <= v/2, range_min <= range <= range_max."""
    (h, v), (r0, r1) = fov, range_limits
    strips = []
    for R in (r0, r1):
        if R <= 0:
            continue
        az = np.linspace(-h / 2, h / 2, n)
        el = np.linspace(-v / 2, v / 2, n)
        top = reading_to_point(np.column_stack([np.full(n, R), az, np.full(n, v / 2)]))
        bottom = reading_to_point(np.column_stack([np.full(n, R), az[::-1], np.full(n, -v / 2)]))
        left = reading_to_point(np.column_stack([np.full(n, R), np.full(n, h / 2), el]))
        right = reading_to_point(np.column_stack([np.full(n, R), np.full(n, -h / 2), el[::-1]]))
        strips.append(np.vstack([right, top[::-1], left, bottom[::-1], right[:1]]))
    for a in (-h / 2, h / 2):
        for e in (-v / 2, v / 2):
            strips.append(np.vstack([np.zeros(3), reading_to_point([r1, a, e])]))
    return strips


def log_fov(rec, fov, range_limits) -> None:
    rec.log(f"{CAMERA_ENTITY}/fov", rr.LineStrips3D(_fov_strips(fov, range_limits), radii=[0.02],
                                                     colors=[(*RAY_COLOR, 110)]), static=True)


TERRAIN_TOLERANCE_M = 0.06  # how far the drawn ground may depart from the physics' (99.9 % of points)


def mesh_step_for(heightmap, max_step: int = 4) -> int:
    """The coarsest mesh step, up to ``max_step`` grid points, whose surface is within
    ``TERRAIN_TOLERANCE_M`` of the ground at 999 of 1000 grid points: 4 on the paper's
    gentle terrain, 2 on ``rough``, 3 on ``craters``, so wheels neither float nor sink."""
    for step in range(max_step, 1, -1):
        if heightmap.decimation_error(step, 99.9) <= TERRAIN_TOLERANCE_M:
            return step
    return 1


def log_terrain(rec, heightmap, step: int | None = None) -> int:
    """The terrain surface (every ``step``-th grid point; by default :func:`mesh_step_for`)
    as a static Mesh3D; returns the number of triangles."""
    mesh = heightmap.to_trimesh(step=mesh_step_for(heightmap) if step is None else max(1, int(step)))
    rec.log("world/terrain", rr.Mesh3D(vertex_positions=mesh.vertices.astype(np.float32),
                                       triangle_indices=mesh.faces.astype(np.uint32),
                                       vertex_normals=mesh.vertex_normals.astype(np.float32),
                                       vertex_colors=terrain_colors(mesh.vertices[:, 2])), static=True)
    return int(len(mesh.faces))


def heightmap_of(run):
    from ..terrain import Heightmap

    return Heightmap(np.asarray(run.terrain_heights, dtype=float), tuple(run.terrain_origin), float(run.terrain_resolution))


