"""Regularized PCA flow (paper §4.3, Algorithm 2): weighted active flow (eq. (13)) and multiple
levels; kernels vs references, chunking, measured accuracy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from naive_flow import (merge, moving_edges, naive_levels, naive_weighted, rotating_bar,
                        uniform_noise)
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError
from pcaflow.flow.estimator import make_estimator
from pcaflow.flow.options import LevelsOptions, PcaFlowOptions, WeightedOptions
from pcaflow.flow.result import FlowResult, Reason


def _streams():
    a, _, _ = moving_edges(36, 28, 20, 250, spacing_px=14, duration_s=0.2, jitter_us=150, seed=1)
    b, _, _ = rotating_bar(36, 28, 6.0, duration_s=0.2, jitter_us=100, seed=2)
    noise = uniform_noise(36, 28, 1e4, 0.2, seed=3)
    return {"edges": a, "rotating+noise": merge(b, noise)[0]}


def _refired_edges():
    """Slow edges (100 px/s) whose every event fires again 25 ms later (a burst)."""
    a, _, _ = moving_edges(36, 28, 20, 100, spacing_px=14, duration_s=0.3, jitter_us=150, seed=1)
    return merge(a, EventArray(a.t + 25_000, a.x, a.y, a.p, a.width, a.height))[0]


@pytest.mark.parametrize("method", ["pca-weighted", "pca-levels"])
def test_surface_refresh_matches_reference(method):
    ev = _refired_edges()
    o = PcaFlowOptions(surface_refresh_us=40_000, max_eigen_ratio=0.05, refit_inliers=True)
    r = make_estimator(method, ev.width, ev.height, pca=o).process(ev)
    naive = naive_weighted(ev, o, WeightedOptions()) if method == "pca-weighted" else \
        naive_levels(ev, o, LevelsOptions())
    _assert_same(r, naive, ev)
    assert (r.reason == Reason.FILTERED_REFRACTORY).sum() > 0.3 * len(ev)
    half = len(ev) // 2
    est = make_estimator(method, ev.width, ev.height, pca=o)
    parts = FlowResult.concatenate([est.process(ev[:half]), est.process(ev[half:])])
    np.testing.assert_array_equal(parts.vx, r.vx)
    np.testing.assert_array_equal(parts.reason, r.reason)
    np.testing.assert_array_equal(parts.t_ref_us, r.t_ref_us)


def _assert_same(result: FlowResult, ref, events: EventArray, rtol=1e-9):
    vx, vy, life, reason, t_ref = ref
    assert np.array_equal(result.reason, reason)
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
    np.testing.assert_allclose(result.lifetime_s[ok], 1 / np.hypot(result.vx[ok], result.vy[ok]),
                               rtol=1e-12)


@pytest.mark.parametrize("name", ["edges", "rotating+noise"])
@pytest.mark.parametrize("weighted", [
    WeightedOptions(),
    WeightedOptions(neighbourhood=3, min_dt_us=300, max_age_us=20_000),
    WeightedOptions(fill_invalid=True),
    WeightedOptions(orientation_power=4.0),
    WeightedOptions(orientation_power=0.0, fill_invalid=True),
    WeightedOptions(orientation_power=2.0, fill_invalid=True),
])
def test_weighted_kernel_matches_reference(name, weighted):
    ev = _streams()[name]
    r = make_estimator("pca-weighted", ev.width, ev.height, weighted=weighted).process(ev)
    _assert_same(r, naive_weighted(ev, PcaFlowOptions(), weighted), ev)
    if weighted.fill_invalid and name == "rotating+noise":
        assert (r.reason == Reason.NO_REGULARIZATION_SUPPORT).any()


#: the adaptive planarity limit with a short window, well above its floor on these streams
ADAPTIVE = PcaFlowOptions(max_eigen_ratio=0.002, eigen_ratio_factor=3.0, eigen_ratio_window=40)


@pytest.mark.parametrize("name", ["edges", "rotating+noise"])
@pytest.mark.parametrize("method", ["pca-weighted", "pca-levels"])
def test_adaptive_planarity_matches_reference(name, method):
    """Each PCA fit of the regularized kernels has its window: one for the weighted flow's,
    one per neighbourhood size for the levels'."""
    ev = _streams()[name]
    r = make_estimator(method, ev.width, ev.height, pca=ADAPTIVE).process(ev)
    naive = naive_weighted(ev, ADAPTIVE, WeightedOptions()) if method == "pca-weighted" else \
        naive_levels(ev, ADAPTIVE, LevelsOptions())
    _assert_same(r, naive, ev)
    fixed = make_estimator(method, ev.width, ev.height, pca=dataclasses.replace(
        ADAPTIVE, eigen_ratio_factor=0.0)).process(ev)
    if name == "rotating+noise":
        assert not np.array_equal(r.reason, fixed.reason)


@pytest.mark.parametrize("name", ["edges", "rotating+noise"])
@pytest.mark.parametrize("levels, pca", [
    (LevelsOptions(), PcaFlowOptions()),
    (LevelsOptions(min_valid_levels=1), PcaFlowOptions()),
    (LevelsOptions(sizes=(9, 3, 7), min_valid_levels=3), PcaFlowOptions(outlier_ratio=0.6)),
    (LevelsOptions(sizes=(7,)), PcaFlowOptions(time_scale_px_s=300.0)),
])
def test_levels_kernel_matches_reference(name, levels, pca):
    ev = _streams()[name]
    r = make_estimator("pca-levels", ev.width, ev.height, pca=pca, levels=levels).process(ev)
    _assert_same(r, naive_levels(ev, pca, levels), ev)


def test_single_level_equals_plain_pca():
    ev = _streams()["rotating+noise"]
    a = make_estimator("pca", ev.width, ev.height).process(ev)
    b = make_estimator("pca-levels", ev.width, ev.height,
                       levels=LevelsOptions(sizes=(7,))).process(ev)
    np.testing.assert_array_equal(a.reason, b.reason)
    np.testing.assert_allclose(b.vx[b.valid], a.vx[a.valid], rtol=1e-13)


@pytest.mark.parametrize("method", ["pca-weighted", "pca-levels"])
def test_chunking_does_not_change_the_result(method):
    ev = _streams()["rotating+noise"]
    est = make_estimator(method, ev.width, ev.height)
    whole = est.process(ev)
    rng = np.random.default_rng(11)
    for _ in range(3):
        cuts = np.sort(rng.choice(np.arange(1, len(ev)), size=25, replace=False))
        est.reset()
        got = FlowResult.concatenate([est.process(ev[a:b])
                                      for a, b in zip([0, *cuts], [*cuts, len(ev)])])
        for f in ("vx", "vy", "lifetime_s", "reason", "t_ref_us"):
            np.testing.assert_array_equal(getattr(got, f), getattr(whole, f))


def _errors(method, speed, **options):
    ev, vx, vy = moving_edges(64, 48, 30.0, speed, spacing_px=max(16.0, 0.03 * speed),
                              duration_s=min(0.5, 200 / speed), jitter_us=100, seed=4)
    r = make_estimator(method, 64, 48, **options).process(ev)
    ok = r.valid
    return ok.mean(), (np.hypot(r.vx - vx, r.vy - vy) / speed)[ok].mean()


@pytest.mark.parametrize("speed", [200.0, 1000.0])
def test_regularizations_reduce_the_error_on_jittered_edges(speed):
    """Measured mean relative errors (100 µs jitter) at 200 / 1000 px/s: pca 0.00385 / 0.0192,
    weighted 0.00239 / 0.0115, levels 0.00376 / 0.0187 (same density, 89-90 %)."""
    dens, plain = _errors("pca", speed)
    w_dens, weighted = _errors("pca-weighted", speed)
    l_dens, levels = _errors("pca-levels", speed)
    assert w_dens == dens                       # only accepted planes are regularized
    assert weighted < 0.7 * plain
    assert levels < 0.99 * plain
    assert l_dens > 0.88


def test_weighted_narrows_the_stripes_lifetime_distribution():
    """Paper §5.3: weighted PCA gives the thinnest lifetime distribution. Measured on the
    simulated stripes (6 ms and 12 ms lifetimes): interquartile range 0.24 -> 0.17 ms and
    2.4 -> 1.6 ms."""
    sim = pytest.importorskip("pcaflow.datasets.sim.simulator")
    res = sim.simulate(sim.SimulatorOptions(scene="stripes", duration_s=0.6, seed=2))
    ev = res.events
    lives = {m: make_estimator(m, ev.width, ev.height).process(ev) for m in ("pca", "pca-weighted")}
    for band in res.scene_info["bands"]:
        sel = ~res.is_noise & (np.abs(res.lifetime_s - band["lifetime_s"]) < 1e-6)
        iqr = {}
        for m, r in lives.items():
            lt = r.lifetime_s[sel & r.valid]
            iqr[m] = np.subtract(*np.percentile(lt, [75, 25]))
        assert iqr["pca-weighted"] < 0.8 * iqr["pca"]


@pytest.mark.parametrize("method, options", [
    ("pca-weighted", dict(weighted=WeightedOptions(neighbourhood=4))),
    ("pca-weighted", dict(weighted=WeightedOptions(min_dt_us=0))),
    ("pca-levels", dict(levels=LevelsOptions(sizes=(5, 5, 7)))),
    ("pca-levels", dict(levels=LevelsOptions(sizes=(5, 8)))),
    ("pca-levels", dict(levels=LevelsOptions(sizes=(7,), min_valid_levels=2))),
])
def test_bad_options_raise_config_error(method, options):
    with pytest.raises(ConfigError, match="option"):
        make_estimator(method, 10, 10, **options)
