"""Pose-graph fusion of relative poses (pcaflow.vo.fusion) on a real GTSAM graph.

Synthetic data: an analytic 6-DoF trajectory (sinusoids in position and in ZYX Euler angles),
keyframes every 50 ms over 2.5 s, relative poses k -> k+b from the truth perturbed as
``T_meas = T_true Exp(xi)``, ``xi ~ N(0, Sigma)`` in GTSAM's (rotation, translation) order.
The helpers here are reused by tests/test_vo_imu_fusion.py.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from gtsam.symbol_shorthand import X
from scipy.stats import chi2

from pcaflow.errors import ConfigError, TrajectoryError
from pcaflow.vo.fusion import (FusionResult, IncrementalPoseGraph, PoseGraph,
                               RelativePoseMeasurement, fuse_relative_poses,
                               chi2_ratio)

# -- synthetic trajectory ---------------------------------------------------------------------
POS_AMP = np.array([0.40, 0.30, 0.20])       # m
POS_FREQ = np.array([0.50, 0.70, 0.90])      # Hz
POS_PHASE = np.array([0.0, 0.5, 1.0])        # rad
ANG_OFFSET = np.array([0.20, -0.15, 0.10])   # roll, pitch, yaw, rad
ANG_AMP = np.array([0.30, 0.25, 0.50])       # rad
ANG_FREQ = np.array([0.60, 0.40, 0.30])      # Hz
ANG_PHASE = np.array([0.2, 0.3, 0.7])        # rad

T0_US = 1_650_000_000_123_000                # a recording's own time base, not zero
KEYFRAME_US = 50_000
N_KEYFRAMES = 51                             # 2.5 s
SIGMA_ROT = 0.003                            # rad per measurement
SIGMA_TRANS = 0.003                          # m per measurement


def motion(t_s):
    """Body motion at times ``t_s`` (s): ``R_w_b`` (N,3,3), ``p`` (N,3) m, ``v`` (N,3) m/s,
    ``a`` (N,3) m/s^2 (world), ``omega_b`` (N,3) rad/s (body frame). ``R = Rz(yaw) Ry(pitch)
    Rx(roll)``; ``omega_b = (r' - y' sin p, p' cos r + y' cos p sin r, y' cos p cos r - p' sin r)``.
    """
    t = np.asarray(t_s, dtype=np.float64)[:, None]
    w = 2 * np.pi * POS_FREQ
    arg = w * t + POS_PHASE
    p, v, a = POS_AMP * np.sin(arg), POS_AMP * w * np.cos(arg), -POS_AMP * w ** 2 * np.sin(arg)
    wa = 2 * np.pi * ANG_FREQ
    arga = wa * t + ANG_PHASE
    roll, pitch, yaw = (ANG_OFFSET + ANG_AMP * np.sin(arga)).T
    droll, dpitch, dyaw = (ANG_AMP * wa * np.cos(arga)).T
    R = Rotation.from_euler("ZYX", np.c_[yaw, pitch, roll]).as_matrix()
    omega = np.c_[droll - dyaw * np.sin(pitch),
                  dpitch * np.cos(roll) + dyaw * np.cos(pitch) * np.sin(roll),
                  dyaw * np.cos(pitch) * np.cos(roll) - dpitch * np.sin(roll)]
    return R, p, v, a, omega


def keyframe_times(n: int = N_KEYFRAMES) -> np.ndarray:
    return T0_US + KEYFRAME_US * np.arange(n, dtype=np.int64)


def poses_at(t_us: np.ndarray) -> np.ndarray:
    """True body poses (K, 4, 4) at int64 microsecond times."""
    R, p, *_ = motion((t_us - T0_US) * 1e-6)
    T = np.tile(np.eye(4), (len(t_us), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, p
    return T


def covariance(sigma_rot=SIGMA_ROT, sigma_trans=SIGMA_TRANS) -> np.ndarray:
    return np.diag([sigma_rot ** 2] * 3 + [sigma_trans ** 2] * 3)


def measurements(T: np.ndarray, baselines, cov: np.ndarray, rng, *, scale: float = 1.0):
    """Noisy relative poses k -> k+b for each baseline b; translations multiplied by
    ``scale`` (the monocular unknown), ``cov`` in those units. Per baseline the noise is drawn
    in keyframe order, so adding a baseline leaves the others' draws unchanged when each
    baseline has its own generator."""
    out = []
    for b in baselines:
        gen = rng[b] if isinstance(rng, dict) else rng
        for i in range(len(T) - b):
            T_ij = np.linalg.inv(T[i]) @ T[i + b]
            T_ij[:3, 3] *= scale
            xi = gen.multivariate_normal(np.zeros(6), cov)
            M = gtsam.Pose3(gtsam.Rot3.ClosestTo(T_ij[:3, :3]), T_ij[:3, 3]).compose(
                gtsam.Pose3.Expmap(xi)).matrix()
            out.append(RelativePoseMeasurement(i, i + b, M[:3, :3], M[:3, 3], cov))
    return out


def with_outliers(ms, fraction: float, rng, *, rot_rad=0.3, trans=0.2):
    """A copy with ``round(fraction * len)`` measurements replaced by gross errors (extra
    rotation ~N(0, rot_rad) per axis, translation ~N(0, trans) per axis); returns
    (measurements, indices replaced)."""
    ms = list(ms)
    idx = rng.choice(len(ms), size=int(round(fraction * len(ms))), replace=False)
    for n in idx:
        m = ms[n]
        E = gtsam.Pose3.Expmap(np.r_[rng.normal(0, rot_rad, 3), rng.normal(0, trans, 3)]).matrix()
        M = m.T_i_j() @ E
        ms[n] = RelativePoseMeasurement(m.i, m.j, M[:3, :3], M[:3, 3], m.covariance)
    return ms, np.sort(idx)


def ate(P_est: np.ndarray, P_gt: np.ndarray, *, with_scale: bool = False) -> float:
    """RMS position error (units of P_gt) after the least-squares rigid (or similarity)
    alignment of P_est (N, 3) onto P_gt (Umeyama 1991, eqs. 40-42)."""
    mu_e, mu_g = P_est.mean(0), P_gt.mean(0)
    E, G = P_est - mu_e, P_gt - mu_g
    U, D, Vt = np.linalg.svd(G.T @ E / len(E))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (E ** 2).sum(1).mean() if with_scale else 1.0
    aligned = s * E @ R.T + mu_g
    return float(np.sqrt(((aligned - P_gt) ** 2).sum(1).mean()))


# -- the helpers themselves -------------------------------------------------------------------
def test_motion_angular_velocity_matches_finite_differences():
    t = np.linspace(0.0, 2.5, 21)
    h = 1e-6
    R, _, v, a, omega = motion(t)
    Rp, pp, vp, *_ = motion(t + h)
    Rm, pm, vm, *_ = motion(t - h)
    numeric = np.stack([Rotation.from_matrix(Rm[k].T @ Rp[k]).as_rotvec() for k in range(len(t))])
    np.testing.assert_allclose(numeric / (2 * h), omega, atol=1e-6)
    np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-6)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-5)


def test_ate_helper_removes_a_rigid_or_similarity_transform():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(40, 3))
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    assert ate(P @ R.T + [1, 2, 3], P) < 1e-12
    assert ate(2.5 * P @ R.T, P, with_scale=True) < 1e-12
    assert ate(2.5 * P @ R.T, P) > 0.5


# -- fusion -----------------------------------------------------------------------------------
def test_single_baseline_is_the_chained_measurements():
    """A chain of k -> k+1 measurements is a tree: the optimum composes them exactly."""
    t = keyframe_times()
    T = poses_at(t)
    ms = measurements(T, [1], covariance(), np.random.default_rng(1))
    result = fuse_relative_poses(t, ms, prior_pose=T[0], robust=None)
    chained = [T[0]]
    for m in ms:
        chained.append(chained[-1] @ m.T_i_j())
    np.testing.assert_allclose(result.T_w_c, np.stack(chained), atol=1e-8)
    assert result.final_error < 1e-8
    np.testing.assert_array_equal(result.t_us, t)


def test_batch_and_isam2_recover_the_trajectory_and_agree():
    t = keyframe_times()
    T = poses_at(t)
    ms = measurements(T, [1, 2], covariance(), np.random.default_rng(2))
    batch = fuse_relative_poses(t, ms, prior_pose=T[0], robust="huber", covariances=True)
    isam = fuse_relative_poses(t, ms, prior_pose=T[0], robust="huber", method="isam2",
                               covariances=True)
    err = ate(batch.T_w_c[:, :3, 3], T[:, :3, 3])
    # a random walk of K steps of SIGMA_TRANS would give ~SIGMA_TRANS sqrt(K / 2) RMS
    assert err < SIGMA_TRANS * np.sqrt(N_KEYFRAMES / 2)
    np.testing.assert_allclose(batch.T_w_c[0], T[0], atol=1e-5)
    np.testing.assert_array_equal(batch.t_us, t)
    np.testing.assert_array_equal(isam.t_us, t)
    assert batch.method == "batch" and isam.method == "isam2"
    np.testing.assert_allclose(isam.T_w_c, batch.T_w_c, atol=1e-5)
    assert abs(isam.final_error - batch.final_error) < 1e-4 * batch.final_error
    np.testing.assert_allclose(isam.covariances, batch.covariances, rtol=0,
                               atol=1e-3 * batch.covariances.max())
    assert batch.final_error < batch.initial_error
    traj = batch.as_trajectory()
    np.testing.assert_allclose(traj.p_w_b, batch.T_w_c[:, :3, 3])
    np.testing.assert_allclose(traj.rotations().as_matrix(), batch.T_w_c[:, :3, :3], atol=1e-12)


def test_incremental_graph_matches_batch_on_every_prefix():
    t = keyframe_times(20)
    T = poses_at(t)
    ms = measurements(T, [1, 2, 3], covariance(), np.random.default_rng(3))
    inc = IncrementalPoseGraph(prior_pose=T[0], robust="cauchy")
    for k in range(len(t)):
        assert inc.add_keyframe(int(t[k]), [m for m in ms if m.j == k]) == k
        if k in (5, 19):
            est = inc.estimate()
            ref = fuse_relative_poses(t[:k + 1], [m for m in ms if m.j <= k], prior_pose=T[0],
                                      robust="cauchy")
            # iSAM2 relinearizes steps above 1e-5: agreement to 1 % of the noise
            np.testing.assert_allclose(est.T_w_c, ref.T_w_c, atol=0.01 * SIGMA_TRANS)
            assert len(est) == k + 1


def test_second_baseline_reduces_the_error():
    """Adding k -> k+2 to the same k -> k+1 measurements: error and marginal covariance drop."""
    t = keyframe_times()
    T = poses_at(t)
    single, double, trace_single, trace_double = [], [], [], []
    for seed in range(6):
        gens = {1: np.random.default_rng(100 + seed), 2: np.random.default_rng(200 + seed)}
        ms1 = measurements(T, [1], covariance(), gens)
        gens = {1: np.random.default_rng(100 + seed), 2: np.random.default_rng(200 + seed)}
        ms12 = measurements(T, [1, 2], covariance(), gens)
        assert all(np.array_equal(a.t_i_j, b.t_i_j) for a, b in zip(ms1, ms12))
        r1 = fuse_relative_poses(t, ms1, prior_pose=T[0], robust=None, covariances=True)
        r12 = fuse_relative_poses(t, ms12, prior_pose=T[0], robust=None, covariances=True)
        single.append(ate(r1.T_w_c[:, :3, 3], T[:, :3, 3]))
        double.append(ate(r12.T_w_c[:, :3, 3], T[:, :3, 3]))
        trace_single.append(np.trace(r1.covariances[-1][3:, 3:]))
        trace_double.append(np.trace(r12.covariances[-1][3:, 3:]))
    # measured: ATE ratio 0.45 over these seeds; the last pose's position variance drops to
    # 0.21 of the single-baseline one (k->k+2 spans the rotation random walk's lever arm)
    assert np.mean(double) < 0.6 * np.mean(single)
    assert np.all(np.array(trace_double) < 0.3 * np.array(trace_single))


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_robust_kernel_handles_five_percent_outliers(robust):
    t = keyframe_times()
    T = poses_at(t)
    clean_err, robust_err, plain_err = [], [], []
    for seed in range(3):
        clean = measurements(T, [1, 2, 3], covariance(), np.random.default_rng(300 + seed))
        dirty, idx = with_outliers(clean, 0.05, np.random.default_rng(400 + seed))
        assert len(idx) == 7
        P = T[:, :3, 3]
        clean_err.append(ate(fuse_relative_poses(t, clean, prior_pose=T[0], robust=None)
                             .T_w_c[:, :3, 3], P))
        robust_err.append(ate(fuse_relative_poses(t, dirty, prior_pose=T[0], robust=robust)
                              .T_w_c[:, :3, 3], P))
        plain_err.append(ate(fuse_relative_poses(t, dirty, prior_pose=T[0], robust=None)
                             .T_w_c[:, :3, 3], P))
    # the outliers ruin least squares; the kernel brings the error back near the clean one
    assert np.mean(plain_err) > 5 * np.mean(clean_err)
    assert np.mean(robust_err) < 1.5 * np.mean(clean_err)


def test_isam2_with_huber_matches_batch_under_outliers():
    t = keyframe_times()
    T = poses_at(t)
    dirty, _ = with_outliers(measurements(T, [1, 2, 3], covariance(), np.random.default_rng(5)),
                             0.05, np.random.default_rng(6))
    batch = fuse_relative_poses(t, dirty, prior_pose=T[0], robust="huber")
    isam = fuse_relative_poses(t, dirty, prior_pose=T[0], robust="huber", method="isam2")
    np.testing.assert_allclose(isam.T_w_c, batch.T_w_c, atol=1e-5)


def test_marginal_covariances_match_the_actual_errors():
    """NEES of the last pose over Monte-Carlo runs follows chi2(6): the covariance conversion
    and the (rotation, translation) order are right (the noise here is strongly anisotropic)."""
    t = keyframe_times(12)
    T = poses_at(t)
    cov = np.diag([0.002 ** 2, 0.004 ** 2, 0.001 ** 2, 0.01 ** 2, 0.003 ** 2, 0.006 ** 2])
    runs, nees = 40, []
    for seed in range(runs):
        ms = measurements(T, [1, 2], cov, np.random.default_rng(500 + seed))
        r = fuse_relative_poses(t, ms, prior_pose=T[0], robust=None, covariances=True)
        d = gtsam.Pose3.Logmap(gtsam.Pose3(r.T_w_c[-1]).between(gtsam.Pose3(T[-1])))
        nees.append(d @ np.linalg.solve(r.covariances[-1], d))
        assert np.all(np.diag(r.covariances[0]) < 1e-10)
    lo, hi = chi2.ppf([0.0005, 0.9995], 6 * runs) / runs
    assert lo < np.mean(nees) < hi


def test_inputs_are_not_modified():
    t = keyframe_times(8)
    T = poses_at(t)
    ms = measurements(T, [1, 2], covariance(), np.random.default_rng(7))
    copies = [(m.R_i_j.copy(), m.t_i_j.copy(), m.covariance.copy()) for m in ms]
    t_copy, prior = t.copy(), T[0].copy()
    fuse_relative_poses(t, ms, prior_pose=prior)
    np.testing.assert_array_equal(t, t_copy)
    np.testing.assert_array_equal(prior, T[0])
    for m, (R, tt, c) in zip(ms, copies):
        np.testing.assert_array_equal(m.R_i_j, R)
        np.testing.assert_array_equal(m.t_i_j, tt)
        np.testing.assert_array_equal(m.covariance, c)


# -- errors ------------------------------------------------------------------------------------
def _small():
    t = keyframe_times(5)
    T = poses_at(t)
    return t, measurements(T, [1, 2], covariance(), np.random.default_rng(8))


def _replace(ms, n, **changes):
    m = ms[n]
    fields = dict(i=m.i, j=m.j, R_i_j=m.R_i_j, t_i_j=m.t_i_j, covariance=m.covariance)
    fields.update(changes)
    out = list(ms)
    out[n] = RelativePoseMeasurement(**fields)
    return out


@pytest.mark.parametrize("changes, message", [
    (dict(j=9), "0 <= i < j < 5"),
    (dict(i=2, j=2), "0 <= i < j < 5"),
    (dict(covariance=-np.eye(6)), "not positive definite"),
    (dict(covariance=np.eye(6) + np.triu(np.ones((6, 6)), 1)), "not symmetric"),
    (dict(R_i_j=2 * np.eye(3)), "not a rotation"),
    (dict(R_i_j=np.diag([1.0, 1.0, -1.0])), "not a rotation"),
    (dict(t_i_j=[np.nan, 0, 0]), "not finite"),
])
def test_bad_measurement_names_its_position(changes, message):
    t, ms = _small()
    with pytest.raises(TrajectoryError, match=message) as info:
        fuse_relative_poses(t, _replace(ms, 3, **changes))
    assert info.value.position == "measurement 3"


def test_disconnected_keyframe_and_bad_times_are_reported():
    t, ms = _small()
    with pytest.raises(TrajectoryError, match="connects") as info:
        fuse_relative_poses(t, [m for m in ms if 3 not in (m.i, m.j)])
    assert info.value.position == "keyframe 3"
    bad_t = t.copy()
    bad_t[2] = bad_t[1]
    with pytest.raises(TrajectoryError, match="not later") as info:
        fuse_relative_poses(bad_t, ms)
    assert info.value.position == "keyframe 2"
    with pytest.raises(TrajectoryError, match="integer microseconds"):
        fuse_relative_poses(t * 1e-6, ms)


def test_bad_options_raise_config_error():
    t, ms = _small()
    with pytest.raises(ConfigError, match="robust"):
        fuse_relative_poses(t, ms, robust="tukey")
    with pytest.raises(ConfigError, match="robust_k"):
        fuse_relative_poses(t, ms, robust_k=-1.0)
    with pytest.raises(ConfigError, match="method"):
        fuse_relative_poses(t, ms, method="gauss-newton")
    with pytest.raises(ConfigError, match="prior_pose"):
        fuse_relative_poses(t, ms, prior_pose=np.eye(3))
    with pytest.raises(ConfigError, match="orthonormal"):
        fuse_relative_poses(t, ms, prior_pose=2 * np.eye(4))
    with pytest.raises(ValueError):
        RelativePoseMeasurement(0, 1, np.eye(3), np.zeros(2), np.eye(6))


def test_incremental_graph_rejects_bad_keyframes():
    t, ms = _small()
    inc = IncrementalPoseGraph()
    with pytest.raises(TrajectoryError, match="no keyframe"):
        inc.estimate()
    with pytest.raises(TrajectoryError, match="keyframe 0 cannot"):
        inc.add_keyframe(int(t[0]), [ms[0]])
    inc.add_keyframe(int(t[0]), [])
    with pytest.raises(TrajectoryError, match="at least one") as info:
        inc.add_keyframe(int(t[1]), [])
    assert info.value.position == "keyframe 1"
    with pytest.raises(TrajectoryError, match="expected the new keyframe 1"):
        inc.add_keyframe(int(t[1]), [RelativePoseMeasurement(0, 2, np.eye(3), np.zeros(3),
                                                             np.eye(6))])
    with pytest.raises(TrajectoryError, match="not later"):
        inc.add_keyframe(int(t[0]), [m for m in ms if m.j == 1])
    assert inc.add_keyframe(int(t[1]), [m for m in ms if m.j == 1]) == 1
    assert isinstance(inc.estimate(), FusionResult)
    assert len(inc) == 2


def test_pose_graph_object_exposes_the_gtsam_graph():
    t, ms = _small()
    graph = PoseGraph(t, ms, robust=None)
    assert graph.graph.size() == 1 + len(ms)
    assert graph.initial.size() == len(t)
    result = graph.optimize()
    assert result.final_error <= graph.graph.error(graph.initial)


def test_consistency_is_near_its_degrees_of_freedom_and_scales_with_understated_covariances():
    """Measurements drawn from their covariances (baselines 1-3): at the fused poses the
    residuals keep 1 - p/n of the chi-square (50 keyframes of 6 parameters over 147
    measurements of 6: 0.66; seeds 0-3 gave 0.57-0.68). Declaring the covariances 10x too
    small leaves the Gaussian optimum in place and multiplies the consistency by 10."""
    import dataclasses
    t = keyframe_times()
    T = poses_at(t)
    ms = measurements(T, [1, 2, 3], covariance(), np.random.default_rng(0))
    c = chi2_ratio(fuse_relative_poses(t, ms, prior_pose=T[0], robust=None), ms)
    assert 0.45 < c < 0.9
    small = [dataclasses.replace(m, covariance=m.covariance / 10) for m in ms]
    c10 = chi2_ratio(fuse_relative_poses(t, small, prior_pose=T[0], robust=None),
                                  small)
    assert c10 / c == pytest.approx(10.0, rel=1e-5)
    assert np.isnan(chi2_ratio(fuse_relative_poses(t, ms, prior_pose=T[0]), []))


def _custom_between(m: RelativePoseMeasurement, noise) -> gtsam.CustomFactor:
    """A between factor as a Python ``CustomFactor`` (as the visual-inertial fusion's scaled
    factors are), error ``Z.localCoordinates(X_i^-1 X_j)``."""
    Z = gtsam.Pose3(m.T_i_j())
    i, j = X(m.i), X(m.j)

    def error(this, values, H):
        Xi, Xj = values.atPose3(i), values.atPose3(j)
        if H is None:
            return Z.localCoordinates(Xi.between(Xj))
        Hi, Hj = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        P = Xi.between(Xj, Hi, Hj)
        Hz, Hp = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        e = Z.localCoordinates(P, Hz, Hp)
        H[0], H[1] = Hp @ Hi, Hp @ Hj
        return e

    return gtsam.CustomFactor(noise, [i, j], error)


@pytest.mark.parametrize("custom", [False, True])
def test_levenberg_marquardt_from_python_is_gtsams(custom):
    """The iterations driven from Python (for graphs of Python factors) take GTSAM's own
    steps: the same iterations and the same poses (to rounding: measured bit for bit with the
    Python factors, 1e-16 apart with GTSAM's own), from a start far enough off that steps are
    refused and lambda grows, with Huber factors on 10 % outliers."""
    from pcaflow.vo.fusion import PoseGraphOptions, _levenberg_marquardt_from_python, robust_noise
    rng = np.random.default_rng(4)
    T = poses_at(keyframe_times())
    ms, _ = with_outliers(measurements(T, (1, 2), covariance(), rng), 0.1, rng)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T[0]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    for m in ms:
        noise = robust_noise(m.covariance, "huber", None)
        graph.add(_custom_between(m, noise) if custom else
                  gtsam.BetweenFactorPose3(X(m.i), X(m.j), gtsam.Pose3(m.T_i_j()), noise))
    start = gtsam.Values()
    for k in range(len(T)):        # every pose 0.3 rad and 0.3 m off
        start.insert(X(k), gtsam.Pose3(T[k]).compose(gtsam.Pose3.Expmap(rng.normal(0, 0.3, 6))))
    opts = PoseGraphOptions()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(opts.max_iterations)
    params.setRelativeErrorTol(opts.relative_error_tol)
    params.setAbsoluteErrorTol(opts.absolute_error_tol)
    ref = gtsam.LevenbergMarquardtOptimizer(graph, start, params)
    want = ref.optimize()
    got, iterations = _levenberg_marquardt_from_python(graph, start, opts)
    assert iterations == ref.iterations() > 5
    assert ref.lambda_() > 1e-5 * 10 ** -ref.iterations()     # some steps were refused
    for k in range(len(T)):
        np.testing.assert_allclose(got.atPose3(X(k)).matrix(), want.atPose3(X(k)).matrix(),
                                   rtol=0, atol=1e-12)
