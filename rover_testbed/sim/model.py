"""MJCF assembly: the scene of ``models/`` with the terrain's heightfield, and the rover
geometry read back from the compiled model (no constants repeated here)."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..paths import data_dir
from ..run import WHEELS, RoverGeometry
from ..terrain import Heightmap



def build_model(hm: Heightmap, gravity: float = 9.81, rocks=None) -> mujoco.MjModel:
    """Compile the scene with ``hm`` as the heightfield.

    MuJoCo heightfields: data normalised to [0, 1] and scaled by ``size[2]``; the grid
    spans ``[-size[0], size[0]] x [-size[1], size[1]]`` about the geom position, row ``i``
    along y. Heights go in as float ``userdata`` through MjSpec (a PNG would be flipped
    and quantised to 8 bits).
    """
    spec = mujoco.MjSpec.from_file(str(data_dir("models") / "scene.xml"))
    spec.option.gravity = [0.0, 0.0, -gravity]
    Z = hm.heights
    lo, hi = float(Z.min()), float(Z.max())
    # MuJoCo rescales a heightfield's data by their maximum whatever it is, so data that
    # do not reach 1 would be stretched to it: only level ground (all zeros) takes a
    # placeholder scale. (A cut-off of 1e-6 m had made ground 2e-7 m from level a 1 m rise.)
    span = hi - lo if hi > lo else 1.0
    hf = spec.hfield("terrain")
    hf.nrow, hf.ncol = Z.shape
    sx, sy = hm.size
    hf.size = [sx / 2.0, sy / 2.0, span, 1.0]
    hf.userdata = ((Z - lo) / span).ravel().tolist()
    cx, cy = hm.center
    spec.geom("terrain").pos = [cx, cy, lo]
    if rocks is not None and len(rocks.faces):
        spec.add_mesh(name="rocks", uservert=rocks.vertices.ravel().tolist(), userface=rocks.faces.ravel().tolist())
        spec.worldbody.add_geom(name="rocks", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="rocks",
                                contype=0, conaffinity=0, group=1, rgba=[0.45, 0.4, 0.35, 1.0])
    return spec.compile()


@dataclass(frozen=True)
class ModelIds:
    """Indices into the compiled model, looked up by name once."""

    chassis: int
    imu_site: int
    camera_site: int
    wheel_qpos: np.ndarray
    wheel_geoms: np.ndarray
    wheel_act: np.ndarray
    mast_qpos: np.ndarray
    mast_act: np.ndarray
    accel_adr: int
    terrain_geom: int

    @classmethod
    def of(cls, m: mujoco.MjModel) -> "ModelIds":
        def nid(kind, name):
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:
                raise ValueError(f"model has no {kind.name} named '{name}'")
            return i

        J, A, S = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_SENSOR
        wheels = [f"wheel_{w}" for w in WHEELS]
        return cls(
            chassis=nid(mujoco.mjtObj.mjOBJ_BODY, "chassis"),
            imu_site=nid(mujoco.mjtObj.mjOBJ_SITE, "imu"),
            camera_site=nid(mujoco.mjtObj.mjOBJ_SITE, "camera"),
            wheel_qpos=np.array([m.jnt_qposadr[nid(J, w)] for w in wheels]),
            wheel_geoms=np.array([nid(mujoco.mjtObj.mjOBJ_GEOM, w) for w in wheels]),
            wheel_act=np.array([nid(A, w) for w in wheels]),
            mast_qpos=np.array([m.jnt_qposadr[nid(J, j)] for j in ("mast_pan", "mast_tilt")]),
            mast_act=np.array([nid(A, j) for j in ("mast_pan", "mast_tilt")]),
            accel_adr=int(m.sensor_adr[nid(S, "accel")]),
            terrain_geom=nid(mujoco.mjtObj.mjOBJ_GEOM, "terrain"),
        )


def rover_geometry(m: mujoco.MjModel) -> RoverGeometry:
    """r_w, B, wheelbase, mast offset d and stick length L_a from the compiled model."""
    body = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    geom = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    fl, rl = m.body_pos[body("wheel_front_left")], m.body_pos[body("wheel_rear_left")]
    fr = m.body_pos[body("wheel_front_right")]
    tilt = body("mast_tilt")
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "camera")
    if m.site_bodyid[cam] != tilt or np.any(m.body_pos[body("mast_pan")]) or np.any(m.body_pos[tilt]):
        raise ValueError("models/rover.xml: the camera site must sit in body mast_tilt, with mast_pan and mast_tilt at the platform origin")
    # what camera_model assumes of the mast chain (Sec. 2.3): no rotation between the
    # frames, pan about z and tilt about y through their frames' origins, and the camera on
    # the stick's axis
    hinges = [m.body_jntadr[body("mast_pan")], m.body_jntadr[tilt]]
    unrotated = [m.body_quat[body(name)] for name in ("mast_platform", "mast_pan", "mast_tilt")]
    if (not all(np.allclose(q, [1, 0, 0, 0]) for q in unrotated + [m.site_quat[cam]])
            or not np.allclose(m.jnt_axis[m.body_jntadr[body("mast_pan")]], [0, 0, 1])
            or not np.allclose(m.jnt_axis[m.body_jntadr[tilt]], [0, 1, 0]) or np.any(m.jnt_pos[hinges])
            or np.any(m.site_pos[cam][:2])):
        raise ValueError("models/rover.xml: the mast frames and the camera site must be unrotated, the pan axis z, "
                         "the tilt axis y, both hinges at their frames' origins and the camera on the stick "
                         "(x = y = 0), as camera_model assumes")
    return RoverGeometry(
        wheel_radius=float(m.geom_size[geom("wheel_front_left")][0]),
        track_width=float(fl[1] - fr[1]),
        wheelbase=float(fl[0] - rl[0]),
        mast_offset=tuple(float(v) for v in m.body_pos[body("mast_platform")]),
        stick_length=float(m.site_pos[cam][2]),
    )
