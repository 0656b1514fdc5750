"""Event Camera Dataset (Mueggler et al. 2017) layout: reader and writer.

A sequence directory holds ``events.txt`` (or ``events.zip`` containing it), ``calib.txt`` (or
a Kalibr ``camchain.yaml``), ``groundtruth.txt``, ``imu.txt`` and ``images.txt``; any of them but the events may be missing.
The format carries no sensor size: the default is the DAVIS240C's 240x180 (or the resolution of
a ``camchain.yaml`` beside the events, or the size a ``simulation.toml`` of ``pcaflow simulate``
states); give ``width`` and ``height`` for other sensors. See ``docs/formats.md``.
"""

from __future__ import annotations

import lzma
import os
import struct
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pcaflow.atomic import atomic_path
from pcaflow.datasets.formats import ecd_kernels
from pcaflow.datasets.events import DEFAULT_CHUNK_EVENTS, EventArray, EventSource
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError, relayed

DEFAULT_WIDTH, DEFAULT_HEIGHT = 240, 180
_BLOCK_BYTES = 8 << 20
# The shortest event line, "0 0 0 0\n", has 8 bytes: a block never yields more events.
_MIN_LINE_BYTES = 8
# What zipfile and its decompressors raise on a corrupt archive or member: a bad deflate
# stream (zlib.error), a bad CRC (BadZipFile), a cut member (EOFError), an unsupported or
# encrypted member (NotImplementedError, RuntimeError), bzip2 / lzma garbage (OSError,
# LZMAError), absurd header fields (ValueError, OverflowError).
_ZIP_ERRORS = (OSError, zipfile.BadZipFile, EOFError, zlib.error, lzma.LZMAError,
               NotImplementedError, RuntimeError, ValueError, OverflowError, struct.error)


class EcdTextSource(EventSource):
    """Streams ``events.txt`` (plain, or the member ``events.txt`` of a ``.zip``)."""

    def __init__(self, path, width=None, height=None, *, block_bytes: int = _BLOCK_BYTES,
                 **options):
        super().__init__(path, width or DEFAULT_WIDTH, height or DEFAULT_HEIGHT, **options)
        self.block_bytes = int(block_bytes)
        self._line_of_event: list[tuple[int, int, int]] = []  # (first event, its line, run length)
        #: Where the size came from when not the default or the caller (``pcaflow info``).
        self.sensor_source = ""
        if not Path(self.path).is_file():
            raise EventFileError(self.path, "no such file")
        if self.path.lower().endswith(".zip"):
            try:
                with zipfile.ZipFile(self.path) as z:
                    self._member = _zip_member(self.path, z)
            except _ZIP_ERRORS as exc:
                raise EventFileError(self.path, f"not a valid zip archive ({relayed(exc)})",
                                     position="zip central directory (end of file)") from exc
        else:
            self._member = None

    def _open(self):
        if self._member is None:
            return open(self.path, "rb")
        z = zipfile.ZipFile(self.path)
        return z.open(self._member)

    def _raw_chunks(self) -> Iterator[EventArray]:
        self._line_of_event = []
        line_base = 0      # lines fully consumed before the current buffer
        byte_base = 0      # file offset of the current buffer's start
        n_events = 0
        tail = b""
        try:
            f = self._open()
        except _ZIP_ERRORS as exc:
            where = f"zip member {self._member}" if self._member else "byte 0"
            raise EventFileError(self.path, f"cannot open ({relayed(exc)})", position=where) from exc
        with f:
            while True:
                try:
                    block = f.read(self.block_bytes)
                except _ZIP_ERRORS as exc:
                    where = f"byte {byte_base + len(tail)}"
                    if self._member is not None:
                        where += f" of zip member {self._member} (uncompressed)"
                    raise EventFileError(self.path, f"read failed, the file is truncated or "
                                         f"corrupt ({relayed(exc)})", position=where) from exc
                eof = not block
                data = tail + block
                if eof:
                    cut = len(data)
                else:
                    cut = data.rfind(b"\n") + 1
                    if cut == 0:
                        tail = data
                        continue
                buf = np.frombuffer(data, dtype=np.uint8, count=cut)
                chunk, lines = self._parse(buf, line_base, byte_base)
                if len(chunk):
                    self._line_of_event.append((n_events, line_base, len(chunk)))
                    n_events += len(chunk)
                    yield chunk
                line_base += lines
                byte_base += cut
                tail = data[cut:]
                if eof:
                    break

    def _parse(self, buf: np.ndarray, line_base: int, byte_base: int):
        cap = buf.size // _MIN_LINE_BYTES + 1
        t = np.empty(cap, np.int64)
        x = np.empty(cap, np.uint16)
        y = np.empty(cap, np.uint16)
        p = np.empty(cap, np.int8)
        n, status, lines, err_pos = ecd_kernels._parse_lines_kernel(buf, t, x, y, p)
        if status != ecd_kernels.OK:
            line_end = int(np.argmax(buf[err_pos:] == 10)) if np.any(buf[err_pos:] == 10) else buf.size - err_pos
            text = bytes(buf[err_pos:err_pos + min(line_end, 80)]).decode("utf-8", "replace")
            raise EventFileError(self.path, f"{ecd_kernels.ERROR_TEXT[status]}, found {text!r}",
                                 position=f"line {line_base + lines + 1} (byte {byte_base + err_pos})")
        return EventArray(t[:n].copy(), x[:n].copy(), y[:n].copy(), p[:n].copy(),
                          self.width, self.height), lines

    def count_bound(self) -> int | None:
        """The lines of a plain ``events.txt`` (one pass over its bytes; blank and comment
        lines count too); None for a zip member, which only decompressing would count."""
        if self._member is not None:
            return None
        lines = 0
        last = b"\n"
        buf = bytearray(self.block_bytes)
        try:
            with open(self.path, "rb", buffering=0) as f:
                while n := f.readinto(buf):
                    lines += buf.count(b"\n", 0, n)
                    last = buf[n - 1:n]
        except OSError as exc:
            raise EventFileError(self.path, f"read failed ({relayed(exc)})") from exc
        return lines + (last != b"\n")

    def position_of(self, event_index: int) -> str:
        # Data lines are consecutive within a block except for skipped blank/comment lines,
        # so the line is exact when the file has none of those (the ECD layout).
        for first, line0, count in self._line_of_event:
            if first <= event_index < first + count:
                return f"line {line0 + (event_index - first) + 1} (event #{event_index})"
        return f"event #{event_index}"

    def metadata(self):
        meta = {"format": "Event Camera Dataset text (t[s] x y p)",
                "member": self._member or os.path.basename(self.path)}
        if self.sensor_source:
            meta["sensor_source"] = self.sensor_source
        return meta


def _zip_member(path, z: zipfile.ZipFile) -> str:
    names = [n for n in z.namelist() if not n.endswith("/")]
    for n in names:
        if os.path.basename(n) == "events.txt":
            return n
    txt = [n for n in names if n.endswith(".txt")]
    if len(txt) == 1:
        return txt[0]
    raise EventFileError(path, f"zip archive has no events.txt (members: {names[:5]})",
                         position="zip central directory (end of file)")


def _events_file(path: Path) -> Path:
    if path.is_dir():
        for name in ("events.txt", "events.zip"):
            if (path / name).is_file():
                return path / name
        raise EventFileError(path, "Event Camera Dataset directory has no events.txt or events.zip")
    return path


def open_events(path, *, width=None, height=None, sort=False, drop_off_sensor=False,
                block_bytes: int = _BLOCK_BYTES) -> EcdTextSource:
    """Open ``events.txt``, ``events.zip`` or an ECD directory as a streaming source."""
    return EcdTextSource(_events_file(Path(path)), width, height, sort=sort,
                         drop_off_sensor=drop_off_sensor, block_bytes=block_bytes)


def open_sequence(path, *, width=None, height=None, sort=False, drop_off_sensor=False) -> Sequence:
    """Events plus, where the directory has them, calibration, IMU and ground-truth poses.

    The calibration is ``calib.txt`` or, for a lens it cannot hold (the simulator's
    equidistant one), a Kalibr ``camchain.yaml`` (camera ``cam0``), whose resolution is then
    the sensor size unless ``width`` / ``height`` are given (a different one is an error).
    See :func:`folder_camera` for a folder with both.
    """
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    chain = _folder_camchain(folder, width, height)
    given = width is not None and height is not None
    source = ""
    if chain is not None:   # load_calibration checked the size given against the file's
        width, height = chain.width, chain.height
        source = "" if given else "camchain.yaml resolution"
    simulated = _simulated_size(folder)
    if simulated is not None:
        if given and (width, height) != simulated:
            raise ConfigError(f"sensor {width}x{height} given, but {folder / 'simulation.toml'} "
                              f"simulated {simulated[0]}x{simulated[1]}")
        if not given and chain is None:
            width, height = simulated
            source = "simulation.toml [simulator] width, height"
    events = open_events(p, width=width, height=height, sort=sort, drop_off_sensor=drop_off_sensor)
    if source:
        events.sensor_source = source
    seq = Sequence(path=os.fspath(p), events=events)
    seq.camera = folder_camera(folder, events.width, events.height, chain)
    if (folder / "imu.txt").is_file():
        from pcaflow.datasets.formats.imu_io import read_ecd_imu
        seq.imu = read_ecd_imu(folder / "imu.txt")
    if (folder / "groundtruth.txt").is_file():
        from pcaflow.datasets.formats.trajectory_io import read_ecd_groundtruth
        seq.groundtruth = read_ecd_groundtruth(folder / "groundtruth.txt")
        seq.extra["groundtruth_frame"] = "camera"
    if (folder / "images.txt").is_file():
        with open(folder / "images.txt", "rb") as f:
            seq.extra["images"] = sum(1 for line in f if line.strip())
    if (folder / "groundtruth_flow.npz").is_file():
        seq.extra["groundtruth_flow"] = os.fspath(folder / "groundtruth_flow.npz")
    return seq


def _simulated_size(folder: Path) -> tuple[int, int] | None:
    """``(width, height)`` of a ``pcaflow simulate`` folder (its ``simulation.toml``), or None.
    The ECD layout carries no sensor size; the simulator's options do."""
    path = folder / "simulation.toml"
    if not path.is_file():
        return None
    from pcaflow.config import load_toml
    sim = load_toml(path).get("simulator", {})
    w, h = (sim.get(k) if isinstance(sim, dict) else None for k in ("width", "height"))
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
        raise ConfigError(f"{path}: [simulator] width and height must be positive integers "
                          f"(got {w!r}, {h!r})")
    return w, h


def _folder_camchain(folder: Path, width=None, height=None):
    if not (folder / "camchain.yaml").is_file():
        return None
    from pcaflow.calib import load_calibration
    return load_calibration(folder / "camchain.yaml", cam="cam0", width=width, height=height)


def folder_camera(folder, width: int, height: int, camchain=None):
    """The camera of an ECD folder for a ``width`` x ``height`` sensor, or None.

    ``calib.txt`` (radtan or none) or ``camchain.yaml`` (Kalibr, ``cam0``: any model, the only
    way to store an equidistant lens beside the events), whichever exists. A folder with both
    must have them agree (same model, intrinsics and coefficients to 1e-6 relative, a missing
    radtan ``k3`` counting as 0): then they are one camera and either is it; if they disagree,
    :class:`~pcaflow.errors.CalibrationError` names both, since nothing in the folder says which
    one the events were recorded with. ``camchain``: that file already loaded.
    """
    from pcaflow.calib import load_ecd_calib
    from pcaflow.errors import CalibrationError

    folder = Path(folder)
    chain = camchain if camchain is not None else _folder_camchain(folder, width, height)
    if not (folder / "calib.txt").is_file():
        return chain
    calib = load_ecd_calib(folder / "calib.txt", width=width, height=height)
    if chain is not None and not _same_camera(calib, chain):
        raise CalibrationError(
            folder / "calib.txt", f"disagrees with camchain.yaml beside it ({calib.distortion} "
            f"{calib.fx:g} {calib.fy:g} {calib.cx:g} {calib.cy:g} {list(calib.dist_coeffs)} vs "
            f"{chain.distortion} {chain.fx:g} {chain.fy:g} {chain.cx:g} {chain.cy:g} "
            f"{list(chain.dist_coeffs)}): remove the wrong one, or pass --calib")
    return calib


def _same_camera(a, b) -> bool:
    def coeffs(cam):
        c = np.zeros(8)
        c[:len(cam.dist_coeffs)] = cam.dist_coeffs
        return c
    return (a.distortion == b.distortion and (a.width, a.height) == (b.width, b.height)
            and np.allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=1e-6, atol=0)
            and np.allclose(coeffs(a), coeffs(b), rtol=1e-6, atol=1e-12))


def format_events_txt(events: EventArray) -> bytes:
    """The ``events.txt`` lines of ``events`` (``t`` written as seconds with 9 decimals)."""
    out = np.empty(40 * len(events) + 1, np.uint8)
    k = ecd_kernels._format_lines_kernel(events.t, events.x, events.y, events.p, out)
    return out[:k].tobytes()


def write_events_txt(path, events: EventArray | EventSource, *,
                     chunk_events: int = DEFAULT_CHUNK_EVENTS, progress=None) -> int:
    """Write events in the ECD ``events.txt`` layout, atomically; returns the event count.

    ``events`` may be an array or a streaming source (written chunk by chunk in bounded
    memory). ``progress``, if given, is called with the number of events written so far.
    """
    chunks = events.chunks(chunk_events) if isinstance(events, EventSource) else (
        events[i:i + chunk_events] for i in range(0, max(len(events), 1), chunk_events))
    n = 0
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            for c in chunks:
                f.write(format_events_txt(c))
                n += len(c)
                if progress is not None:
                    progress(n)
    return n

