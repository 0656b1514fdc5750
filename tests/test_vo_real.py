"""The VO's adaptations to real recordings: the per-window planarity budget, the keyframe spacing
chosen from the flow rate, and the default run on the real ECD shapes_rotation window against
its motion capture."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from pcaflow.calib.camera import CameraModel
from pcaflow.datasets import open_sequence
from pcaflow.errors import ConfigError
from pcaflow.flow.chunk import FlowChunk
from pcaflow.flow.result import FlowResult
from pcaflow.datasets.events import EventArray
from pcaflow.vo.egomotion import EgoMotionOptions
from pcaflow.vo.frontend import VoFrontend, VoOptions, _planar_events, _window_length
from pcaflow.vo.pipeline import default_vo_options, run_vo


def _window(ratios):
    n = len(ratios)
    t = np.arange(n, dtype=np.int64)
    cols = [np.arange(n, dtype=float) + k for k in range(4)]
    return (t, *cols, np.asarray(ratios, dtype=float))


def test_planar_events_keep_the_planar_estimates_where_enough_pass():
    r = np.r_[np.full(300, 0.01), np.full(100, 0.5), [np.nan]]
    out = _planar_events(_window(r), 0.05, 150)
    assert len(out) == 5 and len(out[0]) == 301            # 300 planar + the ungated NaN
    np.testing.assert_array_equal(out[0], np.r_[np.arange(300), 400])


def test_planar_events_relax_to_the_budget_where_every_plane_is_thick():
    rng = np.random.default_rng(0)
    r = rng.uniform(0.06, 1.0, 600)
    r[[5, 17]] = 0.02                                        # 2 of 600 pass: a thick recording
    out = _planar_events(_window(r), 0.05, 150)
    kept = out[0]
    assert len(kept) == 150
    np.testing.assert_array_equal(kept, np.sort(kept))       # window order is kept
    assert np.max(r[kept]) <= np.sort(r)[149]                # the 150 most planar
    assert {5, 17} <= set(kept.tolist())


def test_planar_events_do_not_relax_a_sparse_or_normal_window():
    # fewer events than the budget (the surfaces still filling): only the planar ones
    r = np.r_[np.full(20, 0.01), np.full(80, 0.5)]
    assert len(_planar_events(_window(r), 0.05, 150)[0]) == 20
    # enough events and a normal share of planar ones (> 10 %): only the planar ones
    r = np.r_[np.full(100, 0.01), np.full(500, 0.5)]
    assert len(_planar_events(_window(r), 0.05, 150)[0]) == 100


@pytest.mark.parametrize("with_t_ref", [True, False])
def test_the_front_end_places_each_estimate_where_its_edge_was_at_the_flow_time(with_t_ref):
    """An estimate describes its edge at its flow time ``t_flow`` (``t_ref_us``, or 1.5
    lifetimes back for the baselines), when the edge was ``v (t - t_flow)`` behind the event:
    bearing and flow Jacobian are taken there. Flow of 50 px/s along x, 30 ms back: 1.5 px."""
    from pcaflow.flow.estimator import normalized_normal_flow
    cam = CameraModel(240, 180, 199.1, 198.8, 132.2, 110.7, "radtan", (-0.368, 0.151, 0, 0, 0))
    rng = np.random.default_rng(1)
    n = 3000
    x, y = rng.integers(2, 238, n).astype(np.uint16), rng.integers(0, 180, n).astype(np.uint16)
    t = 40_000 + np.arange(n, dtype=np.int64) * 20
    ev = EventArray(t, x, y, np.ones(n, np.int8), 240, 180)
    vx, vy = np.full(n, 50.0), np.full(n, -20.0)
    flow = FlowResult(vx, vy, np.full(n, 0.02), np.ones(n, bool), np.zeros(n, np.uint8),
                      t_ref_us=t - 30_000 if with_t_ref else None)
    front = VoFrontend(cam, VoOptions(solver="rotation"), EgoMotionOptions(solver="rotation"))
    front.add(FlowChunk(ev, flow, "pca" if with_t_ref else "plane"))
    t_flow, xn, yn, vxn, vyn = (np.concatenate([q[k] for q in front._pending]) for k in range(5))
    np.testing.assert_array_equal(t_flow, t - 30_000)
    ref = np.stack([x - 1.5, y + 0.6], axis=1)
    np.testing.assert_allclose(np.stack([xn, yn], axis=1), cam.normalized_from_pixel(ref),
                               rtol=0, atol=0.005 / 198.8)
    want = normalized_normal_flow(vx, vy, cam.flow_jacobian(ref))
    np.testing.assert_allclose(vxn, want[0], rtol=1e-3)
    np.testing.assert_allclose(vyn, want[1], rtol=1e-3)
    at_event = normalized_normal_flow(vx, vy, cam.flow_jacobian_events(x, y))
    assert np.median(np.abs(vxn / at_event[0] - 1)) > 1e-3     # the lens: not the event's pixel


def test_the_front_end_refuses_a_calibration_of_another_sensor():
    cam = CameraModel(240, 180, 199.1, 198.8, 132.2, 110.7)
    ev = EventArray(np.array([1], np.int64), np.array([3], np.uint16), np.array([4], np.uint16),
                    np.ones(1, np.int8), 346, 260)
    flow = FlowResult(np.ones(1), np.zeros(1), np.ones(1), np.ones(1, bool), np.zeros(1, np.uint8))
    front = VoFrontend(cam, VoOptions(), EgoMotionOptions())
    with pytest.raises(ConfigError, match="calibration is for a 240x180 sensor, the events are "
                                          "from a 346x260 sensor"):
        front.add(FlowChunk(ev, flow, "pca"))


def test_window_length_is_the_smallest_multiple_that_holds_the_flow_budget():
    vo = VoOptions()                                        # 20 ms, 400 events, at most 200 ms
    assert _window_length(100_000, 200_000, vo) == 20_000   # the simulator: 10,000 per window
    assert _window_length(1_300, 200_000, vo) == 80_000     # 130 per 20 ms -> 4 windows
    assert _window_length(10, 200_000, vo) == 200_000       # capped
    assert _window_length(0, 200_000, vo) == 20_000
    assert _window_length(10, 200_000, dataclasses.replace(vo, window_us=50_000,
                                                            max_window_us=20_000)) == 50_000


def test_a_short_recording_gets_shorter_windows_where_its_flow_fills_them():
    vo = VoOptions()                                         # 4 windows of >= 400 flow events
    # a real ECD window: 30,000 events over 5 ms, ~2,600 with flow -> four 1.25 ms windows
    assert _window_length(2_600, 5_000, vo, whole=True) == 1_250
    # too little flow for four: the usual rule (one 20 ms window, the stream then ends in it)
    assert _window_length(900, 5_000, vo, whole=True) == 20_000
    assert _window_length(100_000, 5_000, vo, whole=True) == 1_250
    assert _window_length(100_000, 2_000, vo, whole=True) == 1_000   # at least min_window_us
    # long enough for four windows of window_us, or not the whole recording: unchanged
    assert _window_length(100_000, 200_000, vo, whole=True) == 20_000
    assert _window_length(2_600, 5_000, vo, whole=False) == 20_000


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.parametrize("name", ["boxes_rotation", "poster_rotation", "shapes_translation"])
def test_default_vo_on_the_short_real_ecd_windows(shared_data, name):
    """30,000-event windows of 5-50 ms: the default run cuts them into four windows; the fast
    rotations' measured windows agree with the rotation solver on 2 ms windows (the table of
    docs/results/vo.md): mean angular velocity within 8 % (measured 0.4 % on boxes_rotation,
    4.6 % on poster_rotation). Their model is the rotation-only one where the translation does
    not pass the F-test; on these 1 ms windows the test is close (F 2-8 against its 7.3):
    poster_rotation's second window takes the planar model (translational flow about a tenth
    of the rotational), so the model is not asserted."""
    res = run_vo(open_sequence(shared_data / "ecd_windows" / name))
    assert len(res.windows) >= 3
    measured = [w for w in res.windows if w.model in ("planar", "rotation")]
    assert len(measured) >= 2
    # a window the model selection gives to the rotation-only model is measured: valid
    assert all(w.valid for w in measured)
    assert all(w.reason == "TRANSLATION_UNOBSERVABLE" for w in measured if w.model == "rotation")
    if name.endswith("rotation"):
        speeds = [np.linalg.norm(w.omega_rad_s) for w in measured]
        assert min(speeds) > 3.0                        # 5.9 and 9.6 rad/s with 2 ms windows
        cfg = default_vo_options()
        cfg["vo"] = dataclasses.replace(cfg["vo"], solver="rotation", window_us=2000)
        cfg["egomotion"] = dataclasses.replace(cfg["egomotion"], min_events=50)
        ref = run_vo(open_sequence(shared_data / "ecd_windows" / name), cfg)
        om_ref = np.mean([w.omega_rad_s for w in ref.windows if w.valid], axis=0)
        om = np.mean([w.omega_rad_s for w in measured], axis=0)
        assert np.linalg.norm(om - om_ref) <= 0.08 * np.linalg.norm(om_ref)


def test_default_vo_moves_the_planarity_test_to_the_windows():
    cfg = default_vo_options()
    assert cfg["pca"].max_eigen_ratio == 1.0 and cfg["vo"].max_eigen_ratio == 0.05
    assert cfg["pca"].refit_inliers and cfg["pca"].surface_refresh_us == 40_000


@pytest.mark.slow
@pytest.mark.realdata
def test_default_vo_measures_the_windows_of_the_real_aedat2_recording(shared_data):
    """IMU_translBoxes (DAVIS240C past boxes whose edges are nearly all vertical): with the
    defaults every window's motion is measured, from its own events or merged with its
    neighbours (measured: 29 of 33 by their own events, 4 bridged; the normals' spread of
    0.02-0.05 failed 18 windows at the former gate of 0.05). Its angular velocities against
    the gyro are in docs/results/real.md."""
    res = run_vo(open_sequence(shared_data / "aedat2" / "IMU_translBoxes.aedat"))
    valid = [w for w in res.windows if w.valid]
    assert len(valid) >= 0.9 * len(res.windows), [(w.k, w.reason, w.model) for w in res.windows]
    assert sum(w.model != "bridge" for w in valid) >= 0.8 * len(res.windows)


@pytest.mark.realdata
def test_default_vo_on_the_real_ecd_rotation_window_against_mocap(shared_data):
    """Default options on 20,000 real events (DAVIS240C through its k1 = -0.37 lens) against
    the official motion capture: the rotation over the 80 ms of keyframes. Measured 10.2 % of
    the mocap's 2.6 deg (57 % before the normal flow went through the lens correctly); the
    mocap itself is noisy at about 0.1 deg per pose."""
    d = shared_data / "ecd_mocap" / "shapes_rotation_2s"
    seq = open_sequence(d)
    res = run_vo(seq)
    assert all(w.valid for w in res.windows)
    gt = np.loadtxt(d / "groundtruth.txt")
    slerp = Slerp(gt[:, 0], Rotation.from_quat(gt[:, 4:8]))
    tr = res.visual.as_trajectory()
    est = Rotation.from_quat(tr.quat_xyzw)
    ref = slerp(tr.t_us * 1e-6)
    rel_est = est[0].inv() * est[-1]
    rel_ref = ref[0].inv() * ref[-1]
    err = (rel_est.inv() * rel_ref).magnitude() / rel_ref.magnitude()
    assert err < 0.15


@pytest.mark.realdata
def test_real_pca_speeds_match_the_mocap_motion_with_its_translation(shared_data):
    """The ECD shapes_rotation window against the mocap's full motion (rotation and the hand's
    0.09 m/s translation): fitting the poster's inverse depth and a free speed scale to the
    paper's PCA (``pca-paper``) gives scale 1.01 at 0.59 m; against the rotation alone the
    speeds read 1.22-1.26x, the translation's share. With that one depth the PCA methods are
    unbiased (median ratio 0.98-1.01) and the baselines are not; the defaults' planarity test,
    refit and refresh bring the median relative speed error from 0.104 to 0.07."""
    from pcaflow.apps.real_report import flow_rows
    rows, fit = flow_rows(shared_data, log=lambda msg: None)
    assert 0.3 < fit["depth_m"] < 1.0 and abs(fit["k_ref"] - 1) < 0.05
    by = {r["method"]: r for r in rows}
    for m in ("pca", "pca-weighted", "pca-levels", "pca-paper"):
        assert abs(by[m]["ratio"] - 1) < 0.05
        assert by[m]["ratio_rot"] > 1.15 and by[m]["rel_err"] < 0.15
    assert by["pca"]["rel_err"] < 0.8 * by["pca-paper"]["rel_err"]
    assert by["lk"]["rel_err"] > 2 * by["pca"]["rel_err"]


@pytest.mark.realdata
def test_real_lk_speed_follows_its_count_window_not_the_scene(shared_data):
    """The LK baseline on the ECD window: from 2.5 to 40 ms of count window its median speed
    falls 14x (914 -> 65 px/s) while speed x window stays 2.3-3.5 px: it measures the count
    band's step over the window, so no single window fits every speed (docs/results/real.md)."""
    from pcaflow.apps.real_report import flow_rows, lk_window_rows
    _, fit = flow_rows(shared_data, log=lambda msg: None)
    rows = lk_window_rows(shared_data, fit, log=lambda msg: None)
    speeds = [r["speed_px_s"] for r in rows]
    assert all(a > b for a, b in zip(speeds, speeds[1:]))     # slower with every longer window
    assert speeds[0] / speeds[-1] > 8
    band = [r["speed_dt_px"] for r in rows]
    assert max(band) / min(band) < 2


@pytest.mark.slow
@pytest.mark.realdata
def test_real_eval_reports_every_recording_and_method(shared_data, tmp_path):
    import subprocess
    import sys
    out = tmp_path / "real.md"
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "real-eval", "--data",
                          str(shared_data), "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    for heading in ("ECD shapes_rotation window", "IMU_translBoxes", "mocap's motion field"):
        assert heading in text
    for method in ("pca", "pca-weighted", "pca-levels", "plane", "plane-sg", "lk"):
        assert f"| {method} |" in text
    assert "| auto → " in text and "(default) |" in text and "model per window" in text


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["boxes_rotation", "poster_rotation", "dynamic_rotation"])
def test_every_window_of_the_real_ecd_rotation_windows_is_measured(shared_data, name):
    """The 30,000-event ECD rotation windows (3-16 ms): the flow describes each event at the
    centroid time of its support, behind it, so the last window holds few estimates; where
    even the rotation-only model cannot fit them alone it fits them merged with the window
    before (``rotation-bridge``; measured on boxes_rotation and poster_rotation), whose
    rotation it then nearly repeats (measured within 1 %)."""
    res = run_vo(open_sequence(shared_data / "ecd_windows" / name))
    assert len(res.windows) >= 3 and all(w.valid for w in res.windows), \
        [(w.k, w.reason, w.model) for w in res.windows]
    for prev, w in zip(res.windows, res.windows[1:]):
        if w.model == "rotation-bridge":
            a, b = np.array(w.omega_rad_s), np.array(prev.omega_rad_s)
            assert np.linalg.norm(a - b) < 0.05 * np.linalg.norm(b)
