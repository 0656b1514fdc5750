"""HDF5 event files in the DSEC layout (``.h5``): reader and streaming writer.

Layout (DSEC, Gehrig et al. 2021, ``events.h5``)::

    events/x    uint16 (N,)   pixel column
    events/y    uint16 (N,)   pixel row
    events/t    uint32 (N,)   microseconds relative to t_offset (int64 where it does not fit)
    events/p    uint8  (N,)   polarity 0 (darker) / 1 (brighter)
    ms_to_idx   uint64 (M,)   ms_to_idx[ms] = index of the first event with t >= ms * 1000
    t_offset    int64  ()     absolute time of an event = t + t_offset (microseconds)

DSEC writes its datasets with Blosc/zstd compression, whose HDF5 filter ``hdf5plugin`` provides
(imported here, before any file is opened). The sensor size is not part of DSEC's layout: we write
it as attributes ``width`` / ``height`` of the ``events`` group; when reading, explicit
``width`` / ``height`` arguments win, then those attributes, then DSEC's 640x480.

The reader streams by slices of the four datasets (bounded memory). It also accepts signed
polarities -1/+1 and int64 ``t``; ``t_offset`` and ``ms_to_idx`` are optional when reading.
Every ``t + t_offset`` must lie in 0 .. 2**63-1 us (computed in Python integers, so an
overflowing offset is an error, never a wrapped time). Corrupt metadata (bad object headers,
symbol tables or attributes, soft-link loops) is an EventFileError naming the HDF5 object.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import h5py
import hdf5plugin  # noqa: F401  (registers the Blosc / zstd filters DSEC files need)
import numpy as np

from pcaflow.atomic import atomic_path
from pcaflow.datasets.events import DEFAULT_CHUNK_EVENTS, ArraySource, EventArray, EventSource
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError, PcaflowError, relayed

#: Sensor size of DSEC's Prophesee Gen3.1 cameras, used when neither arguments nor attributes say.
DSEC_WIDTH, DSEC_HEIGHT = 640, 480

#: HDF5 chunk length (events) of the datasets we write.
H5_CHUNK_EVENTS = 1 << 16

_FIELDS = ("x", "y", "t", "p")
_UINT32_MAX = np.iinfo(np.uint32).max
INT64_MAX = np.iinfo(np.int64).max


#: Exceptions h5py raises on corrupt metadata or data (bad object headers and symbol tables,
#: soft-link loops, attributes that run off the end of their buffer, failed filters).
H5PY_ERRORS = (KeyError, RuntimeError, OSError, ValueError, TypeError, IndexError,
               AttributeError, OverflowError, MemoryError, RecursionError)


def h5_error(path: str, where: str, err: BaseException) -> EventFileError:
    """An h5py exception as an EventFileError at HDF5 object ``where`` (a dataset path)."""
    return EventFileError(path, f"corrupt or unreadable HDF5 metadata or data ({relayed(err)})",
                          position=f"HDF5 object {where}")


def _open(path: str) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except FileNotFoundError as err:
        raise EventFileError(path, "no such file") from err
    except H5PY_ERRORS as err:
        size = os.path.getsize(path) if os.path.exists(path) else None
        if size == 0:
            raise EventFileError(path, "file is empty (0 bytes)", position="byte 0") from err
        raise EventFileError(path, f"not a readable HDF5 file ({relayed(err)})",
                             position="byte 0 (HDF5 superblock)") from err


def _filter_names(ds: h5py.Dataset) -> list[str]:
    """HDF5 filter pipeline of a dataset (e.g. ``['shuffle', 'deflate']`` or ``['blosc']``)."""
    plist = ds.id.get_create_plist()
    return [plist.get_filter(i)[3].decode("ascii", "replace") for i in range(plist.get_nfilters())]


def _size_attr(path: str, attrs, name: str, default: int) -> int:
    """Attribute ``events.attrs[name]`` as a sensor dimension (an integer 1..65535)."""
    if name not in attrs:
        return default
    raw = np.asarray(attrs[name])
    if raw.size != 1 or raw.dtype.kind not in "iuf":
        raise EventFileError(path, f"attribute {name} is {raw.dtype} {raw.shape}, expected one "
                             f"integer", position=f"HDF5 attribute /events@{name}")
    value = raw.reshape(-1)[0]
    if not np.isfinite(value) or value != np.round(value) or not 1 <= value <= 65535:
        raise EventFileError(path, f"attribute {name} = {value!r} is not a sensor size "
                             f"(an integer 1..65535)", position=f"HDF5 attribute /events@{name}")
    return int(value)


class Hdf5Source(EventSource):
    """Events of a DSEC-layout HDF5 file, read ``chunk_events`` events at a time.

    Positions in errors are ``events[i]`` (index into the four datasets) or the HDF5 object
    path (``HDF5 object /events/t``) for corrupt metadata.
    """

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 chunk_events: int = DEFAULT_CHUNK_EVENTS):
        path = os.fspath(path)
        if chunk_events <= 0:
            raise ConfigError(f"chunk size must be positive, got {chunk_events}")
        with _open(path) as f:
            where = "/"
            try:
                where = "/events"
                group = f.get("events")
                if not isinstance(group, h5py.Group):
                    where = "/"
                    raise EventFileError(path, f"no 'events' group (top-level names: "
                                         f"{sorted(f)}); expected the DSEC layout events/x, y, "
                                         f"t, p", position="HDF5 object /")
                shapes = {}
                for name in _FIELDS:
                    where = f"/events/{name}"
                    ds = group.get(name)
                    if not isinstance(ds, h5py.Dataset):
                        raise EventFileError(path, f"dataset events/{name} is missing",
                                             position="HDF5 object /events")
                    if ds.ndim != 1 or ds.dtype.kind not in "iu":
                        raise EventFileError(path, f"dataset events/{name} is {ds.dtype} "
                                             f"{ds.shape}, expected a 1-D integer array",
                                             position=f"HDF5 object {where}")
                    shapes[name] = ds.shape[0]
                if len(set(shapes.values())) != 1:
                    raise EventFileError(path, f"events datasets differ in length: {shapes}",
                                         position="HDF5 object /events")
                self.n_events = shapes["t"]
                self.t_offset = 0
                where = "/t_offset"
                if "t_offset" in f:
                    raw = np.asarray(f["t_offset"][()])
                    if raw.size != 1 or raw.dtype.kind not in "iu":
                        raise EventFileError(path, f"t_offset is {raw.dtype} {raw.shape}, expected "
                                             f"an integer scalar (microseconds)",
                                             position="HDF5 object /t_offset")
                    self.t_offset = int(raw.reshape(-1)[0])
                    if self.t_offset > INT64_MAX:
                        raise EventFileError(path, f"t_offset {self.t_offset} us does not fit "
                                             f"int64", position="HDF5 object /t_offset")
                where = "/ms_to_idx"
                self.has_ms_to_idx = "ms_to_idx" in f
                where = "/events/t"
                self.dtypes = {name: str(group[name].dtype) for name in _FIELDS}
                self.filters = _filter_names(group["t"])
                where = "/events (attributes)"
                attrs = group.attrs
                if width is None:
                    width = _size_attr(path, attrs, "width", DSEC_WIDTH)
                if height is None:
                    height = _size_attr(path, attrs, "height", DSEC_HEIGHT)
            except PcaflowError:
                raise
            except H5PY_ERRORS as err:
                raise h5_error(path, where, err) from err
        super().__init__(path, width, height, sort=sort, drop_off_sensor=drop_off_sensor)
        self.chunk_events = int(chunk_events)

    def _raw_chunks(self) -> Iterator[EventArray]:
        with _open(self.path) as f:
            try:
                g = f["events"]
                datasets = {name: g[name] for name in _FIELDS}
            except H5PY_ERRORS as err:
                raise h5_error(self.path, "/events", err) from err
            for start in range(0, self.n_events, self.chunk_events):
                stop = min(start + self.chunk_events, self.n_events)
                cols = {}
                for name in _FIELDS:
                    try:
                        cols[name] = datasets[name][start:stop]
                    except H5PY_ERRORS as err:  # a corrupt compressed chunk, a cut file
                        raise EventFileError(self.path, f"cannot read dataset /events/{name} "
                                             f"({relayed(err)})",
                                             position=f"events[{start}:{stop}]") from err
                    if len(cols[name]) != stop - start:
                        raise EventFileError(self.path, f"dataset /events/{name} returned "
                                             f"{len(cols[name])} values, expected {stop - start}",
                                             position=f"events[{start}:{stop}]")
                yield self._convert(cols, start)

    def _convert(self, cols: dict[str, np.ndarray], start: int) -> EventArray:
        for name in ("x", "y"):
            a = cols[name]
            bad = (a < 0) | (a > 65535) if a.dtype != np.uint16 else None
            if bad is not None and bad.any():
                i = int(np.argmax(bad))
                raise EventFileError(self.path, f"{name}={a[i]} is not a pixel coordinate",
                                     position=self.position_of(start + i))
        p = cols["p"]
        good = (p == 0) | (p == 1) | (p == -1) if p.dtype.kind == "i" else (p <= 1)
        if not good.all():
            i = int(np.argmin(good))
            raise EventFileError(self.path, f"polarity {p[i]} is neither 0/1 nor -1/+1",
                                 position=self.position_of(start + i))
        t = cols["t"]
        if len(t):
            # in Python integers: t + t_offset must be a time in 0 .. 2**63-1 us
            i_lo, i_hi = int(np.argmin(t)), int(np.argmax(t))
            lo, hi = int(t[i_lo]) + self.t_offset, int(t[i_hi]) + self.t_offset
            if lo < 0:
                raise EventFileError(self.path, f"timestamp t + t_offset = {lo} us is negative "
                                     f"(event times must be >= 0)",
                                     position=self.position_of(start + i_lo))
            if hi > INT64_MAX:
                raise EventFileError(self.path, f"timestamp t + t_offset = {hi} us does not fit "
                                     f"int64 microseconds", position=self.position_of(start + i_hi))
        # the arrays are h5py's fresh reads: converted in place of copies where they can be
        t = t.astype(np.int64, copy=False)
        if self.t_offset:
            t = t + np.int64(self.t_offset)
        return EventArray(t, cols["x"].astype(np.uint16, copy=False),
                          cols["y"].astype(np.uint16, copy=False),
                          np.where(p > 0, np.int8(1), np.int8(-1)), self.width, self.height)

    def position_of(self, event_index: int) -> str:
        return f"events[{event_index}]"

    def metadata(self) -> dict[str, Any]:
        return {"format": "HDF5 (DSEC layout)", "events": self.n_events, "t_offset_us": self.t_offset,
                "dtypes": self.dtypes, "filters": self.filters,
                "ms_to_idx": self.has_ms_to_idx}


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False,
                chunk_events: int = DEFAULT_CHUNK_EVENTS) -> Hdf5Source:
    """Open a DSEC-layout ``.h5`` file as a streaming event source."""
    return Hdf5Source(path, width=width, height=height, sort=sort,
                      drop_off_sensor=drop_off_sensor, chunk_events=chunk_events)


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False) -> Sequence:
    """A DSEC events file holds events only: the sequence has no IMU or ground truth."""
    events = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor)
    return Sequence(path=events.path, events=events)


# -- writer ---------------------------------------------------------------------------------------

#: ``write_h5`` compressions and what a reader needs for each: gzip level 4 with byte shuffle
#: (the default: built into every HDF5, so plain h5py, MATLAB and HDFView read it), Blosc/zstd-5
#: with byte shuffle (DSEC's own; a reader needs the ``hdf5plugin`` filters, which
#: ``import hdf5plugin`` registers in h5py), or None. On 1.8 M simulated events gzip and
#: Blosc gave the same size (2.6 bytes/event, none 9.4) and write time (0.25 s); Blosc reads
#: in half gzip's time (0.06 s against 0.11 s), which is little beside any processing.
H5_COMPRESSIONS = ("gzip", "blosc-zstd", None)


def _compression_options(compression: str | None) -> dict[str, Any]:
    if compression is None:
        return {}
    if compression == "blosc-zstd":
        return dict(hdf5plugin.Blosc(cname="zstd", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE))
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    raise ConfigError(f"unknown HDF5 compression {compression!r}; use 'blosc-zstd', 'gzip' or None")


def _dataset(group: h5py.Group, name: str, dtype, options: dict[str, Any]) -> h5py.Dataset:
    return group.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                                chunks=(H5_CHUNK_EVENTS,), **options)


def _append(ds: h5py.Dataset, values: np.ndarray) -> None:
    n = ds.shape[0]
    ds.resize((n + len(values),))
    ds[n:] = values


def _widen_t(group: h5py.Group, options: dict[str, Any]) -> h5py.Dataset:
    """Replace the uint32 ``events/t`` by an int64 copy (for recordings longer than 71.6 min)."""
    old = group["t"]
    wide = _dataset(group, "t_int64", np.int64, options)
    wide.resize(old.shape)
    for start in range(0, old.shape[0], DEFAULT_CHUNK_EVENTS):
        wide[start:start + DEFAULT_CHUNK_EVENTS] = old[start:start + DEFAULT_CHUNK_EVENTS]
    del group["t"]
    group.move("t_int64", "t")
    return group["t"]


def write_h5(path: str | os.PathLike, source: EventSource | EventArray, *,
             compression: str | None = "gzip",
             chunk_events: int = DEFAULT_CHUNK_EVENTS, progress=None) -> int:
    """Write events to ``path`` in the DSEC layout, chunk by chunk; returns the event count.

    ``t_offset`` is the first event's time (0 for an empty stream), so ``events/t`` starts at 0
    and is stored as uint32 as in DSEC; if a stream runs past 2**32 - 1 us (71.6 min) after its
    first event, ``events/t`` is widened to int64 (the file stays readable by DSEC's code; the
    uint32 copy's space is not reclaimed). Absolute times ``t + t_offset`` are exactly the
    source's. ``ms_to_idx`` has ``floor(t_last_rel / 1000) + 1`` entries, ``ms_to_idx[ms]`` the
    index of the first event with ``t >= ms * 1000``. Polarity is stored 0/1. The sensor size goes
    to ``events`` attributes ``width`` / ``height``. The source must be time-ordered (it is
    checked; open it with ``sort=True`` to repair). The file appears only when complete.
    ``compression``: one of :data:`H5_COMPRESSIONS` (what a reader needs for each is there).
    ``progress``, if given, is called with the number of events written so far.
    """
    options = _compression_options(compression)
    if isinstance(source, EventArray):
        source = ArraySource(source, path="<EventArray given to write_h5>")
    count = 0
    with atomic_path(path) as tmp:
        # HDF5 would flock the file, which atomic_path already holds locked for us
        with h5py.File(tmp, "w", locking=False) as f:
            g = f.create_group("events")
            g.attrs["width"] = np.int64(source.width)
            g.attrs["height"] = np.int64(source.height)
            ds = {"x": _dataset(g, "x", np.uint16, options),
                  "y": _dataset(g, "y", np.uint16, options),
                  "t": _dataset(g, "t", np.uint32, options),
                  "p": _dataset(g, "p", np.uint8, options)}
            ms_ds = f.create_dataset("ms_to_idx", shape=(0,), maxshape=(None,), dtype=np.uint64,
                                     chunks=(H5_CHUNK_EVENTS,), **options)
            t_offset = None
            next_ms = 0
            for chunk in source.chunks(chunk_events):
                if len(chunk) == 0:
                    continue
                if t_offset is None:
                    t_offset = int(chunk.t[0])
                rel = chunk.t - np.int64(t_offset)
                if ds["t"].dtype == np.uint32 and int(rel[-1]) > _UINT32_MAX:
                    ds["t"] = _widen_t(g, options)
                _append(ds["t"], rel.astype(ds["t"].dtype))
                _append(ds["x"], chunk.x)
                _append(ds["y"], chunk.y)
                _append(ds["p"], (chunk.p > 0).astype(np.uint8))
                # every event before this chunk has t < next_ms * 1000 (see the loop invariant)
                last_ms = int(rel[-1]) // 1000
                if last_ms >= next_ms:
                    edges = np.arange(next_ms, last_ms + 1, dtype=np.int64) * 1000
                    idx = np.searchsorted(rel, edges, side="left").astype(np.uint64) + np.uint64(count)
                    _append(ms_ds, idx)
                    next_ms = last_ms + 1
                count += len(chunk)
                if progress is not None:
                    progress(count)
            f.create_dataset("t_offset", data=np.int64(t_offset if t_offset is not None else 0))
    return count
