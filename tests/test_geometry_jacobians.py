import numpy as np
import pytest
from fdiff import numeric_jacobian, random_pose

from rover_testbed import geometry as G

ANG = (3, 4, 5)
SEEDS = range(8)


def same_pose(a, b, tol=1e-9):
    assert np.allclose(a[:3], b[:3], atol=tol)
    assert np.allclose(G.euler_to_matrix(a[3:]), G.euler_to_matrix(b[3:]), atol=tol)


@pytest.mark.parametrize("seed", SEEDS)
def test_compose_jacobians(seed):
    rng = np.random.default_rng(seed)
    a, b = random_pose(rng), random_pose(rng)
    c, J_a, J_b = G.compose(a, b, jacobians=True)
    assert np.allclose(c, G.compose(a, b))
    assert np.allclose(J_a, numeric_jacobian(lambda x: G.compose(x, b), a, angle_rows=ANG), atol=1e-7)
    assert np.allclose(J_b, numeric_jacobian(lambda x: G.compose(a, x), b, angle_rows=ANG), atol=1e-7)


@pytest.mark.parametrize("seed", SEEDS)
def test_inverse_jacobian(seed):
    a = random_pose(np.random.default_rng(seed))
    inv, J = G.inverse(a, jacobians=True)
    assert np.allclose(J, numeric_jacobian(G.inverse, a, angle_rows=ANG), atol=1e-7)


@pytest.mark.parametrize("seed", SEEDS)
def test_inverse_compose_is_compose_of_inverse_with_its_jacobians(seed):
    rng = np.random.default_rng(seed)
    a, b = random_pose(rng), random_pose(rng)
    c, J_a, J_b = G.inverse_compose(a, b, jacobians=True)
    same_pose(c, G.compose(G.inverse(a), b), tol=1e-12)
    assert np.allclose(J_a, numeric_jacobian(lambda x: G.inverse_compose(x, b), a, angle_rows=ANG), atol=1e-7)
    assert np.allclose(J_b, numeric_jacobian(lambda x: G.inverse_compose(a, x), b, angle_rows=ANG), atol=1e-7)


def test_stacked_pose_functions_equal_their_single_forms():
    rng = np.random.default_rng(9)
    A = np.array([random_pose(rng) for _ in range(5)])
    B = np.array([random_pose(rng) for _ in range(5)])
    for fn in (G.compose, G.inverse_compose):
        stacked = fn(A, B, jacobians=True)
        for i in range(5):
            for got, want in zip(stacked, fn(A[i], B[i], jacobians=True)):
                np.testing.assert_allclose(got[i], want, atol=1e-12)
    inv, J = G.inverse(A, jacobians=True)
    for i in range(5):
        np.testing.assert_allclose(inv[i], G.inverse(A[i]), atol=1e-12)
        np.testing.assert_allclose(J[i], G.inverse(A[i], jacobians=True)[1], atol=1e-12)
    c, cov = G.compose_gaussian(A, np.eye(6) * 0.01, B[0], np.eye(6) * 0.02)  # broadcasts
    assert c.shape == (5, 6) and np.array_equal(cov, np.swapaxes(cov, 1, 2))


@pytest.mark.parametrize("seed", SEEDS)
def test_point_jacobians(seed):
    rng = np.random.default_rng(seed)
    a, p = random_pose(rng), rng.normal(0.0, 3.0, 3)
    q, J_a, J_p = G.compose_point(a, p, jacobians=True)
    assert np.allclose(J_a, numeric_jacobian(lambda x: G.compose_point(x, p), a), atol=1e-7)
    assert np.allclose(J_p, numeric_jacobian(lambda x: G.compose_point(a, x), p), atol=1e-7)
    back, K_a, K_q = G.inverse_compose_point(a, q, jacobians=True)
    assert np.allclose(back, p)
    assert np.allclose(K_a, numeric_jacobian(lambda x: G.inverse_compose_point(x, q), a), atol=1e-7)
    assert np.allclose(K_q, numeric_jacobian(lambda x: G.inverse_compose_point(a, x), q), atol=1e-7)


@pytest.mark.parametrize("seed", SEEDS)
def test_rate_matrices_and_their_stacked_forms(seed):
    rng = np.random.default_rng(seed)
    E3 = np.array([random_pose(rng)[3:] for _ in range(4)])
    assert np.allclose(G.euler_rate_matrix_inverse(E3[0]) @ G.euler_rate_matrix(E3[0]), np.eye(3))
    for f in (G.euler_to_matrix, G.euler_rate_matrix, G.euler_rate_matrix_inverse):
        stacked = f(E3)
        for i in range(4):
            np.testing.assert_allclose(stacked[i], f(E3[i]), atol=1e-15)
    R, Jr = G.so3_exp_and_right_jacobian(np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.5]]))
    np.testing.assert_allclose(R[0], np.eye(3))
    phi, d = np.array([0.3, -0.2, 0.5]), 1e-6 * np.array([1.0, 2.0, -1.0])
    R2, _ = G.so3_exp_and_right_jacobian(phi + d)
    R3, _ = G.so3_exp_and_right_jacobian(Jr[1] @ d)
    np.testing.assert_allclose(R2, R[1] @ R3, atol=1e-11)  # Exp(phi + d) = Exp(phi) Exp(J_r d)


@pytest.mark.parametrize("seed", SEEDS)
def test_composition_identities(seed):
    rng = np.random.default_rng(seed)
    a, b, c = random_pose(rng), random_pose(rng), random_pose(rng)
    zero = np.zeros(6)
    same_pose(G.compose(a, G.inverse(a)), zero)
    same_pose(G.compose(G.inverse(a), a), zero)
    same_pose(G.inverse(G.inverse(a)), a)
    same_pose(G.compose(G.compose(a, b), c), G.compose(a, G.compose(b, c)))
    same_pose(G.inverse(G.compose(a, b)), G.compose(G.inverse(b), G.inverse(a)))
    p = rng.normal(size=3)
    assert np.allclose(G.compose_point(G.compose(a, b), p), G.compose_point(a, G.compose_point(b, p)))
    assert np.allclose(G.compose_point(G.inverse(a), p), G.inverse_compose_point(a, p))


def test_compose_is_translation_then_rotation():
    a = np.array([1.0, 2.0, 3.0, 0.0, 0.0, np.pi / 2])
    b = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.1])
    c = G.compose(a, b)
    assert np.allclose(c, [1.0, 3.0, 3.0, 0.0, 0.0, np.pi / 2 + 0.1])


def test_so3_exp_matches_scipy_at_the_angles_of_one_step():
    """Rotations of a few degrees, a step's worth: the exact formula, not a small-angle
    series (which a too-wide cut-off would use, 1e-9 off at these angles)."""
    from scipy.spatial.transform import Rotation

    for phi in (np.array([0.03, -0.05, 0.06]), np.array([1e-4, 2e-4, -1e-4])):
        R, _ = G.so3_exp_and_right_jacobian(phi)
        assert np.abs(R - Rotation.from_rotvec(phi).as_matrix()).max() < 1e-14  # a few ulp; a series is 1e-7 off


def test_euler_to_quat_is_the_rotation_of_euler_to_matrix():
    """The quaternions of TUM exports and of the recording's rover poses: the same rotation
    as ``C_R^G`` (checked against scipy's intrinsic Z-Y-X), on tilted attitudes, where a
    wrong sign in a roll-pitch term shows (the simulator's yaw-only start does not)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(11)
    E = np.array([random_pose(rng)[3:] for _ in range(20)])
    q = G.euler_to_quat(E)  # [w, x, y, z]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(G.quat_to_matrix(q), G.euler_to_matrix(E), atol=1e-12)
    want = Rotation.from_euler("ZYX", E[:, ::-1]).as_quat()  # [x, y, z, w]
    want = np.column_stack([want[:, 3], want[:, :3]]) * np.sign(want[:, 3:] * q[:, :1])  # q and -q: one rotation
    np.testing.assert_allclose(q, want, atol=1e-12)


def test_batched_point_transforms_and_their_jacobians():
    """Many points at once: the values of the definitions, and finite-difference Jacobians."""
    rng = np.random.default_rng(0)
    a = np.r_[rng.normal(size=3), rng.uniform(-0.5, 0.5, 3)]
    P = rng.normal(size=(5, 3))
    C = G.euler_to_matrix(a[3:])
    for fn, value in ((G.compose_points, lambda aa, p: aa[:3] + G.euler_to_matrix(aa[3:]) @ p),
                      (G.inverse_compose_points, lambda aa, p: G.euler_to_matrix(aa[3:]).T @ (p - aa[:3]))):
        out, J_a, J_p = fn(a, P)
        np.testing.assert_allclose(J_p, C if fn is G.compose_points else C.T, atol=1e-15)
        for i in range(len(P)):
            np.testing.assert_allclose(out[i], value(a, P[i]), atol=1e-12)
            np.testing.assert_allclose(J_a[i], numeric_jacobian(lambda x: value(x, P[i]), a), atol=1e-7)
            np.testing.assert_allclose(J_p, numeric_jacobian(lambda x: value(a, x), P[i]), atol=1e-7)
