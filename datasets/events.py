"""The one event type of pcaflow, and chunked iteration over any event source.

:class:`EventArray` is what every reader returns: equal-length arrays ``t`` (int64, microseconds,
in the recording's own time base), ``x``, ``y`` (uint16, pixels), ``p`` (int8, +1 / -1), plus the
sensor ``width`` and ``height``.

:class:`EventSource` is the streaming side: a reader subclasses it and yields raw chunks; the
base class checks every chunk the same way for every format (timestamps never go backwards, also
across chunk boundaries; coordinates on the sensor) and re-chunks by event count or by time
window in bounded memory. Repairs (``sort``, ``drop_off_sensor``) are opt-in, counted and reported
in :attr:`EventSource.repairs`.
"""

from __future__ import annotations

import bisect
import dataclasses
import os
from collections.abc import Iterator
from typing import Any

import numpy as np

from pcaflow.errors import ConfigError, EventFileError

T_DTYPE = np.dtype(np.int64)
XY_DTYPE = np.dtype(np.uint16)
P_DTYPE = np.dtype(np.int8)

#: Default chunk size of every reader, in events (about 16 MB of event data).
DEFAULT_CHUNK_EVENTS = 1_000_000


@dataclasses.dataclass(frozen=True, eq=False)
class EventArray:
    """Events ``(t, x, y, p)`` of one sensor, in stream order.

    ``t``: int64 microseconds; ``x``, ``y``: uint16 pixel coordinates (0 <= x < width,
    0 <= y < height); ``p``: int8 polarity, +1 (brighter) or -1 (darker).
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    p: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        n = len(self.t)
        for name, dtype in (("t", T_DTYPE), ("x", XY_DTYPE), ("y", XY_DTYPE), ("p", P_DTYPE)):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or a.ndim != 1:
                raise TypeError(f"EventArray.{name} must be a 1-D {dtype} array, got "
                                f"{type(a).__name__} {getattr(a, 'dtype', '')}")
            if len(a) != n:
                raise ValueError(f"EventArray.{name} has {len(a)} elements, t has {n}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"sensor size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_arrays(cls, t, x, y, p, width: int, height: int) -> "EventArray":
        """Build from any array-likes; converts dtypes (``p`` may be 0/1 or -1/+1)."""
        p = np.asarray(p)
        if p.size and p.min() >= 0:
            p = np.where(p > 0, 1, -1)
        return cls(np.ascontiguousarray(t, dtype=T_DTYPE), np.ascontiguousarray(x, dtype=XY_DTYPE),
                   np.ascontiguousarray(y, dtype=XY_DTYPE), np.ascontiguousarray(p, dtype=P_DTYPE),
                   width, height)

    @classmethod
    def empty(cls, width: int, height: int) -> "EventArray":
        return cls(np.empty(0, T_DTYPE), np.empty(0, XY_DTYPE), np.empty(0, XY_DTYPE),
                   np.empty(0, P_DTYPE), width, height)

    @classmethod
    def concatenate(cls, parts: list["EventArray"], width: int | None = None,
                    height: int | None = None) -> "EventArray":
        """Concatenate chunks of one sensor (in the given order)."""
        if not parts:
            if width is None or height is None:
                raise ValueError("concatenate of no chunks needs the sensor size")
            return cls.empty(width, height)
        w, h = parts[0].width, parts[0].height
        if any((q.width, q.height) != (w, h) for q in parts):
            raise ValueError("cannot concatenate events of different sensor sizes")
        return cls(*(np.concatenate([getattr(q, f) for q in parts]) for f in "txyp"), w, h)

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, index) -> "EventArray":
        """Slice or boolean/integer mask; always returns a new EventArray."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1 or None)
        return EventArray(self.t[index], self.x[index], self.y[index], self.p[index],
                          self.width, self.height)

    @property
    def duration_us(self) -> int:
        return int(self.t[-1] - self.t[0]) if len(self) else 0

    def to_structured(self) -> np.ndarray:
        """A numpy structured array with fields t, x, y, p (a copy)."""
        out = np.empty(len(self), dtype=[("t", T_DTYPE), ("x", XY_DTYPE), ("y", XY_DTYPE),
                                         ("p", P_DTYPE)])
        for f in "txyp":
            out[f] = getattr(self, f)
        return out

    def equals(self, other: "EventArray") -> bool:
        return (self.width, self.height) == (other.width, other.height) and all(
            np.array_equal(getattr(self, f), getattr(other, f)) for f in "txyp")


class ByteOffsets:
    """Where the events of a binary reader came from, for error messages: the exact byte of
    every event of the latest chunk, and the byte range of each earlier chunk (three integers
    per chunk, so the bookkeeping stays bounded for any stream length)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self._chunk_first: list[int] = []
        self._chunk_bytes: list[tuple[int, int, int]] = []   # (events, first byte, last byte)
        self._last_first = 0
        self._last_offsets = np.empty(0, np.int64)

    def record(self, first: int, offsets: np.ndarray) -> None:
        """The chunk of events ``first, first + 1, ...`` came from bytes ``offsets``."""
        if len(offsets):
            self._chunk_first.append(first)
            self._chunk_bytes.append((len(offsets), int(offsets[0]), int(offsets[-1])))
        self._last_first, self._last_offsets = first, offsets

    def position_of(self, event_index: int) -> str:
        """``byte N`` of event ``event_index`` (exact in the latest chunk), else the byte
        range of its chunk, else its index."""
        i = event_index - self._last_first
        if 0 <= i < len(self._last_offsets):
            return f"byte {int(self._last_offsets[i])}"
        k = bisect.bisect_right(self._chunk_first, event_index) - 1
        if k >= 0 and event_index < self._chunk_first[k] + self._chunk_bytes[k][0]:
            _, a, b = self._chunk_bytes[k]
            return f"event #{event_index}, bytes {a}-{b}"
        return f"event #{event_index}"


def require_file(path) -> str:
    """``path`` as a string if it is a regular file; EventFileError naming it otherwise."""
    if not os.path.isfile(path):
        raise EventFileError(path, "no such file" if not os.path.exists(path) else
                             "not a regular file")
    return os.fspath(path)


class EventSource:
    """A stream of events from one file or sequence, read chunk by chunk.

    Subclasses set ``path``, ``width``, ``height`` and implement :meth:`_raw_chunks`, which yields
    :class:`EventArray` chunks in file order (any size). They may override :meth:`position_of`
    to turn an event index into a file position (``line 12`` / ``byte 4096``) for errors.

    Options (for every format):
      ``sort``: if the timestamps go backwards, read the whole stream and stable-sort it by time
        instead of raising; the number of events out of order is counted in ``repairs``.
      ``drop_off_sensor``: drop events with coordinates outside the sensor instead of raising;
        counted in ``repairs``.
    """

    path: str
    width: int
    height: int

    def __init__(self, path: str | os.PathLike, width: int, height: int, *, sort: bool = False,
                 drop_off_sensor: bool = False):
        self.path = os.fspath(path)
        self.width = int(width)
        self.height = int(height)
        if self.width <= 0 or self.height <= 0 or self.width > 65535 or self.height > 65535:
            raise EventFileError(self.path, f"sensor size {self.width}x{self.height} is invalid")
        self.sort = sort
        self.drop_off_sensor = drop_off_sensor
        #: Counted repairs of the last full pass: {"sorted_out_of_order": n, "dropped_off_sensor": n}
        self.repairs: dict[str, int] = {}
        #: Format-specific counts of records that are not events (triggers, IMU words, ...).
        self.skipped: dict[str, int] = {}

    # -- for subclasses ---------------------------------------------------------------------
    def _raw_chunks(self) -> Iterator[EventArray]:
        raise NotImplementedError

    def position_of(self, event_index: int) -> str:
        """Where event number ``event_index`` (0-based) is in the file, for error messages."""
        return f"event #{event_index}"

    def metadata(self) -> dict[str, Any]:
        """Format-specific facts for ``pcaflow info`` (encoding, header fields, ...)."""
        return {}

    # -- public -----------------------------------------------------------------------------
    def chunks(self, max_events: int = DEFAULT_CHUNK_EVENTS) -> Iterator[EventArray]:
        """Checked chunks of at most ``max_events`` events, in stream order."""
        if max_events <= 0:
            raise ConfigError(f"chunk size must be positive, got {max_events}")
        if self.sort:
            yield from _split(self._sorted_all(), max_events)
            return
        self.repairs = {"dropped_off_sensor": 0} if self.drop_off_sensor else {}
        yield from _rechunk(self._checked_chunks(check_order=True), max_events)

    def time_windows(self, window_us: int, start_us: int | None = None) -> Iterator[EventArray]:
        """Consecutive windows ``[start + k*window_us, start + (k+1)*window_us)``.

        Empty windows are yielded as empty arrays, so window k always covers the same interval.
        ``start_us`` defaults to the first event's time.
        """
        if window_us <= 0:
            raise ConfigError(f"time window must be positive, got {window_us} us")
        pending: list[EventArray] = []
        edge = None
        for chunk in self.chunks():
            if len(chunk) == 0:
                continue
            if edge is None:
                edge = (int(chunk.t[0]) if start_us is None else int(start_us)) + window_us
            if start_us is not None:
                chunk = chunk[chunk.t >= start_us]
            while len(chunk):
                cut = int(np.searchsorted(chunk.t, edge, side="left"))
                if cut < len(chunk):
                    pending.append(chunk[:cut])
                    yield EventArray.concatenate(pending, self.width, self.height)
                    pending = []
                    edge += window_us
                    chunk = chunk[cut:]
                else:
                    pending.append(chunk)
                    break
        if pending and sum(len(q) for q in pending):
            yield EventArray.concatenate(pending, self.width, self.height)

    def read(self) -> EventArray:
        """All events in one array (for streams that fit in memory)."""
        return EventArray.concatenate(list(self.chunks()), self.width, self.height)

    def count(self) -> int:
        return sum(len(c) for c in self.chunks())

    def count_bound(self) -> int | None:
        """At least as many events as a full pass yields, where the file states it without
        decoding its events (the length of HDF5 or MATLAB arrays, the lines of an ECD text, the
        records of a Prophesee ``.dat``), else None. Repairs (``drop_off_sensor``) and skipped
        lines make the pass shorter, never longer. Writers use it to place their columns
        (:class:`~pcaflow.datasets.formats.flow_file.FlowFileWriter`)."""
        n = getattr(self, "n_events", None)
        return n if isinstance(n, int) and n >= 0 else None

    # -- checking ---------------------------------------------------------------------------
    def _checked_chunks(self, check_order: bool) -> Iterator[EventArray]:
        last_t = None
        offset = 0
        for chunk in self._raw_chunks():
            n = len(chunk)
            if (chunk.width, chunk.height) != (self.width, self.height):
                raise EventFileError(self.path, f"reader produced sensor size "
                                     f"{chunk.width}x{chunk.height}, expected {self.width}x{self.height}")
            if n == 0:
                continue
            off = (chunk.x >= self.width) | (chunk.y >= self.height)
            if off.any():
                if not self.drop_off_sensor:
                    i = int(np.argmax(off))
                    raise EventFileError(
                        self.path, f"event at x={chunk.x[i]}, y={chunk.y[i]} is outside the "
                        f"{self.width}x{self.height} sensor (give the right sensor size, or drop such "
                        f"events with --drop-off-sensor)", position=self.position_of(offset + i))
                self.repairs["dropped_off_sensor"] = self.repairs.get("dropped_off_sensor", 0) + int(off.sum())
            if check_order:
                # compared, never subtracted: np.diff overflows int64 between extreme times
                bad = np.flatnonzero(chunk.t[1:] < chunk.t[:-1])
                if last_t is not None and chunk.t[0] < last_t:
                    bad = np.concatenate([[-1], bad])
                if bad.size:
                    i = int(bad[0]) + 1
                    prev = last_t if i == 0 else int(chunk.t[i - 1])
                    raise EventFileError(
                        self.path, f"timestamp {int(chunk.t[i])} us is earlier than the previous "
                        f"event's {prev} us (timestamps must not decrease; --sort repairs this)",
                        position=self.position_of(offset + i))
            last_t = int(chunk.t[-1])
            offset += n
            yield chunk[~off] if off.any() else chunk

    def _sorted_all(self) -> EventArray:
        self.repairs = {"sorted_out_of_order": 0}
        if self.drop_off_sensor:
            self.repairs["dropped_off_sensor"] = 0
        ev = EventArray.concatenate(list(self._checked_chunks(check_order=False)), self.width,
                                    self.height)
        if len(ev) and np.any(ev.t[1:] < ev.t[:-1]):
            order = np.argsort(ev.t, kind="stable")
            self.repairs["sorted_out_of_order"] = int(np.count_nonzero(order != np.arange(len(ev))))
            ev = ev[order]
        return ev


class ArraySource(EventSource):
    """An in-memory :class:`EventArray` seen as a source (for tests and library users)."""

    def __init__(self, events: EventArray, path: str = "<memory>", chunk_events: int | None = None,
                 **options):
        super().__init__(path, events.width, events.height, **options)
        self._events = events
        self._chunk = chunk_events or max(len(events), 1)

    def _raw_chunks(self):
        yield from _split(self._events, self._chunk)

    def count_bound(self) -> int:
        return len(self._events)


class TimeRange(EventSource):
    """The events of ``base`` with ``t_from <= t < t_end`` µs (None: open), read through
    ``base``, which is checked as it is read; a source without seek decodes the events before
    ``t_from`` too. ``events_read``: the events of the range yielded so far. The time shards of
    ``pcaflow batch`` (flow and VO) read their warm-up and their own range through this."""

    def __init__(self, base: EventSource, t_from: int | None, t_end: int | None):
        super().__init__(base.path, base.width, base.height)
        self._base, self._from, self._end = base, t_from, t_end
        self.events_read = 0

    def _raw_chunks(self) -> Iterator[EventArray]:
        for chunk in self._base.chunks():
            if not len(chunk):
                continue
            if self._end is not None and chunk.t[0] >= self._end:
                break
            a = 0 if self._from is None else int(np.searchsorted(chunk.t, self._from, "left"))
            b = len(chunk) if self._end is None else int(np.searchsorted(chunk.t, self._end, "left"))
            if b > a:
                self.events_read += b - a
                yield chunk[a:b]


def _split(ev: EventArray, n: int) -> Iterator[EventArray]:
    for i in range(0, len(ev), n):
        yield ev[i:i + n]


def _rechunk(chunks: Iterator[EventArray], n: int) -> Iterator[EventArray]:
    """Re-cut a chunk stream into chunks of exactly ``n`` events (the last may be shorter)."""
    pending: list[EventArray] = []
    have = 0
    for c in chunks:
        while len(c):
            take = min(n - have, len(c))
            pending.append(c[:take])
            have += take
            c = c[take:]
            if have == n:
                first = pending[0]
                yield pending[0] if len(pending) == 1 else EventArray.concatenate(pending, first.width, first.height)
                pending, have = [], 0
    if have:
        first = pending[0]
        yield pending[0] if len(pending) == 1 else EventArray.concatenate(pending, first.width, first.height)
