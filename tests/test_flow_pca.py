"""PCA flow (paper §4.2, Algorithm 1): eigen-solver, kernel vs reference, chunking, accuracy on
synthetic edges and on the simulator, the public API and its errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from naive_flow import (NaivePlanarityLimit, merge, moving_edges, naive_pca, rotating_bar,
                        uniform_noise)
from pcaflow.datasets.events import ArraySource, EventArray
from pcaflow.errors import ConfigError, EventFileError
from pcaflow.flow.estimator import METHODS, FlowEstimator, make_estimator
from pcaflow.flow.experiments import HELD_OUT
from pcaflow.flow.run import estimate_flow, run_flow
from pcaflow.flow.state import state_digest
from pcaflow.flow.options import ActivityOptions, PcaFlowOptions, RefractoryOptions
from pcaflow.flow.pca import (W_COUNT, W_QUANTILE, _smallest_eigvec, pca_params, planarity_limit,
                              planarity_window, record_planarity)
from pcaflow.flow.result import FlowResult, Reason

NO_FILTERS = dict(refractory=RefractoryOptions(enabled=False),
                  activity=ActivityOptions(enabled=False))


# ------------------------------------------------------------------------------- eigen-solver
def _check_eigvec(S):
    ex, ey, et, ok, ratio = _smallest_eigvec(S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2])
    w, V = np.linalg.eigh(S)
    if ok:      # the planarity ratio l_min / l_mid
        assert abs(ratio - max(w[0], 0) / w[1]) < 1e-9 * w[2] / w[1] + 1e-12
    return ok, np.array([ex, ey, et]), w, V[:, 0]


def test_smallest_eigenvector_matches_eigh():
    rng = np.random.default_rng(0)
    for k in range(2000):
        # plane-like clouds (thin in a random direction) and generic SPD matrices
        pts = rng.normal(size=(30, 3)) * ([1.0, 1.0, 10.0 ** rng.uniform(-4, 0)] if k % 2 else 1)
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        c = (pts @ R.T) - (pts @ R.T).mean(0)
        S = c.T @ c
        ok, e, w, v = _check_eigvec(S)
        assert ok
        assert abs(np.linalg.norm(e) - 1) < 1e-12
        # same direction up to sign; error bounded by rounding / eigen-gap
        tol = 1e-12 * w[2] / (w[1] - w[0]) + 1e-14
        assert min(np.linalg.norm(e - v), np.linalg.norm(e + v)) < tol
        assert np.linalg.norm(S @ e - w[0] * e) < 1e-12 * w[2]


def test_repeated_smallest_eigenvalue_is_reported():
    R, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    for w in ([1.0, 1.0, 5.0], [0.0, 0.0, 2.0], [3.0, 3.0, 3.0], [0.0, 0.0, 0.0]):
        S = R @ np.diag(w) @ R.T
        assert not _check_eigvec(S)[0]
    # repeated *largest* eigenvalues are fine: the normal is unique
    ok, e, _, v = _check_eigvec(R @ np.diag([0.5, 4.0, 4.0]) @ R.T)
    assert ok and min(np.linalg.norm(e - v), np.linalg.norm(e + v)) < 1e-12
    ok, e, _, _ = _check_eigvec(np.diag([2.0, 0.25, 9.0]))      # already diagonal
    assert ok and np.allclose(np.abs(e), [0, 1, 0], atol=1e-15)


def test_consensus_count_is_the_masked_sums_count():
    """The consensus pass that only counts (``_masked_count``) counts exactly the events the
    inlier sums add (``_masked_sums``), against a plain loop over the window, on surfaces
    with never-set cells, ties at the tolerance and events beyond the horizon."""
    from pcaflow.flow.pca import _masked_count, _masked_sums
    rng = np.random.default_rng(4)
    w, r = 20, 3
    for trial in range(200):
        flat = rng.integers(0, 200_000, w * w).astype(np.int64)
        flat[rng.random(w * w) < 0.2] = -(2 ** 61)            # never set
        centre = int(rng.integers(r, w - r)) * w + int(rng.integers(r, w - r))
        t = 200_000
        a, b, c = rng.normal(size=3)
        horizon = float(rng.choice([50_000.0, 150_000.0, 1e12]))
        tol = float(rng.choice([0.0, 0.5, 2.0, np.inf]))
        if trial % 3 == 0:      # integer plane coefficients: residuals land exactly on tol
            a, b, c, tol = 1.0, -1.0, 0.0, 1.0
        count = 0
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                fage = float(t - flat[centre + dy * w + dx])
                res = abs(a * float(dx) + b * float(dy) - c * 1e-6 * fage)
                count += fage <= horizon and res <= tol
        got = _masked_count(flat, centre, w, t, r, horizon, a, b, c, tol)
        assert got == count == _masked_sums(flat, centre, w, t, r, horizon, a, b, c, tol)[0]


# ------------------------------------------------------------------------------- reference
def _streams():
    a, _, _ = moving_edges(36, 28, 20, 250, spacing_px=14, duration_s=0.2, jitter_us=150, seed=1)
    b, _, _ = rotating_bar(36, 28, 6.0, duration_s=0.2, jitter_us=100, seed=2)
    noise = uniform_noise(36, 28, 1e4, 0.2, seed=3)
    return {"edges": a, "rotating": b, "edges+noise": merge(a, noise)[0]}


def _assert_same(result: FlowResult, ref, events: EventArray, rtol=1e-9):
    vx, vy, life, reason, t_ref = ref
    assert np.array_equal(result.reason, reason)
    assert np.array_equal(result.valid, reason == Reason.OK)
    ok = result.valid
    assert ok.sum() > 50
    for got, want in ((result.vx, vx), (result.vy, vy), (result.lifetime_s, life)):
        assert np.all(np.isnan(got[~ok]))
        np.testing.assert_allclose(got[ok], want[ok], rtol=rtol, atol=0)
    # reference time: exact in µs after rounding; the event's own time where there is no flow
    assert result.t_ref_us.dtype == np.int64
    np.testing.assert_array_equal(result.t_ref_us, t_ref)
    assert np.all(t_ref[~ok] == events.t[~ok])
    assert np.all(t_ref[ok] <= events.t[ok])          # the support is never in the future


@pytest.mark.parametrize("name", ["edges", "rotating", "edges+noise"])
@pytest.mark.parametrize("pca, filters", [
    (PcaFlowOptions(), {}),
    (PcaFlowOptions(neighbourhood=5, outlier_ratio=0.3, inlier_px=0.7), {}),
    (PcaFlowOptions(time_scale_px_s=200.0, max_age_us=20_000, inlier_min_us=0), NO_FILTERS),
    (PcaFlowOptions(refit_inliers=False, max_eigen_ratio=1.0), {}),
    (PcaFlowOptions(max_eigen_ratio=0.02, inlier_px=0.5), {}),
    (PcaFlowOptions(horizon_lifetimes=3.0, min_horizon_us=2_000, refit_inliers=False), {}),
    (PcaFlowOptions(horizon_lifetimes=4.0, max_eigen_ratio=0.2), NO_FILTERS),
    (PcaFlowOptions(horizon_lifetimes=4.0, min_horizon_us=50_000, max_horizon_us=400_000), {}),
    (PcaFlowOptions(horizon_lifetimes=2.0, min_horizon_us=10_000, max_horizon_us=60_000,
                    surface_refresh_us=30_000), NO_FILTERS),
    (PcaFlowOptions(surface_refresh_us=40_000), {}),
    (PcaFlowOptions(surface_refresh_us=30_000, max_eigen_ratio=0.05), NO_FILTERS),
    (PcaFlowOptions(max_eigen_ratio=0.002, eigen_ratio_factor=3.0, eigen_ratio_window=40), {}),
    (PcaFlowOptions(max_eigen_ratio=0.01, eigen_ratio_factor=0.0), {}),
])
def test_kernel_matches_reference(name, pca, filters):
    ev = _streams()[name]
    result = make_estimator("pca", ev.width, ev.height, pca=pca, **filters).process(ev)
    planarity = []
    _assert_same(result, naive_pca(ev, pca, **filters, planarity=planarity), ev)
    assert len(set(result.reason.tolist())) >= 2
    # the ratio the planarity test saw: NaN exactly where no fit reached the test; eigh and
    # the kernel's closed form agree to rounding (a small l_min has few exact digits)
    want = np.array(planarity)
    np.testing.assert_array_equal(np.isnan(result.planarity), np.isnan(want))
    seen = ~np.isnan(want)
    assert seen.sum() > 50
    np.testing.assert_allclose(result.planarity[seen], want[seen], rtol=1e-6, atol=1e-9)


def test_planarity_window_holds_the_quantile_of_the_last_ratios():
    """The kernel's incremental window (a ring of bins, their counts and a quantile bin moved
    by the counts it passes) gives the limit of the reference's sorted deque after every ratio:
    NaNs (no test) ignored, ratios at 0, below 1e-6, at 1, runs of one bin, a full ring."""
    rng = np.random.default_rng(5)
    ratios = np.concatenate([10 ** rng.uniform(-7, 0, 300), np.zeros(20), np.ones(20),
                             np.full(40, 0.03), np.full(30, np.nan), 10 ** rng.uniform(-3, -1, 300)])
    rng.shuffle(ratios)
    for window, factor, quantile in ((1, 2.0, 0.5), (7, 2.0, 0.5), (64, 3.0, 0.25),
                                     (1000, 3.0, 0.25), (50, 6.0, 0.1), (30, 1.0, 1.0)):
        o = PcaFlowOptions(max_eigen_ratio=0.004, eigen_ratio_factor=factor,
                           eigen_ratio_quantile=quantile, eigen_ratio_window=window)
        prm = pca_params(o)
        window_state = planarity_window(o, levels=2)
        ring, hist, meta = window_state
        ref = NaivePlanarityLimit(o)
        assert planarity_limit(prm, window_state, 1) == o.max_eigen_ratio   # empty: the floor
        for r in ratios:
            record_planarity(r, window_state, 1, prm)
            ref.record(r)
            assert planarity_limit(prm, window_state, 1) == ref.limit()
            assert meta[1, W_COUNT] == len(ref.last) == hist[1].sum()
            assert meta[1, W_QUANTILE] == ref.quantile_bin()
        assert meta[0].tolist() == [0, 0, 0, 0] and not hist[0].any()       # level 0 untouched
        # the kernel's table of limits, every bin, against the reference's formula
        assert prm.limit_by_bin.tolist() == [
            max(o.max_eigen_ratio, factor * 10.0 ** ((b + 0.5) / 16 - 6)) for b in range(96)]
    assert planarity_limit(pca_params(PcaFlowOptions(max_eigen_ratio=0.004,
                                                     eigen_ratio_factor=0.0)), window_state, 1) == 0.004
    for off in (PcaFlowOptions(max_eigen_ratio=1.0), PcaFlowOptions(eigen_ratio_factor=0.0)):
        window_state = planarity_window(off)            # where the window cannot move the limit
        ring, hist, meta = window_state
        for r in ratios:                                # it keeps nothing
            record_planarity(r, window_state, 0, pca_params(off))
        assert not meta.any() and not hist.any()


def test_adaptive_planarity_limit_follows_the_noise_of_the_recording():
    """Edges whose timestamps scatter by 0.6 px along the flow (4 ms at 150 px/s) are planes
    thickened by noise, not corners: a fixed limit of 0.05 rejects a fifth of their events; the
    adaptive one (the defaults: k = 3 times the lower quartile of the ratios of the last fits)
    keeps them. Clean edges that cross each other (X-junctions) have a lower quartile far
    below 0.05 / k: there the adaptive limit is the fixed one (but for the first fits, while
    the window fills), and rejects the junctions."""
    adaptive = PcaFlowOptions(max_eigen_ratio=0.05)
    fixed = dataclasses.replace(adaptive, eigen_ratio_factor=0.0)
    noisy, _, _ = moving_edges(60, 45, 25, 150, spacing_px=15, duration_s=0.5, jitter_us=4000,
                               seed=1)
    cover = {name: make_estimator("pca", 60, 45, pca=o).process(noisy).valid.mean()
             for name, o in (("off", PcaFlowOptions(max_eigen_ratio=1.0)), ("fixed", fixed),
                             ("adaptive", adaptive))}
    assert cover["fixed"] < 0.85 * cover["off"]
    assert cover["adaptive"] > 0.95 * cover["off"]
    a, _, _ = moving_edges(60, 45, 20, 150, spacing_px=15, duration_s=0.5, seed=1)
    b, _, _ = moving_edges(60, 45, 110, 120, spacing_px=13, duration_s=0.5, seed=2)
    crossing = merge(a, b)[0]
    got = {name: make_estimator("pca", 60, 45, pca=o).process(crossing)
           for name, o in (("fixed", fixed), ("adaptive", adaptive))}
    assert np.nanpercentile(got["adaptive"].planarity, 25) < 0.05 / 3
    assert np.mean(got["adaptive"].reason != got["fixed"].reason) < 0.001
    assert (got["fixed"].reason == Reason.PLANE_REJECTED).sum() > 0.2 * len(crossing)


def _refired(ev, delay_us=25_000):
    """``ev`` merged with a copy delayed by ``delay_us``: every pixel fires a second time, as a
    pixel does when an edge's contrast crossing spans several thresholds; and, per event, the
    stream it came from (0: first event, 1: re-fire)."""
    late = EventArray(ev.t + delay_us, ev.x, ev.y, ev.p, ev.width, ev.height)
    return merge(ev, late)


@pytest.mark.parametrize("filters", [NO_FILTERS, {}])
def test_surface_refresh_keeps_the_first_event_of_a_burst(filters):
    """With ``surface_refresh_us`` longer than the re-fire delay, the re-fires leave the surface
    alone: the first events get exactly the flow of the stream without re-fires, the re-fires
    none. Without it the re-fires overwrite the surface and change the flow."""
    # 100 px/s: the re-fires 25 ms later are 2.5 px behind the edge, inside the 7x7 window
    ev, _, _ = moving_edges(36, 28, 20, 100, spacing_px=14, duration_s=0.3, jitter_us=150, seed=1)
    both, src = _refired(ev)
    o = PcaFlowOptions(surface_refresh_us=40_000)
    alone = make_estimator("pca", ev.width, ev.height, pca=o, **filters).process(ev)
    r = make_estimator("pca", ev.width, ev.height, pca=o, **filters).process(both)
    assert alone.valid.sum() > 1000
    if filters is NO_FILTERS:        # (the activity filter counts re-fires as support)
        for f in ("vx", "vy", "lifetime_s", "reason"):
            np.testing.assert_array_equal(getattr(r, f)[src == 0], getattr(alone, f))
    # the k-th re-fire is that of the k-th first event; it is dropped iff that one was accepted
    kept = ~np.isin(r.reason[src == 0], [Reason.FILTERED_REFRACTORY, Reason.FILTERED_ACTIVITY])
    assert kept.sum() > 1000
    assert set(r.reason[src == 1][kept].tolist()) == {Reason.FILTERED_REFRACTORY}
    _assert_same(r, naive_pca(both, o, **filters), both)
    off = make_estimator("pca", ev.width, ev.height, pca=PcaFlowOptions(surface_refresh_us=0),
                         **filters).process(both)
    assert off.valid[src == 1].sum() > 100               # re-fires pass the 20 ms refractory
    assert not np.array_equal(off.vx[src == 0], alone.vx, equal_nan=True)


def test_surface_refresh_keeps_a_passage_that_outlasts_the_refresh_time():
    """A slow, blurred edge: every pixel fires four times, 25 ms apart (each re-fire passes the
    20 ms refractory), so its passage lasts 75 ms, longer than the 40 ms refresh time. The gaps
    stay below 40 ms, so all three re-fires continue the passage: the surface keeps the first
    event, and the first events get exactly the flow of the stream without re-fires."""
    ev, _, _ = moving_edges(36, 28, 20, 100, spacing_px=14, duration_s=0.3, jitter_us=150, seed=1)
    late = [EventArray(ev.t + k * 25_000, ev.x, ev.y, ev.p, ev.width, ev.height) for k in (1, 2, 3)]
    all4, src = merge(ev, *late)
    o = PcaFlowOptions(surface_refresh_us=40_000)
    alone = make_estimator("pca", ev.width, ev.height, pca=o, **NO_FILTERS).process(ev)
    r = make_estimator("pca", ev.width, ev.height, pca=o, **NO_FILTERS).process(all4)
    for f in ("vx", "vy", "lifetime_s", "reason"):
        np.testing.assert_array_equal(getattr(r, f)[src == 0], getattr(alone, f))
    assert set(r.reason[src > 0].tolist()) == {Reason.FILTERED_REFRACTORY}
    _assert_same(r, naive_pca(all4, o, **NO_FILTERS), all4)


def test_chunking_does_not_change_the_result():
    ev = _streams()["edges+noise"]
    est = make_estimator("pca", ev.width, ev.height)
    whole = est.process(ev)
    rng = np.random.default_rng(7)
    for _ in range(3):
        cuts = np.sort(rng.choice(np.arange(1, len(ev)), size=25, replace=False))
        est.reset()
        parts = [est.process(ev[a:b]) for a, b in zip([0, *cuts], [*cuts, len(ev)])]
        got = FlowResult.concatenate(parts)
        for f in ("vx", "vy", "lifetime_s", "valid", "reason", "t_ref_us"):
            np.testing.assert_array_equal(getattr(got, f), getattr(whole, f))
    for chunk in (1, 977, len(ev) + 5):
        got = estimate_flow(ev, chunk_events=chunk)
        np.testing.assert_array_equal(got.vx, whole.vx)
        np.testing.assert_array_equal(got.reason, whole.reason)
        np.testing.assert_array_equal(got.t_ref_us, whole.t_ref_us)
    o = PcaFlowOptions(max_eigen_ratio=0.002, eigen_ratio_factor=3.0, eigen_ratio_window=40)
    whole = estimate_flow(ev, pca=o)
    for chunk in (1, 977):
        got = estimate_flow(ev, chunk_events=chunk, pca=o)
        np.testing.assert_array_equal(got.reason, whole.reason)
        np.testing.assert_array_equal(got.planarity, whole.planarity)
    both, _ = _refired(ev)
    o = PcaFlowOptions(surface_refresh_us=40_000)
    whole = estimate_flow(both, pca=o)
    for chunk in (1, 977):
        got = estimate_flow(both, chunk_events=chunk, pca=o)
        np.testing.assert_array_equal(got.vx, whole.vx)
        np.testing.assert_array_equal(got.reason, whole.reason)


def test_run_flow_reports_the_state_at_given_times_without_changing_the_flow():
    """``state_at``: each time's callback sees exactly the events before it processed (its
    digest equals a fresh estimator's after those events), in order, and the flow, cut
    there, is still the whole stream's."""
    ev = _streams()["edges+noise"]
    whole = make_estimator("pca", ev.width, ev.height).process(ev)
    marks = [int(ev.t[0]) - 5, int(ev.t[len(ev) // 3]), int(ev.t[len(ev) // 3]) + 1,
             int(ev.t[-1]) + 10]
    seen = []
    chunks = list(run_flow(ev, "pca", chunk_events=977, state_at=marks[::-1],
                           on_state=lambda t, est: seen.append((t, state_digest(est, t)))))
    assert [t for t, _ in seen] == marks
    for t, digest in seen:
        ref = make_estimator("pca", ev.width, ev.height)
        ref.process(ev[ev.t < t])
        assert digest == state_digest(ref, t), t
    got = FlowResult.concatenate([c.flow for c in chunks])
    for f in ("vx", "vy", "lifetime_s", "reason", "t_ref_us"):
        np.testing.assert_array_equal(getattr(got, f), getattr(whole, f))
    np.testing.assert_array_equal(np.concatenate([c.events.t for c in chunks]), ev.t)


# ------------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("speed", [50.0, 200.0, 1000.0])
@pytest.mark.parametrize("angle", [0.0, 30.0, 45.0, 110.0, 200.0])
def test_straight_edges_give_their_normal_flow_and_lifetime(speed, angle):
    ev, vx, vy = moving_edges(64, 48, angle, speed, spacing_px=max(16.0, 0.03 * speed),
                              duration_s=min(0.5, 200 / speed), seed=int(angle))
    r = make_estimator("pca", 64, 48).process(ev)
    ok = r.valid
    # measured: 77 % (50 px/s) to 90 % of the events get a flow; the others are the first
    # edge and the sensor border, where the neighbourhood holds too few events
    assert ok.mean() > 0.75
    rel = np.hypot(r.vx[ok] - vx[ok], r.vy[ok] - vy[ok]) / speed
    # noise-free edges: only the integer-microsecond timestamps limit the accuracy (measured
    # max mean error 1e-4 at 1000 px/s)
    assert rel.mean() < 2e-4
    assert np.max(np.abs(r.lifetime_s[ok] * speed - 1)) < 2e-3


@pytest.mark.parametrize("speed, mean_err", [(50.0, 0.0025), (200.0, 0.006), (1000.0, 0.03)])
def test_jittered_edges_accuracy(speed, mean_err):
    """100 µs timestamp jitter is 0.5 % of the lifetime at 50 px/s, 10 % at 1000 px/s."""
    ev, vx, vy = moving_edges(64, 48, 30.0, speed, spacing_px=max(16.0, 0.03 * speed),
                              duration_s=min(0.5, 200 / speed), jitter_us=100, seed=4)
    r = make_estimator("pca", 64, 48).process(ev)
    ok = r.valid
    rel = np.hypot(r.vx[ok] - vx[ok], r.vy[ok] - vy[ok]) / speed
    assert ok.mean() > 0.75
    assert rel.mean() < mean_err          # measured 0.0017, 0.0045, 0.021


def test_rotating_bar_flow_is_tangential():
    """The surface of a rotating bar is a helicoid, not a plane: the fitted plane's gradient is
    that at the centroid of the active half-window, ~1.5 px behind the event, rotated by
    ~1.5 px / radius. Measured median relative error: 0.057 overall, 0.12 at 8-12 px from the
    centre, 0.033 beyond 32 px."""
    ev, vx, vy = rotating_bar(64, 64, 4.0, duration_s=0.8, min_radius=8.0, seed=5)
    r = make_estimator("pca", 64, 64).process(ev)
    ok = r.valid
    assert ok.mean() > 0.85
    speed = np.hypot(vx, vy)
    radius = speed / 4.0
    rel = np.hypot(r.vx - vx, r.vy - vy) / speed
    assert np.median(rel[ok]) < 0.06
    assert np.median(rel[ok & (radius >= 32)]) < 0.035
    assert np.median(rel[ok & (radius < 12)]) > np.median(rel[ok & (radius >= 32)])


def test_adaptive_time_scale_makes_the_flow_independent_of_the_time_unit():
    ev, _, _ = moving_edges(40, 30, 35, 200, spacing_px=16, duration_s=0.3, seed=6)
    slow = EventArray(ev.t[0] + 2 * (ev.t - ev.t[0]), ev.x, ev.y, ev.p, 40, 30)   # half speed
    for scale, same in ((0.0, True), (100.0, False)):
        o = PcaFlowOptions(time_scale_px_s=scale, inlier_min_us=0)
        a = make_estimator("pca", 40, 30, pca=o, **NO_FILTERS).process(ev)
        b = make_estimator("pca", 40, 30, pca=dataclasses.replace(o, max_age_us=2 * o.max_age_us),
                           **NO_FILTERS).process(slow)
        assert np.array_equal(a.valid, b.valid)
        ok = a.valid
        close = np.allclose(b.vx[ok], a.vx[ok] / 2, rtol=1e-9, atol=0)
        assert close == same


def test_stripes_lifetimes_on_the_simulator():
    """The paper's lifetime benchmark (Table 1) on the simulated two-stripes scene: the two
    modes of the estimated lifetime are the two stripes' 1 / speed. The slow (12 ms) stripe's
    pixels fire again after the 20 ms refractory period: the refresh-free surface (the
    default ``surface_refresh_us``) keeps each burst's first event; without it the surface
    holds the latest, is not planar, and the planarity test rejects nearly all of that stripe
    (the fast stripe's clean planes set the adaptive limit)."""
    sim = pytest.importorskip("pcaflow.datasets.sim.simulator")
    res = sim.simulate(sim.SimulatorOptions(scene="stripes", duration_s=0.6, seed=2))
    bands = [np.abs(res.lifetime_s - b["lifetime_s"]) < 1e-6 for b in res.scene_info["bands"]]
    signal = ~res.is_noise & np.isfinite(res.lifetime_s)
    r = make_estimator("pca", res.events.width, res.events.height).process(res.events)
    ok = r.valid & signal
    rel = np.abs(r.lifetime_s[ok] - res.lifetime_s[ok]) / res.lifetime_s[ok]
    assert np.median(rel) < 0.035                           # measured 0.020
    for band, true_life in zip(bands, (0.006, 0.012)):
        assert (ok & band).sum() > 20_000                   # 68 332 / 31 296
        # measured medians: -0.3 % (6 ms), -0.3 % (12 ms)
        assert np.median(r.lifetime_s[ok & band]) == pytest.approx(true_life, rel=0.03)
    latest = make_estimator("pca", res.events.width, res.events.height,
                            pca=PcaFlowOptions(surface_refresh_us=0)).process(res.events)
    assert (latest.valid & signal & bands[1]).sum() < 0.05 * (ok & bands[1]).sum()   # 198


@pytest.mark.realdata
def test_real_stripes_lifetime_modes(shared_data):
    """The paper's real ``stripes`` recording (DVS128): two stripes whose lifetimes are 6 ms and
    12 ms (paper §5.3: 5.35 ms is a 10.83 % error, 10.65 ms an 11.25 % one). The mode of each
    band's lifetimes, as a kernel density estimate's (Silverman's bandwidth, 0.06 / 0.12 ms):
    measured 6.22 ms and 11.45 ms. The paper's statistic, the fullest 0.1 ms bin, is not asserted:
    the 12 ms band is a plateau from about 11.3 to 12.6 ms whose bins differ by a few per cent,
    and over 200 bootstrap resamples of the band's events its fullest bin lies within 5 % of
    12 ms in only a third of them (with the defaults; with the paper's Algorithm 1, 94 %)."""
    from pcaflow.datasets.registry import open_events
    from pcaflow.flow.metrics import density_mode
    ev = open_events(shared_data / "lifetime" / "stripes.mat", sort=True).read()
    r = estimate_flow(ev)
    life_ms = r.lifetime_s[r.valid] * 1e3
    assert r.valid.sum() > 80_000                                       # measured 85 439
    for true_ms, lo, hi in ((6.0, 4.5, 8.0), (12.0, 10.0, 14.5)):
        band = life_ms[(life_ms > lo) & (life_ms < hi)]
        assert len(band) > 0.25 * len(life_ms)
        assert abs(density_mode(band) / true_ms - 1) < 0.05


# ------------------------------------------------------------------------------- reasons
def test_reason_codes_of_special_neighbourhoods():
    W, H = 20, 20
    rows = [(1_000_000, 10, 10, 1)]                                  # alone
    rows += [(1_100_000, 5, y, 1) for y in range(2, 18)]             # one column at one time
    t, x, y, p = np.array(rows).T
    ev = EventArray.from_arrays(t, x, y, p, W, H)
    r = make_estimator("pca", W, H, **NO_FILTERS).process(ev)
    assert r.reason[0] == Reason.TOO_FEW_NEIGHBOURS
    # a line of simultaneous events: too few in a 7x7 window for the consensus
    assert set(r.reason[1:].tolist()) == {Reason.TOO_FEW_NEIGHBOURS}
    o = PcaFlowOptions(outlier_ratio=0.9)                            # needs 3 events only
    r = make_estimator("pca", W, H, pca=o, **NO_FILTERS).process(ev)
    assert set(r.reason[5:].tolist()) == {Reason.DEGENERATE}         # no plane through a line


# ------------------------------------------------------------------------------- API
def test_estimate_flow_from_a_source_with_progress():
    ev = _streams()["edges"]
    seen = []
    a = estimate_flow(ArraySource(ev, chunk_events=333), chunk_events=1000, progress=seen.append)
    b = estimate_flow(ev)
    assert seen[-1] == len(ev) and seen == sorted(seen) and len(seen) == -(-len(ev) // 1000)
    np.testing.assert_array_equal(a.vx, b.vx)
    assert a.vx_n is None
    empty = estimate_flow(EventArray.empty(10, 10))
    assert len(empty) == 0


def test_normalized_flow_with_a_camera():
    calib = pytest.importorskip("pcaflow.calib")
    ev = _streams()["edges"]
    cam = calib.CameraModel(ev.width, ev.height, 40.0, 42.0, 17.5, 13.5, "radtan",
                            (-0.2, 0.05, 0.001, -0.002))
    r = estimate_flow(ev, camera=cam, chunk_events=500)
    ok = r.valid
    px = np.stack([ev.x[ok], ev.y[ok]], 1).astype(float)
    v_px = np.stack([r.vx[ok], r.vy[ok]], 1)
    v_n = np.stack([r.vx_n[ok], r.vy_n[ok]], 1)
    # the normal-flow constraint, moved through the lens: every full pixel flow u with
    # n . u = |v| (u = v + a t along the edge tangent t, any a) maps to u_n = J u with
    # n_n . u_n = |v_n|, n_n = v_n / |v_n|
    s = np.linalg.norm(v_px, axis=1)
    n_px = v_px / s[:, None]
    tangent = np.stack([-n_px[:, 1], n_px[:, 0]], 1)
    for a in (-300.0, 0.0, 170.0):
        u_n = cam.normalized_flow_from_pixel_flow(px, v_px + a * tangent)
        s_n = np.linalg.norm(v_n, axis=1)
        np.testing.assert_allclose(np.sum(u_n * v_n, axis=1) / s_n, s_n, rtol=1e-9)
    # with distortion, mapping v itself through J gives another (wrong) normal
    jv = cam.normalized_flow_from_pixel_flow(px, v_px)
    cos = np.sum(jv * v_n, 1) / np.linalg.norm(jv, axis=1) / np.linalg.norm(v_n, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() > 0.5
    # a pinhole with fx = fy: J is isotropic and v_n = J v
    pin = calib.CameraModel(ev.width, ev.height, 40.0, 40.0, 17.5, 13.5)
    rp = estimate_flow(ev, camera=pin, chunk_events=500)
    want = pin.normalized_flow_from_pixel_flow(px, v_px)
    np.testing.assert_allclose(np.stack([rp.vx_n[ok], rp.vy_n[ok]], 1), want, rtol=1e-9)
    assert np.isnan(r.vx_n[~ok]).all()
    with pytest.raises(ConfigError, match="calibration"):
        estimate_flow(ev, camera=calib.CameraModel(10, 10, 1.0, 1.0, 5.0, 5.0))


def test_state_is_bounded_by_the_sensor_size():
    ev = _streams()["edges+noise"]
    est = make_estimator("pca", ev.width, ev.height)

    def state_bytes():
        return sum(a.nbytes for a in vars(est).values() if isinstance(a, np.ndarray)) + \
            sum(a.nbytes for a in vars(est.filter).values() if isinstance(a, np.ndarray))

    est.process(ev[:100])
    before = state_bytes()
    for _ in range(3):
        est.process(EventArray(ev.t + (est.t_last - ev.t[0] + 1), ev.x, ev.y, ev.p, ev.width,
                               ev.height))
    assert state_bytes() == before
    assert before < 100 * ev.width * ev.height


def test_factory_and_errors():
    assert {"pca", "pca-weighted", "pca-levels"} <= set(METHODS)
    assert all(issubclass(c, FlowEstimator) for c in METHODS.values())
    with pytest.raises(ConfigError, match="unknown flow method 'nope'"):
        make_estimator("nope", 10, 10)
    with pytest.raises(ConfigError, match="bad options"):
        make_estimator("pca", 10, 10, colour="red")
    with pytest.raises(ConfigError, match="pca.neighbourhood"):
        make_estimator("pca", 10, 10, pca=PcaFlowOptions(neighbourhood=4))
    with pytest.raises(ConfigError, match="pca.outlier_ratio"):
        make_estimator("pca", 10, 10, pca=PcaFlowOptions(outlier_ratio=1.0))
    for bad in (-1, 1.5):
        with pytest.raises(ConfigError, match="pca.surface_refresh_us"):
            make_estimator("pca", 10, 10, pca=PcaFlowOptions(surface_refresh_us=bad))
    with pytest.raises(ConfigError, match="sensor size"):
        make_estimator("pca", 0, 10)
    with pytest.raises(ConfigError, match="option pca must be a PcaFlowOptions"):
        make_estimator("pca", 10, 10, pca={"neighbourhood": 5})
    with pytest.raises(ConfigError, match="option activity must be an? ActivityOptions"):
        make_estimator("pca-weighted", 10, 10, activity=RefractoryOptions())
    est = make_estimator("pca", 10, 10)
    ev = EventArray.from_arrays([5, 3], [1, 1], [1, 1], [1, 1], 10, 10)
    with pytest.raises(EventFileError, match=r"event #1"):
        est.process(ev)
    with pytest.raises(ConfigError, match="EventSource or EventArray"):
        estimate_flow([1, 2, 3])
    with pytest.raises(ConfigError, match="chunk size"):
        estimate_flow(ev, chunk_events=0)


# ------------------------------------------------------------------------------- reference time
def _half_window_centroid(angle_deg, max_px, r=3):
    """Mean distance (px) behind the front of the pixels of a (2r+1)^2 window that a straight
    edge through the centre pixel has already passed, up to ``max_px`` (the age limit)."""
    n = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    dx, dy = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    d = -(dx * n[0] + dy * n[1]).ravel()
    return d[(d >= 0) & (d <= max_px)].mean()


@pytest.mark.parametrize("speed", [50.0, 200.0, 1000.0])
@pytest.mark.parametrize("angle", [30.0, 70.0, 200.0])
def test_reference_time_of_a_straight_edge_is_the_support_centroid(speed, angle):
    """The plane of a straight edge moving at ``v`` is fitted to the pixels the edge passed
    (``d`` px behind the front, fired ``d / v`` ago, up to the horizon): ``(t - t_ref) v`` is
    their mean ``d``. 7x7 window, full support: 1.64 (30 deg) to 1.67 lifetimes (70, 200 deg);
    at 50 px/s the horizon of 4 lifetimes (80 ms) cuts the support at 4 px. (Angles with exact
    wavefront ties, 0 and 45 deg, are avoided: there the stream order decides which pixels of
    the front are already in.) Border and first-edge events have less support and are left
    out; the tolerance is the integer-µs rounding of t_ref and of the event times."""
    ev, _, _ = moving_edges(64, 48, angle, speed, spacing_px=max(16.0, 0.03 * speed),
                            duration_s=min(0.5, 200 / speed), seed=1)
    r = make_estimator("pca", 64, 48).process(ev)
    lag = (ev.t - r.t_ref_us) * 1e-6 * speed                  # lifetimes
    inner = r.valid & (ev.x >= 3) & (ev.x < 61) & (ev.y >= 3) & (ev.y < 45)
    o = PcaFlowOptions()
    horizon_s = min(max(o.horizon_lifetimes / speed, o.min_horizon_us * 1e-6),
                    o.max_horizon_us * 1e-6)                  # 4 lifetimes, at least 50 ms
    want = _half_window_centroid(angle, horizon_s * speed)
    near = np.abs(lag[inner] - want) < 2e-3 + 2e-6 * speed     # 1 µs is 1e-6 * v lifetimes
    assert near.mean() > 0.75          # measured 0.80-0.93 (first edge: less support)
    assert np.median(lag[inner]) == pytest.approx(want, abs=2e-3)
    assert np.all(lag[r.valid] > 0.5)                         # measured min 0.70
    assert np.array_equal(r.t_ref_us[~r.valid], ev.t[~r.valid])


def test_reference_time_is_optional_in_results():
    ev = _streams()["edges"]
    pca = make_estimator("pca", ev.width, ev.height).process(ev)
    plane = make_estimator("plane", ev.width, ev.height).process(ev)
    assert pca.t_ref_us is not None and plane.t_ref_us is None
    assert FlowResult.concatenate([pca, pca]).t_ref_us.shape == (2 * len(ev),)
    assert FlowResult.concatenate([pca, plane]).t_ref_us is None


def _on_clock(ev: EventArray, tick_us: int) -> EventArray:
    """``ev`` with timestamps floored to a ``tick_us`` clock (many events share one)."""
    return EventArray((ev.t // tick_us) * tick_us, ev.x, ev.y, ev.p, ev.width, ev.height)


@pytest.mark.parametrize("scene, min_coverage, max_median_error", [
    ("edge 20 px/s, 50 ms clock", 0.6, 0.01),      # measured 0.89, 0.000
    ("edge 5 px/s, 1 ms clock", 0.6, 0.01),        # measured 0.81, 0.000
    ("bar <= 10 px/s, 100 ms clock", 0.5, 0.09),   # measured 0.72, 0.062
    ("edges 5 px/s along x, in step", 0.6, 0.01),  # measured 0.86, 0.000
    ("edges 5 px/s along x, 200 us jitter", 0.6, 0.01),  # measured 0.74, 0.000
])
def test_slow_scenes_get_flow_with_the_defaults(scene, min_coverage, max_median_error):
    """jAER-benchmark-like slow scenes (one event per pixel per passage, a coarse clock): with
    the fixed 50 ms horizon and 80 ms activity support none of their events got flow; the
    speed-relative horizon and the slow support time give most of them flow."""
    if scene.startswith("edge 20"):
        ev, vx, vy = moving_edges(240, 180, 0, 20, spacing_px=60, duration_s=3.0, seed=1)
        ev = _on_clock(ev, 50_000)
    elif scene.startswith("edge 5"):
        ev, vx, vy = moving_edges(240, 180, 30, 5, spacing_px=60, duration_s=6.0, seed=2)
        ev = _on_clock(ev, 1_000)
    elif scene.startswith("edges 5"):
        # four vertical edges: each column of each edge fires at once (720 events), at one
        # timestamp or within the pixels' latency jitter
        jitter = 200 if scene.endswith("jitter") else 0
        ev, vx, vy = moving_edges(240, 180, 0, 5, spacing_px=60, duration_s=6.0, seed=2,
                                  jitter_us=jitter)
    else:
        ev, vx, vy = rotating_bar(240, 180, 10 / 80.0, duration_s=8.0, seed=3)
        ev = _on_clock(ev, 100_000)
    r = estimate_flow(ev)
    assert r.valid.mean() > min_coverage
    ok = r.valid
    err = np.hypot(r.vx[ok] - vx[ok], r.vy[ok] - vy[ok]) / np.hypot(vx[ok], vy[ok])
    assert np.median(err) < max_median_error


#: The held-out sequences of edges (every scene but the edgeless ``natural`` texture).
EDGE_HELD_OUT = tuple(h for h in HELD_OUT if h[0] != "natural")


@pytest.mark.slow
@pytest.mark.parametrize("spec", EDGE_HELD_OUT, ids=lambda h: f"{h[0]}-{h[1]}-{h[2]}")
def test_defaults_on_held_out_scenes(spec):
    """The default pca on the scenes and seeds no default was chosen on (Table 2b of
    docs/results/flow.md), 1 s each: over every signal event with an estimate relative AEPE
    <= 0.15 and AAE <= 4 deg (measured 0.070-0.107, 1.06-2.42 deg), off the occlusion
    boundaries at the estimate's reference time <= 0.12 (0.029-0.062), and the speed along the
    estimate's own direction within 10 % of the true motion in the median, off and near the
    boundaries (measured 4.7-7.5 %; the truth of an event made by an edge between two surfaces
    is that edge's motion)."""
    from pcaflow.apps.flow_report import _sim_options
    from pcaflow.datasets.sim.simulator import simulate
    from pcaflow.flow import experiments as X
    scene, motion, seed, preset = spec
    sim = simulate(_sim_options(preset, scene, motion=motion, duration_s=1.0, seed=seed))
    (row,) = X.held_out_rows(sim, scene, motion, seed, preset, methods=("pca",))
    assert row.all.rel_aepe <= 0.15 and row.all.aae_deg <= 4.0
    assert row.off_edge.rel_aepe <= 0.15 and row.off_edge.aae_deg <= 4.0
    # at the time the plane describes, the lag behind a changing speed taken out
    assert row.off_edge_at_ref.rel_aepe <= 0.12 and row.off_edge_at_ref.rel_aepe < row.off_edge.rel_aepe
    assert row.own_normal_off < 0.10
    if row.near_edge is not None:
        assert row.own_normal_near < 0.10


@pytest.mark.slow
def test_defaults_on_the_edgeless_natural_texture_give_consistent_speeds():
    """The ``natural`` texture (1/f noise down to 3 px) has no edges: the estimates' directions
    are those of the structure at the neighbourhood's scale, tens of degrees from the point
    gradient the truth takes (measured mean AAE 33 deg on seed 15), but the speed along each
    estimate's own direction is the true motion's within 20 % in the median (measured 13 %)."""
    from pcaflow.apps.flow_report import _sim_options
    from pcaflow.datasets.sim.simulator import simulate
    from pcaflow.flow import experiments as X
    (spec,) = [h for h in HELD_OUT if h[0] == "natural"]
    scene, motion, seed, preset = spec
    sim = simulate(_sim_options(preset, scene, motion=motion, duration_s=1.0, seed=seed))
    (row,) = X.held_out_rows(sim, scene, motion, seed, preset, methods=("pca",))
    assert row.all.coverage > 0.02 and row.own_normal_off < 0.20
