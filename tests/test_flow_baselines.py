"""The flow baselines: event-based Lucas-Kanade ("lk"), iterative local plane fit ("plane") and
the Savitzky-Golay local fit ("plane-sg").

Kernels against the slow references of ``naive_baselines``, chunking invariance, accuracy on
synthetic edges with known normal flow (thresholds are what the methods measured on these seeded
streams, see docs/algorithms.md), and option / input errors.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from naive_baselines import lucas_kanade_reference, plane_fit_reference, plane_sg_reference
from naive_flow import merge, moving_edges, rotating_bar, uniform_noise
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError, EventFileError
from pcaflow.flow.estimator import make_estimator
from pcaflow.flow.lucas_kanade import LucasKanadeFlow, LucasKanadeOptions, _lk_kernel, new_history
from pcaflow.flow.metrics import flow_errors
from pcaflow.flow.options import ActivityOptions, RefractoryOptions
from pcaflow.flow.plane_fit import (PlaneFitFlow, PlaneFitOptions, SavitzkyGolayFlow,
                                    SavitzkyGolayOptions, _plane_fit_kernel, _plane_sg_kernel,
                                    new_sae)
from pcaflow.flow.result import Reason

NO_FILTERS = dict(refractory=RefractoryOptions(enabled=False),
                  activity=ActivityOptions(enabled=False))


def mixed_stream(width=32, height=24, seed=0):
    """Edges at 25° and 300 px/s with 300 µs jitter, uniform noise and two hot pixels that fire
    in bursts (more events per Δt than the LK history holds)."""
    edges, _, _ = moving_edges(width, height, 25.0, 300.0, duration_s=0.15, jitter_us=300.0,
                               seed=seed)
    noise = uniform_noise(width, height, 2000.0, 0.15, seed=seed + 1)
    t_hot = np.sort(np.random.default_rng(seed + 2).integers(0, 150_000, 400)) + 1_000_000
    hot = EventArray.from_arrays(t_hot, np.where(np.arange(400) % 2, 5, width - 1),
                                 np.where(np.arange(400) % 2, 7, 0), np.ones(400), width, height)
    ev, _ = merge(edges, noise, hot)
    return ev


def _reason_in(n, seed=0):
    """A pretend filter output: 10 % of the events filtered."""
    drop = np.random.default_rng(seed).random(n) < 0.1
    return np.where(drop, Reason.FILTERED_ACTIVITY, Reason.OK).astype(np.uint8)


def _run_kernel(method, ev, o, reason):
    n = len(ev)
    vx, vy, life = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    reason = reason.copy()
    r = o.neighbourhood // 2
    if method == "plane":
        _plane_fit_kernel(ev.t, ev.x, ev.y, ev.p, new_sae(ev.width, ev.height), r,
                          np.int64(o.max_age_us), o.outlier_px, o.convergence, o.min_neighbours,
                          o.min_speed_px_s, o.max_speed_px_s, vx, vy, life, reason)
    elif method == "plane-sg":
        _plane_sg_kernel(ev.t, ev.x, ev.y, ev.p, new_sae(ev.width, ev.height), r,
                         np.int64(o.max_age_us), o.order, o.min_neighbours, o.min_speed_px_s,
                         o.max_speed_px_s, vx, vy, life, reason)
    else:
        _lk_kernel(ev.t, ev.x, ev.y, ev.p, new_history(ev.width, ev.height, o.history), r,
                   np.int64(o.window_us), o.gradient == "savitzky-golay", o.min_eigenvalue,
                   o.min_speed_px_s, o.max_speed_px_s, vx, vy, life, reason)
    return vx, vy, life, reason


def _assert_agree(kernel, ref, mask=None):
    vx, vy, life, reason = kernel
    m = np.ones(len(vx), bool) if mask is None else mask
    np.testing.assert_array_equal(reason[m], ref["reason"][m])
    ok = m & (reason == Reason.OK)
    assert np.isnan(vx[reason != Reason.OK]).all() and np.isnan(life[reason != Reason.OK]).all()
    for a, b in ((vx, ref["vx"]), (vy, ref["vy"]), (life, ref["lifetime_s"])):
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("o", [PlaneFitOptions(), PlaneFitOptions(outlier_px=2.0, min_neighbours=6,
                                                                   max_age_us=20_000)])
def test_plane_kernel_matches_reference(o):
    ev = mixed_stream()
    reason = _reason_in(len(ev))
    k = _run_kernel("plane", ev, o, reason)
    ref = plane_fit_reference(ev, reason, o)
    _assert_agree(k, ref)
    counts = np.bincount(k[3], minlength=6)
    # the stream exercises the outcomes of the method (collinear sets need min_neighbours < 6)
    codes = [Reason.OK, Reason.TOO_FEW_NEIGHBOURS, Reason.PLANE_REJECTED]
    for code in codes + ([Reason.DEGENERATE] if o.min_neighbours < 6 else []):
        assert counts[code] > 0, Reason(code).name


@pytest.mark.parametrize("o", [SavitzkyGolayOptions(),
                               SavitzkyGolayOptions(order=2, min_neighbours=6, neighbourhood=5)])
def test_sg_kernel_matches_reference(o):
    ev = mixed_stream(seed=3)
    reason = _reason_in(len(ev), seed=1)
    k = _run_kernel("plane-sg", ev, o, reason)
    _assert_agree(k, plane_sg_reference(ev, reason, o))
    assert (k[3] == Reason.OK).mean() > 0.5


@pytest.mark.parametrize("o", [LucasKanadeOptions(), LucasKanadeOptions(history=2),
                               LucasKanadeOptions(gradient="central", min_eigenvalue=1.0),
                               LucasKanadeOptions(gradient="central", history=3, window_us=20_000,
                                                  neighbourhood=5, min_eigenvalue=0.3)])
def test_lk_kernel_matches_reference(o):
    ev = mixed_stream(seed=5)
    reason = _reason_in(len(ev), seed=2)
    k = _run_kernel("lk", ev, o, reason)
    ref = lucas_kanade_reference(ev, reason, o)
    # every event, the ties of an eigenvalue with min_eigenvalue included (the reference snaps
    # them to equality, as exact arithmetic has them)
    _assert_agree(k, ref)
    assert (k[3] == Reason.OK).mean() > 0.4


def test_lk_history_saturates_at_its_length():
    # pixel (4, 4) fires 5 times within Δt, then (5, 4) once; the count of (4, 4) is
    # min(history, 5), and with the SG gradient g = (-N44 / 196, 0) on the complete 7 x 7
    # neighbourhood, v = -mean(I_t) g / |g|^2 = 4 (N44 + 1) / (N44 Δt) along +x
    t = np.array([0, 100, 200, 300, 400, 500], np.int64) + 10_000
    ev = EventArray.from_arrays(t, [4, 4, 4, 4, 4, 5], [4] * 6, [1] * 6, 10, 10)
    for hist, n44 in ((2, 2), (3, 3), (8, 5)):
        o = LucasKanadeOptions(history=hist, min_eigenvalue=1e-4)
        h = new_history(10, 10, hist)
        vx, vy, life = np.full(6, np.nan), np.full(6, np.nan), np.full(6, np.nan)
        reason = np.zeros(6, np.uint8)
        _lk_kernel(ev.t, ev.x, ev.y, ev.p, h, 3, np.int64(o.window_us), True, o.min_eigenvalue,
                   o.min_speed_px_s, o.max_speed_px_s, vx, vy, life, reason)
        np.testing.assert_array_equal(h[0, 4, 4, :min(hist, 5)], t[:5][::-1][:hist])
        assert reason[-1] == Reason.OK
        assert vx[-1] == pytest.approx(4 * (n44 + 1) / (n44 * 0.01), rel=1e-12)
        assert vy[-1] == 0.0
        ref = lucas_kanade_reference(ev, np.zeros(6, np.uint8), o)
        np.testing.assert_allclose(vx, ref["vx"], rtol=1e-12)
        np.testing.assert_array_equal(reason, ref["reason"])


@pytest.mark.parametrize("method", ["lk", "plane", "plane-sg"])
def test_chunking_does_not_change_the_result(method):
    ev = mixed_stream(width=40, height=30, seed=7)
    whole = make_estimator(method, ev.width, ev.height).process(ev)
    rng = np.random.default_rng(11)
    cuts = np.sort(np.concatenate([[0, 0, 1], rng.integers(0, len(ev), 25), [len(ev)] * 2]))
    est = make_estimator(method, ev.width, ev.height)
    parts = [est.process(ev[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    for name in ("vx", "vy", "lifetime_s", "valid", "reason"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in parts]),
                                      getattr(whole, name), err_msg=name)
    # the filters ran: some events are filtered, most have flow
    assert (whole.reason == Reason.FILTERED_REFRACTORY).any()
    assert whole.valid.mean() > 0.3
    est.reset()
    again = est.process(ev)
    np.testing.assert_array_equal(again.reason, whole.reason)
    np.testing.assert_array_equal(again.vx, whole.vx)


@pytest.mark.parametrize("method", ["lk", "plane", "plane-sg"])
def test_estimator_runs_the_shared_filter_first(method):
    from pcaflow.flow.filters import EventFilter
    ev = mixed_stream(seed=9)
    res = make_estimator(method, ev.width, ev.height).process(ev)
    filt = EventFilter(ev.width, ev.height).apply(ev)
    kept = filt == Reason.OK
    np.testing.assert_array_equal(res.reason[~kept], filt[~kept])
    assert not res.valid[~kept].any()
    assert set(np.unique(res.reason[kept])) <= {Reason.OK, Reason.TOO_FEW_NEIGHBOURS,
                                                Reason.PLANE_REJECTED, Reason.DEGENERATE}
    np.testing.assert_allclose(res.lifetime_s[res.valid],
                               1.0 / np.hypot(res.vx, res.vy)[res.valid], rtol=1e-12)


# ------------------------------------------------------------------------------ accuracy
ANGLES = (0, 20, 45, 70, 135, 250)
SPEEDS = (80, 200, 500)


def _edges_errors(method, noise_hz_per_px=0.0, **options):
    """Errors against the true normal flow, pooled over edges at ANGLES x SPEEDS (48 x 36 px,
    200 µs jitter), with optional uniform noise (whose events are not scored)."""
    parts = []
    for ang in ANGLES:
        for sp in SPEEDS:
            ev, gx, gy = moving_edges(48, 36, ang, sp, duration_s=min(0.3, 60 / sp),
                                      jitter_us=200.0, seed=ang)
            sig = np.ones(len(ev), bool)
            if noise_hz_per_px:
                nz = uniform_noise(48, 36, noise_hz_per_px * 48 * 36, ev.duration_us * 1e-6,
                                   seed=ang + 1, t0_us=int(ev.t[0]))
                ev, src = merge(ev, nz)
                sig = src == 0
                gx = np.where(sig, sp * np.cos(np.radians(ang)), np.nan)
                gy = np.where(sig, sp * np.sin(np.radians(ang)), np.nan)
            r = make_estimator(method, ev.width, ev.height, **options).process(ev)
            parts.append((r.vx[sig], r.vy[sig], r.valid[sig], gx[sig], gy[sig]))
    return flow_errors(*(np.concatenate(z) for z in zip(*parts)))


def test_plane_accuracy_on_edges():
    e = _edges_errors("plane")
    assert e.coverage > 0.90                       # measured 0.926
    assert e.median_rel_aepe < 0.012               # 0.0099
    assert e.aae_deg < 0.40 and e.median_aae_deg < 0.25     # 0.345, 0.210


def test_plane_outlier_rejection_resists_noise_better_than_one_fit():
    plane = _edges_errors("plane", noise_hz_per_px=2.0)
    sg = _edges_errors("plane-sg", noise_hz_per_px=2.0)
    assert plane.coverage > 0.80                   # measured 0.823
    assert plane.median_rel_aepe < 0.012           # 0.0102
    assert plane.aae_deg < 1.6                     # 1.35
    assert sg.median_rel_aepe < 0.016              # 0.0135
    assert sg.aae_deg > 5 * plane.aae_deg          # 14.6 vs 1.35: noise pulls the single fit


def test_sg_accuracy_on_edges():
    e = _edges_errors("plane-sg")
    assert e.coverage > 0.90                       # measured 0.926
    assert e.median_rel_aepe < 0.012               # 0.0099
    assert e.aae_deg < 0.40 and e.median_aae_deg < 0.25     # 0.345, 0.210


def test_lk_accuracy_on_edges():
    e = _edges_errors("lk")
    assert e.coverage > 0.75                       # measured 0.785
    assert e.median_aae_deg < 9.0                  # 7.6
    assert e.aae_deg < 17.0                        # 14.9
    assert e.median_rel_aepe < 0.70                # 0.645: counts are not intensities


def test_lk_speed_is_set_by_the_window_not_by_the_motion():
    """The known flaw of the count-based LK (paper §2): once the edge crosses the neighbourhood
    within Δt, the estimate no longer depends on the true speed and scales as 1/Δt."""
    med = {}
    for dt in (10_000, 5_000):
        for sp in (1000.0, 2000.0):
            ev, _, _ = moving_edges(48, 36, 0.0, sp, duration_s=0.05, jitter_us=20.0, seed=1)
            r = make_estimator("lk", 48, 36, lk=LucasKanadeOptions(window_us=dt)).process(ev)
            assert r.valid.mean() > 0.5
            assert np.median(np.abs(np.degrees(np.arctan2(r.vy, r.vx))[r.valid])) < 3.0
            med[dt, sp] = np.median(np.hypot(r.vx, r.vy)[r.valid])
    assert med[10_000, 1000.0] == pytest.approx(med[10_000, 2000.0], rel=0.02)
    assert med[5_000, 1000.0] == pytest.approx(2 * med[10_000, 1000.0], rel=0.02)
    # a full band (4 columns of 7 behind the event): |v| = (4/7) / (3/14) / Δt
    assert med[10_000, 1000.0] < 8 / 3 / 0.01 and med[10_000, 1000.0] > 0.8 * 8 / 3 / 0.01


@pytest.mark.parametrize("method, max_med_rel, max_med_aae", [("plane", 0.085, 4.5),
                                                               ("plane-sg", 0.085, 4.5)])
def test_plane_accuracy_on_rotating_bar(method, max_med_rel, max_med_aae):
    ev, gx, gy = rotating_bar(48, 48, 5.0, duration_s=0.6, jitter_us=200.0)
    r = make_estimator(method, ev.width, ev.height).process(ev)
    e = flow_errors(r.vx, r.vy, r.valid, gx, gy)
    assert e.coverage > 0.9                        # measured 0.917
    assert e.median_rel_aepe < max_med_rel         # 0.0759
    assert e.median_aae_deg < max_med_aae          # 3.97


# ------------------------------------------------------------------------- exact cases
def _single(method, sae_times, options, x=10, y=10, t=1_000_000):
    """Fill the SAE (polarity +1) around (x, y) from ``sae_times`` (dict offset -> µs), then
    process one event at (x, y, t) with filters off; returns its FlowResult row."""
    est = make_estimator(method, 21, 21, **options, **NO_FILTERS)
    for (dx, dy), ts in sae_times.items():
        est.sae[0, y + dy, x + dx] = ts
    ev = EventArray.from_arrays([t], [x], [y], [1], 21, 21)
    return est.process(ev)


def test_sg_on_a_complete_neighbourhood_is_the_sg_convolution():
    rng = np.random.default_rng(4)
    offs = [(dx, dy) for dy in range(-3, 4) for dx in range(-3, 4) if (dx, dy) != (0, 0)]
    times = {o: 1_000_000 - int(v) for o, v in zip(offs, rng.integers(1, 40_000, len(offs)))}
    r = _single("plane-sg", times, dict(plane_sg=SavitzkyGolayOptions()))
    tt = np.array([times.get((dx, dy), 1_000_000) for dy in range(-3, 4) for dx in range(-3, 4)],
                  float) * 1e-6
    dxs = np.tile(np.arange(-3, 4), 7)
    dys = np.repeat(np.arange(-3, 4), 7)
    gx = (dxs @ tt) / (dxs @ dxs)                # SG first-derivative coefficients, 7 x 7
    gy = (dys @ tt) / (dys @ dys)
    g2 = gx * gx + gy * gy
    assert r.valid[0]
    assert r.vx[0] == pytest.approx(gx / g2, rel=1e-9)
    assert r.vy[0] == pytest.approx(gy / g2, rel=1e-9)
    assert r.lifetime_s[0] == pytest.approx(np.sqrt(g2), rel=1e-9)


def test_plane_rejects_a_gross_outlier_and_recovers_the_plane():
    # plane t = t0 + 4 ms * dx + 1 ms * dy on a 5 x 5 patch, one neighbour 20 ms too old
    t0 = 1_000_000
    times = {(dx, dy): t0 + 4000 * dx + 1000 * dy for dy in range(-2, 3) for dx in range(-2, 1)}
    times.pop((0, 0))
    times[(-1, 1)] -= 20_000
    r = _single("plane", times, dict(plane=PlaneFitOptions()))
    g = np.array([4e-3, 1e-3])
    assert r.valid[0]
    np.testing.assert_allclose([r.vx[0], r.vy[0]], g / (g @ g), rtol=1e-9)
    sg = _single("plane-sg", times, dict(plane_sg=SavitzkyGolayOptions()))
    assert abs(sg.vx[0] - r.vx[0]) > 10.0          # the single fit is pulled by the outlier


def test_collinear_neighbourhood_is_degenerate():
    times = {(0, dy): 1_000_000 - 100 * abs(dy) for dy in (-3, -2, -1, 1, 2, 3)}
    for method, opt in (("plane", dict(plane=PlaneFitOptions())),
                        ("plane-sg", dict(plane_sg=SavitzkyGolayOptions()))):
        r = _single(method, times, opt)
        assert r.reason[0] == Reason.DEGENERATE


def test_too_few_neighbours_and_stale_pixels():
    times = {(1, 0): 1_000_000 - 1000, (0, 1): 1_000_000 - 2000,
             (1, 1): 1_000_000 - 60_000, (-1, -1): 1_000_000 - 70_000}   # the last two too old
    r = _single("plane", times, dict(plane=PlaneFitOptions()))
    assert r.reason[0] == Reason.TOO_FEW_NEIGHBOURS
    r = _single("plane", times, dict(plane=PlaneFitOptions(max_age_us=100_000)))
    assert r.reason[0] != Reason.TOO_FEW_NEIGHBOURS


# ------------------------------------------------------------------------------ options
def test_registered_names_options_and_errors():
    for method, cls, comp in (("lk", LucasKanadeFlow, "lk"), ("plane", PlaneFitFlow, "plane"),
                              ("plane-sg", SavitzkyGolayFlow, "plane_sg")):
        est = make_estimator(method, 30, 20)
        assert type(est) is cls and est.method == method
        assert set(est.options()) == {comp, "refractory", "activity"}
        with pytest.raises(ConfigError, match="must be"):
            make_estimator(method, 30, 20, **{comp: {"neighbourhood": 7}})
        with pytest.raises(ConfigError):
            make_estimator(method, 30, 20, bogus=1)
    bad = [(LucasKanadeOptions, dict(neighbourhood=4)), (LucasKanadeOptions, dict(window_us=0)),
           (LucasKanadeOptions, dict(gradient="sobel")), (LucasKanadeOptions, dict(history=0)),
           (LucasKanadeOptions, dict(min_eigenvalue=0.0)),
           (PlaneFitOptions, dict(outlier_px=0.0)), (PlaneFitOptions, dict(min_neighbours=2)),
           (PlaneFitOptions, dict(max_age_us=-1)),
           (PlaneFitOptions, dict(min_speed_px_s=10.0, max_speed_px_s=5.0)),
           (SavitzkyGolayOptions, dict(order=3)),
           (SavitzkyGolayOptions, dict(order=2, min_neighbours=5))]
    for cls, kw in bad:
        with pytest.raises(ConfigError, match="invalid"):
            dataclasses.replace(cls(), **kw).validate()


@pytest.mark.parametrize("method", ["lk", "plane", "plane-sg"])
def test_bad_events_raise_our_errors(method):
    est = make_estimator(method, 16, 16)
    ok = EventArray.from_arrays([10, 20], [1, 2], [1, 2], [1, -1], 16, 16)
    est.process(ok)
    with pytest.raises(EventFileError, match="event #2"):
        est.process(EventArray.from_arrays([5], [1], [1], [1], 16, 16))
    with pytest.raises(EventFileError, match="outside"):
        make_estimator(method, 16, 16).process(EventArray.from_arrays([5], [16], [1], [1], 16, 16))
    with pytest.raises(ConfigError):
        make_estimator(method, 16, 16).process(EventArray.from_arrays([5], [1], [1], [1], 17, 16))
