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
