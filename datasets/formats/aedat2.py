"""jAER AEDAT 2.0 files (``.aedat`` starting with ``#!AER-DAT2.0``): DVS128 and DAVIS cameras.

Layout: ASCII header lines starting with ``#`` (among them ``# AEChip: <Java class>`` and the
chip's preferences as XML), then 8-byte records, each a big-endian int32 address and an int32
timestamp in µs. The records are decoded in byte blocks by
:func:`pcaflow.datasets.formats.aedat_kernels._aedat2_kernel` with its state carried from block to block
(bounded memory, the same events for any block size). Address layouts, the coordinate flip, time
wrap-around and resets, IMU scaling and axes: ``docs/formats.md``.

Sensor size: ``width`` / ``height`` when given, else the chip table (:data:`CHIPS`) by the
``# AEChip:`` class name, else EventFileError asking for ``--sensor WxH``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Iterator
from typing import Any

import numpy as np

from pcaflow.datasets.formats import aedat_kernels as K
from pcaflow.datasets.events import (DEFAULT_CHUNK_EVENTS, P_DTYPE, T_DTYPE, XY_DTYPE,
                                     ByteOffsets, EventArray, EventSource, require_file)
from pcaflow.datasets.imu import ImuSamples
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError

MAGIC = b"#!AER-DAT2.0"
RECORD_BYTES = 8
#: Bytes read per block (a multiple of the record size; the decoder state carries across).
DEFAULT_BLOCK_BYTES = 8 * 1024 * 1024
#: A longer ``#`` line, or one with control bytes, is taken as the start of the binary data.
MAX_HEADER_LINE = 1 << 20

#: Standard gravity (m/s^2) to convert the accelerometer (g) to m/s^2.
STANDARD_GRAVITY_M_S2 = 9.80665

#: (class-name prefix, lower case) -> (width, height, address layout), first match wins.
CHIPS = (
    ("dvs128", (128, 128, K.LAYOUT_DVS128)),
    ("tmpdiff128", (128, 128, K.LAYOUT_DVS128)),
    ("davis240", (240, 180, K.LAYOUT_DAVIS)),
    ("dvs240", (240, 180, K.LAYOUT_DAVIS)),
    ("sbret10", (240, 180, K.LAYOUT_DAVIS)),
    ("davis346", (346, 260, K.LAYOUT_DAVIS)),
    ("davis640", (640, 480, K.LAYOUT_DAVIS)),
    ("davis208", (208, 192, K.LAYOUT_DAVIS)),
    ("davis128", (128, 128, K.LAYOUT_DAVIS)),
)
_KNOWN = "DVS128, DAVIS240A/B/C, DAVIS346, DAVIS640, DAVIS208, DAVIS128"

#: MPU-6150 sensitivities by full-scale select (FS_SEL / AFS_SEL 0-3): LSB per deg/s, LSB per g.
GYRO_FULL_SCALES_DEG_S = (250, 500, 1000, 2000)
GYRO_LSB_PER_DEG_S = (131.0, 65.5, 32.8, 16.4)
ACCEL_FULL_SCALES_G = (2, 4, 8, 16)
ACCEL_LSB_PER_G = (16384.0, 8192.0, 4096.0, 2048.0)
#: jAER's defaults (``ImuControl``) when the header records no setting: 1000 deg/s and 8 g.
DEFAULT_GYRO_SEL = 2
DEFAULT_ACCEL_SEL = 2

#: Raw IMU axes -> camera frame (x right, y down, z forward along the optical axis): the camera
#: axis k is SIGN[k] * raw axis k, for the gyro and the accelerometer alike (a rotation by 180
#: degrees about y). Verified on IMU_translBoxes.aedat against the visual rotation (docs/formats.md).
IMU_AXIS_SIGN = np.array([-1.0, 1.0, -1.0])

_ENTRY = re.compile(rb'<entry\s+key="([^"]*)"\s+value="([^"]*)"\s*/>')


@dataclasses.dataclass(frozen=True)
class Aedat2Header:
    """The ``#`` header of an AEDAT 2.0 file.

    ``lines``: header lines without ``#`` and line ends; ``chip_class``: the ``# AEChip:`` value
    (or None); ``prefs``: preference key -> value from the XML (first occurrence);
    ``data_offset``: byte offset of the first record.
    """

    lines: tuple[str, ...]
    chip_class: str | None
    prefs: dict[str, str]
    data_offset: int

    @property
    def chip(self) -> str | None:
        """The chip's short name (``DAVIS240C``), from the Java class name."""
        if not self.chip_class:
            return None
        return self.chip_class.rsplit(".", 1)[-1].split("$", 1)[0]


def read_header(path: str | os.PathLike) -> Aedat2Header:
    """Read the ``#`` header lines of an AEDAT 2.0 file (EventFileError if it is not one)."""
    path = os.fspath(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise EventFileError(path, f"cannot open: {e.strerror or e}") from None
    lines: list[str] = []
    raw_lines: list[bytes] = []
    with f:
        first = f.readline(len(MAGIC) + 2)
        if not first.startswith(MAGIC):
            found = first[:len(MAGIC)]
            raise EventFileError(path, f"not an AEDAT 2.0 file: starts with {found!r}, expected "
                                 f"{MAGIC!r}", position="byte 0")
        offset = len(first)
        if not first.endswith(b"\n"):
            rest = f.readline(MAX_HEADER_LINE)
            offset += len(rest)
        while True:
            raw = f.readline(MAX_HEADER_LINE + 1)
            if not _is_header_line(raw):
                break
            offset += len(raw)
            raw_lines.append(raw)
            lines.append(raw[1:].rstrip(b"\r\n").decode("utf-8", "replace"))
    chip_class = None
    for line in lines:
        m = re.match(r"\s*AEChip:\s*(\S+)", line)
        if m:
            chip_class = m.group(1)
            break
    prefs: dict[str, str] = {}
    for raw in raw_lines:
        for key, value in _ENTRY.findall(raw):
            prefs.setdefault(key.decode("utf-8", "replace"), value.decode("utf-8", "replace"))
    return Aedat2Header(tuple(lines), chip_class, prefs, offset)


def _is_header_line(raw: bytes) -> bool:
    if not raw.startswith(b"#") or not raw.endswith(b"\n") or len(raw) > MAX_HEADER_LINE:
        return False
    return all(c >= 32 or c in (9, 10, 13) for c in raw) and 127 not in raw


def chip_geometry(chip_class: str | None) -> tuple[int, int, int] | None:
    """(width, height, address layout) of a jAER chip class name, or None if unknown."""
    if not chip_class:
        return None
    name = chip_class.rsplit(".", 1)[-1].split("$", 1)[0].lower()
    for prefix, geometry in CHIPS:
        if name.startswith(prefix):
            return geometry
    return None


@dataclasses.dataclass(frozen=True)
class ImuScale:
    """Full-scale settings of the DAVIS IMU and where each came from (a header key or default)."""

    gyro_sel: int
    accel_sel: int
    gyro_source: str
    accel_source: str

    @property
    def gyro_full_scale_deg_s(self) -> int:
        return GYRO_FULL_SCALES_DEG_S[self.gyro_sel]

    @property
    def accel_full_scale_g(self) -> int:
        return ACCEL_FULL_SCALES_G[self.accel_sel]

    @property
    def gyro_rad_s_per_lsb(self) -> float:
        return math.pi / 180.0 / GYRO_LSB_PER_DEG_S[self.gyro_sel]

    @property
    def accel_m_s2_per_lsb(self) -> float:
        return STANDARD_GRAVITY_M_S2 / ACCEL_LSB_PER_G[self.accel_sel]


def imu_scale(prefs: dict[str, str]) -> ImuScale:
    """The IMU full-scale selects from the header preferences.

    In order: the IMU's register values (``CPLDByte.imu3_GYRO_CONFIG``,
    ``CPLDByte.imu4_ACCEL_CONFIG``: bits 4-3), jAER's enum preferences (``ImuGyroScale =
    GyroFullScaleDegPerSec1000``, ``ImuAccelScale = ImuAccelScaleG8``, also ``IMU.GyroScale`` /
    ``IMU.AccelScale``), the select indices ``IMU.GyroFullScale`` / ``IMU.AccelFullScale``; else
    jAER's defaults, 1000 deg/s and 8 g.
    """
    def lookup(register_key, enum_keys, enum_values, sel_keys, default, what):
        for key, value in prefs.items():
            if key.endswith(register_key) and value.strip().isdigit():
                return (int(value) >> 3) & 3, key
        for key, value in prefs.items():
            if any(key == k or key.endswith("." + k) for k in enum_keys):
                for sel, name in enumerate(enum_values):
                    if value.strip() == name:
                        return sel, key
        for key, value in prefs.items():
            if any(key.endswith(k) for k in sel_keys) and value.strip() in ("0", "1", "2", "3"):
                return int(value), key
        return default, f"default ({what})"

    gyro = lookup("imu3_GYRO_CONFIG", ("ImuGyroScale", "IMU.GyroScale"),
                  [f"GyroFullScaleDegPerSec{v}" for v in GYRO_FULL_SCALES_DEG_S],
                  ("IMU.GyroFullScale",), DEFAULT_GYRO_SEL, "jAER's 1000 deg/s")
    accel = lookup("imu4_ACCEL_CONFIG", ("ImuAccelScale", "IMU.AccelScale"),
                   [f"ImuAccelScaleG{v}" for v in ACCEL_FULL_SCALES_G],
                   ("IMU.AccelFullScale",), DEFAULT_ACCEL_SEL, "jAER's 8 g")
    return ImuScale(gyro[0], accel[0], gyro[1], accel[1])


def lens_focal_mm(prefs: dict[str, str]) -> tuple[float | None, str | None]:
    """The lens focal length (mm) jAER's ``ImuFlow`` filter records, and its key (or None)."""
    for key in ("ImuFlow.lensFocalLengthMm", "LocalPlanesFlow.lensFocalLengthMm"):
        value = prefs.get(key)
        try:
            f = float(value) if value is not None else None
        except ValueError:
            f = None
        if f is not None and f > 0 and math.isfinite(f):
            return f, key
    return None, None


class Aedat2Source(EventSource):
    """DVS events of a jAER AEDAT 2.0 file, streamed in byte blocks (see the module docstring).

    ``reset_backstep_us``: a step back in time of at least this many µs is taken as a timestamp
    reset of the camera and repaired (time continues; counted in ``repairs["timestamp_resets"]``).
    """

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 block_bytes: int = DEFAULT_BLOCK_BYTES, chunk_events: int = DEFAULT_CHUNK_EVENTS,
                 reset_backstep_us: int = K.RESET_BACKSTEP_US):
        path = require_file(path)
        self.header = read_header(path)
        geometry = chip_geometry(self.header.chip_class)
        if (width is None) != (height is None):
            raise ConfigError("give both width and height, or neither")
        if geometry is None and width is None:
            chip = self.header.chip_class or "none (no '# AEChip:' line)"
            raise EventFileError(path, f"unknown jAER chip {chip}: pass the sensor size with "
                                 f"--sensor WxH (width=, height=); known chips: {_KNOWN}",
                                 position="header")
        self.layout = geometry[2] if geometry else K.LAYOUT_DAVIS
        if width is not None:
            size, self.sensor_source = (int(width), int(height)), "option (--sensor / width=, height=)"
        else:
            size = geometry[:2]
            self.sensor_source = f"chip table ('# AEChip: {self.header.chip_class}')"
        super().__init__(path, size[0], size[1], sort=sort, drop_off_sensor=drop_off_sensor)
        if block_bytes < RECORD_BYTES:
            raise ConfigError(f"block size must be at least {RECORD_BYTES} bytes, got {block_bytes}")
        if chunk_events <= 0 or reset_backstep_us <= 0:
            raise ConfigError("chunk size and reset back-step must be positive")
        self.data_offset = self.header.data_offset
        self.block_bytes = int(block_bytes)
        self.chunk_events = int(chunk_events)
        self.reset_backstep_us = int(reset_backstep_us)
        self.counts: dict[str, int] = {}
        self._offsets = ByteOffsets()

    # -- decoding -----------------------------------------------------------------------------
    def _raw_chunks(self) -> Iterator[EventArray]:
        for events, _ in self.decode(want_imu=False):
            yield events

    def decode(self, want_imu: bool) -> Iterator[tuple[EventArray, tuple | None]]:
        """Decoded event chunks in file order, unchecked, each with the IMU samples completed
        while decoding it (``(t_us, raw (M, 7) int16, byte offsets)``, or None unless
        ``want_imu``). Updates :attr:`skipped`, :attr:`counts` and ``repairs`` as it goes."""
        cap = self.chunk_events
        imu_cap = cap if want_imu else 1 << 16
        state = K.new_state()
        counts = np.zeros(K.N_COUNTS, np.int64)
        out = (np.empty(cap, T_DTYPE), np.empty(cap, XY_DTYPE), np.empty(cap, XY_DTYPE),
               np.empty(cap, P_DTYPE), np.empty(cap, np.int64))
        imu = (np.empty(imu_cap, np.int64), np.empty((imu_cap, K.IMU_WORDS), np.int16),
               np.empty(imu_cap, np.int64))
        self._offsets.reset()
        emitted = 0
        n = m = 0
        block = self.block_bytes - self.block_bytes % RECORD_BYTES
        with open(self.path, "rb") as f:
            f.seek(self.data_offset)
            pos = self.data_offset
            pending = b""
            while True:
                data = f.read(block)
                if not data:
                    break
                if pending:
                    data = pending + data
                nrec = len(data) // RECORD_BYTES
                buf = np.frombuffer(data, np.uint8)
                start = 0
                while start < nrec:
                    n, m, used, err = K._aedat2_kernel(
                        buf[start * RECORD_BYTES:], nrec - start, pos + start * RECORD_BYTES,
                        self.layout, self.width, self.height, self.reset_backstep_us, state,
                        counts, *out, n, *imu, m)
                    start += used
                    self._set_counts(counts, state, final=False)
                    if err != K.ERR_NONE:
                        byte = pos + start * RECORD_BYTES
                        addr = int.from_bytes(data[start * RECORD_BYTES:start * RECORD_BYTES + 4], "big")
                        if n or m:
                            yield self._emit(out, n, emitted), self._imu(imu, m, want_imu)
                        raise EventFileError(
                            self.path, f"address 0x{addr:08x} is of no known {self._layout_name()} "
                            "type (corrupt data, or a file of another chip: pass --sensor only if "
                            "the chip is right)", position=f"byte {byte}")
                    if start < nrec:        # an output is full
                        yield self._emit(out, n, emitted), self._imu(imu, m, want_imu)
                        emitted += n
                        n = m = 0
                pos += nrec * RECORD_BYTES
                pending = data[nrec * RECORD_BYTES:]
        self._set_counts(counts, state, final=True)
        if n or m:
            yield self._emit(out, n, emitted), self._imu(imu, m, want_imu)
        if pending:
            raise EventFileError(self.path, f"file ends inside an 8-byte record: {len(pending)} "
                                 "trailing byte(s) (truncated file?)", position=f"byte {pos}")

    def _layout_name(self) -> str:
        return "DVS128" if self.layout == K.LAYOUT_DVS128 else "DAVIS"

    def _set_counts(self, counts: np.ndarray, state: np.ndarray, final: bool) -> None:
        broken = int(counts[K.CNT_IMU_BROKEN]) + (1 if final and state[K.ST_IMU_NEXT] >= 0 else 0)
        self.skipped = {"aps_samples": int(counts[K.CNT_APS]),
                        "special_events": int(counts[K.CNT_SPECIAL]),
                        "imu_incomplete_samples": broken}
        self.counts = {"timestamp_wraps": int(counts[K.CNT_WRAPS])}
        self.repairs["timestamp_resets"] = int(counts[K.CNT_RESETS])

    def _emit(self, out, n: int, first: int) -> EventArray:
        t, x, y, p, off = (a[:n].copy() for a in out)
        self._offsets.record(first, off)
        return EventArray(t, x, y, p, self.width, self.height)

    @staticmethod
    def _imu(imu, m: int, want: bool):
        if not want:
            return None
        return tuple(a[:m].copy() for a in imu)

    # -- EventSource API ----------------------------------------------------------------------
    def position_of(self, event_index: int) -> str:
        """``byte N`` of the record of event ``event_index`` (exact in the latest chunk)."""
        return self._offsets.position_of(event_index)

    def metadata(self) -> dict[str, Any]:
        size = os.path.getsize(self.path)
        scale = imu_scale(self.header.prefs)
        return {
            "format": "jAER AEDAT 2.0",
            "chip": self.header.chip or "unknown",
            "chip_class": self.header.chip_class,
            "address_layout": self._layout_name(),
            "sensor_source": self.sensor_source,
            "data_offset": self.data_offset,
            "records": (size - self.data_offset) // RECORD_BYTES,
            **self.counts,
            "imu_gyro_full_scale": f"{scale.gyro_full_scale_deg_s} deg/s ({scale.gyro_source})",
            "imu_accel_full_scale": f"{scale.accel_full_scale_g} g ({scale.accel_source})",
        }


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False, **options) -> Aedat2Source:
    """Open a jAER AEDAT 2.0 file as a streaming source of its DVS events."""
    return Aedat2Source(path, width=width, height=height, sort=sort,
                        drop_off_sensor=drop_off_sensor, **options)


def read_imu(source: Aedat2Source) -> tuple[ImuSamples | None, np.ndarray]:
    """The IMU samples of the file (camera frame, rad/s and m/s^2) and their temperatures (°C),
    in one decoding pass; (None, empty) if the file has none."""
    scale = imu_scale(source.header.prefs)
    parts = [imu for _, imu in source.decode(want_imu=True) if imu is not None and len(imu[0])]
    if not parts:
        return None, np.empty(0)
    t = np.concatenate([p[0] for p in parts])
    raw = np.concatenate([p[1] for p in parts]).astype(np.float64)
    gyro = raw[:, 4:7] * IMU_AXIS_SIGN * scale.gyro_rad_s_per_lsb
    accel = raw[:, 0:3] * IMU_AXIS_SIGN * scale.accel_m_s2_per_lsb
    imu = ImuSamples(t, gyro, accel, info={
        "path": source.path, "format": "jAER AEDAT 2.0 IMU6",
        "gyro_full_scale_deg_s": scale.gyro_full_scale_deg_s, "gyro_scale_source": scale.gyro_source,
        "accel_full_scale_g": scale.accel_full_scale_g, "accel_scale_source": scale.accel_source,
        "frame": "camera (x right, y down, z forward)"})
    bad = np.flatnonzero(t[1:] < t[:-1])
    if bad.size:
        offs = np.concatenate([p[2] for p in parts])
        k = int(bad[0]) + 1
        raise EventFileError(source.path, f"IMU timestamp {t[k]} us is earlier than the previous "
                             f"sample's {t[k - 1]} us", position=f"byte {int(offs[k])}")
    return imu, raw[:, 3] / 340.0 + 35.0


def default_camera(source: Aedat2Source):
    """The calibration used when none is given (:func:`pcaflow.calib.davis.recording_camera`:
    ``calib.txt`` beside the file, else the nominal camera of the chip with the header's lens
    focal length). Returns ``(camera or None, where it came from)``."""
    from pcaflow.calib.davis import recording_camera
    focal, key = lens_focal_mm(source.header.prefs)
    return recording_camera(source.path, source.header.chip, source.width, source.height,
                            focal, key)


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False, **options) -> Sequence:
    """Events, IMU samples (camera frame, rad/s, m/s^2) and a camera of an AEDAT 2.0 file.

    ``extra``: ``imu_temperature_c`` (float64 per IMU sample), ``camera_source`` (see
    :func:`default_camera`), ``metadata``.
    """
    source = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, **options)
    imu, temperature = read_imu(source)
    camera, camera_source = default_camera(source)
    return Sequence(path=source.path, events=source, camera=camera, imu=imu,
                    extra={"imu_temperature_c": temperature, "camera_source": camera_source})
