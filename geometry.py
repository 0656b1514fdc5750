"""SO(3) and SE(3): hat, vee, exponentials, logarithms, Jacobians and tangent bases.

The one place Lie algebra lives; datasets, the simulator, VO and evaluation import it from here.

Conventions.
- Rotation vectors ``phi`` are in radians, ``R = Exp(phi)`` rotates vectors (``x' = R x``),
  ``hat(a) @ b = a x b``. Rotations returned by :func:`so3_log` have angles in ``[0, pi]``.
- SE(3) tangent vectors are ordered (rotation, translation), as GTSAM's ``Pose3``:
  ``Exp(phi, rho) = (Exp(phi), J_l(phi) rho)``, ``J_l`` the left Jacobian of SO(3). For a body
  moving with the constant body twist ``(omega, v)`` (rad/s, units/s) for ``dt`` seconds,
  ``se3_exp(omega, v, dt)`` is the end pose in the start frame.
- Jacobians follow Barfoot, *State Estimation for Robotics* (2017), §7.1.3:
  ``Exp(phi + d) ~ Exp(J_l(phi) d) Exp(phi) ~ Exp(phi) Exp(J_r(phi) d)``,
  ``J_r(phi) = J_l(-phi) = J_l(phi)^T``.

Every function takes any leading shape: vectors ``(..., 3)`` give matrices ``(..., 3, 3)``.
Near the identity (angle below :data:`SMALL_ANGLE_RAD`) the coefficients are taken from their
Taylor series, exact to rounding there; just above it the closed forms lose digits to
cancellation (``(1 - cos a) / a^2`` has a relative error of about ``1e-16 / a^2``), so
Jacobians are good to about 1e-12 at angles near 1e-4 rad and to rounding above 1e-2 rad.
One vector (shape ``(3,)``, the VO's per-window case)
goes through scalar arithmetic, a batch through array arithmetic; the two agree to rounding
(a few ulp), not bit for bit, because they round in a different order. The functions are
checked against scipy's ``Rotation`` and finite differences in ``tests/test_geometry.py``.
"""

from __future__ import annotations

import numpy as np

#: Below this angle (rad) the Rodrigues and Jacobian coefficients come from their series.
SMALL_ANGLE_RAD = 1e-4


def hat(w) -> np.ndarray:
    """Skew-symmetric matrices ``[w]x`` (..., 3, 3) of vectors (..., 3): ``hat(a) b = a x b``."""
    w = np.asarray(w, np.float64)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def vee(W) -> np.ndarray:
    """Inverse of :func:`hat`: the vectors (..., 3) of skew matrices (..., 3, 3).

    Reads ``W[2, 1], W[0, 2], W[1, 0]``; pass ``(W - W^T) / 2`` for a matrix that is only
    nearly skew.
    """
    W = np.asarray(W, np.float64)
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def _coefficients(phi: np.ndarray):
    """``sin(a)/a``, ``(1-cos a)/a^2``, ``(a-sin a)/a^3`` of ``a = |phi|`` (series near 0)."""
    a2 = np.einsum("...i,...i->...", phi, phi)
    a = np.sqrt(a2)
    small = a < SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, a)
    A = np.where(small, 1.0 - a2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(safe)) / safe ** 2)
    C = np.where(small, 1.0 / 6.0 - a2 / 120.0, (safe - np.sin(safe)) / safe ** 3)
    return A, B, C


def _coefficients_one(phi: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """:func:`_coefficients` of one vector (3,) in scalar arithmetic, and ``hat(phi)``."""
    th = float(np.linalg.norm(phi))
    if th < SMALL_ANGLE_RAD:
        t2 = th * th
        a, b, c = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th ** 2
        c = (th - np.sin(th)) / th ** 3
    return a, b, c, hat(phi)


def _inverse_coefficient(phi: np.ndarray) -> np.ndarray:
    """``(1 - (a/2) cot(a/2)) / a^2`` of ``a = |phi|`` (Barfoot eq. 7.45; series near 0)."""
    a = np.linalg.norm(phi, axis=-1)
    small = a < SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, a)
    return np.where(small, 1.0 / 12.0 + a ** 2 / 720.0,
                    (1.0 - (safe / 2.0) / np.tan(safe / 2.0)) / safe ** 2)


def so3_exp(phi) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors ``phi`` (..., 3), rad (Rodrigues)."""
    phi = np.asarray(phi, np.float64)
    if phi.shape == (3,):
        a, b, _, K = _coefficients_one(phi)
        return np.eye(3) + a * K + b * K @ K
    A, B, _ = _coefficients(phi)
    K = hat(phi)
    return np.eye(3) + A[..., None, None] * K + B[..., None, None] * (K @ K)


def so3_log(R) -> np.ndarray:
    """Rotation vectors (..., 3), rad, angle in ``[0, pi]``, of rotations ``R``.

    ``R``: rotation matrices (..., 3, 3) or a scipy ``Rotation`` (computed through its
    quaternion, accurate at every angle up to and including pi).
    """
    from scipy.spatial.transform import Rotation     # imported when used: scipy is slow to load
    if isinstance(R, Rotation):
        return R.as_rotvec()
    R = np.asarray(R, np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def so3_left_jacobian(phi) -> np.ndarray:
    """Left Jacobians (..., 3, 3): ``Exp(phi + d) ~ Exp(J_l(phi) d) Exp(phi)`` (Barfoot 7.77)."""
    phi = np.asarray(phi, np.float64)
    if phi.shape == (3,):
        _, b, c, K = _coefficients_one(phi)
        return np.eye(3) + b * K + c * K @ K
    _, B, C = _coefficients(phi)
    K = hat(phi)
    return np.eye(3) + B[..., None, None] * K + C[..., None, None] * (K @ K)


def so3_right_jacobian(phi) -> np.ndarray:
    """Right Jacobians (..., 3, 3): ``Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)``."""
    phi = np.asarray(phi, np.float64)
    if phi.shape == (3,):
        _, b, c, K = _coefficients_one(phi)
        return np.eye(3) - b * K + c * K @ K
    _, B, C = _coefficients(phi)
    K = hat(phi)
    return np.eye(3) - B[..., None, None] * K + C[..., None, None] * (K @ K)


def so3_left_jacobian_inv(phi) -> np.ndarray:
    """Inverse left Jacobians (..., 3, 3): ``I - K/2 + c K^2``, ``K = hat(phi)`` (Barfoot 7.45).

    ``c = (1 - (a/2) cot(a/2)) / a^2``, ``a = |phi|``; valid for ``a < 2 pi`` (at ``a = pi``,
    ``c = 1/pi^2``).
    """
    phi = np.asarray(phi, np.float64)
    c = _inverse_coefficient(phi)
    K = hat(phi)
    return np.eye(3) - 0.5 * K + c[..., None, None] * (K @ K)


def so3_right_jacobian_inv(phi) -> np.ndarray:
    """Inverse right Jacobians (..., 3, 3): ``I + K/2 + c K^2`` (``c`` as in the left one)."""
    phi = np.asarray(phi, np.float64)
    c = _inverse_coefficient(phi)
    K = hat(phi)
    return np.eye(3) + 0.5 * K + c[..., None, None] * (K @ K)


def se3_exp(phi, rho, dt: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """SE(3) exponential of ``dt (phi, rho)``: rotations (..., 3, 3) and translations (..., 3).

    ``phi``: rotation part (rad, or rad/s with ``dt`` in s); ``rho``: translation part (units,
    or units/s). The translation is ``J_l(dt phi) dt rho``. For a camera moving with the
    constant body twist ``(omega, v)`` for ``dt`` seconds this is ``T_start_end``.
    """
    phi = np.asarray(phi, np.float64) * float(dt)
    rho = np.asarray(rho, np.float64) * float(dt)
    if phi.shape == (3,) and rho.shape == (3,):
        a, b, c, K = _coefficients_one(phi)
        return np.eye(3) + a * K + b * K @ K, (np.eye(3) + b * K + c * K @ K) @ rho
    return so3_exp(phi), np.einsum("...ij,...j->...i", so3_left_jacobian(phi), rho)


def se3_log(R, t) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`se3_exp` (``dt = 1``): ``(phi, rho)``, each (..., 3).

    ``R``: rotation matrices (..., 3, 3) or a scipy ``Rotation``; ``t``: translations (..., 3).
    ``phi`` is the rotation vector (angle in ``[0, pi]``), ``rho = J_l(phi)^-1 t``.
    """
    phi = so3_log(R)
    rho = np.einsum("...ij,...j->...i", so3_left_jacobian_inv(phi), np.asarray(t, np.float64))
    return phi, rho


def tangent_basis(n, axis: int | None = None) -> np.ndarray:
    """3x2 orthonormal basis ``[t1, t2]`` of the plane orthogonal to the unit 3-vector ``n``.

    ``t1 = n x e / |n x e|``, ``t2 = n x t1`` (so ``(t1, t2, n)`` is right-handed), ``e`` the
    coordinate axis ``axis`` (0, 1, 2); by default the axis along which ``|n|`` is smallest,
    the best conditioned choice. The basis is a fixed function of ``n`` so that tangent
    coordinates of perturbations (unit normals, gravity directions) are reproducible.
    """
    n = np.asarray(n, np.float64)
    e = np.eye(3)[int(np.argmin(np.abs(n))) if axis is None else axis]
    t1 = _cross3(n, e)
    t1 /= np.linalg.norm(t1)
    return np.stack([t1, _cross3(n, t1)], axis=1)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors (same operations, without its per-call overhead)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
