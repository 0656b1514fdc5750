"""End-to-end visual odometry (:func:`pcaflow.vo.pipeline.run_vo`) on the built-in sequence.

The sequence is the demo's: checkerboard, 6-DoF, 2 s, seed 0, default options. Measured there
(docs/results/vo.md): visual-only ATE 0.78 % of the path after Sim(3), rotation 0.38 deg
anchored, per-window angular-velocity error median 3.3 %, 1 of 99 windows degenerate;
visual-inertial: Sim(3) scale of the metric result 0.991, rotation RMSE 0.20 deg without any
alignment (first keyframe anchored at the ground truth). The thresholds (ATE 0.95 %, rotation
0.66 deg, omega 4.8 %, scale within 3 %, VI rotation 0.4 deg) are 1.2-2x those measurements;
the assertions are for seed 0 only (the six seeds of vo-eval span 0.40-0.78 % and
0.38-0.88 deg).
"""

import dataclasses

import numpy as np
import pytest

from pcaflow.datasets import open_sequence
from pcaflow.datasets.sim.simulator import run_simulation
from pcaflow.vo.pipeline import default_vo_options, run_vo
from pcaflow.vo.trajectory_metrics import evaluate_trajectory

#: end-to-end runs of several seconds each: not in the fast lane (pytest -m "not slow")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("vo_pipeline") / "sim"
    run_simulation(out, scene="checkerboard", motion="6dof", duration_s=2.0, seed=0)
    return out


@pytest.fixture(scope="module")
def vi_run(demo_sequence):
    seq = open_sequence(demo_sequence)
    return seq, run_vo(seq)


def _omega_errors(res, gt):
    t_mid = np.array([(w.t_start_us + w.t_end_us) // 2 for w in res.windows], np.int64)
    om_gt = gt.velocities(t_mid, outside="clip")[0]
    om = np.array([w.omega_rad_s for w in res.windows])
    ok = np.array([w.valid for w in res.windows])
    return np.linalg.norm(om - om_gt, axis=1)[ok] / np.linalg.norm(om_gt, axis=1)[ok]


def test_visual_accuracy_against_ground_truth(vi_run):
    seq, res = vi_run
    assert len(res.windows) >= 95 and res.degenerate <= 3
    sim3 = evaluate_trajectory(res.visual.as_trajectory(), seq.groundtruth, align="sim3")
    assert 100.0 * sim3.ate_trans_rmse_m / sim3.path_length_m <= 0.95
    assert 1.7 <= sim3.alignment.scale <= 2.5  # the plane is 2 m away: units of its distance
    anchored = evaluate_trajectory(res.visual.as_trajectory(), seq.groundtruth, align="none")
    assert anchored.ate_rot_rmse_deg <= 0.66
    assert np.median(_omega_errors(res, seq.groundtruth)) <= 0.048


def test_imu_gives_metric_scale_and_rotation(vi_run):
    seq, res = vi_run
    assert res.imu_status == "fused"
    sim3 = evaluate_trajectory(res.trajectory, seq.groundtruth, align="sim3")
    assert abs(sim3.alignment.scale - 1.0) <= 0.03
    metric = evaluate_trajectory(res.trajectory, seq.groundtruth, align="none")
    assert metric.ate_rot_rmse_deg <= 0.4


def test_auto_solver_takes_the_planar_model_on_a_plane(vi_run, demo_sequence):
    """solver auto: the probe's planar / general residual ratio (measured 1.18 on seed 0) is
    below scene_model_ratio, and the run is the planar solver's, bit for bit."""
    seq, res = vi_run
    assert res.solver == "planar" and res.scene_model[0] == "planar"
    assert 1.0 < res.scene_model[1] < default_vo_options()["vo"].scene_model_ratio
    assert res.scene_model[2] >= 2
    cfg = default_vo_options()
    cfg["vo"] = dataclasses.replace(cfg["vo"], solver="planar")
    planar = run_vo(open_sequence(demo_sequence), cfg)
    assert planar.scene_model is None
    np.testing.assert_array_equal(planar.visual.T_w_c, res.visual.T_w_c)


def test_auto_solver_takes_the_general_model_for_boxes_and_checks_it(tmp_path):
    """The simulator's boxes scene (seed 0; 0.5 s, its probe is the first 0.2 s either way):
    planar / general residual ratio 2.87 (2 s: 2.86), so the probe takes the general model
    (the plane of the same motion gives 1.15: planar). Its windows then disagree far beyond
    their covariances (chi-square ratio 38 on 2 s), the planar model's do not (0.9), so the
    planar run is kept, bit for bit the run with the planar solver, and the check says why."""
    run_simulation(tmp_path / "boxes", scene="boxes", motion="6dof", duration_s=0.5, seed=0)
    cfg = default_vo_options()
    cfg["vo"] = dataclasses.replace(cfg["vo"], use_imu=False)
    res = run_vo(open_sequence(tmp_path / "boxes"), cfg)
    chosen, ratio, n = res.scene_model
    assert chosen == "general" and n >= 3 and ratio > 2.0
    assert res.solver == "planar" and res.options["vo"].solver == "auto"
    assert "general model's windows disagree" in res.scene_check and "planar kept" in res.scene_check
    assert res.chi2_ratio <= cfg["vo"].max_chi2_ratio
    forced = dict(cfg)
    forced["vo"] = dataclasses.replace(cfg["vo"], solver="planar")
    planar = run_vo(open_sequence(tmp_path / "boxes"), forced)
    np.testing.assert_array_equal(planar.visual.T_w_c, res.visual.T_w_c)
    general = dict(cfg)
    general["vo"] = dataclasses.replace(cfg["vo"], solver="general")
    g = run_vo(open_sequence(tmp_path / "boxes"), general)
    assert g.chi2_ratio > cfg["vo"].max_chi2_ratio and g.scene_check == ""
    assert {w.model for w in g.windows if w.valid} <= {"general", "rotation", "bridge",
                                                       "rotation-bridge"}


def test_result_does_not_depend_on_flow_chunk_size(demo_sequence):
    cfg = default_vo_options()
    cfg["vo"] = dataclasses.replace(cfg["vo"], use_imu=False)
    a = run_vo(open_sequence(demo_sequence), cfg, chunk_events=1_000_000)
    b = run_vo(open_sequence(demo_sequence), cfg, chunk_events=77_777)
    assert a.degenerate == b.degenerate and a.scene_model == b.scene_model
    assert [w.n_flow_events for w in a.windows] == [w.n_flow_events for w in b.windows]
    np.testing.assert_allclose(a.visual.T_w_c, b.visual.T_w_c, rtol=0, atol=1e-12)


def test_failed_windows_are_bridged_with_their_neighbours(vi_run):
    """Seed 0 has 8 windows with parallel flow directions; estimated together with the
    window(s) before them they enter the graph as k+1-b -> k+1 measurements (b >= 2)."""
    _, res = vi_run
    n_failed = sum(w.reason != "OK" for w in res.windows)   # the solver's full model failed
    assert res.bridged >= 1 and res.bridged + res.degenerate == n_failed
    failed = {w.k for w in res.windows if w.reason != "OK"}
    spans = {(m.i, m.j) for m in res.measurements}
    for k in failed:
        # the failed window's own k -> k+1 stand-in is there, plus a bridge when one worked
        assert (k, k + 1) in spans
    bridges = [m for m in res.measurements if m.j - 1 in failed and m.j - m.i >= 2]
    assert len(bridges) >= res.bridged
    assert all(np.all(np.linalg.eigvalsh(m.covariance) > 0) for m in bridges)


def test_unobservable_scale_on_pure_rotation_keeps_the_visual_result(tmp_path):
    """Rotation preset (the camera moves ~0.14 m): the IMU fusion must not return a scale."""
    run_simulation(tmp_path / "rot", scene="checkerboard", motion="rotation", duration_s=2.0,
                   seed=0)
    res = run_vo(open_sequence(tmp_path / "rot"))
    assert res.imu is None and "scale is not observable" in res.imu_status
    np.testing.assert_array_equal(res.trajectory.p_w_b, res.visual.as_trajectory().p_w_b)


def _paused(seq, t_pause_us: int, pause_us: int, noise_hz: float = 0.5, seed: int = 0):
    """``seq`` with the camera at rest for ``pause_us`` from ``t_pause_us`` on: the events and
    poses after it shifted by the pause, the pose held, and background activity of
    ``noise_hz`` per pixel over the whole recording (all that the pause holds)."""
    from pcaflow.datasets.events import ArraySource, EventArray
    from pcaflow.datasets.sequence import Sequence
    from pcaflow.datasets.trajectory import Trajectory

    ev = seq.events.read()
    later = ev.t >= t_pause_us
    t = np.where(later, ev.t + pause_us, ev.t)
    rng = np.random.default_rng(seed)
    t0, t1 = int(ev.t[0]), int(ev.t[-1]) + pause_us
    n = int(noise_hz * ev.width * ev.height * (t1 - t0) * 1e-6)
    t = np.concatenate([t, rng.integers(t0, t1, n)])
    order = np.argsort(t, kind="stable")
    events = EventArray(t[order],
                        np.concatenate([ev.x, rng.integers(0, ev.width, n).astype(np.uint16)])[order],
                        np.concatenate([ev.y, rng.integers(0, ev.height, n).astype(np.uint16)])[order],
                        np.concatenate([ev.p, rng.choice(np.array([-1, 1], np.int8), n)])[order],
                        ev.width, ev.height)
    gt = seq.groundtruth
    held = gt.interpolate(np.array([t_pause_us]))
    t_hold = np.arange(t_pause_us, t_pause_us + pause_us, 5000)
    g0, g1 = gt.t_us < t_pause_us, gt.t_us >= t_pause_us
    cat = lambda a, b, c: np.concatenate([a, b, c])      # noqa: E731
    traj = Trajectory(cat(gt.t_us[g0], t_hold, gt.t_us[g1] + pause_us),
                      cat(gt.p_w_b[g0], np.repeat(held.p_w_b, len(t_hold), 0), gt.p_w_b[g1]),
                      cat(gt.quat_xyzw[g0], np.repeat(held.quat_xyzw, len(t_hold), 0),
                          gt.quat_xyzw[g1]))
    return Sequence("<paused>", ArraySource(events), seq.camera, None, traj)


def test_a_pause_without_flow_is_a_camera_at_rest(tmp_path):
    """A rotating camera that stops for 0.4 s, on a noisy sensor (5 Hz of background activity
    per pixel, 4,300 events per 20 ms window, an eighth of a moving window's): its windows
    there have no flow and few events the flow's noise filters keep, so they are ``slowed``
    with about a zero twist; carrying the last twist through the pause (``min_rate_share`` 0)
    turns the camera by tens of degrees. Measured: anchored rotation RMSE 1.64 deg, 23.8 deg
    with the last twist carried (ideal-sensor rotation, seed 3)."""
    run_simulation(tmp_path / "rot", scene="checkerboard", motion="rotation", duration_s=1.0,
                   seed=3)
    seq = open_sequence(tmp_path / "rot")
    t_pause, pause = int(seq.groundtruth.t_us[0]) + 500_000, 400_000
    paused = _paused(seq, t_pause, pause, noise_hz=5.0)
    cfg = default_vo_options()
    res = run_vo(paused, cfg)
    still = [w for w in res.windows if w.t_start_us >= t_pause + 60_000
             and w.t_end_us <= t_pause + pause]
    moving = [w for w in res.windows
              if w.t_end_us <= t_pause or w.t_start_us > t_pause + pause + 60_000]
    assert sum(w.valid for w in moving) >= 0.95 * len(moving)
    speed = np.median([np.linalg.norm(w.omega_rad_s) for w in moving])
    assert len(still) >= 12
    assert all(w.model == "slowed" and not w.valid
               and np.linalg.norm(w.omega_rad_s) < 0.1 * speed for w in still)
    rot = evaluate_trajectory(res.visual.as_trajectory(), paused.groundtruth, align="none")
    assert rot.ate_rot_rmse_deg <= 2.5
    cfg["vo"] = dataclasses.replace(cfg["vo"], min_rate_share=0.0)
    carried = run_vo(_paused(seq, t_pause, pause, noise_hz=5.0), cfg)
    assert not any(w.model == "slowed" for w in carried.windows)
    rot_carried = evaluate_trajectory(carried.visual.as_trajectory(), paused.groundtruth,
                                      align="none")
    assert rot_carried.ate_rot_rmse_deg > 5 * rot.ate_rot_rmse_deg


def test_a_gap_in_the_data_keeps_the_constant_velocity_stand_in(tmp_path):
    """60 ms of a moving recording lost (no event at all, as when packets are dropped): not a
    camera at rest, which records its background activity, so the windows of the gap carry
    the last twist (a bridge or ``constant-velocity``), not a zero one."""
    from pcaflow.datasets.events import ArraySource
    from pcaflow.datasets.sequence import Sequence

    run_simulation(tmp_path / "rot", scene="checkerboard", motion="rotation", duration_s=1.0,
                   seed=3)
    seq = open_sequence(tmp_path / "rot")
    ev = seq.events.read()
    t_gap, gap = int(ev.t[0]) + 500_000, 60_000
    lost = (ev.t >= t_gap) & (ev.t < t_gap + gap)
    gapped = Sequence("<gap>", ArraySource(ev[~lost]), seq.camera, None, seq.groundtruth)
    res = run_vo(gapped)
    empty = [w for w in res.windows if w.t_start_us >= t_gap and w.t_end_us <= t_gap + gap]
    assert empty and all(w.model != "slowed" for w in res.windows)
    before = [w for w in res.windows if w.t_end_us <= t_gap and w.model == "planar"][-1]
    assert all(np.linalg.norm(w.omega_rad_s) > 0.5 * np.linalg.norm(before.omega_rad_s)
               for w in empty)


def test_imu_axes_the_images_contradict_are_not_fused(vi_run):
    """The demo's IMU with its gyro's x and z negated (as a reader with the wrong axis
    convention would give it): the visual rotation supports that mapping and the run keeps
    the visual result, saying which mapping; the IMU as simulated is fused (test above)."""
    seq, res = vi_run
    flipped = dataclasses.replace(seq, imu=dataclasses.replace(
        seq.imu, gyro_rad_s=seq.imu.gyro_rad_s * np.array([-1.0, 1.0, -1.0])))
    bad = run_vo(flipped)
    assert bad.imu is None and "(-x, +y, -z)" in bad.imu_status
    assert "vo.check_imu_axes" in bad.imu_status
    np.testing.assert_array_equal(bad.visual.as_trajectory().p_w_b,
                                  res.visual.as_trajectory().p_w_b)
    cfg = default_vo_options()
    cfg["vo"] = dataclasses.replace(cfg["vo"], check_imu_axes=False)
    assert run_vo(flipped, cfg).imu is not None     # off: fused as given


def test_through_the_ecd_lens_the_vo_is_as_accurate_as_through_a_pinhole(tmp_path):
    """The same 6-DoF motion (seed 1, 2 s) through the DAVIS240C lens of the Event Camera
    Dataset and through a pinhole with its intrinsics: the lens's run is within 1.3x of the
    pinhole's in visual ATE (Sim(3)) and anchored rotation. Measured 0.63 % / 0.67 deg against
    0.61 % / 0.73 deg; with each estimate's bearing and flow Jacobian at the event's pixel
    instead of where its edge was at the flow time, the lens gave 1.24 % / 1.68 deg."""
    k = dict(fx=199.092366542, fy=198.82882047, cx=132.192071378, cy=110.712660011)
    lens = dict(distortion="radtan", dist_coeffs=(-0.368436311798, 0.150947243557,
                                                  -0.000296130534385, -0.000759431726241, 0.0))
    errs = {}
    for name, extra in (("pinhole", {}), ("lens", lens)):
        run_simulation(tmp_path / name, scene="checkerboard", motion="6dof", duration_s=2.0,
                       seed=1, **k, **extra)
        seq = open_sequence(tmp_path / name)
        res = run_vo(seq)
        vis = res.visual.as_trajectory()
        e = evaluate_trajectory(vis, seq.groundtruth, align="sim3")
        rot = evaluate_trajectory(vis, seq.groundtruth, align="none").ate_rot.rmse
        errs[name] = (100 * e.ate_trans.rmse / e.path_length_m, rot)
    assert errs["lens"][0] <= 1.3 * errs["pinhole"][0], errs
    assert errs["lens"][1] <= 1.3 * errs["pinhole"][1], errs
