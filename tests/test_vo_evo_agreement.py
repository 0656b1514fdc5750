"""pcaflow.vo trajectory metrics agree with evo (the reference implementation) on the same input.

Times are kept near zero (10 s) here: evo holds timestamps as float seconds, which at a Unix
time base (1.4e9 s) resolve only ~0.2 us and would blur its interpolation, not ours.
"""

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

evo_sync = pytest.importorskip("evo.core.sync")
from evo.core import geometry, metrics  # noqa: E402
from evo.core.sync_method import SyncMethod  # noqa: E402
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402

from pcaflow.datasets.trajectory import Trajectory  # noqa: E402
from pcaflow.vo.align import Alignment, align_trajectory, associate, umeyama  # noqa: E402
from pcaflow.vo.trajectory_metrics import (absolute_errors, evaluate_trajectory,  # noqa: E402
                                           pairs_by_frames, pairs_by_time, relative_errors)

T0 = 10_000_000  # us
REL = 1e-9


def smooth_trajectory(t_us, seed=0):
    """Smooth synthetic 6-DoF motion: sums of sinusoids in position (m) and rotation vector."""
    rng = np.random.default_rng(seed)
    t = (np.asarray(t_us, np.int64) - T0) * 1e-6
    amp, freq, ph = rng.uniform(0.3, 1.5, 3), rng.uniform(0.2, 0.8, 3), rng.uniform(0, 6, 3)
    p = amp * np.sin(freq * t[:, None] + ph) + np.array([0.1, -0.05, 0.02]) * t[:, None]
    ramp, rfreq, rph = rng.uniform(0.2, 0.9, 3), rng.uniform(0.3, 1.2, 3), rng.uniform(0, 6, 3)
    rv = ramp * np.sin(rfreq * t[:, None] + rph)
    return Trajectory(t_us, p, Rotation.from_rotvec(rv).as_quat())


def to_evo(traj):
    return PoseTrajectory3D(positions_xyz=traj.p_w_b.copy(),
                            orientations_quat_wxyz=traj.quat_xyzw[:, [3, 0, 1, 2]].copy(),
                            timestamps=traj.t_us * 1e-6)


def noisy_estimate(gt_dense, t_est_us, seed, *, sigma_p=0.02, sigma_r=0.01):
    """A drifting, noisy estimate in its own world frame and scale, at its own times."""
    rng = np.random.default_rng(seed)
    true = gt_dense.interpolate(t_est_us)
    n = len(true)
    p = true.p_w_b + np.cumsum(rng.normal(0, sigma_p, (n, 3)), axis=0) * 0.1 \
        + rng.normal(0, sigma_p, (n, 3))
    rot = true.rotations() * Rotation.from_rotvec(rng.normal(0, sigma_r, (n, 3)))
    drifted = Trajectory(true.t_us, p, rot.as_quat())
    R = Rotation.from_rotvec([0.4, -0.9, 1.7]).as_matrix()
    return Alignment("x", R, np.array([1.5, -0.7, 0.2]), 0.37, 0).apply(drifted)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(42)
    t_gt = T0 + np.cumsum(rng.integers(7_000, 9_700, 1_500))  # ~120 Hz mocap with jitter
    gt = smooth_trajectory(t_gt, seed=5)
    t_est = T0 + 150_000 + np.cumsum(rng.integers(30_000, 37_000, 300))  # ~30 Hz
    est = noisy_estimate(gt, t_est - 0, seed=6)
    return est, gt


def evo_pair(est, gt, *, max_diff_s=0.01, offset_s=0.0, sync=SyncMethod.nearest_time):
    return evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_diff_s,
                                           offset_2=offset_s, sync_method=sync)


# -- association ----------------------------------------------------------------------------
@pytest.mark.parametrize("offset_us", [0, 4_321, -25_000])
def test_nearest_association_matches_evo(data, offset_us):
    est, gt = data
    est = est.with_time_offset(-offset_us)  # our offset_us undoes this shift
    ref_e, est_e = evo_pair(est, gt, offset_s=offset_us * 1e-6)
    a = associate(est, gt, max_diff_us=10_000, offset_us=offset_us)
    assert len(a) == est_e.num_poses > 250
    np.testing.assert_array_equal(np.round(est_e.timestamps * 1e6).astype(np.int64), a.est.t_us)
    np.testing.assert_array_equal(np.round(ref_e.timestamps * 1e6).astype(np.int64), a.gt.t_us)


def test_nearest_association_matches_evo_when_the_estimate_is_denser(data):
    est, gt = data
    dense_est = noisy_estimate(gt, gt.t_us[20:-20:1] + 1_111, seed=8)
    sparse_gt = gt[::9]
    ref_e, est_e = evo_pair(dense_est, sparse_gt, max_diff_s=0.003)
    a = associate(dense_est, sparse_gt, max_diff_us=3_000)
    assert len(a) == est_e.num_poses > 100
    np.testing.assert_array_equal(np.round(est_e.timestamps * 1e6).astype(np.int64), a.est.t_us)
    np.testing.assert_array_equal(np.round(ref_e.timestamps * 1e6).astype(np.int64), a.gt.t_us)


def test_interpolated_association_matches_evo(data):
    est, gt = data
    ref_e, est_e = evo_pair(est, gt, sync=SyncMethod.interpolation)
    a = associate(est, gt, max_diff_us=10_000, method="interpolate")
    assert len(a) == est_e.num_poses
    np.testing.assert_allclose(a.gt.p_w_b, ref_e.positions_xyz, rtol=0, atol=1e-9)
    ang = (a.gt.rotations().inv() * Rotation.from_quat(
        ref_e.orientations_quat_wxyz[:, [1, 2, 3, 0]])).magnitude()
    assert ang.max() < 1e-9


# -- alignment and ATE ----------------------------------------------------------------------
def test_umeyama_matches_evo(data):
    est, gt = data
    a = associate(est, gt)
    for with_scale in (False, True):
        R, t, s = umeyama(a.est.p_w_b, a.gt.p_w_b, with_scale=with_scale)
        Re, te, se = geometry.umeyama_alignment(a.est.p_w_b.T, a.gt.p_w_b.T, with_scale)
        np.testing.assert_allclose(R, Re, rtol=0, atol=1e-12)
        np.testing.assert_allclose(t, te, rtol=0, atol=1e-11)
        assert s == pytest.approx(se, rel=1e-12)


@pytest.mark.parametrize("align, correct_scale", [("se3", False), ("sim3", True)])
@pytest.mark.parametrize("n_align", [None, 40])
def test_ate_matches_evo(data, align, correct_scale, n_align):
    est, gt = data
    ref_e, est_e = evo_pair(est, gt)
    est_e = copy.deepcopy(est_e)
    est_e.align(ref_e, correct_scale=correct_scale, n=-1 if n_align is None else n_align)
    # evo aligns whatever it is given; the first 40 poses (1.3 s) determine the rotation only
    # to 6 deg (Sim(3)) and 64 deg (SE(3) of a 0.37-scaled estimate), which our check would
    # replace by the first pose's: keep them to compare the arithmetic
    ours = evaluate_trajectory(est, gt, align=align, n_align=n_align, on_degenerate="keep")
    assert ours.alignment_check.degenerate == (n_align is not None or align == "se3")
    for relation, value in ((metrics.PoseRelation.translation_part, ours.ate_trans_rmse_m),
                            (metrics.PoseRelation.rotation_angle_deg, ours.ate_rot_rmse_deg)):
        ape = metrics.APE(relation)
        ape.process_data((ref_e, est_e))
        assert value == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=REL)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_e, est_e))
    np.testing.assert_allclose(ours.ate_trans_m, ape.error, rtol=REL)
    for ours_value, stat in ((ours.ate_trans.mean, metrics.StatisticsType.mean),
                             (ours.ate_trans.median, metrics.StatisticsType.median),
                             (ours.ate_trans.max, metrics.StatisticsType.max)):
        assert ours_value == pytest.approx(ape.get_statistic(stat), rel=REL)


# -- RPE --------------------------------------------------------------------------------------
def _evo_rpe(ref_e, est_e, relation, delta, all_pairs):
    rpe = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=all_pairs)
    rpe.process_data((ref_e, est_e))
    return rpe


@pytest.mark.parametrize("all_pairs", [True, False])
@pytest.mark.parametrize("delta", [1, 10])
def test_rpe_frames_matches_evo(data, all_pairs, delta):
    est, gt = data
    ref_e, est_e = evo_pair(est, gt)
    est_e = copy.deepcopy(est_e)
    est_e.align(ref_e, correct_scale=True)
    a = associate(est, gt)
    _, est_al = align_trajectory(a.est, a.gt, "sim3")
    ours = relative_errors(est_al, a.gt, pairs_by_frames(len(a), delta, all_pairs=all_pairs))
    t_rpe = _evo_rpe(ref_e, est_e, metrics.PoseRelation.translation_part, delta, all_pairs)
    r_rpe = _evo_rpe(ref_e, est_e, metrics.PoseRelation.rotation_angle_deg, delta, all_pairs)
    assert len(ours.trans_m) == len(t_rpe.error)
    np.testing.assert_allclose(ours.trans_m, t_rpe.error, rtol=REL)
    np.testing.assert_allclose(ours.rot_deg, r_rpe.error, rtol=REL)
    assert ours.trans.rmse == pytest.approx(t_rpe.get_statistic(metrics.StatisticsType.rmse),
                                            rel=REL)


@pytest.mark.parametrize("all_pairs", [True, False])
def test_rpe_seconds_matches_evo_frames_on_a_uniform_estimate(data, all_pairs):
    _, gt = data
    t_est = T0 + 200_000 + 20_000 * np.arange(500, dtype=np.int64)  # 50 Hz: 1 s = 50 frames
    est = noisy_estimate(gt, t_est, seed=9)
    ref_e, est_e = evo_pair(est, gt)
    assert est_e.num_poses == len(est)
    est_e = copy.deepcopy(est_e)
    est_e.align(ref_e, correct_scale=True)
    ours = evaluate_trajectory(est, gt, align="sim3", rpe_delta_s=1.0, rpe_all_pairs=all_pairs)
    frames = pairs_by_frames(len(est), 50, all_pairs=all_pairs)
    np.testing.assert_array_equal(ours.rpe_time.pairs, frames)
    np.testing.assert_array_equal(pairs_by_time(ours.t_us, 1.0, all_pairs=all_pairs), frames)
    t_rpe = _evo_rpe(ref_e, est_e, metrics.PoseRelation.translation_part, 50, all_pairs)
    r_rpe = _evo_rpe(ref_e, est_e, metrics.PoseRelation.rotation_angle_deg, 50, all_pairs)
    np.testing.assert_allclose(ours.rpe_time.trans_m, t_rpe.error, rtol=REL)
    assert ours.rpe_time.trans.rmse == pytest.approx(
        t_rpe.get_statistic(metrics.StatisticsType.rmse), rel=REL)
    assert ours.rpe_time.rot.rmse == pytest.approx(
        r_rpe.get_statistic(metrics.StatisticsType.rmse), rel=REL)


def test_absolute_rotation_error_matches_evo_per_pose(data):
    est, gt = data
    ref_e, est_e = evo_pair(est, gt)
    est_e = copy.deepcopy(est_e)
    est_e.align(ref_e, correct_scale=False)
    a = associate(est, gt)
    _, est_al = align_trajectory(a.est, a.gt, "se3")
    _, rot = absolute_errors(est_al, a.gt)
    ape = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape.process_data((ref_e, est_e))
    np.testing.assert_allclose(rot, ape.error, rtol=REL)
