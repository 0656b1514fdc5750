"""Visual-inertial fusion (pcaflow.vo.imu_fusion) on synthetic IMU and monocular relative poses.

The trajectory of tests/test_vo_fusion.py; IMU samples at 1 kHz from the same analytic motion:
``gyro = omega_b``, ``accel = R_w_b^T (a_w - g)`` with ``g = (0, 0, -9.81)`` (world z up), plus
white noise at the default densities of ImuFusionOptions and a small constant bias. The visual
translations are multiplied by an unknown factor 0.37, so the metric scale is 1 / 0.37.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from test_vo_fusion import (N_KEYFRAMES, SIGMA_ROT, SIGMA_TRANS, T0_US, ate, covariance,
                            keyframe_times, measurements, motion, poses_at, with_outliers)
from pcaflow.datasets.imu import ImuSamples
from pcaflow.errors import ConfigError, TrajectoryError
from pcaflow.vo.imu_fusion import (ImuFusionOptions, ImuFusionResult, fuse_with_imu,
                                   preintegrate, preintegration_params)

VISUAL_SCALE = 0.37                       # visual units per metre
ACCEL_BIAS = np.array([0.04, -0.03, 0.05])  # m/s^2
GYRO_BIAS = np.array([0.003, -0.002, 0.004])  # rad/s
IMU_RATE_HZ = 1000
G_W = np.array([0.0, 0.0, -9.81])


def synthetic_imu(t_us: np.ndarray, rng, *, noise: bool = True, bias: bool = True) -> ImuSamples:
    """1 kHz samples of the body of :func:`motion` (the IMU), from 5 ms before the first
    keyframe to 5 ms after the last."""
    o = ImuFusionOptions()
    t = np.arange(t_us[0] - 5000, t_us[-1] + 5001, 1_000_000 // IMU_RATE_HZ, dtype=np.int64)
    R, _, _, a, omega = motion((t - T0_US) * 1e-6)
    accel = np.einsum("nji,nj->ni", R, a - G_W)
    gyro = omega.copy()
    if bias:
        accel, gyro = accel + ACCEL_BIAS, gyro + GYRO_BIAS
    if noise:
        accel = accel + rng.normal(0, o.accel_noise_density * np.sqrt(IMU_RATE_HZ), accel.shape)
        gyro = gyro + rng.normal(0, o.gyro_noise_density * np.sqrt(IMU_RATE_HZ), gyro.shape)
    return ImuSamples(t, gyro, accel, info={"path": "synthetic-imu.txt"})


def rig(T_b_c: np.ndarray | None = None, seed: int = 0, baselines=(1, 2)):
    """Keyframe times, true body and camera poses, monocular measurements (camera frames,
    translation x VISUAL_SCALE), IMU samples."""
    t = keyframe_times()
    T_b = poses_at(t)
    T_c = T_b if T_b_c is None else T_b @ T_b_c
    cov = covariance(SIGMA_ROT, SIGMA_TRANS * VISUAL_SCALE)
    ms = measurements(T_c, baselines, cov, np.random.default_rng(seed), scale=VISUAL_SCALE)
    imu = synthetic_imu(t, np.random.default_rng(seed + 1000))
    return t, T_b, T_c, ms, imu


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                              -1.0, 1.0))))


# -- preintegration of the synthetic samples ---------------------------------------------------
def test_preintegration_predicts_the_true_motion():
    """Noise-free, bias-free samples preintegrated between keyframes carry the true state to
    the next keyframe (checks both the synthetic IMU model and the interval cutting)."""
    t = keyframe_times(6)
    imu = synthetic_imu(t, None, noise=False, bias=False)
    R, p, v, *_ = motion((t - T0_US) * 1e-6)
    params = preintegration_params(ImuFusionOptions())
    pims = preintegrate(imu, t, params, gtsam.imuBias.ConstantBias())
    for k, pim in enumerate(pims):
        assert abs(pim.deltaTij() - 0.05) < 1e-12
        pred = pim.predict(gtsam.NavState(gtsam.Rot3(R[k]), p[k], v[k]),
                           gtsam.imuBias.ConstantBias())
        assert np.linalg.norm(pred.position() - p[k + 1]) < 2e-5          # m
        assert np.linalg.norm(pred.velocity() - v[k + 1]) < 2e-4          # m/s
        rot = Rotation.from_matrix(R[k + 1].T @ pred.attitude().matrix()).magnitude()
        assert rot < 1e-6                                                # rad


def test_keyframes_between_samples_are_integrated_over_their_exact_interval():
    t = keyframe_times(4) + 321    # keyframes 0.321 ms after an IMU sample
    imu = synthetic_imu(t, None, noise=False, bias=False)
    params = preintegration_params(ImuFusionOptions())
    pims = preintegrate(imu, t, params, gtsam.imuBias.ConstantBias())
    assert all(abs(p.deltaTij() - 0.05) < 1e-12 for p in pims)
    R, p, v, *_ = motion((t - T0_US) * 1e-6)
    pred = pims[1].predict(gtsam.NavState(gtsam.Rot3(R[1]), p[1], v[1]),
                           gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(pred.position() - p[2]) < 2e-5


# -- fusion -----------------------------------------------------------------------------------
def test_recovers_metric_scale_and_gravity():
    t, T_b, _, ms, imu = rig()
    r = fuse_with_imu(t, ms, imu, prior_pose=T_b[0], covariances=True)
    assert isinstance(r, ImuFusionResult)
    true_scale = 1.0 / VISUAL_SCALE
    assert abs(r.scale / true_scale - 1.0) < 0.05
    # the marginal standard deviation of the scale describes the actual error
    assert abs(r.scale - true_scale) < 4 * r.scale_std
    assert r.scale_std < 0.02 * true_scale
    assert angle_deg(r.gravity_w, G_W) < 1.5
    np.testing.assert_allclose(r.T_w_c[0], T_b[0], atol=1e-6)
    np.testing.assert_array_equal(r.t_us, t)
    # metric trajectory (rigid alignment only) vs the visual-only one (similarity alignment)
    metric = ate(r.T_w_c[:, :3, 3], T_b[:, :3, 3])
    visual = ate(r.visual.T_w_c[:, :3, 3], T_b[:, :3, 3], with_scale=True)
    assert metric < SIGMA_TRANS * np.sqrt(N_KEYFRAMES / 2)
    assert metric < 1.5 * visual
    _, _, v, *_ = motion((t - T0_US) * 1e-6)
    assert np.sqrt(((r.velocity_w_m_s - v) ** 2).sum(1).mean()) < 0.05       # m/s
    # in the gravity-aligned frame gravity is -z
    np.testing.assert_allclose(r.T_g_w[:3, :3] @ r.gravity_w, [0, 0, -1], atol=1e-9)
    assert r.covariances.shape == (N_KEYFRAMES, 6, 6)
    assert np.all(np.linalg.eigvalsh(r.covariances) > 0)
    assert r.iterations >= 1


def test_joint_scale_is_the_minimum_of_the_profile(monkeypatch):
    """The scale as a graph variable (one solve, CustomFactor visual factors) against the
    profile: the fixed-scale graph solved at s e^{+-h} has a larger error than the joint
    optimum, by the amount the joint marginal of log s predicts (error = chi^2 / 2)."""
    import gtsam
    from pcaflow.vo import imu_fusion as F
    seen = {}

    class Recorded(F._ScaledGraph):
        def __init__(self, *a):
            super().__init__(*a)
            seen["model"] = self

    solve = F.levenberg_marquardt

    def recording_solve(graph, initial, options, python_factors=False):
        values, n = solve(graph, initial, options, python_factors)
        seen["values"], seen["options"] = values, options
        return values, n

    monkeypatch.setattr(F, "_ScaledGraph", Recorded)
    monkeypatch.setattr(F, "levenberg_marquardt", recording_solve)
    t, T_b, _, ms, imu = rig(seed=3)
    r = fuse_with_imu(t, ms, imu, prior_pose=T_b[0])
    model, joint = seen["model"], seen["values"]
    u = float(np.log(r.scale))
    assert joint.atVector(F.SCALE_KEY)[0] == pytest.approx(u)
    rest = gtsam.Values(joint)
    rest.erase(F.SCALE_KEY)
    sigma_u = r.scale_std / r.scale
    h = 2.0 * sigma_u
    profile = {}
    for du in (-h, 0.0, h):
        g = model.graph(float(np.exp(u + du)))
        values, _ = solve(g, rest, seen["options"])
        profile[du] = g.error(values)
    assert profile[0.0] == pytest.approx(r.final_error, rel=1e-6)
    assert profile[-h] > profile[0.0] and profile[h] > profile[0.0]
    # a quadratic profile rises by (du / sigma)^2 / 2 = 2 at two sigma
    rise = 0.5 * (profile[-h] + profile[h]) - profile[0.0]
    assert rise == pytest.approx(2.0, rel=0.15)


def test_a_given_visual_solution_is_used_as_is():
    from pcaflow.vo.fusion import fuse_relative_poses
    t, T_b, _, ms, imu = rig(seed=4)
    visual = fuse_relative_poses(t, ms, prior_pose=T_b[0], robust="huber")
    a = fuse_with_imu(t, ms, imu, prior_pose=T_b[0])
    b = fuse_with_imu(t, ms, imu, prior_pose=T_b[0], visual=visual)
    assert b.visual is visual
    np.testing.assert_allclose(a.T_w_c, b.T_w_c, atol=1e-9)
    assert a.scale == pytest.approx(b.scale, rel=1e-9)
    with pytest.raises(ConfigError, match="other keyframes"):
        fuse_with_imu(t[:-1], [m for m in ms if m.j < len(t) - 1], imu, visual=visual)


def test_extrinsic_and_outliers():
    """Camera rotated and offset from the IMU, 5 % gross visual outliers, Huber kernel."""
    T_b_c = np.eye(4)
    T_b_c[:3, :3] = Rotation.from_euler("xyz", [90, 5, -10], degrees=True).as_matrix()
    T_b_c[:3, 3] = [0.05, -0.02, 0.03]
    t, T_b, T_c, ms, imu = rig(T_b_c, seed=1, baselines=(1, 2, 3))
    dirty, _ = with_outliers(ms, 0.05, np.random.default_rng(11))
    r = fuse_with_imu(t, dirty, imu, T_imu_cam=T_b_c, prior_pose=T_c[0], robust="huber")
    assert abs(r.scale * VISUAL_SCALE - 1.0) < 0.05
    # gravity in the world of T_c[0] (the true world): straight down
    assert angle_deg(r.gravity_w, G_W) < 1.5
    assert ate(r.T_w_c[:, :3, 3], T_c[:, :3, 3]) < SIGMA_TRANS * np.sqrt(N_KEYFRAMES / 2)
    # rotations drift as a random walk of the visual noise (the gyroscope bias is only known
    # to that precision); a surviving 0.3 rad outlier would break this bound
    rot_err = Rotation.from_matrix(np.swapaxes(r.T_w_c[:, :3, :3], 1, 2) @ T_c[:, :3, :3])
    assert rot_err.magnitude().max() < 3 * SIGMA_ROT * np.sqrt(N_KEYFRAMES)


def test_known_scale_is_kept_and_identity_prior_gives_gravity_in_camera_0():
    t, T_b, _, ms, imu = rig(seed=2)
    r = fuse_with_imu(t, ms, imu, scale=1.0 / VISUAL_SCALE)
    assert r.scale == 1.0 / VISUAL_SCALE and np.isnan(r.scale_std)
    np.testing.assert_allclose(r.T_w_c[0], np.eye(4), atol=1e-6)
    # world = camera 0: gravity is R_w_c0^T g
    assert angle_deg(r.gravity_w, T_b[0, :3, :3].T @ G_W) < 1.5


# -- errors ------------------------------------------------------------------------------------
def test_imu_must_cover_the_keyframes():
    t, _, _, ms, imu = rig()
    late = imu[10:]
    with pytest.raises(TrajectoryError, match="after the first keyframe") as info:
        fuse_with_imu(t, ms, late)
    assert info.value.position == "sample 0" and info.value.path == "synthetic-imu.txt"
    with pytest.raises(TrajectoryError, match="before the last keyframe"):
        fuse_with_imu(t, ms, imu[:-10])
    shuffled = ImuSamples(imu.t_us[::-1], imu.gyro_rad_s, imu.accel_m_s2)
    with pytest.raises(TrajectoryError, match="earlier than"):
        fuse_with_imu(t, ms, shuffled)


def test_bad_arguments():
    t, _, _, ms, imu = rig()
    with pytest.raises(TrajectoryError, match="at least 3 keyframes"):
        fuse_with_imu(t[:2], [m for m in ms if m.j < 2], imu)
    with pytest.raises(ConfigError, match="scale"):
        fuse_with_imu(t, ms, imu, scale=-1.0)
    with pytest.raises(ConfigError, match="T_imu_cam"):
        fuse_with_imu(t, ms, imu, T_imu_cam=np.eye(3))
    with pytest.raises(ConfigError, match="accel_noise_density"):
        ImuFusionOptions(accel_noise_density=0.0)
    with pytest.raises(TypeError):
        fuse_with_imu(t, ms, np.zeros((10, 7)))


def test_no_acceleration_is_reported_as_degenerate():
    """A pure rotation about a fixed point: the visual translation is zero, so no scale."""
    t = keyframe_times(21)
    R, *_ = motion((t - T0_US) * 1e-6)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = R
    ms = measurements(T, [1, 2], covariance(SIGMA_ROT, 1e-4), np.random.default_rng(3))
    ti = np.arange(t[0], t[-1] + 1, 1000, dtype=np.int64)
    Ri, _, _, _, om = motion((ti - T0_US) * 1e-6)
    imu = ImuSamples(ti, om, np.einsum("nji,j->ni", Ri, -G_W))
    with pytest.raises(TrajectoryError, match="scale is not observable"):
        fuse_with_imu(t, ms, imu)


def test_translation_within_its_noise_is_not_observable():
    """The same data, but the visual translations declared 30x noisier than they are: the
    displacement no longer stands out of the random walk of the k -> k+1 noise."""
    import dataclasses
    t, _, _, ms, imu = rig()
    noisy = [dataclasses.replace(m, covariance=m.covariance * np.diag([1, 1, 1, 900, 900, 900]))
             for m in ms]
    with pytest.raises(TrajectoryError, match="scale is not observable.*times its noise"):
        fuse_with_imu(t, noisy, imu)
    assert abs(fuse_with_imu(t, ms, imu).scale * VISUAL_SCALE - 1.0) < 0.05


def test_halves_with_different_scales_are_not_observable():
    """Visual translations of the second half of the run twice as long: the halves' scales
    disagree by 2x, although each half alone is consistent."""
    import dataclasses
    t, _, _, ms, imu = rig()
    half = len(t) // 2
    mixed = [dataclasses.replace(m, t_i_j=m.t_i_j * (2.0 if m.i >= half else 1.0)) for m in ms
             if m.i >= half or m.j <= half]
    with pytest.raises(TrajectoryError, match="scale is not observable.*half of the keyframes"):
        fuse_with_imu(t, mixed, imu)
