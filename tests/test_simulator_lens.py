"""Tests of the simulator's lenses: events rendered through radial-tangential and equidistant
lenses, checked against OpenCV's projection and finite differences of projected 3-D points."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from naive_simulator import (bilinear_periodic, lens_max_displacement, lens_plane_point, lens_project,
                             lens_render_plane, opencv_project, opencv_ray, pose_P)
from pcaflow.calib import CameraModel, load_kalibr_camchain
from pcaflow.calib.distortion import distort
from pcaflow.datasets.sim import motion as sim_motion
from pcaflow.datasets.sim import render as sim_render
from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.datasets.sim import simulator
from pcaflow.datasets.sim.simulator import SimulatorOptions, simulate
from pcaflow.errors import ConfigError

# The ECD DAVIS240C lens (calib.txt) scaled to a 48x36 sensor, and a fisheye of the same size.
ECD_K = (-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0)
LENSES = {
    "radtan": dict(distortion="radtan", dist_coeffs=ECD_K, fx=39.82, fy=39.77, cx=26.44, cy=22.14),
    "equidistant": dict(distortion="equidistant", dist_coeffs=(0.05, -0.02, 0.01, -0.002),
                        fx=40.0, fy=40.0, cx=23.7, cy=17.2),
}
SMALL = dict(width=48, height=36, duration_s=0.1)


def _pick(n, k, seed=0):
    return np.random.default_rng(seed).choice(n, size=min(k, n), replace=False)


@pytest.fixture(scope="module", params=sorted(LENSES))
def sim_lens(request):
    return simulate(SimulatorOptions(**SMALL, motion="6dof", seed=5, noise_rate_hz=0.0,
                                     **LENSES[request.param]))


def _seen_point(res, i):
    """Plane point seen by event ``i`` (along the simulator's ray) and the event's time (s)."""
    t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
    ray = res.camera.undistortion_lut()[res.events.y[i], res.events.x[i]]
    point, depth = lens_plane_point(*pose_P(res.motion, t), ray)
    return point, depth, t


# -- kernels ---------------------------------------------------------------------------------
@pytest.mark.parametrize("lens", sorted(LENSES))
def test_distort_kernel_matches_calib(lens):
    cam = CameraModel(48, 36, **{k: v for k, v in LENSES[lens].items()})
    n = np.random.default_rng(1).uniform(-1.2, 1.2, (200, 2))
    n[0] = 0.0
    lens_id, k = sim_render.lens_coefficients(cam)
    got = np.array([sim_render._distort(a, b, lens_id, k) for a, b in n])
    np.testing.assert_allclose(got, distort(n, cam.distortion, cam.dist_coeffs), rtol=0, atol=1e-14)


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_render_kernel_matches_opencv_reference(lens):
    """Rays from OpenCV's forward model (solved per pixel), rendered and compared; the
    displacement check projects through OpenCV's lens."""
    W, H = 12, 9
    kw = dict(LENSES[lens], fx=LENSES[lens]["fx"] / 4, fy=LENSES[lens]["fy"] / 4,
              cx=(W - 1) / 2 + 0.3, cy=(H - 1) / 2 - 0.2)
    cam = CameraModel(W, H, **kw)
    rays = np.array([[opencv_ray(cam, (x, y)) for x in range(W)] for y in range(H)])
    np.testing.assert_allclose(cam.undistortion_lut(), rays, atol=1e-9)
    texture = sim_scene.make_texture("natural", np.random.default_rng(2))
    motion = sim_motion.preset_motion("6dof", np.random.default_rng(3))
    ren = sim_render.PlaneRenderer(motion, texture, cam, grid_step=1)
    L = np.empty((H, W))
    assert ren.render(0.2, L) == 0.0
    ren.commit()
    np.testing.assert_allclose(L, lens_render_plane(motion, texture, cam, 0.2, rays), atol=1e-9)
    disp = ren.render(0.26, L)
    np.testing.assert_allclose(L, lens_render_plane(motion, texture, cam, 0.26, rays), atol=1e-9)
    assert disp == pytest.approx(lens_max_displacement(motion, cam, 0.2, 0.26, rays), rel=1e-7)
    assert disp > 0


# -- whole simulation through a lens -------------------------------------------------------------
def test_groundtruth_pixels_match_projectpoints(sim_lens):
    """The 3-D point an event's pixel sees, projected by OpenCV, lands on the pixel (0.01 px)."""
    res = sim_lens
    idx = _pick(len(res.events), 300, seed=1)
    worst = 0.0
    for i in idx:
        point, depth, t = _seen_point(res, i)
        px = lens_project(*pose_P(res.motion, t), point, res.camera)
        worst = max(worst, float(np.hypot(px[0] - res.events.x[i], px[1] - res.events.y[i])))
        assert res.depth_m[i] == pytest.approx(depth, rel=1e-12)
    assert worst < 0.01
    # the lens is visible: the pinhole model would put these points elsewhere
    lut = res.camera.undistortion_lut()
    pin = np.stack(np.meshgrid((np.arange(48) - res.camera.cx) / res.camera.fx,
                               (np.arange(36) - res.camera.cy) / res.camera.fy), axis=2)
    assert np.abs(lut - pin).max() * res.camera.fx > 2.0


def test_groundtruth_flow_matches_finite_difference(sim_lens):
    """flow_px_s = d/dt of OpenCV's projection of the seen point (1 %); flow_normalized_s =
    d/dt of its X/Z, Y/Z."""
    res = sim_lens
    idx = _pick(len(res.events), 300, seed=2)
    h = 1e-5
    rel_px, rel_n = [], []
    for i in idx:
        point, _, t = _seen_point(res, i)
        before = lens_project(*pose_P(res.motion, t - h), point, res.camera)
        after = lens_project(*pose_P(res.motion, t + h), point, res.camera)
        fd = (after - before) / (2 * h)
        rel_px.append(np.hypot(*(res.flow_px_s[i] - fd)) / np.hypot(*fd))
        (R0, c0), (R1, c1) = pose_P(res.motion, t - h), pose_P(res.motion, t + h)
        p0, p1 = R0.T @ (point - c0), R1.T @ (point - c1)
        fd_n = (p1[:2] / p1[2] - p0[:2] / p0[2]) / (2 * h)
        rel_n.append(np.hypot(*(res.flow_normalized_s[i] - fd_n)) / np.hypot(*fd_n))
    assert max(rel_px) < 0.01 and max(rel_n) < 0.01
    assert np.median(rel_px) < 1e-5  # the 1 % bound is loose: the fit is exact to FD accuracy


def test_normal_flow_through_the_lens(sim_lens):
    """The pixel normal flow is along the gradient of the image rendered through the lens (by
    finite differences over OpenCV rays); brightness constancy holds in pixels; the normalized
    normal flow is the same constraint in normalized coordinates (gradient J^T g)."""
    res = sim_lens
    texture = sim_scene.make_texture(res.options.scene, simulator._rngs(res.options.seed)["texture"])
    cam, motion = res.camera, res.motion
    inv = 1.0 / texture.texel_m

    def L(t, x, y):
        R, c = pose_P(motion, t)
        p, _ = lens_plane_point(R, c, opencv_ray(cam, (x, y)))
        return bilinear_periodic(texture.log_intensity, p[0] * inv, p[1] * inv)

    checked = 0
    h, dt = 1e-6, 1e-6  # small: bilinear texels have kinks
    for i in _pick(len(res.events), 120, seed=3):
        x, y = float(res.events.x[i]), float(res.events.y[i])
        t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
        g = np.array([L(t, x + h, y) - L(t, x - h, y), L(t, x, y + h) - L(t, x, y - h)]) / (2 * h)
        u = res.flow_px_s[i]
        if np.hypot(*g) < 1e-2:
            continue
        np.testing.assert_allclose(res.normal_flow_px_s[i], (g @ u) / (g @ g) * g, rtol=1e-3,
                                   atol=1e-3 * np.hypot(*u))
        dLdt = (L(t + dt, x, y) - L(t - dt, x, y)) / (2 * dt)
        assert dLdt == pytest.approx(-(g @ u), rel=2e-3, abs=1e-3)
        checked += 1
    assert checked > 60
    # normalized: v_n = (g_n . u_n) g_n / |g_n|^2 with g_n = J^T g_px, J = d(px)/d(n)
    ok = np.isfinite(res.lifetime_s)
    ev = res.events
    jac = cam.pixel_jacobian(cam.normalize_events(ev.x, ev.y))[ok]
    n_px = res.normal_flow_px_s[ok]
    g_n = np.einsum("nji,nj->ni", jac, n_px)  # J^T along the pixel gradient direction
    u_n = res.flow_normalized_s[ok]
    want = (np.einsum("ni,ni->n", g_n, u_n) / np.einsum("ni,ni->n", g_n, g_n))[:, None] * g_n
    np.testing.assert_allclose(res.normal_flow_normalized_s[ok], want, rtol=1e-8,
                               atol=1e-8 * np.abs(u_n).max())
    # and the normal speed constraint is the same one: g . u in pixels = g_n . u_n
    g_px = n_px / np.hypot(*n_px.T)[:, None]
    np.testing.assert_allclose(np.einsum("ni,ni->n", g_px, res.flow_px_s[ok]),
                               np.einsum("ni,ni->n", np.einsum("nji,nj->ni", jac, g_px), u_n),
                               rtol=1e-9, atol=1e-9)


def test_a_lens_that_folds_is_a_config_error():
    with pytest.raises(ConfigError, match="cannot be inverted at pixel"):
        simulate(SimulatorOptions(**SMALL, distortion="radtan", dist_coeffs=(-0.9, 0.0, 0.0, 0.0)))
    with pytest.raises(ConfigError, match="stripes scene .* no lens"):
        SimulatorOptions(scene="stripes", distortion="radtan", dist_coeffs=ECD_K)
    with pytest.raises(ConfigError, match="dist_coeffs"):
        SimulatorOptions(distortion="radtan", dist_coeffs=(0.1, 0.2))


# -- pinhole unchanged, files ----------------------------------------------------------------
#: sha256 of (t, x, y, p, flow_px_s, normal_flow_px_s) of two small pinhole runs, from the
#: simulator before it had lenses and sensor non-idealities (commit 3691a9c): the pinhole
#: path and the default options must keep producing these bytes.
PINHOLE_HASHES = [
    (dict(scene="checkerboard", motion="6dof", seed=3, noise_rate_hz=2.0), 1791,
     "a53de8860626a138047ea3a3b0a5b883c79729b8a070b32fe338a5151b0f6f7d"),
    (dict(scene="natural", motion="rotation", seed=1), 3998,
     "596e936ee23715cee3abd8e3bec9a331f447751e45fac41e0965b573d6da7213"),
]


@pytest.mark.parametrize("kw,count,digest", PINHOLE_HASHES)
def test_pinhole_output_is_unchanged(kw, count, digest):
    res = simulate(SimulatorOptions(**SMALL, **kw))
    h = hashlib.sha256()
    for a in (res.events.t, res.events.x, res.events.y, res.events.p, res.flow_px_s,
              res.normal_flow_px_s):
        h.update(np.ascontiguousarray(a).tobytes())
    assert (len(res.events), h.hexdigest()) == (count, digest)


def test_lens_calibration_is_written_and_read_back(tmp_path, sim_lens):
    from pcaflow.datasets import open_sequence

    out = tmp_path / "seq"
    simulator.write_simulation(out, sim_lens)
    cam = sim_lens.camera
    if cam.distortion == "radtan":
        assert not (out / "camchain.yaml").exists()
        got = open_sequence(out, width=48, height=36).camera
    else:  # calib.txt holds only radtan: the fisheye goes to a Kalibr camchain
        assert not (out / "calib.txt").exists()
        got = load_kalibr_camchain(out / "camchain.yaml")
    assert got == cam
    gt = simulator.read_groundtruth_flow(out)
    for name in simulator.GROUNDTRUTH_FLOW_EXTRA_ARRAYS:
        np.testing.assert_array_equal(gt[name], getattr(sim_lens, name))
    assert simulator.load_options(out / "simulation.toml") == sim_lens.options
    sensor = simulator.load_sensor_info(out / "simulation.toml")
    assert sensor["distortion"] == cam.distortion
    assert sensor["dist_coeffs"] == list(cam.dist_coeffs)


def test_opencv_reference_is_opencv():
    """The reference projection is OpenCV's, not ours: a point on the optical axis lands on
    the principal point, and the ECD lens pulls a corner point inwards."""
    cam = CameraModel(240, 180, 199.0, 199.0, 132.0, 110.0, "radtan", ECD_K)
    assert np.allclose(opencv_project(cam, [[0.0, 0.0, 1.0]]), [[132.0, 110.0]])
    corner = opencv_project(cam, [[0.6, 0.45, 1.0]])[0]
    assert corner[0] < 132.0 + 199.0 * 0.6 - 10
