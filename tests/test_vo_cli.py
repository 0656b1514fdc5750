"""``pcaflow vo`` / ``pcaflow demo`` end to end through the real CLI."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from pcaflow.config import load_toml
from pcaflow.datasets.formats.ecd import write_events_txt
from pcaflow.datasets.sim.simulator import run_simulation
from pcaflow.datasets.formats.trajectory_io import read_tum
from pcaflow.vo.rerun_bridge import read_entities

#: end-to-end runs of several seconds each: not in the fast lane (pytest -m "not slow")
pytestmark = pytest.mark.slow


def pcaflow(*args, check=True):
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                         capture_output=True, text=True, timeout=900)
    if check and res.returncode != 0:
        raise AssertionError(f"exit {res.returncode}: {res.stderr[-3000:]}")
    return res


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim") / "seq"
    run_simulation(d, scene="checkerboard", motion="6dof", duration_s=0.4, seed=3)
    return d


def test_vo_writes_trajectory_config_windows_and_recording(sim_dir, tmp_path):
    out = tmp_path / "traj.txt"
    pcaflow("vo", sim_dir, "--out", out, "--rerun", tmp_path / "vo.rrd", "--vo-use-imu", "--vo-window-us", "20000")
    traj = read_tum(out)
    assert len(traj) >= 10 and np.all(np.diff(traj.t_us) == 20000)
    assert traj.t_us[0] > 1_000_000  # the recording's own time base, not shifted to zero
    cfg = load_toml(str(out) + ".toml")
    assert cfg["vo"]["window_us"] == 20000 and "egomotion" in cfg and "pca" in cfg
    with open(str(out) + ".windows.csv") as f:
        rows = list(csv.DictReader(f))
    # every window is listed; the trajectory starts at the first one with a valid estimate
    k0 = next(i for i, r in enumerate(rows) if r["valid"] == "1")
    assert int(rows[k0]["t_start_us"]) == traj.t_us[0] and len(rows) - k0 == len(traj) - 1
    assert all(int(b["t_start_us"]) == int(a["t_end_us"]) for a, b in zip(rows, rows[1:]))
    ok = [r for r in rows if r["valid"] == "1"]
    assert len(ok) >= len(rows) // 2
    # the model that measured each window: the solver's where valid, a fallback where not
    assert {r["model"] for r in ok} == {"planar"}
    assert {r["model"] for r in rows if r["valid"] == "0"} <= {"rotation", "bridge",
                                                               "constant-velocity"}
    ent = read_entities(tmp_path / "vo.rrd")
    for name in ("/world/camera", "/world/estimate/path", "/world/groundtruth/path", "/world/camera/events"):
        assert ent.get(name, 0) > 0, name
    # a few event images spread evenly over the windows, for the report
    with np.load(str(out) + ".images.npz") as z:
        k, t_img, images, drawn = z["k"], z["t_us"], z["images"], z["n_drawn"]
    assert 3 <= len(k) <= 6 and k[0] == 0 and len(set(np.diff(k))) == 1
    assert images.shape == (len(k), 180, 240) and np.all(drawn > 0)
    assert np.all(images.sum(axis=(1, 2)) > 0)
    assert [int(rows[j]["t_end_us"]) - 1 for j in k] == list(t_img)
    # and it evaluates against the simulator's ground truth
    res = pcaflow("eval", sim_dir, out, "--report", tmp_path / "rep")
    summary = json.loads((tmp_path / "rep" / "errors.json").read_text())
    assert np.isfinite(summary["ate_trans_rmse_m"]) and summary["poses_compared"] >= 10
    assert (tmp_path / "rep" / "keyframe_images.png").stat().st_size > 0
    assert "(keyframe_images.png)" in (tmp_path / "rep" / "report.md").read_text()


def test_saved_configuration_is_reusable_and_output_is_quiet_by_default(sim_dir, tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    res = pcaflow("vo", sim_dir, "--out", a, "--vo-window-us", "30000")
    # no configuration dump by default: the notes only (stderr is not a terminal: no bar)
    assert "[egomotion]" not in res.stderr and "wrote" in res.stderr and res.stdout == ""
    res = pcaflow("vo", sim_dir, "--out", b, "--config", str(a) + ".toml", "--quiet")
    assert res.stderr == "" and res.stdout == ""
    assert b.read_text() == a.read_text()
    assert load_toml(str(b) + ".toml") == load_toml(str(a) + ".toml")
    res = pcaflow("vo", sim_dir, "--out", b, "--verbose", "--vo-window-us", "30000")
    assert "[egomotion]" in res.stderr and "window_us = 30000" in res.stderr


def test_vo_without_calibration_is_a_clear_error(tmp_path, sim_dir):
    from pcaflow.datasets import read_events
    write_events_txt(tmp_path / "events.txt", read_events(sim_dir)[:50_000])
    res = pcaflow("vo", tmp_path, "--out", tmp_path / "t.txt", check=False)
    assert res.returncode == 2 and "calibration" in res.stderr and "Traceback" not in res.stderr
    assert "--calib FILE" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "t.txt").exists()


def test_vo_refuses_a_bad_depth_map_length(tmp_path, sim_dir):
    res = pcaflow("vo", sim_dir, "--out", tmp_path / "t.txt", "--vo-depth-map-windows", "0",
                  check=False)
    assert res.returncode == 2 and "depth_map_windows" in res.stderr
    assert "an integer >= 1" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "t.txt").exists()


def test_vo_says_when_the_gyro_prior_has_no_imu(tmp_path, sim_dir):
    import shutil
    for name in ("events.txt", "calib.txt"):
        shutil.copy(sim_dir / name, tmp_path / name)
    res = pcaflow("vo", tmp_path, "--out", tmp_path / "t.txt", "--vo-solver", "general",
                  "--vo-gyro-prior-sigma-rad-s", "0.01")
    assert "vo.gyro_prior_sigma_rad_s is set but the sequence has no IMU" in res.stderr
    res = pcaflow("vo", sim_dir, "--out", tmp_path / "p.txt", "--vo-solver", "planar",
                  "--vo-gyro-prior-sigma-rad-s", "0.01")
    assert "applies to the general solver only; this run used the planar one" in res.stderr


@pytest.mark.parametrize("name", ["boxes_rotation", "poster_rotation", "dynamic_rotation"])
def test_vo_rotation_on_real_windows_gives_plausible_rates(shared_data, tmp_path, name):
    out = tmp_path / "t.txt"
    pcaflow("vo", shared_data / "ecd_windows" / name, "--out", out, "--vo-solver", "rotation",
            "--vo-window-us", "2000", "--egomotion-min-events", "50")
    with open(str(out) + ".windows.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["valid"] == "1"]
    assert rows, "no valid window"
    w = np.array([[float(r[k]) for k in ("wx_rad_s", "wy_rad_s", "wz_rad_s")] for r in rows])
    # hand-held rotation in the Event Camera Dataset stays below ~15 rad/s (about 860 deg/s)
    assert np.all(np.isfinite(w)) and np.all(np.linalg.norm(w, axis=1) < 15.0)
    assert np.all(np.linalg.norm(w, axis=1) > 0.05)  # these windows are taken while moving


def test_demo_writes_report_with_flow_and_vo_numbers(tmp_path):
    res = pcaflow("demo", tmp_path / "demo", "--duration", "0.6")
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "normal flow" in report and "visual-only, ATE after Sim(3)" in report
    assert "visual-inertial (metric)" in report  # the simulated sequence carries an IMU
    for name in ("trajectory.txt", "trajectory.txt.toml", "flow_pca.npz", "eval/report.html"):
        assert (tmp_path / "demo" / name).is_file(), name
    assert str((tmp_path / "demo" / "report.md").resolve()) in res.stdout


def test_vo_warns_when_its_windows_disagree_beyond_their_covariances(sim_dir, tmp_path):
    """On this 0.4 s plane the planar solver's relative poses agree with each other as their
    covariances say; the general solver's disagree 34x more (measured), which ``vo`` says, and
    it then keeps the visual result instead of fusing the IMU with them."""
    from pcaflow.vo.frontend import VoOptions
    planar = pcaflow("vo", sim_dir, "--out", tmp_path / "p.txt", "--vo-solver", "planar")
    assert "disagree with each other" not in planar.stderr
    general = pcaflow("vo", sim_dir, "--out", tmp_path / "g.txt", "--vo-solver", "general")
    line = next(x for x in general.stderr.splitlines() if x.startswith("pcaflow: warning:"))
    assert "disagree with each other" in line and "general solver" in line
    factor = float(line.split("with each other ")[1].split("x more")[0])
    # and the IMU is not weighed against them
    assert "IMU not fused: the windows' relative poses disagree" in general.stderr
    assert "IMU fused" in planar.stderr
    assert factor > VoOptions().max_chi2_ratio
    assert (tmp_path / "g.txt").exists()


def test_vo_on_a_recording_with_almost_no_flow_says_how_little(shared_data, tmp_path):
    """The real DAVIS346 sample flickers at 100 Hz (events peak every 10 ms, most of a pixel's
    consecutive events alternate polarity): the filters leave a few hundred events with flow in
    its 0.13 s, no window can be measured, and the one-line error says how many had flow."""
    out = tmp_path / "t.txt"
    res = pcaflow("vo", shared_data / "aedat4" / "davis346.aedat4", "--out", out, check=False)
    lines = res.stderr.strip().splitlines()
    assert res.returncode != 0 and len(lines) == 2, res.stderr
    assert lines[0].startswith("no calibration: the nominal DAVIS346 camera")    # the note
    assert lines[1].startswith("pcaflow: error: ") and "davis346.aedat4: no window of" in lines[1]
    assert "of 117,667 events have flow the ego-motion can use" in lines[1]
    # and why the others have none, with the flow's reasons and their shares
    assert "without flow: filtered " in lines[1] and " %" in lines[1]
    assert not out.exists()
