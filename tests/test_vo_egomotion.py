"""Ego-motion from normal flow (vo/egomotion.py, vo/egomotion_solvers.py) on synthetic normal
flow from known motion: accuracy, robustness, degeneracy flags, covariance consistency (Monte
Carlo), the planar and depth-scale trackers over sequences, and the window's relative pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pcaflow.errors import ConfigError
from pcaflow.vo import egomotion_solvers as S
from pcaflow.vo import motion_field as mf
from pcaflow.vo.egomotion import (DepthScaleTracker, EgoMotionOptions, EgoReason, MotionPrior,
                                  PlanarTracker, estimate_window, grid_cell_keys, relative_pose)

OMEGA = np.array([0.3, -0.5, 0.8])          # rad/s
V = np.array([0.4, 0.1, 1.0])               # m/s
T_DIR = V / np.linalg.norm(V)
PLANE_N = np.array([0.2, -0.6, 0.7]) / np.linalg.norm([0.2, -0.6, 0.7])
PLANE_D = 1.5                               # m
NOISE = dict(magnitude_noise=0.03, direction_noise_rad=0.03)   # 1/s, rad


def _opts(solver, **kw):
    return EgoMotionOptions(solver=solver, **kw)


def _run(d, opts, **kw):
    return estimate_window(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us, opts, **kw)


def _plane_points(rng, n):
    x, y = mf.random_image_points(rng, n)
    rho = mf.plane_inverse_depth(x, y, PLANE_N, PLANE_D)
    keep = rho > 0
    return x[keep], y[keep], rho[keep]


def _random_depth_points(rng, n, cell=EgoMotionOptions().cell_size_n):
    """Random inverse depth per image cell of the general solver's size (depth uniform in
    1..5 m): the general model."""
    x, y = mf.random_image_points(rng, n)
    keys, inv = np.unique(grid_cell_keys(x, y, cell), return_inverse=True)
    return x, y, 1.0 / rng.uniform(1.0, 5.0, len(keys))[inv]


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                              -1, 1))))


def _nearest_candidate(est, normal):
    return max(est.plane_candidates, key=lambda c: float(c.normal @ normal))


def _mc_consistency(errors, covs):
    """Mean Mahalanobis distance per dimension (1 if consistent) and per-component ratios of
    empirical to predicted standard deviation."""
    errors, covs = np.asarray(errors), np.asarray(covs)
    maha = np.mean([e @ np.linalg.solve(c, e) for e, c in zip(errors, covs)]) / errors.shape[1]
    std_ratio = np.sqrt(np.mean(errors ** 2, axis=0) / np.mean(np.diagonal(covs, 0, 1, 2), 0))
    return maha, std_ratio


# -- rotation only ---------------------------------------------------------------------------
def test_rotation_noise_free_is_exact():
    rng = np.random.default_rng(0)
    x, y = mf.random_image_points(rng, 500)
    d = mf.synthetic_normal_flow(rng, x, y, 0.0, np.zeros(3), OMEGA)
    for loss in ("cauchy", "huber", "none"):
        est = _run(d, _opts("rotation", robust_loss=loss))
        assert est.valid and est.reason == EgoReason.OK
        assert np.linalg.norm(est.omega_rad_s - OMEGA) < 1e-9 * np.linalg.norm(OMEGA)
        assert est.covariance.shape == (3, 3) and est.n_inliers == 500


@pytest.mark.parametrize("loss", ["cauchy", "huber"])
def test_rotation_noise_accuracy_and_covariance_monte_carlo(loss):
    rng = np.random.default_rng(1)
    x, y = mf.random_image_points(rng, 2000)
    errors, covs = [], []
    for _ in range(80):
        d = mf.synthetic_normal_flow(rng, x, y, 0.0, np.zeros(3), OMEGA, **NOISE)
        est = _run(d, _opts("rotation", robust_loss=loss))
        assert est.valid
        errors.append(est.omega_rad_s - OMEGA)
        covs.append(est.covariance)
    maha, std_ratio = _mc_consistency(errors, covs)
    assert 1 / 1.5 < maha < 1.5
    assert np.all((std_ratio > 1 / 1.5) & (std_ratio < 1.5)), std_ratio
    # measured: RMS error 0.0010-0.0022 rad/s per axis (0.26 % of |omega|) at this noise
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert np.all(rms < 0.004) and np.linalg.norm(rms) < 0.005 * np.linalg.norm(OMEGA)


def test_rotation_tolerates_20_percent_outliers_where_least_squares_does_not():
    rng = np.random.default_rng(2)
    x, y = mf.random_image_points(rng, 2000)
    errors, covs = [], []
    for _ in range(40):
        d = mf.synthetic_normal_flow(rng, x, y, 0.0, np.zeros(3), OMEGA, outlier_fraction=0.2,
                                     **NOISE)
        est = _run(d, _opts("rotation"))
        assert est.valid
        errors.append(est.omega_rad_s - OMEGA)
        covs.append(est.covariance)
        # ~6 % of the random outliers fall within 3 sigma of the model by chance:
        # measured recall 0.91-0.98, precision 0.978-0.995 over these 40 windows
        recall = np.mean(~est.inliers[d.outlier])
        precision = np.mean(~d.outlier[est.inliers])
        assert recall > 0.88 and precision > 0.97
    maha, std_ratio = _mc_consistency(errors, covs)
    assert 1 / 1.5 < maha < 1.5 and np.all(std_ratio < 1.5)
    ls = _run(d, _opts("rotation", robust_loss="none"))
    assert (np.linalg.norm(ls.omega_rad_s - OMEGA)
            > 5 * np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))


# -- degenerate windows ----------------------------------------------------------------------
def _assert_failed(est, reason):
    assert not est.valid and est.reason == reason, (est.reason, est.detail)
    assert est.detail
    assert np.all(np.isnan(est.omega_rad_s)) and np.all(np.isnan(est.covariance))


@pytest.mark.parametrize("solver", ["rotation", "planar", "general"])
def test_too_few_events_and_parallel_directions_are_flagged(solver):
    rng = np.random.default_rng(3)
    x, y, rho = _plane_points(rng, 3000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA)
    few = _run(mf.SyntheticNormalFlow(*(getattr(d, f.name)[:40] for f in
                                        dataclasses.fields(d))), _opts(solver))
    _assert_failed(few, EgoReason.TOO_FEW_EVENTS)
    assert few.inliers.shape == (40,) and not few.inliers.any()
    # one gradient direction (+-3 deg): an aperture problem over the whole window
    th = rng.uniform(-0.05, 0.05, len(x))
    ux, uy = d.ux, d.uy
    m = np.cos(th) * ux + np.sin(th) * uy
    par = estimate_window(x, y, m * np.cos(th), m * np.sin(th), d.t_us, _opts(solver))
    _assert_failed(par, EgoReason.PARALLEL_DIRECTIONS)


def test_non_finite_rows_are_skipped():
    rng = np.random.default_rng(4)
    x, y = mf.random_image_points(rng, 600)
    d = mf.synthetic_normal_flow(rng, x, y, 0.0, np.zeros(3), OMEGA)
    vx = d.vx_n.copy()
    vx[::3] = np.nan
    est = estimate_window(d.xn, d.yn, vx, d.vy_n, d.t_us, _opts("rotation"))
    assert est.valid and est.n_events == 400 and not est.inliers[::3].any()
    assert np.linalg.norm(est.omega_rad_s - OMEGA) < 1e-9
    assert np.isnan(vx[0])      # the caller's array is untouched


def test_ill_conditioned_geometry_is_flagged():
    rng = np.random.default_rng(5)
    # all events at almost one image point: B(x) has rank 2, omega has 3 unknowns
    x = 0.2 + 1e-6 * rng.standard_normal(500)
    y = -0.1 + 1e-6 * rng.standard_normal(500)
    d = mf.synthetic_normal_flow(rng, x, y, 0.0, np.zeros(3), OMEGA)
    _assert_failed(_run(d, _opts("rotation")), EgoReason.ILL_CONDITIONED)
    # planar flow from events on one image line: x and y columns are dependent
    x = rng.uniform(-0.5, 0.5, 800)
    y = 0.3 * x + 0.1
    d = mf.synthetic_normal_flow(rng, x, y, mf.plane_inverse_depth(x, y, PLANE_N, PLANE_D), V,
                                 OMEGA)
    _assert_failed(_run(d, _opts("planar")), EgoReason.ILL_CONDITIONED)


@pytest.mark.parametrize("solver", ["planar", "general"])
def test_zero_translation_is_flagged_and_omega_still_given(solver):
    rng = np.random.default_rng(6)
    x, y, rho = _plane_points(rng, 3000) if solver == "planar" else _random_depth_points(rng, 3000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, np.zeros(3), OMEGA, **NOISE)
    est = _run(d, _opts(solver))
    assert not est.valid and est.reason == EgoReason.TRANSLATION_UNOBSERVABLE and est.omega_valid
    assert np.all(np.isnan(est.v))
    err = est.omega_rad_s - OMEGA
    assert err @ np.linalg.solve(est.omega_covariance, err) < 16.3   # chi2(3) at 0.999
    with pytest.raises(ValueError, match="TRANSLATION_UNOBSERVABLE"):
        relative_pose(est)


def _translation_share(d, rho, v):
    """RMS translational over rotational normal flow of the true motion at the window's points."""
    s = np.hypot(d.vx_n, d.vy_n)
    c, b = mf.normal_flow_rows(d.xn, d.yn, d.vx_n / s, d.vy_n / s)
    return float(np.sqrt(np.sum((rho * (c @ v)) ** 2) / np.sum((b @ OMEGA) ** 2)))


@pytest.mark.parametrize("solver", ["planar", "general"])
def test_model_selection_takes_rotation_where_the_translation_is_too_small_to_tell(solver):
    """Nearly noise-free, a translation whose flow is 5 % of the rotational one passes the
    F-test but not a size test of min_translation_share 0.15: the window is a rotation; at
    40 % it is the translating model; with the size test off (0, the default) the F-test
    alone decides."""
    rng = np.random.default_rng(16)
    x, y, rho = _plane_points(rng, 3000) if solver == "planar" else _random_depth_points(rng, 3000)
    noise = dict(magnitude_noise=0.002, direction_noise_rad=0.002)
    for share, rotation in ((0.05, True), (0.4, False)):
        probe = mf.synthetic_normal_flow(np.random.default_rng(1), x, y, rho, V, OMEGA)
        v = V * share / _translation_share(probe, rho, V)
        d = mf.synthetic_normal_flow(rng, x, y, rho, v, OMEGA, **noise)
        assert abs(_translation_share(d, rho, v) - share) < 0.02
        est = _run(d, _opts(solver, min_translation_share=0.15))
        assert est.omega_valid
        if rotation:
            assert not est.valid and est.reason == EgoReason.TRANSLATION_UNOBSERVABLE
            assert "translational flow" in est.detail and est.translation_F > 30
            # the rotation-only model absorbs the small translation into omega
            assert np.linalg.norm(est.omega_rad_s - OMEGA) < 0.1 * np.linalg.norm(OMEGA)
            off = _run(d, _opts(solver))
            assert EgoMotionOptions().min_translation_share == 0.0
            assert off.valid and off.reason == EgoReason.OK
        else:
            assert est.valid and est.reason == EgoReason.OK
            omega = (_nearest_candidate(est, PLANE_N).omega_rad_s if solver == "planar"
                     else est.omega_rad_s)   # (planar: the true one of its two candidates)
            assert np.linalg.norm(omega - OMEGA) < 0.01 * np.linalg.norm(OMEGA)


# -- planar scene ----------------------------------------------------------------------------
def test_decompose_planar_returns_the_true_and_the_swapped_solution():
    rng = np.random.default_rng(7)
    for _ in range(20):
        omega, w = rng.normal(size=3), rng.normal(size=3)
        N = rng.normal(size=3)
        N /= np.linalg.norm(N)
        M = mf.planar_matrix(omega, w, N) + rng.normal() * np.eye(3)
        sols = S.decompose_planar(M)
        assert len(sols) == 4
        for om, ww, NN in sols:     # every solution reproduces M up to lambda I
            assert np.allclose(mf.planar_params(mf.planar_matrix(om, ww, NN)),
                               mf.planar_params(M), atol=1e-9)
        err = min(np.linalg.norm(np.concatenate([om - omega, ww - w, NN - N]))
                  for om, ww, NN in sols)
        assert err < 1e-9
        swapped = min(np.linalg.norm(np.concatenate([ww - np.linalg.norm(w) * N,
                                                     NN - w / np.linalg.norm(w)]))
                      for om, ww, NN in sols)
        assert swapped < 1e-9


def test_planar_noise_free_recovers_omega_v_over_d_and_normal():
    rng = np.random.default_rng(8)
    x, y, rho = _plane_points(rng, 2000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA)
    est = _run(d, _opts("planar"))
    assert est.valid and est.ambiguous and len(est.plane_candidates) == 2
    assert est.v_units == "per_plane_distance" and est.covariance.shape == (6, 6)
    c = _nearest_candidate(est, PLANE_N)
    assert np.linalg.norm(c.omega_rad_s - OMEGA) < 1e-8
    assert np.linalg.norm(c.v_over_d - V / PLANE_D) < 1e-8
    assert np.linalg.norm(c.normal - PLANE_N) < 1e-8
    other = [k for k in est.plane_candidates if k is not c][0]   # normal along the velocity
    assert np.linalg.norm(other.normal - T_DIR) < 1e-8
    # a prior normal puts the right candidate first
    est = _run(d, _opts("planar"), prior=MotionPrior(plane_normal=PLANE_N + 0.1))
    assert np.linalg.norm(est.plane_normal - PLANE_N) < 1e-8


def test_planar_noise_and_outliers_covariance_monte_carlo():
    rng = np.random.default_rng(9)
    x, y, rho = _plane_points(rng, 2400)
    errors, covs, nerr = [], [], []
    for _ in range(60):
        d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, outlier_fraction=0.2, **NOISE)
        est = _run(d, _opts("planar"))
        assert est.valid
        c = _nearest_candidate(est, PLANE_N)
        errors.append(np.concatenate([c.omega_rad_s - OMEGA, c.v_over_d - V / PLANE_D]))
        covs.append(c.covariance)
        nerr.append(_angle_deg(c.normal, PLANE_N))
    maha, std_ratio = _mc_consistency(errors, covs)
    assert 1 / 1.5 < maha < 1.5
    assert np.all((std_ratio > 1 / 1.5) & (std_ratio < 1.5)), std_ratio
    # measured: RMS 0.004-0.010 per component (1/s); normal error median 1.0 deg, 90 % 1.7 deg
    assert np.all(np.sqrt(np.mean(np.square(errors), axis=0)) < 0.015)
    assert np.percentile(nerr, 90) < 2.0


def _plane_sequence(rng, n_windows, dt, omega, v, outliers=0.1):
    """Camera with a constant body twist over a floor-like plane; windows of dt seconds."""
    N_w = np.array([0.0, -1.0, 0.3]) / np.linalg.norm([0.0, -1.0, 0.3])
    d_w = 1.2
    for k in range(n_windows):
        R, p = mf.se3_exp(omega, v, (k + 0.5) * dt)
        N_c, d_c = R.T @ N_w, d_w - N_w @ p
        x, y = mf.random_image_points(rng, 2500)
        rho = mf.plane_inverse_depth(x, y, N_c, d_c)
        keep = rho > 0
        yield (mf.synthetic_normal_flow(rng, x[keep], y[keep], rho[keep], v, omega,
                                        t0_us=10_000_000 + round(k * dt * 1e6),
                                        duration_us=round(dt * 1e6),
                                        outlier_fraction=outliers, **NOISE), N_c, d_c)


def test_planar_tracker_picks_the_true_plane_and_keeps_one_scale():
    rng = np.random.default_rng(10)
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    tracker = PlanarTracker()
    scale_v, scale_d, normal_err = [], [], []
    windows, ests = list(_plane_sequence(rng, 10, 0.05, omega, v)), []
    for k, (d, N_c, d_c) in enumerate(windows):
        est = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
        assert est.valid and est.v_units == "scaled"
        if k == 0:
            assert est.ambiguous and not tracker.resolved
        ests.append(est)
        for u, e in tracker.take_revisions().items():    # windows given to the loser
            ests[u] = e
    last = est
    for k, ((d, N_c, d_c), est) in enumerate(zip(windows, ests)):
        if k == 0:
            continue
        u = est.v / np.linalg.norm(est.v)
        scale_v.append((np.linalg.norm(est.v) / np.linalg.norm(v),
                        np.sqrt(u @ est.covariance[3:, 3:] @ u) / np.linalg.norm(v)))
        scale_d.append(est.plane_distance / d_c)
        normal_err.append(_angle_deg(est.plane_normal, N_c))
        assert np.linalg.norm(est.omega_rad_s - omega) < 0.02
    assert tracker.resolved and not last.ambiguous
    assert max(normal_err) < 2.0
    # one global scale: distance units are the initial distance 1 vs the true ~1.19 m;
    # measured spread of the distance scale over 9 windows: 0.1 %; each window's speed is off
    # that scale by its own noise only (measured 1.2 % sd per window, predicted 1.1 %)
    scale = np.mean(scale_d)
    assert np.ptp(scale_d) / scale < 0.01
    z = [(s - scale) / sd for s, sd in scale_v]
    assert np.max(np.abs(z)) < 3.5 and 0.3 < np.std(z) < 2.0, z


def test_planar_tracker_revises_the_windows_it_gave_the_dropped_hypothesis():
    """While both hypotheses of the two-fold ambiguity live, each window returns the better
    score's estimate; once one is dropped the survivor's estimates of those windows come back
    as revisions, so every window ends up on the surviving (true) branch."""
    rng = np.random.default_rng(10)
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    tracker = PlanarTracker()
    returned, revised, resolved_at = {}, {}, None
    for k, (d, N_c, d_c) in enumerate(_plane_sequence(rng, 10, 0.05, omega, v)):
        u = tracker.n_updates
        returned[u] = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
        if tracker.resolved and resolved_at is None:
            resolved_at = k
        revised.update(tracker.take_revisions())
    revised.update(tracker.finish())
    assert resolved_at is not None and resolved_at >= 1 and revised   # some were revised
    assert all(u < resolved_at for u in revised)
    final = {u: revised.get(u, e) for u, e in returned.items()}
    for u, e in final.items():
        assert np.linalg.norm(e.omega_rad_s - omega) < 0.02, u
    # the first window's two candidates are far apart: the false one is off by far more
    cands = returned[0].plane_candidates
    assert len(cands) == 2 and max(np.linalg.norm(c.omega_rad_s - omega) for c in cands) > 0.1


def test_planar_tracker_one_window_cannot_settle_the_branch():
    """``max_step_chi2`` bounds what one window adds to a hypothesis' score: with the bound at
    4 and ``resolve_chi2`` 9, no single window decides; ``finish`` settles in favour of the
    better score and returns the revisions."""
    rng = np.random.default_rng(10)
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    seq = list(_plane_sequence(rng, 3, 0.05, omega, v))
    tracker = PlanarTracker(max_step_chi2=4.0)
    for d, _, _ in seq[:2]:
        tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
    assert not tracker.resolved                     # 2 windows: score gap <= 4 < 9
    tracker.finish()
    assert tracker.resolved and tracker.take_revisions() == {}
    with pytest.raises(ConfigError):
        PlanarTracker(max_step_chi2=0.0)


def test_planar_tracker_tracked_normal():
    """``normal_gain``: the tracked normal averages the windows' noisy normals (measured here:
    mean error 0.51 -> 0.22 deg over 17 windows) and the twist refitted with it stays as good
    (direction of v 0.405 -> 0.405 deg, omega unchanged); the gain is validated."""
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    errors = {}
    for g in (0.0, 0.1):
        windows = list(_plane_sequence(np.random.default_rng(10), 20, 0.05, omega, v))
        tracker, ests = PlanarTracker(normal_gain=g), []
        for d, _, _ in windows:
            ests.append(tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us))
            for u, e in tracker.take_revisions().items():
                ests[u] = e
        assert tracker.resolved and all(e.valid for e in ests)
        after = list(zip(ests, windows))[3:]
        errors[g] = (np.mean([_angle_deg(e.plane_normal, N) for e, (_, N, _) in after]),
                     np.mean([_angle_deg(e.v, v) for e, _ in after]))
        assert max(np.linalg.norm(e.omega_rad_s - omega) for e, _ in after) < 0.02
        for e, _ in after:     # a covariance for every refitted window
            assert np.all(np.isfinite(e.covariance)) and np.all(np.linalg.eigvalsh(e.covariance) > 0)
    assert errors[0.1][0] < 0.6 * errors[0.0][0]
    assert errors[0.1][1] < 1.05 * errors[0.0][1]
    for bad in (-0.1, 1.0, "x"):
        with pytest.raises(ConfigError, match="normal_gain"):
            PlanarTracker(normal_gain=bad)


def test_planar_tracker_with_a_known_normal_is_resolved_at_once_and_metric():
    rng = np.random.default_rng(11)
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    seq = _plane_sequence(rng, 3, 0.05, omega, v)
    d, N_c, d_c = next(seq)
    tracker = PlanarTracker(distance=d_c, normal=N_c + 0.05)
    est = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
    assert tracker.resolved and not est.ambiguous
    # a degenerate window in between is reported and leaves the state to the motion model
    bad = tracker.update(d.xn[:30], d.yn[:30], d.vx_n[:30], d.vy_n[:30], d.t_us[:30] + 50_000)
    assert not bad.valid and bad.reason == EgoReason.TOO_FEW_EVENTS and tracker.resolved
    for d, N_c, d_c in seq:
        est = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
    assert abs(est.plane_distance / d_c - 1) < 0.01
    assert np.linalg.norm(est.v - v) < 0.03 * np.linalg.norm(v)


# -- general scene ---------------------------------------------------------------------------
def test_general_noise_free_random_depth_scene():
    rng = np.random.default_rng(12)
    x, y, rho = _random_depth_points(rng, 3000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA)
    est = _run(d, _opts("general"))
    assert est.valid and est.v_units == "direction" and est.covariance.shape == (6, 6)
    assert _angle_deg(est.translation_direction, T_DIR) < 1e-4
    assert np.linalg.norm(est.omega_rad_s - OMEGA) < 1e-6
    cells = est.cells
    truth = np.array([rho[np.flatnonzero(grid_cell_keys(x, y, EgoMotionOptions().cell_size_n) == k)[0]]
                      for k in cells.key])
    assert np.allclose(cells.inverse_depth, truth * np.linalg.norm(V), rtol=1e-5)


def test_general_noisy_with_20_percent_outliers():
    rng = np.random.default_rng(13)
    x, y, rho = _random_depth_points(rng, 4000)
    t_err, w_err = [], []
    for _ in range(3):
        d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, outlier_fraction=0.2, **NOISE)
        est = _run(d, _opts("general"))
        assert est.valid and est.translation_F > 10
        t_err.append(_angle_deg(est.translation_direction, T_DIR))
        w_err.append(np.linalg.norm(est.omega_rad_s - OMEGA))
        sd_t = np.degrees(np.sqrt(np.trace(est.covariance[3:, 3:])))
        assert t_err[-1] < 4 * sd_t + 0.05
    # measured: 0.43-0.98 deg and 0.005-0.006 rad/s
    assert max(t_err) < 1.5 and max(w_err) < 0.01
    ls = _run(d, _opts("general", robust_loss="none"))   # least squares breaks down
    assert not ls.valid or _angle_deg(ls.translation_direction, T_DIR) > 2 * max(t_err)
    assert np.linalg.norm(ls.omega_rad_s - OMEGA) > 5 * max(w_err)



def test_general_fits_the_rate_of_the_angular_velocity():
    """A rotation that changes over the window (2 rad/s^2, as the simulator's 6-DoF motion):
    exact with the rate fitted; a constant twist turns it into rotation error."""
    rng = np.random.default_rng(18)
    x, y, rho = _random_depth_points(rng, 3000)
    order = np.argsort(x)         # times in x order, as under an edge sweeping the image
    x, y, rho = x[order], y[order], rho[order]
    alpha = np.array([1.2, -1.0, 1.3])
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, omega_rate=alpha)
    est = _run(d, _opts("general", omega_rate=True))
    assert est.valid
    # omega at the middle of the window's events (est.t_mid_us), not of the nominal window
    truth = OMEGA + alpha * (est.t_mid_us - 10_000) * 1e-6
    assert np.linalg.norm(est.omega_rad_s - truth) < 1e-6
    assert _angle_deg(est.translation_direction, T_DIR) < 1e-4
    const = _run(d, _opts("general"))
    assert np.linalg.norm(const.omega_rad_s - truth) > 0.01     # measured 0.017 rad/s
    # a constant rotation: the rate comes out zero, the estimate is the constant model's
    d0 = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA)
    assert np.linalg.norm(_run(d0, _opts("general", omega_rate=True)).omega_rad_s - OMEGA) < 1e-6


def test_general_prior_direction_is_a_candidate_not_a_bound():
    """A wrong prior direction (the last window's, 90 deg off the truth) does not keep the
    search near it: the whole sphere is searched with the prior as one more candidate."""
    rng = np.random.default_rng(17)
    x, y, rho = _random_depth_points(rng, 3000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, **NOISE)
    wrong = np.cross(T_DIR, [0.0, 1.0, 0.0])
    assert abs(_angle_deg(wrong, T_DIR) - 90.0) < 1e-6
    free = _run(d, _opts("general"))
    est = _run(d, _opts("general"), prior=MotionPrior(translation_direction=wrong))
    assert est.valid
    assert _angle_deg(est.translation_direction, T_DIR) < 1.5
    assert _angle_deg(est.translation_direction, free.translation_direction) < 0.1

def test_general_omega_prior_weighs_as_a_measurement():
    """The gyro-style prior on omega: exact data and an exact prior agree; a prior far tighter
    than the events' noise fixes omega at its value, a far looser one changes nothing; the
    covariance stays the events' own."""
    rng = np.random.default_rng(30)
    x, y, rho = _random_depth_points(rng, 4000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA)
    free = _run(d, _opts("general"))
    exact = _run(d, _opts("general"), prior=MotionPrior(omega_rad_s=OMEGA, omega_sigma_rad_s=0.01))
    assert exact.valid and np.abs(exact.omega_rad_s - OMEGA).max() < 1e-6    # measured 9e-8
    assert _angle_deg(exact.v, T_DIR) < 1e-3
    w = OMEGA + np.array([0.1, -0.05, 0.02])
    tight = _run(d, _opts("general"), prior=MotionPrior(omega_rad_s=w, omega_sigma_rad_s=1e-6))
    assert np.abs(tight.omega_rad_s - w).max() < 1e-6                       # measured 3e-8
    loose = _run(d, _opts("general"), prior=MotionPrior(omega_rad_s=w, omega_sigma_rad_s=1e3))
    assert np.abs(loose.omega_rad_s - free.omega_rad_s).max() < 1e-6        # measured 3e-9
    # on noisy flow a tight prior at the events' own estimate moves nothing, and the
    # covariance stays the events' own (the prior's information is not in it)
    noisy = mf.synthetic_normal_flow(np.random.default_rng(31), x, y, rho, V, OMEGA, **NOISE)
    own = _run(noisy, _opts("general"))
    same = _run(noisy, _opts("general"),
                prior=MotionPrior(omega_rad_s=own.omega_rad_s, omega_sigma_rad_s=1e-6))
    assert np.abs(same.omega_rad_s - own.omega_rad_s).max() < 1e-9
    corr = np.sqrt(np.outer(np.diag(own.covariance), np.diag(own.covariance)))
    assert np.abs(same.covariance - own.covariance).max() < 1e-3 * corr.max()  # measured 5e-5
    c, b = mf.normal_flow_rows(x, y, *(np.stack([d.vx_n, d.vy_n]) /
                                      np.hypot(d.vx_n, d.vy_n)))
    m = np.hypot(d.vx_n, d.vy_n)
    cell = np.unique(grid_cell_keys(x, y, 0.1), return_inverse=True)[1]
    for bad in [(np.zeros(2), 0.01), (np.zeros(3), 0.0), (np.full(3, np.nan), 0.01)]:
        with pytest.raises(ValueError, match="omega_prior"):
            S.solve_general(c, b, m, cell, int(cell.max()) + 1, _opts("general"),
                            omega_prior=bad)


def test_general_omega_prior_resolves_translation_against_rotation():
    """A lateral translation against a rotation about the perpendicular axis: with free cell
    depths their fields differ only in the field of view's second-order terms, so noisy flow
    trades one for the other. A gyro-like prior (0.01 rad/s, the rate it is given off by about
    that) halves the omega error, window by window."""
    v_lat, om = np.array([1.0, 0.2, 0.1]), np.array([0.1, -0.6, 0.2])
    free, held, t_free, t_held = [], [], [], []
    for k in range(8):
        rng = np.random.default_rng(40 + k)
        x, y, rho = _random_depth_points(rng, 3000)
        d = mf.synthetic_normal_flow(rng, x, y, rho, v_lat, om, magnitude_noise=0.1,
                                     direction_noise_rad=0.05, outlier_fraction=0.1)
        f = _run(d, _opts("general"))
        p = _run(d, _opts("general"), prior=MotionPrior(omega_rad_s=om + rng.normal(0, 0.01, 3),
                                                        omega_sigma_rad_s=0.01))
        assert f.valid and p.valid
        free.append(np.linalg.norm(f.omega_rad_s - om))
        held.append(np.linalg.norm(p.omega_rad_s - om))
        t_free.append(_angle_deg(f.v, v_lat))
        t_held.append(_angle_deg(p.v, v_lat))
    free, held = np.array(free), np.array(held)
    # measured: free 0.013-0.040 rad/s (mean 0.027), with the prior 0.004-0.020 (mean 0.012);
    # translation direction free 0.2-5.4 deg, with the prior 0.3-3.8
    assert np.all(held < free)
    assert held.mean() < 0.6 * free.mean()
    assert np.mean(t_held) < np.mean(t_free)


@pytest.mark.slow
def test_general_covariance_monte_carlo():
    rng = np.random.default_rng(14)
    x, y, rho = _random_depth_points(rng, 5000)
    E = S.tangent_basis(T_DIR)
    errors, covs = [], []
    prior = MotionPrior(translation_direction=T_DIR + np.array([0.1, -0.1, 0.0]))
    for _ in range(30):
        d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, **NOISE)
        est = _run(d, _opts("general"), prior=prior)
        assert est.valid
        T = np.zeros((5, 6))      # (omega, t) -> (omega, t in the tangent plane of the truth)
        T[:3, :3] = np.eye(3)
        T[3:, 3:] = E.T
        errors.append(T @ np.concatenate([est.omega_rad_s - OMEGA, est.v - T_DIR]))
        covs.append(T @ est.covariance @ T.T)
    maha, std_ratio = _mc_consistency(errors, covs)
    assert 1 / 1.5 < maha < 1.5
    assert np.all((std_ratio > 1 / 1.5) & (std_ratio < 1.5)), std_ratio


def _box_sequence(rng, n_windows, dt):
    """A closed room, the camera accelerating forward and turning: piecewise-constant twist."""
    planes = [((1, 0, 0), 1.5), ((-1, 0, 0), 1.5), ((0, 1, 0), 1.0), ((0, -1, 0), 1.2),
              ((0, 0, 1), 8.0), ((0, 0, -1), 2.0)]
    R, p = np.eye(3), np.zeros(3)
    for k in range(n_windows):
        omega = np.array([0.2, -0.3 + 0.05 * k, 0.15])
        v = np.array([0.3, 0.1, 1.0]) * (1 + 0.06 * k)
        Rm, pm = mf.se3_exp(omega, v, dt / 2)
        x, y = mf.random_image_points(rng, 4000)
        rho = mf.inverse_depth_of_planes(x, y, planes, R @ Rm, p + R @ pm)
        yield mf.synthetic_normal_flow(rng, x, y, rho, v, omega, t0_us=round(k * dt * 1e6),
                                       duration_us=round(dt * 1e6), outlier_fraction=0.1,
                                       magnitude_noise=0.02, direction_noise_rad=0.02), omega, v
        Rs, ps = mf.se3_exp(omega, v, dt)
        p, R = p + R @ ps, R @ Rs


def test_depth_scale_tracker_keeps_one_scale_in_a_room():
    rng = np.random.default_rng(15)
    tracker = DepthScaleTracker()
    scale, t_err = [], []
    for d, omega, v in _box_sequence(rng, 8, 0.04):
        est = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
        assert est.valid and est.v_units == "scaled", est.detail
        scale.append(np.linalg.norm(est.v) / np.linalg.norm(v))
        t_err.append(_angle_deg(est.v, v))
        assert np.linalg.norm(est.omega_rad_s - omega) < 0.012   # measured max 0.007
    # first window: speed 1 by definition; the true speed then grows by 42 %, the scale stays
    # (measured spread 2.2 % over 8 windows, a random walk of ~0.6 % per window)
    assert abs(scale[0] - 1 / np.linalg.norm([0.3, 0.1, 1.0])) < 1e-9
    assert np.ptp(scale) / np.mean(scale) < 0.04
    assert max(t_err) < 1.75                                     # measured max 1.17 deg


# -- relative pose, options, API -------------------------------------------------------------
def test_relative_pose_is_the_se3_exponential_with_propagated_covariance():
    rng = np.random.default_rng(16)
    x, y, rho = _plane_points(rng, 2000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, t0_us=5_000_000, duration_us=40_000,
                                 **NOISE)
    est = _run(d, _opts("planar"), prior=MotionPrior(plane_normal=PLANE_N))
    # a large covariance and a long interval make the SE(3) Jacobian matter
    est = dataclasses.replace(est, covariance=est.covariance * 400.0)
    dt = 0.8
    R, t, cov = relative_pose(est, dt)
    R0, t0 = mf.se3_exp(est.omega_rad_s, est.v, dt)
    assert np.allclose(R, R0) and np.allclose(t, t0)
    assert relative_pose(est)[1] == pytest.approx(mf.se3_exp(est.omega_rad_s, est.v,
                                                             est.dt_s)[1])
    assert abs(est.dt_s - 0.04) < 1e-3
    xi = rng.multivariate_normal(np.concatenate([est.omega_rad_s, est.v]), est.covariance, 4000)
    deltas = []
    for s in xi:
        Rs, ts = mf.se3_exp(s[:3], s[3:], dt)
        deltas.append(np.concatenate(mf.se3_log(R.T @ Rs, R.T @ (ts - t))))
    emp = np.cov(np.array(deltas).T)
    assert np.allclose(np.diag(emp), np.diag(cov), rtol=0.1)
    # the analytic Jacobian against central differences of Log(T_hat^-1 Exp(dt xi))
    xi0, h, J = np.concatenate([est.omega_rad_s, est.v]), 1e-6, np.empty((6, 6))
    for j in range(6):
        logs = []
        for sgn in (1.0, -1.0):
            p = xi0.copy()
            p[j] += sgn * h
            Rp, tp = mf.se3_exp(p[:3], p[3:], dt)
            logs.append(np.concatenate(mf.se3_log(R.T @ Rp, R.T @ (tp - t))))
        J[:, j] = (logs[0] - logs[1]) / (2 * h)
    np.testing.assert_allclose(cov, J @ est.covariance @ J.T, rtol=1e-6,
                               atol=1e-9 * np.abs(cov).max())
    # the naive dt^2 Sigma misses the rotation-translation coupling at this size
    naive = est.covariance * dt * dt
    assert not np.allclose(np.diag(emp), np.diag(naive), rtol=0.1)


def test_rotation_relative_pose_has_zero_translation():
    rng = np.random.default_rng(17)
    x, y = mf.random_image_points(rng, 500)
    est = _run(mf.synthetic_normal_flow(rng, x, y, 0.0, np.zeros(3), OMEGA, **NOISE),
               _opts("rotation"))
    R, t, cov = relative_pose(est, 0.02)
    assert np.allclose(R, mf.se3_exp(est.omega_rad_s, np.zeros(3), 0.02)[0])
    assert np.all(t == 0) and cov.shape == (6, 6) and np.all(cov[3:, 3:] == 0)
    assert np.allclose(cov[:3, :3], est.covariance * 0.02 ** 2, rtol=1e-3)


def test_normal_speed_input_equals_vector_input_and_order_does_not_matter():
    rng = np.random.default_rng(18)
    x, y, rho = _random_depth_points(rng, 3000)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA, outlier_fraction=0.1, **NOISE)
    nx, ny, m = mf.normal_flow_from_vectors(d.vx_n, d.vy_n)
    flip = rng.random(len(m)) < 0.5           # same equation with (-n, -m)
    sgn = np.where(flip, -1.0, 1.0)
    for solver in ("rotation", "planar", "general"):
        a = _run(d, _opts(solver))
        b = estimate_window(d.xn, d.yn, sgn * nx, sgn * ny, d.t_us, _opts(solver),
                            normal_speed=sgn * m)
        assert np.allclose(a.omega_rad_s, b.omega_rad_s, rtol=0, atol=1e-9)
        perm = rng.permutation(len(m))
        c = estimate_window(d.xn[perm], d.yn[perm], d.vx_n[perm], d.vy_n[perm], d.t_us[perm],
                            _opts(solver))
        assert np.allclose(a.omega_rad_s, c.omega_rad_s, rtol=0, atol=1e-7), solver
        assert np.array_equal(a.inliers[perm], c.inliers)


@pytest.mark.parametrize("bad", [dict(solver="ransac"), dict(robust_loss="l1"),
                                 dict(min_events=0), dict(robust_k=-1.0),
                                 dict(cell_size_n=0.0), dict(min_positive_depth=0.2),
                                 dict(translation_f_quantile=1.5), dict(irls_max_iterations=2.5),
                                 dict(max_condition=1.0), dict(robust_init="ls")])
def test_bad_options_raise_config_error(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        EgoMotionOptions(**bad).validate()
    with pytest.raises(ConfigError):
        estimate_window(np.zeros(3), np.zeros(3), np.ones(3), np.ones(3), np.zeros(3, np.int64),
                        EgoMotionOptions(**bad))


def test_depth_scale_tracker_map_holds_the_last_windows():
    """The map that carries the scale holds the inlier points of the last ``map_windows`` valid
    windows, moved to the newest window's middle; 1 keeps the last window's only."""
    for map_windows in (1, 3):
        rng = np.random.default_rng(15)
        tracker = DepthScaleTracker(map_windows=map_windows)
        own = []
        for k, (d, _, _) in enumerate(_box_sequence(rng, 6, 0.04)):
            est = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
            assert est.valid, est.detail
            rho = est.cells.inverse_depth
            own.append(len(tracker._map_points(d.xn, d.yn, est, rho)))
            X, age, t_map = tracker._map
            assert t_map == est.t_mid_us
            assert age.max() == min(k, map_windows - 1)
            counts = np.bincount(age, minlength=map_windows)
            # the newest window's points all; older ones as far as they stay in front
            assert counts[0] == own[-1]
            for a in range(1, min(k, map_windows - 1) + 1):
                assert 0.9 * own[-1 - a] <= counts[a] <= own[-1 - a]
            # each point at its own image ray: in front of the camera, finite
            assert np.all(np.isfinite(X)) and np.all(X[:, 2] > 0)


def test_bad_arrays_and_tracker_arguments():
    with pytest.raises(ValueError, match="one length"):
        estimate_window(np.zeros(3), np.zeros(4), np.ones(3), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="cell_id"):
        estimate_window(np.zeros(3), np.zeros(3), np.ones(3), np.ones(3), np.zeros(3),
                        cell_id=np.zeros(2))
    with pytest.raises(ConfigError):
        PlanarTracker(distance=-1.0)
    with pytest.raises(ConfigError, match="tentative_sigma_rad"):
        PlanarTracker(tentative_sigma_rad=0.0)
    with pytest.raises(ConfigError):
        DepthScaleTracker(initial_speed=0.0)
    for bad in (0, 2.5, True):
        with pytest.raises(ConfigError, match="map_windows"):
            DepthScaleTracker(map_windows=bad)


def test_caller_cell_ids_are_used():
    rng = np.random.default_rng(19)
    x, y, rho = _random_depth_points(rng, 3000, cell=0.1)
    d = mf.synthetic_normal_flow(rng, x, y, rho, V, OMEGA)
    ids = grid_cell_keys(x, y, 0.1)
    est = _run(d, _opts("general"), cell_id=ids)
    assert len(est.cells.key) == len(np.unique(ids))
    assert _angle_deg(est.translation_direction, T_DIR) < 1e-4


def test_options_round_trip_through_toml(tmp_path):
    from pcaflow.config import apply_overrides, load_toml, to_toml
    opts = EgoMotionOptions(solver="planar", robust_loss="huber", robust_k=2.0, cell_size_n=0.04)
    path = tmp_path / "config.toml"
    path.write_text(to_toml({"egomotion": opts}))
    back = apply_overrides({"egomotion": EgoMotionOptions()}, load_toml(path))["egomotion"]
    assert back == opts


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 1000])
def test_fast_medians_equal_numpy(n):
    from pcaflow.vo import egomotion_solvers as S
    rng = np.random.default_rng(n)
    x = rng.normal(size=n)
    assert S._median(np.abs(x)) == np.median(np.abs(x))
    X = rng.normal(size=(n, 7))
    X0 = X.copy()
    np.testing.assert_array_equal(S._column_medians(X), np.median(X, axis=0))
    np.testing.assert_array_equal(X, X0)  # the caller's array is not modified
    x[0] = np.nan
    assert np.isnan(S._median(x))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 10, 11, 1000, 1001])
def test_select_median_equals_numpy(n):
    from pcaflow.vo import egomotion_solvers as S
    rng = np.random.default_rng(n)
    for trial in range(20):
        # continuous values, and few distinct values (ties around the median)
        x = rng.normal(size=n) if trial % 2 else rng.integers(0, 4, n).astype(float)
        assert S._select_median(x.copy()) == np.median(x)
    x[n // 2] = np.nan
    assert np.isnan(S._select_median(x.copy()))
    assert np.isnan(S._select_median(np.empty(0)))     # np.median's NaN, not a read past the end


@pytest.mark.parametrize("loss", ["none", "cauchy", "huber"])
@pytest.mark.parametrize("p, hetero", [(3, False), (8, False), (6, True), (8, True)])
@pytest.mark.parametrize("iterations, tol", [(1, 0.0), (4, 0.0), (30, 1e-9)])
def test_irls_kernel_matches_reference(loss, p, hetero, iterations, tol):
    from naive_irls import naive_irls
    rng = np.random.default_rng(100 * p + iterations + hetero)
    n = 1501
    J = rng.normal(size=(n, p)) * rng.uniform(0.1, 10.0, size=p)
    theta_true = rng.normal(size=p)
    m = J @ theta_true + 0.05 * rng.standard_normal(n)
    out = rng.random(n) < 0.15
    m[out] += rng.normal(scale=5.0, size=int(out.sum()))
    Jt = rng.normal(size=(n, p)) if hetero else None
    sigma_dir = 0.05 if hetero else 0.0
    theta0 = theta_true + 0.3 * rng.normal(size=p)
    k = S.DEFAULT_K[loss] if loss != "none" else np.inf
    floor = 1e-12
    ref = naive_irls(J, m, Jt, sigma_dir, theta0, loss, k, floor, iterations, tol)
    got = S._irls_kernel(J, m, S._NO_ROWS if Jt is None else Jt, sigma_dir, theta0,
                         S._LOSS_CODE[loss], k, floor, iterations, tol)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)
    if iterations == 30 and loss != "none":
        assert np.linalg.norm(got - theta_true) < 0.05 * np.linalg.norm(theta_true)


def _cell_problem_inputs(q, seed):
    """A general-scene problem: 1,200 events in 40 depth cells (one with no weight, one
    behind the camera), normal-flow rows of a random twist, noise and outliers."""
    rng = np.random.default_rng(seed)
    n, n_cells = 1200, 40
    x, y = rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    c, b = mf.normal_flow_rows(x, y, np.cos(ang), np.sin(ang))
    cell = rng.integers(0, n_cells, n)
    rho = rng.uniform(0.2, 1.0, n_cells)
    rho[3] = -0.5
    omega, v = rng.normal(size=3), rng.normal(size=3)
    m = rho[cell] * (c @ v) + b @ omega + 0.05 * rng.standard_normal(n)
    out = rng.random(n) < 0.1
    m[out] += rng.normal(scale=3.0, size=int(out.sum()))
    if q == 6:
        tau = rng.uniform(-0.01, 0.01, n)
        b = np.concatenate([b, tau[:, None] * b], axis=1)
    w = rng.uniform(0.2, 1.0, n)
    w[cell == 7] = 0.0
    T = np.concatenate([rng.normal(size=(60, 3)), v[None], -v[None]])
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    return c, b, m, w, cell, n_cells, T


@pytest.mark.parametrize("q", [3, 6])
@pytest.mark.parametrize("rounds", [1, 2, 6])
def test_cell_problem_kernels_match_reference(q, rounds):
    """The compiled per-cell sums and direction evaluation of the general solver agree with
    their numpy references (tests/naive_cells.py) to rounding, active sets included."""
    from naive_cells import naive_cell_evaluate, naive_cell_sums
    c, b, m, w, cell, n_cells, T = _cell_problem_inputs(q, 10 * q + rounds)
    ref_sums = naive_cell_sums(c, b, m, w, cell, n_cells)
    prob = S.CellProblem(c, b, m, w, cell, n_cells)
    for got, ref in zip((prob.Ccc, prob.Ccb, prob.Ccm), ref_sums):
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    ref = naive_cell_evaluate(T, *ref_sums, prob.Bbb, prob.ridge, prob.Bbm, prob.mm, prob.eps,
                              rounds)
    got = prob.evaluate(T, rounds)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-9, atol=1e-9 * abs(prob.mm))
    np.testing.assert_allclose(got[1], ref[1], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(got[2], ref[2], rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(got[3], ref[3])
    assert not got[3][:, 7].any()              # the cell without weight carries no depth
    assert 0 < got[3].sum() < got[3].size      # the active set is exercised
    if rounds > 1:                             # at the true direction most cells are in front
        assert got[3][60].sum() > 0.75 * n_cells


@pytest.mark.parametrize("q", [3, 6])
def test_refine_direction_matches_reference(q):
    """The compiled pattern search of the general solver follows its numpy reference
    (tests/naive_cells.py) from a start 10 deg off the true direction, to a direction no
    costlier than the true one."""
    from pcaflow.geometry import tangent_basis
    from naive_cells import naive_cell_sums, naive_refine_direction
    c, b, m, w, cell, n_cells, T = _cell_problem_inputs(q, 7 + q)
    prob = S.CellProblem(c, b, m, w, cell, n_cells)
    v = T[60]
    t0 = v + np.tan(np.radians(10.0)) * tangent_basis(v)[:, 0]
    t0 /= np.linalg.norm(t0)
    ref = naive_refine_direction(naive_cell_sums(c, b, m, w, cell, n_cells), prob.Bbb,
                                 prob.ridge, prob.Bbm, prob.mm, prob.eps, t0, 0.05, 6)
    got = S.refine_direction(prob, t0, 0.05, 6)
    np.testing.assert_allclose(got, ref, atol=1e-8)
    cost = prob.evaluate(np.stack([got, t0, v]))[0]
    assert cost[0] < cost[1] and cost[0] <= cost[2]
    np.testing.assert_allclose(S._tangent_basis(v), tangent_basis(v), atol=1e-15)


def _resolved_tracker(omega, v, n_windows=8, gain=0.1, seed=10):
    windows = list(_plane_sequence(np.random.default_rng(seed), n_windows, 0.05, omega, v))
    tracker = PlanarTracker(normal_gain=gain)
    for d, _, _ in windows:
        tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
    return tracker, windows


def test_planar_tracker_span_estimate_uses_the_tracked_plane():
    """``span_estimate``: the twist over two windows with the tracked plane (propagated to the
    span's middle), in the tracker's scale, without changing the tracker; None while the plane
    is not known."""
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    tracker, windows = _resolved_tracker(omega, v)
    assert tracker.resolved
    (a, _, _), (b, N_b, d_b) = windows[-2], windows[-1]
    join = [np.concatenate([getattr(a, k), getattr(b, k)]) for k in ("xn", "yn", "vx_n", "vy_n", "t_us")]
    state = (tracker.normal, tracker.distance, tracker.n_updates)
    est = tracker.span_estimate(*join)
    assert (tracker.normal == state[0]).all() and (tracker.distance, tracker.n_updates) == state[1:]
    assert est.valid and est.v_units == "scaled" and not est.ambiguous
    assert abs(est.dt_s - 0.1) < 0.002
    assert np.linalg.norm(est.omega_rad_s - omega) < 0.02
    # the span's middle is the boundary of the two windows: plane half a window before b's
    R, p = mf.se3_exp(omega, v, -0.025)
    N_mid, d_mid = R.T @ N_b, d_b - N_b @ p
    assert _angle_deg(est.plane_normal, N_mid) < 2.0
    scale = tracker.distance / d_b                      # tracker units per metre
    assert abs(est.plane_distance / (d_mid * scale) - 1) < 0.01
    assert np.linalg.norm(est.v / scale - v) < 0.03 * np.linalg.norm(v)
    assert np.all(np.linalg.eigvalsh(est.covariance) > 0)
    # not known: one window (two hypotheses), or no tracked normal
    fresh = PlanarTracker(normal_gain=0.1)
    fresh.update(a.xn, a.yn, a.vx_n, a.vy_n, a.t_us)
    assert not fresh.resolved and fresh.span_estimate(*join) is None
    assert _resolved_tracker(omega, v, gain=0.0)[0].span_estimate(*join) is None


def test_planar_tracker_merges_hypotheses_that_take_the_same_single_candidate(monkeypatch):
    """A window with one physical candidate gives both hypotheses the same state: they are
    merged at once (the better score survives) instead of living on as two identical copies."""
    from pcaflow.vo import egomotion as E
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    windows = list(_plane_sequence(np.random.default_rng(10), 3, 0.05, omega, v))
    tracker = PlanarTracker(max_step_chi2=4.0)
    d0 = windows[0][0]
    first = tracker.update(d0.xn, d0.yn, d0.vx_n, d0.vy_n, d0.t_us)
    assert len(first.plane_candidates) == 2 and not tracker.resolved
    real = E.estimate_window

    d1, N1, _ = windows[1]

    def one_candidate(*a, **kw):   # as if the false candidate had failed the positive-depth test
        est = real(*a, **kw)
        return dataclasses.replace(est, plane_candidates=(_nearest_candidate(est, N1),),
                                   ambiguous=False)

    monkeypatch.setattr(E, "estimate_window", one_candidate)
    est = tracker.update(d1.xn, d1.yn, d1.vx_n, d1.vy_n, d1.t_us)
    assert tracker.resolved and not est.ambiguous
    assert _angle_deg(est.plane_normal, N1) < 2.0
    revised = tracker.take_revisions()
    assert set(revised) <= {0}                 # only the first window can change branch


def test_planar_tracker_first_window_with_one_candidate_meets_a_rival(monkeypatch):
    """A first window with one physical candidate only, and that one's normal too uncertain to
    trust the positive-depth test (a weak window: on a slow simulated sequence its 220 events
    left the false branch alone, its normal uncertain by 44 deg), starts one hypothesis; the
    next window, if it has both candidates, starts the other branch as a rival at the same
    score, so the scores still choose, and the windows given to the false branch are revised.
    A later window does not: there a rival would meet a tracked normal (on a held-out
    simulation the branches crossed). Here the bound is lowered to make this strong first
    window count as weak; with the default (10 deg) its normal is known well enough and no
    rival starts."""
    from pcaflow.vo import egomotion as E
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    windows = list(_plane_sequence(np.random.default_rng(10), 10, 0.05, omega, v))
    real = E.estimate_window
    N0 = windows[0][1]

    def false_only(*a, **kw):       # as if the true candidate had failed the positive-depth test
        est = real(*a, **kw)
        far = max(est.plane_candidates, key=lambda c: _angle_deg(c.normal, N0))
        return dataclasses.replace(est, plane_candidates=(far,), ambiguous=False)

    d0, d1 = windows[0][0], windows[1][0]
    default = PlanarTracker()
    monkeypatch.setattr(E, "estimate_window", false_only)
    default.update(d0.xn, d0.yn, d0.vx_n, d0.vy_n, d0.t_us)
    monkeypatch.setattr(E, "estimate_window", real)
    default.update(d1.xn, d1.yn, d1.vx_n, d1.vy_n, d1.t_us)
    assert default.resolved
    tracker = PlanarTracker(tentative_sigma_rad=1e-6)
    monkeypatch.setattr(E, "estimate_window", false_only)
    first = tracker.update(d0.xn, d0.yn, d0.vx_n, d0.vy_n, d0.t_us)
    monkeypatch.setattr(E, "estimate_window", real)
    assert tracker.resolved and np.linalg.norm(first.omega_rad_s - omega) > 0.1
    returned, revised = {0: first}, {}
    for d, _, _ in windows[1:]:
        u = tracker.n_updates
        returned[u] = tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
        if u == 1:
            assert not tracker.resolved and returned[u].ambiguous    # the rival lives
        revised.update(tracker.take_revisions())
    revised.update(tracker.finish())
    assert revised and 0 not in revised
    final = {u: revised.get(u, e) for u, e in returned.items()}
    for u in range(1, len(windows)):
        assert np.linalg.norm(final[u].omega_rad_s - omega) < 0.02, u
        assert _angle_deg(final[u].plane_normal, windows[u][1]) < 2.0, u
    # the window after the founding has one candidate as well: no rival later
    late = PlanarTracker(tentative_sigma_rad=1e-6)
    monkeypatch.setattr(E, "estimate_window", false_only)
    late.update(d0.xn, d0.yn, d0.vx_n, d0.vy_n, d0.t_us)
    late.update(d1.xn, d1.yn, d1.vx_n, d1.vy_n, d1.t_us)
    monkeypatch.setattr(E, "estimate_window", real)
    for d, _, _ in windows[2:5]:
        late.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
        assert late.resolved
    # a tracker given the normal has no other branch to test
    known = PlanarTracker(normal=N0, tentative_sigma_rad=1e-6)
    monkeypatch.setattr(E, "estimate_window", false_only)
    known.update(d0.xn, d0.yn, d0.vx_n, d0.vy_n, d0.t_us)
    monkeypatch.setattr(E, "estimate_window", real)
    known.update(d1.xn, d1.yn, d1.vx_n, d1.vy_n, d1.t_us)
    assert known.resolved


def test_planar_tracker_normal_gain_follows_the_normals_uncertainty():
    """Started on a poor window (few, noisy events: a normal several degrees off with a large
    covariance), the tracked normal takes the next, good windows' normals with a gain near 1
    (their variance is much smaller than its own) instead of the floor ``normal_gain``."""
    omega, v = np.array([0.4, -0.9, 0.3]), np.array([0.3, 0.05, 1.0])
    rng = np.random.default_rng(12)
    good = list(_plane_sequence(rng, 6, 0.05, omega, v))
    d0, N0, d_c0 = good[0]
    x, y = d0.xn[:400], d0.yn[:400]
    rho = mf.plane_inverse_depth(x, y, N0, d_c0)
    poor = mf.synthetic_normal_flow(rng, x, y, rho, v, omega, t0_us=10_000_000, duration_us=50_000,
                                    magnitude_noise=0.1, direction_noise_rad=0.1)
    tracker = PlanarTracker(normal=N0, normal_gain=0.1)     # (picks the branch only)
    first = tracker.update(poor.xn, poor.yn, poor.vx_n, poor.vy_n, poor.t_us)
    assert first.valid and tracker.resolved
    err0 = _angle_deg(tracker.normal, N0)
    errs = []
    for d, N_c, _ in good[1:]:
        tracker.update(d.xn, d.yn, d.vx_n, d.vy_n, d.t_us)
        errs.append(_angle_deg(tracker.normal, N_c))
    # measured: 2.51 deg, then 0.55, 0.32, 0.22, 0.09, 0.08 (with the fixed gain 0.1: 2.32,
    # 2.12, 1.90, 1.67, 1.50)
    assert err0 > 2.0 and errs[0] < 0.3 * err0 and errs[-1] < 1.0, (err0, errs)
