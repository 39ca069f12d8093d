"""The stereo camera on the two-DOF mast: reading ``h`` and its inverse ``g``.

One model, used by every filter; the simulator makes its readings with the same
``point_to_reading``, and the tests check that with noise off they equal ``h`` at the true
pose and mast angles.

Chain (Eq. (11), with the mast offset d of NOTES.md in place of Eq. (26)'s ``p_R``)::

    m_G = p_R + C_R^G (C_H^R C_C^H m_C + d)
    C_H^R = Rz(pan)        pan delta_L about the platform z axis      (Eq. (10))
    C_C^H = Ry(tilt)       tilt phi_L about the pan frame's y axis
    m_C   = [0, 0, L_a] + l [cos e cos psi, cos e sin psi, sin e]

Departures from the paper, stated in the README:

* Eqs. (8), (27) fix the camera-frame z at ``L_a``; a binocular camera also measures
  elevation, so a reading is ``z = [range l, azimuth psi, elevation e]`` and e = 0 gives
  the paper's model back.
* Eq. (9) tilts about x; our mast nods the camera about the pan frame's y axis so that
  a positive tilt looks down. Eqs. (9), (10) are passive rotations; these matrices are the
  active rotations of the MJCF joints, which is what the simulator's camera frame is.

The camera frame C has its origin at the mast pivot (platform origin), x along the view
direction, z along the stick; the optical centre is at ``[0, 0, L_a]`` in C.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import euler_rate_matrix_inverse, euler_to_matrix, rot_y, rot_z, skews


@dataclass(frozen=True)
class MastGeometry:
    """Mast geometry from the compiled model: platform offset ``d`` (m, body frame) and
    stick length ``L_a`` (m)."""

    offset: tuple[float, float, float]
    stick_length: float


def mast_rotation(mast) -> np.ndarray:
    """``C_H^R C_C^H`` of Eqs. (9)-(10) (as the mast joints' active rotations, tilt about y:
    see the module's departures): camera-frame axes in the body frame, for
    ``mast = [pan, tilt]`` (rad)."""
    return rot_z(mast[0]) @ rot_y(mast[1])


def point_to_reading(q) -> np.ndarray:
    """``[range, azimuth, elevation]`` of point(s) ``q`` (..., 3) relative to the optical
    centre, in camera-frame axes: the range of Eq. (7) (its last term the z difference,
    NOTES.md), the azimuth ``arctan(q_y / q_x)`` of Eq. (28) (quadrant-correct) and the
    elevation (a departure, see the module docstring)."""
    q = np.asarray(q, dtype=float)
    horiz = np.hypot(q[..., 0], q[..., 1])
    return np.stack(
        [np.sqrt(horiz**2 + q[..., 2] ** 2), np.arctan2(q[..., 1], q[..., 0]), np.arctan2(q[..., 2], horiz)],
        axis=-1,
    )


def reading_to_point(z) -> np.ndarray:
    """Inverse of :func:`point_to_reading`: point(s) relative to the optical centre, i.e.
    ``m_C`` of Eqs. (8), (27) with elevation, less the optical centre ``[0, 0, L_a]``."""
    z = np.asarray(z, dtype=float)
    l, psi, e = z[..., 0], z[..., 1], z[..., 2]
    return np.stack([l * np.cos(e) * np.cos(psi), l * np.cos(e) * np.sin(psi), l * np.sin(e)], axis=-1)


def landmarks_in_body(pose, landmarks) -> np.ndarray:
    """Landmarks (..., 3) in the global frame -> body frame of rover ``pose`` (6,)."""
    C = euler_to_matrix(pose[3:6])
    return (np.asarray(landmarks) - pose[:3]) @ C


def h_body(m_R, mast, geom: MastGeometry) -> np.ndarray:
    """Reading(s) of body-frame point(s) ``m_R`` (..., 3) for mast angles ``[pan, tilt]``."""
    M = mast_rotation(mast)
    q = (np.asarray(m_R) - np.asarray(geom.offset)) @ M
    q[..., 2] -= geom.stick_length
    return point_to_reading(q)


def h(pose, landmarks, mast, geom: MastGeometry) -> np.ndarray:
    """Eq. (28) with elevation: reading(s) ``[l, psi, e]`` of global landmark(s) from rover
    ``pose = [x, y, z, roll, pitch, yaw]`` (m, rad) and mast angles ``[pan, tilt]`` (rad)."""
    return h_body(landmarks_in_body(pose, landmarks), mast, geom)


def g_body(z, mast, geom: MastGeometry) -> np.ndarray:
    """Inverse observation in the body frame: ``C_H^R C_C^H m_C + d`` (Eqs. (26)-(27))."""
    m_C = reading_to_point(z)
    m_C[..., 2] += geom.stick_length
    return m_C @ mast_rotation(mast).T + np.asarray(geom.offset)


def g(z, pose, mast, geom: MastGeometry) -> np.ndarray:
    """Eq. (26) with d (NOTES.md): global landmark position(s) from reading(s) ``z``."""
    C = euler_to_matrix(pose[3:6])
    return np.asarray(pose[:3]) + g_body(z, mast, geom) @ C.T


# ---------------------------------------------------------------------------------------
# Analytic Jacobians of h and g (many landmarks from one pose at a time), for the filters.
# ---------------------------------------------------------------------------------------



def h_jacobians(pose, landmark, mast, geom: MastGeometry):
    """Reading of one global landmark and its Jacobians (Eq. (34)'s blocks, plus the mast):
    ``(z (3,), H_pose (3, 6), H_landmark (3, 3), H_mast (3, 2))``; one landmark of
    :func:`h_jacobians_batch`."""
    return tuple(a[0] for a in h_jacobians_batch(pose, np.asarray(landmark, dtype=float)[None], mast, geom))


def g_jacobians(z, pose, mast, geom: MastGeometry):
    """Inverse observation of one reading and its Jacobians (Eq. (29), plus the mast):
    ``(m_G (3,), G_z (3, 3), G_pose (3, 6), G_mast (3, 2))``; one reading of
    :func:`g_jacobians_batch`."""
    return tuple(a[0] for a in g_jacobians_batch(np.asarray(z, dtype=float)[None], pose, mast, geom))


def h_jacobians_batch(pose, landmarks, mast, geom: MastGeometry):
    """Readings of k global landmarks (k, 3) from one pose and mast, equal to :func:`h`,
    and their Jacobians ``(z (k, 3), H_pose (k, 3, 6), H_landmark (k, 3, 3), H_mast (k, 3, 2))``.

    Chain: ``m_R = C^T (m - p)``, ``q = M^T (m_R - d) - [0, 0, L_a]``, ``z = r(q)``; with
    ``Dz = dz/dq``: ``H_landmark = Dz M^T C^T``, ``H_pose = [-H_landmark, Dz M^T [m_R]x E]``
    (computed as ``Dz [M^T m_R]x M^T E``), ``H_mast = Dz d(M^T u)/d[pan, tilt]``.
    """
    pose = np.asarray(pose, dtype=float)
    L = np.asarray(landmarks, dtype=float).reshape(-1, 3)
    k = len(L)
    C, E = euler_to_matrix(pose[3:6]), euler_rate_matrix_inverse(pose[3:6])
    Rz, Ry = rot_z(mast[0]), rot_y(mast[1])
    M = Rz @ Ry
    u = (L - pose[:3]) @ C - np.asarray(geom.offset)  # m_R - d
    q = u @ M  # rows M^T u
    q[:, 2] -= geom.stick_length
    qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
    rho2 = qx * qx + qy * qy
    rho = np.sqrt(rho2)
    r2 = rho2 + qz * qz
    r = np.sqrt(r2)
    Dz = np.empty((k, 3, 3))  # point_to_reading_jacobian of each q
    Dz[:, 0, :] = q / r[:, None]
    Dz[:, 1, 0], Dz[:, 1, 1], Dz[:, 1, 2] = -qy / rho2, qx / rho2, 0.0
    s = -qz / (r2 * rho)
    Dz[:, 2, 0], Dz[:, 2, 1], Dz[:, 2, 2] = qx * s, qy * s, rho / r2
    H_landmark = Dz @ (C @ M).T
    H_pose = np.empty((k, 3, 6))
    H_pose[:, :, :3] = -H_landmark
    qm = q + np.asarray(geom.offset) @ M  # M^T m_R
    qm[:, 2] += geom.stick_length
    H_pose[:, :, 3:] = Dz @ skews(qm) @ (M.T @ E)  # M^T [m_R]x = [M^T m_R]x M^T
    # d(M^T u)/d pan = -Ry^T Rz^T (e_z x u), d/d tilt = -Ry^T (e_y x Rz^T u)
    w = u @ Rz  # rows Rz^T u
    J_mast = np.empty((k, 3, 2))
    J_mast[:, :, 0] = (u[:, 1:2] * M[0] - u[:, 0:1] * M[1])  # rows -(e_z x u)^T M
    J_mast[:, :, 1] = (w[:, 0:1] * Ry[2] - w[:, 2:3] * Ry[0])  # rows -(e_y x w)^T Ry
    H_mast = Dz @ J_mast
    return point_to_reading(q), H_pose, H_landmark, H_mast  # the same function h uses


def g_jacobians_batch(z, pose, mast, geom: MastGeometry):
    """Global positions of k readings (k, 3) from one pose and mast, equal to :func:`g`,
    and their Jacobians ``(m_G (k, 3), G_z (k, 3, 3), G_pose (k, 3, 6), G_mast (k, 3, 2))``."""
    pose = np.asarray(pose, dtype=float)
    z = np.asarray(z, dtype=float).reshape(-1, 3)
    k = len(z)
    C, E = euler_to_matrix(pose[3:6]), euler_rate_matrix_inverse(pose[3:6])
    l, psi, e = z[:, 0], z[:, 1], z[:, 2]
    ce, se, cp, sp = np.cos(e), np.sin(e), np.cos(psi), np.sin(psi)
    Dq = np.empty((k, 3, 3))  # reading_to_point_jacobian of each reading
    Dq[:, 0, 0], Dq[:, 1, 0], Dq[:, 2, 0] = ce * cp, ce * sp, se  # d/d range: the unit ray
    m_C = l[:, None] * Dq[:, :, 0]
    Dq[:, 0, 1], Dq[:, 1, 1], Dq[:, 2, 1] = -m_C[:, 1], m_C[:, 0], 0.0
    Dq[:, 0, 2], Dq[:, 1, 2], Dq[:, 2, 2] = -m_C[:, 2] * cp, -m_C[:, 2] * sp, l * ce
    m_C[:, 2] += geom.stick_length
    Rz, Ry = rot_z(mast[0]), rot_y(mast[1])
    M = Rz @ Ry
    Mv = m_C @ M.T  # rows M v
    m_R = Mv + np.asarray(geom.offset)
    CM = C @ M
    G_z = CM @ Dq
    G_pose = np.empty((k, 3, 6))
    G_pose[:, :, :3] = np.eye(3)
    G_pose[:, :, 3:] = -C @ skews(m_R) @ E
    # d(C M v)/d pan = C (e_z x (M v)), d/d tilt = C Rz (e_y x (Ry v))
    Ryv = m_C @ Ry.T
    G_mast = np.empty((k, 3, 2))
    G_mast[:, :, 0] = Mv[:, 0:1] * C[:, 1] - Mv[:, 1:2] * C[:, 0]  # C [-Mv_y, Mv_x, 0]
    CRz = C @ Rz
    G_mast[:, :, 1] = Ryv[:, 2:3] * CRz[:, 0] - Ryv[:, 0:1] * CRz[:, 2]  # C Rz [Ryv_z, 0, -Ryv_x]
    return pose[:3] + m_R @ C.T, G_z, G_pose, G_mast
