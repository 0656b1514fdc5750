"""Benchmarks of event-file reading: text parse and AEDAT 2.0 decode rates, resident memory while
streaming."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pcaflow.datasets.formats.ecd import format_events_txt, open_events
from pcaflow.datasets.events import EventArray


def environment_line() -> str:
    """CPU, core count, Python and numba versions, date: one line for benchmark records."""
    import numba
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{time.strftime('%Y-%m-%d')}, {cpu}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}")


def synthetic_events(n: int, width=240, height=180, seed=0, t0_us=1_468_940_000_000_000) -> EventArray:
    """Random events with realistic line lengths (absolute ECD-like timestamps)."""
    rng = np.random.default_rng(seed)
    t = t0_us + np.cumsum(rng.integers(0, 3, n))
    return EventArray.from_arrays(t, rng.integers(0, width, n), rng.integers(0, height, n),
                                  rng.integers(0, 2, n), width, height)


def write_synthetic_txt(path: Path, size_mb: float, seed=0) -> int:
    """Write about ``size_mb`` MB of events.txt; returns the number of events."""
    per_chunk = 1_000_000
    n = 0
    with open(path, "wb") as f:
        k = 0
        while f.tell() < size_mb * 1e6:
            ev = synthetic_events(per_chunk, seed=seed + k, t0_us=1_468_940_000_000_000 + 3 * n)
            f.write(format_events_txt(ev))
            n += per_chunk
            k += 1
    return n


def _stream(path: str) -> int:
    return sum(len(c) for c in open_events(path).chunks())


def write_synthetic_aedat2(path: Path, n_events: int, seed=0) -> int:
    """Write a DAVIS240C AEDAT 2.0 file: ``n_events`` DVS events with one 7-word IMU sample
    every 50 events (as in real recordings, ~2 kHz at 100 k events/s); returns the events."""
    from pcaflow.datasets.formats.aedat2 import MAGIC
    rng = np.random.default_rng(seed)
    per = 1_000_000
    with open(path, "wb") as f:
        f.write(MAGIC + b"\r\n# AEChip: eu.seebetter.ini.chips.davis.DAVIS240C\r\n")
        t0 = 1_000_000
        for start in range(0, n_events, per):
            k = min(per, n_events - start)
            addr = (rng.integers(0, 180, k) << 22) | (rng.integers(0, 240, k) << 12) | \
                (rng.integers(0, 2, k) << 11)
            ts = t0 + np.cumsum(rng.integers(0, 3, k))
            t0 = int(ts[-1])
            rec = np.empty((k + 7 * (k // 50), 2), ">u4")
            body = np.ones(len(rec), bool)
            imu_rows = (np.arange(k // 50) * 57)[:, None] + np.arange(50, 57)
            body[imu_rows.ravel()] = False
            rec[body, 0], rec[body, 1] = addr, ts
            rec[~body, 0] = (0x80000C00 | (np.arange(7) << 28))[None, :].repeat(k // 50, 0).ravel()
            rec[~body, 1] = ts[49::50][:k // 50].repeat(7)
            f.write(rec.tobytes())
    return n_events


def _stream_aedat2(path: str) -> int:
    from pcaflow.datasets.formats.aedat2 import open_events as open_aedat2
    return sum(len(c) for c in open_aedat2(path).chunks())


def bench_aedat2_decode(n_events: int = 20_000_000, repeats: int = 5, workdir: str | None = None,
                        log=print) -> dict:
    """Decode rate of jAER AEDAT 2.0 (DVS events and IMU words, full checks), median of
    ``repeats`` after a warm-up."""
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        path = Path(d) / "bench.aedat"
        n = write_synthetic_aedat2(path, n_events)
        _stream_aedat2(str(path))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            got = _stream_aedat2(str(path))
            times.append(time.perf_counter() - t0)
            assert got == n
        med = statistics.median(times)
        mb = path.stat().st_size / 1e6
    log(f"AEDAT 2.0 decode: {n:,} DVS events + IMU words ({mb:.0f} MB), median of {repeats}: "
        f"{med:.3f} s = {n / med / 1e6:.2f} M events/s ({mb / med:.0f} MB/s)")
    return {"aedat2_events": n, "aedat2_median_s": med, "aedat2_mev_s": n / med / 1e6}


def bench_text_parse(size_mb: float = 200, repeats: int = 5, rss_size_mb: float = 1024,
                     workdir: str | None = None, log=print, aedat2_events: int = 20_000_000) -> dict:
    """Parse rate of ECD ``events.txt`` (median of ``repeats``), the AEDAT 2.0 decode rate
    (:func:`bench_aedat2_decode`, 0 skips it), and peak RSS streaming a ``rss_size_mb`` file in
    a fresh process (0 skips the memory run)."""
    out = {"environment": environment_line()}
    if aedat2_events:
        out.update(bench_aedat2_decode(aedat2_events, repeats, workdir, log))
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        path = Path(d) / "events.txt"
        n = write_synthetic_txt(path, size_mb)
        _stream(str(path))  # warm-up: compile, page cache
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            got = _stream(str(path))
            times.append(time.perf_counter() - t0)
            assert got == n
        med = statistics.median(times)
        out.update(text_events=n, text_mb=path.stat().st_size / 1e6, text_median_s=med,
                   text_mev_s=n / med / 1e6, text_mb_s=path.stat().st_size / 1e6 / med)
        log(f"ECD text parse: {n:,} events ({out['text_mb']:.0f} MB), median of {repeats}: "
            f"{med:.3f} s = {out['text_mev_s']:.2f} M events/s ({out['text_mb_s']:.0f} MB/s)")
        path.unlink()
        if rss_size_mb:
            big = Path(d) / "big.txt"
            nb = write_synthetic_txt(big, rss_size_mb, seed=100)
            code = ("import resource,sys;from pcaflow.apps.bench_io import _stream;"
                    "n=_stream(sys.argv[1]);"
                    "print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
            res = subprocess.run([sys.executable, "-c", code, str(big)], capture_output=True,
                                 text=True, check=True)
            got, rss_kb = map(int, res.stdout.split())
            assert got == nb
            out.update(rss_file_mb=big.stat().st_size / 1e6, rss_events=nb, rss_peak_mb=rss_kb / 1024)
            log(f"streaming a {out['rss_file_mb']:.0f} MB events.txt ({nb:,} events): peak RSS "
                f"{out['rss_peak_mb']:.0f} MB")
    return out
