"""Trajectory math: interpolation, velocities, matrices, relative poses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import TrajectoryError

T0_US = 1_468_940_145_000_000


def hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def twist_matrix(v_b, w_b):
    X = np.zeros((4, 4))
    X[:3, :3] = hat(w_b)
    X[:3, 3] = v_b
    return X


def uneven_times(n, seed, lo=2_000, hi=9_000):
    rng = np.random.default_rng(seed)
    return T0_US + np.concatenate([[0], np.cumsum(rng.integers(lo, hi, n - 1))])


def constant_twist(t_us, v_b, w_b, T_start):
    """T(t) = T_start expm((t - t_0) xi^): a constant body twist (matrix exponential by scipy)."""
    X = twist_matrix(v_b, w_b)
    return np.array([T_start @ expm(X * (t - t_us[0]) * 1e-6) for t in t_us])


def random_trajectory(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    return Trajectory(uneven_times(n, seed), rng.normal(size=(n, 3)), q)


def angle_between(Ra: Rotation, Rb: Rotation) -> np.ndarray:
    return (Ra.inv() * Rb).magnitude()


# -- interpolation ------------------------------------------------------------------------------
def test_interpolation_at_sample_times_reproduces_the_samples_exactly():
    tr = random_trajectory(300, seed=1)
    shuffled = np.random.default_rng(2).permutation(len(tr))
    out = tr.interpolate(tr.t_us[shuffled])
    np.testing.assert_array_equal(out.t_us, tr.t_us[shuffled])
    np.testing.assert_array_equal(out.p_w_b, tr.p_w_b[shuffled])
    np.testing.assert_array_equal(out.quat_xyzw, tr.quat_xyzw[shuffled])


def test_slerp_of_a_known_rotation():
    # 90 degrees about z over one second, stored with the second quaternion's sign flipped
    q1 = -np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    tr = Trajectory([0, 1_000_000], [[0, 0, 0], [2, -4, 6]], [[0, 0, 0, 1], q1])
    out = tr.interpolate([250_000, 500_000, 750_000])
    for k, s in enumerate([0.25, 0.5, 0.75]):
        half = s * np.pi / 4
        expected = np.array([0, 0, np.sin(half), np.cos(half)])
        assert abs(abs(out.quat_xyzw[k] @ expected) - 1) < 1e-15
        assert out.quat_xyzw[k] @ tr.quat_xyzw[0] > 0  # sign follows the earlier sample
        np.testing.assert_allclose(out.p_w_b[k], s * np.array([2, -4, 6]), rtol=0, atol=1e-15)


def test_slerp_takes_the_shorter_arc():
    # 200 degrees about x is the same as -160 degrees: the midpoint is -80 degrees
    R1 = Rotation.from_rotvec([np.deg2rad(200), 0, 0])
    tr = Trajectory([0, 10], np.zeros((2, 3)), [[0, 0, 0, 1], R1.as_quat()])
    mid = Rotation.from_quat(tr.interpolate([5]).quat_xyzw[0])
    np.testing.assert_allclose(mid.as_rotvec(), [np.deg2rad(-80), 0, 0], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.0, 1.0))
def test_interpolated_rotation_lies_on_the_geodesic(seed, s):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    tr = Trajectory([0, 1_000_000], rng.normal(size=(2, 3)), q)
    t = int(round(s * 1_000_000))
    s = t / 1_000_000
    out = tr.interpolate([t])
    Ra, Rb, Rs = (Rotation.from_quat(x) for x in (q[0], q[1], out.quat_xyzw[0]))
    total = angle_between(Ra, Rb)
    assert abs(angle_between(Ra, Rs) - s * total) < 1e-9
    assert abs(angle_between(Rs, Rb) - (1 - s) * total) < 1e-9
    np.testing.assert_allclose(out.p_w_b[0], (1 - s) * tr.p_w_b[0] + s * tr.p_w_b[1], atol=1e-12)


def test_interpolation_of_a_constant_twist_is_exact_in_rotation():
    t = uneven_times(50, seed=3)
    T = constant_twist(t, [0, 0, 0], [0.4, -1.1, 0.7], np.eye(4))
    tr = Trajectory.from_matrices(t, T)
    tq = (t[:-1] + t[1:]) // 2
    R_true = constant_twist(np.concatenate([[t[0]], tq]), [0, 0, 0], [0.4, -1.1, 0.7], np.eye(4))[1:, :3, :3]
    np.testing.assert_allclose(tr.interpolate(tq).as_matrices()[:, :3, :3], R_true, atol=1e-12)


def test_outside_the_time_range():
    tr = random_trajectory(10, seed=4)
    before, after = int(tr.t_us[0]) - 1, int(tr.t_us[-1]) + 1
    with pytest.raises(TrajectoryError, match="outside the trajectory") as e:
        tr.interpolate([tr.t_us[3], after])
    assert e.value.position == "query #1"
    clipped = tr.interpolate([before, after], outside="clip")
    np.testing.assert_array_equal(clipped.t_us, [before, after])
    np.testing.assert_array_equal(clipped.p_w_b, tr.p_w_b[[0, -1]])
    np.testing.assert_array_equal(clipped.quat_xyzw, tr.quat_xyzw[[0, -1]])
    nan = tr.interpolate([before, tr.t_us[2]], outside="nan")
    assert np.isnan(nan.p_w_b[0]).all() and np.isnan(nan.quat_xyzw[0]).all()
    np.testing.assert_array_equal(nan.p_w_b[1], tr.p_w_b[2])
    with pytest.raises(ValueError):
        tr.interpolate([tr.t_us[0]], outside="extrapolate")
    with pytest.raises(TypeError):
        tr.interpolate([float(tr.t_us[0]) + 0.5])


def test_interpolation_refuses_unordered_trajectories():
    tr = Trajectory([0, 10, 10], np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)),
                    info={"path": "gt.txt"})
    with pytest.raises(TrajectoryError, match="not later than") as e:
        tr.interpolate([5])
    assert e.value.path == "gt.txt" and e.value.position == "sample 2"


# -- velocities ---------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [5, 6])
def test_velocities_of_a_constant_twist(seed):
    rng = np.random.default_rng(seed)
    w_b, v_b = rng.normal(size=3) * 1.5, rng.normal(size=3) * 0.8
    T_start = np.eye(4)
    T_start[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T_start[:3, 3] = rng.normal(size=3)
    t = uneven_times(400, seed)
    T = constant_twist(t, v_b, w_b, T_start)
    tr = Trajectory.from_matrices(t, T)
    omega, v_w = tr.velocities()
    np.testing.assert_allclose(omega, np.tile(w_b, (len(t), 1)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_w, T[:, :3, :3] @ v_b, rtol=0, atol=1e-9)
    # flipping quaternion signs changes nothing
    flipped = Trajectory(tr.t_us, tr.p_w_b, tr.quat_xyzw * np.where(np.arange(len(t)) % 3 == 0, -1, 1)[:, None])
    np.testing.assert_allclose(flipped.angular_velocity_body(), omega, rtol=0, atol=1e-12)
    np.testing.assert_allclose(flipped.linear_velocity_world(), v_w, rtol=0, atol=1e-12)
    # at arbitrary times: the same constant twist
    tq = np.sort(np.random.default_rng(seed).integers(t[0], t[-1], 100))
    om_q, v_q = tr.velocities(tq)
    np.testing.assert_allclose(om_q, np.tile(w_b, (len(tq), 1)), rtol=0, atol=1e-9)
    T_q = constant_twist(np.concatenate([[t[0]], tq]), v_b, w_b, T_start)[1:]
    np.testing.assert_allclose(v_q, T_q[:, :3, :3] @ v_b, rtol=0, atol=1e-9)
    om_s, v_s = tr.velocities(t[5:9])
    np.testing.assert_array_equal(om_s, omega[5:9])
    np.testing.assert_allclose(v_s, v_w[5:9], rtol=0, atol=1e-15)


def test_velocities_are_exact_for_quadratic_translation_and_rotation_with_uneven_spacing():
    t = uneven_times(60, seed=7)
    s = (t - t[0]) * 1e-6
    a = np.array([0.5, -2.0, 9.81])
    v0 = np.array([1.0, 0.0, -0.5])
    p = s[:, None] * v0 + 0.5 * s[:, None] ** 2 * a
    q_fixed = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_quat()
    omega, v_w = Trajectory(t, p, np.tile(q_fixed, (len(t), 1))).velocities()
    np.testing.assert_allclose(v_w, v0 + s[:, None] * a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(omega, 0.0, rtol=0, atol=1e-12)
    # rotation angle about a fixed axis quadratic in time: omega = (0.3 + 2 * 0.8 s) axis,
    # whatever the (here: also quadratic) translation
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    theta = 0.3 * s + 0.8 * s ** 2
    rot = Rotation.from_rotvec(theta[:, None] * axis).as_quat()
    omega, _ = Trajectory(t, p, rot).velocities()
    np.testing.assert_allclose(omega, (0.3 + 1.6 * s)[:, None] * axis, rtol=0, atol=1e-9)


def test_velocities_of_a_general_motion_converge_at_second_order():
    def motion(n):
        t = T0_US + np.arange(n) * (2_000_000 // (n - 1))
        s = (t - t[0]) * 1e-6
        p = np.stack([np.sin(3 * s), np.cos(2 * s), s ** 3], axis=1)
        rv = np.stack([0.5 * np.sin(s), 0.2 * s, 0.1 * np.cos(2 * s)], axis=1)
        return t, s, p, Rotation.from_rotvec(rv)

    errs = []
    for n in (201, 401):
        t, s, p, R = motion(n)
        v_true = np.stack([3 * np.cos(3 * s), -2 * np.sin(2 * s), 3 * s ** 2], axis=1)
        v_w = Trajectory(t, p, R.as_quat()).linear_velocity_world()
        errs.append(np.abs(v_w - v_true)[1:-1].max())
    # halving the step divides the central-difference error by 4
    assert 3.5 < errs[0] / errs[1] < 4.5
    assert errs[1] < 1e-3


def test_two_poses_give_one_twist_and_one_pose_is_an_error():
    T = constant_twist(np.array([0, 40_000]), [1.0, 0, 0], [0, 0, 2.0], np.eye(4))
    tr = Trajectory.from_matrices([0, 40_000], T)
    omega, v_w = tr.velocities()
    np.testing.assert_allclose(omega, [[0, 0, 2.0]] * 2, atol=1e-12)
    np.testing.assert_allclose(v_w, T[:, :3, :3] @ [1.0, 0, 0], atol=1e-12)
    with pytest.raises(TrajectoryError, match="at least 2"):
        tr[:1].velocities()


# -- matrices, relative poses, offsets --------------------------------------------------------
def test_matrices_round_trip_and_relative_pose():
    tr = random_trajectory(30, seed=9)
    T = tr.as_matrices()
    assert T.shape == (30, 4, 4)
    np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (30, 1)))
    np.testing.assert_allclose(T[:, :3, 3], tr.p_w_b)
    back = Trajectory.from_matrices(tr.t_us, T)
    np.testing.assert_allclose(back.as_matrices(), T, atol=1e-14)
    for i, j in [(0, 5), (7, 2), (4, 4)]:
        np.testing.assert_allclose(tr.relative_pose(i, j), np.linalg.inv(T[i]) @ T[j], atol=1e-12)
    np.testing.assert_allclose(tr.relative_pose(3, 3), np.eye(4), atol=1e-15)


def test_from_matrices_rejects_non_rigid_transforms():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"T_w_b\[1\]"):
        Trajectory.from_matrices([0, 1, 2], T)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, :3] = np.diag([1, 1, -1])
    with pytest.raises(ValueError, match="det -1"):
        Trajectory.from_matrices([0, 1], T)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        Trajectory.from_matrices([0], np.eye(3))


def test_time_offset_slicing_and_sign_continuity_return_new_objects():
    tr = random_trajectory(20, seed=10)
    t_before = tr.t_us.copy()
    shifted = tr.with_time_offset(-1_500)
    np.testing.assert_array_equal(shifted.t_us, t_before - 1_500)
    np.testing.assert_array_equal(tr.t_us, t_before)
    with pytest.raises(ValueError):
        tr.with_time_offset(0.5)
    part = tr.slice_time(int(tr.t_us[3]), int(tr.t_us[8]))
    np.testing.assert_array_equal(part.t_us, tr.t_us[3:8])
    assert len(tr.slice_time(int(tr.t_us[-1]) + 1)) == 0
    cont = tr.with_continuous_quaternions()
    assert np.all(np.einsum("ij,ij->i", cont.quat_xyzw[1:], cont.quat_xyzw[:-1]) >= 0)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", cont.quat_xyzw, tr.quat_xyzw)), 1.0)
    assert tr[4].t_us.tolist() == [tr.t_us[4]] and len(tr[-1]) == 1


def test_check():
    ok = random_trajectory(5, seed=11)
    ok.check()
    bad_q = Trajectory(ok.t_us, ok.p_w_b, ok.quat_xyzw * 1.1)
    with pytest.raises(TrajectoryError, match="norm"):
        bad_q.check()
    bad_p = Trajectory(ok.t_us, np.where(np.arange(5)[:, None] == 3, np.nan, ok.p_w_b), ok.quat_xyzw)
    with pytest.raises(TrajectoryError, match="not finite") as e:
        bad_p.check()
    assert e.value.position == "sample 3"


def test_velocities_outside_the_time_range():
    t = uneven_times(20, seed=12)
    tr = Trajectory.from_matrices(t, constant_twist(t, [0.2, 0, 0], [0, 0.5, 0], np.eye(4)))
    with pytest.raises(TrajectoryError, match="outside"):
        tr.velocities([t[0] - 1])
    om, v = tr.velocities([t[0] - 1, t[-1] + 1], outside="clip")
    np.testing.assert_allclose(om, [[0, 0.5, 0]] * 2, atol=1e-9)
    om, v = tr.velocities([t[0] - 1, t[3]], outside="nan")
    assert np.isnan(om[0]).all() and np.isnan(v[0]).all() and np.isfinite(v[1]).all()


def test_time_order_checks_do_not_overflow_at_extreme_times():
    # np.diff of -2**62 and 2**62 wraps to a negative int64; the checks compare neighbours
    big = 2 ** 62
    q = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    tr = Trajectory(np.array([-big, big, np.iinfo(np.int64).max]), np.zeros((3, 3)), q)
    tr.check()
    np.testing.assert_array_equal(tr.interpolate(np.array([big]), outside="error").p_w_b, 0.0)
    with pytest.raises(TrajectoryError, match="not later than"):
        Trajectory(np.array([big, -big, big]), np.zeros((3, 3)), q).check()
