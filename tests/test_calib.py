"""Camera model geometry: projection, back-projection, flow Jacobians and per-pixel tables."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcaflow.calib import CameraModel
from pcaflow.errors import ConfigError

# The DAVIS240C calibration of the Event Camera Dataset (calib.txt of every ECD sequence).
ECD_DAVIS240C = CameraModel(
    240, 180, 199.092366542, 198.82882047, 132.192071378, 110.712660011, "radtan",
    (-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0),
)
# A wide DAVIS346 lens in Kalibr's equidistant model (coefficients of the size Kalibr reports).
EQUIDISTANT_346 = CameraModel(
    346, 260, 180.4, 180.9, 171.3, 128.6, "equidistant", (-0.0422, 0.0175, -0.0123, 0.0031)
)
# OpenCV's 8-coefficient rational model (ROS rational_polynomial).
RATIONAL_640 = CameraModel(
    640, 480, 520.2, 519.8, 321.7, 238.1, "radtan",
    (0.42, -0.11, 0.0004, -0.0011, 0.003, 0.75, -0.05, 0.01),
)
PINHOLE = CameraModel(128, 128, 110.0, 111.0, 63.5, 64.2)

CAMERAS = {"ecd_radtan": ECD_DAVIS240C, "equidistant": EQUIDISTANT_346, "rational": RATIONAL_640, "none": PINHOLE}
DISTORTED = ["ecd_radtan", "equidistant", "rational"]

HYP = settings(max_examples=150, deadline=None, derandomize=True)


def pixels_in_image(camera, n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.5, -0.5], [camera.width - 0.5, camera.height - 0.5], size=(n, 2))


# ----------------------------------------------------------------------------- the model
def test_model_is_frozen_hashable_and_validated():
    cam = ECD_DAVIS240C
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.fx = 1.0
    twin = CameraModel(240, 180, cam.fx, cam.fy, cam.cx, cam.cy, "radtan", list(cam.dist_coeffs))
    assert twin == cam and hash(twin) == hash(cam)
    assert isinstance(twin.dist_coeffs, tuple)
    np.testing.assert_array_equal(cam.K, [[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    bad = [
        dict(distortion="radtan", dist_coeffs=(0.1, 0.2, 0.3)),
        dict(distortion="equidistant", dist_coeffs=(0.1, 0.2, 0.3, 0.4, 0.5)),
        dict(distortion="none", dist_coeffs=(0.1,)),
        dict(distortion="fov", dist_coeffs=(0.1,)),
        dict(distortion="radtan", dist_coeffs=(np.nan, 0, 0, 0)),
        dict(distortion="radtan", dist_coeffs=("a", 0, 0, 0)),
    ]
    for kw in bad:
        with pytest.raises(ConfigError):
            CameraModel(240, 180, 200, 200, 120, 90, **kw)
    for args in [(0, 180, 200, 200, 1, 1), (240, 180.5, 200, 200, 1, 1), (240, 180, -1, 200, 1, 1),
                 (240, 180, 200, np.inf, 1, 1), (True, 180, 200, 200, 1, 1), ("240", 180, 200, 200, 1, 1),
                 (240, 180, "f", 200, 1, 1)]:
        with pytest.raises(ConfigError):
            CameraModel(*args)


@pytest.mark.parametrize("name", ["ecd_radtan", "rational", "none"])
def test_project_matches_opencv_projectpoints(name):
    cam = CAMERAS[name]
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1.0, -0.8, 0.5], [1.0, 0.8, 4.0], size=(2000, 3))
    ours = cam.project(pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.opencv_dist_coeffs())
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-9)


def test_project_equidistant_matches_opencv_fisheye():
    cam = EQUIDISTANT_346
    rng = np.random.default_rng(2)
    pts = rng.uniform([-1.5, -1.2, 0.5], [1.5, 1.2, 3.0], size=(2000, 3))
    ours = cam.project(pts)
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.opencv_dist_coeffs())
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-9)


def test_project_behind_camera_is_nan_and_input_untouched():
    pts = np.array([[0.1, 0.2, 1.0], [0.1, 0.2, 0.0], [0.1, 0.2, -1.0]])
    before = pts.copy()
    out = ECD_DAVIS240C.project(pts)
    assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1:]))
    np.testing.assert_array_equal(pts, before)
    with pytest.raises(ValueError):
        ECD_DAVIS240C.project(np.zeros((3, 2)))


def test_contains_uses_pixel_edges():
    cam = PINHOLE  # 128x128: pixel centres 0..127, edges at -0.5 and 127.5
    px = np.array([[-0.5, 0.0], [-0.51, 0.0], [127.49, 127.49], [127.5, 3.0], [3.0, 127.5], [64.0, 64.0]])
    np.testing.assert_array_equal(cam.contains(px), [True, False, True, False, False, True])
    np.testing.assert_array_equal(cam.contains(px, margin=1.0), [False, False, False, False, False, True])


def test_pinhole_back_projection_is_the_closed_form():
    px = pixels_in_image(PINHOLE, 100, 3)
    n = PINHOLE.normalized_from_pixel(px)
    np.testing.assert_allclose(n[:, 0], (px[:, 0] - PINHOLE.cx) / PINHOLE.fx, rtol=0, atol=1e-15)
    np.testing.assert_allclose(n[:, 1], (px[:, 1] - PINHOLE.cy) / PINHOLE.fy, rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", list(CAMERAS))
@HYP
@given(data=st.data())
def test_pixel_normalized_pixel_round_trip(name, data):
    cam = CAMERAS[name]
    u = data.draw(st.floats(-0.5, cam.width - 0.5, allow_nan=False))
    v = data.draw(st.floats(-0.5, cam.height - 0.5, allow_nan=False))
    n = cam.normalized_from_pixel(np.array([[u, v]]))
    assert np.all(np.isfinite(n))
    back = cam.pixel_from_normalized(n)
    assert np.abs(back - [[u, v]]).max() < 1e-9


@pytest.mark.parametrize("name", DISTORTED)
@HYP
@given(data=st.data())
def test_point_project_backproject_round_trip(name, data):
    """A 3-D point that projects into the image is recovered along its bearing."""
    cam = CAMERAS[name]
    u = data.draw(st.floats(-0.5, cam.width - 0.5, allow_nan=False))
    v = data.draw(st.floats(-0.5, cam.height - 0.5, allow_nan=False))
    depth = data.draw(st.floats(0.2, 50.0))
    bearing = cam.bearing_from_pixel(np.array([[u, v]]))
    assert abs(np.linalg.norm(bearing) - 1.0) < 1e-12
    point = bearing * depth
    assert np.abs(cam.project(point) - [[u, v]]).max() < 1e-9
    # and the other way: project, then back-project, gives the point's normalized coordinates
    n = cam.normalized_from_pixel(cam.project(point))
    np.testing.assert_allclose(n, point[:, :2] / point[:, 2:], atol=1e-11)


@pytest.mark.parametrize("name", DISTORTED)
def test_back_projection_agrees_with_converged_opencv(name):
    cam = CAMERAS[name]
    px = pixels_in_image(cam, 3000, 4)
    ours = cam.normalized_from_pixel(px)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-14)
    if cam.distortion == "equidistant":
        ref = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.opencv_dist_coeffs(), criteria=crit)
    else:
        ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.opencv_dist_coeffs(), criteria=crit)
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-7)


def test_ecd_lens_is_barrel_everywhere():
    """k1 < 0: every pixel's undistorted radius exceeds its distorted radius (except the centre)."""
    cam = ECD_DAVIS240C
    px = pixels_in_image(cam, 5000, 5)
    d = np.stack([(px[:, 0] - cam.cx) / cam.fx, (px[:, 1] - cam.cy) / cam.fy], axis=1)
    n = cam.normalized_from_pixel(px)
    assert np.all(np.linalg.norm(n, axis=1) >= np.linalg.norm(d, axis=1))
    # the DAVIS240C corners are ~12% further out once undistorted
    corner = cam.normalized_from_pixel(np.array([[0.0, 0.0]]))
    d0 = np.hypot(cam.cx / cam.fx, cam.cy / cam.fy)
    assert 1.2 < np.linalg.norm(corner) / d0 < 1.4


def test_non_invertible_pixels_give_nan():
    # r (1 - 0.4 r^2) peaks at r = 0.913 (distorted radius 0.609): beyond it there is no solution
    cam = CameraModel(240, 180, 100.0, 100.0, 120.0, 90.0, "radtan", (-0.4, 0.0, 0.0, 0.0))
    px = np.array([[120.0 + 100 * 0.5, 90.0], [120.0 + 100 * 0.8, 90.0], [np.nan, 3.0]])
    n = cam.normalized_from_pixel(px)
    assert np.all(np.isfinite(n[0]))
    assert np.all(np.isnan(n[1])) and np.all(np.isnan(n[2]))
    assert np.all(np.isnan(cam.flow_jacobian(px)[1:]))


# ----------------------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("name", list(CAMERAS))
def test_pixel_jacobian_matches_finite_differences(name):
    cam = CAMERAS[name]
    rng = np.random.default_rng(6)
    n = np.concatenate([rng.uniform(-0.9, 0.9, size=(300, 2)), [[0.0, 0.0], [1e-10, -2e-10], [3e-7, 1e-7]]])
    h = 1e-6
    num = np.empty((n.shape[0], 2, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        num[:, :, j] = (cam.pixel_from_normalized(n + e) - cam.pixel_from_normalized(n - e)) / (2 * h)
    np.testing.assert_allclose(cam.pixel_jacobian(n), num, rtol=0, atol=1e-6 * cam.fx)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_flow_jacobian_matches_finite_differences(name):
    cam = CAMERAS[name]
    px = pixels_in_image(cam, 400, 7)
    h = 1e-3  # pixels
    num = np.empty((px.shape[0], 2, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        num[:, :, j] = (cam.normalized_from_pixel(px + e) - cam.normalized_from_pixel(px - e)) / (2 * h)
    ana = cam.flow_jacobian(px)
    # entries are ~1/f = 5e-3; central differences are accurate to ~1e-9 here
    np.testing.assert_allclose(ana, num, rtol=0, atol=1e-8)
    if cam.distortion != "none":
        # distortion makes the Jacobian differ from diag(1/fx, 1/fy) by far more than the tolerance
        assert np.abs(ana - np.diag([1 / cam.fx, 1 / cam.fy])).max() > 1e-4


@pytest.mark.parametrize("name", DISTORTED)
def test_normalized_flow_is_the_derivative_along_the_flow(name):
    cam = CAMERAS[name]
    rng = np.random.default_rng(8)
    px = pixels_in_image(cam, 300, 9)
    flow_px_s = rng.normal(0.0, 300.0, size=(300, 2))
    dt = 1e-6  # s
    num = (cam.normalized_from_pixel(px + flow_px_s * dt) - cam.normalized_from_pixel(px - flow_px_s * dt)) / (2 * dt)
    ours = cam.normalized_flow_from_pixel_flow(px, flow_px_s)
    np.testing.assert_allclose(ours, num, rtol=0, atol=1e-6 * np.abs(num).max())
    with pytest.raises(ValueError):
        cam.normalized_flow_from_pixel_flow(px, flow_px_s[:-1])


# ----------------------------------------------------------------------------- tables
@pytest.mark.parametrize("name", list(CAMERAS))
def test_luts_match_direct_computation(name):
    cam = CAMERAS[name]
    lut = cam.undistortion_lut()
    jlut = cam.flow_jacobian_lut()
    assert lut.shape == (cam.height, cam.width, 2) and lut.dtype == np.float64
    assert jlut.shape == (cam.height, cam.width, 2, 2)
    assert np.all(np.isfinite(lut)) and np.all(np.isfinite(jlut))
    rng = np.random.default_rng(10)
    x = rng.integers(0, cam.width, 2000).astype(np.uint16)
    y = rng.integers(0, cam.height, 2000).astype(np.uint16)
    px = np.stack([x, y], axis=1).astype(np.float64)
    np.testing.assert_allclose(cam.normalize_events(x, y), cam.normalized_from_pixel(px), rtol=0, atol=1e-13)
    np.testing.assert_allclose(cam.flow_jacobian_events(x, y), cam.flow_jacobian(px), rtol=0, atol=1e-13)
    # row index is y, column index is x
    np.testing.assert_allclose(lut[y[0], x[0]], cam.normalized_from_pixel(px[:1])[0], atol=1e-13)


#: Largest distance (px) of the interpolated normalized coordinates from the exact inverse on
#: the sensor, and largest relative error of the interpolated flow Jacobian: measured 2.1e-3 /
#: 6.3e-2 / 3.4e-3 / 1.7e-14 px and 6.7e-5 / 3.0e-4 / 3.8e-5 / 0 (the fisheye's outer field
#: bends most within a pixel).
POINTS_TOLERANCE = {"ecd_radtan": (5e-3, 2e-4), "equidistant": (0.1, 1e-3),
                    "rational": (5e-3, 1e-4), "none": (1e-12, 1e-12)}


@pytest.mark.parametrize("name", list(CAMERAS))
def test_sub_pixel_points_interpolate_the_tables(name):
    """:meth:`normalize_points` / :meth:`flow_jacobian_points` at sub-pixel positions: the
    tables at pixel centres, the exact inverse in between within the measured bound, and an
    affine (pinhole) model exactly, half a pixel beyond the outer centres too."""
    cam = CAMERAS[name]
    px = pixels_in_image(cam, 5000, 3)
    inside = ((px[:, 0] >= 0) & (px[:, 0] <= cam.width - 1) & (px[:, 1] >= 0)
              & (px[:, 1] <= cam.height - 1))
    n = cam.normalize_points(px[:, 0], px[:, 1])
    err = np.hypot(*((n - cam.normalized_from_pixel(px)) * [cam.fx, cam.fy]).T)
    jac = cam.flow_jacobian_points(px[:, 0], px[:, 1])
    exact = cam.flow_jacobian(px)
    rel = np.abs(jac - exact).reshape(-1, 4).max(axis=1) / np.abs(exact).reshape(-1, 4).max(axis=1)
    pos_tol, jac_tol = POINTS_TOLERANCE[name]
    assert err[inside].max() <= pos_tol and rel[inside].max() <= jac_tol
    if name == "none":
        assert err.max() <= pos_tol and rel.max() <= jac_tol
    x = np.array([0, 17, cam.width - 1], np.uint16)
    y = np.array([cam.height - 1, 5, 0], np.uint16)
    np.testing.assert_allclose(cam.normalize_points(x.astype(float), y.astype(float)),
                               cam.normalize_events(x, y), rtol=0, atol=1e-15)
    np.testing.assert_allclose(cam.flow_jacobian_points(x.astype(float), y.astype(float)),
                               cam.flow_jacobian_events(x, y), rtol=0, atol=1e-15)


def _interpolate_reference(table, x, y):
    """Numpy reference of ``interpolate_table``: the four corners by fancy indexing."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    h, w = table.shape[:2]
    with np.errstate(invalid="ignore"):
        x0 = np.clip(np.floor(np.nan_to_num(x)), 0, max(w - 2, 0)).astype(np.intp)
        y0 = np.clip(np.floor(np.nan_to_num(y)), 0, max(h - 2, 0)).astype(np.intp)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    shape = (-1,) + (1,) * (table.ndim - 2)
    fx, fy = (x - x0).reshape(shape), (y - y0).reshape(shape)
    top = table[y0, x0] + fx * (table[y0, x1] - table[y0, x0])
    bottom = table[y1, x0] + fx * (table[y1, x1] - table[y1, x0])
    return top + fy * (bottom - top)


@pytest.mark.parametrize("shape", [(7, 9, 2), (5, 6, 2, 2), (1, 4, 3), (3, 1, 2)])
def test_interpolated_table_kernel_matches_its_reference(shape):
    from pcaflow.calib.undistort import interpolate_table
    rng = np.random.default_rng(4)
    table = rng.normal(size=shape)
    table[0, 0] = np.nan
    h, w = shape[:2]
    x = np.concatenate([rng.uniform(-3, w + 2, 500), [np.nan, 0.0, w - 1.0, 1e9]])
    y = np.concatenate([rng.uniform(-3, h + 2, 500), [1.0, np.nan, h - 1.0, -1e9]])
    got = interpolate_table(table, x, y)
    want = _interpolate_reference(table, x, y)
    assert got.shape == want.shape == (len(x),) + shape[2:]
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14, equal_nan=True)


def test_interpolated_table_propagates_nan_and_extrapolates_linearly():
    from pcaflow.calib.undistort import interpolate_table
    table = np.add.outer(np.arange(4.0) * 10, np.arange(5.0))[..., None]   # 10 y + x
    out = interpolate_table(table, [1.25, -1.0, 6.0, np.nan], [2.5, 0.0, 3.5, 1.0])
    np.testing.assert_allclose(out[:3, 0], [26.25, -1.0, 41.0])
    assert np.isnan(out[3, 0])
    table[2, 1, 0] = np.nan
    assert np.isnan(interpolate_table(table, [1.5], [1.5])[0, 0])
    assert interpolate_table(table, [3.5], [1.5])[0, 0] == pytest.approx(18.5)
    with pytest.raises(ValueError, match="one shape"):
        interpolate_table(table, [1.0, 2.0], [1.0])


def test_luts_are_cached_read_only_and_shared_by_equal_models():
    cam = ECD_DAVIS240C
    twin = dataclasses.replace(cam)
    assert twin is not cam
    assert cam.undistortion_lut() is twin.undistortion_lut()
    assert cam.flow_jacobian_lut() is cam.flow_jacobian_lut()
    with pytest.raises(ValueError):
        cam.undistortion_lut()[0, 0, 0] = 1.0
    other = dataclasses.replace(cam, cx=cam.cx + 1.0)
    assert not np.array_equal(other.undistortion_lut(), cam.undistortion_lut())


def test_normalize_events_rejects_bad_input():
    cam = ECD_DAVIS240C
    assert cam.normalize_events(np.zeros(0, np.uint16), np.zeros(0, np.uint16)).shape == (0, 2)
    with pytest.raises(ValueError, match="off the 240x180 sensor"):
        cam.normalize_events(np.array([3, 240], np.uint16), np.array([0, 0], np.uint16))
    with pytest.raises(ValueError, match="off the"):
        cam.normalize_events(np.array([3], np.uint16), np.array([180], np.uint16))
    with pytest.raises(ValueError, match="integer"):
        cam.normalize_events(np.array([3.0]), np.array([1.0]))
    with pytest.raises(ValueError, match="equal length"):
        cam.normalize_events(np.array([3, 4], np.uint16), np.array([1], np.uint16))
