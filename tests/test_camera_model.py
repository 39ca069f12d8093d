import numpy as np
import pytest
from fdiff import numeric_jacobian, random_pose

from rover_testbed import camera_model as cm
from rover_testbed.geometry import euler_to_matrix

GEOM = cm.MastGeometry((0.35, 0.0, 0.125), 1.0)


def case(seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(rng)
    mast = np.array([rng.uniform(-3.0, 3.0), rng.uniform(-0.8, 0.8)])
    # a reading in front of the camera, then its landmark
    z = np.array([rng.uniform(1.0, 15.0), rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8)])
    return pose, mast, z, cm.g(z, pose, mast, GEOM)


@pytest.mark.parametrize("seed", range(10))
def test_round_trip(seed):
    pose, mast, z, m = case(seed)
    assert np.allclose(cm.h(pose, m, mast, GEOM), z, atol=1e-12)
    assert np.allclose(cm.g(cm.h(pose, m, mast, GEOM), pose, mast, GEOM), m, atol=1e-10)


@pytest.mark.parametrize("seed", range(10))
def test_h_jacobians(seed):
    pose, mast, _, m = case(seed)
    z, H_pose, H_lm, H_mast = cm.h_jacobians(pose, m, mast, GEOM)
    assert np.array_equal(z, cm.h(pose, m, mast, GEOM))
    ang = (1, 2)
    assert np.allclose(H_pose, numeric_jacobian(lambda x: cm.h(x, m, mast, GEOM), pose, angle_rows=ang), atol=1e-6)
    assert np.allclose(H_lm, numeric_jacobian(lambda x: cm.h(pose, x, mast, GEOM), m, angle_rows=ang), atol=1e-6)
    assert np.allclose(H_mast, numeric_jacobian(lambda x: cm.h(pose, m, x, GEOM), mast, angle_rows=ang), atol=1e-6)


@pytest.mark.parametrize("seed", range(10))
def test_g_jacobians(seed):
    pose, mast, z, m = case(seed)
    m2, G_z, G_pose, G_mast = cm.g_jacobians(z, pose, mast, GEOM)
    assert np.allclose(m2, m, atol=1e-12)
    assert np.allclose(G_z, numeric_jacobian(lambda x: cm.g(x, pose, mast, GEOM), z), atol=1e-6)
    assert np.allclose(G_pose, numeric_jacobian(lambda x: cm.g(z, x, mast, GEOM), pose), atol=1e-6)
    assert np.allclose(G_mast, numeric_jacobian(lambda x: cm.g(z, pose, x, GEOM), mast), atol=1e-6)


def test_inverse_jacobians_are_inverses():
    pose, mast, z, m = case(3)
    _, G_z, _, _ = cm.g_jacobians(z, pose, mast, GEOM)
    _, _, H_lm, _ = cm.h_jacobians(pose, m, mast, GEOM)
    assert np.allclose(H_lm @ G_z, np.eye(3), atol=1e-9)


def test_known_geometry():
    # level rover at the origin, mast straight ahead and level: a point 5 m ahead of the
    # optical centre reads [5, 0, 0]
    pose = np.zeros(6)
    centre = np.array(GEOM.offset) + [0.0, 0.0, GEOM.stick_length]
    z = cm.h(pose, centre + [5.0, 0.0, 0.0], np.zeros(2), GEOM)
    assert np.allclose(z, [5.0, 0.0, 0.0])
    # positive tilt nods the stick and the view down (Ry about the pan frame's y axis)
    tilt, pan = 0.3, 0.5
    M = euler_to_matrix([0.0, tilt, pan])  # Rz(pan) Ry(tilt) = mast_rotation
    centre = np.array(GEOM.offset) + M @ [0.0, 0.0, GEOM.stick_length]
    view = M @ [1.0, 0.0, 0.0]
    assert view[2] < 0
    assert np.allclose(cm.h(pose, centre + 5.0 * view, np.array([pan, tilt]), GEOM), [5.0, 0.0, 0.0])



def test_batched_jacobians_for_many_landmarks():
    """Values equal h and g; every landmark's Jacobians match finite differences."""
    from rover_testbed.camera_model import MastGeometry, g, g_jacobians_batch, h, h_jacobians_batch

    geom = MastGeometry((0.35, 0.0, 0.125), 1.0)
    rng = np.random.default_rng(7)
    pose = np.r_[rng.normal(size=3), rng.uniform(-0.5, 0.5, 3)]
    mast = rng.uniform(-1.0, 1.0, 2)
    L = pose[:3] + rng.uniform(-10, 10, (8, 3))
    z, H_pose, H_lm, H_mast = h_jacobians_batch(pose, L, mast, geom)
    assert np.array_equal(z, h(pose, L, mast, geom))
    for i in range(len(L)):
        np.testing.assert_allclose(H_pose[i], numeric_jacobian(lambda x: h(x, L[i], mast, geom), pose), atol=1e-6)
        np.testing.assert_allclose(H_lm[i], numeric_jacobian(lambda x: h(pose, x, mast, geom), L[i]), atol=1e-6)
        np.testing.assert_allclose(H_mast[i], numeric_jacobian(lambda x: h(pose, L[i], x, geom), mast), atol=1e-6)
    Z = np.column_stack([rng.uniform(1, 25, 8), rng.uniform(-0.8, 0.8, 8), rng.uniform(-0.5, 0.5, 8)])
    m, G_z, G_pose, G_mast = g_jacobians_batch(Z, pose, mast, geom)
    np.testing.assert_allclose(m, g(Z, pose, mast, geom), atol=1e-12)
    for i in range(len(Z)):
        np.testing.assert_allclose(G_z[i], numeric_jacobian(lambda x: g(x, pose, mast, geom), Z[i]), atol=1e-5)
        np.testing.assert_allclose(G_pose[i], numeric_jacobian(lambda x: g(Z[i], x, mast, geom), pose), atol=1e-5)
        np.testing.assert_allclose(G_mast[i], numeric_jacobian(lambda x: g(Z[i], pose, x, geom), mast), atol=1e-5)
