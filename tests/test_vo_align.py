"""Association by time and Umeyama / position-yaw alignment (pcaflow.vo.align)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import ConfigError, TrajectoryError
from pcaflow.vo.align import (Alignment, align_checked, align_trajectory, associate, best_yaw,
                              nearest_matches,
                              umeyama, yaw_alignment)


def smooth_trajectory(t_us, seed=0, info=None):
    """Smooth synthetic 6-DoF motion: sums of sinusoids in position (m) and rotation vector."""
    rng = np.random.default_rng(seed)
    t = (np.asarray(t_us, np.int64) - 1_000_000_000) * 1e-6
    amp, freq, ph = rng.uniform(0.3, 1.5, 3), rng.uniform(0.2, 0.8, 3), rng.uniform(0, 6, 3)
    p = amp * np.sin(freq * t[:, None] + ph) + np.array([0.1, -0.05, 0.02]) * t[:, None]
    ramp, rfreq, rph = rng.uniform(0.2, 0.9, 3), rng.uniform(0.3, 1.2, 3), rng.uniform(0, 6, 3)
    rv = ramp * np.sin(rfreq * t[:, None] + rph)
    return Trajectory(t_us, p, Rotation.from_rotvec(rv).as_quat(), info=info or {})


def random_sim3(seed):
    rng = np.random.default_rng(seed)
    return (Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 2.0, 3),
            float(rng.uniform(0.3, 3.0)))


def transformed(traj, R, t, s):
    return Alignment("sim3", R, t, s, 0).apply(traj)


T0 = 1_000_000_000  # a non-zero time base (us): outputs must keep it


# -- association --------------------------------------------------------------------------------
def test_nearest_matches_tolerance_tie_and_uniqueness():
    long_ = np.array([0, 100, 200, 300, 400])
    # 50 is a tie between 0 and 100 -> the earlier; 149 and 160 both want 200?  149 -> 100
    # (49 < 51); 160 -> 200 (40); 190 -> 200 (10) wins 200 over 160; 1000 too far
    short = np.array([50, 149, 160, 190, 1000])
    i, j = nearest_matches(short, long_, max_diff_us=60)
    assert i.tolist() == [0, 1, 3] and j.tolist() == [0, 1, 2]
    i, j = nearest_matches(short, long_, max_diff_us=10)
    assert i.tolist() == [3] and j.tolist() == [2]


def test_associate_nearest_offset_and_time_base():
    t_gt = T0 + np.arange(0, 2_000_000, 5_000)
    gt = smooth_trajectory(t_gt)
    # the estimate's clock runs 37 ms behind the mocap's: est time = gt time - 37 ms
    t_est = t_gt[::7] - 37_000 + 800
    est = Trajectory(t_est, gt.p_w_b[::7], gt.quat_xyzw[::7])
    a = associate(est, gt, max_diff_us=1_000, offset_us=37_000)
    assert len(a) == len(est)
    assert np.array_equal(a.est.t_us, t_est)  # own time base kept
    assert np.array_equal(a.gt_index, np.arange(len(gt))[::7])
    assert np.all(a.dt_us == -800)
    assert np.array_equal(a.gt.p_w_b, gt.p_w_b[::7])
    # without the offset the nearest samples are 1.2 ms and 3.8 ms away: none within 1 ms
    with pytest.raises(TrajectoryError, match="no estimated pose"):
        associate(est, gt, max_diff_us=1_000)


def test_associate_shorter_gt_is_matched_into_estimate():
    t_est = T0 + np.arange(0, 1_000_000, 1_000)
    est = smooth_trajectory(t_est, seed=1)
    gt = est[::50]
    a = associate(est, gt, max_diff_us=400)
    assert np.array_equal(a.est_index, np.arange(0, len(est), 50))
    assert np.array_equal(a.gt_index, np.arange(len(gt)))


def test_associate_interpolate_positions_and_slerp():
    t_gt = T0 + np.arange(0, 1_000_001, 10_000)  # 100 Hz
    theta = np.linspace(0.0, 1.0, len(t_gt))  # rotation about z, linear in time
    p = np.stack([np.linspace(0, 2, len(t_gt)), np.zeros(len(t_gt)), np.ones(len(t_gt))], 1)
    gt = Trajectory(t_gt, p, Rotation.from_rotvec(theta[:, None] * [0, 0, 1]).as_quat())
    t_est = T0 + np.array([-5_000, 0, 3_000, 255_000, 1_000_000, 1_004_000])
    est = Trajectory(t_est, np.zeros((6, 3)), np.tile([0, 0, 0, 1.0], (6, 1)))
    a = associate(est, gt, method="interpolate", max_diff_us=10_000)
    assert a.est_index.tolist() == [1, 2, 3, 4]  # outside the gt span: dropped
    s = (a.est.t_us - T0) / 1e6
    np.testing.assert_allclose(a.gt.p_w_b[:, 0], 2 * s, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(a.gt.quat_xyzw).as_rotvec()[:, 2], s, atol=1e-12)
    assert np.array_equal(a.gt.t_us, a.est.t_us) and np.all(a.dt_us == 0)
    assert a.gt_index.tolist() == [0, 0, 25, 100]  # a tie takes the earlier sample
    # a gap wider than twice the tolerance is not bridged
    a2 = associate(est, gt, method="interpolate", max_diff_us=4_000)
    assert a2.est_index.tolist() == [1, 4]


def test_associate_rejects_bad_input():
    gt = smooth_trajectory(T0 + np.arange(0, 100_000, 10_000), info={"path": "gt.txt"})
    bad = Trajectory(T0 + np.array([0, 10, 10, 20]), np.zeros((4, 3)),
                     np.tile([0, 0, 0, 1.], (4, 1)),
                     info={"path": "est.txt"})
    with pytest.raises(TrajectoryError, match=r"est\.txt, sample 2"):
        associate(bad, gt)
    with pytest.raises(ConfigError):
        associate(gt, gt, max_diff_us=-1)
    with pytest.raises(ConfigError):
        associate(gt, gt, offset_us=0.5)
    with pytest.raises(ConfigError):
        associate(gt, gt, method="spline")


# -- Umeyama ------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_umeyama_recovers_sim3_exactly(seed):
    R, t, s = random_sim3(seed)
    src = np.random.default_rng(seed + 10).normal(0, 1.0, (50, 3))
    dst = s * src @ R.T + t
    R2, t2, s2 = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-11)
    assert s2 == pytest.approx(s, rel=1e-12)
    # SE(3): scale stays 1, and on rigid data the rigid transform is exact
    R3, t3, s3 = umeyama(src, src @ R.T + t, with_scale=False)
    assert s3 == 1.0
    np.testing.assert_allclose(R3, R, atol=1e-12)
    np.testing.assert_allclose(t3, t, atol=1e-11)


def test_umeyama_with_noise_is_within_noise():
    rng = np.random.default_rng(5)
    R, t, s = random_sim3(5)
    n, sigma = 500, 0.01
    src = rng.normal(0, 1.0, (n, 3))
    dst = s * src @ R.T + t + rng.normal(0, sigma, (n, 3))
    R2, t2, s2 = umeyama(src, dst, with_scale=True)
    # standard errors ~ sigma / (s sqrt(n)) rad, sigma / sqrt(n) m: 4.5e-4 / s, 4.5e-4
    ang = Rotation.from_matrix(R2.T @ R).magnitude()
    assert ang < 5 * sigma / (s * np.sqrt(n))
    assert abs(s2 / s - 1) < 5 * sigma / (s * np.sqrt(n))
    # the fitted map at the points: 7 parameters from 3n coordinates, rms ~ sigma sqrt(7 / 3n)
    resid = np.linalg.norm(s2 * src @ R2.T + t2 - (s * src @ R.T + t), axis=1)
    assert np.sqrt(np.mean(resid ** 2)) < 3 * sigma * np.sqrt(7 / (3 * n))


def test_umeyama_mirrored_data_gives_a_rotation():
    src = np.random.default_rng(3).normal(0, 1, (30, 3))
    R, _, _ = umeyama(src, src * [1, 1, -1], with_scale=False)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_collinear_is_an_error():
    src = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 0.5])
    with pytest.raises(TrajectoryError, match="collinear"):
        umeyama(src, src, with_scale=True, path="run.csv")


# -- trajectory alignment -----------------------------------------------------------------------
@pytest.mark.parametrize("method", ["sim3", "se3"])
def test_align_trajectory_recovers_transform_and_rotations(method):
    gt = smooth_trajectory(T0 + np.arange(0, 3_000_000, 20_000), seed=4)
    R, t, s = random_sim3(4)
    if method == "se3":
        s = 1.0
    # the estimate lives in a frame where gt = S est  =>  est = S^-1 gt
    inv = Alignment("sim3", R.T, -(R.T @ t) / s, 1.0 / s, 0)
    est = inv.apply(gt)
    a, est_al = align_trajectory(est, gt, method)
    np.testing.assert_allclose(a.R_gt_est, R, atol=1e-10)
    np.testing.assert_allclose(a.t_gt_est_m, t, atol=1e-9)
    assert a.scale == pytest.approx(s, rel=1e-10) and a.n_used == len(gt)
    np.testing.assert_allclose(est_al.p_w_b, gt.p_w_b, atol=1e-9)
    ang = (est_al.rotations().inv() * gt.rotations()).magnitude()
    assert ang.max() < 1e-9
    assert np.array_equal(est_al.t_us, est.t_us)


def test_align_does_not_modify_inputs():
    gt = smooth_trajectory(T0 + np.arange(0, 1_000_000, 20_000), seed=6)
    est = transformed(gt, *random_sim3(6))
    p0, q0 = est.p_w_b.copy(), est.quat_xyzw.copy()
    align_trajectory(est, gt, "sim3")
    assert np.array_equal(est.p_w_b, p0) and np.array_equal(est.quat_xyzw, q0)


def test_posyaw_recovers_yaw_and_translation():
    gt = smooth_trajectory(T0 + np.arange(0, 3_000_000, 20_000), seed=7)
    yaw, t = 0.7, np.array([1.0, -2.0, 0.3])
    Rz = Rotation.from_rotvec([0, 0, yaw]).as_matrix()
    est = Alignment("posyaw", Rz.T, -Rz.T @ t, 1.0, 0).apply(gt)
    a, est_al = align_trajectory(est, gt, "posyaw")
    np.testing.assert_allclose(a.R_gt_est, Rz, atol=1e-12)
    np.testing.assert_allclose(a.t_gt_est_m, t, atol=1e-12)
    np.testing.assert_allclose(est_al.p_w_b, gt.p_w_b, atol=1e-12)
    # only a rotation about z: even with a tilted estimate it never leaves z fixed
    tilt = Rotation.from_rotvec([0.3, 0.0, 0.0]).as_matrix()
    a2, _ = align_trajectory(Alignment("x", tilt, np.zeros(3), 1.0, 0).apply(gt), gt, "posyaw")
    assert a2.R_gt_est[2, 2] == pytest.approx(1.0) and np.allclose(a2.R_gt_est[2, :2], 0)


def test_yaw_alignment_is_least_squares():
    rng = np.random.default_rng(8)
    src = rng.normal(0, 1, (40, 3))
    dst = src @ Rotation.from_rotvec([0, 0, -1.1]).as_matrix().T + [0.5, 0, 0] \
        + rng.normal(0, 0.05, (40, 3))
    R, t = yaw_alignment(src, dst)

    def cost(theta):
        Rz = Rotation.from_rotvec([0, 0, theta]).as_matrix()
        tt = dst.mean(0) - Rz @ src.mean(0)
        return np.sum((dst - src @ Rz.T - tt) ** 2)
    th = best_yaw(R)
    assert cost(th) <= min(cost(th + 1e-4), cost(th - 1e-4))


def test_n_align_uses_only_the_first_poses():
    gt = smooth_trajectory(T0 + np.arange(0, 3_000_000, 20_000), seed=9)
    R, t, s = random_sim3(9)
    inv = Alignment("sim3", R.T, -(R.T @ t) / s, 1.0 / s, 0)
    est = inv.apply(gt)
    # the estimate drifts away after pose 30
    p = est.p_w_b.copy()
    p[30:] += np.linspace(0, 1, len(p) - 30)[:, None] * [0.5, 0.2, -0.3]
    est = Trajectory(est.t_us, p, est.quat_xyzw)
    a, est_al = align_trajectory(est, gt, "sim3", n_align=30)
    assert a.n_used == 30 and a.scale == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(est_al.p_w_b[:30], gt.p_w_b[:30], atol=1e-9)
    a_all, _ = align_trajectory(est, gt, "sim3")
    assert abs(a_all.scale - s) > 1e-3  # the drifted part moves an all-pose fit


@pytest.mark.parametrize("method", ["se3", "posyaw"])
def test_n_align_one_uses_the_first_pose(method):
    gt = smooth_trajectory(T0 + np.arange(0, 1_000_000, 20_000), seed=10)
    R = Rotation.from_rotvec([0, 0, 0.4] if method == "posyaw" else [0.3, -0.2, 0.4]).as_matrix()
    t = np.array([0.2, 0.1, -0.4])
    est = Alignment("x", R.T, -R.T @ t, 1.0, 0).apply(gt)
    p = est.p_w_b.copy()
    p[1:] += 0.3  # everything but the first pose is off
    est = Trajectory(est.t_us, p, est.quat_xyzw)
    a, est_al = align_trajectory(est, gt, method, n_align=1)
    np.testing.assert_allclose(a.R_gt_est, R, atol=1e-12)
    np.testing.assert_allclose(est_al.p_w_b[0], gt.p_w_b[0], atol=1e-12)


def test_align_rejects_bad_options():
    gt = smooth_trajectory(T0 + np.arange(0, 1_000_000, 20_000))
    with pytest.raises(ConfigError):
        align_trajectory(gt, gt, "sim2")
    with pytest.raises(ConfigError):
        align_trajectory(gt, gt, "sim3", n_align=2)
    with pytest.raises(ConfigError):
        align_trajectory(gt, gt, "se3", n_align=0)
    with pytest.raises(ValueError):
        align_trajectory(gt, gt[1:], "se3")
    a, out = align_trajectory(gt, gt, "none")
    assert a.scale == 1.0 and np.array_equal(out.p_w_b, gt.p_w_b)


# -- degenerate alignments ------------------------------------------------------------------------
def _short_rotating_clip(seed=4, n=6):
    """A camera that mostly rotates: n poses 20 ms apart, about 9 mm of path and 3 degrees of
    rotation (as the real ECD shapes_rotation clip), and an estimate whose positions carry
    0.6 mm of noise and whose orientations 0.3 degrees."""
    rng = np.random.default_rng(seed)
    t = T0 + 20_000 * np.arange(n, dtype=np.int64)
    s = np.arange(n) / (n - 1)
    p = np.stack([0.009 * s, 0.001 * np.sin(3 * s), 0.0005 * s ** 2], axis=1)
    rot = Rotation.from_rotvec(np.outer(s, np.radians([0.5, 3.0, 1.0])))
    gt = Trajectory(t, p, rot.as_quat())
    noise = Rotation.from_rotvec(np.radians(0.3) * rng.normal(size=(n, 3)) / np.sqrt(3))
    est = Trajectory(t, p + rng.normal(0, 0.0006, p.shape), (rot * noise).as_quat())
    return est, gt


def test_a_well_excited_alignment_is_determined():
    gt = smooth_trajectory(T0 + np.arange(0, 10_000_000, 50_000), seed=2)
    rng = np.random.default_rng(2)
    est = Trajectory(gt.t_us, gt.p_w_b + rng.normal(0, 0.01, gt.p_w_b.shape), gt.quat_xyzw)
    for method in ("sim3", "se3", "posyaw"):
        a, est_al, check = align_checked(est, gt, method)
        assert not check.degenerate and check.message == "" and check.used == method
        assert 0 < check.rot_sigma_deg < 0.5 and a.n_used == len(gt)
        assert check.residual_m == pytest.approx(0.01, rel=0.15)


def test_rotation_sigma_of_the_check_matches_the_spread_of_refits():
    """The linearised 1-sigma about the least determined axis against 300 refits of a thin,
    noisy point set (its principal axis x): within 25 %."""
    rng = np.random.default_rng(7)
    n = 40
    p = np.stack([np.linspace(-1, 1, n), 0.05 * rng.normal(size=n), 0.03 * rng.normal(size=n)], 1)
    gt = Trajectory(T0 + 10_000 * np.arange(n, dtype=np.int64), p, np.tile([0, 0, 0, 1.0], (n, 1)))
    sigma = 0.004
    angles, predicted = [], []
    for _ in range(300):
        est = Trajectory(gt.t_us, p + rng.normal(0, sigma, p.shape), gt.quat_xyzw)
        a, _, check = align_checked(est, gt, "se3", limit_deg=90)
        angles.append(Rotation.from_matrix(a.R_gt_est).as_rotvec()[0])
        predicted.append(check.rot_sigma_deg)
    assert np.degrees(np.std(angles)) == pytest.approx(np.median(predicted), rel=0.25)


def test_a_short_rotating_clip_falls_back_to_the_first_pose():
    est, gt = _short_rotating_clip()
    kept, kept_al, check = align_checked(est, gt, "sim3", on_degenerate="keep")
    assert check.degenerate and check.used == "sim3" and check.rot_sigma_deg > 2.0
    # the position fit turns the estimate far away from the orientations it should match
    kept_rot = np.degrees((kept_al.rotations().inv() * gt.rotations()).magnitude()).max()
    assert kept_rot > 10
    a, est_al, check = align_checked(est, gt, "se3")
    assert check.degenerate and check.used == "se3" and a.n_used == 1 and a.scale == 1.0
    np.testing.assert_allclose(est_al.p_w_b[0], gt.p_w_b[0], atol=1e-12)
    # sim3: the first pose's rotation, scale and translation from the positions
    scaled = Alignment("x", np.eye(3), np.zeros(3), 0.5, 0).apply(est)
    a, est_al, check = align_checked(scaled, gt, "sim3")
    assert check.degenerate and check.used == "sim3" and a.n_used == 1
    assert a.scale == pytest.approx(2.0, rel=0.15) and "scale" in check.action
    assert "degenerate" in check.message and "first pose" in check.message
    assert "limit 2 deg" in check.message and "6 poses" in check.message
    origin_rot = np.degrees((est_al.rotations().inv() * gt.rotations()).magnitude()).max()
    assert origin_rot < 1.5
    with pytest.raises(TrajectoryError, match="degenerate"):
        align_checked(est, gt, "sim3", on_degenerate="error")
    a, _, check = align_checked(est, gt, "posyaw")
    assert check.used == "posyaw" and a.n_used == 1 and "position and yaw" in check.action


def test_alignments_the_fit_cannot_make_are_degenerate_too():
    gt = smooth_trajectory(T0 + np.arange(0, 2_000_000, 100_000))
    a, est_al, check = align_checked(gt[:2], gt[:2], "sim3")
    assert check.degenerate and "at least 3" in check.message and a.n_used == 1
    np.testing.assert_allclose(est_al.p_w_b, gt[:2].p_w_b, atol=1e-12)
    line = Trajectory(gt.t_us, np.outer(np.arange(len(gt)), [1.0, 0, 0]), gt.quat_xyzw)
    a, _, check = align_checked(line, line, "se3")
    assert "collinear" in check.reason and check.used == "se3" and a.n_used == 1
    with pytest.raises(TrajectoryError, match="collinear"):
        align_checked(line, line, "se3", on_degenerate="keep")
    # the check never excuses a wrong option
    with pytest.raises(ConfigError, match="n_align"):
        align_checked(gt, gt, "sim3", n_align=0)
    with pytest.raises(ConfigError, match="on_degenerate"):
        align_checked(gt, gt, "sim3", on_degenerate="ignore")
    with pytest.raises(ConfigError, match="alignment method"):
        align_checked(gt, gt, "sim4")
    # "none" and one-pose alignments are always determined
    assert not align_checked(gt[:2], gt[:2], "none")[2].degenerate
    assert not align_checked(gt[:2], gt[:2], "se3", n_align=1)[2].degenerate
