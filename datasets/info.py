"""Summary statistics of a sequence, computed in one streaming pass (``pcaflow info``)."""

from __future__ import annotations

import numpy as np

from pcaflow.datasets.sequence import Sequence

#: Bin width of the peak event rate, microseconds.
PEAK_BIN_US = 10_000
#: Cells the peak-rate bins are made of, microseconds.
_CELL_US = 1_000


def _peak_rate(cells: np.ndarray, duration_us: int) -> tuple[float | None, float | None]:
    """(peak rate ev/s, bin width s) of per-``_CELL_US`` counts over ``duration_us``; see
    :func:`sequence_info`. None, None when the duration is zero."""
    if duration_us <= 0 or not cells.size:
        return None, None
    k = -(-duration_us // PEAK_BIN_US)
    edges = np.round(np.arange(k + 1) * (cells.size / k)).astype(np.int64)
    edges[-1] = cells.size
    csum = np.concatenate([[0], np.cumsum(cells)])
    counts = csum[edges[1:]] - csum[edges[:-1]]
    widths = np.diff(edges) * _CELL_US
    widths[-1] = duration_us - edges[-2] * _CELL_US      # the last ends at the last event
    ok = widths > 0
    return float((counts[ok] / widths[ok]).max() * 1e6), float(duration_us / k / 1e6)


#: Where the sensor size comes from, for readers whose metadata does not say (by module).
_SENSOR_SOURCE_BY_READER = {
    "pcaflow.datasets.formats.ecd": "default 240x180 (ECD text stores no size)",
    "pcaflow.datasets.formats.aedat4": "stream header (sizeX x sizeY)",
    "pcaflow.datasets.formats.hdf5": "file attributes width/height, else the DSEC default 640x480",
    "pcaflow.datasets.formats.rosbag": "first event message (width, height)",
    "pcaflow.datasets.formats.matlab": "default 128x128 (DVS128; .mat stores no size)",
}

#: Keys of ``Sequence.extra`` summarized by a count instead of printed.
_COUNTED_EXTRAS = {"frames_t_us": "frames", "triggers": "triggers"}


def sensor_source(seq: Sequence, size_from_option: bool = False) -> str:
    """Where the sensor size of ``seq`` came from: the option, a header field, a table, a default."""
    if size_from_option:
        return "option (--sensor)"
    meta = seq.events.metadata()
    if "sensor_source" in meta:
        return str(meta["sensor_source"])
    return _SENSOR_SOURCE_BY_READER.get(type(seq.events).__module__, "reader default")


def sequence_info(seq: Sequence, progress=None, size_from_option: bool = False) -> dict:
    """Sensor size and its source, event count, duration, mean and peak rate, polarity balance,
    largest coordinates, what else the sequence carries (calibration, IMU, frames, triggers,
    poses), counted repairs and skipped records, and the reader's metadata.

    The peak rate is the largest rate over ``k = ceil(duration / PEAK_BIN_US)`` bins of equal
    width (``peak_window_s``, at most ``PEAK_BIN_US``, in whole milliseconds but the last) that
    tile the recording from its first event to its last: their counts sum to the event count
    and their widths to the duration, so the largest rate is never below the mean (a recording
    shorter than one bin is one bin: peak = mean). Counted in 1 ms cells, streaming. ``progress`` is called with the events read so far.
    ``size_from_option``: the caller gave the sensor size (``--sensor``).
    """
    src = seq.events
    n = 0
    n_pos = 0
    max_x = max_y = -1
    t_first = t_last = None
    counts = np.zeros(0, np.int64)
    for chunk in src.chunks():
        if not len(chunk):
            continue
        if t_first is None:
            t_first = int(chunk.t[0])
        t_last = int(chunk.t[-1])
        n += len(chunk)
        n_pos += int(np.count_nonzero(chunk.p > 0))
        max_x = max(max_x, int(chunk.x.max()))
        max_y = max(max_y, int(chunk.y.max()))
        bins = (chunk.t - t_first) // _CELL_US
        c = np.bincount(bins - bins[0])
        lo = int(bins[0])
        if counts.size < lo + c.size:
            counts = np.concatenate([counts, np.zeros(lo + c.size - counts.size, np.int64)])
        counts[lo:lo + c.size] += c
        if progress is not None:
            progress(n)
    duration_us = (t_last - t_first) if n else 0
    peak, window_s = _peak_rate(counts, duration_us)
    info = {
        "path": seq.path,
        "sensor": f"{src.width}x{src.height}",
        "sensor_source": sensor_source(seq, size_from_option),
        "events": n,
        "t_first_us": t_first,
        "t_last_us": t_last,
        "duration_s": duration_us / 1e6,
        "mean_rate_ev_s": (n / (duration_us / 1e6)) if duration_us > 0 else None,
        "peak_rate_ev_s": peak,
        "peak_window_s": window_s,
        "positive_fraction": (n_pos / n) if n else None,
        "max_x": max_x if n else None,
        "max_y": max_y if n else None,
        "calibration": seq.camera is not None,
        "imu_samples": len(seq.imu) if seq.imu is not None else 0,
        "groundtruth_poses": len(seq.groundtruth) if seq.groundtruth is not None else 0,
        "frames": 0,
        "triggers": 0,
        "repairs": dict(src.repairs),
        "skipped": dict(src.skipped),
    }
    info.update({f"meta_{k}": v for k, v in src.metadata().items()})
    for k, v in seq.extra.items():
        if k in _COUNTED_EXTRAS:
            info[_COUNTED_EXTRAS[k]] = int(len(v))
        elif k == "metadata":
            continue                       # the reader's metadata, already in meta_*
        elif isinstance(v, np.ndarray):
            info[k] = f"{len(v)} values"
        else:
            info[k] = v
    return info
