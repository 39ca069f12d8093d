"""Rotations in the paper's convention (Sec. 2.1, NOTES.md).

Frames: x forward, y left, z up. Attitude is Z-Y-X Euler ``[roll, pitch, yaw]`` (rad),
``C_R^G = Rz(yaw) Ry(pitch) Rx(roll)`` maps body-frame vectors into the global frame.
All functions are plain numpy on single vectors (shape (3,)) unless they say otherwise.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a):
    """Wrap angle(s) in rad to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rot_x(a: float) -> np.ndarray:
    """Active rotation by ``a`` rad about x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Active rotation by ``a`` rad about y."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Active rotation by ``a`` rad about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_matrix(euler) -> np.ndarray:
    """``C_R^G`` from ``[roll, pitch, yaw]``: Eq. (2) with the rows of NOTES.md."""
    x, y, z = float(euler[0]), float(euler[1]), float(euler[2])
    sx, sy, sz = math.sin(x), math.sin(y), math.sin(z)
    cx, cy, cz = math.cos(x), math.cos(y), math.cos(z)
    return np.array(
        [
            [cy * cz, -cx * sz + sx * sy * cz, sx * sz + cx * sy * cz],
            [cy * sz, cx * cz + sx * sy * sz, -sx * cz + cx * sy * sz],
            [-sy, sx * cy, cx * cy],
        ]
    )


def matrix_to_euler(C) -> np.ndarray:
    """``[roll, pitch, yaw]`` of a rotation matrix (inverse of :func:`euler_to_matrix`).

    Works on one matrix (3, 3) or a stack (..., 3, 3).
    """
    C = np.asarray(C)
    if C.ndim == 2:
        return np.array([math.atan2(C[2, 1], C[2, 2]), -math.asin(min(1.0, max(-1.0, C[2, 0]))),
                         math.atan2(C[1, 0], C[0, 0])])
    roll = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    pitch = -np.arcsin(np.clip(C[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_rate_matrix(euler) -> np.ndarray:
    """``S_w^G`` of Eq. (3): Euler-angle rates = S @ body angular rates."""
    sx, cx = math.sin(euler[0]), math.cos(euler[0])
    ty, cy = math.tan(euler[1]), math.cos(euler[1])
    return np.array(
        [
            [1.0, sx * ty, cx * ty],
            [0.0, cx, -sx],
            [0.0, sx / cy, cx / cy],
        ]
    )


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of unit quaternion(s) ``[w, x, y, z]`` (MuJoCo's order), (..., 4)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def euler_to_quat(euler) -> np.ndarray:
    """Quaternion(s) ``[w, x, y, z]`` of Z-Y-X Euler angles, (..., 3) -> (..., 4)."""
    e = np.asarray(euler, dtype=float)
    hr, hp, hy = e[..., 0] / 2, e[..., 1] / 2, e[..., 2] / 2
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


# ---------------------------------------------------------------------------------------
# Jacobians of rotations and 6-DOF pose composition (Smith-Self-Cheeseman ⊕ / ⊖).
#
# Poses are ``[x, y, z, roll, pitch, yaw]`` (m, rad): the frame's origin and Z-Y-X Euler
# attitude in the parent frame. Every Euler Jacobian below uses one identity: a small
# Euler change de rotates the frame by the body-frame angle ``E(e) de``, where
# ``E = S_w^G(e)^-1`` (Eq. (3) inverted), i.e. ``C(e + de) ~= C(e) (I + [E(e) de]x)``.
# They are exact first derivatives, singular only at pitch = +-90 deg like Eq. (3).
# ---------------------------------------------------------------------------------------


def skew(v) -> np.ndarray:
    """``[v]x``: the matrix with ``skew(v) @ u == cross(v, u)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def euler_rate_matrix_inverse(euler) -> np.ndarray:
    """``E = (S_w^G)^-1`` of Eq. (3): body angular rates = E @ Euler-angle rates."""
    sx, cx = math.sin(euler[0]), math.cos(euler[0])
    sy, cy = math.sin(euler[1]), math.cos(euler[1])
    return np.array([[1.0, 0.0, -sy], [0.0, cx, sx * cy], [0.0, -sx, cx * cy]])


def rotate_jacobian(euler, v) -> np.ndarray:
    """``d(C(euler) @ v) / d euler`` (3, 3): ``-C [v]x E``."""
    return -euler_to_matrix(euler) @ skew(v) @ euler_rate_matrix_inverse(euler)


def rotate_transpose_jacobian(euler, v) -> np.ndarray:
    """``d(C(euler)^T @ v) / d euler`` (3, 3): ``[C^T v]x E``."""
    return skew(euler_to_matrix(euler).T @ v) @ euler_rate_matrix_inverse(euler)


def euler_rate_jacobian(euler, omega) -> np.ndarray:
    """``d(S_w^G(euler) @ omega) / d euler`` (3, 3), Eq. (3) differentiated; S does not
    depend on yaw, so the last column is zero."""
    sx, cx = np.sin(euler[0]), np.cos(euler[0])
    ty, cy = np.tan(euler[1]), np.cos(euler[1])
    wy, wz = omega[1], omega[2]
    a = sx * wy + cx * wz  # S @ omega = [wx + ty a, cx wy - sx wz, a / cy]
    b = cx * wy - sx * wz  # = d a / d roll
    return np.array([[ty * b, a / cy**2, 0.0], [-a, 0.0, 0.0], [b / cy, a * ty / cy, 0.0]])


def compose(a, b, jacobians: bool = False):
    """``c = a ⊕ b``: pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame.

    ``p_c = p_a + C_a p_b``, ``C_c = C_a C_b``. With ``jacobians=True`` returns
    ``(c, J_a, J_b)``, the (6, 6) derivatives of ``c`` w.r.t. ``a`` and ``b``.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    Ca, Cb = euler_to_matrix(a[3:]), euler_to_matrix(b[3:])
    Cc = Ca @ Cb
    c = np.concatenate([a[:3] + Ca @ b[:3], matrix_to_euler(Cc)])
    if not jacobians:
        return c
    # attitude: a perturbs C_c by the body angle C_b^T E_a de_a, b by E_b de_b
    Sc, Ea = euler_rate_matrix(c[3:]), euler_rate_matrix_inverse(a[3:])
    J_a = np.eye(6)
    J_a[:3, 3:] = -Ca @ skew(b[:3]) @ Ea  # rotate_jacobian(a, p_b)
    J_a[3:, 3:] = Sc @ Cb.T @ Ea
    J_b = np.zeros((6, 6))
    J_b[:3, :3] = Ca
    J_b[3:, 3:] = Sc @ euler_rate_matrix_inverse(b[3:])
    return c, J_a, J_b


def inverse(a, jacobians: bool = False):
    """``⊖a``: the parent frame seen from frame ``a``: ``p = -C_a^T p_a``, ``C = C_a^T``.

    With ``jacobians=True`` returns ``(inv, J)``, J (6, 6) = d inv / d a.
    """
    a = np.asarray(a, dtype=float)
    Ca = euler_to_matrix(a[3:])
    inv = np.concatenate([-Ca.T @ a[:3], matrix_to_euler(Ca.T)])
    if not jacobians:
        return inv
    J = np.zeros((6, 6))
    J[:3, :3] = -Ca.T
    Ea = euler_rate_matrix_inverse(a[3:])
    J[:3, 3:] = -skew(inv[:3] * -1.0) @ Ea  # -rotate_transpose_jacobian(a, p_a): C_a^T p_a = -inv_p
    # C_a^T perturbed by body angle w becomes C_a^T (I - [C_a w]x)
    J[3:, 3:] = -euler_rate_matrix(inv[3:]) @ Ca @ Ea
    return inv, J


def compose_point(a, p, jacobians: bool = False):
    """``a ⊕ p``: point ``p`` (in frame ``a``) in ``a``'s parent frame, ``p_a + C_a p``.

    With ``jacobians=True`` returns ``(q, J_a (3, 6), J_p (3, 3))``.
    """
    a, p = np.asarray(a, dtype=float), np.asarray(p, dtype=float)
    Ca = euler_to_matrix(a[3:])
    q = a[:3] + Ca @ p
    if not jacobians:
        return q
    J_a = np.hstack([np.eye(3), rotate_jacobian(a[3:], p)])
    return q, J_a, Ca


def inverse_compose_point(a, q, jacobians: bool = False):
    """``⊖a ⊕ q``: parent-frame point ``q`` in frame ``a``, ``C_a^T (q - p_a)``.

    With ``jacobians=True`` returns ``(p, J_a (3, 6), J_q (3, 3))``.
    """
    a, q = np.asarray(a, dtype=float), np.asarray(q, dtype=float)
    Ca = euler_to_matrix(a[3:])
    d = q - a[:3]
    p = Ca.T @ d
    if not jacobians:
        return p
    J_a = np.hstack([-Ca.T, rotate_transpose_jacobian(a[3:], d)])
    return p, J_a, Ca.T


def skews(V) -> np.ndarray:
    """``[v]x`` of each row of ``V`` (k, 3) -> (k, 3, 3)."""
    V = np.asarray(V, dtype=float)
    out = np.zeros(V.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -V[..., 2], V[..., 1]
    out[..., 1, 0], out[..., 1, 2] = V[..., 2], -V[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -V[..., 1], V[..., 0]
    return out


def compose_points(a, P):
    """Batched :func:`compose_point` with Jacobians: points ``P`` (k, 3) in frame ``a`` ->
    ``(Q (k, 3), J_a (k, 3, 6), J_p (3, 3))``; ``J_p = C_a`` is shared by all points."""
    a, P = np.asarray(a, dtype=float), np.asarray(P, dtype=float).reshape(-1, 3)
    Ca, E = euler_to_matrix(a[3:]), euler_rate_matrix_inverse(a[3:])
    J_a = np.empty((len(P), 3, 6))
    J_a[:, :, :3] = np.eye(3)
    J_a[:, :, 3:] = -Ca @ skews(P) @ E  # rotate_jacobian for each point
    return a[:3] + P @ Ca.T, J_a, Ca


def inverse_compose_points(a, Q):
    """Batched :func:`inverse_compose_point` with Jacobians: parent-frame points ``Q``
    (k, 3) -> ``(P (k, 3), J_a (k, 3, 6), J_q (3, 3))``; ``J_q = C_a^T`` for all points."""
    a, Q = np.asarray(a, dtype=float), np.asarray(Q, dtype=float).reshape(-1, 3)
    Ca, E = euler_to_matrix(a[3:]), euler_rate_matrix_inverse(a[3:])
    P = (Q - a[:3]) @ Ca  # rows C_a^T (q - p_a)
    J_a = np.empty((len(Q), 3, 6))
    J_a[:, :, :3] = -Ca.T
    J_a[:, :, 3:] = skews(P) @ E  # rotate_transpose_jacobian for each point
    return P, J_a, Ca.T


def so3_exp(phi) -> np.ndarray:
    """Rotation matrix of the rotation vector ``phi`` (rad): Rodrigues' formula."""
    phi = np.asarray(phi, dtype=float)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    return np.eye(3) + a * K + b * (K @ K)


def so3_right_jacobian(phi) -> np.ndarray:
    """``J_r(phi)``: ``Exp(phi + d) ~= Exp(phi) Exp(J_r(phi) d)`` for small ``d``."""
    phi = np.asarray(phi, dtype=float)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < 1e-12:
        a, b = 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = np.sqrt(th2)
        a, b = (1.0 - np.cos(th)) / th2, (th - np.sin(th)) / (th2 * th)
    return np.eye(3) - a * K + b * (K @ K)
