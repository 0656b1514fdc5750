"""SO(3) / SE(3) of pcaflow.geometry against scipy's Rotation, scipy's expm and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from pcaflow import geometry as G

vectors = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
#: angles from 0 through the small-angle series into the closed form, up to just below pi
SCALES = [0.0, 1e-9, 3e-6, 5e-5, 2e-4, 0.01, 0.5, 2.0, 3.1]


def random_rotvecs(n, seed, scale=None):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    angles = rng.uniform(0.0, np.pi - 1e-3, n) if scale is None else np.full(n, scale)
    return d * angles[:, None]


def twist_matrix(phi, rho):
    X = np.zeros((4, 4))
    X[:3, :3] = G.hat(phi)
    X[:3, 3] = rho
    return X


def test_hat_is_the_cross_product_and_vee_its_inverse():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 5, 4, 3))
    K = G.hat(a)
    assert K.shape == (5, 4, 3, 3)
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", K, b), np.cross(a, b), atol=1e-15)
    np.testing.assert_array_equal(K, -np.swapaxes(K, -1, -2))
    np.testing.assert_array_equal(G.vee(K), a)
    np.testing.assert_array_equal(G.hat(a[0, 0]), K[0, 0])          # one vector: (3, 3)


@pytest.mark.parametrize("scale", SCALES)
def test_so3_exp_and_log_agree_with_scipy(scale):
    phi = random_rotvecs(200, 1, scale)
    R = G.so3_exp(phi)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(G.so3_log(R), phi, atol=1e-12)
    np.testing.assert_allclose(G.so3_log(Rotation.from_rotvec(phi)), phi, atol=1e-12)
    # one vector takes the scalar path: the same values to rounding
    for p, Rb in zip(phi[:20], R[:20]):
        np.testing.assert_allclose(G.so3_exp(p), Rb, rtol=0, atol=2e-15)


def test_so3_log_at_pi_and_leading_shapes():
    phi = np.array([[0.0, 0.0, np.pi], [np.pi, 0.0, 0.0]])
    back = G.so3_log(G.so3_exp(phi))
    # at pi, phi and -phi are the same rotation
    assert np.allclose(np.abs(back), np.abs(phi), atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), np.pi, atol=1e-12)
    stack = random_rotvecs(12, 2).reshape(3, 4, 3)
    assert G.so3_log(G.so3_exp(stack)).shape == (3, 4, 3)
    np.testing.assert_allclose(G.so3_log(G.so3_exp(stack)), stack, atol=1e-12)


@pytest.mark.parametrize("scale", SCALES)
def test_jacobians_against_finite_differences(scale):
    """``Exp(phi + d) = Exp(J_l d) Exp(phi) = Exp(phi) Exp(J_r d)`` to first order (central
    differences of the logs, step 1e-6)."""
    h = 1e-6
    for phi in random_rotvecs(6, 3, scale):
        R = Rotation.from_rotvec(phi)
        num_l, num_r = np.empty((3, 3)), np.empty((3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            Rp, Rm = Rotation.from_rotvec(phi + e), Rotation.from_rotvec(phi - e)
            num_l[:, k] = ((Rp * R.inv()).as_rotvec() - (Rm * R.inv()).as_rotvec()) / (2 * h)
            num_r[:, k] = ((R.inv() * Rp).as_rotvec() - (R.inv() * Rm).as_rotvec()) / (2 * h)
        for Jl, Jr in ((G.so3_left_jacobian(phi), G.so3_right_jacobian(phi)),
                       (G.so3_left_jacobian(phi[None])[0], G.so3_right_jacobian(phi[None])[0])):
            np.testing.assert_allclose(Jl, num_l, atol=2e-9)
            np.testing.assert_allclose(Jr, num_r, atol=2e-9)
            np.testing.assert_allclose(Jr, Jl.T, atol=1e-15)


@pytest.mark.parametrize("scale", SCALES)
def test_inverse_jacobians_are_inverses(scale):
    # just above SMALL_ANGLE_RAD the closed forms lose digits to cancellation (the
    # geometry module's docstring): 1e-12 there, 1e-14 elsewhere
    atol = 1e-12 if G.SMALL_ANGLE_RAD <= scale < 1e-2 else 1e-14
    phi = random_rotvecs(50, 4, scale)
    eye = np.broadcast_to(np.eye(3), (50, 3, 3))
    np.testing.assert_allclose(G.so3_left_jacobian_inv(phi) @ G.so3_left_jacobian(phi), eye,
                               atol=atol)
    np.testing.assert_allclose(G.so3_right_jacobian_inv(phi) @ G.so3_right_jacobian(phi), eye,
                               atol=atol)
    assert G.so3_left_jacobian_inv(phi[0]).shape == (3, 3)


@pytest.mark.parametrize("scale", SCALES)
def test_se3_exp_is_the_matrix_exponential_and_log_inverts_it(scale):
    rng = np.random.default_rng(5)
    phi = random_rotvecs(30, 5, scale)
    rho = rng.normal(size=(30, 3))
    R, t = G.se3_exp(phi, rho)
    for i in range(30):
        T = expm(twist_matrix(phi[i], rho[i]))
        np.testing.assert_allclose(R[i], T[:3, :3], atol=1e-13)
        np.testing.assert_allclose(t[i], T[:3, 3], atol=1e-13)
        R1, t1 = G.se3_exp(phi[i], rho[i])                  # one twist: the scalar path
        np.testing.assert_allclose(R1, R[i], rtol=0, atol=2e-15)
        np.testing.assert_allclose(t1, t[i], rtol=0, atol=1e-14)
    back_phi, back_rho = G.se3_log(R, t)
    np.testing.assert_allclose(back_phi, phi, atol=1e-12)
    np.testing.assert_allclose(back_rho, rho, atol=1e-11)
    # a scipy Rotation is accepted for R
    np.testing.assert_allclose(G.se3_log(Rotation.from_matrix(R), t)[1], back_rho, atol=1e-15)


def test_se3_exp_of_a_twist_over_time():
    omega, v, dt = np.array([0.3, -0.2, 1.1]), np.array([0.5, 0.1, -0.4]), 0.02
    R, t = G.se3_exp(omega, v, dt)
    T = expm(twist_matrix(omega, v) * dt)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-15)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-15)


@settings(max_examples=80, deadline=None)
@given(vectors, vectors)
def test_se3_round_trip_property(phi, rho):
    angle = np.linalg.norm(phi)
    if angle > np.pi - 1e-3:                                   # log returns angles in [0, pi]
        phi = phi * ((np.pi - 1e-3) / angle)
    for p, r in ((phi, rho), (phi[None], rho[None])):
        back_phi, back_rho = G.se3_log(*G.se3_exp(p, r))
        np.testing.assert_allclose(back_phi, p, atol=1e-10)
        np.testing.assert_allclose(back_rho, r, atol=1e-8)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-2.5, 2.5), min_size=3, max_size=3),
       st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_so3_exp_and_right_jacobian_property(theta, direction):
    theta, d = np.array([theta]), 1e-6 * np.array([direction])
    R = G.so3_exp(theta)[0]
    np.testing.assert_allclose(R, Rotation.from_rotvec(theta[0]).as_matrix(), atol=1e-12)
    # Exp(theta + d) = Exp(theta) Exp(J_r(theta) d) to first order
    lhs = G.so3_exp(theta + d)[0]
    rhs = R @ Rotation.from_rotvec(G.so3_right_jacobian(theta)[0] @ d[0]).as_matrix()
    np.testing.assert_allclose(lhs, rhs, atol=1e-11)


def test_tangent_basis_is_orthonormal_and_right_handed():
    rng = np.random.default_rng(6)
    for n in list(np.eye(3)) + list(rng.normal(size=(50, 3))):
        n = n / np.linalg.norm(n)
        for axis in (None, 0, 1, 2):
            if axis is not None and abs(n[axis]) > 0.99:
                continue                                       # n along the axis: no cross product
            E = G.tangent_basis(n, axis)
            assert E.shape == (3, 2)
            np.testing.assert_allclose(E.T @ E, np.eye(2), atol=1e-15)
            np.testing.assert_allclose(E.T @ n, 0.0, atol=1e-15)
            np.testing.assert_allclose(np.cross(E[:, 0], E[:, 1]), n, atol=1e-15)
    # the default crosses with the axis of the smallest component
    np.testing.assert_allclose(G.tangent_basis(np.array([0.0, 0.6, 0.8])),
                               G.tangent_basis(np.array([0.0, 0.6, 0.8]), axis=0), atol=0)


def test_se3_log_inverts_the_matrix_exponential_up_to_pi():
    rng = np.random.default_rng(8)
    for angle in (0.0, 1e-7, 1e-3, 1.0, 3.0, np.pi - 1e-9):
        axis = rng.normal(size=3)
        phi = angle * axis / np.linalg.norm(axis)
        rho = rng.normal(size=3)
        T = expm(twist_matrix(phi, rho))
        p, r = G.se3_log(Rotation.from_matrix(T[:3, :3]), T[:3, 3])
        np.testing.assert_allclose(p, phi, atol=1e-9)
        np.testing.assert_allclose(r, rho, atol=1e-7 if angle > 3 else 1e-11)
