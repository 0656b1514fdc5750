"""The instantaneous motion field of a rigid scene and synthetic normal flow drawn from it.

Conventions. Camera frame x right, y down, z forward; normalized image point ``x = (x, y)`` =
``(X/Z, Y/Z)``, ``xbar = (x, y, 1)``. The camera moves with linear velocity ``v`` (m/s) and
angular velocity ``omega`` (rad/s), both in its own (body) frame: its pose ``T_w_c`` evolves as
``R' = R [omega]x``, ``p' = R v``, so a static point seen in the camera frame moves as
``X' = -v - omega x X`` (eq. MF-1). Differentiating ``x = X/Z`` gives the motion field of
Longuet-Higgins & Prazdny (1980), eq. MF-2::

    u(x) = rho(x) A(x) v + B(x) omega,      rho = 1/Z (inverse depth, 1/m)
    A(x) = [[-1, 0, x], [0, -1, y]]
    B(x) = [[x y, -(1 + x^2), y], [1 + y^2, -x y, -x]]

in 1/s (normalized units per second). The signs are checked against a finite-difference
projection of a moving point in ``tests/test_vo_motion_field.py``.

Normal flow. An event with unit normal ``n`` (the local intensity-gradient direction) measures
only ``m = n . u`` (eq. MF-3); with ``c = A^T n`` and ``b = B^T n`` (both 3-vectors, see
:func:`normal_flow_rows`) that is the linear equation ``rho c . v + b . omega = m``.

Planar scene. For points on the plane ``N . X = d`` (unit normal ``N``, distance ``d > 0``,
camera frame), ``rho = N . xbar / d`` and eq. MF-1 becomes ``X' = M X`` with
``M = -([omega]x + w N^T)``, ``w = v / d`` (1/s). The field of a linear 3-D field ``M X`` is
``u = (M xbar)_{1,2} - x (M xbar)_3`` (eq. MF-4), unchanged by ``M -> M + lambda I``: the
8-parameter quadratic (planar) flow, see :func:`planar_flow_rows`.

Rigid motion over a window with constant twist ``xi = (omega, v)``: ``T_k_k+1 = Exp(dt xi)``
(SE(3) exponential, :func:`se3_exp`), the pose of the camera at the window end in the camera
frame at the window start. Tangent vectors are ordered (rotation, translation), as GTSAM's
``Pose3``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pcaflow.geometry import hat, se3_exp, se3_log  # noqa: F401  (re-exported)


# -- the model -------------------------------------------------------------------------------
def A_matrices(xn, yn) -> np.ndarray:
    """``A(x)`` of eq. MF-2 for each point: float64 (N, 2, 3), unitless."""
    x, y = np.broadcast_arrays(np.asarray(xn, float).ravel(), np.asarray(yn, float).ravel())
    out = np.zeros((x.size, 2, 3))
    out[:, 0, 0] = -1.0
    out[:, 1, 1] = -1.0
    out[:, 0, 2] = x
    out[:, 1, 2] = y
    return out


def B_matrices(xn, yn) -> np.ndarray:
    """``B(x)`` of eq. MF-2 for each point: float64 (N, 2, 3), unitless."""
    x, y = np.broadcast_arrays(np.asarray(xn, float).ravel(), np.asarray(yn, float).ravel())
    out = np.empty((x.size, 2, 3))
    out[:, 0, 0] = x * y
    out[:, 0, 1] = -(1.0 + x * x)
    out[:, 0, 2] = y
    out[:, 1, 0] = 1.0 + y * y
    out[:, 1, 1] = -x * y
    out[:, 1, 2] = -x
    return out


def motion_field(xn, yn, inv_depth, v, omega) -> tuple[np.ndarray, np.ndarray]:
    """Motion field ``(ux, uy)`` of eq. MF-2, 1/s, at normalized points ``(xn, yn)``.

    ``inv_depth``: 1/m per point (or scalar); ``v`` (3,) m/s and ``omega`` (3,) rad/s in the
    camera frame.
    """
    x = np.asarray(xn, float)
    y = np.asarray(yn, float)
    rho = np.asarray(inv_depth, float)
    vx, vy, vz = np.asarray(v, float)
    wx, wy, wz = np.asarray(omega, float)
    ux = rho * (-vx + x * vz) + x * y * wx - (1.0 + x * x) * wy + y * wz
    uy = rho * (-vy + y * vz) + (1.0 + y * y) * wx - x * y * wy - x * wz
    return ux, uy


def normal_flow_rows(xn, yn, nx, ny) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the normal-flow equation MF-3: ``c = A(x)^T n`` and ``b = B(x)^T n``, (N, 3) each.

    An event then satisfies ``rho c . v + b . omega = m`` (1/s).
    """
    x, y = np.asarray(xn, float), np.asarray(yn, float)
    nx, ny = np.asarray(nx, float), np.asarray(ny, float)
    c = np.stack([-nx, -ny, nx * x + ny * y], axis=-1)
    b = np.stack([nx * x * y + ny * (1.0 + y * y),
                  -nx * (1.0 + x * x) - ny * x * y,
                  nx * y - ny * x], axis=-1)
    return c, b


def normal_flow_from_vectors(vx_n, vy_n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit direction ``(nx, ny)`` and magnitude ``m`` (1/s) of normal-flow vectors (1/s).

    ``n = u_n / |u_n|``, ``m = |u_n|``; zero vectors give NaN direction (no equation).
    """
    vx, vy = np.asarray(vx_n, float), np.asarray(vy_n, float)
    m = np.hypot(vx, vy)
    with np.errstate(divide="ignore", invalid="ignore"):
        good = m > 0
        nx = np.where(good, vx / np.where(good, m, 1.0), np.nan)
        ny = np.where(good, vy / np.where(good, m, 1.0), np.nan)
    return nx, ny, m


def planar_flow_rows(xn, yn, nx, ny) -> np.ndarray:
    """Rows (N, 8) of the normal-flow equation for the planar flow of eq. MF-4.

    The parameters are ``M`` with the gauge ``M[2, 2] = 0``, in the order
    ``(M00, M01, M02, M10, M11, M12, M20, M21)``; ``rows @ params = n . u`` (1/s).
    """
    x, y = np.asarray(xn, float), np.asarray(yn, float)
    nx, ny = np.asarray(nx, float), np.asarray(ny, float)
    return np.stack([nx * x, nx * y, nx, ny * x, ny * y, ny,
                     -(nx * x * x + ny * x * y), -(nx * x * y + ny * y * y)], axis=-1)


def planar_matrix(omega, w, normal) -> np.ndarray:
    """``M = -([omega]x + w N^T)`` (1/s) of eq. MF-4, in the gauge ``M[2, 2] = 0``."""
    M = -(hat(omega) + np.outer(np.asarray(w, float), np.asarray(normal, float)))
    return M - M[2, 2] * np.eye(3)


def planar_params(M) -> np.ndarray:
    """The 8 planar-flow parameters of :func:`planar_flow_rows` from a 3x3 ``M`` (any gauge)."""
    M = np.asarray(M, float) - M[2, 2] * np.eye(3)
    return np.concatenate([M[0], M[1], M[2, :2]])


def plane_inverse_depth(xn, yn, normal, distance) -> np.ndarray:
    """Inverse depth ``rho = N . xbar / d`` (1/m) of the plane ``N . X = d`` along the rays."""
    nx, ny, nz = np.asarray(normal, float)
    return (nx * np.asarray(xn, float) + ny * np.asarray(yn, float) + nz) / float(distance)


# -- synthetic data for tests and simulations ------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class SyntheticNormalFlow:
    """Normal flow drawn from a known motion: the input of ``estimate_window``.

    ``xn``, ``yn``: normalized points; ``vx_n``, ``vy_n``: measured normal-flow vectors (1/s);
    ``t_us``: int64 event times; ``inv_depth``: true 1/m; ``ux``, ``uy``: true full flow (1/s);
    ``outlier``: bool, True where the measurement was replaced by a random one.
    """

    xn: np.ndarray
    yn: np.ndarray
    vx_n: np.ndarray
    vy_n: np.ndarray
    t_us: np.ndarray
    inv_depth: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    outlier: np.ndarray

    def __len__(self) -> int:
        return len(self.xn)


def random_image_points(rng: np.random.Generator, n: int, half_width: float = 0.6,
                        half_height: float = 0.45) -> tuple[np.ndarray, np.ndarray]:
    """``n`` normalized points uniform in ``[-half_width, half_width] x [-half_height, ...]``.

    The defaults are a DAVIS240 field of view (240 x 180 px at f = 200 px).
    """
    return (rng.uniform(-half_width, half_width, n), rng.uniform(-half_height, half_height, n))


def synthetic_normal_flow(rng: np.random.Generator, xn, yn, inv_depth, v, omega, *,
                          t0_us: int = 0, duration_us: int = 20_000,
                          magnitude_noise: float = 0.0, direction_noise_rad: float = 0.0,
                          outlier_fraction: float = 0.0,
                          outlier_scale: float | None = None,
                          omega_rate=None) -> SyntheticNormalFlow:
    """Normal flow of the motion field MF-2 along random gradient directions, with noise.

    Each point gets a gradient direction ``n`` uniform on the circle; the measured normal flow
    is ``(n . u + e) n_meas`` with ``e ~ N(0, magnitude_noise^2)`` (1/s) and ``n_meas`` ``n``
    turned by ``N(0, direction_noise_rad^2)``. A fraction ``outlier_fraction`` of the points
    (chosen at random) get instead a random direction and a magnitude uniform in
    ``[0, outlier_scale]`` (default: twice the largest true flow speed). Times are uniform in
    ``[t0_us, t0_us + duration_us]``, sorted. ``omega_rate`` (3,), rad/s^2: the angular
    velocity changes over the window, ``omega + omega_rate (t - t_mid)`` (``omega`` at the
    middle ``t_mid``; the flow's reported ``ux``, ``uy`` are those at the middle). Inputs are
    not modified.
    """
    x = np.array(xn, float)
    y = np.array(yn, float)
    n = x.size
    rho = np.broadcast_to(np.asarray(inv_depth, float), x.shape).copy()
    ux, uy = motion_field(x, y, rho, v, omega)
    theta = rng.uniform(0.0, 2.0 * np.pi, n)
    m = np.cos(theta) * ux + np.sin(theta) * uy + magnitude_noise * rng.standard_normal(n)
    theta_meas = theta + direction_noise_rad * rng.standard_normal(n)
    vx, vy = m * np.cos(theta_meas), m * np.sin(theta_meas)
    outlier = np.zeros(n, bool)
    n_out = int(round(outlier_fraction * n))
    if n_out:
        idx = rng.choice(n, n_out, replace=False)
        outlier[idx] = True
        scale = (2.0 * float(np.max(np.hypot(ux, uy))) if outlier_scale is None
                 else float(outlier_scale))
        mag = rng.uniform(0.0, scale, n_out)
        ang = rng.uniform(0.0, 2.0 * np.pi, n_out)
        vx[idx], vy[idx] = mag * np.cos(ang), mag * np.sin(ang)
    t_us = np.sort(rng.integers(t0_us, t0_us + duration_us + 1, n)).astype(np.int64)
    if omega_rate is not None:
        tau = (t_us - (t0_us + duration_us / 2.0)) * 1e-6
        ax, ay = motion_field(x, y, 0.0, np.zeros(3), np.asarray(omega_rate, float))
        dm = tau * (np.cos(theta) * ax + np.sin(theta) * ay)
        keep = ~outlier
        vx[keep] += dm[keep] * np.cos(theta_meas[keep])
        vy[keep] += dm[keep] * np.sin(theta_meas[keep])
    return SyntheticNormalFlow(x, y, vx, vy, t_us, rho, ux, uy, outlier)


def inverse_depth_of_planes(xn, yn, planes, R_w_c=None, p_w_c=None) -> np.ndarray:
    """Inverse depth (1/m) of the nearest of several planes along the rays ``(xn, yn, 1)``.

    ``planes``: sequence of ``(normal_w (3,), d_w)`` for ``normal_w . X_w = d_w`` in the world
    frame; the camera pose ``T_w_c = (R_w_c, p_w_c)`` (identity by default). 0 where no plane is
    in front of the camera (a point at infinity). Builds box-like scenes (rooms, corridors).
    """
    R = np.eye(3) if R_w_c is None else np.asarray(R_w_c, float)
    p = np.zeros(3) if p_w_c is None else np.asarray(p_w_c, float)
    x = np.asarray(xn, float)
    y = np.asarray(yn, float)
    rho = np.zeros(np.broadcast(x, y).shape)
    for normal_w, d_w in planes:
        nc = R.T @ np.asarray(normal_w, float)     # plane normal in the camera frame
        dc = float(d_w) - float(np.asarray(normal_w, float) @ p)
        r = (nc[0] * x + nc[1] * y + nc[2]) / dc  # > 0 when the ray meets it in front
        rho = np.maximum(rho, np.where(r > 0, r, 0.0))
    return rho
