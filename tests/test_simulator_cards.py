"""Tests of the cards scene (textured rectangles floating at different depths in front of the
plane) against a per-pixel numpy ray caster and finite differences of projected 3-D points,
and of the per-event distance to occlusion boundaries, against boundaries known analytically."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from naive_simulator import (ECD_K, RADTAN, SMALL, edge_made, edge_normal_flow, lens_project,
                             pick_events as _pick, pose_P, render_scene, scene_hit,
                             scene_of as _scene_of)
from pcaflow.calib import CameraModel
from pcaflow.datasets.sim import motion as sim_motion
from pcaflow.datasets.sim import render as sim_render
from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.datasets.sim import simulator
from pcaflow.datasets.sim import surfaces
from pcaflow.datasets.sim.simulator import SimulatorOptions, simulate
from pcaflow.errors import ConfigError


@pytest.fixture(scope="module", params=["pinhole", "radtan"])
def sim_cards(request):
    lens = RADTAN if request.param == "radtan" else {}
    return simulate(SimulatorOptions(**SMALL, scene="cards", motion="6dof", seed=2,
                                     noise_rate_hz=2.0, **lens))


# -- the scene -------------------------------------------------------------------------------
def test_cards_float_in_layers_and_are_described():
    scene = surfaces.cards_scene(np.random.default_rng(0), np.random.default_rng(1), 2.0, 5)
    assert len(scene.cards) == 5 and len(scene.rectangles) == 6 and scene.kind == "cards"
    info = scene.info()
    assert info["surface_name"] == ["background"] + ["card"] * 5
    z = [np.array(c)[:, 2] for c in info["surface_corners_m"][1:]]
    # every card in front of the plane, in its own depth layer: no two intersect
    assert all(np.all(zc < 0) for zc in z)
    spans = sorted((zc.min(), zc.max()) for zc in z)
    assert all(a[1] < b[0] for a, b in zip(spans, spans[1:]))
    heights = [-c[2] for c in info["card_centre_m"]]
    np.testing.assert_allclose(heights, np.linspace(0.9, 0.2, 5))
    assert max(info["card_tilt_rad"]) <= math.radians(surfaces.MAX_CARD_TILT_DEG)
    assert max(info["card_tilt_rad"]) > math.radians(3)        # some are tilted
    for k, card in enumerate(scene.cards):
        rect = scene.rectangles[1 + k]
        np.testing.assert_allclose(np.dot(rect.normal, [0, 0, -1]), math.cos(card.tilt_rad))
        np.testing.assert_allclose(rect.corners_m().mean(0), card.centre_m, atol=1e-12)
        assert rect.texture == 1 and scene.textures[1].name == "natural"
    with pytest.raises(ConfigError, match="card count 9"):
        surfaces.cards_scene(np.random.default_rng(0), np.random.default_rng(1), 2.0, 9)


def test_render_kernel_matches_the_naive_ray_caster():
    scene = surfaces.cards_scene(np.random.default_rng(3), np.random.default_rng(4), 2.0, 6)
    motion = sim_motion.preset_motion("6dof", np.random.default_rng(5))
    cam = CameraModel(24, 18, 10.0, 10.0, 11.5, 8.5)
    rays = cam.undistortion_lut()
    ren = sim_render.SceneRenderer(motion, scene, cam)
    L = np.empty((18, 24))
    ren.render(0.3, L)
    L_ref, ids = render_scene(motion, scene, 0.3, rays)
    assert len(np.unique(ids)) >= 4
    np.testing.assert_allclose(L, L_ref, atol=1e-9)
    _, surface = ren.depth_along_rays(0.3, rays[..., 0].ravel(), rays[..., 1].ravel())
    np.testing.assert_array_equal(surface, ids.ravel())


# -- per-event ground truth ------------------------------------------------------------------
def test_surface_depth_and_occlusion_are_what_the_pixel_sees(sim_cards):
    """The event's surface and depth are the nearest hit of the naive caster; every other card
    its ray meets lies behind it (occlusion), and so does the plane."""
    res, scene = sim_cards, _scene_of(sim_cards)
    counts = np.bincount(res.surface, minlength=len(scene.rectangles))
    assert len(counts) == len(scene.rectangles) and counts[0] > 0
    assert np.count_nonzero(counts[1:]) >= 3
    lut = res.camera.undistortion_lut()
    occluded = 0
    on_cards = np.flatnonzero(res.surface > 0)
    for i in np.concatenate([_pick(len(res.events), 150, seed=1),
                             on_cards[_pick(len(on_cards), 250, seed=2)]]):
        t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
        R, c = pose_P(res.motion, t)
        ray = lut[res.events.y[i], res.events.x[i]]
        k, s, _ = scene_hit(scene, R, c, ray)
        assert res.surface[i] == k and res.depth_m[i] == pytest.approx(s, rel=1e-10)
        d = R @ np.array([ray[0], ray[1], 1.0])
        for j, rect in enumerate(scene.rectangles):   # every surface this ray passes through
            sj = np.dot(rect.normal, rect.origin_m - c) / np.dot(rect.normal, d)
            p = c + sj * d
            a, b = np.dot(rect.axis_a, p - rect.origin_m), np.dot(rect.axis_b, p - rect.origin_m)
            a0, a1, b0, b1 = rect.bounds_m
            if j != k and sj > 0 and a0 <= a <= a1 and b0 <= b <= b1:
                assert sj > res.depth_m[i]
                occluded += j > 0
    assert occluded > 10      # cards in front of cards were seen


def test_flow_is_the_displacement_of_the_seen_3d_point(sim_cards):
    res, scene = sim_cards, _scene_of(sim_cards)
    lut = res.camera.undistortion_lut()
    h, on_cards = 1e-5, 0
    for i in _pick(len(res.events), 300, seed=2):
        if not res.is_noise[i] and edge_made(res, scene, i):
            continue        # the flow of the card's edge (the next test)
        t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
        k, _, p = scene_hit(scene, *pose_P(res.motion, t), lut[res.events.y[i], res.events.x[i]])
        on_cards += k > 0
        before = lens_project(*pose_P(res.motion, t - h), p, res.camera)
        after = lens_project(*pose_P(res.motion, t + h), p, res.camera)
        np.testing.assert_allclose(res.flow_px_s[i], (after - before) / (2 * h), rtol=1e-5, atol=1e-4)
    assert on_cards > 30


def test_a_card_edge_swept_across_the_pixel_gives_its_normal_flow(sim_cards):
    """Events made by a card's outline sweeping their pixel (another surface seen at the
    render samples before and after): the normal flow is the outline's motion across itself
    (OpenCV projections of the card's edge at nearby times), the card's motion, not the
    texture's of whichever surface the pixel sees at the event."""
    res, scene = sim_cards, _scene_of(sim_cards)
    sig = np.flatnonzero(~res.is_noise)
    checked = 0
    for i in sig[_pick(len(sig), 6000, seed=5)]:
        seen = edge_made(res, scene, i)
        if seen is None:
            continue
        expected, dist = edge_normal_flow(res, scene, i, seen)
        got = res.normal_flow_px_s[i]
        assert dist <= 0.5 and np.hypot(*(got - expected)) < 0.01 * np.hypot(*expected), (
            i, seen, got, expected, dist)
        checked += 1
    assert checked > 40


@pytest.mark.parametrize("motion", sim_motion.MOTIONS)
def test_every_motion_preset_renders_cards_within_the_sample_bound(motion):
    res = simulate(SimulatorOptions(**{**SMALL, "duration_s": 0.05}, scene="cards", motion=motion,
                                    noise_rate_hz=0.0, seed=4))
    assert len(res.events) > 200 and np.count_nonzero(np.bincount(res.surface)[1:]) >= 2
    assert np.all(res.sample_max_displacement_px <= res.options.max_px_per_sample)
    assert np.all(np.isfinite(res.flow_px_s)) and np.all(res.depth_m > 0)


def test_cards_must_stay_in_front_of_the_camera_and_face_it():
    motion = sim_motion.preset_motion("forward", np.random.default_rng(0))
    tex = sim_scene.checkerboard_texture()
    near = surfaces.Card((0.0, 0.0, -1.3), (0.3, 0.3), 0.0, 0.0, 0.0)   # 0.35 m from the camera
    scene = surfaces.SurfaceScene((surfaces.plane_scene(tex).rectangles[0], near.rectangle(0, (0, 0))),
                                  (tex,), (), "cards", (near,))
    with pytest.raises(ConfigError, match="highest card .* in front of every face"):
        surfaces.check_clearance(scene, motion)
    steep = surfaces.Card((1.5, 0.0, -0.3), (0.3, 0.3), 0.0, math.radians(85), -math.pi / 2)
    scene = surfaces.SurfaceScene((surfaces.plane_scene(tex).rectangles[0], steep.rectangle(0, (0, 0))),
                                  (tex,), (), "cards", (steep,))
    with pytest.raises(ConfigError, match="card 0 .* seen from behind"):
        surfaces.check_clearance(scene, motion)
    # the built-in layouts clear every preset at any depth
    for m in sim_motion.MOTIONS:
        for depth in (0.5, 2.0, 7.0):
            for count in (1, 4, surfaces.MAX_CARDS):
                surfaces.check_clearance(
                    surfaces.cards_scene(np.random.default_rng(count), np.random.default_rng(0),
                                         depth, count),
                    sim_motion.preset_motion(m, np.random.default_rng(0), depth))
    with pytest.raises(ConfigError, match="card_count"):
        SimulatorOptions(scene="cards", card_count=9)


# -- occlusion boundaries --------------------------------------------------------------------
def _translating(depth=2.0, amp=0.1):
    """A camera translating along x_P: c_x(t) = amp sin(2 pi t), no rotation (R_P_c = I)."""
    z = np.zeros((3, 1))
    return sim_motion.CameraMotion(depth, np.array([[amp], [0.0], [0.0]]),
                                   np.array([[1.0], [0.0], [0.0]]), z.copy(), z.copy(), z.copy(),
                                   z.copy())


def _one_card_scene(x0=-0.3, x1=0.25, y0=-0.2, y1=0.3, height=0.5):
    tex = sim_scene.checkerboard_texture()
    card = surfaces.Card(((x0 + x1) / 2, (y0 + y1) / 2, -height), ((x1 - x0) / 2, (y1 - y0) / 2),
                         0.0, 0.0, 0.0)
    return surfaces.SurfaceScene((surfaces.plane_scene(tex).rectangles[0], card.rectangle(0, (0, 0))),
                                 (tex,), (), "cards", (card,))


def test_edge_distance_of_a_fronto_parallel_card_is_its_projected_outline():
    """The card's edges project to the image lines u = fx (x0 - c_x(t)) / Z + cx (Z = D - h),
    likewise for x1, y0, y1: the distance of a pixel whose nearest boundary point is on an edge
    (not near a corner) is its distance to that line, within the 12 directions' 1 / cos(15 deg)
    and the bisection's resolution."""
    cam = CameraModel(120, 90, 100.0, 100.0, 59.5, 44.5)
    motion, scene = _translating(), _one_card_scene()
    ren = sim_render.SceneRenderer(motion, scene, cam)
    Z = 2.0 - 0.5
    X, Y = np.meshgrid(np.arange(120), np.arange(90))
    x, y = X.ravel(), Y.ravel()
    for t in (0.0, 0.25):             # the boundary moves with the camera: c_x = 0, 0.1 m
        cx_t = 0.1 * math.sin(2 * math.pi * t)
        u0, u1 = 100 * (-0.3 - cx_t) / Z + 59.5, 100 * (0.25 - cx_t) / Z + 59.5
        v0, v1 = 100 * -0.2 / Z + 44.5, 100 * 0.3 / Z + 44.5
        got = ren.edge_distance_px(x, y, np.full(len(x), t))
        # exact distance to the outline (a rectangle in the image)
        dx = np.maximum(np.maximum(u0 - x, x - u1), 0.0)
        dy = np.maximum(np.maximum(v0 - y, y - v1), 0.0)
        inside = (dx == 0) & (dy == 0)
        true = np.where(inside, np.minimum.reduce([x - u0, u1 - x, y - v0, v1 - y]),
                        np.hypot(dx, dy))
        corners = np.min([np.hypot(x - cu, y - cv) for cu in (u0, u1) for cv in (v0, v1)], axis=0)
        near = true <= 3.0
        assert near.sum() > 300 and np.all(np.isinf(got[true > 3.0 + 0.01]))
        sel = near & (corners > true + 3.0)    # the nearest boundary is an edge, no corner in reach
        assert sel.sum() > 200
        tol = 0.75 / 2 ** 10 + 1e-9
        assert np.all(got[sel] >= true[sel] - tol)
        assert np.all(got[sel] <= true[sel] / math.cos(math.pi / 12) + tol)
        # a straight edge along a direction of the search is found exactly
        rows = sel & (np.abs(Y - 60).ravel() < 1) & (x < 40)
        np.testing.assert_allclose(got[rows], true[rows], atol=tol)
        assert np.mean(got <= simulator.NEAR_EDGE_PX) == pytest.approx(
            np.mean(true <= simulator.NEAR_EDGE_PX), abs=0.01)


def test_a_crease_is_not_an_occlusion_boundary():
    """Two faces meeting at an edge (a fronto-parallel face and one sloping back toward the
    plane from it): depth is continuous across the fold, so pixels near it, away from the
    outer outline, are far from any boundary, although they see two surface ids."""
    tex = sim_scene.checkerboard_texture()
    plane = surfaces.plane_scene(tex).rectangles[0]
    flat = surfaces.Rectangle(np.array([-0.4, -0.4, -0.5]), np.array([1.0, 0, 0]),
                              np.array([0, 1.0, 0]), np.array([0, 0, -1.0]), (0.0, 0.4, 0.0, 0.8), 0)
    slope_a = np.array([0.4, 0.0, 0.3]) / 0.5          # from the fold (x = 0, z = -0.5) down to z = -0.2
    normal = np.cross(slope_a, [0, 1.0, 0])
    normal = normal if normal[2] < 0 else -normal
    slope = surfaces.Rectangle(np.array([0.0, -0.4, -0.5]), slope_a, np.array([0, 1.0, 0]),
                               normal, (0.0, 0.5, 0.0, 0.8), 0)
    scene = surfaces.SurfaceScene((plane, flat, slope), (tex,), (), "cards")
    cam = CameraModel(120, 90, 100.0, 100.0, 59.5, 44.5)
    ren = sim_render.SceneRenderer(sim_motion.static_motion(2.0), scene, cam)
    fold_u = 59.5                                       # x = 0 at Z = 1.5
    x = np.arange(50, 70)
    y = np.full(len(x), 45)
    got = ren.edge_distance_px(x, y, np.zeros(len(x)))
    depth, ids = ren.depth_along_rays(0.0, (x - 59.5) / 100.0, np.zeros(len(x)))
    assert set(ids) == {1, 2} and np.all(np.abs(x - fold_u) < 10)
    assert np.all(np.isinf(got))
    # the slope's far edge (x = 0.4 m at Z = 1.8, the plane at 2.0 behind it) is a boundary
    far_u = 100 * 0.4 / 1.8 + 59.5
    xs = np.arange(int(far_u) - 2, int(far_u) + 3)
    got = ren.edge_distance_px(xs, np.full(len(xs), 45), np.zeros(len(xs)))
    np.testing.assert_allclose(got, np.abs(xs - far_u), atol=1e-3)


def test_events_carry_the_edge_distance(sim_cards, tmp_path):
    res = sim_cards
    assert res.edge_distance_px.dtype == np.float32 and res.near_edge.dtype == bool
    np.testing.assert_array_equal(res.near_edge, res.edge_distance_px <= simulator.NEAR_EDGE_PX)
    assert 0.02 < res.near_edge.mean() < 0.8
    # events that see a different surface from a neighbouring pixel's are near a boundary
    ren, _, _ = simulator._scene(res.options, simulator._rngs(res.options.seed))
    t = (res.events.t - res.options.t0_us) * 1e-6
    np.testing.assert_array_equal(ren.edge_distance_px(res.events.x, res.events.y, t),
                                  res.edge_distance_px)
    plane = simulate(SimulatorOptions(**SMALL, scene="checkerboard", seed=1))
    assert np.all(np.isinf(plane.edge_distance_px)) and not plane.near_edge.any()
    out = simulator.write_simulation(tmp_path / "seq", res)
    gt = simulator.read_groundtruth_flow(out)
    np.testing.assert_array_equal(gt["edge_distance_px"], res.edge_distance_px)
    np.testing.assert_array_equal(gt["near_edge"], res.near_edge)
    # a file written before the arrays existed is still read
    with np.load(out / "groundtruth_flow.npz") as z:
        old = {k: z[k] for k in z.files if k not in ("edge_distance_px", "near_edge")}
    np.savez(tmp_path / "old.npz", **old)
    assert "near_edge" not in simulator.read_groundtruth_flow(tmp_path / "old.npz")


def test_written_cards_sequence(tmp_path):
    out = tmp_path / "cards"
    proc = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(out),
                           "--scene", "cards", "--card-count", "3", "--width", "48", "--height",
                           "36", "--duration", "0.03", "--seed", "3", "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    gt = simulator.read_groundtruth_flow(out)
    assert gt["surface"].max() > 0 and gt["near_edge"].any()
    assert simulator.load_options(out / "simulation.toml").card_count == 3
    info = simulator.load_scene_info(out / "simulation.toml")
    assert info["kind"] == "cards" and info["surface_count"] == 4
    assert len(info["card_centre_m"]) == 3 == len(info["card_tilt_rad"])


def test_boxes_events_beside_a_silhouette_are_near_an_edge():
    """Boxes scene, checked by a naive scan: along the four axis directions from an event's
    pixel, rays every 1/40 px up to 1 px away; where consecutive ones see depths more than 10 %
    apart there is a boundary (twice the renderer's 5 % within +-0.1 px: margin for the faces'
    own slope), so the event's distance is at most 1 px; where no direction of 12 finds one
    within 3 px, none of the four does."""
    res = simulate(SimulatorOptions(**{**SMALL, "duration_s": 0.05}, scene="boxes", seed=2))
    ren, _, _ = simulator._scene(res.options, simulator._rngs(res.options.seed))
    opt, found, r = res.options, 0, np.linspace(0.0, 1.0, 41)
    for i in _pick(len(res.events), 400, seed=5):
        t = (int(res.events.t[i]) - opt.t0_us) * 1e-6
        x, y = float(res.events.x[i]), float(res.events.y[i])
        boundary = False
        for ux, uy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            depth, ids = ren.depth_along_rays(t, (x + r * ux - opt.cx) / opt.fx,
                                              (y + r * uy - opt.cy) / opt.fy)
            boundary |= bool(np.any(np.abs(np.diff(depth)) > 0.10 * depth[:-1]))
        if boundary:
            assert res.edge_distance_px[i] <= 1.0 + 1e-3
            found += 1
        if np.isinf(res.edge_distance_px[i]):
            assert not boundary
    assert found > 10
    assert 0.02 < res.near_edge.mean() < 0.6
