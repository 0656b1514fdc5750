"""The profiling helper behind docs/benchmarks.md "Where the time goes" accounts for a real run."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pcaflow.apps.bench_flow import profile_cli
from pcaflow.datasets.formats.flow_file import read_flow_file


def test_profile_cli_splits_a_real_flow_run(shared_data, tmp_path):
    out = tmp_path / "f.h5"
    lines = []
    p = profile_cli(["flow", shared_data / "ecd_windows/boxes_rotation", "--out", out],
                    log=lines.append)
    assert len(read_flow_file(out)["t_us"]) == 30_000
    disjoint = ("start-up", "numba first calls", "open sequence", "read + parse events",
                "filter + flow kernel", "normalized flow", "writing the flow file")
    assert all(p[k] > 0 for k in disjoint), p
    # the parts are disjoint and cover the run: nothing counted twice, little left out
    assert 0.8 * p["total_s"] < sum(p[k] for k in disjoint) <= 1.02 * p["total_s"], p
    assert p["VO front-end"] == 0 and "writing the flow file" in "".join(lines)


@pytest.mark.slow
def test_end_to_end_bench_runs_every_case(tmp_path):
    from pcaflow.apps.bench_flow import bench_flow_end_to_end

    lines = []
    r = bench_flow_end_to_end(repeats=1, duration_s=0.1, workdir=tmp_path, log=lines.append,
                              large_tiles=2)
    cases = [(c["input"], c["output"]) for c in r["end_to_end"]]
    assert cases == [("ECD text", ".npz"), ("ECD text", ".h5"), ("HDF5 events", ".npz"),
                     ("HDF5 events", ".h5"), ("ECD text, tiled 2x", ".npz"),
                     ("ECD text, tiled 2x", ".h5"), ("HDF5 events, tiled 2x", ".npz"),
                     ("HDF5 events, tiled 2x", ".h5"), ("HDF5 events (Blosc/zstd), tiled 2x", ".h5"),
                     ("ECD text, first 1,000 events", ".npz"),
                     ("ECD text, plain script", ".npz"),
                     ("ECD text, tiled 2x, plain script", ".npz")]
    counts = [c["events"] for c in r["end_to_end"]]
    assert counts[9] == 1000 < counts[0] and counts[4:9] == [2 * counts[0]] * 5
    assert counts[10:] == [counts[0], 2 * counts[0]]
    assert all(c["wall_s"] > 0 and c["cpu_s"] > 0 for c in r["end_to_end"])
    assert sum("M events/s" in line for line in lines) >= 5
    assert sum("against the plain script" in line and "-> .h5" in line for line in lines) == 2


def test_plain_script_does_the_work_of_pcaflow_flow(shared_data, tmp_path):
    """The benchmark's control writes what ``pcaflow flow --method pca --out F.npz`` writes."""
    from pcaflow.apps.bench_flow import PLAIN_SCRIPT

    seq = shared_data / "ecd_windows/shapes_translation"
    script = tmp_path / "plain.py"
    script.write_text(PLAIN_SCRIPT)
    for args in ([str(script), seq, tmp_path / "plain.npz"],
                 ["-m", "pcaflow.apps.cli", "flow", seq, "--method", "pca", "--out",
                  tmp_path / "cli.npz", "-q"]):
        res = subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True,
                             timeout=600)
        assert res.returncode == 0, res.stderr
    a, b = read_flow_file(tmp_path / "cli.npz"), read_flow_file(tmp_path / "plain.npz")
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_hd_bench_runs_every_case(tmp_path):
    """The 1280x720 benchmark: HDF5 and EVT 3.0 RAW of one simulated sequence give the same
    event count, a missing real sample is said, not an error; the state is the sensor's."""
    from pcaflow.apps.bench_flow import bench_flow_hd

    lines = []
    r = bench_flow_hd(repeats=1, duration_s=0.002, tiles=2, workdir=tmp_path, log=lines.append,
                      sample=tmp_path / "absent.raw", large_tiles=3)
    assert [c["input"].split(",")[0] for c in r["hd"]] == ["HDF5", "EVT 3.0 RAW", "EVT 3.0 RAW"]
    assert r["hd"][0]["events"] == r["hd"][1]["events"] > 0
    assert r["hd"][2]["events"] == 3 * r["hd"][0]["events"] // 2
    assert all(c["wall_s"] > 0 and c["peak_rss_mb"] > 0 for c in r["hd"])
    assert 40 < r["hd_state_mb"] < 300          # 2 polarities x 1280 x 720 x (3 int64 maps)
    assert any("absent.raw is absent" in line for line in lines)
