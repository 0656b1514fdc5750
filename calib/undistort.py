"""Back-projection: pixels to undistorted normalized coordinates, flow Jacobians, per-pixel tables.

Inverting the distortion has no closed form. We take OpenCV's iterative solution
(``cv2.undistortPoints`` / ``cv2.fisheye.undistortPoints`` with a tight termination criteria) as
the starting point and polish it with Newton steps on the analytic Jacobian of
:mod:`pcaflow.calib.distortion`, so that re-projecting the result reproduces the pixel to
~1e-9 px. A pixel whose solution does not converge, or lands beyond the fold of the distortion
polynomial (where the forward map's Jacobian determinant is <= 0, i.e. the model is no longer
one-to-one), gets NaN.

The functions here take a :class:`pcaflow.calib.camera.CameraModel`; use its methods.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from pcaflow._jit import njit
from pcaflow.calib import distortion as _dist

#: Newton polishing stops when the distorted-coordinate residual is below this (normalized units).
NEWTON_TOL = 1e-13
#: Largest number of Newton steps after OpenCV's solution.
NEWTON_MAX_ITER = 20
#: A pixel whose final re-projection error exceeds this many pixels is reported as NaN.
CONVERGED_PX = 1e-6
#: Number of per-camera tables kept (each is H*W*2 or H*W*4 float64).
LUT_CACHE_SIZE = 8

_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _opencv_undistort(camera, px: np.ndarray) -> np.ndarray:
    """OpenCV's iterative undistortion to normalized coordinates (N, 2), our starting point."""
    src = np.ascontiguousarray(px, dtype=np.float64).reshape(-1, 1, 2)
    K = camera.K
    D = camera.opencv_dist_coeffs()
    if camera.distortion == "equidistant":
        out = cv2.fisheye.undistortPoints(src, K, D, criteria=_CRITERIA)
    elif hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        out = cv2.undistortPointsIter(src, K, D, None, None, _CRITERIA)
    else:  # OpenCV >= 5: undistortPoints itself takes the criteria
        out = cv2.undistortPoints(src, K, D, criteria=_CRITERIA)
    return out.reshape(-1, 2).astype(np.float64)


def inv2x2(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse (N, 2, 2) and determinant (N,) of a stack of 2x2 matrices; singular ones give NaN."""
    a, b = jac[:, 0, 0], jac[:, 0, 1]
    c, d = jac[:, 1, 0], jac[:, 1, 1]
    det = a * d - b * c
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = np.where(det != 0.0, 1.0 / det, np.nan)
    inv = np.empty_like(jac)
    inv[:, 0, 0] = d * inv_det
    inv[:, 0, 1] = -b * inv_det
    inv[:, 1, 0] = -c * inv_det
    inv[:, 1, 1] = a * inv_det
    return inv, det


def normalized_from_pixel(camera, px: np.ndarray) -> np.ndarray:
    """Undistorted normalized coordinates (N, 2) of pixels ``px`` (N, 2); NaN where not invertible."""
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    target = np.stack([(px[:, 0] - camera.cx) / camera.fx, (px[:, 1] - camera.cy) / camera.fy], axis=1)
    if camera.distortion == "none" or px.shape[0] == 0:
        return target
    finite = np.all(np.isfinite(px), axis=1)
    n = np.where(finite[:, None], target, 0.0)
    if finite.any():
        guess = _opencv_undistort(camera, px[finite])
        ok = np.all(np.isfinite(guess), axis=1)
        n[finite] = np.where(ok[:, None], guess, target[finite])
    for _ in range(NEWTON_MAX_ITER):
        resid = _dist.distort(n, camera.distortion, camera.dist_coeffs) - target
        if not np.any(np.abs(resid[finite]) > NEWTON_TOL):
            break
        inv, _ = inv2x2(_dist.distort_jacobian(n, camera.distortion, camera.dist_coeffs))
        step = np.einsum("nij,nj->ni", inv, resid)
        n = n - np.where(np.isfinite(step), step, 0.0)
    resid = _dist.distort(n, camera.distortion, camera.dist_coeffs) - target
    err_px = np.hypot(resid[:, 0] * camera.fx, resid[:, 1] * camera.fy)
    _, det = inv2x2(_dist.distort_jacobian(n, camera.distortion, camera.dist_coeffs))
    bad = ~finite | ~(err_px <= CONVERGED_PX) | ~(det > 0.0)
    n[bad] = np.nan
    return n


def flow_jacobian(camera, px: np.ndarray) -> np.ndarray:
    """d(normalized)/d(pixel) (N, 2, 2): inverse of d(pixel)/d(normalized) at the undistorted point."""
    n = normalized_from_pixel(camera, px)
    inv, _ = inv2x2(camera.pixel_jacobian(np.where(np.isfinite(n), n, 0.0)))
    inv[~np.all(np.isfinite(n), axis=1)] = np.nan
    return inv


def pixel_centres(camera) -> np.ndarray:
    """(height*width, 2) pixel-centre coordinates, row-major (x fastest), in pixels."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)


@functools.lru_cache(maxsize=LUT_CACHE_SIZE)
def undistortion_lut(camera) -> np.ndarray:
    """Read-only (height, width, 2): normalized coordinates of every pixel centre (cached per model)."""
    lut = normalized_from_pixel(camera, pixel_centres(camera)).reshape(camera.height, camera.width, 2)
    lut.setflags(write=False)
    return lut


@functools.lru_cache(maxsize=LUT_CACHE_SIZE)
def flow_jacobian_lut(camera) -> np.ndarray:
    """Read-only (height, width, 2, 2): d(normalized)/d(pixel) at every pixel centre (cached per model)."""
    n = undistortion_lut(camera).reshape(-1, 2)
    inv, _ = inv2x2(camera.pixel_jacobian(np.where(np.isfinite(n), n, 0.0)))
    inv[~np.all(np.isfinite(n), axis=1)] = np.nan
    lut = inv.reshape(camera.height, camera.width, 2, 2)
    lut.setflags(write=False)
    return lut


def interpolate_table(table: np.ndarray, x, y) -> np.ndarray:
    """Bilinear interpolation of a per-pixel table ``table`` (height, width, ...) at sub-pixel
    positions ``x``, ``y`` (float px, pixel centres at integers), one row per point (N, ...):
    between the four surrounding pixel centres, and linear extrapolation from the outer cell
    beyond the outer pixel centres. Exact for a table that is affine in the pixel position (a
    pinhole's normalized coordinates and Jacobian); NaN where a corner used is NaN or a
    position is NaN. Compiled (:func:`_interpolate_kernel`); the test suite has the numpy
    reference."""
    x = np.ascontiguousarray(x, dtype=np.float64).ravel()
    y = np.ascontiguousarray(y, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"x and y must have one shape, got {x.shape} and {y.shape}")
    h, w = table.shape[:2]
    flat = np.ascontiguousarray(table, dtype=np.float64).reshape(h, w, -1)
    out = np.empty((x.shape[0], flat.shape[2]))
    _interpolate_kernel(flat, x, y, out)
    return out.reshape((x.shape[0],) + table.shape[2:])


@njit
def _interpolate_kernel(table, x, y, out):
    """:func:`interpolate_table` of a (height, width, channels) table into ``out`` (N, channels):
    cell ``floor`` of each position clamped to the table, then two linear steps along x and one
    along y."""
    h, w, c = table.shape
    for i in range(x.shape[0]):
        xi = x[i]
        yi = y[i]
        if not (xi == xi and yi == yi):
            for k in range(c):
                out[i, k] = math.nan
            continue
        x0 = int(min(max(math.floor(xi), 0.0), max(w - 2, 0)))
        y0 = int(min(max(math.floor(yi), 0.0), max(h - 2, 0)))
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        fx = xi - x0
        fy = yi - y0
        for k in range(c):
            top = table[y0, x0, k] + fx * (table[y0, x1, k] - table[y0, x0, k])
            bottom = table[y1, x0, k] + fx * (table[y1, x1, k] - table[y1, x0, k])
            out[i, k] = top + fy * (bottom - top)


def check_event_pixels(camera, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Validate event pixel columns/rows (integer arrays, same length, on the sensor); return intp."""
    x = np.asarray(x)
    y = np.asarray(y)
    if x.ndim != 1 or y.shape != x.shape:
        raise ValueError(f"x and y must be 1-D arrays of equal length, got shapes {x.shape} and {y.shape}")
    if x.size == 0:
        return x.astype(np.intp), y.astype(np.intp)
    if not (np.issubdtype(x.dtype, np.integer) and np.issubdtype(y.dtype, np.integer)):
        raise ValueError(f"x and y must be integer pixel indices, got {x.dtype} and {y.dtype}")
    xi = x.astype(np.intp)
    yi = y.astype(np.intp)
    off = (xi < 0) | (xi >= camera.width) | (yi < 0) | (yi >= camera.height)
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise ValueError(
            f"{int(off.sum())} event(s) off the {camera.width}x{camera.height} sensor,"
            f" first at index {i}: x={int(x[i])}, y={int(y[i])}"
        )
    return xi, yi
