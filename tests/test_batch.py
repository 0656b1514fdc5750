"""``pcaflow batch`` on a real local Ray instance (2 CPUs, started and stopped here) over small
simulated sequences: a 2 x 2 grid and its report, resuming, a failing job, a worker killed
mid-job, time-sharded flow against the single-process run bit for bit, and VO on time shards
joined into one trajectory."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="pcaflow[cluster] (ray) is not installed")

from pcaflow import batch_jobs as bj  # noqa: E402
from pcaflow.batch import load_spec, run_batch  # noqa: E402
from pcaflow.errors import ConfigError  # noqa: E402

#: end-to-end runs of several seconds each: not in the fast lane (pytest -m "not slow")
pytestmark = pytest.mark.slow

PCAFLOW = [sys.executable, "-m", "pcaflow.apps.cli"]


def _cli(*args, check=True):
    res = subprocess.run([*PCAFLOW, *map(str, args)], capture_output=True, text=True, timeout=300)
    if check and res.returncode != 0:
        raise AssertionError(f"pcaflow {' '.join(map(str, args))} failed:\n{res.stderr}")
    return res


@pytest.fixture(scope="module")
def seqs(tmp_path_factory) -> Path:
    """Two simulated sequences (sims/a: 0.5 s 6-DoF seed 0, sims/b: 0.3 s rotation seed 1)."""
    root = tmp_path_factory.mktemp("sims")
    runs = [subprocess.Popen([*PCAFLOW, "simulate", str(root / name), "--duration", d, "--seed",
                              seed, "--motion", motion], stderr=subprocess.PIPE, text=True)
            for name, d, seed, motion in (("a", "0.5", "0", "6dof"), ("b", "0.3", "1", "rotation"))]
    for r in runs:
        _, err = r.communicate(timeout=300)
        assert r.returncode == 0, err
    return root


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ray")
    short = Path("/tmp") / f"pcaflow-test-ray-{os.getpid()}"   # Ray's socket paths are short
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=str(short))
    yield tmp
    ray.shutdown()
    shutil.rmtree(short, ignore_errors=True)


def _spec(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


GRID = """
[batch]
sequences = ["{root}/*"]
tasks = ["flow", "vo", "eval"]

[config.vo]
max_events_per_window = 1500

[grid]
"vo.window_us" = [20000, 40000]

[eval]
rpe_delta_s = 0.1
"""


def _rows(out: Path) -> list[dict]:
    with open(out / "report.csv", newline="") as f:
        return list(csv.DictReader(f))


# -- spec validation (no Ray) -------------------------------------------------------------------
@pytest.mark.parametrize("text, match", [
    ('[batch]\nsequences = ["{root}/*"]\nfoo = 1\n', r"\[batch\]: unknown key 'foo'"),
    ('[batch]\nsequences = ["{root}/nothing*"]\n', r"'.*nothing\*' matches nothing"),
    ('[batch]\nsequences = ["{root}/a"]\n[grid]\n"vo.bogus" = [1]\n', r"\[vo\] has no option 'bogus'"),
    ('[batch]\nsequences = ["{root}/a"]\n[grid]\n"vo.window_us" = 5\n', r"non-empty list"),
    ('[batch]\nsequences = ["{root}/a"]\ntasks = ["vo", "dance"]\n', r"\[batch\] tasks"),
    ('[batch]\nsequences = ["{root}/a"]\n[eval]\nalign = "wobble"\n', r"\[eval\]"),
    ('[batch]\nsequences = ["{root}/a"]\n[other]\nx = 1\n', r"unknown table \[other\]"),
    ('[batch]\ntasks = ["vo"]\n', r"missing key 'sequences' \(or a \[simulate.NAME\] table\)"),
    ('[batch]\n[simulate.s]\nbogus = 1\n', r"\[simulate.s\]: unknown key 'bogus'; expected one "),
    ('[batch]\n[simulate.s]\nmotion = "wobble"\n', r"\[simulate.s\]: simulator option motion"),
    ('[batch]\n[simulate.s]\nduration_s = "long"\n', r"\[simulate.s\]: simulator option dur"),
    ('[batch]\n[simulate."s/t"]\n', r"\[simulate.s/t\]: expected a name of letters"),
    ('[batch]\n[simulate]\ns = 1\n', r"\[simulate.s\]: expected a table of simulator options"),
    ('[batch]\nsequences = ["{root}/a"]\n[simulate.a]\n', r"\[simulate.a\]: the sequence .* same name"),
])
def test_spec_errors_name_file_and_key(tmp_path, seqs, text, match):
    spec = _spec(tmp_path / "bad.toml", text.format(root=seqs))
    with pytest.raises(ConfigError, match=match) as exc:
        load_spec(spec)
    assert str(spec) in str(exc.value) and "\n" not in str(exc.value)


def test_cli_bad_spec_is_one_line_and_ray_is_not_imported_elsewhere(tmp_path, seqs):
    spec = _spec(tmp_path / "bad.toml", f'[batch]\nsequences = ["{seqs}/zzz*"]\n')
    res = _cli("batch", spec, "--out", tmp_path / "o", check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith("pcaflow: error: ") and "matches nothing" in res.stderr
    code = ("import sys, pcaflow, pcaflow.batch, pcaflow.batch_jobs, pcaflow.batch_report\n"
            "from pcaflow.apps import cli\ncli.build_parser()\n"
            "assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_cli_embedded_instance(tmp_path, seqs):
    """No address: the command starts its own Ray instance (before the fixture's exists)."""
    spec = _spec(tmp_path / "one.toml", f'[batch]\nsequences = ["{seqs}/b"]\ntasks = ["vo"]\n')
    res = _cli("batch", spec, "--out", tmp_path / "o", "--num-cpus", "1")
    assert "1 done, 0 failed" in res.stderr
    assert (tmp_path / "o" / "b").is_dir() and (tmp_path / "o" / "report.html").is_file()
    # --quiet: nothing on the terminal (the re-run skips the done job), the report rewritten
    res = _cli("batch", spec, "--out", tmp_path / "o", "--num-cpus", "1", "--quiet")
    assert res.stdout == "" and "batch:" not in res.stderr
    assert (tmp_path / "o" / "report.html").is_file()


EXAMPLE = "pcaflow batch examples/batch.toml --out out/batch"


def test_example_spec_runs_from_the_project_root(tmp_path):
    """examples/batch.toml, as the README runs it: it simulates its two sequences into
    OUT/simulated/, runs 2 sequences x 2 configurations x flow, vo, eval, and a re-run
    neither simulates nor runs anything again; a changed simulation is refused up front."""
    root = Path(__file__).resolve().parents[1]
    assert EXAMPLE in (root / "README.md").read_text(), "the README shows another command"
    out = tmp_path / "out"
    res = subprocess.run([*PCAFLOW, "batch", "examples/batch.toml", "--out", str(out)],
                         cwd=root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    spec = load_spec(root / "examples" / "batch.toml")
    sims = dict(spec.simulations)
    assert len(sims) >= 2 and len({j.hash for j in spec.jobs}) >= 2
    assert set(spec.jobs[0].tasks) == {"flow", "vo", "eval"}
    from pcaflow.batch_jobs import datasets_module
    load_options = datasets_module("simulator").load_options
    for name, options in sims.items():
        assert load_options(out / "simulated" / name / "simulation.toml") == options
    rows = _rows(out)
    assert sorted((r["sequence"], r["config"]) for r in rows) == sorted(
        (j.name, j.hash) for j in spec.jobs)
    for r in rows:
        assert r["status"] == "done", r
        # measured: omega 0.03-0.05, rotation 0.2-3.7 deg, coverage 0.18-0.31
        assert float(r["omega_err"]) < 0.15 and float(r["rot_deg"]) < 8, r
        assert 0.1 < float(r["flow_coverage"]) < 0.5 and float(r["events_per_s"]) > 0, r
        if "6dof" in r["sequence"]:     # a translating path: ATE in % of it is meaningful
            assert float(r["ate_percent"]) < 2, r
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("simulated/*/simulation.toml")}
    res = _cli("batch", root / "examples" / "batch.toml", "--out", out)
    assert f"{len(rows)} of {len(rows)} jobs already done" in res.stderr
    assert "simulating" not in res.stderr
    assert stamps == {p: p.stat().st_mtime_ns for p in out.glob("simulated/*/simulation.toml")}
    changed = tmp_path / "changed.toml"
    changed.write_text((root / "examples" / "batch.toml").read_text()
                       .replace("seed = 0", "seed = 5", 1))
    res = _cli("batch", changed, "--out", out, check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert "holds another simulation" in res.stderr and "seed = 0 there, 5 in the spec" in res.stderr


def test_bench_batch_quick_records_speedup_and_overhead(tmp_path):
    rec = tmp_path / "bench.md"
    res = _cli("bench", "batch", "--quick", "--record", rec)
    text = rec.read_text()
    assert "pcaflow bench batch" in text and "commit " in text and "cores" in text
    assert "loop, no Ray: median" in text and "batch, 2 workers: median" in text
    speedup = float(re.search(r"speed-up 2 workers / 1 worker: ([0-9.]+)x", res.stdout).group(1))
    per_job = float(re.search(r"overhead per job .*?: (-?[0-9.]+) s", res.stdout).group(1))
    assert 0.3 < speedup < 2.5 and -5 < per_job < 60, res.stdout


# -- on the fixture's cluster --------------------------------------------------------------------
def test_grid_runs_reports_and_resumes(tmp_path, seqs, cluster):
    spec = load_spec(_spec(tmp_path / "grid.toml", GRID.format(root=seqs)))
    assert len(spec.jobs) == 4 and len({j.hash for j in spec.jobs}) == 2
    out = tmp_path / "out"
    res = run_batch(spec, out, progress=False)
    assert (res["done"], res["failed"], res["skipped"]) == (4, 0, 0)
    rows = _rows(out)
    assert sorted((r["sequence"], r["config"]) for r in rows) == sorted(
        (j.name, j.hash) for j in spec.jobs)
    for r in rows:
        assert r["status"] == "done"
        assert 0 < float(r["ate_percent"]) < 20 and 0.05 < float(r["flow_coverage"]) < 0.5
        assert float(r["omega_err"]) < 0.5 and float(r["events_per_s"]) > 0
    for j in spec.jobs:
        d = j.dir(out)
        for name in ("config.toml", "flow.npz", "flow.npz.toml", "traj.txt", "eval.json",
                     "status.json"):
            assert (d / name).is_file(), d / name
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "Best configuration per sequence" in html
    md = (out / "report.md").read_text()
    assert "## By sequence" in md and "## By configuration" in md
    # the batch job equals the single-process VO on the saved configuration
    j = spec.jobs[0]
    from pcaflow.datasets import open_sequence
    from pcaflow.vo.pipeline import run_vo
    from pcaflow.vo.trajectory_metrics import evaluate_trajectory
    seq = open_sequence(j.path)
    e = evaluate_trajectory(run_vo(seq, dict(j.vo_config)).trajectory, seq.groundtruth, **j.eval)
    got = json.loads((j.dir(out) / "eval.json").read_text())
    assert got["ate_m"] == pytest.approx(float(e.ate_trans.rmse), rel=1e-12)
    # resume: nothing runs again, no output is rewritten
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/*/status.json")}
    res = run_batch(spec, out, progress=False)
    assert (res["done"], res["failed"], res["skipped"]) == (0, 0, 4)
    assert stamps == {p: p.stat().st_mtime_ns for p in out.glob("*/*/status.json")}
    assert len(_rows(out)) == 4


def test_failing_job_is_recorded_and_others_finish(tmp_path, seqs, cluster):
    spec = load_spec(_spec(tmp_path / "f.toml", f'[batch]\nsequences = ["{seqs}/a", '
                                                f'"{tmp_path}/no_such_sequence"]\ntasks = ["vo"]\n'))
    out = tmp_path / "out"
    res = run_batch(spec, out, progress=False)
    assert (res["done"], res["failed"]) == (1, 1)
    rows = {r["sequence"]: r for r in _rows(out)}
    assert rows["a"]["status"] == "done" and rows["no_such_sequence"]["status"] == "failed"
    assert "no_such_sequence" in rows["no_such_sequence"]["error"]
    bad = next(j for j in spec.jobs if j.name == "no_such_sequence").dir(out)
    assert "Traceback" in (bad / "error.txt").read_text()
    assert json.loads((bad / "status.json").read_text())["status"] == "failed"
    # a re-run retries only the failed job
    res = run_batch(spec, out, progress=False)
    assert (res["done"], res["failed"], res["skipped"]) == (0, 1, 1)


def test_killed_worker_is_retried(tmp_path, seqs, cluster):
    psutil = pytest.importorskip("psutil")
    spec = load_spec(_spec(tmp_path / "k.toml", f'[batch]\nsequences = ["{seqs}/a"]\n'
                                                f'tasks = ["flow", "vo"]\n'))
    out = tmp_path / "out"
    result = {}
    th = threading.Thread(target=lambda: result.update(run_batch(spec, out, progress=False)))
    th.start()
    killed = None
    deadline = time.monotonic() + 60
    while killed is None and th.is_alive() and time.monotonic() < deadline:
        for p in psutil.process_iter(["cmdline"]):
            if "ray::_job_task" in " ".join(p.info["cmdline"] or []):
                time.sleep(0.5)          # mid-job
                p.kill()
                killed = p.pid
                break
        time.sleep(0.05)
    th.join(180)
    assert killed is not None, "no worker running the job was found"
    assert (result["done"], result["failed"]) == (1, 0)
    assert (spec.jobs[0].dir(out) / "traj.txt").is_file()


#: Shorter memories than the defaults, so that a 0.5 s sequence has shards whose warm-up
#: (4 x 50 ms pca.max_age_us = 200 ms, the slow-edge horizon and the slowest activity support
#: capped to that; 40 x 2 ms rate constant = 80 ms) does not reach back to its first event:
#: their seams match by state, not by construction.
SHORT_MEMORY = ("[activity]\nt_max_us = 20000\nt_slow_us = 20000\nrate_tau_us = 2000\n"
                "[pca]\nmax_horizon_us = 50000\n")


def test_sharded_flow_equals_single_run(tmp_path, seqs, cluster):
    (tmp_path / "short.toml").write_text(SHORT_MEMORY)
    for cfg, warm, name in ((SHORT_MEMORY, 0, "computed"), ("", 20_000, "repaired")):
        ref = tmp_path / f"ref_{name}.npz"
        _cli("flow", seqs / "a", "--method", "pca", "--out", ref,
             *(["--config", tmp_path / "short.toml"] if cfg else []))
        spec = load_spec(_spec(tmp_path / f"{name}.toml", f'[batch]\nsequences = ["{seqs}/a"]\n'
                               f'tasks = ["flow"]\nshard_us = 100000\nwarmup_us = {warm}\n'
                               + cfg.replace("[activity]", "[config.activity]")
                               .replace("[pca]", "[config.pca]")))
        res = run_batch(spec, tmp_path / name, progress=False)
        assert res["done"] == 1
        st = json.loads((spec.jobs[0].dir(tmp_path / name) / "status.json").read_text())
        seams = st["metrics"]["seams"]
        assert st["metrics"]["shards"] == 5
        if name == "computed":     # the computed warm-up is long enough: no seam recomputed
            assert all(s["recomputed"] == 0 for s in seams), seams
            assert sum(not s["from_start"] for s in seams) >= 2, seams
        else:                      # 20 ms is not: the seams are found and repaired
            assert sum(s["recomputed"] for s in seams) > 0, seams
        with np.load(ref) as r, np.load(spec.jobs[0].dir(tmp_path / name) / "flow.npz") as m:
            assert sorted(r.files) == sorted(m.files)
            for k in r.files:
                assert r[k].dtype == m[k].dtype and r[k].shape == m[k].shape, k
                assert r[k].tobytes() == m[k].tobytes(), f"column {k} differs"


def test_short_warmup_without_repair_differs(seqs):
    """The seam check is needed: shards with a 20 ms warm-up, concatenated as they are, do not
    equal the single run, and their start digests do not match the previous shards' ends."""
    first, last, _ = bj.time_range(str(seqs / "a"))
    bounds = bj.shard_bounds(first, last, 100_000)
    cols = []
    digests = []
    for k, b in enumerate(bounds):
        seq = __import__("pcaflow.datasets", fromlist=["open_sequence"]).open_sequence(seqs / "a")
        opts = bj.flow_options("pca", {})
        t_from = None if k == 0 else b[0] - 20_000
        parts, d0, d1, _ = bj._flow_pass(seq, "pca", opts, t_from,
                                         None if k == 0 else b[0], b[1])
        cols.append(np.concatenate([p[1]["reason"] for p in parts]))
        digests.append((d0, d1))
    seq = __import__("pcaflow.datasets", fromlist=["open_sequence"]).open_sequence(seqs / "a")
    full, _, _, _ = bj._flow_pass(seq, "pca", bj.flow_options("pca", {}), None, None, None)
    single = np.concatenate([p[1]["reason"] for p in full])
    assert not np.array_equal(np.concatenate(cols), single)
    assert any(digests[k][0] != digests[k - 1][1] for k in range(1, len(bounds)))


def test_sharded_vo_joins_into_one_trajectory(tmp_path, seqs, cluster):
    """shard_us with the vo task: a plan, one Ray task per shard and a join write the outputs of
    an unsharded VO job. The 0.5 s sequence (24 windows) is cut into 2 shards of 12 windows
    with a tracker warm-up of 12 windows, which reaches the recording's start: both shards'
    front-ends then see what the single run sees, and the joined trajectory (visual and
    visual-inertial) is the single run's bit for bit. The accuracy of joins whose warm-up
    does not reach the start is measured in tests/test_vo_shards.py."""
    spec = load_spec(_spec(tmp_path / "vo.toml", f'[batch]\nsequences = ["{seqs}/a"]\n'
                           f'tasks = ["vo", "eval"]\nshard_us = 240000\nvo_overlap_us = 240000\n'))
    res = run_batch(spec, tmp_path / "out", progress=False)
    assert (res["done"], res["failed"]) == (1, 0)
    j = spec.jobs[0]
    d = j.dir(tmp_path / "out")
    m = json.loads((d / "status.json").read_text())["metrics"]
    assert m["vo_shards"] == 2 and m["vo_scales"] == [1.0, 1.0], m
    assert m["vo_flow_exact"] == [True], m      # the seam's flow state digests agree
    from pcaflow.datasets import open_sequence
    from pcaflow.vo.pipeline import run_vo
    single = run_vo(open_sequence(j.path), dict(j.vo_config))
    assert single.imu_status == "fused" and m["imu"] == "fused"
    tio = bj.datasets_module("trajectory_io")
    ref = tmp_path / "ref"
    ref.mkdir()
    tio.write_tum(ref / "traj.txt", single.trajectory)
    tio.write_tum(ref / "traj.visual.txt", single.visual.as_trajectory())
    for name in ("traj.txt", "traj.visual.txt"):
        assert (d / name).read_bytes() == (ref / name).read_bytes(), name
    assert m["windows"] == len(single.windows) and m["events"] == single.n_events
    assert (d / "eval.json").is_file() and (d / "config.toml").is_file()
