"""``pcaflow flow`` end to end: the .npz layout, the saved configuration, the rerun recording."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pcaflow.config import load_toml
from pcaflow.datasets import read_events
from pcaflow.datasets.formats.flow_file import read_flow_npz
from pcaflow.vo.rerun_bridge import read_entities

#: end-to-end runs of several seconds each: not in the fast lane (pytest -m "not slow")
pytestmark = pytest.mark.slow

SEQ = "ecd_windows/shapes_translation"


def pcaflow(*args, check=True):
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                         capture_output=True, text=True, timeout=600)
    if check and res.returncode != 0:
        raise AssertionError(f"exit {res.returncode}: {res.stderr}")
    return res


def test_flow_file_rows_config_and_rerun(shared_data, tmp_path):
    seq = shared_data / SEQ
    out, rrd = tmp_path / "f.npz", tmp_path / "f.rrd"
    pcaflow("flow", seq, "--method", "pca", "--out", out, "--rerun", rrd, "--pca-neighbourhood", "9")
    z = read_flow_npz(out)
    ev = read_events(seq)
    assert np.array_equal(z["t_us"], ev.t) and np.array_equal(z["x"], ev.x) and np.array_equal(z["p"], ev.p)
    assert z["vx"].dtype == np.float64 and z["valid"].dtype == bool and str(z["method"]) == "pca"
    v = z["valid"]
    assert 0.05 < v.mean() < 1.0
    assert np.all(np.isfinite(z["vx"][v])) and np.all(z["lifetime_s"][v] > 0)
    # lifetime is 1/|v| (eq. (12), corrected)
    np.testing.assert_allclose(z["lifetime_s"][v], 1 / np.hypot(z["vx"][v], z["vy"][v]), rtol=1e-9)
    # the ECD window has a calibration: normalized flow is there and agrees with the Jacobian
    assert "vx_n" in z and np.all(np.isfinite(z["vx_n"][v]))
    cfg = load_toml(str(out) + ".toml")
    assert cfg["pca"]["neighbourhood"] == 9 and cfg["run"]["method"] == "pca"
    ent = read_entities(rrd)
    assert ent.get("/events", 0) > 0 and ent.get("/flow", 0) > 0 and ent.get("/lifetime", 0) > 0


def test_config_file_and_chunking_do_not_change_results(shared_data, tmp_path):
    seq = shared_data / SEQ
    (tmp_path / "c.toml").write_text("[pca]\nneighbourhood = 9\n")
    pcaflow("flow", seq, "--out", tmp_path / "a.npz", "--config", tmp_path / "c.toml")
    pcaflow("flow", seq, "--out", tmp_path / "b.npz", "--pca-neighbourhood", "9", "--chunk-events", "777")
    a, b = read_flow_npz(tmp_path / "a.npz"), read_flow_npz(tmp_path / "b.npz")
    for k in ("vx", "vy", "lifetime_s", "valid", "reason"):
        np.testing.assert_array_equal(a[k], b[k])


@pytest.mark.parametrize("method", ["pca-weighted", "pca-levels", "plane", "plane-sg", "lk"])
def test_every_method_runs_from_the_cli(shared_data, tmp_path, method):
    pcaflow("flow", shared_data / SEQ, "--method", method, "--out", tmp_path / "m.npz", "--no-calibration")
    z = read_flow_npz(tmp_path / "m.npz")
    assert str(z["method"]) == method and z["valid"].any() and "vx_n" not in z


def test_option_errors_are_one_line(shared_data, tmp_path):
    res = pcaflow("flow", shared_data / SEQ, "--method", "lk", "--out", tmp_path / "x.npz",
                  "--pca-neighbourhood", "9", check=False)
    assert res.returncode == 2 and "do not apply to --method lk" in res.stderr and "Traceback" not in res.stderr
    (tmp_path / "bad.toml").write_text("[pca]\nneighbourhood = 8\n")
    res = pcaflow("flow", shared_data / SEQ, "--out", tmp_path / "x.npz", "--config", tmp_path / "bad.toml", check=False)
    assert res.returncode == 2 and "neighbourhood" in res.stderr
    assert not (tmp_path / "x.npz").exists()


def test_saved_configuration_is_reusable_as_is(shared_data, tmp_path):
    seq = shared_data / SEQ
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    res = pcaflow("flow", seq, "--method", "plane", "--out", a, "--plane-outlier-px", "0.8")
    assert "[plane]" not in res.stderr and "wrote" in res.stderr and res.stdout == ""
    # the method comes from the file's [run] table, the options from the others
    res = pcaflow("flow", seq, "--out", b, "--config", str(a) + ".toml", "-q")
    assert res.stderr == "" and res.stdout == ""
    za, zb = read_flow_npz(a), read_flow_npz(b)
    assert str(zb["method"]) == "plane"
    for k in ("vx", "vy", "lifetime_s", "valid", "reason"):
        np.testing.assert_array_equal(za[k], zb[k])
    assert load_toml(str(b) + ".toml") == load_toml(str(a) + ".toml")
    res = pcaflow("flow", seq, "--out", b, "--config", str(a) + ".toml", "--verbose")
    assert "[run]" in res.stderr and 'method = "plane"' in res.stderr
    # an error after --quiet is still one line
    res = pcaflow("flow", seq, "--out", b, "--config", str(a) + ".toml", "--method", "lk", "-q",
                  check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "unknown component [plane]" in res.stderr


def test_calibration_from_the_command_line(shared_data, tmp_path):
    """--calib gives a recording without one (AEDAT 4, DAVIS346) its camera, in place of the
    nominal one of its chip: the flow file gets normalized-coordinate flow; a calibration of
    another sensor size is refused in one line."""
    calib = tmp_path / "calib.txt"
    calib.write_text("280 280 173 130 -0.3 0.1 0 0 0\n")
    rec = shared_data / "aedat4" / "davis346.aedat4"
    res = pcaflow("flow", rec, "--calib", calib, "--out", tmp_path / "f.npz")
    assert "calibration from" in res.stderr and "346x260, radtan" in res.stderr
    cols = read_flow_npz(tmp_path / "f.npz")
    ok = cols["valid"]
    assert ok.any() and np.all(np.isfinite(cols["vx_n"][ok]))
    # without --calib: the nominal pinhole of the DAVIS346 DV names, said on the terminal
    res = pcaflow("flow", rec, "--out", tmp_path / "g.npz")
    assert "no calibration: the nominal DAVIS346 camera" in res.stderr
    assert "vx_n" in read_flow_npz(tmp_path / "g.npz")
    # a chip of unknown pixel pitch has no camera: pixel flow only
    res = pcaflow("flow", shared_data / "aedat4" / "dvxplorer.aedat4", "--out", tmp_path / "h.npz")
    assert "vx_n" not in read_flow_npz(tmp_path / "h.npz")
    cam = tmp_path / "camchain.yaml"
    cam.write_text("cam0:\n  camera_model: pinhole\n  intrinsics: [200, 200, 120, 90]\n"
                   "  distortion_model: radtan\n  distortion_coeffs: [0, 0, 0, 0]\n"
                   "  resolution: [240, 180]\n")
    res = pcaflow("vo", rec, "--calib", cam, "--out", tmp_path / "t.txt", check=False)
    assert res.returncode != 0 and "camchain.yaml" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_a_killed_runs_rerun_temporary_is_removed_by_the_next_run(shared_data, tmp_path):
    """The rerun recording goes through pcaflow.atomic's temporary: a leftover of a killed run
    (no lock, older than a second) is removed by the next run writing there, and said so."""
    import os
    import time
    left = tmp_path / ".flow.rrd.abcd1234.part"
    left.write_bytes(b"partial")
    old = time.time() - 10
    os.utime(left, (old, old))
    res = pcaflow("flow", shared_data / SEQ, "--out", tmp_path / "f.npz", "--rerun",
                  tmp_path / "flow.rrd")
    assert not left.exists() and (tmp_path / "flow.rrd").stat().st_size > 0
    assert "left behind by an interrupted run" in res.stderr
