"""Prophesee event files: ``.dat`` (decoded CD records) and ``.raw`` (EVT 2.0 / EVT 3.0).

Both start with an ASCII header of ``% key value`` lines; the binary part is decoded in byte
blocks by the numba kernels of :mod:`pcaflow.datasets.formats.prophesee_kernels`, with the decoder state
carried from block to block, so a file of any size streams in bounded memory and decodes to the
same events for any block size. Layouts, conventions and repairs: ``docs/formats.md``.

Sensor size: the ``width`` / ``height`` arguments when given (they override the header), else
the header (``% format EVT3;width=..;height=..``, ``% geometry WxH``, ``% Width`` /
``% Height``), else the sensor named by ``% plugin_name`` or ``% system_ID`` (tables
:data:`PLUGIN_SENSORS`, :data:`SYSTEM_ID_SENSORS`), else :class:`~pcaflow.errors.EventFileError`
asking for ``--sensor WxH``.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pcaflow.datasets.formats import prophesee_kernels as K
from pcaflow.datasets.events import (DEFAULT_CHUNK_EVENTS, P_DTYPE, T_DTYPE, XY_DTYPE,
                                     ByteOffsets, EventArray, EventSource, require_file)
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError

#: Bytes read from the file per block (the decoder state carries across blocks).
DEFAULT_BLOCK_BYTES = 8 * 1024 * 1024

#: A header line is at most this long; a longer ``%`` line is taken as the start of the data.
MAX_HEADER_LINE = 4096

_ENCODING_NAMES = {"evt2": "EVT 2.0", "evt3": "EVT 3.0", "dat": "DAT"}
_EVT_VERSIONS = {"3.0": "evt3", "3": "evt3", "2.0": "evt2", "2": "evt2"}
_DAT_CD_TYPES = {0x00: "Event2d", 0x0C: "EventCD"}
_DAT_TRIGGER_TYPE = 0x0E
_SIZE_HINT = ("common Prophesee sensors: Gen3 VGA 640x480, Gen3 ATIS 480x360, Gen4.1 / IMX636 "
              "1280x720, GenX320 320x320")

#: ``% plugin_name`` substring (lower case) -> (sensor, width, height); the first match wins, so
#: the more specific names come first. Sizes are the sensors' full pixel arrays.
PLUGIN_SENSORS = (
    ("imx636", ("IMX636", 1280, 720)),
    ("imx646", ("IMX646", 1280, 720)),
    ("imx637", ("IMX637", 640, 512)),
    ("imx647", ("IMX647", 640, 512)),
    ("genx320", ("GenX320", 320, 320)),
    ("gen41", ("Gen4.1", 1280, 720)),
    ("gen4_1", ("Gen4.1", 1280, 720)),
    ("gen4", ("Gen4", 1280, 720)),
    ("gen31", ("Gen3.1 VGA", 640, 480)),
    ("gen3_1", ("Gen3.1 VGA", 640, 480)),
    ("atis", ("Gen3 ATIS", 480, 360)),
    ("gen3", ("Gen3 VGA", 640, 480)),
)

#: ``% system_ID`` (decimal) -> (sensor, width, height): Metavision's ids of the cameras whose
#: recordings we have seen (0x15 CCAM3 Gen3, 0x30 EVK3 Gen4.1).
SYSTEM_ID_SENSORS = {21: ("Gen3 VGA", 640, 480), 48: ("Gen4.1", 1280, 720)}


@dataclasses.dataclass(frozen=True)
class PropheseeHeader:
    """The ``%`` header of a ``.dat`` / ``.raw`` file.

    ``lines``: header lines without the leading ``% `` (the closing ``end`` excluded);
    ``fields``: keyword -> value (first occurrence; ``Data file containing`` is one keyword);
    ``data_offset``: byte offset of the first binary byte after the header.
    """

    lines: tuple[str, ...]
    fields: dict[str, str]
    data_offset: int
    has_end: bool


def read_header(path: str | os.PathLike) -> PropheseeHeader:
    """Read the ``%`` header lines of ``path``.

    A header line is ``%`` followed by a space (or nothing) and printable ASCII up to a line
    feed, at most :data:`MAX_HEADER_LINE` bytes. The header ends after a ``% end`` line, or at
    the first byte that does not start such a line (older files have no ``% end``).
    """
    path = os.fspath(path)
    lines: list[str] = []
    fields: dict[str, str] = {}
    has_end = False
    try:
        f = open(path, "rb")
    except OSError as e:
        raise EventFileError(path, f"cannot open: {e.strerror or e}") from None
    with f:
        offset = 0
        while True:
            raw = f.readline(MAX_HEADER_LINE + 1)
            if not _is_header_line(raw):
                break
            offset += len(raw)
            text = raw[1:].decode("ascii").strip()
            if text.lower() == "end":
                has_end = True
                break
            lines.append(text)
            key, value = _split_header_line(text)
            if key:
                fields.setdefault(key, value)
    return PropheseeHeader(tuple(lines), fields, offset, has_end)


def _is_header_line(raw: bytes) -> bool:
    if not raw.startswith(b"%") or not raw.endswith(b"\n") or len(raw) > MAX_HEADER_LINE:
        return False
    body = raw[1:].rstrip(b"\r\n")
    return (not body or body[:1] == b" ") and all(32 <= c < 127 or c == 9 for c in body)


def _split_header_line(text: str) -> tuple[str, str]:
    if text.lower().startswith("data file containing"):
        return "Data file containing", text[len("data file containing"):].strip()
    parts = text.split(None, 1)
    if not parts:
        return "", ""
    return parts[0], parts[1].strip() if len(parts) > 1 else ""


def _field(header: PropheseeHeader, key: str) -> str | None:
    for k, v in header.fields.items():
        if k.lower() == key:
            return v
    return None


def _format_options(header: PropheseeHeader) -> tuple[str | None, dict[str, str]]:
    """``% format EVT3;height=720;width=1280`` -> ("EVT3", {"height": "720", "width": "1280"})."""
    value = _field(header, "format")
    if value is None:
        return None, {}
    name, *rest = value.split(";")
    opts = {}
    for item in rest:
        k, _, v = item.partition("=")
        opts[k.strip().lower()] = v.strip()
    return name.strip().upper(), opts


def raw_encoding(path: str | os.PathLike, header: PropheseeHeader) -> str:
    """``"evt2"`` or ``"evt3"`` from a ``.raw`` header (``% format ...`` or ``% evt ...``)."""
    fmt, _ = _format_options(header)
    evt = _field(header, "evt")
    by_format = {"EVT3": "evt3", "EVT2": "evt2"}.get(fmt) if fmt else None
    by_evt = _EVT_VERSIONS.get(evt.strip()) if evt else None
    if fmt is not None and by_format is None:
        raise EventFileError(path, f"encoding {fmt!r} (header '% format') is not supported; "
                             "readable: EVT 2.0, EVT 3.0", position="header")
    if evt is not None and by_evt is None:
        raise EventFileError(path, f"encoding 'evt {evt}' is not supported; readable: EVT 2.0, "
                             "EVT 3.0", position="header")
    if by_format and by_evt and by_format != by_evt:
        raise EventFileError(path, f"header names two encodings: '% format {fmt}' and "
                             f"'% evt {evt}'", position="header")
    enc = by_format or by_evt
    if enc is None:
        raise EventFileError(path, "header does not name the encoding (expected a line "
                             "'% evt 3.0' / '% evt 2.0' or '% format EVT3;...')",
                             position="header")
    return enc


def header_geometry(header: PropheseeHeader) -> tuple[int, int] | None:
    """(width, height) in pixels from the header's size fields, or None if it has none."""
    found = _header_geometry(header)
    return found[0] if found else None


def _header_geometry(header: PropheseeHeader) -> tuple[tuple[int, int], str] | None:
    _, opts = _format_options(header)
    candidates = [(opts.get("width"), opts.get("height"), "'% format ...;width=;height='")]
    geom = _field(header, "geometry")
    if geom:
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", geom)
        if m:
            candidates.append((m.group(1), m.group(2), "'% geometry WxH'"))
    candidates.append((_field(header, "width"), _field(header, "height"), "'% Width' / '% Height'"))
    for w, h, where in candidates:
        if w and h and w.strip().isdigit() and h.strip().isdigit():
            return (int(w), int(h)), f"header {where}"
    return None


def sensor_from_plugin(header: PropheseeHeader) -> tuple[tuple[int, int], str] | None:
    """(width, height) and a description from ``% plugin_name`` / ``% system_ID``, or None."""
    plugin = _field(header, "plugin_name")
    if plugin:
        name = plugin.strip().lower()
        for key, (sensor, w, h) in PLUGIN_SENSORS:
            if key in name:
                return (w, h), f"plugin table ('% plugin_name {plugin.strip()}': {sensor})"
    system_id = _field(header, "system_id")
    if system_id and system_id.strip().isdigit() and int(system_id) in SYSTEM_ID_SENSORS:
        sensor, w, h = SYSTEM_ID_SENSORS[int(system_id)]
        return (w, h), f"system-ID table ('% system_ID {system_id.strip()}': {sensor})"
    return None


class _PropheseeSource(EventSource):
    """Common block loop of the DAT and RAW readers (see the module docstring)."""

    encoding: str
    data_offset: int

    def __init__(self, path, header: PropheseeHeader, *, width, height, sort, drop_off_sensor,
                 block_bytes, chunk_events):
        self.header = header
        found = _header_geometry(header)
        plugin = sensor_from_plugin(header)
        self.header_geometry = found[0] if found else None
        if width is not None or height is not None:
            if width is None or height is None:
                raise ConfigError("give both width and height, or neither")
            size, self.geometry_source = (int(width), int(height)), "arguments"
            self.sensor_source = "option (--sensor / width=, height=)"
        elif found is not None:
            (size, self.sensor_source), self.geometry_source = found, "header"
        elif plugin is not None:
            (size, self.sensor_source), self.geometry_source = plugin, "plugin"
        else:
            named = _field(header, "plugin_name")
            what = (f"unknown plugin '{named.strip()}'" if named else "no '% plugin_name'")
            raise EventFileError(path, "the header gives no sensor size ('% format ...;width=..;"
                                 "height=..', '% geometry WxH' or '% Width' / '% Height') and "
                                 f"{what}: pass the sensor size with --sensor WxH (width=, "
                                 f"height=; {_SIZE_HINT})", position="header")
        super().__init__(path, size[0], size[1], sort=sort, drop_off_sensor=drop_off_sensor)
        if block_bytes <= 0:
            raise ConfigError(f"block size must be positive, got {block_bytes} bytes")
        if chunk_events < 4 * K.MAX_EVENTS_PER_WORD:
            raise ConfigError(f"chunk size must be at least {4 * K.MAX_EVENTS_PER_WORD} events, "
                              f"got {chunk_events}")
        self.block_bytes = int(block_bytes)
        self.chunk_events = int(chunk_events)
        self._kernel, self._word_dtype = K.DECODERS[self.encoding]
        self._offsets = ByteOffsets()

    # -- decoding -----------------------------------------------------------------------------
    def _raw_chunks(self) -> Iterator[EventArray]:
        for events, _ in self.decode_chunks():
            yield events

    def decode_chunks(self) -> Iterator[tuple[EventArray, np.ndarray]]:
        """Decoded chunks in file order, unchecked, each with the int64 byte offset in the file
        of the word (record) behind every event. Updates :attr:`skipped` as it goes."""
        ws = self._word_dtype.itemsize
        cap = self.chunk_events
        state = K.new_state()
        skipped = np.zeros(K.N_SKIP, np.int64)
        out = (np.empty(cap, T_DTYPE), np.empty(cap, XY_DTYPE), np.empty(cap, XY_DTYPE),
               np.empty(cap, P_DTYPE), np.empty(cap, np.int64))
        self._offsets.reset()
        emitted = 0
        n = 0
        with open(self.path, "rb") as f:
            f.seek(self.data_offset)
            pos = self.data_offset          # file offset of the first byte of `pending`
            pending = b""
            while True:
                block = f.read(self.block_bytes)
                if not block:
                    break
                data = pending + block if pending else block
                nwords = len(data) // ws
                words = np.frombuffer(data, self._word_dtype, count=nwords)
                start = 0
                while start < nwords:
                    n, used, err = self._kernel(words[start:], pos + start * ws, state, skipped,
                                                *out, n)
                    if err != K.ERR_NONE:
                        # Events before the bad word are valid: hand them out, then fail.
                        self._set_skipped(skipped)
                        error = self._word_error(err, pos + (start + used) * ws,
                                                 int(words[start + used]))
                        if n:
                            yield self._emit(out, n, emitted)
                        raise error
                    start += used
                    if start < nwords:      # output full
                        self._set_skipped(skipped)
                        yield self._emit(out, n, emitted)
                        emitted += n
                        n = 0
                pos += nwords * ws
                pending = data[nwords * ws:]
        self._set_skipped(skipped)
        if n:
            yield self._emit(out, n, emitted)
        if pending:
            raise EventFileError(
                self.path, f"file ends inside a {ws}-byte {self._unit()}: {len(pending)} "
                f"trailing byte(s) (truncated file?)", position=f"byte {pos}")

    def _emit(self, out, n: int, first: int) -> tuple[EventArray, np.ndarray]:
        t, x, y, p, off = (a[:n].copy() for a in out)
        self._offsets.record(first, off)
        return EventArray(t, x, y, p, self.width, self.height), off

    def _set_skipped(self, skipped: np.ndarray) -> None:
        self.skipped = {name: int(skipped[i]) for i, name in K.SKIP_NAMES[self.encoding].items()}

    def _unit(self) -> str:
        return "record" if self.encoding == "dat" else f"{_ENCODING_NAMES[self.encoding]} word"

    def _word_error(self, err: int, byte: int, word: int) -> EventFileError:
        ws = self._word_dtype.itemsize
        if err == K.ERR_RESERVED_TYPE:
            kind = word >> (8 * ws - 4)
            msg = (f"{_ENCODING_NAMES[self.encoding]} word 0x{word:0{2 * ws}x} has reserved type "
                   f"0x{kind:x} (corrupt data, or not {_ENCODING_NAMES[self.encoding]})")
        elif err == K.ERR_POLARITY:
            msg = (f"record 0x{word:016x} has polarity {word >> 60}, expected 0 or 1 (corrupt "
                   "data, or not a CD event file)")
        else:
            msg = f"decoder error {err}"
        return EventFileError(self.path, msg, position=f"byte {byte}")

    # -- EventSource API ----------------------------------------------------------------------
    def position_of(self, event_index: int) -> str:
        """``byte N`` of the word (record) that encodes event ``event_index``.

        Exact for the most recently decoded chunk; for earlier chunks the byte range of the
        chunk (``bytes A-B``), so the mapping costs three integers per chunk.
        """
        return self._offsets.position_of(event_index)

    def metadata(self) -> dict[str, Any]:
        size = os.path.getsize(self.path)
        return {
            "format": "Prophesee DAT" if self.encoding == "dat" else "Prophesee RAW",
            "encoding": _ENCODING_NAMES[self.encoding],
            "width": self.width, "height": self.height,
            "geometry_source": self.geometry_source,
            "sensor_source": self.sensor_source,
            "header_geometry": self.header_geometry,
            "header": dict(self.header.fields),
            "header_lines": list(self.header.lines),
            "data_offset": self.data_offset,
            "data_bytes": size - self.data_offset,
        }


class PropheseeRawSource(_PropheseeSource):
    """A Prophesee ``.raw`` file, EVT 2.0 or EVT 3.0 (named by the header)."""

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 block_bytes: int = DEFAULT_BLOCK_BYTES, chunk_events: int = DEFAULT_CHUNK_EVENTS):
        path = require_file(path)
        header = read_header(path)
        if not header.lines:
            raise EventFileError(path, "no '%' header: a Prophesee RAW file starts with lines such "
                                 "as '% evt 3.0'", position="byte 0")
        self.encoding = raw_encoding(path, header)
        self.data_offset = header.data_offset
        super().__init__(path, header, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, block_bytes=block_bytes,
                         chunk_events=chunk_events)


class PropheseeDatSource(_PropheseeSource):
    """A Prophesee ``.dat`` file of CD events (``% Version 2``: type and size bytes first)."""

    encoding = "dat"

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 block_bytes: int = DEFAULT_BLOCK_BYTES, chunk_events: int = DEFAULT_CHUNK_EVENTS):
        path = require_file(path)
        header = read_header(path)
        if not header.lines:
            raise EventFileError(path, "no '%' header: a Prophesee DAT file starts with lines "
                                 "such as '% Version 2'", position="byte 0")
        version = _field(header, "version")
        if version is None or not version.strip().isdigit():
            raise EventFileError(path, "header has no '% Version N' line (mandatory in DAT files)",
                                 position="header")
        self.version = int(version)
        self.event_type = self.event_size = None
        offset = header.data_offset
        if self.version >= 2:
            with open(path, "rb") as f:
                f.seek(offset)
                ts = f.read(2)
            if len(ts) < 2:
                raise EventFileError(path, "file ends before the event type and size bytes",
                                     position=f"byte {offset + len(ts)}")
            self.event_type, self.event_size = ts[0], ts[1]
            if self.event_type == _DAT_TRIGGER_TYPE:
                raise EventFileError(path, "DAT file of external triggers (event type 0x0e), not "
                                     "CD events", position=f"byte {offset}")
            if self.event_type not in _DAT_CD_TYPES:
                raise EventFileError(path, f"unsupported DAT event type 0x{self.event_type:02x} "
                                     "(readable: 0x00 Event2d, 0x0c EventCD)",
                                     position=f"byte {offset}")
            if self.event_size != 8:
                raise EventFileError(path, f"DAT event size is {self.event_size} bytes, expected 8",
                                     position=f"byte {offset + 1}")
            offset += 2
        self.data_offset = offset
        super().__init__(path, header, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, block_bytes=block_bytes,
                         chunk_events=chunk_events)

    def count_bound(self) -> int:
        """The 8-byte records after the header, each at most one event (a cut last record
        counted whole)."""
        return -(-max(os.path.getsize(self.path) - self.data_offset, 0) // 8)

    def metadata(self) -> dict[str, Any]:
        meta = super().metadata()
        meta.update(dat_version=self.version, event_size=self.event_size,
                    event_type=None if self.event_type is None else _DAT_CD_TYPES[self.event_type])
        return meta


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False) -> EventSource:
    """Open a Prophesee ``.dat`` or ``.raw`` (EVT 2.0 / 3.0) file as a streaming source.

    Other suffixes are told apart by the header (``% evt`` / ``% format`` -> RAW, else DAT).
    ``width`` / ``height`` (pixels) override the header's sensor size, or give it when absent.
    """
    options = dict(width=width, height=height, sort=sort, drop_off_sensor=drop_off_sensor)
    suffix = Path(path).suffix.lower()
    if suffix == ".raw":
        return PropheseeRawSource(path, **options)
    if suffix == ".dat":
        return PropheseeDatSource(path, **options)
    header = read_header(require_file(path))
    is_raw = _field(header, "evt") is not None or _field(header, "format") is not None
    return (PropheseeRawSource if is_raw else PropheseeDatSource)(path, **options)


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False) -> Sequence:
    """A :class:`Sequence` with just the events of a Prophesee file (no calibration, IMU, poses).

    ``extra["metadata"]`` is the source's :meth:`~EventSource.metadata`.
    """
    source = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor)
    return Sequence(path=os.fspath(path), events=source, extra={"metadata": source.metadata()})


#: Largest step between consecutive events :func:`write_evt3` encodes: the decoder takes a
#: TIME_HIGH that falls back by more than half its 12-bit range (2048 steps of 4096 us) as a
#: wrap-around, and a step of at most 2^23 - 4096 us moves TIME_HIGH by at most 2047.
EVT3_MAX_GAP_US = (1 << 23) - 4096


def write_evt3(path: str | os.PathLike, source: EventSource | EventArray, *,
               chunk_events: int = DEFAULT_CHUNK_EVENTS) -> int:
    """Write events as a Prophesee RAW file in EVT 3.0 (``% evt 3.0``, ``% format EVT3;...``,
    ``% geometry WxH`` header); returns the event count.

    One EVT_ADDR_X word per event (polarity in bit 11), preceded by EVT_TIME_HIGH and
    EVT_TIME_LOW where the time's upper or lower 12 bits change and by EVT_ADDR_Y where the
    row changes; no vector words (a camera packs bursts along a row into VECT_12 / VECT_8,
    which :class:`PropheseeRawSource` also reads). The 24-bit time wraps every 2^24 us, as a
    camera's does; the reader unwraps it, so times must be >= 0, time-ordered (checked, as the
    source checks them) and no two consecutive events more than :data:`EVT3_MAX_GAP_US` apart
    (ConfigError naming the event). Written chunk by chunk (bounded memory); the file appears
    only when complete (:func:`pcaflow.atomic.atomic_path`)."""
    from pcaflow.atomic import atomic_path
    from pcaflow.datasets.events import ArraySource

    if isinstance(source, EventArray):
        source = ArraySource(source, path="<EventArray given to write_evt3>")
    if not (0 < source.width <= 2048 and 0 < source.height <= 2048):
        raise ConfigError(f"EVT 3.0 holds 11-bit coordinates: sensor {source.width}x"
                          f"{source.height} does not fit")
    header = (f"% evt 3.0\n% format EVT3;height={source.height};width={source.width}\n"
              f"% geometry {source.width}x{source.height}\n% end\n").encode("ascii")
    count = 0
    last = (-1, -1, -1, -1)    # time, time >> 12, time & 0xFFF, row of the previous event
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            for ev in source.chunks(chunk_events):
                if len(ev) == 0:
                    continue
                words, last = _evt3_words(ev, last, count)
                f.write(words.astype("<u2").tobytes())
                count += len(ev)
    return count


def _evt3_words(ev: EventArray, last: tuple[int, int, int, int], first_index: int):
    """The EVT 3.0 words of one chunk after an event ``last`` = (time, its high and low 12
    bits, row; -1 before the first event), and the new ``last``."""
    t = ev.t.astype(np.int64)
    if t[0] < 0:
        raise ConfigError(f"event {first_index}: time {int(t[0])} us < 0; EVT 3.0 holds times "
                          "from 0")
    gaps = np.diff(t, prepend=t[0] if last[0] < 0 else last[0])
    big = np.flatnonzero(gaps > EVT3_MAX_GAP_US)
    if big.size:
        i = int(big[0])
        raise ConfigError(f"event {first_index + i}: {int(gaps[i])} us after the one before it; "
                          f"EVT 3.0 as written here encodes steps up to {EVT3_MAX_GAP_US} us")
    high = t >> 12
    low = t & 0xFFF
    y = ev.y.astype(np.int64)
    need_high = high != np.concatenate(([last[1]], high[:-1]))
    need_low = need_high | (low != np.concatenate(([last[2]], low[:-1])))
    need_y = y != np.concatenate(([last[3]], y[:-1]))
    size = 1 + need_high.astype(np.int64) + need_low + need_y
    start = np.cumsum(size) - size
    words = np.empty(int(size.sum()), np.uint16)
    words[start[need_high]] = 0x8000 | (high[need_high] & 0xFFF)
    at = start + need_high
    words[at[need_low]] = 0x6000 | low[need_low]
    at = at + need_low
    words[at[need_y]] = y[need_y]
    at = at + need_y
    words[at] = 0x2000 | (ev.p > 0).astype(np.int64) << 11 | ev.x.astype(np.int64)
    return words, (int(t[-1]), int(high[-1]), int(low[-1]), int(y[-1]))
