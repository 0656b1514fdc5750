"""``pcaflow bench flow``: µs per event of every flow method, and memory on a long stream.

All methods run in one process on the same simulated sequence (checkerboard, translation),
each ``repeats`` times after a warm-up; medians and ratios to PCA are reported. The memory run
streams a long file (the simulated sequence tiled in time, written as HDF5) through
``pcaflow flow`` in a fresh process and reads its peak resident set; after it,
:func:`bench_flow_output` times ``pcaflow flow`` writing ``.npz`` against ``.h5`` and gives
their bytes per event, :func:`bench_flow_end_to_end` gives ``pcaflow flow``'s events per
second from text and from HDF5, pinned to one core, on that sequence and on it tiled ten times
(a large file), and :func:`bench_flow_hd` the same on a 1280x720 sensor from HDF5 and from
Prophesee RAW EVT 3.0 (simulated, and the real sample of ``../shared/data`` when present).
:func:`profile_cli` says where the time of one command goes.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pcaflow.apps.bench_io import environment_line
from pcaflow.datasets.events import EventArray, EventSource
from pcaflow.datasets.sim.simulator import SimulatorOptions, simulate
from pcaflow.flow.experiments import ALL_METHODS, run_method


class _TiledSource(EventSource):
    """``events`` repeated ``n`` times, each copy shifted to start after the previous one."""

    def __init__(self, events: EventArray, n: int):
        super().__init__("<tiled simulation>", events.width, events.height)
        self.events, self.n = events, n
        self.period = int(events.t[-1] - events.t[0]) + 1

    def _raw_chunks(self):
        for k in range(self.n):
            yield EventArray(self.events.t + k * self.period, self.events.x, self.events.y,
                             self.events.p, self.events.width, self.events.height)


def bench_flow(duration_s: float = 1.0, repeats: int = 5, methods=ALL_METHODS,
               memory_events: int = 50_000_000, workdir: str | None = None, log=print,
               progress=None, output_repeats: int = 3) -> dict:
    """Every flow method's µs per event (medians of ``repeats``), then, when
    ``memory_events`` > 0, the memory run, :func:`bench_flow_output`,
    :func:`bench_flow_end_to_end` and :func:`bench_flow_hd` (``output_repeats`` runs of each;
    0 skips them)."""
    import numba

    out = {"environment": environment_line()}
    sim = simulate(SimulatorOptions(scene="checkerboard", motion="translation",
                                    duration_s=duration_s, seed=0))
    ev = sim.events
    log(f"sequence: simulated checkerboard, translation, {duration_s} s, {len(ev):,} events, "
        f"{ev.width}x{ev.height}; {repeats} runs per method after a warm-up; one thread "
        f"(numba {numba.__version__}, threading layer unused)")
    times = {}
    n_steps = len(methods) + bool(memory_events) + 3 * bool(memory_events and output_repeats)
    for k, m in enumerate(methods):
        if progress is not None:
            progress(k, n_steps, m)
        run = run_method(ev, m, repeats=repeats)
        times[m] = run.us_per_event
        spread = f"{min(run.us_per_event_runs):.3f}-{max(run.us_per_event_runs):.3f}"
        log(f"{m:13s} median {run.us_per_event:.3f} us/event (runs {spread}), "
            f"{1.0 / run.us_per_event:.2f} M events/s, coverage {run.result.valid.mean():.3f}")
    out["us_per_event"] = times
    if "pca" in times:
        ratios = ", ".join(f"{m} {times[m] / times['pca']:.2f}x" for m in methods if m != "pca")
        log(f"time relative to pca (same run): {ratios}")
    if memory_events:
        if progress is not None:
            progress(len(methods), n_steps, f"memory, {memory_events:,} events")
        out.update(_memory_run(ev, memory_events, workdir, log))
        if output_repeats:
            if progress is not None:
                progress(len(methods) + 1, n_steps, "output .npz vs .h5")
            out.update({k: v for k, v in bench_flow_output(output_repeats, workdir=workdir,
                                                           log=log).items()
                        if k != "environment"})
            if progress is not None:
                progress(len(methods) + 2, n_steps, "end to end, text and HDF5")
            out.update({k: v for k, v in bench_flow_end_to_end(output_repeats, workdir=workdir,
                                                               log=log).items()
                        if k != "environment"})
            if progress is not None:
                progress(len(methods) + 3, n_steps, "end to end, 1280x720")
            from pcaflow.apps.cmd_real_eval import DEFAULT_DATA
            out.update({k: v for k, v in bench_flow_hd(
                output_repeats, workdir=workdir, log=log,
                sample=DEFAULT_DATA / "prophesee" / "evt3_sample.raw").items()
                if k != "environment"})
    return out


def _memory_run(ev: EventArray, n_events: int, workdir, log) -> dict:
    from pcaflow.datasets.formats.hdf5 import write_h5

    reps = max(1, int(np.ceil(n_events / len(ev))))
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        path = Path(d) / "long.h5"
        write_h5(path, _TiledSource(ev, reps), compression=None)
        total = reps * len(ev)
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "pcaflow.apps.cli", "flow", str(path), "--method", "pca",
               "--out", str(Path(d) / "flow.npz")]
        res = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise RuntimeError(f"memory run failed: {res.stderr[-2000:]}")
        rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    log(f"memory: `pcaflow flow --method pca` on {total:,} events (HDF5, the sequence tiled "
        f"{reps}x): peak RSS {rss_mb:.0f} MB, {wall:.0f} s wall ({total / wall / 1e6:.2f} M events/s "
        f"end to end, reading and writing the .npz included)")
    return {"memory_events": total, "memory_peak_rss_mb": rss_mb, "memory_wall_s": wall}


def _cli(*args) -> float:
    """Wall time (s) of ``pcaflow ARGS`` in a fresh process."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"pcaflow {' '.join(map(str, args))} failed: {res.stderr[-2000:]}")
    return wall


def bench_flow_output(repeats: int = 3, duration_s: float = 2.0, workdir: str | None = None,
                      log=print) -> dict:
    """``pcaflow flow --method pca`` end to end writing ``.npz`` vs ``.h5`` (the table "Flow
    output" of docs/benchmarks.md): median wall times
    (fresh processes, alternating formats, ``repeats`` each), bytes per event, and the median
    whole read back (:func:`read_flow_file`), on the simulated 6-DoF checkerboard of
    ``duration_s`` seconds (ECD text with a calibration: all 13 columns)."""
    import statistics

    from pcaflow.datasets.formats.flow_file import read_flow_file

    out = {"environment": environment_line()}
    suffixes = (".npz", ".h5")
    walls: dict[str, list[float]] = {s: [] for s in suffixes}
    reads: dict[str, list[float]] = {s: [] for s in suffixes}
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        seq = Path(d) / "sim"
        _cli("simulate", seq, "--motion", "6dof", "--duration", str(duration_s), "--seed", "0")
        for _ in range(repeats):
            for s in suffixes:
                walls[s].append(_cli("flow", seq, "--method", "pca", "--out", Path(d) / f"f{s}"))
        for _ in range(repeats):
            for s in suffixes:
                t0 = time.perf_counter()
                n = len(read_flow_file(Path(d) / f"f{s}")["t_us"])
                reads[s].append(time.perf_counter() - t0)
        size = {s: (Path(d) / f"f{s}").stat().st_size for s in suffixes}
    med = {s: statistics.median(v) for s, v in walls.items()}
    rmed = {s: statistics.median(v) for s, v in reads.items()}
    for s in suffixes:
        log(f"output {s}: `pcaflow flow --method pca` on the simulated 6-DoF checkerboard "
            f"({duration_s} s, {n:,} events, ECD text): median of {repeats} {med[s]:.2f} s wall "
            f"(runs {', '.join(f'{w:.2f}' for w in walls[s])}), {size[s] / n:.1f} bytes/event "
            f"({size[s] / 1e6:.0f} MB), whole read back {rmed[s]:.2f} s")
    log(f"output .h5 / .npz (same run): wall {med['.h5'] / med['.npz']:.2f}x, size "
        f"{size['.h5'] / size['.npz']:.2f}x, read back {rmed['.h5'] / rmed['.npz']:.2f}x")
    out.update(output_events=n, output_wall_s=med, output_read_s=rmed,
               output_bytes_per_event={s: size[s] / n for s in suffixes})
    return out


def _pinned_cli(args, cpu: int) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, from the child's rusage) of ``pcaflow ARGS`` in a
    fresh process pinned to ``cpu``. CPU time is the steadier number on a shared machine: it
    leaves out the waits for a core another job holds."""
    return _pinned_run(args, cpu)[:2]


def _pinned_run(args, cpu: int, script: Path | None = None) -> tuple[float, float, float]:
    """:func:`_pinned_cli` and the child's own peak resident set, MB (its rusage, from
    ``os.wait4``: not the largest of all children so far); ``python SCRIPT ARGS`` instead when
    ``script`` is given."""
    program = [str(script)] if script is not None else ["-m", "pcaflow.apps.cli"]
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, *program, *map(str, args)],
                                stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=lambda: os.sched_setaffinity(0, {cpu}))
        _, status, use = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(program)} {' '.join(map(str, args))} failed: "
                               f"{err.read().decode(errors='replace')[-2000:]}")
    return wall, use.ru_utime + use.ru_stime, use.ru_maxrss / 1024


def estimator_state_mb(method: str, width: int, height: int) -> float:
    """MB of the numpy arrays a flow estimator keeps for a ``width`` x ``height`` sensor (its
    filters' and its own streaming state: what grows with the sensor)."""
    from pcaflow.flow.estimator import make_estimator

    def arrays(obj, depth=0):
        total = 0
        for v in vars(obj).values():
            items = v if isinstance(v, tuple) else (v,)
            for a in items:
                if isinstance(a, np.ndarray):
                    total += a.nbytes
                elif depth < 2 and hasattr(a, "__dict__") and not isinstance(a, type):
                    total += arrays(a, depth + 1)
        return total

    return arrays(make_estimator(method, width, height)) / 1e6


def bench_flow_hd(repeats: int = 3, duration_s: float = 0.1, tiles: int = 5,
                  workdir: str | None = None, log=print, sample: Path | None = None,
                  large_tiles: int = 25) -> dict:
    """``pcaflow flow --method pca --out F.h5`` on a 1280x720 sensor, each run a fresh process
    pinned to one core (the last): the simulated IMX636 preset (6-DoF checkerboard,
    ``duration_s`` seconds, the sequence tiled ``tiles`` times in time) from HDF5 and from a
    Prophesee RAW EVT 3.0 file (:func:`~pcaflow.datasets.formats.prophesee.write_evt3`), the
    same as EVT 3.0 tiled ``large_tiles`` times when that is more (a long recording, where the
    fixed cost of a process no longer counts), and,
    when ``sample`` exists, that real EVT 3.0 recording; medians of ``repeats`` of wall and
    CPU time in M events/s, the runs' peak resident set, and the estimator's state for the
    sensor. The issue's target: >= 5 M events/s end to end, state < 300 MB."""
    import statistics

    from pcaflow.datasets.formats.hdf5 import write_h5
    from pcaflow.datasets.formats.prophesee import write_evt3
    from pcaflow.datasets.registry import open_sequence

    out = {"environment": environment_line()}
    cpu = max(os.sched_getaffinity(0))
    state = estimator_state_mb("pca", 1280, 720)
    log(f"HD: the pca estimator's state for 1280x720: {state:.0f} MB")
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        d = Path(d)
        seq = d / "sim"
        _cli("simulate", seq, "--preset", "imx636", "--motion", "6dof", "--duration",
             str(duration_s), "--seed", "0")
        events = open_sequence(seq).events.read()
        n = tiles * len(events)
        write_h5(d / "hd.h5", _TiledSource(events, tiles))
        write_evt3(d / "hd.raw", _TiledSource(events, tiles))
        label = f"simulated imx636 6-DoF {duration_s} s tiled {tiles}x"
        cases = [(f"HDF5, {label}", d / "hd.h5", n), (f"EVT 3.0 RAW, {label}", d / "hd.raw", n)]
        if large_tiles > tiles:
            write_evt3(d / "hd_long.raw", _TiledSource(events, large_tiles))
            cases.append((f"EVT 3.0 RAW, simulated imx636 6-DoF {duration_s} s tiled "
                          f"{large_tiles}x", d / "hd_long.raw", large_tiles * len(events)))
        if sample is not None and Path(sample).is_file():
            from pcaflow.datasets.formats.prophesee import open_events
            cases.append((f"EVT 3.0 RAW, real {Path(sample).name}", Path(sample),
                          len(open_events(sample).read())))
        elif sample is not None:
            log(f"HD: {sample} is absent: the real EVT 3.0 sample is not measured")
        runs: dict[int, list[tuple[float, float, float]]] = {k: [] for k in range(len(cases))}
        for _ in range(repeats):
            for k, (_, src, _) in enumerate(cases):
                runs[k].append(_pinned_run(["flow", src, "--method", "pca", "--out",
                                            d / f"hd{k}.h5", "-q"], cpu))
    results = []
    for k, (label, _, count) in enumerate(cases):
        wall = statistics.median(r[0] for r in runs[k])
        cpu_s = statistics.median(r[1] for r in runs[k])
        rss = max(r[2] for r in runs[k])
        results.append({"input": label, "events": count, "wall_s": wall, "cpu_s": cpu_s,
                        "peak_rss_mb": rss})
        log(f"HD: `pcaflow flow --method pca` {label} ({count:,} events) -> .h5, pinned to CPU "
            f"{cpu}, median of {repeats}: wall {wall:.2f} s (runs "
            f"{', '.join(f'{r[0]:.2f}' for r in runs[k])}) = {count / wall / 1e6:.2f} M events/s; "
            f"CPU {cpu_s:.2f} s = {count / cpu_s / 1e6:.2f} M events/s; peak RSS {rss:.0f} MB")
    out["hd"] = results
    out["hd_state_mb"] = state
    return out


#: The control of :func:`bench_flow_end_to_end`: the same work as ``pcaflow flow SEQ --method
#: pca --out OUT.npz`` (read the events, filters and PCA flow with the defaults, the
#: normalized flow through the calibration, every column of the flow file) as a plain script
#: would do it, all events in memory at once and one ``np.savez``, without the command's
#: streaming, checks and atomic writer.
PLAIN_SCRIPT = """\
import sys
import numpy as np
from pcaflow.datasets import open_sequence
from pcaflow.flow.estimator import make_estimator, with_normalized_flow

seq = open_sequence(sys.argv[1])
ev = seq.events.read()
f = with_normalized_flow(make_estimator("pca", ev.width, ev.height).process(ev), ev, seq.camera)
np.savez(sys.argv[2], t_us=ev.t, x=ev.x, y=ev.y, p=ev.p, vx=f.vx, vy=f.vy,
         lifetime_s=f.lifetime_s, valid=f.valid, reason=f.reason, vx_n=f.vx_n, vy_n=f.vy_n,
         t_ref_us=f.t_ref_us, planarity=f.planarity, width=ev.width, height=ev.height,
         method="pca")
"""


def bench_flow_end_to_end(repeats: int = 3, duration_s: float = 2.0,
                          workdir: str | None = None, log=print, large_tiles: int = 10) -> dict:
    """``pcaflow flow --method pca`` end to end, each run a fresh process pinned to one core
    (the last): from ECD text (with its calibration: 13 columns) and from HDF5 events (no
    calibration: 11 columns; gzip as ``pcaflow convert`` writes them, and, on the large file,
    Blosc/zstd as DSEC does), to ``.npz`` and ``.h5``, on the simulated 6-DoF checkerboard of
    ``duration_s`` seconds and, when ``large_tiles`` > 1, on that sequence tiled
    ``large_tiles`` times in time (a large file, where the fixed cost of a process is a small
    share); medians of ``repeats`` of wall and CPU time, in M events/s. A 1,000-event prefix
    of the same text gives the fixed cost of a run (start-up, numba's first calls). The
    :data:`PLAIN_SCRIPT` on both ECD texts is the control of the issue's "no slower than a
    plain script doing the same work". The issue's targets: >= 3 M events/s from text, >= 5 M
    from HDF5."""
    import statistics

    out = {"environment": environment_line()}
    cpu = max(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        d = Path(d)
        seq = d / "sim"
        _cli("simulate", seq, "--motion", "6dof", "--duration", str(duration_s), "--seed", "0")
        _cli("convert", seq, d / "sim.h5")
        tiny = d / "tiny"
        tiny.mkdir()
        with open(seq / "events.txt") as f, open(tiny / "events.txt", "w") as g:
            g.writelines(line for _, line in zip(range(1000), f))
        (tiny / "calib.txt").write_text((seq / "calib.txt").read_text())
        with open(seq / "events.txt", "rb") as f:
            n = sum(1 for _ in f)
        cases = [("ECD text", seq, ".npz", n), ("ECD text", seq, ".h5", n),
                 ("HDF5 events", d / "sim.h5", ".npz", n), ("HDF5 events", d / "sim.h5", ".h5", n)]
        if large_tiles > 1:
            from pcaflow.datasets.formats.ecd import write_events_txt
            from pcaflow.datasets.formats.hdf5 import write_h5
            from pcaflow.datasets.registry import open_sequence
            events = open_sequence(seq).events.read()
            tiled = d / "tiled"
            tiled.mkdir()
            write_events_txt(tiled / "events.txt", _TiledSource(events, large_tiles))
            (tiled / "calib.txt").write_text((seq / "calib.txt").read_text())
            write_h5(d / "tiled.h5", _TiledSource(events, large_tiles))
            # DSEC's compression, where `pcaflow convert` writes gzip by default
            write_h5(d / "tiled_blosc.h5", _TiledSource(events, large_tiles),
                     compression="blosc-zstd")
            label = f"tiled {large_tiles}x"
            m = large_tiles * n
            cases += [(f"ECD text, {label}", tiled, ".npz", m),
                      (f"ECD text, {label}", tiled, ".h5", m),
                      (f"HDF5 events, {label}", d / "tiled.h5", ".npz", m),
                      (f"HDF5 events, {label}", d / "tiled.h5", ".h5", m),
                      (f"HDF5 events (Blosc/zstd), {label}", d / "tiled_blosc.h5", ".h5", m)]
        cases.append(("ECD text, first 1,000 events", tiny, ".npz", 1000))
        script = d / "plain_flow.py"
        script.write_text(PLAIN_SCRIPT)
        plain = [k for k, c in enumerate(cases) if c[0].startswith("ECD text") and c[2] == ".npz"
                 and c[3] > 1000]
        cases += [(f"{cases[k][0]}, plain script", cases[k][1], ".npz", cases[k][3])
                  for k in plain]
        runs: dict[int, list[tuple[float, float]]] = {k: [] for k in range(len(cases))}
        for _ in range(repeats):
            for k, (label, src, suffix, _) in enumerate(cases):
                if label.endswith("plain script"):
                    runs[k].append(_pinned_run([src, d / f"out{k}{suffix}"], cpu, script)[:2])
                else:
                    runs[k].append(_pinned_cli(["flow", src, "--method", "pca", "--out",
                                                d / f"out{k}{suffix}", "-q"], cpu))
    results = []
    for k, (label, _, suffix, count) in enumerate(cases):
        wall = statistics.median(w for w, _ in runs[k])
        cpu_s = statistics.median(c for _, c in runs[k])
        results.append({"input": label, "output": suffix, "events": count, "wall_s": wall,
                        "cpu_s": cpu_s})
        what = ("the plain script (PLAIN_SCRIPT)" if label.endswith("plain script")
                else "`pcaflow flow --method pca`")
        log(f"end to end: {what} {label} ({count:,} events) -> {suffix}, "
            f"pinned to CPU {cpu}, median of {repeats}: wall {wall:.2f} s "
            f"(runs {', '.join(f'{w:.2f}' for w, _ in runs[k])}) = {count / wall / 1e6:.2f} M "
            f"events/s; CPU {cpu_s:.2f} s = {count / cpu_s / 1e6:.2f} M events/s")
    by_label = {(r["input"], r["output"]): r for r in results}
    for r in results:
        if r["input"].endswith(", plain script"):
            source = r["input"].removesuffix(", plain script")
            ratios = ", ".join(f"-> {suffix} {by_label[(source, suffix)]['wall_s'] / r['wall_s']:.2f}x"
                               for suffix in (".npz", ".h5") if (source, suffix) in by_label)
            log(f"end to end: `pcaflow flow` against the plain script, {source}, wall (same "
                f"run): {ratios}")
    fixed = by_label[("ECD text, first 1,000 events", ".npz")]["cpu_s"]
    beyond = results[0]["cpu_s"] - fixed
    if beyond > 0:
        log(f"end to end: fixed cost of a run (1,000 events) {fixed:.2f} s CPU; beyond it, text "
            f"-> .npz runs at {(results[0]['events'] - 1000) / beyond / 1e6:.2f} M events/s CPU")
    out["end_to_end"] = results
    return out


#: Parts of ``pcaflow flow`` / ``pcaflow vo`` for :func:`profile_cli`: label -> the functions
#: (path suffix, name) whose cumulative times add up to it.
_PARTS = {
    "open sequence": [("datasets/registry.py", "open_sequence")],
    "read + parse events": [("datasets/events.py", "_checked_chunks")],
    "filter + flow kernel": [("flow/estimator.py", "_process")],
    "normalized flow": [("flow/estimator.py", "with_normalized_flow")],
    "run_flow (all of flow)": [("flow/run.py", "run_flow")],
    "writing the flow file": [("datasets/formats/flow_file.py", "append"),
                              ("datasets/formats/flow_file.py", "close"),
                              ("datasets/formats/flow_file_h5.py", "append"),
                              ("datasets/formats/flow_file_h5.py", "close")],
    "VO front-end": [("vo/frontend.py", "add"), ("vo/frontend.py", "finish")],
    "ego-motion solves": [("vo/egomotion.py", "estimate_window")],
    "pose-graph fusion": [("vo/fusion.py", "fuse_relative_poses")],
    "visual-inertial fusion": [("vo/imu_fusion.py", "fuse_with_imu")],
}


def profile_cli(args: list[str], log=print) -> dict:
    """Run ``pcaflow ARGS`` (e.g. ``["flow", SEQ, "--out", "f.npz"]``) in a fresh process
    under cProfile (``python -m cProfile -m pcaflow.apps.cli``, so every import counts) and
    report where its time goes: start-up (imports, argument parser), numba's first kernel
    calls (set-up and cached-code loads, taken out of the part that made them), and the
    cumulative seconds of each part of :data:`_PARTS`. cProfile inflates Python-heavy parts
    (imports, numba's set-up) more than the kernels."""
    import pstats

    with tempfile.TemporaryDirectory() as d:
        prof_path = Path(d) / "cli.prof"
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(prof_path), "-m",
                              "pcaflow.apps.cli", *map(str, args)], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise RuntimeError(f"pcaflow {' '.join(map(str, args))} failed: {res.stderr[-2000:]}")
        stats = pstats.Stats(str(prof_path)).stats  # (file, line, name) -> (cc, nc, tt, ct, callers)

    def cum(parts):
        return sum(v[3] for k, v in stats.items() for end, name in parts
                   if k[0].endswith(end) and k[2] == name)

    jit = [k for k in stats if k[0].endswith("numba/core/dispatcher.py")
           and k[2] == "_compile_for_args"]

    def jit_under(parts):
        return sum(c[3] for k in jit for caller, c in stats[k][4].items()
                   for end, name in parts if caller[0].endswith(end) and caller[2] == name)

    main = max(v[3] for v in stats.values())   # the whole module run
    run = cum([(f"apps/cmd_{args[0].replace('-', '_')}.py", "run")])
    out = {"wall_s": wall, "total_s": main, "start-up": main - run,
           "numba first calls": sum(stats[k][3] for k in jit)}
    parse_jit = jit_under([("datasets/formats/ecd.py", "_parse")])
    for label, parts in _PARTS.items():
        out[label] = cum(parts)
    out["read + parse events"] -= parse_jit
    out["filter + flow kernel"] -= jit_under(_PARTS["filter + flow kernel"])
    log(f"pcaflow {' '.join(map(str, args))}: {main:.2f} s under cProfile ({wall:.2f} s wall "
        f"with the profiler)")
    for label in ("start-up", "numba first calls", *_PARTS):
        if out[label] > 0:
            log(f"  {label:28s} {out[label]:6.2f} s  {100 * out[label] / main:5.1f} %")
    return out
