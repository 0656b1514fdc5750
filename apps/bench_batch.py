"""``pcaflow bench batch``: the speed-up of ``pcaflow batch`` with 2 workers against 1, and what
the batch costs per job against a plain loop.

Six simulated 6-DoF checkerboard sequences (seeds 0-5, about 1.3 M events per second of
sequence) times two configurations (``vo.window_us`` 20 and 40 ms) make 12 jobs, each running
flow, VO and evaluation; one grid of sequences of 2 s and one of 6 s, because Ray's start and
shutdown cost the same whatever the jobs' length. Three
ways of running each grid are timed, each in a fresh process from its start to its end (imports,
Ray's start and shutdown, the workers' start-up and numba's first calls, the status files and
the report included), in turn, ``repeats`` times:

- ``loop``: the same library calls a batch worker makes (:func:`pcaflow.batch_jobs.run_flow_task`,
  :func:`~pcaflow.batch_jobs.run_vo_task`), one job after the other, without Ray;
- ``batch, 1 worker`` and ``batch, 2 workers``: :func:`pcaflow.batch.run_batch` on a local Ray
  instance of 1 or 2 CPUs.

Reported: medians, the speed-up (1 worker / 2 workers; whole runs, and the part between Ray's
start and shutdown), the overhead per job ((batch with 1 worker - loop) / jobs), Ray's start
and shutdown, and the jobs' own seconds in the workers
(``task_s`` of their status files), whose growth from 1 to 2 workers is the cost of sharing the
cores.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from pcaflow.apps.bench_io import environment_line

_LOOP = """
import json, sys, time
from pathlib import Path
from pcaflow import batch_jobs as bj
from pcaflow.batch import load_spec
spec, out = load_spec(sys.argv[1]), Path(sys.argv[2])
for j in spec.jobs:
    d = j.dir(out)
    d.mkdir(parents=True)
    bj.run_flow_task(j.sequence(out), str(d), j.method, j.overrides)
    bj.run_vo_task(j.sequence(out), str(d), j.vo_config, j.eval)
print(json.dumps({}))
"""

_BATCH = """
import json, sys, time
import ray
from pcaflow.batch import run_batch
spec, out, cpus, temp = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
t0 = time.perf_counter()
ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, configure_logging=False,
         _temp_dir=temp)
t1 = time.perf_counter()
res = run_batch(spec, out, progress=False, log=lambda m: None)
t2 = time.perf_counter()
ray.shutdown()
t3 = time.perf_counter()
print(json.dumps({"init_s": t1 - t0, "run_s": t2 - t1, "shutdown_s": t3 - t2, **res}))
"""

SPEC = """[batch]
sequences = [{sequences}]
tasks = ["flow", "vo", "eval"]
[config.vo]
max_events_per_window = 1500
[grid]
"vo.window_us" = [20000, 40000]
"""


def commit() -> str:
    """Short hash of the checked-out commit of this source tree ("unknown" outside git)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).resolve().parent,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _simulate(args) -> int:
    from pcaflow.datasets.sim.simulator import run_simulation
    path, duration_s, seed = args
    return len(run_simulation(path, scene="checkerboard", motion="6dof", duration_s=duration_s,
                              seed=seed).events)


def _timed(code: str, *args) -> tuple[float, dict]:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                         text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"benchmark run failed:\n{res.stderr[-3000:]}")
    return wall, json.loads(res.stdout.strip().splitlines()[-1])


def _task_seconds(out: Path) -> float:
    return sum(json.loads(p.read_text())["metrics"]["task_s"] for p in out.glob("*/*/status.json"))


def bench_batch(n_sequences: int = 6, durations_s: tuple[float, ...] = (2.0, 6.0),
                repeats: int = 3, workdir: str | None = None, log=print,
                progress=None) -> dict:
    """One grid of ``n_sequences`` x 2 configurations per sequence duration in ``durations_s``
    (:func:`bench_grid`): Ray's start and shutdown are a fixed cost, so the whole run's
    speed-up grows with the jobs' length toward the speed-up of the jobs between them."""
    out = {"environment": f"{environment_line()}; commit {commit()}", "grids": {}}
    steps = 3 * repeats * len(durations_s)
    for g, duration_s in enumerate(durations_s):
        def sub(k, n, what, g=g, duration_s=duration_s):
            if progress is not None:
                progress(g * 3 * repeats + k, steps, f"{duration_s:g} s grid: {what}")
        out["grids"][duration_s] = bench_grid(n_sequences, duration_s, repeats, workdir, log,
                                              sub)
    return out


def bench_grid(n_sequences: int, duration_s: float, repeats: int, workdir: str | None,
               log=print, progress=None) -> dict:
    """The three kinds of run on one grid of ``n_sequences`` sequences of ``duration_s``."""
    out: dict = {}
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        root = Path(d)
        paths = [root / "sims" / f"s{k}" for k in range(n_sequences)]
        with ProcessPoolExecutor(min(2, n_sequences)) as pool:
            counts = list(pool.map(_simulate, [(p, duration_s, k) for k, p in enumerate(paths)]))
        spec = root / "spec.toml"
        spec.write_text(SPEC.format(sequences=", ".join(f'"{p}"' for p in paths)))
        n_jobs = 2 * n_sequences
        events = 2 * sum(counts)
        log(f"{duration_s:g} s grid: {n_sequences} simulated 6-DoF checkerboard sequences of {duration_s} s "
            f"({sum(counts):,} events) x 2 configurations = {n_jobs} jobs (flow, vo, eval); "
            f"each run a fresh process, {repeats} runs of each in turn")
        runs: dict[str, list] = {"loop": [], "1": [], "2": []}
        steps = repeats * 3
        for r in range(repeats):
            for kind in ("loop", "1", "2"):
                if progress is not None:
                    progress(len(sum(runs.values(), [])), steps,
                             "loop" if kind == "loop" else f"batch, {kind} worker(s)")
                dest = root / f"out-{kind}-{r}"
                if kind == "loop":
                    wall, info = _timed(_LOOP, spec, dest)
                else:
                    temp = Path("/tmp") / f"pcaflow-bench-ray-{os.getpid()}-{kind}-{r}"
                    try:
                        wall, info = _timed(_BATCH, spec, dest, kind, temp)
                    finally:
                        shutil.rmtree(temp, ignore_errors=True)
                    if info["done"] != n_jobs:
                        raise RuntimeError(f"batch with {kind} worker(s): {info}")
                    info["task_s"] = _task_seconds(dest)
                runs[kind].append((wall, info))
                shutil.rmtree(dest, ignore_errors=True)
    med = {k: statistics.median(w for w, _ in v) for k, v in runs.items()}

    def med_of(kind, key):
        return statistics.median(i[key] for _, i in runs[kind])

    speedup = med["1"] / med["2"]
    run_speedup = med_of("1", "run_s") / med_of("2", "run_s")
    per_job = (med["1"] - med["loop"]) / n_jobs
    ray_fixed = med_of("1", "init_s") + med_of("1", "shutdown_s")
    out.update(n_jobs=n_jobs, events=events, wall_s=med, speedup=speedup,
               run_speedup=run_speedup,
               overhead_per_job_s=per_job, ray_start_stop_s=ray_fixed,
               task_s={k: med_of(k, "task_s") for k in ("1", "2")})
    for kind, name in (("loop", "loop, no Ray"), ("1", "batch, 1 worker"),
                       ("2", "batch, 2 workers")):
        walls = ", ".join(f"{w:.1f}" for w, _ in runs[kind])
        extra = "" if kind == "loop" else (
            f"; Ray start {med_of(kind, 'init_s'):.1f} s + shutdown "
            f"{med_of(kind, 'shutdown_s'):.1f} s, the jobs between them "
            f"{med_of(kind, 'run_s'):.1f} s; jobs' own seconds in the workers "
            f"{med_of(kind, 'task_s'):.1f} s")
        log(f"{duration_s:g} s grid, {name}: median {med[kind]:.1f} s (runs {walls}), {n_jobs / med[kind]:.2f} jobs/s, "
            f"{events / med[kind] / 1e6:.2f} M events/s{extra}")
    log(f"{duration_s:g} s grid: speed-up 2 workers / 1 worker: {speedup:.2f}x, {run_speedup:.2f}x between Ray's "
        f"start and shutdown (2 workers / loop: "
        f"{med['loop'] / med['2']:.2f}x); overhead per job (batch with 1 worker - loop) / "
        f"{n_jobs}: {per_job:.2f} s; work per job with 2 workers sharing the cores "
        f"{out['task_s']['2'] / out['task_s']['1']:.2f}x the work with 1")
    return out
