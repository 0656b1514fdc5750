"""ATE, RPE (time deltas and travelled distance) and drift (pcaflow.vo.trajectory_metrics)."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import ConfigError, TrajectoryError
from pcaflow.vo.align import Alignment
from pcaflow.vo.trajectory_metrics import (ErrorStats, EvaluationOptions, evaluate_trajectory,
                                           pairs_by_distance,
                                           pairs_by_frames, pairs_by_time, segment_errors,
                                           segment_lengths)

T0 = 1_468_940_000_000_000  # an ECD-like time base (us)


def smooth_trajectory(t_us, seed=0):
    """Smooth synthetic 6-DoF motion: sums of sinusoids in position (m) and rotation vector."""
    rng = np.random.default_rng(seed)
    t = (np.asarray(t_us, np.int64) - T0) * 1e-6
    amp, freq, ph = rng.uniform(0.3, 1.5, 3), rng.uniform(0.2, 0.8, 3), rng.uniform(0, 6, 3)
    p = amp * np.sin(freq * t[:, None] + ph) + np.array([0.1, -0.05, 0.02]) * t[:, None]
    ramp, rfreq, rph = rng.uniform(0.2, 0.9, 3), rng.uniform(0.3, 1.2, 3), rng.uniform(0, 6, 3)
    rv = ramp * np.sin(rfreq * t[:, None] + rph)
    return Trajectory(t_us, p, Rotation.from_rotvec(rv).as_quat())


def straight_line(length_m=10.0, speed=1.0, dt_us=10_000):
    """Motion along world x at constant speed with constant (identity) orientation."""
    n = int(round(length_m / speed / (dt_us * 1e-6))) + 1
    t = T0 + dt_us * np.arange(n, dtype=np.int64)
    p = np.zeros((n, 3))
    p[:, 0] = speed * (t - T0) * 1e-6
    return Trajectory(t, p, np.tile([0, 0, 0, 1.0], (n, 1)))


def with_poses(traj, p=None, rot=None):
    q = traj.quat_xyzw if rot is None else rot.as_quat()
    return Trajectory(traj.t_us, traj.p_w_b if p is None else p, q)


GT = smooth_trajectory(T0 + np.arange(0, 20_000_000, 20_000), seed=3)  # 20 s at 50 Hz


# -- a trajectory against itself -------------------------------------------------------------------
@pytest.mark.parametrize("align", ["sim3", "se3", "posyaw", "none"])
def test_errors_of_a_trajectory_against_itself_are_zero(align):
    e = evaluate_trajectory(GT, GT, align=align)
    assert e.n == len(GT)
    assert e.ate_trans_rmse_m < 1e-12 and e.ate_rot_rmse_deg < 1e-6
    assert e.drift_percent < 1e-10 and e.final_drift_percent < 1e-10
    assert e.rpe_time.trans.n > 0 and e.rpe_time.trans.max < 1e-12 and e.rpe_time.rot.max < 1e-6
    assert len(e.rpe_segments) == 5
    for seg in e.rpe_segments:
        assert seg.n > 0
        for arr in (seg.trans_m, seg.trans_percent, seg.rot_deg, seg.yaw_deg, seg.gravity_deg):
            assert arr.max() < 1e-6
    assert e.alignment.scale == pytest.approx(1.0, abs=1e-12)
    assert np.array_equal(e.t_us, GT.t_us)


def test_sim3_alignment_removes_a_similarity_and_se3_does_not():
    R = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix()
    est = Alignment("x", R, np.array([3.0, -1.0, 2.0]), 0.4, 0).apply(GT)
    sim = evaluate_trajectory(est, GT, align="sim3")
    assert sim.ate_trans_rmse_m < 1e-9 and sim.alignment.scale == pytest.approx(2.5, rel=1e-10)
    assert max(s.trans_m.max() for s in sim.rpe_segments) < 1e-9
    assert sim.rpe_time.trans.max < 1e-9
    se3 = evaluate_trajectory(est, GT, align="se3")
    assert se3.ate_trans_rmse_m > 0.1
    # relative errors keep the wrong scale: E = (1 - 0.4) * gt motion
    seg = se3.rpe_segments[0]
    np.testing.assert_allclose(seg.trans_m, 0.6 * np.linalg.norm(
        GT.p_w_b[seg.pairs[:, 1]] - GT.p_w_b[seg.pairs[:, 0]], axis=1), rtol=1e-9)


# -- known drifts ------------------------------------------------------------------------------
def test_scale_drift_gives_the_expected_percentages():
    gt = straight_line(10.0)
    k = 0.02
    est = with_poses(gt, p=gt.p_w_b * (1 + k))
    e = evaluate_trajectory(est, gt, align="none", rpe_delta_s=1.0)
    # position error k x(t) grows linearly: mean over the run k L / 2, end k L
    assert e.path_length_m == pytest.approx(10.0, rel=1e-12)
    assert e.drift_percent == pytest.approx(100 * k / 2, rel=1e-9)
    assert e.final_drift_percent == pytest.approx(100 * k, rel=1e-9)
    assert e.ate_trans.max == pytest.approx(k * 10.0, rel=1e-9)
    assert [s.distance_m for s in e.rpe_segments] == [1.0, 2.0, 3.0, 4.0, 5.0]
    for seg in e.rpe_segments:
        assert seg.n > 0
        # as rpg: the error is divided by the nominal length d; near the end of the run the
        # sub-trajectories are shorter (down to 0.8 d) and their error is smaller in proportion
        actual = gt.p_w_b[seg.pairs[:, 1], 0] - gt.p_w_b[seg.pairs[:, 0], 0]
        assert actual.min() >= 0.8 * seg.distance_m - 1e-9
        np.testing.assert_allclose(seg.trans_percent, 100 * k * actual / seg.distance_m, rtol=1e-9)
        full = np.abs(actual - seg.distance_m) < 1e-9
        assert full.sum() > 0.5 * seg.n
        np.testing.assert_allclose(seg.trans_percent[full], 100 * k, rtol=1e-8)
        assert seg.rot_deg.max() == 0.0
    # every 1 s pair: 1 m travelled, 2 cm too far
    assert e.rpe_time.trans.n == len(gt) - 100
    np.testing.assert_allclose(e.rpe_time.trans_m, k * 1.0, rtol=1e-9)


@pytest.mark.parametrize("axis, yaw", [([0, 0, 1], True), ([0, 1, 0], False)])
def test_rotation_drift_per_metre(axis, yaw):
    gt = straight_line(10.0)
    beta = np.radians(1.5)  # rad per metre travelled
    rot = Rotation.from_rotvec(beta * gt.p_w_b[:, :1] * np.asarray(axis, float))
    e = evaluate_trajectory(with_poses(gt, rot=rot), gt, align="none")
    for seg in e.rpe_segments:
        d = gt.p_w_b[seg.pairs[:, 1], 0] - gt.p_w_b[seg.pairs[:, 0], 0]  # actual lengths
        np.testing.assert_allclose(seg.rot_deg, 1.5 * d, rtol=1e-9)
        np.testing.assert_allclose(seg.rot_deg_per_m, 1.5 * d / seg.distance_m, rtol=1e-9)
        np.testing.assert_allclose(seg.yaw_deg if yaw else seg.gravity_deg, 1.5 * d, rtol=1e-9)
        assert (seg.gravity_deg if yaw else seg.yaw_deg).max() < 1e-9
    np.testing.assert_allclose(e.ate_rot_deg, 1.5 * gt.p_w_b[:, 0], rtol=1e-9, atol=1e-12)


def test_constant_rotation_error_is_the_ate_rotation():
    off = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.0, 0.8]))
    est = with_poses(GT, rot=GT.rotations() * off)
    e = evaluate_trajectory(est, GT, align="none")
    np.testing.assert_allclose(e.ate_rot_deg, 2.0, rtol=1e-9)
    assert e.ate_rot.rmse == pytest.approx(2.0, rel=1e-9) and e.ate_trans.max < 1e-12


def test_straight_line_cannot_be_rotationally_aligned():
    gt = straight_line(5.0)
    with pytest.raises(TrajectoryError, match="collinear"):
        evaluate_trajectory(gt, gt, align="se3", on_degenerate="keep")
    with pytest.raises(TrajectoryError, match="degenerate.*collinear"):
        evaluate_trajectory(gt, gt, align="se3", on_degenerate="error")
    # by default the first pose is aligned instead, and the result says so
    e = evaluate_trajectory(gt, gt, align="se3")
    assert e.alignment.n_used == 1 and e.alignment.method == "se3"
    assert len(e.warnings) == 1 and "collinear" in e.warnings[0] and e.ate_trans.max < 1e-12


@pytest.mark.realdata
def test_a_short_real_mocap_clip_is_not_turned_by_a_degenerate_sim3(shared_data):
    """The issue's case: 0.1 s of the real ECD shapes_rotation mocap (5 poses 20 ms apart, as
    the VO's keyframes) against an estimate with 0.5 mm of position and 0.3 deg of rotation
    noise. Sim(3) on those positions turns the estimate by degrees (5.1 deg with this seed; the
    check puts its 1-sigma at 18 deg); the check says so and aligns the first pose's rotation,
    whose rotation error is the noise's."""
    from pcaflow.datasets.registry import read_trajectory
    gt = read_trajectory(shared_data / "ecd_mocap" / "shapes_rotation_2s" / "groundtruth.txt")
    t = gt.t_us[0] + 600_000 + 20_000 * np.arange(5, dtype=np.int64)
    ref = Trajectory(t, gt.interpolate(t).p_w_b, gt.interpolate(t).quat_xyzw)
    rng = np.random.default_rng(5)
    noise = Rotation.from_rotvec(np.radians(0.3) * rng.normal(size=(5, 3)) / np.sqrt(3))
    est = Trajectory(t, ref.p_w_b + rng.normal(0, 0.0005, (5, 3)),
                     (ref.rotations() * noise).as_quat())
    kept = evaluate_trajectory(est, gt, align="sim3", on_degenerate="keep")
    assert kept.alignment_check.degenerate and kept.ate_rot.rmse > 3
    e = evaluate_trajectory(est, gt, align="sim3")
    none = evaluate_trajectory(est, gt, align="none")
    assert e.alignment.n_used == 1 and e.warnings and "first pose" in e.warnings[0]
    assert e.ate_rot.rmse < 1.0 and none.ate_rot.rmse < 1.0


# -- time offset, association in evaluate ---------------------------------------------------------
def test_offset_us_is_applied_to_the_estimate():
    est = GT.with_time_offset(-123_000)  # the estimate's clock is 123 ms behind
    e = evaluate_trajectory(est, GT, align="se3", offset_us=123_000, max_diff_us=1_000)
    assert e.n == len(GT) and e.ate_trans_rmse_m < 1e-12
    assert np.array_equal(e.t_us, est.t_us)
    shifted = evaluate_trajectory(est, GT, align="se3", max_diff_us=10_000)
    assert shifted.ate_trans_rmse_m > 0.01


def test_interpolated_association_in_evaluate():
    dense = smooth_trajectory(T0 + np.arange(0, 10_000_000, 5_000), seed=11)  # 200 Hz
    t_est = T0 + 40_000 + np.arange(0, 9_000_000, 33_333)  # 30 Hz, off the gt grid
    est = smooth_trajectory(t_est, seed=11)
    near = evaluate_trajectory(est, dense, align="se3", association="nearest")
    interp = evaluate_trajectory(est, dense, align="se3", association="interpolate")
    assert interp.n == near.n == len(est)
    # interpolating 5 ms-spaced smooth motion: error O(dt^2), far below the nearest-sample error
    assert interp.ate_trans_rmse_m < 0.05 * near.ate_trans_rmse_m
    assert interp.ate_trans_rmse_m < 1e-4


def test_rpe_time_can_be_skipped_and_options_are_checked():
    e = evaluate_trajectory(GT, GT, align="none", rpe_delta_s=None, rpe_fractions=(0.25,))
    assert e.rpe_time is None and len(e.rpe_segments) == 1
    assert e.rpe_segments[0].fraction == 0.25
    with pytest.raises(ConfigError):
        evaluate_trajectory(GT, GT, align="sim4")
    with pytest.raises(ConfigError):
        evaluate_trajectory(GT, GT, rpe_fractions=(0.0,))
    with pytest.raises(ConfigError):
        evaluate_trajectory(GT, GT, rpe_delta_s=-1.0)


def test_options_round_trip():
    opts = EvaluationOptions(align="se3", rpe_fractions=[0.2, 0.4], rpe_delta_s=0.5,
                             rpe_all_pairs=False)
    est = Alignment("x", np.eye(3), np.array([0.0, 0.1, 0.0]), 1.0, 0).apply(GT)
    e = evaluate_trajectory(est, GT, **dataclasses.asdict(opts))
    assert e.options == opts and e.options.rpe_fractions == (0.2, 0.4)
    assert [s.fraction for s in e.rpe_segments] == [0.2, 0.4]
    assert e.rpe_time.delta == 0.5 and not e.rpe_time.all_pairs
    with pytest.raises(ConfigError):
        EvaluationOptions(association="cubic")


# -- pair selection --------------------------------------------------------------------------------
def _rpg_comparison_reference(d, dist, max_diff):
    """Slow reference of rpg_trajectory_evaluation's comparison-index search."""
    pairs = []
    for i in range(len(d)):
        best, err = -1, max_diff
        for j in range(i, len(d)):
            if abs(d[j] - (d[i] + dist)) < err:
                best, err = j, abs(d[j] - (d[i] + dist))
        if best != -1:
            pairs.append((i, best))
    return np.array(pairs, np.int64).reshape(-1, 2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pairs_by_distance_match_the_reference_search(seed):
    rng = np.random.default_rng(seed)
    steps = rng.exponential(0.05, 300)
    steps[rng.random(300) < 0.2] = 0.0  # stationary stretches: repeated distances, ties
    steps[rng.random(300) < 0.02] = 1.0  # jumps: some starts find nothing within tolerance
    d = np.concatenate([[0.0], np.cumsum(steps)])
    for dist in (0.3, 1.0, 2.5):
        np.testing.assert_array_equal(pairs_by_distance(d, dist),
                                      _rpg_comparison_reference(d, dist, 0.2 * dist))


def test_pairs_by_time_uniform_equals_frames():
    t = T0 + 10_000 * np.arange(200, dtype=np.int64)
    for all_pairs in (True, False):
        for k in (1, 7, 100):
            np.testing.assert_array_equal(pairs_by_time(t, k * 0.01, all_pairs=all_pairs),
                                          pairs_by_frames(len(t), k, all_pairs=all_pairs))


def test_pairs_by_time_irregular_spans():
    rng = np.random.default_rng(4)
    t = T0 + np.cumsum(rng.integers(5_000, 40_000, 400))
    t[200:] += 2_000_000  # a 2 s gap
    for all_pairs in (True, False):
        pr = pairs_by_time(t, 0.5, all_pairs=all_pairs, rel_tol=0.1)
        assert len(pr) > 0
        span = t[pr[:, 1]] - t[pr[:, 0]]
        assert np.all(span >= 500_000) and np.all(span <= 550_000)
        # j is the first sample at or after t_i + 0.5 s
        assert np.all(t[pr[:, 1] - 1] - t[pr[:, 0]] < 500_000)
        if not all_pairs:
            assert np.all(pr[1:, 0] >= pr[:-1, 1])
    # starts within 0.36 s before the gap would end inside it: no pair
    assert not set(pairs_by_time(t, 0.5)[:, 0].tolist()) & set(range(190, 200))


def test_segment_lengths_truncate_to_centimetres():
    assert segment_lengths(2.3) == (0.23, 0.46, 0.69, 0.92, 1.15)
    assert segment_lengths(12.3456, (0.1, 0.5)) == (1.23, 6.17)


def test_segment_errors_of_an_empty_selection():
    gt = straight_line(1.0)
    s = segment_errors(gt, gt, 5.0)  # longer than the path
    assert s.n == 0 and s.trans_m.size == 0


def test_error_stats():
    s = ErrorStats.of([3.0, 4.0])
    assert s.rmse == pytest.approx(np.sqrt(12.5)) and s.mean == 3.5 and s.max == 4.0 and s.n == 2
    assert np.isnan(ErrorStats.of([]).rmse) and ErrorStats.of([]).n == 0
