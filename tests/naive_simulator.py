"""Slow, obviously-correct references for the simulator's kernels (pure Python / numpy).

Each function mirrors one kernel of :mod:`pcaflow.datasets.sim.render`,
:mod:`pcaflow.datasets.sim.events` or :mod:`pcaflow.datasets.sim.motion` with the plainest
formulation available (scipy rotations, explicit loops, finite differences) so that the two
can be compared on tiny inputs.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


# -- motion ----------------------------------------------------------------------------------
def sum_of_sines(t: float, amp, freq, phase) -> np.ndarray:
    """(3,) sum over terms of amp sin(2 pi f t + phase), one value per row."""
    return np.array([sum(amp[i, k] * math.sin(2 * math.pi * freq[i, k] * t + phase[i, k])
                         for k in range(amp.shape[1])) for i in range(3)])


def pose_P(motion, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R_P_c, c_P)`` from the definition, with scipy's rotation-vector exponential."""
    theta = sum_of_sines(t, motion.rot_amp, motion.rot_freq_hz, motion.rot_phase)
    c = np.array([0.0, 0.0, -motion.plane_depth_m]) + sum_of_sines(
        t, motion.pos_amp, motion.pos_freq_hz, motion.pos_phase)
    return Rotation.from_rotvec(theta).as_matrix(), c


def twist_c(motion, t: float, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``(v_c, w_c)`` by central differences of :func:`pose_P`."""
    R0, c0 = pose_P(motion, t - h)
    R1, c1 = pose_P(motion, t + h)
    R, _ = pose_P(motion, t)
    W = R.T @ (R1 - R0) / (2 * h)
    w = np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]) / 2.0
    return R.T @ (c1 - c0) / (2 * h), w


# -- rendering ---------------------------------------------------------------------------------
def bilinear_periodic(tex: np.ndarray, ua: float, vb: float) -> float:
    """Periodic bilinear interpolation at texel coordinates (column ``ua``, row ``vb``)."""
    rows, cols = tex.shape
    i, j = math.floor(ua), math.floor(vb)
    fa, fb = ua - i, vb - j
    v = lambda jj, ii: float(tex[jj % rows, ii % cols])  # noqa: E731
    return ((1 - fa) * (1 - fb) * v(j, i) + fa * (1 - fb) * v(j, i + 1)
            + (1 - fa) * fb * v(j + 1, i) + fa * fb * v(j + 1, i + 1))


def plane_point(R, c, camera_xy, fx, fy, cx, cy) -> tuple[np.ndarray, float]:
    """Plane-frame point ``(a, b, 0)`` seen at pixel position ``camera_xy`` and its depth."""
    x, y = camera_xy
    d = R @ np.array([(x - cx) / fx, (y - cy) / fy, 1.0])
    s = -c[2] / d[2]
    return c + s * d, s


def project(R, c, point_P, fx, fy, cx, cy) -> np.ndarray:
    """Pixel position of a plane-frame point in the camera at pose ``(R, c)``."""
    pc = R.T @ (point_P - c)
    return np.array([fx * pc[0] / pc[2] + cx, fy * pc[1] / pc[2] + cy])


def render_plane(motion, texture, fx, fy, cx, cy, width, height, t: float,
                 xs=None, ys=None) -> np.ndarray:
    """Log intensity at pixel positions (default: every pixel centre, (H, W))."""
    R, c = pose_P(motion, t)
    inv = 1.0 / texture.texel_m
    if xs is None:
        out = np.empty((height, width))
        for y in range(height):
            for x in range(width):
                p, _ = plane_point(R, c, (x, y), fx, fy, cx, cy)
                out[y, x] = bilinear_periodic(texture.log_intensity, p[0] * inv, p[1] * inv)
        return out
    return np.array([bilinear_periodic(texture.log_intensity, *(plane_point(
        R, c, (x, y), fx, fy, cx, cy)[0][:2] * inv)) for x, y in zip(xs, ys)])


def render_stripes(scene, width, height, t: float, lo: float, hi: float) -> np.ndarray:
    """The stripes scene's log intensity (H, W) at time ``t`` (s), from its definition."""
    out = np.empty((height, width))
    for y in range(height):
        band = next(b for b in scene.bands if b.row_start <= y < b.row_stop)
        for x in range(width):
            u = x - band.speed_px_s * t - band.offset_px
            s = 0.5 + 0.5 * math.tanh(scene.k * math.sin(2 * math.pi * u / scene.period_px))
            out[y, x] = math.log(lo + (hi - lo) * s)
    return out


def max_displacement(motion, fx, fy, cx, cy, width, height, t0: float, t1: float) -> float:
    """Largest image motion (px) of the plane point seen at each pixel centre from t0 to t1."""
    R0, c0 = pose_P(motion, t0)
    R1, c1 = pose_P(motion, t1)
    worst = 0.0
    for y in range(height):
        for x in range(width):
            p, _ = plane_point(R0, c0, (x, y), fx, fy, cx, cy)
            worst = max(worst, float(np.hypot(*(project(R1, c1, p, fx, fy, cx, cy) - (x, y)))))
    return worst


# -- events ------------------------------------------------------------------------------------
def events_between_samples(samples, times_s, c_pos, c_neg, refractory_us, t0_us, drift=None,
                           ref0=None):
    """ESIM crossings pixel by pixel, from a list of log-intensity images and their times.

    ``drift`` (H, W): leak, added to the log intensity as ``drift * t``; ``ref0`` (H, W): the
    initial references (default: the first sample). Returns a list of ``(t_us, x, y, p)``
    tuples (unordered across pixels).
    """
    H, W = samples[0].shape
    drift = np.zeros((H, W)) if drift is None else drift
    out = []
    for y in range(H):
        for x in range(W):
            ref = samples[0][y, x] if ref0 is None else ref0[y, x]
            last = None
            for k in range(1, len(samples)):
                l0 = samples[k - 1][y, x] + drift[y, x] * times_s[k - 1]
                l1 = samples[k][y, x] + drift[y, x] * times_s[k]
                while True:
                    if l1 - ref >= c_pos[y, x]:
                        ref, pol = ref + c_pos[y, x], 1
                    elif ref - l1 >= c_neg[y, x]:
                        ref, pol = ref - c_neg[y, x], -1
                    else:
                        break
                    frac = (ref - l0) / (l1 - l0)
                    t_s = times_s[k - 1] + frac * (times_s[k] - times_s[k - 1])
                    t_us = t0_us + int(math.floor(t_s * 1e6 + 0.5))
                    if last is None or t_us - last >= refractory_us:
                        out.append((t_us, x, y, pol))
                        last = t_us
    return out


# -- lenses (OpenCV as the independent model) --------------------------------------------------
def opencv_project(camera, points_c) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3) by ``cv2.projectPoints`` (radtan, none) or
    ``cv2.fisheye.projectPoints`` (equidistant)."""
    import cv2

    pts = np.asarray(points_c, np.float64).reshape(-1, 1, 3)
    K, D, zero = camera.K, camera.opencv_dist_coeffs(), np.zeros(3)
    if camera.distortion == "equidistant":
        out, _ = cv2.fisheye.projectPoints(pts, zero, zero, K, D)
    else:
        out, _ = cv2.projectPoints(pts, zero, zero, K, D)
    return out.reshape(-1, 2)


def opencv_ray(camera, px) -> np.ndarray:
    """Undistorted normalized coordinates (2,) of pixel ``px``: the root of OpenCV's forward
    projection, found by least squares from the pinhole guess."""
    from scipy.optimize import least_squares

    px = np.asarray(px, np.float64)
    start = np.array([(px[0] - camera.cx) / camera.fx, (px[1] - camera.cy) / camera.fy])
    sol = least_squares(lambda n: opencv_project(camera, [[n[0], n[1], 1.0]])[0] - px, start,
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return sol.x


def lens_plane_point(R, c, ray) -> tuple[np.ndarray, float]:
    """Plane-frame point seen along the normalized ray ``(ray, 1)`` and its depth."""
    d = R @ np.array([ray[0], ray[1], 1.0])
    s = -c[2] / d[2]
    return c + s * d, s


def lens_project(R, c, point_P, camera) -> np.ndarray:
    """Pixel of a plane-frame point through the lens (OpenCV) at pose ``(R, c)``."""
    return opencv_project(camera, (R.T @ (point_P - c))[None])[0]


def lens_render_plane(motion, texture, camera, t: float, rays) -> np.ndarray:
    """Log intensity (H, W) at ``t`` along the given per-pixel rays (H, W, 2)."""
    R, c = pose_P(motion, t)
    inv = 1.0 / texture.texel_m
    H, W = rays.shape[:2]
    out = np.empty((H, W))
    for y in range(H):
        for x in range(W):
            p, _ = lens_plane_point(R, c, rays[y, x])
            out[y, x] = bilinear_periodic(texture.log_intensity, p[0] * inv, p[1] * inv)
    return out


def lens_max_displacement(motion, camera, t0: float, t1: float, rays) -> float:
    """Largest image motion (px, through the lens) of the point seen at each pixel centre."""
    R0, c0 = pose_P(motion, t0)
    R1, c1 = pose_P(motion, t1)
    H, W = rays.shape[:2]
    worst = 0.0
    for y in range(H):
        for x in range(W):
            p, _ = lens_plane_point(R0, c0, rays[y, x])
            worst = max(worst, float(np.hypot(*(lens_project(R1, c1, p, camera) - (x, y)))))
    return worst



# -- surface scenes (boxes) ----------------------------------------------------------------------
def scene_hit(scene, R, c, ray):
    """``(surface id, s, point_P)`` seen along the normalized ray ``(ray, 1)`` from pose
    ``(R, c)``: every rectangle of ``scene`` intersected in turn, the nearest hit in front of
    the camera from the side its normal faces kept. ``(-1, nan, None)`` if none."""
    d = R @ np.array([ray[0], ray[1], 1.0])
    best = (-1, math.nan, None)
    for k, rect in enumerate(scene.rectangles):
        if np.dot(rect.normal, c - rect.origin_m) <= 0 or np.dot(rect.normal, d) >= 0:
            continue  # the camera is behind the face, or the ray runs away from it
        s = np.dot(rect.normal, rect.origin_m - c) / np.dot(rect.normal, d)
        p = c + s * d
        a, b = np.dot(rect.axis_a, p - rect.origin_m), np.dot(rect.axis_b, p - rect.origin_m)
        a0, a1, b0, b1 = rect.bounds_m
        if a0 <= a <= a1 and b0 <= b <= b1 and s > 0 and (best[0] < 0 or s < best[1]):
            best = (k, s, p)
    return best


def scene_value(scene, k, point_P) -> float:
    """Log intensity of surface ``k`` at its point ``point_P``."""
    rect = scene.rectangles[k]
    tex = scene.textures[rect.texture]
    a = np.dot(rect.axis_a, point_P - rect.origin_m) + rect.texture_offset_m[0]
    b = np.dot(rect.axis_b, point_P - rect.origin_m) + rect.texture_offset_m[1]
    return bilinear_periodic(tex.log_intensity, a / tex.texel_m, b / tex.texel_m)


def render_scene(motion, scene, t: float, rays) -> tuple[np.ndarray, np.ndarray]:
    """``(log intensity (H, W), surface id (H, W))`` at ``t`` along per-pixel rays (H, W, 2)."""
    R, c = pose_P(motion, t)
    H, W = rays.shape[:2]
    L, ids = np.empty((H, W)), np.empty((H, W), np.int64)
    for y in range(H):
        for x in range(W):
            k, _, p = scene_hit(scene, R, c, rays[y, x])
            ids[y, x] = k
            L[y, x] = scene_value(scene, k, p) if k >= 0 else math.nan
    return L, ids


def scene_max_displacement(motion, scene, camera, t0: float, t1: float, rays) -> float:
    """Largest image motion (px, through the lens) from t0 to t1 of the 3-D point each pixel
    centre sees at t0."""
    R0, c0 = pose_P(motion, t0)
    R1, c1 = pose_P(motion, t1)
    H, W = rays.shape[:2]
    worst = 0.0
    for y in range(H):
        for x in range(W):
            _, _, p = scene_hit(scene, R0, c0, rays[y, x])
            worst = max(worst, float(np.hypot(*(lens_project(R1, c1, p, camera) - (x, y)))))
    return worst


# -- small sequences shared by the scene tests ---------------------------------------------------
#: 48x36 with fx = 40 px sees 2.4 x 1.8 m of the plane at 2 m, as the full-size sensor does.
SMALL = dict(width=48, height=36, duration_s=0.1)
#: The Event Camera Dataset's DAVIS240C lens, and a radtan camera with it for the small sensor.
ECD_K = (-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0)
RADTAN = dict(distortion="radtan", dist_coeffs=ECD_K, fx=39.82, fy=39.77, cx=26.44, cy=22.14)


def pick_events(n, k, seed=0):
    """``min(k, n)`` distinct indices of ``range(n)``, drawn with ``seed``."""
    return np.random.default_rng(seed).choice(n, size=min(k, n), replace=False)


def scene_of(res):
    """The surface scene a simulation result was rendered from (rebuilt from its options)."""
    from pcaflow.datasets.sim import simulator
    renderer, _, _ = simulator._scene(res.options, simulator._rngs(res.options.seed))
    return renderer.scene


def edge_made(res, scene, i) -> tuple[int, int] | None:
    """The two surfaces event ``i``'s pixel sees at the render samples before and after it, by
    the naive ray caster, if they differ (an edge between them swept across the pixel: the
    event is the edge's), else None."""
    t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
    ts = res.sample_times_s
    k = min(max(int(np.searchsorted(ts, t, side="right")) - 1, 0), len(ts) - 2)
    ray = res.camera.undistortion_lut()[res.events.y[i], res.events.x[i]]
    s0, s1 = (scene_hit(scene, *pose_P(res.motion, ts[j]), ray)[0] for j in (k, k + 1))
    return (s0, s1) if s0 != s1 else None


def edge_normal_flow(res, scene, i, surfaces_seen, h=1e-5, samples=2001):
    """``(normal flow (2,) px/s, distance px)`` of the finite rectangle edge of
    ``surfaces_seen`` whose image passes nearest event ``i``'s pixel: the edge sampled densely
    in 3-D, projected through the lens (OpenCV) at the event's time; its normal in pixels from
    the neighbouring samples' tangent, its motion across itself from central differences of
    the nearest sample's projection. None if neither surface has a finite edge in view."""
    t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
    px = np.array([float(res.events.x[i]), float(res.events.y[i])])
    R, c = pose_P(res.motion, t)
    best = None
    for k in surfaces_seen:
        if not np.all(np.isfinite(scene.rectangles[k].bounds_m)):
            continue            # the background plane: no edge
        corners = scene.rectangles[k].corners_m()
        for m in range(4):
            a, b = corners[m], corners[(m + 1) % 4]
            pts = a + np.linspace(0.0, 1.0, samples)[:, None] * (b - a)
            pc = (pts - c) @ R
            if np.any(pc[:, 2] <= 1e-6):
                continue
            uv = opencv_project(res.camera, pc)
            j = int(np.argmin(np.hypot(*(uv - px).T)))
            dist = float(np.hypot(*(uv[j] - px)))
            if best is None or dist < best[0]:
                lo, hi = max(j - 1, 0), min(j + 1, samples - 1)
                best = (dist, pts[j], uv[hi] - uv[lo])
    if best is None:
        return None
    dist, p, tangent = best
    n = np.array([-tangent[1], tangent[0]]) / np.hypot(*tangent)
    after = lens_project(*pose_P(res.motion, t + h), p, res.camera)
    before = lens_project(*pose_P(res.motion, t - h), p, res.camera)
    speed = float((after - before) @ n) / (2 * h)
    return speed * n, dist
