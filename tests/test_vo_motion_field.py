"""The motion-field model (vo/motion_field.py) against first principles: projection of moving
3-D points by finite differences, numerical integration of the rigid-body kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from pcaflow.vo import motion_field as mf


def _random_twist(rng, scale_w=1.0, scale_v=1.0):
    return scale_w * rng.normal(size=3), scale_v * rng.normal(size=3)


def _camera_points(X_w, R_w_c, p_w_c):
    return (X_w - p_w_c) @ R_w_c     # R^T (X - p), row by row


def test_motion_field_is_the_derivative_of_the_projection_of_a_static_point():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200),
                         rng.uniform(1.0, 6.0, 200)])
    for _ in range(5):
        omega, v = _random_twist(rng)
        h = 1e-5
        proj = []
        for s in (h, -h):
            R, p = mf.se3_exp(omega, v, s)   # T_w_c(s) with T_w_c(0) = identity
            Xc = _camera_points(X, R, p)
            proj.append(Xc[:, :2] / Xc[:, 2:])
        fd = (proj[0] - proj[1]) / (2 * h)
        x, y = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
        ux, uy = mf.motion_field(x, y, 1.0 / X[:, 2], v, omega)
        np.testing.assert_allclose(np.column_stack([ux, uy]), fd, rtol=1e-6, atol=1e-7)


def test_point_velocity_in_the_camera_frame_is_minus_v_minus_omega_cross_X():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(20, 3))
    omega, v = _random_twist(rng)
    h = 1e-6
    Xp = _camera_points(X, *mf.se3_exp(omega, v, h))
    Xm = _camera_points(X, *mf.se3_exp(omega, v, -h))
    np.testing.assert_allclose((Xp - Xm) / (2 * h), -v - np.cross(omega, X), rtol=1e-6,
                               atol=1e-8)


def test_A_B_matrices_reproduce_the_motion_field_and_the_normal_flow_rows():
    rng = np.random.default_rng(2)
    x, y = mf.random_image_points(rng, 100)
    rho = rng.uniform(0.1, 1.0, 100)
    omega, v = _random_twist(rng)
    u = rho[:, None] * (mf.A_matrices(x, y) @ v) + mf.B_matrices(x, y) @ omega
    ux, uy = mf.motion_field(x, y, rho, v, omega)
    np.testing.assert_allclose(u, np.column_stack([ux, uy]), rtol=1e-13, atol=1e-13)
    th = rng.uniform(0, 2 * np.pi, 100)
    nx, ny = np.cos(th), np.sin(th)
    c, b = mf.normal_flow_rows(x, y, nx, ny)
    np.testing.assert_allclose(rho * (c @ v) + b @ omega, nx * ux + ny * uy, rtol=1e-12,
                               atol=1e-12)


def test_agrees_with_the_simulator_motion_field():
    from pcaflow.datasets.sim.motion import motion_field_px_s
    rng = np.random.default_rng(3)
    x, y = mf.random_image_points(rng, 50)
    z = rng.uniform(1, 4, 50)
    omega, v = _random_twist(rng)
    ux, uy = mf.motion_field(x, y, 1.0 / z, v, omega)
    np.testing.assert_allclose(motion_field_px_s(x, y, z, v, omega, 200.0, 210.0),
                               np.column_stack([200.0 * ux, 210.0 * uy]), rtol=1e-12)


def test_planar_flow_equals_the_motion_field_on_the_plane_and_is_gauge_free():
    rng = np.random.default_rng(4)
    N = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    d = 2.0
    x, y = mf.random_image_points(rng, 300)
    rho = mf.plane_inverse_depth(x, y, N, d)
    assert np.all(rho > 0)
    omega, v = _random_twist(rng)
    th = rng.uniform(0, 2 * np.pi, 300)
    nx, ny = np.cos(th), np.sin(th)
    ux, uy = mf.motion_field(x, y, rho, v, omega)
    M = mf.planar_matrix(omega, v / d, N)
    assert M[2, 2] == 0.0
    rows = mf.planar_flow_rows(x, y, nx, ny)
    np.testing.assert_allclose(rows @ mf.planar_params(M), nx * ux + ny * uy, rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(mf.planar_params(M + 0.7 * np.eye(3)), mf.planar_params(M),
                               atol=1e-15)
    # -([omega]x + w N^T) X is the velocity of the plane's points (eq. MF-1 on N . X = d) ...
    X = np.column_stack([x, y, np.ones_like(x)]) / rho[:, None]
    M_full = -(mf.hat(omega) + np.outer(v / d, N))
    np.testing.assert_allclose(X @ M_full.T, -v - np.cross(omega, X), rtol=1e-12, atol=1e-12)
    # ... and planar_matrix is it in the gauge M[2, 2] = 0
    np.testing.assert_allclose(M, M_full - M_full[2, 2] * np.eye(3), atol=1e-15)


def test_se3_exp_integrates_the_constant_twist_kinematics():
    rng = np.random.default_rng(5)
    omega, v = _random_twist(rng, 2.0, 1.5)
    dt = 0.7

    def f(_, s):
        R = s[:9].reshape(3, 3)
        return np.concatenate([(R @ mf.hat(omega)).ravel(), R @ v])

    sol = solve_ivp(f, (0.0, dt), np.concatenate([np.eye(3).ravel(), np.zeros(3)]),
                    rtol=1e-11, atol=1e-12)
    R, t = mf.se3_exp(omega, v, dt)
    np.testing.assert_allclose(R, sol.y[:9, -1].reshape(3, 3), atol=1e-8)
    np.testing.assert_allclose(t, sol.y[9:, -1], atol=1e-8)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6), st.floats(1e-8, 1.0))
def test_se3_log_inverts_exp(xi, scale):
    xi = np.array(xi) * scale
    if np.linalg.norm(xi[:3]) >= np.pi - 1e-3:
        xi[:3] *= (np.pi - 0.1) / np.linalg.norm(xi[:3])
    phi, rho = mf.se3_log(*mf.se3_exp(xi[:3], xi[3:]))
    np.testing.assert_allclose(np.concatenate([phi, rho]), xi, rtol=1e-7, atol=1e-9)


def test_normal_flow_from_vectors():
    nx, ny, m = mf.normal_flow_from_vectors(np.array([3.0, 0.0, -1.0]), np.array([4.0, 0.0, 0.0]))
    np.testing.assert_allclose(m, [5.0, 0.0, 1.0])
    np.testing.assert_allclose(nx[[0, 2]], [0.6, -1.0])
    np.testing.assert_allclose(ny[[0, 2]], [0.8, 0.0])
    assert np.isnan(nx[1]) and np.isnan(ny[1])


def test_synthetic_normal_flow_is_the_projected_motion_field_and_leaves_inputs_alone():
    rng = np.random.default_rng(6)
    x, y = mf.random_image_points(rng, 1000)
    x0, y0 = x.copy(), y.copy()
    omega, v = _random_twist(rng)
    d = mf.synthetic_normal_flow(rng, x, y, 0.5, v, omega, t0_us=1_000_000, duration_us=30_000)
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(y, y0)
    nx, ny, m = mf.normal_flow_from_vectors(d.vx_n, d.vy_n)
    # the measured vector is (n . u) n: parallel to n, and n . u = |vector|
    np.testing.assert_allclose(nx * d.ux + ny * d.uy, m, rtol=1e-9, atol=1e-12)
    assert d.t_us.dtype == np.int64 and np.all(np.diff(d.t_us) >= 0)
    assert d.t_us[0] >= 1_000_000 and d.t_us[-1] <= 1_030_000
    assert not d.outlier.any()
    d = mf.synthetic_normal_flow(rng, x, y, 0.5, v, omega, outlier_fraction=0.25)
    assert d.outlier.sum() == 250
    nx, ny, m = mf.normal_flow_from_vectors(d.vx_n, d.vy_n)
    bad = np.abs(nx * d.ux + ny * d.uy - m) > 1e-9
    assert np.all(bad <= d.outlier) and bad.sum() > 200


def test_inverse_depth_of_planes_picks_the_nearest_plane_in_front():
    rng = np.random.default_rng(7)
    # a 4 x 3 x 20 m corridor around the camera, which sits off-centre and turned
    planes = [((1, 0, 0), 2.0), ((-1, 0, 0), 2.0), ((0, 1, 0), 1.5), ((0, -1, 0), 1.5),
              ((0, 0, 1), 10.0), ((0, 0, -1), 10.0)]
    R, p = mf.se3_exp([0.1, -0.3, 0.2], [0.5, 0.2, 1.0], 1.0)
    x, y = mf.random_image_points(rng, 2000)
    rho = mf.inverse_depth_of_planes(x, y, planes, R, p)
    assert np.all(rho > 0)          # closed box: every ray meets a wall
    X_w = (np.column_stack([x, y, np.ones_like(x)]) / rho[:, None]) @ R.T + p
    inside = np.all([X_w @ np.asarray(n, float) <= d + 1e-9 for n, d in planes], axis=0)
    on_wall = np.any([np.abs(X_w @ np.asarray(n, float) - d) < 1e-9 for n, d in planes], axis=0)
    assert inside.all() and on_wall.all()
    # a single plane behind the camera gives points at infinity (0)
    assert np.all(mf.inverse_depth_of_planes(x, y, [((0, 0, -1), 1.0)]) == 0)


@pytest.mark.parametrize("phi", [np.zeros(3), np.array([1e-7, 0, 0]), np.array([0.3, -1.2, 2.0])])
def test_se3_exp_small_and_large_angles(phi):
    R, t = mf.se3_exp(phi, np.array([1.0, 2.0, 3.0]), 1.0)
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)
    if np.linalg.norm(phi) == 0:
        np.testing.assert_allclose(t, [1.0, 2.0, 3.0])
