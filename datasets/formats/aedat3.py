"""cAER AEDAT 3.1 files (``.aedat`` starting with ``#!AER-DAT3.1``).

Layout: ASCII header lines starting with ``#`` (``#Source 1: DAVIS240C``, ``#Start-Time: ...``)
up to ``#!END-HEADER\\r\\n``, then event packets: a 28-byte little-endian header (int16
eventType, int16 eventSource, int32 eventSize, eventTSOffset, eventTSOverflow, eventCapacity,
eventNumber, eventValid) followed by eventCapacity * eventSize bytes of events. Polarity packets
(type 1) are decoded by :func:`pcaflow.datasets.formats.aedat_kernels._aedat3_polarity_kernel`, one
packet at a time (bounded memory); special (0), frame (2) and IMU6 (3) packets are read by
:func:`open_sequence`; other types are skipped and counted. Layouts and conventions:
``docs/formats.md``. No real AEDAT 3.1 recording is in the shared data: the tests write files
from the format's specification.

Sensor size: ``width`` / ``height`` when given, else the chip named by the ``#Source`` line
(the AEDAT 2.0 chip table), else EventFileError asking for ``--sensor WxH``.
"""

from __future__ import annotations

import math
import os
import re
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np

from pcaflow.datasets.formats import aedat_kernels as K
from pcaflow.datasets.formats.aedat2 import STANDARD_GRAVITY_M_S2, chip_geometry
from pcaflow.datasets.events import (DEFAULT_CHUNK_EVENTS, P_DTYPE, T_DTYPE, XY_DTYPE, EventArray,
                                     EventSource, require_file)
from pcaflow.datasets.imu import ImuSamples
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError

MAGIC = b"#!AER-DAT3.1"
END_HEADER = b"#!END-HEADER"
PACKET_HEADER = struct.Struct("<hhiiiiii")
PACKET_HEADER_BYTES = 28
MAX_HEADER_BYTES = 1 << 24

SPECIAL, POLARITY, FRAME, IMU6 = 0, 1, 2, 3
#: Event sizes (bytes) the format fixes per type (frames carry their pixels: any size >= 36).
EVENT_SIZES = {SPECIAL: 8, POLARITY: 8, IMU6: 36}
TYPE_NAMES = {0: "special", 1: "polarity", 2: "frame", 3: "imu6", 4: "imu9", 5: "sample",
              6: "ear", 7: "config", 8: "point1d", 9: "point2d", 10: "point3d", 11: "point4d",
              12: "spike", 13: "matrix4x4"}
#: Special-event types kept as triggers: external input rising / falling edge, pulse.
TRIGGER_SPECIAL_TYPES = (2, 3, 4)
TRIGGER_DTYPE = np.dtype([("t_us", np.int64), ("source", np.uint8)])
_IMU6 = np.dtype([("info", "<u4"), ("t", "<i4"), ("ax", "<f4"), ("ay", "<f4"), ("az", "<f4"),
                  ("gx", "<f4"), ("gy", "<f4"), ("gz", "<f4"), ("temp", "<f4")])


def read_header(path: str) -> tuple[tuple[str, ...], int]:
    """(header lines without ``#`` and line ends, byte offset of the first packet)."""
    try:
        f = open(path, "rb")
    except OSError as e:
        raise EventFileError(path, f"cannot open: {e.strerror or e}") from None
    lines: list[str] = []
    with f:
        first = f.readline(64)
        if not first.startswith(MAGIC):
            raise EventFileError(path, f"not an AEDAT 3.1 file: starts with {first[:12]!r}, "
                                 f"expected {MAGIC!r}", position="byte 0")
        offset = len(first)
        while True:
            raw = f.readline(MAX_HEADER_BYTES)
            if not raw.startswith(b"#") or not raw.endswith(b"\n"):
                raise EventFileError(path, "header ends without the '#!END-HEADER' line",
                                     position=f"byte {offset}")
            offset += len(raw)
            if raw.rstrip(b"\r\n") == END_HEADER:
                return tuple(lines), offset
            lines.append(raw[1:].rstrip(b"\r\n").decode("utf-8", "replace"))
            if offset > MAX_HEADER_BYTES:
                raise EventFileError(path, "header longer than 16 MB without '#!END-HEADER'",
                                     position=f"byte {offset}")


def header_sources(lines: tuple[str, ...]) -> dict[int, str]:
    """``#Source N: NAME`` lines -> {N: NAME}."""
    out = {}
    for line in lines:
        m = re.match(r"\s*-?Source\s+(\d+)\s*:\s*(\S+)", line)
        if m:
            out.setdefault(int(m.group(1)), m.group(2))
    return out


def packets(path: str, data_offset: int) -> Iterator[tuple[int, tuple, bytes]]:
    """(byte offset, header fields, event bytes) of every packet, checked for consistency."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(data_offset)
        pos = data_offset
        while pos < size:
            head = f.read(PACKET_HEADER_BYTES)
            if len(head) < PACKET_HEADER_BYTES:
                raise EventFileError(path, f"file ends inside a packet header ({len(head)} of 28 "
                                     "bytes; truncated file?)", position=f"byte {pos}")
            fields = PACKET_HEADER.unpack(head)
            etype, _source, esize, ts_offset, overflow, capacity, number, valid = fields
            problem = None
            if esize <= 0 or (etype in EVENT_SIZES and esize != EVENT_SIZES[etype]) or \
                    (etype == FRAME and esize < 36):
                want = EVENT_SIZES.get(etype)
                problem = f"eventSize {esize}" + (f" (type {etype} events are {want} bytes)"
                                                  if want else "")
            elif not 0 <= ts_offset <= esize - 4:
                problem = f"eventTSOffset {ts_offset} outside the {esize}-byte event"
            elif not 0 <= number <= capacity or not 0 <= valid <= number or overflow < 0:
                problem = (f"eventCapacity {capacity}, eventNumber {number}, eventValid {valid}, "
                           f"eventTSOverflow {overflow} (need 0 <= valid <= number <= capacity)")
            elif pos + PACKET_HEADER_BYTES + capacity * esize > size:
                problem = (f"{capacity} events of {esize} bytes run past the end of the file "
                           f"({size - pos - PACKET_HEADER_BYTES} bytes left; truncated file?)")
            if problem:
                raise EventFileError(path, f"impossible packet header: {problem}",
                                     position=f"packet at byte {pos}")
            body = f.read(capacity * esize)
            yield pos, fields, body
            pos += PACKET_HEADER_BYTES + capacity * esize


class Aedat3Source(EventSource):
    """Polarity events of an AEDAT 3.1 file, streamed packet by packet.

    ``source_id``: the ``eventSource`` whose events are read (default: the first polarity
    packet's). Reset repairs as in AEDAT 2.0 (``reset_backstep_us``).
    """

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 chunk_events: int = DEFAULT_CHUNK_EVENTS, source_id: int | None = None,
                 reset_backstep_us: int = K.RESET_BACKSTEP_US):
        path = require_file(path)
        self.header_lines, self.data_offset = read_header(path)
        self.sources = header_sources(self.header_lines)
        if (width is None) != (height is None):
            raise ConfigError("give both width and height, or neither")
        chip = self.sources.get(source_id if source_id is not None else min(self.sources, default=-1))
        geometry = chip_geometry(chip)
        if width is not None:
            size, self.sensor_source = (int(width), int(height)), "option (--sensor / width=, height=)"
        elif geometry is not None:
            size, self.sensor_source = geometry[:2], f"chip table ('#Source: {chip}')"
        else:
            what = f"unknown chip '{chip}'" if chip else "no '#Source N: CHIP' line"
            raise EventFileError(path, f"header has {what}: pass the sensor size with --sensor "
                                 "WxH (width=, height=)", position="header")
        self.chip = chip
        super().__init__(path, size[0], size[1], sort=sort, drop_off_sensor=drop_off_sensor)
        if chunk_events <= 0 or reset_backstep_us <= 0:
            raise ConfigError("chunk size and reset back-step must be positive")
        self.chunk_events = int(chunk_events)
        self.source_id = source_id
        self.reset_backstep_us = int(reset_backstep_us)
        self._current = (0, np.empty(0, np.int64))

    def walk(self, side: dict | None = None) -> Iterator[EventArray]:
        """Event chunks in file order; with ``side`` (a dict), also collects IMU6 samples,
        triggers and frame times into it. One time state for all packet types."""
        state = K.new_state()
        counts = np.zeros(K.N_COUNTS, np.int64)
        skipped: dict[str, int] = {}
        cap = self.chunk_events
        out = [np.empty(cap, T_DTYPE), np.empty(cap, XY_DTYPE), np.empty(cap, XY_DTYPE),
               np.empty(cap, P_DTYPE), np.empty(cap, np.int64)]
        n = 0
        emitted = 0
        for pos, fields, body in packets(self.path, self.data_offset):
            etype, source, esize, ts_offset, overflow, capacity, number, _ = fields
            buf = np.frombuffer(body, np.uint8)
            base = pos + PACKET_HEADER_BYTES
            if etype == POLARITY and (self.source_id is None or source == self.source_id):
                if self.source_id is None:
                    self.source_id = source
                if n + number > cap:
                    if n:
                        yield self._emit(out, n, emitted)
                        emitted += n
                        n = 0
                    if number > cap:
                        out = [np.empty(number, a.dtype) for a in out]
                        cap = number
                n = K._aedat3_polarity_kernel(buf, number, esize, ts_offset, overflow, base,
                                              self.reset_backstep_us, state, counts, *out, n)
            else:
                t = np.empty(number, np.int64)
                valid = np.empty(number, np.bool_)
                K._aedat3_times_kernel(buf, number, esize, ts_offset, overflow,
                                       self.reset_backstep_us, state, counts, t, valid)
                name = TYPE_NAMES.get(etype, f"type_{etype}")
                skipped[name] = skipped.get(name, 0) + int(valid.sum())
                if side is not None:
                    self._collect(side, etype, buf, number, esize, t, valid, base)
            self.skipped = {**skipped, "invalid_events": int(counts[K.CNT_INVALID])}
            self.repairs["timestamp_resets"] = int(counts[K.CNT_RESETS])
        if n:
            yield self._emit(out, n, emitted)

    def _collect(self, side, etype, buf, number, esize, t, valid, base) -> None:
        if etype == IMU6:
            rec = np.frombuffer(buf, _IMU6, count=number)[valid]
            side.setdefault("imu", []).append((t[valid], rec, base + esize * np.flatnonzero(valid)))
        elif etype == SPECIAL:
            data = np.frombuffer(buf, "<u4", count=2 * number)[0::2]
            kind = (data >> 1) & 0x7F
            keep = valid & np.isin(kind, TRIGGER_SPECIAL_TYPES)
            tr = np.empty(int(keep.sum()), TRIGGER_DTYPE)
            tr["t_us"], tr["source"] = t[keep], kind[keep]
            side.setdefault("triggers", []).append(tr)
        elif etype == FRAME:
            side.setdefault("frames", []).append(t[valid])

    def _raw_chunks(self) -> Iterator[EventArray]:
        yield from self.walk()

    def _emit(self, out, n: int, first: int) -> EventArray:
        t, x, y, p, off = (a[:n].copy() for a in out)
        self._current = (first, off)
        return EventArray(t, x, y, p, self.width, self.height)

    def position_of(self, event_index: int) -> str:
        first, off = self._current
        if first <= event_index < first + len(off):
            return f"byte {int(off[event_index - first])}"
        return f"event #{event_index}"

    def metadata(self) -> dict[str, Any]:
        return {"format": "cAER AEDAT 3.1", "chip": self.chip, "sources": self.sources,
                "sensor_source": self.sensor_source, "events_source_id": self.source_id,
                "data_offset": self.data_offset}


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False, **options) -> Aedat3Source:
    """Open a cAER AEDAT 3.1 file as a streaming source of its polarity events."""
    return Aedat3Source(path, width=width, height=height, sort=sort,
                        drop_off_sensor=drop_off_sensor, **options)


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False, **options) -> Sequence:
    """Events, IMU6 samples, triggers and frame times of an AEDAT 3.1 file.

    IMU6 values are libcaer's (g, deg/s, deg C, axes as libcaer gives them, the AEDAT 4
    convention): converted to m/s^2 and rad/s, axes unchanged. ``extra``: ``triggers``
    (:data:`TRIGGER_DTYPE`, the special-event type as ``source``), ``frames_t_us``,
    ``imu_temperature_c``, ``camera_source``. The camera: ``calib.txt`` beside the file, else
    the nominal pinhole of the ``#Source`` chip (:func:`pcaflow.calib.davis.recording_camera`),
    as for AEDAT 2.0 and 4.
    """
    from pcaflow.calib.davis import recording_camera
    source = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, **options)
    camera, camera_source = recording_camera(source.path, source.chip, source.width,
                                             source.height)
    side: dict = {}
    for _ in source.walk(side):
        pass
    imu = None
    temperature = np.empty(0)
    if side.get("imu"):
        t = np.concatenate([p[0] for p in side["imu"]])
        rec = np.concatenate([p[1] for p in side["imu"]])
        bad = np.flatnonzero(t[1:] < t[:-1])
        if bad.size:
            offs = np.concatenate([p[2] for p in side["imu"]])
            k = int(bad[0]) + 1
            raise EventFileError(source.path, f"IMU timestamp {t[k]} us is earlier than the "
                                 f"previous sample's {t[k - 1]} us", position=f"byte {int(offs[k])}")
        gyro = np.stack([rec["gx"], rec["gy"], rec["gz"]], 1).astype(np.float64) * (math.pi / 180)
        accel = np.stack([rec["ax"], rec["ay"], rec["az"]], 1).astype(np.float64) * STANDARD_GRAVITY_M_S2
        if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
            offs = np.concatenate([p[2] for p in side["imu"]])
            k = int(np.argmin(np.isfinite(gyro).all(1) & np.isfinite(accel).all(1)))
            raise EventFileError(source.path, "IMU6 sample is not finite", position=f"byte {int(offs[k])}")
        imu = ImuSamples(t, gyro, accel, info={"path": source.path, "format": "cAER AEDAT 3.1 IMU6"})
        temperature = rec["temp"].astype(np.float64)
    triggers = np.concatenate(side["triggers"]) if side.get("triggers") else np.empty(0, TRIGGER_DTYPE)
    frames = np.concatenate(side["frames"]) if side.get("frames") else np.empty(0, np.int64)
    return Sequence(path=source.path, events=source, imu=imu, camera=camera,
                    extra={"triggers": triggers, "frames_t_us": frames,
                           "imu_temperature_c": temperature, "camera_source": camera_source})
