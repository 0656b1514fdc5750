"""Tests of the boxes scene: depth and occlusion, checked against a per-pixel numpy ray caster
and finite differences of projected 3-D points."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from naive_simulator import (ECD_K, RADTAN, SMALL, edge_made, edge_normal_flow,
                             pick_events as _pick, scene_of as _scene_of, lens_project, pose_P,
                             render_scene, scene_hit, scene_max_displacement, scene_value)
from pcaflow.calib import CameraModel
from pcaflow.datasets.sim import motion as sim_motion
from pcaflow.datasets.sim import render as sim_render
from pcaflow.datasets.sim import simulator
from pcaflow.datasets.sim import surfaces
from pcaflow.datasets.sim.simulator import SimulatorOptions, preset_options, simulate
from pcaflow.errors import ConfigError


@pytest.fixture(scope="module", params=["pinhole", "radtan"])
def sim_boxes(request):
    lens = RADTAN if request.param == "radtan" else {}
    return simulate(SimulatorOptions(**SMALL, scene="boxes", motion="6dof", seed=2,
                                     noise_rate_hz=2.0, **lens))


def _seen(res, scene, i):
    """(surface id, depth, 3-D point, pose, t) the naive ray caster finds for event ``i``."""
    t = (int(res.events.t[i]) - res.options.t0_us) * 1e-6
    ray = res.camera.undistortion_lut()[res.events.y[i], res.events.x[i]]
    R, c = pose_P(res.motion, t)
    k, s, p = scene_hit(scene, R, c, ray)
    return k, s, p, (R, c), t


# -- the scene -------------------------------------------------------------------------------
def test_boxes_stand_on_the_plane_and_are_described():
    scene = surfaces.boxes_scene(np.random.default_rng(0), np.random.default_rng(1), 2.0, 5, 0.35)
    assert len(scene.boxes) == 5 and len(scene.rectangles) == 1 + 5 * len(surfaces.BOX_FACES)
    heights = np.array([b.height_m for b in scene.boxes])
    assert np.all((heights >= 0.35) & (heights <= 0.7))   # 17.5-35 % of the 2 m depth
    info = scene.info()
    assert info["surface_corners_m"][0] == [] and info["surface_name"][0] == "background"
    for k, box in enumerate(scene.boxes):
        faces = range(1 + 5 * k, 1 + 5 * (k + 1))
        assert [info["surface_name"][f] for f in faces] == list(surfaces.BOX_FACES)
        top = np.array(info["surface_corners_m"][faces[0]])
        np.testing.assert_allclose(top[:, 2], -box.height_m)       # toward the camera
        np.testing.assert_allclose(top[:, :2].mean(0), box.centre_m, atol=1e-12)
        for f in faces[1:]:
            side = np.array(info["surface_corners_m"][f])
            np.testing.assert_allclose(np.sort(side[:, 2]), [-box.height_m] * 2 + [0.0] * 2,
                                       atol=1e-12)
            # outward normals: from the box centre to the face
            centre = np.array([*box.centre_m, -box.height_m / 2])
            assert np.dot(info["surface_normal"][f], side.mean(0) - centre) > 0
    # footprints do not overlap
    for i, a in enumerate(scene.boxes):
        for b in scene.boxes[i + 1:]:
            assert math.dist(a.centre_m, b.centre_m) > a.radius_m + b.radius_m


def test_render_kernel_matches_the_naive_ray_caster():
    scene = surfaces.boxes_scene(np.random.default_rng(3), np.random.default_rng(4))
    motion = sim_motion.preset_motion("6dof", np.random.default_rng(5))
    cam = CameraModel(24, 18, 10.0, 10.0, 11.5, 8.5)   # 2.4 x 1.8 m of the plane at 2 m
    rays = cam.undistortion_lut()
    ren = sim_render.SceneRenderer(motion, scene, cam, grid_step=1)
    L = np.empty((18, 24))
    assert ren.render(0.3, L) == 0.0
    ren.commit()
    L_ref, ids = render_scene(motion, scene, 0.3, rays)
    assert len(np.unique(ids)) >= 6 and np.mean(ids > 0) > 0.1   # boxes seen, several faces
    np.testing.assert_allclose(L, L_ref, atol=1e-9)
    depth, surface = ren.depth_along_rays(0.3, rays[..., 0].ravel(), rays[..., 1].ravel())
    np.testing.assert_array_equal(surface, ids.ravel())
    disp = ren.render(0.33, L)
    np.testing.assert_allclose(L, render_scene(motion, scene, 0.33, rays)[0], atol=1e-9)
    assert disp == pytest.approx(scene_max_displacement(motion, scene, cam, 0.3, 0.33, rays),
                                 rel=1e-6)


# -- per-event ground truth ------------------------------------------------------------------
def test_surface_and_depth_are_those_the_pixel_sees(sim_boxes):
    res, scene = sim_boxes, _scene_of(sim_boxes)
    counts = np.bincount(res.surface, minlength=len(scene.rectangles))
    assert len(counts) == len(scene.rectangles)                    # ids within the scene
    assert counts[0] > 0 and np.count_nonzero(counts[1:]) >= 5     # background and box faces
    for i in _pick(len(res.events), 300, seed=1):
        k, s, p, _, _ = _seen(res, scene, i)
        assert res.surface[i] == k
        assert res.depth_m[i] == pytest.approx(s, rel=1e-10)
        if k == 0:   # the background point lies outside every box footprint
            for box in scene.boxes:
                assert math.dist(p[:2], box.centre_m) >= min(box.half_size_m) - 1e-9


def test_a_box_top_is_nearer_than_the_plane_behind_it(sim_boxes):
    """Occlusion: a pixel that sees a box top has the depth of the top plane z_P = -h along its
    ray, (-h - c_z) / d_z, shorter than the plane's -c_z / d_z by h / d_z."""
    res, scene = sim_boxes, _scene_of(sim_boxes)
    tops = {1 + 5 * k: b.height_m for k, b in enumerate(scene.boxes)}
    idx = np.flatnonzero(np.isin(res.surface, list(tops)))
    assert len(idx) > 100
    t = (res.events.t[idx] - res.options.t0_us) * 1e-6
    R, c, _, _ = res.motion.state(t)
    ray = res.camera.undistortion_lut()[res.events.y[idx], res.events.x[idx]]
    d = np.einsum("nij,nj->ni", R, np.column_stack([ray, np.ones(len(idx))]))
    h = np.array([tops[k] for k in res.surface[idx]])
    np.testing.assert_allclose(res.depth_m[idx], (-h - c[:, 2]) / d[:, 2], rtol=1e-10)
    plane = -c[:, 2] / d[:, 2]
    np.testing.assert_allclose(plane - res.depth_m[idx], h / d[:, 2], rtol=1e-8)
    assert np.all(res.depth_m[idx] < 0.85 * plane)     # heights of 17.5-35 % of the depth


def test_flow_is_the_displacement_of_the_seen_3d_point(sim_boxes):
    res, scene = sim_boxes, _scene_of(sim_boxes)
    h = 1e-5
    faces = 0
    for i in _pick(len(res.events), 300, seed=2):
        if not res.is_noise[i] and edge_made(res, scene, i):
            continue        # the flow of the edge's owner (the next test)
        k, _, p, _, t = _seen(res, scene, i)
        faces += k > 0
        before = lens_project(*pose_P(res.motion, t - h), p, res.camera)
        after = lens_project(*pose_P(res.motion, t + h), p, res.camera)
        np.testing.assert_allclose(res.flow_px_s[i], (after - before) / (2 * h), rtol=1e-5, atol=1e-4)
    assert faces > 30


def test_normal_flow_from_the_rendered_gradient_of_the_seen_face(sim_boxes):
    """The gradient is the seen surface's: finite differences of the naive rendering, away
    from occlusion boundaries (where the image is a step, not the texture's slope)."""
    res, scene = sim_boxes, _scene_of(sim_boxes)
    if res.camera.distortion != "none":
        pytest.skip("pixel-space differences need the pinhole's rays at sub-pixel positions")
    opt = res.options
    sig = np.flatnonzero(~res.is_noise & (res.surface > 0))
    checked = 0
    e = 1e-6
    for i in sig[_pick(len(sig), 300, seed=3)]:
        t = (int(res.events.t[i]) - opt.t0_us) * 1e-6
        R, c = pose_P(res.motion, t)

        def L(x, y):
            k, _, p = scene_hit(scene, R, c, ((x - opt.cx) / opt.fx, (y - opt.cy) / opt.fy))
            return k, scene_value(scene, k, p)

        x, y = float(res.events.x[i]), float(res.events.y[i])
        around = [L(x + e, y), L(x - e, y), L(x, y + e), L(x, y - e)]
        if len({k for k, _ in around} | {int(res.surface[i])}) > 1 or edge_made(res, scene, i):
            continue
        g = np.array([around[0][1] - around[1][1], around[2][1] - around[3][1]]) / (2 * e)
        if np.hypot(*g) < 1e-3:
            continue
        u = res.flow_px_s[i]
        np.testing.assert_allclose(res.normal_flow_px_s[i], (g @ u) / (g @ g) * g, rtol=1e-3,
                                   atol=1e-3 * np.hypot(*u))
        checked += 1
    assert checked > 100


def test_an_edge_swept_across_the_pixel_gives_the_edge_normal_flow(sim_boxes):
    """An event whose pixel sees another surface at the render samples around it was made by
    the edge between the two (an occlusion boundary or a crease) sweeping the pixel: its normal
    flow is that edge's motion across itself, from OpenCV projections of the edge's 3-D points
    at nearby times, not the texture's normal flow of the surface seen."""
    res, scene = sim_boxes, _scene_of(sim_boxes)
    sig = np.flatnonzero(~res.is_noise)
    checked = near = 0
    for i in sig[_pick(len(sig), 6000, seed=4)]:
        seen = edge_made(res, scene, i)
        if seen is None:
            continue
        expected, dist = edge_normal_flow(res, scene, i, seen)
        near += dist <= 0.5          # the edge is at the pixel (within a sample's motion)
        got = res.normal_flow_px_s[i]
        err = np.hypot(*(got - expected)) / np.hypot(*expected)
        checked += 1
        assert err < 0.01, (i, seen, got, expected, dist)
    assert checked > 40 and near == checked


def test_plane_scenes_see_surface_zero():
    res = simulate(SimulatorOptions(**SMALL, scene="natural", motion="rotation", seed=1))
    assert res.surface.dtype == np.int16 and np.all(res.surface == 0)
    stripes = simulate(SimulatorOptions(scene="stripes", width=16, height=8, duration_s=0.01))
    assert np.all(stripes.surface == 0)


# -- the whole simulation --------------------------------------------------------------------
@pytest.mark.parametrize("motion", sim_motion.MOTIONS)
def test_every_motion_preset_renders_boxes_within_the_sample_bound(motion):
    res = simulate(SimulatorOptions(**{**SMALL, "duration_s": 0.05}, scene="boxes", motion=motion,
                                    noise_rate_hz=0.0, seed=4))
    assert len(res.events) > 200 and np.count_nonzero(np.bincount(res.surface)[1:]) >= 2
    assert np.all(res.sample_max_displacement_px <= res.options.max_px_per_sample)
    assert np.all(np.isfinite(res.flow_px_s)) and np.all(res.depth_m > 0)


def test_the_camera_must_stay_in_front_of_every_box():
    with pytest.raises(ConfigError, match="in front of every face.*box_height_fraction"):
        simulate(SimulatorOptions(**SMALL, scene="boxes", motion="forward", box_height_fraction=0.7))
    # the same boxes clear the slower-approaching 6dof motion (z amplitude 0.24 m, not 0.35 m)
    simulate(SimulatorOptions(width=16, height=12, duration_s=0.01, scene="boxes", motion="6dof",
                              box_height_fraction=0.5))
    for bad in (dict(box_count=13), dict(box_count=-1), dict(box_height_fraction=1.0),
                dict(box_height_fraction=0.0)):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            SimulatorOptions(scene="boxes", **bad)
    # the built-in heights keep 0.25 x the depth of clearance on every preset, at any depth
    for motion in sim_motion.MOTIONS:
        for depth in (0.5, 2.0, 7.0):
            m = sim_motion.preset_motion(motion, np.random.default_rng(0), depth)
            scene = surfaces.boxes_scene(np.random.default_rng(0), np.random.default_rng(0), depth,
                                         surfaces.MAX_BOXES, 0.35)
            surfaces.check_clearance(scene, m)


def test_boxes_do_not_depend_on_buffer_or_chunk_sizes(monkeypatch):
    opt = SimulatorOptions(**SMALL, scene="boxes", motion="translation", seed=6)
    res = simulate(opt)
    monkeypatch.setattr(simulator, "_INITIAL_EVENT_CAPACITY", 8)
    monkeypatch.setattr(sim_render, "_GT_CHUNK", 97)
    again = simulate(opt)
    assert again.events.equals(res.events)
    for name in ("flow_px_s", "normal_flow_px_s", "depth_m", "surface"):
        np.testing.assert_array_equal(getattr(again, name), getattr(res, name))
    other = simulate(SimulatorOptions(**SMALL, scene="boxes", motion="translation", seed=7))
    assert not np.array_equal(_scene_of(other).info()["box_centre_m"],
                              _scene_of(res).info()["box_centre_m"])


def test_davis240c_boxes_with_noise():
    res = simulate(preset_options("davis240c", scene="boxes", motion="6dof", duration_s=0.03,
                                  seed=0))
    assert res.camera.distortion == "radtan" and (res.source == 1).sum() + (res.source == 2).sum() > 0
    assert np.count_nonzero(np.bincount(res.surface)[1:]) >= 3
    assert np.all(np.isfinite(res.flow_px_s)) and np.all(res.depth_m > 0)


def test_written_sequence_holds_surfaces_and_the_scene(tmp_path):
    out = tmp_path / "boxes"
    proc = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(out), "--scene", "boxes",
                           "--width", "48", "--height", "36", "--duration", "0.03", "--seed", "3",
                           "--box-count", "4"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    gt = simulator.read_groundtruth_flow(out)
    assert gt["surface"].dtype == np.int16 and gt["surface"].max() > 0
    assert simulator.load_options(out / "simulation.toml").box_count == 4
    info = simulator.load_scene_info(out / "simulation.toml")
    assert info["kind"] == "boxes" and info["surface_count"] == 1 + 4 * 5
    assert len(info["surface_corners_m"]) == info["surface_count"] == len(info["surface_name"])
    assert len(info["box_height_m"]) == 4
    tops = [np.array(info["surface_corners_m"][1 + 5 * k]) for k in range(4)]
    np.testing.assert_allclose([t[:, 2].mean() for t in tops], -np.array(info["box_height_m"]))
    bad = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(tmp_path / "x"),
                          "--scene", "boxes", "--motion", "forward", "--box-height", "0.7",
                          "--width", "16", "--height", "12", "--duration", "0.01"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert "in front of every face" in bad.stderr
