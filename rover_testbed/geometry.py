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


def rot_y(a: float) -> np.ndarray:
    """Active rotation by ``a`` rad about y."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Active rotation by ``a`` rad about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _components(euler):
    """``(fn, (x, y, z), batch)``: for one vector (3,), the math module, three floats and
    None; for a stack (..., 3), numpy, three arrays and the stack's shape. The rotation
    helpers below write each formula once for both: single vectors take scalar math, whose
    call overhead is far below numpy's."""
    if np.ndim(euler) > 1:
        e = np.asarray(euler, dtype=float)
        return np, (e[..., 0], e[..., 1], e[..., 2]), e.shape[:-1]
    return math, (float(euler[0]), float(euler[1]), float(euler[2])), None


def _matrix(rows, batch):
    """A (3, 3) matrix from 3 rows of 3 floats (``batch`` None), or a stack
    (*batch, 3, 3) from rows of arrays of that shape (or floats, broadcast)."""
    if batch is None:
        return np.array(rows, dtype=float)
    out = np.empty(batch + (3, 3))
    for i, row in enumerate(rows):
        for j, value in enumerate(row):
            out[..., i, j] = value
    return out


def euler_to_matrix(euler) -> np.ndarray:
    """``C_R^G`` from ``[roll, pitch, yaw]``: Eq. (2) with the rows of NOTES.md.

    One attitude (3,) -> (3, 3), or a stack (..., 3) -> (..., 3, 3).
    """
    fn, (x, y, z), batch = _components(euler)
    sx, sy, sz = fn.sin(x), fn.sin(y), fn.sin(z)
    cx, cy, cz = fn.cos(x), fn.cos(y), fn.cos(z)
    return _matrix([[cy * cz, -cx * sz + sx * sy * cz, sx * sz + cx * sy * cz],
                    [cy * sz, cx * cz + sx * sy * sz, -sx * cz + cx * sy * sz],
                    [-sy, sx * cy, cx * cy]], batch)


def matrix_to_euler(C) -> np.ndarray:
    """``[roll, pitch, yaw]`` of a rotation matrix (inverse of :func:`euler_to_matrix`).

    Works on one matrix (3, 3) or a stack (..., 3, 3).
    """
    C = np.asarray(C)
    if C.ndim == 2:
        return np.array([math.atan2(C[2, 1], C[2, 2]), -math.asin(min(1.0, max(-1.0, C[2, 0]))),
                         math.atan2(C[1, 0], C[0, 0])])
    out = np.empty(C.shape[:-2] + (3,))
    out[..., 0] = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    out[..., 1] = -np.arcsin(np.clip(C[..., 2, 0], -1.0, 1.0))
    out[..., 2] = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    return out


def euler_rate_matrix(euler) -> np.ndarray:
    """``S_w^G`` of Eq. (3): Euler-angle rates = S @ body angular rates. (3,) or (..., 3)."""
    fn, (x, y, _), batch = _components(euler)
    sx, cx, ty, cy = fn.sin(x), fn.cos(x), fn.tan(y), fn.cos(y)
    return _matrix([[1.0, sx * ty, cx * ty],
                    [0.0, cx, -sx],
                    [0.0, sx / cy, cx / cy]], batch)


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


def euler_rate_matrix_inverse(euler) -> np.ndarray:
    """``E = (S_w^G)^-1`` of Eq. (3): body angular rates = E @ Euler-angle rates.
    (3,) or (..., 3)."""
    fn, (x, y, _), batch = _components(euler)
    sx, cx, sy, cy = fn.sin(x), fn.cos(x), fn.sin(y), fn.cos(y)
    return _matrix([[1.0, 0.0, -sy],
                    [0.0, cx, sx * cy],
                    [0.0, -sx, cx * cy]], batch)


def compose(a, b, jacobians: bool = False):
    """``c = a ⊕ b``: pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame.

    ``p_c = p_a + C_a p_b``, ``C_c = C_a C_b``. With ``jacobians=True`` returns
    ``(c, J_a, J_b)``, the (6, 6) derivatives of ``c`` w.r.t. ``a`` and ``b``.
    Poses (6,), or stacks (..., 6) that broadcast against each other: then every output
    has the broadcast shape in front. The same code serves both; single poses take the
    scalar-math branches of the rotation helpers, so a stack of one may differ from a
    single pose in the last bit.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        a, b = np.broadcast_arrays(a, b)
    Ca, Cb = euler_to_matrix(a[..., 3:]), euler_to_matrix(b[..., 3:])
    Cc = Ca @ Cb
    c = np.concatenate([a[..., :3] + (Ca @ b[..., :3, None])[..., 0], matrix_to_euler(Cc)], axis=-1)
    if not jacobians:
        return c
    # attitude: a perturbs C_c by the body angle C_b^T E_a de_a, b by E_b de_b
    Sc, Ea = euler_rate_matrix(c[..., 3:]), euler_rate_matrix_inverse(a[..., 3:])
    J_a = np.zeros(a.shape + (6,))
    J_a[..., :3, :3] = np.eye(3)
    J_a[..., :3, 3:] = -Ca @ skews(b[..., :3]) @ Ea  # d(C_a p_b)/de_a
    J_a[..., 3:, 3:] = Sc @ np.swapaxes(Cb, -1, -2) @ Ea
    J_b = np.zeros(a.shape + (6,))
    J_b[..., :3, :3] = Ca
    J_b[..., 3:, 3:] = Sc @ euler_rate_matrix_inverse(b[..., 3:])
    return c, J_a, J_b


def inverse(a, jacobians: bool = False):
    """``⊖a``: the parent frame seen from frame ``a``: ``p = -C_a^T p_a``, ``C = C_a^T``.

    With ``jacobians=True`` returns ``(inv, J)``, J (6, 6) = d inv / d a. One pose (6,) or a
    stack (..., 6), as in :func:`compose`.
    """
    a = np.asarray(a, dtype=float)
    CaT = np.swapaxes(euler_to_matrix(a[..., 3:]), -1, -2)
    inv = np.concatenate([-(CaT @ a[..., :3, None])[..., 0], matrix_to_euler(CaT)], axis=-1)
    if not jacobians:
        return inv
    J = np.zeros(a.shape + (6,))
    J[..., :3, :3] = -CaT
    Ea = euler_rate_matrix_inverse(a[..., 3:])
    J[..., :3, 3:] = skews(inv[..., :3]) @ Ea  # d(-C_a^T p_a)/de_a = -[C_a^T p_a]x E_a, and C_a^T p_a = -inv_p
    # C_a^T perturbed by body angle w becomes C_a^T (I - [C_a w]x)
    J[..., 3:, 3:] = -euler_rate_matrix(inv[..., 3:]) @ np.swapaxes(CaT, -1, -2) @ Ea
    return inv, J


def inverse_compose(a, b, jacobians: bool = False):
    """``c = ⊖a ⊕ b``: pose ``b`` (given in ``a``'s parent frame) seen from frame ``a``.

    ``p_c = C_a^T (p_b - p_a)``, ``C_c = C_a^T C_b``: :func:`compose` of :func:`inverse`
    in one pass. With ``jacobians=True`` returns ``(c, J_a, J_b)`` (6, 6); shapes as in
    :func:`compose`. The body-fixed compounding of Eqs. (70), (74) as the robocentric
    scheme needs it (``a`` the motion increment; see :mod:`.slam.bodyfixed`).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        a, b = np.broadcast_arrays(a, b)
    CaT, Cb = np.swapaxes(euler_to_matrix(a[..., 3:]), -1, -2), euler_to_matrix(b[..., 3:])
    Cc = CaT @ Cb
    p = (CaT @ (b[..., :3] - a[..., :3])[..., None])[..., 0]
    c = np.concatenate([p, matrix_to_euler(Cc)], axis=-1)
    if not jacobians:
        return c
    # a perturbs C_c by the body angle -C_c^T E_a de_a (C_a^T becomes (I - [E_a de_a]x) C_a^T)
    Sc, Ea = euler_rate_matrix(c[..., 3:]), euler_rate_matrix_inverse(a[..., 3:])
    J_a = np.zeros(a.shape + (6,))
    J_a[..., :3, :3] = -CaT
    J_a[..., :3, 3:] = skews(p) @ Ea  # d(C_a^T d)/de_a = [C_a^T d]x E_a
    J_a[..., 3:, 3:] = -Sc @ np.swapaxes(Cc, -1, -2) @ Ea
    J_b = np.zeros(a.shape + (6,))
    J_b[..., :3, :3] = CaT
    J_b[..., 3:, 3:] = Sc @ euler_rate_matrix_inverse(b[..., 3:])
    return c, J_a, J_b


def compose_gaussian(a, cov_a, b, cov_b):
    """``a ⊕ b`` of two uncorrelated uncertain poses: stacks (k, 6) with covariances
    (k, 6, 6) -> ``(c (k, 6), cov_c (k, 6, 6))``, ``cov_c = J_a cov_a J_a^T + J_b cov_b J_b^T``
    (first order; the form of Eqs. (54), (72) with a block-diagonal input covariance),
    exactly symmetric."""
    c, J_a, J_b = compose(a, b, jacobians=True)
    cov = J_a @ cov_a @ np.swapaxes(J_a, -1, -2) + J_b @ cov_b @ np.swapaxes(J_b, -1, -2)
    return c, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def compose_point(a, p, jacobians: bool = False):
    """``a ⊕ p``: point ``p`` (in frame ``a``) in ``a``'s parent frame, ``p_a + C_a p``.

    With ``jacobians=True`` returns ``(q, J_a (3, 6), J_p (3, 3))``. One point of
    :func:`compose_points`.
    """
    q, J_a, J_p = compose_points(a, np.asarray(p, dtype=float)[None])
    return (q[0], J_a[0], J_p) if jacobians else q[0]


def inverse_compose_point(a, q, jacobians: bool = False):
    """``⊖a ⊕ q``: parent-frame point ``q`` in frame ``a``, ``C_a^T (q - p_a)``.

    With ``jacobians=True`` returns ``(p, J_a (3, 6), J_q (3, 3))``. One point of
    :func:`inverse_compose_points`.
    """
    p, J_a, J_q = inverse_compose_points(a, np.asarray(q, dtype=float)[None])
    return (p[0], J_a[0], J_q) if jacobians else p[0]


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
    ``(Q (k, 3), J_a (k, 3, 6), J_p (3, 3))``; ``J_p = C_a`` is shared by all points. With
    ``a`` a submap's base, the landmark rows of Eqs. (52)-(53) and their Jacobian (55)."""
    a, P = np.asarray(a, dtype=float), np.asarray(P, dtype=float).reshape(-1, 3)
    Ca, E = euler_to_matrix(a[3:]), euler_rate_matrix_inverse(a[3:])
    J_a = np.empty((len(P), 3, 6))
    J_a[:, :, :3] = np.eye(3)
    J_a[:, :, 3:] = -Ca @ skews(P) @ E  # d(C_a p)/de_a = -C_a [p]x E_a
    return a[:3] + P @ Ca.T, J_a, Ca


def inverse_compose_points(a, Q):
    """Batched :func:`inverse_compose_point` with Jacobians: parent-frame points ``Q``
    (k, 3) -> ``(P (k, 3), J_a (k, 3, 6), J_q (3, 3))``; ``J_q = C_a^T`` for all points. With
    ``a`` the motion increment, Eq. (71)'s compounding of the landmarks (as corrected in
    :mod:`.slam.bodyfixed`) and the Jacobian of Eqs. (73)-(74)."""
    a, Q = np.asarray(a, dtype=float), np.asarray(Q, dtype=float).reshape(-1, 3)
    Ca, E = euler_to_matrix(a[3:]), euler_rate_matrix_inverse(a[3:])
    P = (Q - a[:3]) @ Ca  # rows C_a^T (q - p_a)
    J_a = np.empty((len(Q), 3, 6))
    J_a[:, :, :3] = -Ca.T
    J_a[:, :, 3:] = skews(P) @ E  # d(C_a^T d)/de_a = [C_a^T d]x E_a
    return P, J_a, Ca.T


def so3_exp_and_right_jacobian(phi):
    """``Exp(phi)`` (Rodrigues) and ``J_r(phi)`` (``Exp(phi + d) ~= Exp(phi) Exp(J_r d)``) of
    rotation vectors ``phi`` (..., 3), rad -> two (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.sum(phi * phi, axis=-1)
    small = th2 < 1e-12
    th = np.sqrt(th2)
    safe, safe2 = np.where(small, 1.0, th), np.where(small, 1.0, th2)
    sin, cos = np.sin(th), np.cos(th)
    a = np.where(small, 1.0 - th2 / 6.0, sin / safe)[..., None, None]
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - cos) / safe2)[..., None, None]
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - sin) / (safe2 * safe))[..., None, None]
    K = skews(phi)
    KK = K @ K
    eye = np.eye(3)
    return eye + a * K + b * KK, eye - b * K + c * KK
