"""``pcaflow bench vo``: the whole VO pipeline against real time.

A simulated 6-DoF checkerboard sequence (about 1.2 M events/s at 240x180) is written as an ECD
directory; the ``pcaflow vo`` command is timed end to end on it, visual and visual-inertial, and
on the boxes scene (depth and occlusion) with the general scene model, in this process
(:func:`pcaflow.apps.cli.main`: read the text file, filter, flow, ego-motion, pose-graph fusion,
the keyframe images and the output files, what a user waits for beyond a process's fixed
start-up), ``repeats`` times after a warm-up run that compiles or loads the kernels, with the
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
    from pcaflow.apps.cli import main

    cases = [("vo", "visual", "checkerboard", ["--no-vo-use-imu"]),
             ("vo_imu", "visual-inertial", "checkerboard", ["--vo-use-imu"]),
             ("vo_general", "visual, general scene model", "boxes",
              ["--no-vo-use-imu", "--vo-solver", "general"])]
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        made = {}
        for k, (key, label, scene, extra) in enumerate(cases):
            if progress is not None:
                progress(k, len(cases), label)
            seq_dir = Path(d) / scene
            if scene not in made:
                run_simulation(seq_dir, scene=scene, motion="6dof", duration_s=duration_s, seed=0)
                made[scene] = open_sequence(seq_dir).events.count()
            n = made[scene]
            rate = n / duration_s
            args = ["vo", str(seq_dir), "--out", str(Path(d) / "vo.txt"), "--quiet", *extra]
            if main(args) != 0:      # warm-up: compile or load the kernels
                raise RuntimeError(f"pcaflow {' '.join(args)} failed")
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                main(args)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            out[key] = {"median_s": med, "real_time_factor": duration_s / med,
                        "runs_s": times}
            with open(Path(d) / "vo.txt.windows.csv") as f:
                windows = sum(1 for _ in f) - 1
            runs = ", ".join(f"{t:.2f}" for t in times)
            log(f"{label} `pcaflow vo` on {duration_s} s of simulated 6-DoF {scene} ({n:,} "
                f"events, {rate / 1e6:.2f} M events/s, ECD text), in process after a warm-up: "
                f"median of {repeats} {med:.2f} s (runs {runs}) = {duration_s / med:.2f}x real "
                f"time ({windows} windows; {cpu_note})")
    return out
