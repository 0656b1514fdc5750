"""Camera trajectories of the simulator: smooth, analytic, with exact derivatives.

Frames. ``P`` is the plane frame: the textured plane is ``z_P = 0``, seen from ``z_P < 0``;
``x_P``, ``y_P`` are the texture axes (right and down in an unrotated view). ``c`` is the camera
frame (x right, y down, z forward, as :mod:`pcaflow.calib.camera`), which is also the IMU frame
(``T_c_imu`` = identity). ``w`` is the world frame, z up, gravity ``g_w = (0, 0, -9.81)`` m/s^2;
the plane is a vertical wall: ``R_w_P`` maps ``z_P`` (the viewing direction) to world ``+x``,
``x_P`` to ``-y`` and ``y_P`` to ``-z``; the world origin is the nominal camera position, and the
plane is at ``x_w = plane_depth_m``.

Trajectory. ``T_P_c(t) = (Exp(theta(t)), c(t))``: the camera centre ``c(t) = (0, 0, -D) + sum_k
A_k sin(2 pi f_k t + phi_k)`` per axis, and the rotation vector ``theta(t)`` a sum of sinusoids per
component likewise (``Exp`` the SO(3) exponential). The phases ``phi`` are drawn from the seed;
amplitudes and frequencies come from the preset. ``t`` is in seconds since the start of the
simulation. Derivatives are analytic: ``v_c = R^T c'`` (camera velocity in the camera frame),
``w_c = J_r(theta) theta'`` (body angular velocity; ``J_r`` the right Jacobian of SO(3)), and
the specific force ``f_c = R_w_c^T (R_w_P c'' - g_w)``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pcaflow._jit import njit
from pcaflow.errors import ConfigError
from pcaflow.geometry import so3_exp, so3_right_jacobian

MOTIONS = ("translation", "rotation", "6dof", "forward")

#: Gravity acceleration in the world frame, m/s^2 (z up).
GRAVITY_W = np.array([0.0, 0.0, -9.81])
#: Rotation world <- plane frame (columns: x_P, y_P, z_P in world coordinates).
R_W_P = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# Presets for a plane at 2 m (translations scale with the plane depth, so the image motion does
# not depend on it). Rows: x, y, z components; columns: sinusoid terms. Amplitudes in m / rad,
# frequencies in Hz. Image speeds peak at a few hundred px/s with fx = 200 px; the tilt of the
# optical axis from the plane normal stays below ~15 degrees so every ray meets the plane, and
# the depth stays within 2 m +- 0.35 m.
_PRESETS = {
    "translation": dict(
        pos_amp=[[0.35, 0.10], [0.25, 0.08], [0.25, 0.05]],
        pos_freq=[[0.55, 1.45], [0.45, 1.25], [0.35, 0.95]],
        rot_amp=[[0.02, 0.0], [0.02, 0.0], [0.03, 0.0]],
        rot_freq=[[0.5, 0.0], [0.6, 0.0], [0.4, 0.0]]),
    "rotation": dict(
        pos_amp=[[0.02, 0.0], [0.02, 0.0], [0.02, 0.0]],
        pos_freq=[[0.5, 0.0], [0.6, 0.0], [0.4, 0.0]],
        rot_amp=[[0.10, 0.03], [0.14, 0.04], [0.30, 0.06]],
        rot_freq=[[0.70, 1.60], [0.80, 1.90], [0.45, 1.20]]),
    "6dof": dict(
        pos_amp=[[0.25, 0.06], [0.18, 0.05], [0.2, 0.04]],
        pos_freq=[[0.50, 1.30], [0.60, 1.50], [0.40, 1.10]],
        rot_amp=[[0.07, 0.02], [0.09, 0.02], [0.18, 0.04]],
        rot_freq=[[0.65, 1.70], [0.75, 1.55], [0.45, 1.35]]),
    # along the optical axis: the image expands and contracts about the focus of expansion
    # (near the image centre); a little sideways motion and rotation keep edges of every
    # orientation moving
    "forward": dict(
        pos_amp=[[0.02, 0.0], [0.02, 0.0], [0.30, 0.05]],
        pos_freq=[[0.5, 0.0], [0.6, 0.0], [0.50, 1.30]],
        rot_amp=[[0.01, 0.0], [0.01, 0.0], [0.02, 0.0]],
        rot_freq=[[0.5, 0.0], [0.6, 0.0], [0.4, 0.0]]),
}


def _sinusoids(t, amp, freq, phase, order: int) -> np.ndarray:
    """``order``-th time derivative of ``sum_k amp sin(2 pi f t + phase)`` per row; (N, 3)."""
    t = np.asarray(t, np.float64).reshape(-1)
    w = 2.0 * math.pi * freq                                  # (3, K)
    arg = w[None] * t[:, None, None] + phase[None]            # (N, 3, K)
    wave = np.sin(arg + order * math.pi / 2.0)                # d/dt sin(x) = sin(x + pi/2)
    return np.sum(amp[None] * w[None] ** order * wave, axis=2)


@njit
def _state_kernel(t, depth, pos_amp, pos_freq, pos_phase, rot_amp, rot_freq, rot_phase,
                  R_out, c_out, v_out, w_out):
    """Pose ``(R_P_c, c_P)`` and twist ``(v_c, w_c)`` at every time of ``t`` (see CameraMotion)."""
    n_terms = pos_amp.shape[1]
    n_rot = rot_amp.shape[1]
    theta = np.empty(3)
    rate = np.empty(3)
    vel = np.empty(3)
    two_pi = 2.0 * math.pi
    for n in range(t.shape[0]):
        for i in range(3):
            p = 0.0
            dp = 0.0
            for k in range(n_terms):
                om = two_pi * pos_freq[i, k]
                arg = om * t[n] + pos_phase[i, k]
                p += pos_amp[i, k] * math.sin(arg)
                dp += pos_amp[i, k] * om * math.cos(arg)
            c_out[n, i] = p - depth if i == 2 else p
            vel[i] = dp
            r = 0.0
            dr = 0.0
            for k in range(n_rot):
                om = two_pi * rot_freq[i, k]
                arg = om * t[n] + rot_phase[i, k]
                r += rot_amp[i, k] * math.sin(arg)
                dr += rot_amp[i, k] * om * math.cos(arg)
            theta[i] = r
            rate[i] = dr
        a2 = theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2]
        if a2 < 1e-8:
            A = 1.0 - a2 / 6.0
            B = 0.5 - a2 / 24.0
            C = 1.0 / 6.0 - a2 / 120.0
        else:
            a = math.sqrt(a2)
            A = math.sin(a) / a
            B = (1.0 - math.cos(a)) / a2
            C = (a - math.sin(a)) / (a2 * a)
        x, y, z = theta[0], theta[1], theta[2]
        # K = hat(theta); K^2 = theta theta^T - a2 I
        K = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
        for i in range(3):
            for j in range(3):
                k2 = theta[i] * theta[j] - (a2 if i == j else 0.0)
                eye = 1.0 if i == j else 0.0
                R_out[n, i, j] = eye + A * K[i][j] + B * k2
        for i in range(3):
            acc = 0.0
            for j in range(3):
                k2 = theta[i] * theta[j] - (a2 if i == j else 0.0)
                eye = 1.0 if i == j else 0.0
                acc += (eye - B * K[i][j] + C * k2) * rate[j]
            w_out[n, i] = acc
        for i in range(3):
            v_out[n, i] = R_out[n, 0, i] * vel[0] + R_out[n, 1, i] * vel[1] + R_out[n, 2, i] * vel[2]


@dataclasses.dataclass(frozen=True, eq=False)
class CameraMotion:
    """Analytic pose ``T_P_c(t)`` of the camera relative to the plane frame (see module doc).

    Arrays are (3, K): one row per axis x, y, z, one column per sinusoid term. ``pos_*`` give the
    camera centre in metres, ``rot_*`` the rotation vector in radians; ``*_freq_hz`` in Hz,
    ``*_phase`` in radians. ``plane_depth_m``: distance of the nominal camera centre from the
    plane, metres. Times ``t`` are seconds since the start of the simulation.
    """

    plane_depth_m: float
    pos_amp: np.ndarray
    pos_freq_hz: np.ndarray
    pos_phase: np.ndarray
    rot_amp: np.ndarray
    rot_freq_hz: np.ndarray
    rot_phase: np.ndarray

    # -- plane frame ------------------------------------------------------------------------
    def position_P(self, t) -> np.ndarray:
        """Camera centre ``c(t)`` in the plane frame (N, 3), metres."""
        base = np.array([0.0, 0.0, -self.plane_depth_m])
        return base + _sinusoids(t, self.pos_amp, self.pos_freq_hz, self.pos_phase, 0)

    def velocity_P(self, t) -> np.ndarray:
        """``c'(t)`` in the plane frame (N, 3), m/s."""
        return _sinusoids(t, self.pos_amp, self.pos_freq_hz, self.pos_phase, 1)

    def acceleration_P(self, t) -> np.ndarray:
        """``c''(t)`` in the plane frame (N, 3), m/s^2."""
        return _sinusoids(t, self.pos_amp, self.pos_freq_hz, self.pos_phase, 2)

    def rotvec(self, t) -> np.ndarray:
        """Rotation vector ``theta(t)`` (N, 3), rad, with ``R_P_c = Exp(theta)``."""
        return _sinusoids(t, self.rot_amp, self.rot_freq_hz, self.rot_phase, 0)

    def rotation_P(self, t) -> np.ndarray:
        """``R_P_c(t)`` (N, 3, 3)."""
        return so3_exp(self.rotvec(t))

    def pose_P(self, t) -> tuple[np.ndarray, np.ndarray]:
        """``(R_P_c (N, 3, 3), c_P (N, 3))`` at times ``t`` (s)."""
        return self.rotation_P(t), self.position_P(t)

    # -- camera frame -----------------------------------------------------------------------
    def angular_velocity_c(self, t) -> np.ndarray:
        """Body angular velocity ``w_c`` (N, 3), rad/s: ``R^T R' = hat(w_c)``."""
        theta = self.rotvec(t)
        rate = _sinusoids(t, self.rot_amp, self.rot_freq_hz, self.rot_phase, 1)
        return np.einsum("nij,nj->ni", so3_right_jacobian(theta), rate)

    def linear_velocity_c(self, t) -> np.ndarray:
        """Camera velocity in the camera frame ``v_c = R_P_c^T c'`` (N, 3), m/s."""
        return np.einsum("nji,nj->ni", self.rotation_P(t), self.velocity_P(t))

    def state(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(R_P_c (N, 3, 3), c_P (N, 3), v_c (N, 3), w_c (N, 3))`` at times ``t`` (s).

        The same values as :meth:`rotation_P`, :meth:`position_P`, :meth:`linear_velocity_c`
        and :meth:`angular_velocity_c`, computed in one compiled pass (per-event ground truth
        needs millions of them).
        """
        t = np.ascontiguousarray(t, dtype=np.float64).reshape(-1)
        n = len(t)
        R, c, v, w = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        _state_kernel(t, float(self.plane_depth_m), *(np.ascontiguousarray(a, np.float64) for a in (
            self.pos_amp, self.pos_freq_hz, self.pos_phase, self.rot_amp, self.rot_freq_hz,
            self.rot_phase)), R, c, v, w)
        return R, c, v, w

    # -- world frame ------------------------------------------------------------------------
    @property
    def p_w_P(self) -> np.ndarray:
        """Origin of the plane frame in the world, metres (the world origin is the nominal camera)."""
        return R_W_P @ np.array([0.0, 0.0, self.plane_depth_m])

    def pose_w(self, t) -> tuple[np.ndarray, np.ndarray]:
        """``T_w_c(t)`` as ``(R_w_c (N, 3, 3), p_w_c (N, 3))``."""
        R, c = self.pose_P(t)
        return R_W_P @ R, c @ R_W_P.T + self.p_w_P

    def specific_force_c(self, t) -> np.ndarray:
        """Accelerometer reading without noise: ``R_w_c^T (a_w - g_w)`` (N, 3), m/s^2."""
        R_w_c, _ = self.pose_w(t)
        a_w = self.acceleration_P(t) @ R_W_P.T
        return np.einsum("nji,nj->ni", R_w_c, a_w - GRAVITY_W)


def static_motion(plane_depth_m: float = 2.0) -> CameraMotion:
    """A camera at rest at the nominal pose (used by the stripes scene)."""
    z = np.zeros((3, 0))
    return CameraMotion(plane_depth_m, z, z, z, z, z, z)


def preset_motion(name: str, rng: np.random.Generator, plane_depth_m: float = 2.0,
                  speed_scale: float = 1.0) -> CameraMotion:
    """The motion preset ``name`` (:data:`MOTIONS`) with phases drawn from ``rng``.

    ``speed_scale`` multiplies every frequency (the poses visited stay the same, image speeds
    scale by it). Translations scale with ``plane_depth_m / 2``.
    """
    if name not in _PRESETS:
        raise ConfigError(f"unknown motion preset {name!r}; expected one of {MOTIONS}")
    if not (plane_depth_m > 0 and math.isfinite(plane_depth_m)):
        raise ConfigError(f"plane_depth_m must be positive, got {plane_depth_m}")
    if not (speed_scale > 0 and math.isfinite(speed_scale)):
        raise ConfigError(f"motion speed scale must be positive, got {speed_scale}")
    pre = {k: np.asarray(v, np.float64) for k, v in _PRESETS[name].items()}
    phases = rng.uniform(0.0, 2.0 * math.pi, size=(2,) + pre["pos_amp"].shape)
    return CameraMotion(plane_depth_m,
                        pre["pos_amp"] * (plane_depth_m / 2.0), pre["pos_freq"] * speed_scale,
                        phases[0], pre["rot_amp"], pre["rot_freq"] * speed_scale, phases[1])


def motion_field_px_s(xn, yn, depth_m, v_c, w_c, fx: float, fy: float) -> np.ndarray:
    """Image velocity (N, 2), px/s, of static scene points seen at normalized ``(xn, yn)``.

    The classic motion field of a camera moving with ``v_c`` (m/s) and ``w_c`` (rad/s), both
    in the camera frame, for points at depth ``depth_m`` (Longuet-Higgins & Prazdny 1980):
    ``u = (1/Z) [[-1, 0, x], [0, -1, y]] v + [[x y, -(1 + x^2), y], [1 + y^2, -x y, -x]] w``,
    scaled to pixels by ``fx``, ``fy``. Arrays broadcast.
    """
    xn, yn, z = np.asarray(xn, float), np.asarray(yn, float), np.asarray(depth_m, float)
    v_c, w_c = np.asarray(v_c, float), np.asarray(w_c, float)
    vx, vy, vz = v_c[..., 0], v_c[..., 1], v_c[..., 2]
    wx, wy, wz = w_c[..., 0], w_c[..., 1], w_c[..., 2]
    ux = (-vx + xn * vz) / z + xn * yn * wx - (1.0 + xn * xn) * wy + yn * wz
    uy = (-vy + yn * vz) / z + (1.0 + yn * yn) * wx - xn * yn * wy - xn * wz
    return np.stack([fx * ux, fy * uy], axis=-1)


def plane_depth_along_rays(R_P_c: np.ndarray, c_P: np.ndarray, xn, yn) -> np.ndarray:
    """Depth ``Z`` (camera z, metres) of the plane ``z_P = 0`` along rays ``(xn, yn, 1)``.

    ``R_P_c`` (3, 3) and ``c_P`` (3,) for one pose; ``xn``, ``yn`` any shape. NaN where the ray
    does not meet the plane in front of the camera.
    """
    dz = R_P_c[2, 0] * np.asarray(xn) + R_P_c[2, 1] * np.asarray(yn) + R_P_c[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -c_P[2] / dz
    return np.where((dz > 0) & (s > 0), s, np.nan)
