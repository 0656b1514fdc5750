"""Tests of the simulator: kernels against slow references, ground truth against geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from naive_simulator import (bilinear_periodic, events_between_samples, max_displacement,
                             plane_point, pose_P, project, render_plane, render_stripes, twist_c)
from pcaflow.calib import CameraModel
from pcaflow.datasets.sim import events as sim_events
from pcaflow.datasets.sim import motion as sim_motion
from pcaflow.datasets.sim import render as sim_render
from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.datasets.sim import simulator
from pcaflow.datasets.sim.simulator import SimulatorOptions, simulate
from pcaflow.errors import ConfigError

# A small sensor keeps the pure-Python references fast; fx scales with the width (40 px).
SMALL = dict(width=48, height=36, duration_s=0.1)


def small(**kw) -> SimulatorOptions:
    return SimulatorOptions(**{**SMALL, **kw})


@pytest.fixture(scope="module")
def sim_6dof():
    return simulate(small(scene="checkerboard", motion="6dof", seed=3, noise_rate_hz=2.0))


@pytest.fixture(scope="module")
def sim_stripes():
    return simulate(SimulatorOptions(scene="stripes", width=120, height=40, duration_s=0.12,
                                     contrast_sigma=0.0, refractory_us=0, noise_rate_hz=0.0))


def _cam(opt):
    return opt.fx, opt.fy, opt.cx, opt.cy


def _pick(n, k, seed=0):
    return np.random.default_rng(seed).choice(n, size=min(k, n), replace=False)


# -- options ---------------------------------------------------------------------------------
def test_option_defaults_and_errors(tmp_path):
    opt = SimulatorOptions()
    assert (opt.width, opt.height, opt.fx, opt.fy, opt.cx, opt.cy) == (240, 180, 200.0, 200.0, 119.5, 89.5)
    assert opt.t0_us > 0
    for bad in (dict(scene="moon"), dict(motion="spin"), dict(duration_s=0.0), dict(width=0),
                dict(max_px_per_sample=1.5), dict(contrast_threshold=-0.1), dict(seed=1.5),
                dict(noise_rate_hz=float("nan")), dict(gyro_bias_rad_s=(1.0, 2.0))):
        with pytest.raises(ConfigError):
            SimulatorOptions(**bad)
    with pytest.raises(ConfigError, match="unknown simulator option 'colour'"):
        simulator.run_simulation(tmp_path / "x", colour="red")


def test_options_toml_round_trip(tmp_path):
    opt = SimulatorOptions(scene="natural", motion="rotation", seed=7, noise_rate_hz=0.5,
                           gyro_bias_rad_s=(0.01, -0.02, 0.0))
    path = tmp_path / "simulation.toml"
    path.write_text(simulator.options_to_toml(opt))
    assert simulator.load_options(path) == opt
    path.write_text("[simulator]\nscene = \"checkerboard\"\nspeed = 3\n")
    with pytest.raises(ConfigError, match="simulation.toml.*'speed'"):
        simulator.load_options(path)


# -- kernels against references ----------------------------------------------------------------
def test_state_kernel_matches_definition():
    motion = sim_motion.preset_motion("6dof", np.random.default_rng(1))
    t = np.array([0.0, 0.137, 0.9, 1.7])
    R, c, v, w = motion.state(t)
    for i, ti in enumerate(t):
        R_ref, c_ref = pose_P(motion, ti)
        v_ref, w_ref = twist_c(motion, ti)
        np.testing.assert_allclose(R[i], R_ref, atol=1e-12)
        np.testing.assert_allclose(c[i], c_ref, atol=1e-12)
        np.testing.assert_allclose(v[i], v_ref, atol=1e-7)
        np.testing.assert_allclose(w[i], w_ref, atol=1e-7)
    # the numpy methods give the same values as the compiled pass
    np.testing.assert_allclose(motion.angular_velocity_c(t), w, atol=1e-13)
    np.testing.assert_allclose(motion.linear_velocity_c(t), v, atol=1e-13)


@pytest.mark.parametrize("scene", sim_scene.PLANE_SCENES)
def test_render_kernel_matches_reference(scene):
    texture = sim_scene.make_texture(scene, np.random.default_rng(2))
    motion = sim_motion.preset_motion("6dof", np.random.default_rng(3))
    W, H, cam = 12, 9, (10.0, 10.0, 5.5, 4.0)
    ren = sim_render.PlaneRenderer(motion, texture, CameraModel(W, H, *cam), grid_step=1)
    L = np.empty((H, W))
    assert ren.render(0.2, L) == 0.0
    ren.commit()
    np.testing.assert_allclose(L, render_plane(motion, texture, *cam, W, H, 0.2), atol=1e-12)
    disp = ren.render(0.26, L)
    np.testing.assert_allclose(L, render_plane(motion, texture, *cam, W, H, 0.26), atol=1e-12)
    assert disp == pytest.approx(max_displacement(motion, *cam, W, H, 0.2, 0.26), rel=1e-9)
    assert disp > 0


def test_bilinear_wraps_periodically():
    tex = np.random.default_rng(0).standard_normal((5, 7)).astype(np.float32)
    for ua, vb in [(0.3, 0.6), (6.5, 4.5), (-0.25, -3.75), (13.9, 9.1)]:
        value, d_ua, d_vb = sim_render._bilinear_periodic(tex, ua, vb)
        assert value == pytest.approx(bilinear_periodic(tex, ua, vb), abs=1e-12)
        h = 1e-6
        fd_a = (bilinear_periodic(tex, ua + h, vb) - bilinear_periodic(tex, ua - h, vb)) / (2 * h)
        fd_b = (bilinear_periodic(tex, ua, vb + h) - bilinear_periodic(tex, ua, vb - h)) / (2 * h)
        assert d_ua == pytest.approx(fd_a, abs=1e-5)
        assert d_vb == pytest.approx(fd_b, abs=1e-5)
    # one period further is the same point
    assert sim_render._bilinear_periodic(tex, 1.3 + 7, 2.2 - 5)[0] == pytest.approx(
        sim_render._bilinear_periodic(tex, 1.3, 2.2)[0], abs=1e-12)


def test_stripes_kernel_matches_reference():
    scene = sim_scene.stripes_scene(10)
    ren = sim_render.StripesRenderer(scene, 16, 10)
    L = np.empty((10, 16))
    ren.render(0.0123, L)
    ref = render_stripes(scene, 16, 10, 0.0123, sim_scene.INTENSITY_LO, sim_scene.INTENSITY_HI)
    np.testing.assert_allclose(L, ref, atol=1e-12)


@pytest.mark.parametrize("refractory_us", [0, 150])
def test_events_kernel_matches_reference(refractory_us):
    rng = np.random.default_rng(5)
    H, W, n = 4, 5, 30
    walk = np.cumsum(rng.normal(0.0, 0.15, (n, H, W)), axis=0)  # random log-intensity paths
    times = np.cumsum(rng.uniform(1e-4, 1e-3, n)) - 1e-4
    c_pos, c_neg = sim_events.pixel_thresholds(rng, H, W, 0.2, 0.05, 0.01)
    ref, last = walk[0].copy(), np.full((H, W), sim_events.NEVER_US, np.int64)
    cap = 4  # tiny buffers: the kernel must refuse and leave its state alone, then succeed
    out = [np.empty(cap, np.int64), np.empty(cap, np.uint16), np.empty(cap, np.uint16),
           np.empty(cap, np.int8)]
    count = 0
    for k in range(1, n):
        while True:
            saved = ref.copy(), last.copy()
            m = sim_events._events_kernel(walk[k - 1], walk[k], np.zeros((H, W)), times[k - 1],
                                          times[k], ref, c_pos, c_neg, last, refractory_us, 500,
                                          *out, count)
            if m >= 0:
                break
            assert np.array_equal(ref, saved[0]) and np.array_equal(last, saved[1])
            out = [np.concatenate([a, np.empty_like(a)]) for a in out]
        count = m
    got = sorted(zip(out[0][:count].tolist(), out[1][:count].tolist(), out[2][:count].tolist(),
                     out[3][:count].tolist()))
    want = sorted(events_between_samples(list(walk), times, c_pos, c_neg, refractory_us, 500))
    assert len(want) > 50
    assert got == want


# -- whole simulation ------------------------------------------------------------------------
def test_deterministic_and_seeded(sim_6dof):
    again = simulate(sim_6dof.options)
    assert again.events.equals(sim_6dof.events)
    for name in ("flow_px_s", "normal_flow_px_s", "lifetime_s", "is_noise"):
        np.testing.assert_array_equal(getattr(again, name), getattr(sim_6dof, name))
    np.testing.assert_array_equal(again.imu.gyro_rad_s, sim_6dof.imu.gyro_rad_s)
    other = simulate(dataclasses.replace(sim_6dof.options, seed=4))
    assert len(other.events) != len(sim_6dof.events) or not other.events.equals(sim_6dof.events)
    assert not np.allclose(other.groundtruth.p_w_b, sim_6dof.groundtruth.p_w_b)


def test_events_are_well_formed(sim_6dof):
    ev, opt = sim_6dof.events, sim_6dof.options
    assert len(ev) > 1000
    assert np.all(np.diff(ev.t) >= 0)
    assert ev.t[0] >= opt.t0_us and ev.t[-1] <= opt.t0_us + round(opt.duration_s * 1e6)
    assert set(np.unique(ev.p).tolist()) == {-1, 1}
    assert ev.x.max() < opt.width and ev.y.max() < opt.height
    n_noise = int(sim_6dof.is_noise.sum())
    expected = opt.noise_rate_hz * opt.width * opt.height * opt.duration_s
    assert abs(n_noise - expected) < 5 * math.sqrt(expected)
    # refractory period holds among signal events of every pixel
    sig = ~sim_6dof.is_noise
    key = ev.y[sig].astype(np.int64) * opt.width + ev.x[sig]
    order = np.lexsort((ev.t[sig], key))
    same = np.diff(key[order]) == 0
    assert np.all(np.diff(ev.t[sig][order])[same] >= opt.refractory_us)


@pytest.mark.parametrize("motion", ["translation", "rotation", "6dof"])  # fast enough to adapt
def test_samples_never_move_more_than_the_bound(motion):
    # a narrow field of view (fx = 200 px on 48 px) gives full-size image speeds
    res = simulate(small(motion=motion, fx=200.0, fy=200.0, duration_s=0.04, noise_rate_hz=0.0))
    opt, ts, disp = res.options, res.sample_times_s, res.sample_max_displacement_px
    assert ts[0] == 0.0 and ts[-1] == opt.duration_s
    assert np.all(disp <= opt.max_px_per_sample)
    for k in _pick(len(ts) - 1, 6):
        ref = max_displacement(res.motion, *_cam(opt), opt.width, opt.height, ts[k], ts[k + 1])
        assert ref <= opt.max_px_per_sample + 1e-9
        assert ref == pytest.approx(disp[k], rel=1e-9)
    # adaptive: every interval (but the shortened last one) moves some pixel by most of the bound
    assert len(ts) > 20
    assert np.all(disp[:-1] > 0.6 * opt.max_px_per_sample)


def test_forward_motion_expands_and_speed_scale_sets_image_speeds():
    fwd = simulate(small(motion="forward", noise_rate_hz=0.0, duration_s=0.2))
    ev, opt = fwd.events, fwd.options
    r = np.stack([ev.x - opt.cx, ev.y - opt.cy], axis=1)
    far = np.hypot(*r.T) > 8
    radial = np.einsum("ni,ni->n", fwd.flow_px_s[far], r[far]) / np.hypot(*r[far].T)
    # the flow points away from (or towards) the image centre: expansion and contraction
    assert np.median(np.abs(radial) / np.hypot(*fwd.flow_px_s[far].T)) > 0.95
    speeds = {}
    for scale in (0.05, 1.0, 15.0):
        res = simulate(small(motion="6dof", motion_speed_scale=scale, noise_rate_hz=0.0,
                             fx=200.0, fy=200.0, duration_s=0.1 / scale))  # the same poses
        speeds[scale] = float(np.median(np.hypot(*res.flow_px_s.T)))
    assert 1.0 < speeds[0.05] < 10.0           # slow: a few px/s
    assert speeds[15.0] > 1000.0               # fast: thousands of px/s
    assert speeds[15.0] / speeds[1.0] == pytest.approx(15.0, rel=0.1)


def test_polarity_follows_log_intensity_change(sim_6dof):
    opt, ev, ts = sim_6dof.options, sim_6dof.events, sim_6dof.sample_times_s
    texture = sim_scene.make_texture(opt.scene, simulator._rngs(opt.seed)["texture"])
    t = (ev.t - opt.t0_us) * 1e-6
    k = np.searchsorted(ts, t) - 1
    inner = (~sim_6dof.is_noise) & (k >= 0) & (t - ts[np.maximum(k, 0)] > 2e-6) & \
        (ts[np.minimum(k + 1, len(ts) - 1)] - t > 2e-6)
    idx = np.flatnonzero(inner)[_pick(int(inner.sum()), 300)]
    for i in idx:
        l0, l1 = (render_plane(sim_6dof.motion, texture, *_cam(opt), opt.width, opt.height, tt,
                               xs=[int(ev.x[i])], ys=[int(ev.y[i])])[0] for tt in (ts[k[i]], ts[k[i] + 1]))
        assert np.sign(l1 - l0) == ev.p[i]


def test_event_count_tracks_log_intensity():
    """Without mismatch, refractory or noise, sum(p) C follows L(T) - L(0) to within C."""
    opt = small(scene="natural", motion="translation", contrast_sigma=0.0, refractory_us=0,
                noise_rate_hz=0.0, width=24, height=18, seed=1)
    res = simulate(opt)
    texture = sim_scene.make_texture(opt.scene, simulator._rngs(opt.seed)["texture"])
    L0 = render_plane(res.motion, texture, *_cam(opt), opt.width, opt.height, 0.0)
    L1 = render_plane(res.motion, texture, *_cam(opt), opt.width, opt.height, opt.duration_s)
    net = np.zeros((opt.height, opt.width))
    np.add.at(net, (res.events.y, res.events.x), res.events.p.astype(float))
    residual = L1 - L0 - opt.contrast_threshold * net
    assert np.abs(net).max() >= 2
    assert np.all(np.abs(residual) < opt.contrast_threshold + 1e-9)


def test_flow_is_the_displacement_of_the_seen_plane_point(sim_6dof):
    opt, ev = sim_6dof.options, sim_6dof.events
    idx = _pick(len(ev), 200, seed=1)
    h = 1e-5
    for i in idx:
        t = (int(ev.t[i]) - opt.t0_us) * 1e-6
        R, c = pose_P(sim_6dof.motion, t)
        point, _ = plane_point(R, c, (float(ev.x[i]), float(ev.y[i])), *_cam(opt))
        before = project(*pose_P(sim_6dof.motion, t - h), point, *_cam(opt))
        after = project(*pose_P(sim_6dof.motion, t + h), point, *_cam(opt))
        np.testing.assert_allclose(sim_6dof.flow_px_s[i], (after - before) / (2 * h), rtol=1e-5, atol=1e-4)
    # the numpy motion-field formula (used to choose sample intervals) gives the same flow
    t = (sim_6dof.events.t[idx] - opt.t0_us) * 1e-6
    R, c, v, w = sim_6dof.motion.state(t)
    xn, yn = (ev.x[idx] - opt.cx) / opt.fx, (ev.y[idx] - opt.cy) / opt.fy
    z = np.array([sim_motion.plane_depth_along_rays(R[j], c[j], xn[j], yn[j]) for j in range(len(idx))])
    np.testing.assert_allclose(sim_motion.motion_field_px_s(xn, yn, z, v, w, opt.fx, opt.fy),
                               sim_6dof.flow_px_s[idx], rtol=1e-10, atol=1e-10)
    speed = np.hypot(*sim_6dof.flow_px_s.T)
    assert 5.0 < np.median(speed) < 200.0  # fx = 40 px here: a fifth of the full-size speeds


def test_normal_flow_at_other_times(sim_6dof):
    """``normal_flow_at``: the motion field at the event's pixel at another time (checked by
    projecting the seen plane point, as above), along the event's own normal direction."""
    opt, ev = sim_6dof.options, sim_6dof.events
    sig = np.flatnonzero(~sim_6dof.is_noise & (np.hypot(*sim_6dof.normal_flow_px_s.T) > 1e-6))
    idx = sig[_pick(len(sig), 100, seed=3)]
    np.testing.assert_allclose(sim_6dof.normal_flow_at(ev.t[idx], idx),
                               sim_6dof.normal_flow_px_s[idx], rtol=1e-12, atol=1e-12)
    t_ref = ev.t[idx] - 7_000
    got = sim_6dof.normal_flow_at(t_ref, idx)
    h = 1e-5
    for k, i in enumerate(idx):
        t = (int(t_ref[k]) - opt.t0_us) * 1e-6
        point, _ = plane_point(*pose_P(sim_6dof.motion, t), (float(ev.x[i]), float(ev.y[i])), *_cam(opt))
        u = (project(*pose_P(sim_6dof.motion, t + h), point, *_cam(opt))
             - project(*pose_P(sim_6dof.motion, t - h), point, *_cam(opt))) / (2 * h)
        n = sim_6dof.normal_flow_px_s[i] / np.hypot(*sim_6dof.normal_flow_px_s[i])
        np.testing.assert_allclose(got[k], (u @ n) * n, rtol=1e-5, atol=1e-4)
    assert not np.allclose(got, sim_6dof.normal_flow_px_s[idx])    # the motion does change
    with pytest.raises(ValueError, match="2 times for 100 events"):
        sim_6dof.normal_flow_at(t_ref[:2], idx)


def test_normal_flow_and_lifetime_from_the_rendered_gradient(sim_6dof):
    opt, ev = sim_6dof.options, sim_6dof.events
    texture = sim_scene.make_texture(opt.scene, simulator._rngs(opt.seed)["texture"])
    args = (sim_6dof.motion, texture, *_cam(opt), opt.width, opt.height)

    def L(t, x, y):
        return render_plane(*args, t, xs=[x], ys=[y])[0]

    sig = np.flatnonzero(~sim_6dof.is_noise)
    h, dt = 1e-6, 1e-6
    checked = 0
    for i in sig[_pick(len(sig), 200, seed=2)]:
        x, y, t = float(ev.x[i]), float(ev.y[i]), (int(ev.t[i]) - opt.t0_us) * 1e-6
        g = np.array([L(t, x + h, y) - L(t, x - h, y), L(t, x, y + h) - L(t, x, y - h)]) / (2 * h)
        u = sim_6dof.flow_px_s[i]
        if np.hypot(*g) < 1e-3:
            continue
        n_ref = (g @ u) / (g @ g) * g
        np.testing.assert_allclose(sim_6dof.normal_flow_px_s[i], n_ref, rtol=1e-3,
                                   atol=1e-3 * np.hypot(*u))
        # brightness constancy: dL/dt = -grad L . u for a static texture
        dLdt = (L(t + dt, x, y) - L(t - dt, x, y)) / (2 * dt)
        assert dLdt == pytest.approx(-(g @ u), rel=2e-3, abs=1e-3)
        checked += 1
    assert checked > 150
    n = sim_6dof.normal_flow_px_s
    ok = np.isfinite(sim_6dof.lifetime_s)
    np.testing.assert_allclose(sim_6dof.lifetime_s[ok], 1.0 / np.hypot(n[ok, 0], n[ok, 1]),
                               rtol=1e-12)
    # the normal flow is the component of the flow along itself: (u - n) . n = 0
    u = sim_6dof.flow_px_s[ok]
    resid = np.einsum("ni,ni->n", u - n[ok], n[ok])
    assert np.all(np.abs(resid) <= 1e-9 * np.einsum("ni,ni->n", u, u) + 1e-9)


def test_stripes_lifetimes(sim_stripes):
    res = sim_stripes
    bands = {b["name"]: b for b in res.scene_info["bands"]}
    assert bands["slow_stripes"]["lifetime_s"] == pytest.approx(0.006)
    assert bands["fast_stripes"]["lifetime_s"] == pytest.approx(0.012)
    ev = res.events
    for b in bands.values():
        rows = (ev.y >= b["rows"][0]) & (ev.y < b["rows"][1])
        assert rows.sum() > 1000
        np.testing.assert_allclose(res.lifetime_s[rows], b["lifetime_s"], rtol=1e-9)
        want = np.broadcast_to([b["speed_px_s"], 0.0], (int(rows.sum()), 2))
        np.testing.assert_allclose(res.normal_flow_px_s[rows], want, rtol=1e-9, atol=1e-9)
        # physical check: pixels on the plateau ahead of an edge fire their first event exactly
        # one lifetime after their left neighbour
        L0 = np.empty((res.options.height, res.options.width))
        sim_render.StripesRenderer(sim_scene.stripes_scene(res.options.height), res.options.width,
                                   res.options.height).render(0.0, L0)
        y = b["rows"][0]
        first = np.full(res.options.width, np.nan)
        row = np.flatnonzero(ev.y == y)
        for x in range(res.options.width):
            at = row[ev.x[row] == x]
            if len(at):
                first[x] = ev.t[at[0]] * 1e-6
        plateau = (np.abs(L0[y] - math.log(sim_scene.INTENSITY_LO)) < 1e-6) | \
                  (np.abs(L0[y] - math.log(sim_scene.INTENSITY_HI)) < 1e-6)
        pair = plateau[1:] & plateau[:-1] & np.isfinite(first[1:]) & np.isfinite(first[:-1])
        gaps = (first[1:] - first[:-1])[pair]
        assert len(gaps) >= 6
        # timestamps are linearly interpolated within ~1 ms sample intervals: a few tens of us
        np.testing.assert_allclose(gaps, b["lifetime_s"], rtol=0.01)
        assert np.median(gaps) == pytest.approx(b["lifetime_s"], rel=1e-3)


def test_imu_and_poses_follow_the_trajectory():
    opt = small(scene="checkerboard", motion="6dof", gyro_noise_density=0.0, accel_noise_density=0.0,
                duration_s=0.3, seed=2)
    res = simulate(opt)
    gt, imu = res.groundtruth, res.imu
    assert gt.t_us[0] == opt.t0_us and np.all(np.diff(gt.t_us) == 5000)
    assert np.all(np.diff(imu.t_us) == 1000)
    # gyro = angular velocity of the ground-truth rotations (central differences at 200 Hz)
    R = gt.rotations().as_matrix()
    h = 0.005
    W = np.einsum("nji,njk->nik", R[1:-1], R[2:] - R[:-2]) / (2 * h)
    w_fd = np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], 1) / 2
    at = np.searchsorted(imu.t_us, gt.t_us[1:-1])
    np.testing.assert_allclose(imu.gyro_rad_s[at], w_fd, atol=2e-3)
    # accelerometer = R_w_c^T (a_w - g) with a_w from second differences of the positions
    p = gt.p_w_b
    a_w = (p[2:] - 2 * p[1:-1] + p[:-2]) / h ** 2
    f_ref = np.einsum("nji,nj->ni", R[1:-1], a_w - sim_motion.GRAVITY_W)
    np.testing.assert_allclose(imu.accel_m_s2[at], f_ref, atol=2e-2)
    assert np.abs(np.linalg.norm(imu.accel_m_s2, axis=1) - 9.81).max() < 9.81  # gravity is in it
    # at rest (stripes: static camera) the accelerometer reads 9.81 m/s^2 upwards (-y_c)
    still = simulate(SimulatorOptions(scene="stripes", width=16, height=8, duration_s=0.01,
                                      gyro_noise_density=0.0, accel_noise_density=0.0))
    up = np.broadcast_to([0.0, -9.81, 0.0], (len(still.imu), 3))
    np.testing.assert_allclose(still.imu.accel_m_s2, up, atol=1e-12)
    np.testing.assert_allclose(still.imu.gyro_rad_s, 0.0, atol=1e-15)


def test_imu_noise_and_bias():
    opt = SimulatorOptions(scene="stripes", width=8, height=4, duration_s=1.0,
                           gyro_bias_rad_s=(0.01, -0.02, 0.03), accel_bias_m_s2=(0.1, 0.0, -0.1),
                           gyro_noise_density=1e-3, accel_noise_density=1e-2)
    imu = simulate(opt).imu
    n = len(imu)
    sigma_g = opt.gyro_noise_density * math.sqrt(opt.imu_rate_hz)   # per-sample std, rad/s
    sigma_a = opt.accel_noise_density * math.sqrt(opt.imu_rate_hz)  # m/s^2
    np.testing.assert_allclose(imu.gyro_rad_s.mean(0), opt.gyro_bias_rad_s, atol=5 * sigma_g / math.sqrt(n))
    np.testing.assert_allclose(imu.gyro_rad_s.std(0), sigma_g, rtol=0.1)
    np.testing.assert_allclose(imu.accel_m_s2.mean(0) - [0.0, -9.81, 0.0], opt.accel_bias_m_s2,
                               atol=5 * sigma_a / math.sqrt(n))
    np.testing.assert_allclose(imu.accel_m_s2.std(0), sigma_a, rtol=0.1)


def test_result_does_not_depend_on_buffer_or_chunk_sizes(monkeypatch, sim_6dof):
    monkeypatch.setattr(simulator, "_INITIAL_EVENT_CAPACITY", 8)
    monkeypatch.setattr(sim_render, "_GT_CHUNK", 97)
    res = simulate(sim_6dof.options)
    assert res.events.equals(sim_6dof.events)
    np.testing.assert_array_equal(res.flow_px_s, sim_6dof.flow_px_s)
    np.testing.assert_array_equal(res.normal_flow_px_s, sim_6dof.normal_flow_px_s)


def test_a_longer_run_extends_a_shorter_one():
    short = simulate(small(duration_s=0.05, noise_rate_hz=0.0))
    long = simulate(small(duration_s=0.1, noise_rate_hz=0.0))
    # identical up to the last sample before the short run's final (shortened) interval
    cut = short.options.t0_us + int(short.sample_times_s[-2] * 1e6)
    a, b = short.events[short.events.t < cut], long.events[long.events.t < cut]
    assert len(a) > 100 and a.equals(b)


def test_ray_missing_the_plane_is_a_config_error():
    with pytest.raises(ConfigError, match="does not meet the plane"):
        simulate(SimulatorOptions(width=48, height=36, fx=3.0, fy=3.0, motion="rotation", duration_s=1.0))


def test_write_and_reread(tmp_path, sim_6dof):
    from pcaflow.datasets import open_sequence

    out = tmp_path / "seq"
    fractions = []
    res = simulator.run_simulation(out, scene="stripes", duration_s=0.02, seed=1, width=40, height=20,
                                   progress=fractions.append)
    assert fractions[-1] == 1.0 and np.all(np.diff(fractions) >= 0)
    assert {"events.txt", "calib.txt", "groundtruth.txt", "imu.txt", "groundtruth_flow.npz",
            "simulation.toml"} <= {p.name for p in out.iterdir()}
    assert not [p for p in out.iterdir() if p.name.endswith(".part")]
    simulator.write_simulation(out, sim_6dof)  # overwrite in place with another sequence
    seq = open_sequence(out, width=sim_6dof.options.width, height=sim_6dof.options.height)
    assert seq.events.read().equals(sim_6dof.events)
    cam = seq.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (
        sim_6dof.camera.fx, sim_6dof.camera.fy, sim_6dof.camera.cx, sim_6dof.camera.cy)
    assert not any(cam.dist_coeffs)  # ECD calib.txt stores "none" as zero radtan coefficients
    np.testing.assert_array_equal(seq.groundtruth.t_us, sim_6dof.groundtruth.t_us)
    np.testing.assert_array_equal(seq.groundtruth.p_w_b, sim_6dof.groundtruth.p_w_b)
    np.testing.assert_array_equal(seq.groundtruth.quat_xyzw, sim_6dof.groundtruth.quat_xyzw)
    np.testing.assert_array_equal(seq.imu.gyro_rad_s, sim_6dof.imu.gyro_rad_s)
    np.testing.assert_array_equal(seq.imu.accel_m_s2, sim_6dof.imu.accel_m_s2)
    gt = simulator.read_groundtruth_flow(out)
    np.testing.assert_array_equal(gt["t_us"], sim_6dof.events.t)
    np.testing.assert_array_equal(gt["flow_px_s"], sim_6dof.flow_px_s)
    np.testing.assert_array_equal(gt["lifetime_s"], sim_6dof.lifetime_s)
    np.testing.assert_array_equal(gt["is_noise"], sim_6dof.is_noise)
    assert simulator.load_options(out / "simulation.toml") == sim_6dof.options
    assert res.options.scene == "stripes"


def test_write_into_a_file_path_is_an_error(tmp_path, sim_stripes):
    (tmp_path / "taken").write_text("x")
    with pytest.raises(ConfigError, match="not a directory"):
        simulator.write_simulation(tmp_path / "taken", sim_stripes)


def test_bad_groundtruth_flow_file(tmp_path):
    from pcaflow.errors import EventFileError

    p = tmp_path / "groundtruth_flow.npz"
    np.savez(p, t_us=np.zeros(3, np.int64))
    with pytest.raises(EventFileError, match="missing array 'x'"):
        simulator.read_groundtruth_flow(p)
    p.write_bytes(b"not a zip")
    with pytest.raises(EventFileError, match="groundtruth_flow.npz"):
        simulator.read_groundtruth_flow(tmp_path)
