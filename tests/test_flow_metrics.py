"""Flow metrics against hand-computed values."""

import numpy as np
import pytest

from pcaflow.flow.metrics import flow_errors, lifetime_errors, lifetime_stats


def test_flow_errors_hand_computed():
    # est (10,0) vs gt (10,0): 0 error; est (0,5) vs gt (5,0): epe sqrt(50), rel sqrt(2), 90 deg
    e = flow_errors([10, 0, 3], [0, 5, 3], [True, True, False], [10, 5, 1], [0, 0, 1])
    assert e.n == 2 and e.coverage == pytest.approx(2 / 3)
    assert e.aepe_px_s == pytest.approx(np.sqrt(50) / 2)
    assert e.rel_aepe == pytest.approx((np.sqrt(50) / 2) / 7.5)  # AEPE / mean |gt|
    assert e.median_rel_aepe == pytest.approx(np.sqrt(2) / 2)
    assert e.aae_deg == pytest.approx(45.0)
    # speeds 10 vs 10 and 5 vs 5: the magnitude is exact although one direction is 90 deg off
    assert e.rel_magnitude == 0.0 and e.median_rel_magnitude == 0.0


def test_relative_magnitude_error_hand_computed():
    # speeds 12 vs 10 (same direction) and 3 vs 5 (opposite direction): ||u|-|gt|| = 2, 2
    e = flow_errors([12, -3], [0, 0], [True, True], [10, 5], [0, 0])
    assert e.rel_magnitude == pytest.approx(2 / 7.5) and e.rel_magnitude_std == pytest.approx(0.0)
    assert e.median_rel_magnitude == pytest.approx((0.2 + 0.4) / 2)
    # the end-point error is bounded below by |gt| sin(angle): never below the magnitude error
    assert e.rel_aepe >= e.rel_magnitude


def test_flow_errors_ignore_nan_and_zero_gt():
    e = flow_errors([np.nan, 1.0, 2.0], [0, 0, 0], [True, True, True], [1, 0, -2], [0, 0, 0])
    assert e.n == 1 and e.aae_deg == pytest.approx(180.0) and e.rel_aepe == pytest.approx(2.0)


def test_lifetime_stats_max_bin_and_share():
    lt = np.array([5.32, 5.36, 5.38, 7.0, 12.0]) * 1e-3
    s = lifetime_stats(lt, np.ones(5, bool), bin_ms=0.1, true_ms=6.0)
    assert s.max_bin_ms == pytest.approx(5.35) and s.share == pytest.approx(3 / 5)
    assert s.rel_error_of_max_bin == pytest.approx(0.65 / 6.0)


def test_lifetime_errors():
    r = lifetime_errors([0.01, 0.02, np.nan], [True, True, True], [0.01, 0.01, 0.01])
    assert r["n"] == 2 and r["mean_rel"] == pytest.approx(0.5) and r["median_rel"] == pytest.approx(0.5)


def test_accuracy_table_scores_pca_also_at_its_reference_time():
    """With ``gt_normal_at``, the PCA family is scored against the ground truth at ``t_ref_us``
    too; a ground truth that does not change in time gives the same errors at both times, and a
    method without a reference time (lk) gets none."""
    from pcaflow.datasets.sim.simulator import SimulatorOptions, simulate
    from pcaflow.flow.experiments import accuracy_table
    sim = simulate(SimulatorOptions(scene="checkerboard", motion="translation", duration_s=0.15,
                                    seed=0, width=120, height=90))
    seen = []

    def constant(t_us, index):
        seen.append((np.asarray(t_us).copy(), np.asarray(index).copy()))
        return sim.normal_flow_px_s[index]

    rows, runs = accuracy_table(sim.events, sim.normal_flow_px_s, sim.flow_px_s, sim.lifetime_s,
                                methods=("pca", "lk"), repeats=1, signal=~sim.is_noise,
                                gt_normal_at=constant)
    pca, lk = rows
    assert lk.vs_normal_at_ref is None and pca.vs_normal_at_ref is not None
    assert pca.vs_normal.n > 1000
    assert pca.vs_normal_at_ref == pca.vs_normal
    t_us, index = seen[0]
    r = runs["pca"].result
    np.testing.assert_array_equal(index, np.flatnonzero(r.valid & ~sim.is_noise))
    np.testing.assert_array_equal(t_us, r.t_ref_us[index])
    assert np.all(t_us < sim.events.t[index])       # the support lies behind the edge
    # against the true motion at t_ref the speed error is smaller: the plane describes the edge
    # over its support, behind the event (measured here 0.114 at the event's time, 0.098 at t_ref)
    rows, _ = accuracy_table(sim.events, sim.normal_flow_px_s, sim.flow_px_s, sim.lifetime_s,
                             methods=("pca",), repeats=1, signal=~sim.is_noise,
                             gt_normal_at=sim.normal_flow_at)
    assert rows[0].vs_normal_at_ref.rel_magnitude < rows[0].vs_normal.rel_magnitude


def test_density_mode_finds_the_peak_of_the_density():
    """The kernel density mode (Silverman's bandwidth): the centre of one Gaussian, the
    narrower and denser of two, the value of a constant sample, NaN for fewer than two."""
    from pcaflow.flow.metrics import density_mode
    rng = np.random.default_rng(3)
    assert abs(density_mode(rng.normal(12.0, 0.8, 30_000)) - 12.0) < 0.15
    mixed = np.concatenate([rng.normal(5.0, 1.0, 7_000), rng.normal(9.0, 0.2, 3_000)])
    assert abs(density_mode(mixed) - 9.0) < 0.1
    assert density_mode(np.full(10, 6.5)) == 6.5
    assert np.isnan(density_mode([1.0])) and np.isnan(density_mode([]))
