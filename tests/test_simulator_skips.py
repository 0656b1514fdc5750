"""The simulator's sparse rendering: a pixel skips the samples at which it cannot fire.

Whatever is skipped, the events must be exactly those of rendering every pixel at every
sample (the crossings are interpolated between the same rendered values), and the bound a skip
rests on must be a bound: checked here against plain references.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcaflow.calib import CameraModel
from pcaflow.datasets.sim import motion as sim_motion
from pcaflow.datasets.sim import render as sim_render
from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.datasets.sim import simulator as sim
from pcaflow.datasets.sim.simulator import SimulatorOptions, preset_options

from naive_simulator import bilinear_periodic, lens_max_displacement, lens_plane_point, lens_project


class _Collect:
    """Stands in for the signal spill: keeps what :func:`sim._fire_scene` appends."""

    def __init__(self):
        self.parts = []

    def append(self, t, x, y, p, safe_us):
        self.parts.append(tuple(np.array(a) for a in (t, x, y, p)))

    def events(self):
        return tuple(np.concatenate(a) for a in zip(*self.parts))


def _fire(opt, skip, batch_events=1 << 16):
    run = sim._Run(opt, batch_events)
    spill = _Collect()
    times, _, stats = sim._fire_scene(opt, run.renderer, run.c_pos, run.c_neg, run.rngs["leak"],
                                      None, spill, batch_events, skip=skip)
    return spill.events(), times, stats


# a fine texture per pixel (the HD camera's case: skips pay) and the ideal 240x180 camera,
# through lenses, with leak drift, on every plane texture
CASES = {
    "hd-crop checkerboard": preset_options("imx636", duration_s=0.08, width=200, height=120,
                                           cx=100.0, cy=60.0),
    "checkerboard 6dof": SimulatorOptions(scene="checkerboard", motion="6dof", duration_s=0.15),
    "shapes translation": SimulatorOptions(scene="shapes", motion="translation",
                                           duration_s=0.15, fx=400.0, fy=400.0),
    "natural rotation": SimulatorOptions(scene="natural", motion="rotation", duration_s=0.1),
    "davis240c lens": preset_options("davis240c", scene="checkerboard", duration_s=0.12),
    "leak": SimulatorOptions(scene="checkerboard", motion="6dof", duration_s=0.12,
                             leak_rate_hz=5.0, fx=600.0, fy=600.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_skipping_fires_exactly_the_events_of_rendering_everything(name):
    opt = CASES[name]
    dense, t_dense, st_dense = _fire(opt, skip=False)
    sparse, t_sparse, st_sparse = _fire(opt, skip=True)
    np.testing.assert_array_equal(t_dense, t_sparse)
    assert len(dense[0]) > 5000
    for a, b in zip(dense, sparse):
        np.testing.assert_array_equal(a, b)
    assert st_dense["pixels_rendered"] == st_dense["pixel_samples"]
    assert st_sparse["skip_failures"] == 0
    # the skips happened: fewer renders (a fine texture per pixel: far fewer)
    frac = st_sparse["pixels_rendered"] / st_sparse["pixel_samples"]
    assert frac < (0.4 if name.startswith("hd") else 0.95)


@pytest.mark.parametrize("name", ["hd-crop checkerboard", "leak"])
def test_fire_kernel_gives_the_events_of_a_plain_sweep(name):
    """The fire kernel sweeps the image tile by tile (each tile through a call's samples) and
    puts the events back in sweep order: exactly the events, in the same order, of rendering
    every pixel at every sample and firing each interval with the plain events kernel (itself
    checked against the naive reference in test_simulator.py)."""
    from pcaflow.datasets.sim import events as sim_events
    opt = CASES[name]
    (t, x, y, p), times, _ = _fire(opt, skip=False)
    run = sim._Run(opt, 1 << 16)
    ren = run.renderer
    H, W = opt.height, opt.width
    assert H > sim_render.FIRE_TILE_ROWS and W > sim_render.FIRE_TILE_BLOCKS * sim_render.FIRE_BLOCK_PX
    L_prev, L_new = np.empty((H, W)), np.empty((H, W))
    assert ren.render_values(*ren.pose(times[0]), L_prev)
    ref = L_prev.copy()
    drift = np.zeros((H, W))
    if opt.leak_rate_hz > 0:
        drift[:] = opt.leak_rate_hz * opt.contrast_threshold
        ref -= sim_events.leak_reference_offsets(run.rngs["leak"], run.c_pos)
    last_us = np.full((H, W), sim_events.NEVER_US, np.int64)
    buf = sim._EventBuffer(1 << 16)
    for t0, t1 in zip(times[:-1], times[1:]):
        assert ren.render_values(*ren.pose(t1), L_new)
        sim_events.threshold_crossings(L_prev, L_new, drift, t0, t1, ref, run.c_pos, run.c_neg,
                                       last_us, opt.refractory_us, opt.t0_us, buf)
        L_prev, L_new = L_new, L_prev
    assert len(t) > 5000
    for got, want in zip((t, x, y, p), (buf.t, buf.x, buf.y, buf.p)):
        np.testing.assert_array_equal(got, want[:buf.n])


def test_skips_are_kept_across_batches_and_buffer_growth(monkeypatch):
    """Batches of other lengths (skips reach to the end of the next batch) and an event buffer
    that fills mid-sample (the kernel resumes at the pixel) give the same events."""
    opt = CASES["hd-crop checkerboard"]
    ref, _, _ = _fire(opt, skip=True)
    monkeypatch.setattr(sim, "_FIRE_BATCH_SAMPLES", 37)
    monkeypatch.setattr(sim, "_INITIAL_EVENT_CAPACITY", 1000)
    other, _, stats = _fire(opt, skip=True, batch_events=500)
    for a, b in zip(ref, other):
        np.testing.assert_array_equal(a, b)
    assert stats["skip_failures"] == 0


def test_a_wrong_bound_is_caught_by_the_premise_check(monkeypatch):
    """Skips computed with a tenth of the texture motion overrun their reach: the kernel counts
    them (and the run warns) instead of passing silently."""
    monkeypatch.setattr(sim, "_SKIP_SAFETY", 0.1)
    with pytest.warns(RuntimeWarning, match="premise"):
        _, _, stats = _fire(CASES["hd-crop checkerboard"], skip=True)
    assert stats["skip_failures"] > 0


def test_adaptive_skipping_turns_itself_off_where_it_does_not_pay():
    """On the 240x180 checkerboard (coarse texture per pixel) most pixels stay rendered: the
    adaptive policy renders densely, retrying now and then."""
    opt = SimulatorOptions(scene="checkerboard", motion="6dof", duration_s=0.4)
    events, _, stats = _fire(opt, skip=None)
    dense, _, _ = _fire(opt, skip=False)
    for a, b in zip(events, dense):
        np.testing.assert_array_equal(a, b)
    assert stats["pixels_rendered"] > 0.6 * stats["pixel_samples"]
    # skips under way when it turned dense kept their premise
    assert stats["skip_failures"] == 0


def test_boxes_never_skip():
    """Several surfaces: a pixel may change surface, the texture bound does not hold."""
    opt = SimulatorOptions(scene="boxes", motion="6dof", duration_s=0.05)
    _, _, stats = _fire(opt, skip=True)
    assert stats["pixels_rendered"] == stats["pixel_samples"]


# -- the pieces, against references -------------------------------------------------------------
def _naive_pyramid_level(tex, B):
    rows, cols = tex.shape
    nr, nc = -(-rows // B) + 2, -(-cols // B) + 2
    lo, hi = np.empty((nr, nc)), np.empty((nr, nc))
    for jb in range(nr):
        for ib in range(nc):
            r = [((jb - 1) * B + s) % rows for s in range(B + 1)]
            c = [((ib - 1) * B + t) % cols for t in range(B + 1)]
            block = tex[np.ix_(r, c)]
            lo[jb, ib], hi[jb, ib] = block.min(), block.max()
    return lo, hi


def test_range_pyramid_matches_reference():
    tex = np.random.default_rng(0).standard_normal((37, 53)).astype(np.float32)
    lo, hi, index = sim_render.texture_range_pyramid(tex)
    assert list(index[:, 3]) == [2, 4, 8, 16, 32]
    for off, nr, nc, B in index:
        ref_lo, ref_hi = _naive_pyramid_level(tex, B)
        np.testing.assert_array_equal(lo[off:off + nr * nc].reshape(nr, nc), ref_lo)
        np.testing.assert_array_equal(hi[off:off + nr * nc].reshape(nr, nc), ref_hi)


@pytest.mark.parametrize("scene", ["checkerboard", "shapes"])
def test_skip_horizon_is_a_bound_of_the_texture(scene):
    """Wherever the horizon allows a skip, the texture over the reach square (every texel its
    bilinear cells use) stays strictly inside the thresholds."""
    tex = sim_scene.make_texture(scene, np.random.default_rng(1)).log_intensity
    rows, cols = tex.shape
    lo, hi, index = sim_render.texture_range_pyramid(tex)
    per_sample = 0.3
    level_k = np.array([int(0.5 * B / per_sample) for B in index[:, 3]], np.int64)
    rng = np.random.default_rng(2)
    skips = 0
    for _ in range(3000):
        u, v = rng.uniform(-3 * cols, 3 * cols), rng.uniform(-3 * rows, 3 * rows)
        value = bilinear_periodic(tex, u, v)
        r = value + rng.uniform(-0.2, 0.2)
        cp, cn = rng.uniform(0.15, 0.3, size=2)
        if not (r - cn < value < r + cp):
            continue
        k, reach, level = sim_render._skip_horizon(
            u, v, rows, cols, r, cp, cn, 0.0, 0.1, 0.002, lo, hi, index, level_k,
            int(rng.integers(0, len(index))))
        if k == 0:
            continue
        skips += 1
        assert k == level_k[level] and reach == index[level, 3] / 2 and k >= 2
        i = np.arange(math.floor(u - reach), math.floor(u + reach) + 2) % cols
        j = np.arange(math.floor(v - reach), math.floor(v + reach) + 2) % rows
        block = tex[np.ix_(j, i)].astype(np.float64)
        assert block.max() - r < cp and r - block.min() < cn
    assert skips > 300


def test_displacement_grid_and_scale_match_references():
    """Through a lens: the grid's displacement equals the plain maximum over the grid pixels,
    is within 10 % of the maximum over every pixel (the skips assume it), and the scale is the
    largest singular value of the pixel -> texel map's differences."""
    cam = CameraModel(64, 48, 40.0, 40.0, 31.5, 23.5, distortion="radtan",
                      dist_coeffs=(-0.3, 0.1, 0.0, 0.0, 0.0))
    texture = sim_scene.make_texture("natural", np.random.default_rng(2))
    motion = sim_motion.preset_motion("6dof", np.random.default_rng(3))
    rays = cam.undistortion_lut()
    ren = sim_render.PlaneRenderer(motion, texture, cam, grid_step=8)
    gx, gy = ren.grid_x, ren.grid_y
    assert len(gx) == len(set(zip(gx.tolist(), gy.tolist())))
    assert np.all((gx == 0) | (gx == 63) | (gy == 0) | (gy == 47) | ((gx % 8 == 0) & (gy % 8 == 0)))
    for t0, t1 in [(0.2, 0.23), (0.6, 0.61)]:
        R0, c0 = ren.pose(t0)
        ren.measure(R0, c0)
        ren.commit()
        R1, c1 = ren.pose(t1)
        disp, scale = ren.measure(R1, c1)
        every = lens_max_displacement(motion, cam, t0, t1, rays)
        on_grid = max(np.hypot(*(lens_project(R1, c1, lens_plane_point(R0, c0, rays[y, x])[0],
                                              cam) - (x, y))) for x, y in zip(gx, gy))
        assert disp == pytest.approx(on_grid, rel=1e-9)
        assert 0.9 * every <= disp <= every + 1e-12
        ref_scale = 0.0
        for x, y in zip(gx, gy):
            p = [lens_plane_point(R1, c1, rays[yy, xx])[0][:2] / texture.texel_m
                 for xx, yy in [(x, y), (x + 1 if x < 63 else x - 1, y),
                                (x, y + 1 if y < 47 else y - 1)]]
            J = np.abs(np.stack([p[1] - p[0], p[2] - p[0]], axis=1))
            ref_scale = max(ref_scale, np.linalg.svd(J, compute_uv=False)[0])
        assert scale == pytest.approx(ref_scale, rel=1e-6)

