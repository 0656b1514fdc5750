"""AEDAT 4 files (``.aedat4``) of iniVation cameras, read through the maintained ``aedat`` package.

Layout (AEDAT 4.0): the magic line ``#!AER-DAT4.0\\r\\n``, a uint32 length and an ``IOHeader``
flatbuffer (compression, position of the trailing file-data table, and an XML description of the
streams with their type and sensor size ``sizeX`` x ``sizeY``), then packets: uint32 stream id,
uint32 size, a (compressed) flatbuffer. The Rust decoder of ``aedat`` decodes one packet at a
time, so a file is streamed in bounded memory.

What we take from a file:
  * events: the first ``events`` stream (lowest stream id) unless ``stream_id=`` names another;
    ``t`` is the packet's uint64 microseconds (Unix time as recorded by DV: kept as it is),
    polarity ``on`` True -> +1, False -> -1. The sensor size is the stream's ``sizeX`` x ``sizeY``
    unless ``width`` / ``height`` are given.
  * IMU (:func:`open_sequence`): the first ``imus`` stream. The AEDAT 4 IMU definition (``dv::IMU``)
    gives acceleration in g and angular velocity in degrees per second; we convert to m/s^2
    (x :data:`STANDARD_GRAVITY_M_S2`) and rad/s (x pi/180). The axes are the camera's (DV: x right,
    y up, z along the optical axis), unchanged.
  * triggers and frame timestamps go to ``Sequence.extra``; frame pixels are not kept.

Every error of the decoder (truncated file, corrupt compressed packet, garbage, unknown stream id)
becomes an :class:`~pcaflow.errors.EventFileError` naming the file and the packet / byte offset.
That includes the decoder's Rust panics (``pyo3_runtime.PanicException``, a ``BaseException``):
while the decoder runs, file descriptor 2 is pointed at ``/dev/null``, so a panic's backtrace
never reaches the terminal and the error stays one line. Event and IMU times must be >= 0 us.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import struct
import sys
from collections.abc import Iterator
from typing import Any

import aedat
import numpy as np

from pcaflow.datasets.events import EventArray, EventSource
from pcaflow.datasets.imu import ImuSamples
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import EventFileError, PcaflowError, TrajectoryError, relayed

MAGIC = b"#!AER-DAT4.0\r\n"

#: Standard gravity (m/s^2) used to convert the AEDAT 4 accelerometer reading (in g) to m/s^2.
STANDARD_GRAVITY_M_S2 = 9.80665

_DEG_TO_RAD = math.pi / 180.0

#: Trigger records in ``Sequence.extra["triggers"]``: time (us) and DV trigger source code.
TRIGGER_DTYPE = np.dtype([("t_us", np.int64), ("source", np.uint8)])


def _check_magic(path: str) -> None:
    """Refuse files that are not AEDAT 4 before the decoder sees them (clearer messages)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as err:
        raise EventFileError(path, f"cannot read file: {err.strerror or err}") from err
    if len(head) == 0:
        raise EventFileError(path, "file is empty (0 bytes); expected an AEDAT 4 header",
                             position="byte 0")
    if head.startswith(b"#!AER-DAT") and head != MAGIC:
        version = head[9:12].decode("ascii", "replace")
        raise EventFileError(path, f"AEDAT version {version} is not supported (only AEDAT 4.0)",
                             position="byte 0")
    if head != MAGIC:
        raise EventFileError(path, f"not an AEDAT 4 file: does not start with {MAGIC!r}",
                             position="byte 0")


def _data_start(path: str) -> int | None:
    """Byte offset of the first packet (after the magic and the IOHeader), or None if cut short."""
    with open(path, "rb") as f:
        f.seek(len(MAGIC))
        raw = f.read(4)
        if len(raw) < 4:
            return None
        return len(MAGIC) + 4 + struct.unpack("<I", raw)[0]


#: IOHeader compression codes (flatbuffer enum ``Compression``).
COMPRESSIONS = {0: "none", 1: "lz4", 2: "lz4-high", 3: "zstd", 4: "zstd-high"}


def read_ioheader(path: str) -> tuple[int, int]:
    """``(compression code, file_data_position)`` from the IOHeader flatbuffer.

    ``file_data_position`` is the byte offset of the trailing file-data table (-1: none). The
    flatbuffer is read field by field: root table offset, its vtable, fields 0 and 1 (defaults
    0 and -1 when absent).
    """
    start = len(MAGIC) + 4
    try:
        with open(path, "rb") as f:
            f.seek(len(MAGIC))
            (length,) = struct.unpack("<I", f.read(4))
            buf = f.read(length)
        root = struct.unpack_from("<I", buf, 0)[0]
        vtable = root - struct.unpack_from("<i", buf, root)[0]
        vsize = struct.unpack_from("<H", buf, vtable)[0]
        fields = [struct.unpack_from("<H", buf, vtable + 4 + 2 * i)[0]
                  for i in range(min(2, (vsize - 4) // 2))] + [0, 0]
        compression = struct.unpack_from("<i", buf, root + fields[0])[0] if fields[0] else 0
        fdp = struct.unpack_from("<q", buf, root + fields[1])[0] if fields[1] else -1
    except (struct.error, OSError) as err:
        raise EventFileError(path, f"cannot parse the AEDAT 4 IOHeader: {err}",
                             position=f"byte {start}") from err
    return compression, fdp


def _decompress(data: bytes, compression: int) -> bytes | None:
    """Whole-buffer decompression of the file-data table; None if no decoder is available."""
    if compression == 0:
        return data
    if compression in (1, 2):
        import lz4.frame  # a dependency of rosbags
        return lz4.frame.decompress(data)
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        try:
            from backports import zstd  # installed with rosbags on older Pythons
        except ImportError:
            return None
    return zstd.decompress(data)


def _check_file_data_table(path: str) -> None:
    """A file whose header announces a file-data table must end with a complete one.

    The table (a size-prefixed ``FTAB`` flatbuffer, compressed like the packets) runs from
    ``file_data_position`` to the end of the file; a file cut inside it has lost no events but
    was not copied whole, which we report as truncated.
    """
    compression, fdp = read_ioheader(path)
    if fdp < 0:
        return
    with open(path, "rb") as f:
        f.seek(fdp)
        raw = f.read()
    try:
        table = _decompress(raw, compression)
    except Exception as err:
        raise EventFileError(path, f"the file-data table is truncated or corrupt ({err}); the "
                             f"file was not copied whole", position=f"byte {fdp}") from err
    if table is None:
        return
    if len(table) < 12 or struct.unpack_from("<I", table, 0)[0] + 4 != len(table) \
            or table[8:12] != b"FTAB":
        raise EventFileError(path, "the file-data table is truncated or corrupt; the file was "
                             "not copied whole", position=f"byte {fdp}")


def packet_offset(path: str, packet_index: int) -> int | None:
    """Byte offset of packet ``packet_index`` (0-based), walking the packet headers.

    Returns None where the file ends before that packet's header (used for error positions).
    """
    pos = _data_start(path)
    if pos is None:
        return None
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        for _ in range(packet_index):
            f.seek(pos)
            raw = f.read(8)
            if len(raw) < 8:
                return None
            pos += 8 + struct.unpack("<iI", raw)[1]
            if pos > size:
                return None
    return pos


def _packet_position(path: str, packet_index: int) -> str:
    offset = packet_offset(path, packet_index)
    where = f"packet #{packet_index}"
    return f"{where} (byte {offset})" if offset is not None else where


#: Exceptions that stop a program rather than report a bad file: never translated.
_NOT_DECODER_ERRORS = (KeyboardInterrupt, SystemExit, GeneratorExit)


@contextlib.contextmanager
def _decoder_guard():
    """Run a decoder call with fd 2 on /dev/null (the Rust panic hook writes a backtrace there)."""
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _decoder_failure(err: BaseException) -> bool:
    """True for what the decoder raises on a bad file: exceptions and Rust panics."""
    return not isinstance(err, _NOT_DECODER_ERRORS)


def _check_description(path: str) -> None:
    """The IOHeader's XML stream description must be ASCII, well-formed XML.

    DV writes it in ASCII. Non-ASCII text can abort the whole process inside the decoder (a
    pyo3 panic at the FFI boundary, which no Python code can catch), so it is refused first.
    """
    start = len(MAGIC) + 4
    try:
        with open(path, "rb") as f:
            f.seek(len(MAGIC))
            (length,) = struct.unpack("<I", f.read(4))
            buf = f.read(length)
        root = struct.unpack_from("<I", buf, 0)[0]
        vtable = root - struct.unpack_from("<i", buf, root)[0]
        vsize = struct.unpack_from("<H", buf, vtable)[0]
        field = struct.unpack_from("<H", buf, vtable + 8)[0] if vsize >= 10 else 0
        if not field:
            return  # no description: the decoder reports that itself
        at = root + field + struct.unpack_from("<I", buf, root + field)[0]
        (n,) = struct.unpack_from("<I", buf, at)
        text = buf[at + 4:at + 4 + n]
        if len(text) != n:
            raise struct.error("description runs past the IOHeader")
    except (struct.error, OSError) as err:
        raise EventFileError(path, f"cannot parse the AEDAT 4 IOHeader ({relayed(err)})",
                             position=f"byte {len(MAGIC)} (IOHeader)") from err
    where = f"byte {start + at + 4} (IOHeader stream description)"
    if not text.isascii():
        bad = next(i for i, c in enumerate(text) if c > 127)
        raise EventFileError(path, f"stream description has a non-ASCII byte 0x{text[bad]:02x} "
                             f"(DV writes ASCII; refused because the decoder can abort on such "
                             f"text)", position=f"byte {start + at + 4 + bad} (IOHeader stream "
                             f"description)")
    import xml.etree.ElementTree as ET
    try:
        ET.fromstring(text.rstrip(b"\0"))
    except ET.ParseError as err:
        raise EventFileError(path, f"stream description is not well-formed XML ({err})",
                             position=where) from err


def _open_decoder(path: str):
    _check_magic(path)
    _check_description(path)
    try:
        with _decoder_guard():
            return aedat.Decoder(path)
    except BaseException as err:  # RuntimeError with the decoder's message, or a Rust panic
        if not _decoder_failure(err):
            raise
        raise EventFileError(path, f"invalid AEDAT 4 header ({relayed(err)})",
                             position=f"byte {len(MAGIC)} (IOHeader)") from err


def _stream_table(path: str) -> dict[int, dict[str, Any]]:
    """The decoder's stream table (id -> {"type", "width", "height", ...}), errors wrapped."""
    decoder = _open_decoder(path)
    try:
        with _decoder_guard():
            table = decoder.id_to_stream()
    except BaseException as err:
        if not _decoder_failure(err):
            raise
        raise EventFileError(path, f"invalid AEDAT 4 stream description ({relayed(err)})",
                             position=f"byte {len(MAGIC)} (IOHeader)") from err
    return dict(sorted(table.items()))


#: Bytes of the file searched for the IOHeader's XML stream description (:func:`_source_names`).
_HEADER_SCAN_BYTES = 1 << 20


def _source_names(path: str) -> dict[int, str]:
    """Stream id -> the camera DV names as its source (``<attr key="source">`` of the stream's
    ``info`` node in the IOHeader's XML, e.g. ``DAVIS346_00000104``); streams without one are
    left out. Read from the file's first bytes as text: the decoder does not report it."""
    with open(path, "rb") as f:
        text = f.read(_HEADER_SCAN_BYTES).decode("latin-1")
    names = {}
    for m in re.finditer(r'outInfo/(\d+)/info/">(.*?)</node>', text, re.DOTALL):
        src = re.search(r'key="source" type="string">([^<]*)<', m.group(2))
        if src and src.group(1).strip():
            names.setdefault(int(m.group(1)), src.group(1).strip())
    return names


def _packets(path: str) -> Iterator[tuple[int, dict[str, Any]]]:
    """(packet index, packet dict) of the whole file, errors wrapped with their position."""
    decoder = _open_decoder(path)
    index = 0
    while True:
        try:
            with _decoder_guard():
                packet = next(decoder)
        except StopIteration:
            break
        except BaseException as err:
            if not _decoder_failure(err):
                raise
            raise EventFileError(path, f"truncated or corrupt AEDAT 4 packet ({relayed(err)})",
                                 position=_packet_position(path, index)) from err
        yield index, packet
        index += 1
    _check_file_data_table(path)


def _field(a: np.ndarray, *names: str) -> np.ndarray:
    for name in names:
        if name in a.dtype.fields:
            return a[name]
    raise KeyError(names[0])


class Aedat4Source(EventSource):
    """Events of one AEDAT 4 events stream, streamed packet by packet.

    ``stream_id`` picks the events stream (default: the lowest id of type ``events``).
    Positions in errors are ``packet #k (byte n)``.
    """

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 stream_id: int | None = None):
        path = os.fspath(path)
        self.streams: dict[int, dict[str, Any]] = _stream_table(path)
        event_ids = [i for i, s in self.streams.items() if s.get("type") == "events"]
        if stream_id is None:
            if not event_ids:
                kinds = ", ".join(f"{i}: {s.get('type')}" for i, s in self.streams.items())
                raise EventFileError(path, f"has no events stream (streams: {kinds})",
                                     position="header")
            stream_id = event_ids[0]
        elif stream_id not in event_ids:
            raise EventFileError(path, f"stream {stream_id} is not an events stream (events "
                                 f"streams: {event_ids})", position="header")
        self.stream_id = int(stream_id)
        info = self.streams[self.stream_id]
        size = []
        for name, given in (("width", width), ("height", height)):
            value = given if given is not None else info.get(name)
            if not isinstance(value, int) or not 1 <= value <= 65535:
                raise EventFileError(path, f"events stream {self.stream_id} declares {name} "
                                     f"{value!r}, expected 1..65535 (give the sensor size)",
                                     position=f"byte {len(MAGIC)} (IOHeader)")
            size.append(value)
        super().__init__(path, size[0], size[1], sort=sort, drop_off_sensor=drop_off_sensor)
        #: the camera that recorded the events stream, as DV names it (``DAVIS346_00000104``),
        #: or None
        self.source_name = _source_names(path).get(self.stream_id)
        # (first event index, packet index) of the chunk last yielded, for position_of
        self._current = (0, 0, 0)

    def _raw_chunks(self) -> Iterator[EventArray]:
        self.skipped = {}
        first = 0
        for index, packet in _packets(self.path):
            ev = packet.get("events")
            if ev is None or packet["stream_id"] != self.stream_id:
                kind = next((k for k in packet if k != "stream_id"), "unknown")
                self.skipped[kind] = self.skipped.get(kind, 0) + 1
                continue
            try:
                t, x, y, on = ev["t"], ev["x"], ev["y"], _field(ev, "on", "p")
            except (KeyError, ValueError, TypeError, IndexError) as err:
                raise EventFileError(self.path, f"events packet lacks a field ({relayed(err)})",
                                     position=_packet_position(self.path, index)) from err
            if len(t) and (int(t.min()) < 0 or int(t.max()) > np.iinfo(np.int64).max):
                bad = int(np.argmin(t)) if int(t.min()) < 0 else int(np.argmax(t))
                raise EventFileError(self.path, f"timestamp {int(t[bad])} us is outside 0 .. "
                                     f"2**63-1 (event times must be >= 0 and fit int64)",
                                     position=f"{_packet_position(self.path, index)}, event "
                                     f"#{bad} of that packet")
            chunk = EventArray(t.astype(np.int64), np.ascontiguousarray(x, np.uint16),
                               np.ascontiguousarray(y, np.uint16),
                               np.where(on, 1, -1).astype(np.int8), self.width, self.height)
            self._current = (first, index, len(chunk))
            first += len(chunk)
            yield chunk

    def position_of(self, event_index: int) -> str:
        first, packet, n = self._current
        if first <= event_index < first + n:
            return (f"{_packet_position(self.path, packet)}, event #{event_index - first} of "
                    f"that packet (event #{event_index} of the stream)")
        return f"event #{event_index}"

    def metadata(self) -> dict[str, Any]:
        compression, _ = read_ioheader(self.path)
        return {"format": "AEDAT 4.0", "events_stream": self.stream_id,
                "compression": COMPRESSIONS.get(compression, str(compression)),
                "streams": {i: dict(s) for i, s in self.streams.items()}}


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False,
                stream_id: int | None = None) -> Aedat4Source:
    """Open an ``.aedat4`` file as a streaming event source (see the module docstring)."""
    return Aedat4Source(path, width=width, height=height, sort=sort,
                        drop_off_sensor=drop_off_sensor, stream_id=stream_id)


def read_imu(path: str | os.PathLike) -> ImuSamples | None:
    """IMU samples of the first ``imus`` stream (rad/s, m/s^2), or None if the file has none."""
    path = os.fspath(path)
    return _read_side_streams(path)["imu"]


def _read_side_streams(path: str) -> dict[str, Any]:
    """One pass over the file collecting IMU samples, triggers and frame timestamps."""
    streams = _stream_table(path)
    imu_ids = [i for i, s in streams.items() if s.get("type") == "imus"]
    imu_id = imu_ids[0] if imu_ids else None
    imus, triggers, frames_t = [], [], []
    for index, packet in _packets(path):
        if "imus" in packet and packet["stream_id"] == imu_id:
            imus.append((index, packet["imus"]))
        elif "triggers" in packet:
            tr = packet["triggers"]
            out = np.empty(len(tr), TRIGGER_DTYPE)
            out["t_us"], out["source"] = tr["t"], tr["source"]
            triggers.append(out)
        elif "frame" in packet:
            frames_t.append(int(packet["frame"]["t"]))
    imu = None
    if imus:
        imu = _imu_samples(path, imus)
    trig = np.concatenate(triggers) if triggers else np.empty(0, TRIGGER_DTYPE)
    return {"imu": imu, "triggers": trig, "frames_t_us": np.asarray(frames_t, np.int64),
            "streams": streams}


def _imu_samples(path: str, packets: list[tuple[int, np.ndarray]]) -> ImuSamples:
    def where(k: int) -> str:
        before = 0
        for index, p in packets:
            if k < before + len(p):
                break
            before += len(p)
        return f"{_packet_position(path, index)}, IMU sample #{k - before} of that packet"

    try:  # a garbage value is reported by imu.check below, not as a numpy warning
        with np.errstate(invalid="ignore", over="ignore"):
            return _imu_arrays(path, packets, where)
    except (KeyError, ValueError, TypeError, IndexError) as err:
        raise TrajectoryError(path, f"IMU packet lacks a field ({relayed(err)})",
                              position=_packet_position(path, packets[0][0])) from err


def _imu_arrays(path: str, packets, where) -> ImuSamples:
    raw_t = np.concatenate([p["t"] for _, p in packets])
    cat = np.concatenate([p for _, p in packets])
    gyro_deg_s = np.stack([cat[f"gyroscope_{a}"] for a in "xyz"], axis=1).astype(np.float64)
    accel_g = np.stack([cat[f"accelerometer_{a}"] for a in "xyz"], axis=1).astype(np.float64)
    if len(raw_t) and (int(raw_t.min()) < 0 or int(raw_t.max()) > np.iinfo(np.int64).max):
        k = int(np.argmin(raw_t)) if int(raw_t.min()) < 0 else int(np.argmax(raw_t))
        raise TrajectoryError(path, f"IMU timestamp {int(raw_t[k])} us is outside 0 .. 2**63-1",
                              position=where(k))
    imu = ImuSamples(raw_t.astype(np.int64), gyro_deg_s * _DEG_TO_RAD,
                     accel_g * STANDARD_GRAVITY_M_S2,
                     info={"path": path, "format": "AEDAT 4 imus stream"})
    imu.check(positions=where)  # order, finite values within the stated limits
    return imu


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False,
                  stream_id: int | None = None) -> Sequence:
    """Events plus IMU samples (rad/s, m/s^2) of an ``.aedat4`` file.

    ``extra`` holds ``triggers`` (structured array :data:`TRIGGER_DTYPE`: ``t_us``, ``source``, the DV
    trigger codes, e.g. 6/7 frame begin/end, 8/9 exposure begin/end), ``frames_t_us`` (int64
    timestamps of the APS frames; pixels are not kept), ``streams`` (the stream table) and
    ``camera_source``. The camera: ``calib.txt`` beside the file, else the nominal pinhole of
    the chip DV names as the events' source (a DAVIS346: 18.5 um pixels behind the default
    4.5 mm lens, :func:`pcaflow.calib.davis.recording_camera`), else none.
    """
    from pcaflow.calib.davis import recording_camera
    events = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, stream_id=stream_id)
    side = _read_side_streams(events.path)
    chip = events.source_name.split("_", 1)[0] if events.source_name else None
    camera, camera_source = recording_camera(events.path, chip, events.width, events.height)
    return Sequence(path=events.path, events=events, imu=side["imu"], camera=camera,
                    extra={"triggers": side["triggers"], "frames_t_us": side["frames_t_us"],
                           "streams": side["streams"], "camera_source": camera_source})
