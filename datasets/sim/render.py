"""Rendering kernels of the simulator: log intensity at pixel centres, and its gradient.

Plane scenes: the ray of pixel ``(x, y)`` (integer = pixel centre), ``d = R_P_c (xn, yn, 1)``
with ``(xn, yn)`` the pixel centre's undistorted normalized coordinates (the camera's
undistortion table, :meth:`pcaflow.calib.CameraModel.undistortion_lut`; for a pinhole
``xn = (x - cx) / fx``, ``yn = (y - cy) / fy``), meets the plane ``z_P = 0`` at ``c + s d``,
``s = -c_z / d_z`` (which is also the point's depth ``Z`` in the camera); its texture
coordinates ``(a, b) = (c_x + s d_x, c_y + s d_y)`` (metres) are looked up bilinearly in the
periodic log-intensity texture (:mod:`pcaflow.datasets.sim.scene`). Through a lens the image is
thus rendered in distorted pixels: every sensor pixel sees the scene along its own ray.

The gradient of the rendered log intensity is analytic: the bilinear interpolant's derivative
in texture coordinates times the Jacobian of the normalized -> plane map,
``da/dxn = s (R[0, 0] - d_x R[2, 0] / d_z)`` (likewise for yn, b), then through the lens:
``grad_px = (dn/dpx)^T grad_n``. The motion field is computed in normalized coordinates
(Longuet-Higgins & Prazdny) and mapped to pixels by the lens Jacobian ``dpx/dn``
(:meth:`~pcaflow.calib.CameraModel.pixel_jacobian`). A pinhole keeps the plain ``fx``, ``fy``
arithmetic, so its output does not depend on the table.

Stripes scene: ``L(x, y, t) = ln(lo + (hi - lo) (1/2 + 1/2 tanh(k sin(2 pi u / P))))`` with
``u = x - speed(y) t - offset(y)``, gradient ``(dL/du, 0)``.

All kernels are private and take arrays and scalars only; :mod:`pcaflow.datasets.sim.simulator`
validates and allocates.
"""

from __future__ import annotations

import math

import numpy as np

from pcaflow._jit import njit


@njit
def _bilinear_periodic(tex, ua, vb):
    """Value and derivatives (per texel) of the periodic bilinear interpolant at texel coords."""
    rows, cols = tex.shape
    fa = math.floor(ua)
    fb = math.floor(vb)
    wa = ua - fa
    wb = vb - fb
    i0 = int(fa) % cols
    j0 = int(fb) % rows
    i1 = (i0 + 1) % cols
    j1 = (j0 + 1) % rows
    v00 = np.float64(tex[j0, i0])
    v01 = np.float64(tex[j0, i1])
    v10 = np.float64(tex[j1, i0])
    v11 = np.float64(tex[j1, i1])
    top = v00 + wa * (v01 - v00)
    bot = v10 + wa * (v11 - v10)
    value = top + wb * (bot - top)
    d_ua = (v01 - v00) + wb * ((v11 - v10) - (v01 - v00))
    d_vb = bot - top
    return value, d_ua, d_vb


#: Lens models of the kernels: ``lens`` argument values.
LENS_IDS = {"none": 0, "radtan": 1, "equidistant": 2}


def lens_coefficients(camera) -> tuple[int, np.ndarray]:
    """``(lens id, coefficients (8,) float64)`` of a CameraModel for :func:`_distort`.

    radtan: ``k1 k2 p1 p2 k3 k4 k5 k6`` (missing ones zero); equidistant: ``k1 k2 k3 k4``.
    """
    k = np.zeros(8)
    k[:len(camera.dist_coeffs)] = camera.dist_coeffs
    return LENS_IDS[camera.distortion], k


@njit
def _distort(xn, yn, lens, k):
    """Distorted normalized coordinates of undistorted ``(xn, yn)`` (as calib.distortion)."""
    if lens == 1:
        r2 = xn * xn + yn * yn
        num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
        den = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
        a = num / den
        return (a * xn + 2.0 * k[2] * xn * yn + k[3] * (r2 + 2.0 * xn * xn),
                a * yn + k[2] * (r2 + 2.0 * yn * yn) + 2.0 * k[3] * xn * yn)
    if lens == 2:
        r = math.sqrt(xn * xn + yn * yn)
        if r < 1e-8:
            return xn, yn
        th = math.atan(r)
        t2 = th * th
        s = th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) / r
        return s * xn, s * yn
    return xn, yn


@njit
def _render_plane_kernel(R, c, rays, lens, k, fx, fy, cx, cy, tex, inv_texel, prev_ab, check_prev,
                         L_out, ab_out):
    """Render log intensity ``L_out`` (H, W) and texture coordinates ``ab_out`` (H, W, 2), m.

    ``rays`` (H, W, 2): undistorted normalized coordinates of every pixel centre. If
    ``check_prev``, also project the plane points ``prev_ab`` (seen at the previous sample)
    into this pose, through the lens (``lens``, ``k``, see :func:`_distort`), and return the
    largest image displacement over all pixels (px); otherwise return 0. Returns -1 if a
    pixel's ray does not meet the plane in front of the camera.
    """
    H, W = L_out.shape
    c0, c1, c2 = c[0], c[1], c[2]
    max_disp = 0.0
    for y in range(H):
        for x in range(W):
            xn = rays[y, x, 0]
            yn = rays[y, x, 1]
            dx = R[0, 0] * xn + R[0, 1] * yn + R[0, 2]
            dy = R[1, 0] * xn + R[1, 1] * yn + R[1, 2]
            dz = R[2, 0] * xn + R[2, 1] * yn + R[2, 2]
            if not dz > 0.0:
                return -1.0
            s = -c2 / dz
            if not s > 0.0:
                return -1.0
            a = c0 + s * dx
            b = c1 + s * dy
            value, _, _ = _bilinear_periodic(tex, a * inv_texel, b * inv_texel)
            L_out[y, x] = value
            ab_out[y, x, 0] = a
            ab_out[y, x, 1] = b
            if check_prev:
                px = prev_ab[y, x, 0] - c0
                py = prev_ab[y, x, 1] - c1
                pz = -c2
                # camera coordinates R^T (X_P - c)
                xc = R[0, 0] * px + R[1, 0] * py + R[2, 0] * pz
                yc = R[0, 1] * px + R[1, 1] * py + R[2, 1] * pz
                zc = R[0, 2] * px + R[1, 2] * py + R[2, 2] * pz
                if not zc > 0.0:
                    return -1.0
                if lens == 0:
                    ex = fx * xc / zc + cx - x
                    ey = fy * yc / zc + cy - y
                else:
                    ux, uy = _distort(xc / zc, yc / zc, lens, k)
                    ex = fx * ux + cx - x
                    ey = fy * uy + cy - y
                disp = math.sqrt(ex * ex + ey * ey)
                if disp > max_disp:
                    max_disp = disp
    return max_disp


@njit
def _plane_groundtruth_kernel(x, y, rays, jac, jac_inv, pinhole, R, c, v, w, fx, fy, tex,
                              inv_texel, flow_out, grad_out, flow_n_out, grad_n_out, depth_out):
    """Per-event motion field and log-intensity gradient for a plane scene.

    ``x``, ``y`` (N,) integer pixels; ``rays`` (H, W, 2) their undistorted normalized
    coordinates, ``jac`` (H, W, 2, 2) ``d(pixel)/d(normalized)`` and ``jac_inv`` its inverse
    (unused if ``pinhole``, where ``fx``, ``fy`` give both); ``R`` (N, 3, 3) ``R_P_c``, ``c``
    (N, 3) camera centre in the plane frame, ``v`` (N, 3) m/s and ``w`` (N, 3) rad/s the camera
    twist in the camera frame, each at the event's time. Writes the motion field in pixels
    (px/s) and normalized coordinates (1/s), the gradient per pixel (1/px) and per normalized
    unit, and the depth (m). Returns 0, or -1 if a ray misses the plane.
    """
    for n in range(x.shape[0]):
        xi = x[n]
        yi = y[n]
        xn = rays[yi, xi, 0]
        yn = rays[yi, xi, 1]
        dx = R[n, 0, 0] * xn + R[n, 0, 1] * yn + R[n, 0, 2]
        dy = R[n, 1, 0] * xn + R[n, 1, 1] * yn + R[n, 1, 2]
        dz = R[n, 2, 0] * xn + R[n, 2, 1] * yn + R[n, 2, 2]
        if not dz > 0.0:
            return -1
        s = -c[n, 2] / dz
        if not s > 0.0:
            return -1
        depth_out[n] = s
        # motion field (Longuet-Higgins & Prazdny), depth Z = s
        ux = (-v[n, 0] + xn * v[n, 2]) / s + xn * yn * w[n, 0] - (1.0 + xn * xn) * w[n, 1] + yn * w[n, 2]
        uy = (-v[n, 1] + yn * v[n, 2]) / s + (1.0 + yn * yn) * w[n, 0] - xn * yn * w[n, 1] - xn * w[n, 2]
        flow_n_out[n, 0] = ux
        flow_n_out[n, 1] = uy
        a = c[n, 0] + s * dx
        b = c[n, 1] + s * dy
        _, d_ua, d_vb = _bilinear_periodic(tex, a * inv_texel, b * inv_texel)
        La = d_ua * inv_texel
        Lb = d_vb * inv_texel
        # d(a, b)/d(xn, yn): derivative of the ray-plane intersection
        a_xn = s * (R[n, 0, 0] - dx * R[n, 2, 0] / dz)
        b_xn = s * (R[n, 1, 0] - dy * R[n, 2, 0] / dz)
        a_yn = s * (R[n, 0, 1] - dx * R[n, 2, 1] / dz)
        b_yn = s * (R[n, 1, 1] - dy * R[n, 2, 1] / dz)
        gxn = La * a_xn + Lb * b_xn
        gyn = La * a_yn + Lb * b_yn
        grad_n_out[n, 0] = gxn
        grad_n_out[n, 1] = gyn
        if pinhole:
            flow_out[n, 0] = fx * ux
            flow_out[n, 1] = fy * uy
            # the same derivative per pixel, in the arithmetic of the pinhole simulator
            ddx_x = R[n, 0, 0] / fx
            ddy_x = R[n, 1, 0] / fx
            ddz_x = R[n, 2, 0] / fx
            ddx_y = R[n, 0, 1] / fy
            ddy_y = R[n, 1, 1] / fy
            ddz_y = R[n, 2, 1] / fy
            a_x = s * (ddx_x - dx * ddz_x / dz)
            b_x = s * (ddy_x - dy * ddz_x / dz)
            a_y = s * (ddx_y - dx * ddz_y / dz)
            b_y = s * (ddy_y - dy * ddz_y / dz)
            grad_out[n, 0] = La * a_x + Lb * b_x
            grad_out[n, 1] = La * a_y + Lb * b_y
        else:
            J = jac[yi, xi]
            Ji = jac_inv[yi, xi]
            flow_out[n, 0] = J[0, 0] * ux + J[0, 1] * uy
            flow_out[n, 1] = J[1, 0] * ux + J[1, 1] * uy
            grad_out[n, 0] = gxn * Ji[0, 0] + gyn * Ji[1, 0]
            grad_out[n, 1] = gxn * Ji[0, 1] + gyn * Ji[1, 1]
    return 0


@njit
def _stripes_value(u, period, k, log_lo, log_hi):
    """Log intensity and dL/du of the smoothed square wave at phase ``u`` (px)."""
    lo = math.exp(log_lo)
    hi = math.exp(log_hi)
    arg = 2.0 * math.pi * u / period
    th = math.tanh(k * math.sin(arg))
    s = 0.5 + 0.5 * th
    intensity = lo + (hi - lo) * s
    ds_du = 0.5 * (1.0 - th * th) * k * math.cos(arg) * 2.0 * math.pi / period
    return math.log(intensity), (hi - lo) * ds_du / intensity


@njit
def _render_stripes_kernel(t, speed, offset, period, k, log_lo, log_hi, L_out):
    """Render the stripes scene at time ``t`` (s) into ``L_out`` (H, W); per-row ``speed``, ``offset``."""
    H, W = L_out.shape
    for y in range(H):
        if y > 0 and speed[y] == speed[y - 1] and offset[y] == offset[y - 1]:
            for x in range(W):  # rows of one band are identical
                L_out[y, x] = L_out[y - 1, x]
            continue
        shift = speed[y] * t + offset[y]
        for x in range(W):
            value, _ = _stripes_value(x - shift, period, k, log_lo, log_hi)
            L_out[y, x] = value


@njit
def _stripes_gradient_kernel(x, y, t, speed, offset, period, k, log_lo, log_hi, grad_out):
    """Per-event log-intensity gradient (1/px) of the stripes scene at times ``t`` (s)."""
    for n in range(x.shape[0]):
        row = y[n]
        _, d_u = _stripes_value(x[n] - speed[row] * t[n] - offset[row], period, k, log_lo, log_hi)
        grad_out[n, 0] = d_u
        grad_out[n, 1] = 0.0


# -- wrappers used by the simulator --------------------------------------------------------------
_GT_CHUNK = 1 << 18


class PlaneRenderer:
    """Renders a :class:`~pcaflow.datasets.sim.scene.PlaneTexture` along a camera motion.

    ``camera``: a :class:`~pcaflow.calib.CameraModel` (pinhole or with a lens). :meth:`render`
    draws the image at a time and measures the largest displacement of any pixel's scene point
    since the last :meth:`commit`-ted render; :meth:`commit` accepts it.
    """

    def __init__(self, motion, texture, camera):
        self.motion = motion
        self.texture = texture
        self.camera = camera
        self.tex = np.ascontiguousarray(texture.log_intensity, dtype=np.float32)
        self.inv_texel = 1.0 / float(texture.texel_m)
        self.fx, self.fy, self.cx, self.cy = camera.fx, camera.fy, camera.cx, camera.cy
        self.width, self.height = camera.width, camera.height
        self.pinhole = camera.distortion == "none"
        self.lens, self.lens_k = lens_coefficients(camera)
        self.rays = np.ascontiguousarray(camera.undistortion_lut())
        if self.pinhole:  # unused by the kernels (fx, fy give them)
            self.jac = self.jac_inv = np.zeros((1, 1, 2, 2))
        else:
            self.jac = np.ascontiguousarray(camera.pixel_jacobian(
                self.rays.reshape(-1, 2)).reshape(self.height, self.width, 2, 2))
            self.jac_inv = np.ascontiguousarray(camera.flow_jacobian_lut())
        self._ab = np.zeros((self.height, self.width, 2))
        self._ab_new = np.zeros_like(self._ab)
        self._have_prev = False
        gx = np.linspace(0.0, self.width - 1.0, 9)
        gy = np.linspace(0.0, self.height - 1.0, 7)
        X, Y = np.meshgrid(gx, gy)
        if self.pinhole:
            self._grid_n = ((X.ravel() - self.cx) / self.fx, (Y.ravel() - self.cy) / self.fy)
            self._grid_jac = None
        else:
            n = camera.normalized_from_pixel(np.stack([X.ravel(), Y.ravel()], axis=1))
            self._grid_n = (n[:, 0], n[:, 1])
            self._grid_jac = camera.pixel_jacobian(n)

    def render(self, t_s: float, L_out: np.ndarray) -> float:
        """Log intensity at ``t_s`` (s since start) into ``L_out``; returns the displacement, px.

        Returns -1 if some ray does not meet the plane in front of the camera.
        """
        R, c = self.motion.pose_P(np.array([t_s]))
        return float(_render_plane_kernel(R[0], c[0], self.rays, self.lens, self.lens_k,
                                          self.fx, self.fy, self.cx, self.cy, self.tex,
                                          self.inv_texel, self._ab, self._have_prev, L_out,
                                          self._ab_new))

    def commit(self) -> None:
        self._ab, self._ab_new = self._ab_new, self._ab
        self._have_prev = True

    def speed_bound_px_s(self, t_s: float) -> float:
        """Largest motion-field speed (px/s) over a 9x7 grid of the image at ``t_s``."""
        from pcaflow.datasets.sim.motion import motion_field_px_s, plane_depth_along_rays

        R, c, v, w = self.motion.state(np.array([t_s]))
        xn, yn = self._grid_n
        z = plane_depth_along_rays(R[0], c[0], xn, yn)
        if self._grid_jac is None:
            u = motion_field_px_s(xn, yn, z, v[0], w[0], self.fx, self.fy)
        else:
            u = np.einsum("nij,nj->ni", self._grid_jac,
                          motion_field_px_s(xn, yn, z, v[0], w[0], 1.0, 1.0))
        speed = np.hypot(u[:, 0], u[:, 1])
        return float(np.max(speed)) if np.all(np.isfinite(speed)) else math.inf

    def groundtruth(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        """Per-event ground truth at integer pixels ``x``, ``y`` and times ``t_s`` (s), a dict:
        ``flow_px_s``, ``grad_px`` (N, 2) in distorted pixels; ``flow_normalized_s``,
        ``grad_normalized`` (N, 2) in normalized coordinates; ``depth_m`` (N,).

        Returns None if some ray misses the plane (cannot happen for renderable poses).
        """
        n = len(x)
        out = {k: np.empty((n, 2)) for k in ("flow_px_s", "grad_px", "flow_normalized_s",
                                             "grad_normalized")}
        out["depth_m"] = np.empty(n)
        xi = np.asarray(x, np.intp)
        yi = np.asarray(y, np.intp)
        for i in range(0, n, _GT_CHUNK):
            sl = slice(i, min(n, i + _GT_CHUNK))
            R, c, v, w = self.motion.state(t_s[sl])
            status = _plane_groundtruth_kernel(
                xi[sl], yi[sl], self.rays, self.jac, self.jac_inv, self.pinhole, R, c, v, w,
                self.fx, self.fy, self.tex, self.inv_texel, out["flow_px_s"][sl],
                out["grad_px"][sl], out["flow_normalized_s"][sl], out["grad_normalized"][sl],
                out["depth_m"][sl])
            if status != 0:
                return None
        return out

    def flow_and_gradient(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        """Motion field (N, 2) px/s and log-intensity gradient (N, 2) 1/px at events."""
        gt = self.groundtruth(x, y, t_s)
        return None if gt is None else (gt["flow_px_s"], gt["grad_px"])


class StripesRenderer:
    """Renders the :class:`~pcaflow.datasets.sim.scene.StripesScene` (static camera).

    The scene is a 2-D image: no lens; ``fx``, ``fy`` (px) only convert its ground truth to
    normalized coordinates of a pinhole camera.
    """

    def __init__(self, scene, width, height, fx=1.0, fy=1.0):
        from pcaflow.datasets.sim.scene import INTENSITY_HI, INTENSITY_LO

        self.scene = scene
        self.width, self.height = int(width), int(height)
        self.fx, self.fy = float(fx), float(fy)
        self.speed, self.offset = scene.band_of_rows(self.height)
        self.args = (float(scene.period_px), float(scene.k), math.log(INTENSITY_LO),
                     math.log(INTENSITY_HI))
        self._t_prev = None
        self._t_new = None

    def render(self, t_s: float, L_out: np.ndarray) -> float:
        _render_stripes_kernel(float(t_s), self.speed, self.offset, *self.args, L_out)
        self._t_new = float(t_s)
        if self._t_prev is None:
            return 0.0
        return float(np.max(np.abs(self.speed))) * abs(self._t_new - self._t_prev)

    def commit(self) -> None:
        self._t_prev = self._t_new

    def speed_bound_px_s(self, t_s: float) -> float:
        return float(np.max(np.abs(self.speed)))

    def flow_and_gradient(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        yi = np.asarray(y, np.int64)
        flow = np.stack([self.speed[yi], np.zeros(len(yi))], axis=1)
        grad = np.empty((len(yi), 2))
        _stripes_gradient_kernel(np.asarray(x, np.float64), yi, np.asarray(t_s, np.float64),
                                 self.speed, self.offset, *self.args, grad)
        return flow, grad

    def groundtruth(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        """As :meth:`PlaneRenderer.groundtruth`; the depth is NaN (a 2-D scene)."""
        flow, grad = self.flow_and_gradient(x, y, t_s)
        f = np.array([self.fx, self.fy])
        return {"flow_px_s": flow, "grad_px": grad, "flow_normalized_s": flow / f,
                "grad_normalized": grad * f, "depth_m": np.full(len(flow), np.nan)}
