"""``pcaflow bench vo``: the whole VO pipeline against real time.

A simulated 6-DoF checkerboard sequence (about 1.2 M events/s at 240x180) is written as an ECD
directory; :func:`pcaflow.vo.pipeline.run_vo` is timed end to end on it (read the text file,
filter, flow, ego-motion, pose-graph fusion), ``repeats`` times after a warm-up, with the
process pinned to one CPU (``os.sched_setaffinity``, where the OS has it): numba kernels run on
one thread anyway, and the pin keeps BLAS and GTSAM threads on that core too.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from pcaflow.apps.bench_io import environment_line
from pcaflow.datasets.registry import open_sequence
from pcaflow.datasets.sim.simulator import run_simulation
from pcaflow.vo.pipeline import default_vo_options, run_vo


def bench_vo(duration_s: float = 2.0, repeats: int = 3, workdir: str | None = None, log=print,
             progress=None) -> dict:
    out = {"environment": environment_line()}
    pinned = hasattr(os, "sched_setaffinity")
    if pinned:
        before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(before)})
    try:
        return _bench(out, duration_s, repeats, workdir, log, progress,
                      f"pinned to CPU {min(before)}" if pinned else "not pinned (no sched_setaffinity)")
    finally:
        if pinned:
            os.sched_setaffinity(0, before)


def _bench(out, duration_s, repeats, workdir, log, progress, cpu_note) -> dict:
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        seq_dir = Path(d) / "seq"
        run_simulation(seq_dir, scene="checkerboard", motion="6dof", duration_s=duration_s, seed=0)
        n = open_sequence(seq_dir).events.count()
        rate = n / duration_s
        for k, use_imu in enumerate((False, True)):
            if progress is not None:
                progress(k, 2, "visual-inertial" if use_imu else "visual")
            cfg = default_vo_options()
            import dataclasses
            cfg["vo"] = dataclasses.replace(cfg["vo"], use_imu=use_imu)
            run_vo(open_sequence(seq_dir), cfg)  # warm-up: compile kernels
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                res = run_vo(open_sequence(seq_dir), cfg)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            key = "vo_imu" if use_imu else "vo"
            out[key] = {"median_s": med, "real_time_factor": duration_s / med}
            log(f"{'visual-inertial' if use_imu else 'visual'} VO on {duration_s} s of simulated "
                f"6-DoF checkerboard ({n:,} events, {rate / 1e6:.2f} M events/s, ECD text): median "
                f"of {repeats} {med:.2f} s = {duration_s / med:.2f}x real time "
                f"({len(res.windows)} windows, IMU: {res.imu_status.split(':')[0]}; {cpu_note})")
    return out
