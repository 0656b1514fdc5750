"""``pcaflow eval``: the real CLI writes a report whose numbers match the library's."""

import json
import subprocess
import sys

import numpy as np
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.datasets.formats.trajectory_io import write_ecd_groundtruth, write_tum
from pcaflow.vo.trajectory_metrics import evaluate_trajectory


def _helix(n=400):
    t = np.linspace(0, 4, n)
    p = np.stack([np.cos(t), np.sin(t), 0.2 * t], axis=1)
    q = Rotation.from_rotvec(np.stack([0.1 * np.sin(t), 0.2 * t, 0.05 * t], axis=1)).as_quat()
    return Trajectory((1_000_000 + t * 1e6).astype(np.int64), p, q)


def test_eval_cli_report_matches_library(tmp_path):
    gt = _helix()
    rng = np.random.default_rng(1)
    est = Trajectory(gt.t_us + 1500, 0.4 * gt.p_w_b + rng.normal(0, 0.002, gt.p_w_b.shape), gt.quat_xyzw)
    write_tum(tmp_path / "est.txt", est)
    write_ecd_groundtruth(tmp_path / "groundtruth.txt", gt)
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "eval", str(tmp_path),
                          str(tmp_path / "est.txt"), "--report", str(tmp_path / "rep")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "rep" / "errors.json").read_text())
    ref = evaluate_trajectory(est, gt)
    assert summary["ate_trans_rmse_m"] == ref.ate_trans.rmse
    assert abs(summary["scale"] - 1 / 0.4) < 0.01
    for name in ("report.md", "report.html", "trajectory.png", "errors_over_time.png", "rpe_boxplots.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 500


def test_eval_cli_bad_gt_is_one_line(tmp_path):
    write_tum(tmp_path / "est.txt", _helix())
    (tmp_path / "gt.txt").write_text("0.1 1 2 3\n")
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "eval", "--ref", str(tmp_path / "gt.txt"),
                          "--est", str(tmp_path / "est.txt")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "gt.txt" in res.stderr


def test_eval_cli_says_when_reference_and_estimate_look_swapped(tmp_path):
    write_tum(tmp_path / "est.txt", _helix())
    write_ecd_groundtruth(tmp_path / "groundtruth.txt", _helix())
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "eval", str(tmp_path / "est.txt"),
                          str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "look swapped" in res.stderr and "REF EST" in res.stderr
    assert res.stderr.count("\n") == 1 and res.stdout == ""


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "eval", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_a_degenerate_alignment_is_reported_and_replaced(tmp_path):
    """A 0.1 s clip that mostly rotates (9 mm of path): Sim(3) on its positions is not
    determined; eval says so on stderr, in the report and in errors.json, and aligns the first
    pose instead."""
    n = 6
    t = 1_000_000 + 20_000 * np.arange(n, dtype=np.int64)
    s = np.arange(n) / (n - 1)
    p = np.stack([0.009 * s, 0.001 * np.sin(3 * s), 0.0005 * s ** 2], axis=1)
    rot = Rotation.from_rotvec(np.outer(s, np.radians([0.5, 3.0, 1.0])))
    rng = np.random.default_rng(4)
    write_ecd_groundtruth(tmp_path / "groundtruth.txt", Trajectory(t, p, rot.as_quat()))
    write_tum(tmp_path / "est.txt", Trajectory(t, p + rng.normal(0, 0.0006, p.shape), rot.as_quat()))
    res = _cli(tmp_path / "groundtruth.txt", tmp_path / "est.txt", "--report", tmp_path / "rep")
    assert res.returncode == 0, res.stderr
    assert "warning: sim3 alignment is degenerate" in res.stderr and "first pose" in res.stderr
    summary = json.loads((tmp_path / "rep" / "errors.json").read_text())
    assert summary["alignment_requested"] == "sim3" and summary["alignment"] == "sim3"
    assert summary["alignment_poses"] == 1 and summary["alignment_degenerate"] is True
    assert summary["alignment_rot_sigma_deg"] > 2 and summary["ate_rot_rmse_deg"] < 1e-6
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "**Warning:** sim3 alignment is degenerate" in md
    assert "after aligning the first pose's rotation" in md
    assert "alignment_degenerate" in res.stdout and "True" in res.stdout
    res = _cli(tmp_path / "groundtruth.txt", tmp_path / "est.txt", "--on-degenerate", "error")
    assert res.returncode == 2 and "degenerate" in res.stderr and "Traceback" not in res.stderr
    res = _cli(tmp_path / "groundtruth.txt", tmp_path / "est.txt", "--on-degenerate", "keep")
    assert res.returncode == 0 and "degenerate" in res.stderr
    assert "alignment_poses                          6" in res.stdout


def test_report_tables_have_headers_units_and_typed_numbers(tmp_path):
    gt = _helix()
    rng = np.random.default_rng(2)
    est = Trajectory(gt.t_us, gt.p_w_b + rng.normal(0, 0.002, gt.p_w_b.shape), gt.quat_xyzw)
    write_tum(tmp_path / "est.txt", est)
    write_ecd_groundtruth(tmp_path / "groundtruth.txt", gt)
    res = _cli(tmp_path, tmp_path / "est.txt", "--align", "none", "--report", tmp_path / "rep")
    assert res.returncode == 0, res.stderr
    assert "warning" not in res.stderr
    summary = json.loads((tmp_path / "rep" / "errors.json").read_text())
    # numbers are numbers: the RPE delta in seconds, not "1.0 s"
    assert summary["rpe_delta_s"] == 1.0 and isinstance(summary["rpe_pairs"], int)
    assert summary["alignment_degenerate"] is False and summary["alignment_warning"] == ""
    segs = summary["rpe_segments"]
    assert [s["fraction_of_path"] for s in segs] == [0.1, 0.2, 0.3, 0.4, 0.5]
    assert all(isinstance(s["trans_percent_median"], float) for s in segs)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| quantity | value | unit |" in md and "| ATE translation RMSE |" in md
    assert "| RPE translation RMSE over 1 s |" in md and "rpe_0." not in md
    assert "| sub-trajectory length (m) | share of path (%) |" in md
    # no alignment: captions and legends say so
    assert "after alignment" not in md and "without alignment" in md
    assert md.index("**Summary.** ATE") < md.index("| quantity |")
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "<th>quantity</th><th>value</th><th>unit</th>" in html


def test_report_has_the_vo_windows_view_when_the_windows_file_is_beside_the_estimate(tmp_path):
    """A VO run writes OUT.windows.csv beside OUT; the report then shows its windows: models,
    measured count, and the angular velocity per window against the ground truth's."""
    import csv
    gt = _helix()
    write_ecd_groundtruth(tmp_path / "groundtruth.txt", gt)
    write_tum(tmp_path / "est.txt", gt)
    starts = np.arange(gt.t_us[0], gt.t_us[-1] - 20_000, 20_000)
    omega = gt.velocities((starts + 10_000).astype(np.int64))[0] * 1.1   # 10 % too fast
    with open(tmp_path / "est.txt.windows.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["k", "t_start_us", "t_end_us", "flow_events", "valid", "reason", "model",
                    "wx_rad_s", "wy_rad_s", "wz_rad_s", "vx_units_s", "vy_units_s", "vz_units_s",
                    "inliers"])
        for k, (t0, om) in enumerate(zip(starts, omega)):
            bad = k % 10 == 0
            w.writerow([k, t0, t0 + 20_000, 500, int(not bad), "PARALLEL_DIRECTIONS" if bad else "OK",
                        "constant-velocity" if bad else "planar", *om, 0, 0, 0, 0 if bad else 400])
    res = _cli(tmp_path, tmp_path / "est.txt", "--report", tmp_path / "rep")
    assert res.returncode == 0, res.stderr
    md = (tmp_path / "rep" / "report.md").read_text()
    n = len(starts)
    assert "VO windows" in md and f"| windows | {n} |" in md
    assert f"| windows measured | {n - (n + 9) // 10} |" in md
    assert "PARALLEL_DIRECTIONS" in md and "planar" in md
    rel = next(line for line in md.splitlines() if "relative to the ground truth" in line)
    assert abs(float(rel.split("|")[2]) - 10.0) < 0.5
    assert (tmp_path / "rep" / "windows_omega.png").stat().st_size > 500
    assert "VO windows" in (tmp_path / "rep" / "report.html").read_text()
    # without the windows file the section is not there
    (tmp_path / "est.txt.windows.csv").unlink()
    res = _cli(tmp_path, tmp_path / "est.txt", "--report", tmp_path / "rep3")
    assert res.returncode == 0 and "VO windows" not in (tmp_path / "rep3" / "report.md").read_text()
