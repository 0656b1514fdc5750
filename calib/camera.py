"""The camera model: pinhole intrinsics plus a lens distortion model.

Conventions (OpenCV): the camera frame has x right, y down, z forward (optical axis); pixel
coordinates ``(u, v)`` are in pixels with the centre of pixel column ``x``, row ``y`` at
``(u, v) = (x, y)`` (integer event coordinates are pixel centres); ``u`` grows right, ``v`` down.
Normalized image coordinates are ``(X/Z, Y/Z)`` of an undistorted (ideal pinhole) projection.
The forward map is ``pixel = K * distort(normalized)`` (see :mod:`pcaflow.calib.distortion`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pcaflow.calib import distortion as _dist
from pcaflow.calib import undistort as _undist
from pcaflow.errors import ConfigError


#: Focal lengths fx, fy (px) must lie in this range times the sensor's larger side.
FOCAL_RANGE_X_SIDE = (0.05, 100.0)
#: The principal point may lie this many sensor sizes outside the sensor (per axis).
PRINCIPAL_MARGIN_X_SIZE = 1.0
#: Largest magnitude of any distortion coefficient (unitless).
DISTORTION_LIMIT = 1000.0


@dataclass(frozen=True)
class CameraModel:
    """Intrinsic calibration of one camera.

    Attributes:
        width, height: sensor size in pixels.
        fx, fy: focal lengths in pixels; cx, cy: principal point in pixels.
        distortion: ``"none"``, ``"radtan"`` (OpenCV ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``) or
            ``"equidistant"`` (Kalibr / OpenCV fisheye ``k1 k2 k3 k4``).
        dist_coeffs: the coefficients of ``distortion``, in the order above (unitless).

    Instances are immutable and hashable, so per-camera lookup tables are cached on the model.
    Invalid values raise :class:`pcaflow.errors.ConfigError`, and so do values no real camera
    has (the limits below, :data:`FOCAL_RANGE_X_SIDE`, :data:`PRINCIPAL_MARGIN_X_SIZE`,
    :data:`DISTORTION_LIMIT`): with ``S = max(width, height)``, ``0.05 S <= fx, fy <= 100 S``
    (fields of view from about 180 deg down to 0.6 deg); ``-width <= cx <= 2 width`` and
    ``-height <= cy <= 2 height`` (the principal point within one sensor size of the sensor);
    every distortion coefficient ``|c| <= 1000``; width and height at most 65535.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str = "none"
    dist_coeffs: tuple = ()

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer, float, np.floating)) or isinstance(value, bool) \
                    or not math.isfinite(float(value)) or not float(value).is_integer() \
                    or not 0 < int(value) <= 65535:
                raise ConfigError(f"CameraModel.{name} must be an integer 1..65535, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            try:
                value = float(getattr(self, name))
            except (TypeError, ValueError):
                raise ConfigError(f"CameraModel.{name} must be a number, got {getattr(self, name)!r}") from None
            if not math.isfinite(value):
                raise ConfigError(f"CameraModel.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"CameraModel focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        side = max(self.width, self.height)
        lo, hi = FOCAL_RANGE_X_SIDE[0] * side, FOCAL_RANGE_X_SIDE[1] * side
        for name in ("fx", "fy"):
            if not lo <= getattr(self, name) <= hi:
                raise ConfigError(
                    f"CameraModel.{name} = {getattr(self, name)!r} px is not plausible for a "
                    f"{self.width}x{self.height} sensor (expected {lo:g} .. {hi:g} px)")
        m = PRINCIPAL_MARGIN_X_SIZE
        for name, size in (("cx", self.width), ("cy", self.height)):
            if not -m * size <= getattr(self, name) <= (1 + m) * size:
                raise ConfigError(
                    f"CameraModel.{name} = {getattr(self, name)!r} px is not plausible for a "
                    f"{self.width}x{self.height} sensor (expected {-m * size:g} .. "
                    f"{(1 + m) * size:g} px)")
        if self.distortion not in _dist.COEFF_COUNTS:
            raise ConfigError(
                f"CameraModel.distortion must be one of {sorted(_dist.COEFF_COUNTS)}, got {self.distortion!r}"
            )
        try:
            coeffs = tuple(float(c) for c in np.asarray(self.dist_coeffs, dtype=np.float64).ravel())
        except (TypeError, ValueError):
            raise ConfigError(f"CameraModel.dist_coeffs must be numbers, got {self.dist_coeffs!r}") from None
        allowed = _dist.COEFF_COUNTS[self.distortion]
        if len(coeffs) not in allowed:
            raise ConfigError(
                f"distortion {self.distortion!r} takes {' or '.join(map(str, allowed))} coefficients,"
                f" got {len(coeffs)}"
            )
        if not all(math.isfinite(c) for c in coeffs):
            raise ConfigError(f"CameraModel.dist_coeffs must be finite, got {coeffs}")
        if any(abs(c) > DISTORTION_LIMIT for c in coeffs):
            raise ConfigError(f"CameraModel.dist_coeffs {coeffs} are not plausible (expected "
                              f"|coefficient| <= {DISTORTION_LIMIT:g})")
        object.__setattr__(self, "dist_coeffs", coeffs)

    # ----------------------------------------------------------------- intrinsics
    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return (self.width, self.height)

    def opencv_dist_coeffs(self) -> np.ndarray:
        """Coefficients as OpenCV wants them (``cv2.*`` for radtan, ``cv2.fisheye.*`` for equidistant)."""
        if self.distortion == "none":
            return np.zeros(4)
        return np.array(self.dist_coeffs, dtype=np.float64)

    def contains(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean (N,): pixel positions inside ``[-0.5 + margin, size - 0.5 - margin)``."""
        px = _as_points(px, "px")
        u, v = px[:, 0], px[:, 1]
        return (
            (u >= -0.5 + margin) & (u < self.width - 0.5 - margin)
            & (v >= -0.5 + margin) & (v < self.height - 0.5 - margin)
        )

    # ----------------------------------------------------------------- forward maps
    def pixel_from_normalized(self, n: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of undistorted normalized coordinates ``n`` (N, 2): K * distort(n)."""
        d = _dist.distort(_as_points(n, "n"), self.distortion, self.dist_coeffs)
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)

    def project(self, points_c: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of 3-D points ``points_c`` (N, 3) in the camera frame (any length unit).

        Points with ``Z <= 0`` (behind or on the camera plane) give NaN.
        """
        p = np.asarray(points_c, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_c must have shape (N, 3), got {p.shape}")
        z = p[:, 2]
        ok = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            n = p[:, :2] / np.where(ok, z, 1.0)[:, None]
        out = self.pixel_from_normalized(n)
        out[~ok] = np.nan
        return out

    def pixel_jacobian(self, n: np.ndarray) -> np.ndarray:
        """d(pixel)/d(normalized) (N, 2, 2) of the forward map at undistorted normalized ``n``."""
        jac = _dist.distort_jacobian(_as_points(n, "n"), self.distortion, self.dist_coeffs)
        jac[:, 0, :] *= self.fx
        jac[:, 1, :] *= self.fy
        return jac

    # ----------------------------------------------------------------- inverse maps
    def normalized_from_pixel(self, px: np.ndarray) -> np.ndarray:
        """Undistorted normalized coordinates (N, 2) of pixel positions ``px`` (N, 2).

        Pixels where the distortion model cannot be inverted give NaN.
        """
        return _undist.normalized_from_pixel(self, _as_points(px, "px"))

    def bearing_from_pixel(self, px: np.ndarray) -> np.ndarray:
        """Unit bearing vectors (N, 3) in the camera frame of pixel positions ``px`` (N, 2)."""
        n = self.normalized_from_pixel(px)
        b = np.concatenate([n, np.ones((n.shape[0], 1))], axis=1)
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    def flow_jacobian(self, px: np.ndarray) -> np.ndarray:
        """d(normalized)/d(pixel) (N, 2, 2) at pixel positions ``px`` (N, 2).

        The inverse of :meth:`pixel_jacobian` evaluated at the undistorted point; it maps a pixel
        flow vector (px/s) to the normalized-coordinate flow (1/s) at that pixel.
        """
        return _undist.flow_jacobian(self, _as_points(px, "px"))

    def normalized_flow_from_pixel_flow(self, px: np.ndarray, flow_px_s: np.ndarray) -> np.ndarray:
        """Flow in normalized coordinates (N, 2), 1/s, of pixel flow ``flow_px_s`` (N, 2, px/s) at ``px``."""
        px = _as_points(px, "px")
        flow = _as_points(flow_px_s, "flow_px_s")
        if flow.shape != px.shape:
            raise ValueError(f"flow_px_s has shape {flow.shape}, px has {px.shape}")
        return np.einsum("nij,nj->ni", self.flow_jacobian(px), flow)

    # ----------------------------------------------------------------- per-pixel tables
    def undistortion_lut(self) -> np.ndarray:
        """Read-only (height, width, 2) float64: normalized coordinates of every pixel centre."""
        return _undist.undistortion_lut(self)

    def flow_jacobian_lut(self) -> np.ndarray:
        """Read-only (height, width, 2, 2) float64: :meth:`flow_jacobian` at every pixel centre."""
        return _undist.flow_jacobian_lut(self)

    def normalize_events(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Normalized coordinates (N, 2) of events at integer pixels ``x``, ``y`` (uint16), by table lookup."""
        xi, yi = _undist.check_event_pixels(self, x, y)
        return self.undistortion_lut()[yi, xi]

    def flow_jacobian_events(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`flow_jacobian` (N, 2, 2) at events' integer pixels ``x``, ``y``, by table lookup."""
        xi, yi = _undist.check_event_pixels(self, x, y)
        return self.flow_jacobian_lut()[yi, xi]

    def normalize_points(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Normalized coordinates (N, 2) at sub-pixel positions ``x``, ``y`` (float px): the
        bilinear interpolation of :meth:`undistortion_lut` (linear extrapolation a little
        beyond the outer pixel centres; exact for a pinhole; measured against
        :meth:`normalized_from_pixel` on the sensor, in px: the DAVIS240C lens within 0.002,
        the DAVIS346 fisheye within 0.02, tested)."""
        return _undist.interpolate_table(self.undistortion_lut(), x, y)

    def flow_jacobian_points(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`flow_jacobian` (N, 2, 2) at sub-pixel positions ``x``, ``y`` (float px), by
        bilinear interpolation of :meth:`flow_jacobian_lut` (as :meth:`normalize_points`)."""
        return _undist.interpolate_table(self.flow_jacobian_lut(), x, y)


def _as_points(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and a.shape[0] == 2:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    return a
