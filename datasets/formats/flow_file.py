"""The per-event flow file written by ``pcaflow flow --out FILE.npz``.

One row per input event, in input order: ``t_us`` (int64), ``x``, ``y`` (uint16), ``p`` (int8),
``vx``, ``vy`` (float64, px/s), ``lifetime_s`` (float64), ``valid`` (bool), and ``reason``
(uint8 code, see ``pcaflow.flow.result.Reason``). With a calibration also ``vx_n``, ``vy_n``
(normalized-coordinate flow, 1/s); for the PCA methods ``t_ref_us`` (int64, the time the flow
describes); for ``pca`` also ``planarity`` (float64, ``l_min / l_mid`` of its planarity
test, NaN where no fit reached it). Scalars ``width``, ``height`` and ``method`` (string).

The ``.npz`` is a zip of ``.npy`` members, one per column, as ``numpy.savez`` writes it. The
writer streams, so memory stays bounded for any stream length: where the source states how
many events it holds (HDF5, MATLAB, the lines of an ECD text, the records of a Prophesee
``.dat``), each column's rows go straight to their place in the final file
(:mod:`.zip_stored` writes the archive around them); otherwise they go chunk by chunk to files
in a ``.flowcols.XXXXXXXX/`` folder beside the output and are copied into the ``.npz`` at the
end. The final file appears atomically. The column folder is removed on every exit path
Python sees; one left by a killed run is removed by the next writer in the same folder
(:mod:`pcaflow.atomic`).

``FILE.h5`` holds the same columns in the same order, compressed, with the float64 flow
columns rounded to float32 (:mod:`pcaflow.datasets.formats.flow_file_h5`).
:func:`open_flow_writer` picks the writer by suffix; :func:`read_flow_file` reads either
whole, :func:`iter_flow_file` streams either chunk by chunk.
"""

from __future__ import annotations

import contextlib
import io
import os
import zipfile
import zlib
from collections.abc import Iterator

import numpy as np

from pcaflow.atomic import atomic_path, scratch_dir
from pcaflow.datasets.formats import zip_stored
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError, EventFileError

REQUIRED = ("t_us", "x", "y", "p", "vx", "vy", "lifetime_s", "valid")

#: Suffixes of the flow files written and read, by layout.
SUFFIXES = (".npz", ".h5")

#: Rows per chunk of :func:`iter_flow_file`.
READ_CHUNK_ROWS = 1_000_000


class FlowFileWriter:
    """Append events and their flow columns chunk by chunk; :meth:`close` writes the file.

    ``rows_hint``: at least as many rows as will be appended, when the source states it
    (:meth:`~pcaflow.datasets.events.EventSource.count_bound`). Each column's rows are then
    written once, straight to their place in the final ``.npz`` (room for ``rows_hint`` rows
    each; where fewer come, :meth:`close` moves the columns together). Without a hint, or once
    more rows come than it said, the columns go to files of a scratch folder beside the output
    and :meth:`close` copies them into place: a second write of every byte. Use as a context
    manager: on an exception nothing is left under ``path``.
    """

    def __init__(self, path, width: int, height: int, method: str,
                 rows_hint: int | None = None):
        self.path = os.fspath(path)
        self.scalars = {"width": np.array(width), "height": np.array(height),
                        "method": np.array(method)}
        self.rows = 0
        self._capacity = int(rows_hint) if rows_hint is not None and rows_hint > 0 else None
        self._dtypes: dict[str, np.dtype] = {}
        self._placed: dict[str, int] = {}     # name -> offset of its first row in the file
        self._crc: dict[str, int] = {}        # name -> CRC-32 of its member so far (placed)
        self._spilled: dict[str, object] = {}  # name -> scratch file of its rows
        self._stack = contextlib.ExitStack()
        try:
            tmp = self._stack.enter_context(atomic_path(self.path))
            self._fd = os.open(tmp, os.O_RDWR)
            self._stack.callback(os.close, self._fd)
        except BaseException as exc:
            self._abort(exc)
            raise

    def append(self, events: EventArray, columns: dict[str, np.ndarray]) -> None:
        cols = {"t_us": events.t, "x": events.x, "y": events.y, "p": events.p, **columns}
        for k, v in cols.items():
            v = cols[k] = np.ascontiguousarray(v)
            if v.ndim != 1 or len(v) != len(events):
                raise ValueError(f"flow column {k} has shape {v.shape}, the chunk has "
                                 f"{len(events)} rows")
            if k in self._dtypes and v.dtype != self._dtypes[k]:
                raise ValueError(f"column {k} changed dtype from {self._dtypes[k]} to {v.dtype}")
        if self._dtypes and set(cols) != set(self._dtypes):
            raise ValueError(f"columns {sorted(set(cols) ^ set(self._dtypes))} appear in some "
                             f"chunks only (after {self.rows} rows)")
        try:
            if not self._dtypes:
                self._dtypes = {k: v.dtype for k, v in cols.items()}
                if self._capacity is not None:
                    headers, starts, _ = self._layout(self._capacity)
                    self._placed = dict(zip(cols, starts))
                    self._crc = {k: zlib.crc32(h) for k, h in zip(cols, headers)}
            if self._placed and self.rows + len(events) > self._capacity:
                self._spill()
            for k, v in cols.items():
                raw = v.view(np.uint8)
                if self._placed:
                    self._crc[k] = zlib.crc32(raw, self._crc[k])
                    zip_stored.pwrite_all(self._fd, raw, self._placed[k] + self.rows * v.dtype.itemsize)
                else:
                    self._spill_file(k).write(raw)
        except BaseException as exc:
            self._abort(exc)
            raise
        self.rows += len(events)

    def _scalar_members(self) -> list[tuple[str, bytes]]:
        out = []
        for k, v in self.scalars.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, v)
            out.append((f"{k}.npy", buf.getvalue()))
        return out

    def _layout(self, rows: int) -> tuple[list[bytes], list[int], int]:
        """For ``rows`` rows: the ``.npy`` header of each column, where its first row goes, and
        where the columns end. The scalars come first, then the columns in order, each a member
        (local header, ``.npy`` header, rows), as ``numpy.savez`` orders them."""
        headers, starts = [], []
        at = sum(zip_stored.local_header_bytes(name) + len(data)
                 for name, data in self._scalar_members())
        for k, dtype in self._dtypes.items():
            buf = io.BytesIO()
            np.lib.format.write_array_header_1_0(
                buf, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                      "shape": (rows,)})
            headers.append(buf.getvalue())
            at += zip_stored.local_header_bytes(f"{k}.npy") + len(headers[-1])
            starts.append(at)
            at += rows * dtype.itemsize
        return headers, starts, at

    def _spill_file(self, k: str):
        if k not in self._spilled:
            if not self._spilled:
                self._dir = os.fspath(self._stack.enter_context(
                    scratch_dir(os.path.dirname(os.path.abspath(self.path)), ".flowcols.")))
            self._spilled[k] = self._stack.enter_context(open(os.path.join(self._dir, k), "w+b"))
        return self._spilled[k]

    def _spill(self) -> None:
        """More rows than the hint said: the rows placed so far move to the scratch files."""
        for k, dtype in self._dtypes.items():
            f = self._spill_file(k)
            f.flush()
            _copy_range(self._fd, self._placed[k], f.fileno(), f.tell(), self.rows * dtype.itemsize)
            f.seek(0, os.SEEK_END)
        self._placed = {}

    def close(self) -> None:
        try:
            self._write()
        except BaseException as exc:
            self._abort(exc)
            raise
        self._stack.close()

    def _write(self) -> None:
        headers, starts, end = self._layout(self.rows)
        exact = bool(self._placed) and self.rows == self._capacity
        members = []
        at = 0
        for name, data in self._scalar_members():
            members.append(zip_stored.Member(name, at, len(data), zlib.crc32(data)))
            at += zip_stored.local_header_bytes(name)
            zip_stored.pwrite_all(self._fd, data, at)
            at += len(data)
        for (k, dtype), header, start in zip(self._dtypes.items(), headers, starts):
            size = self.rows * dtype.itemsize
            if exact:
                crc = self._crc[k]
            elif self._placed:
                # fewer rows than the hint: the columns move together (a column's new start
                # is never after its placed one, so the forward copy is safe)
                crc = _copy_range(self._fd, self._placed[k], self._fd, start, size,
                                  zlib.crc32(header))
            else:
                f = self._spilled[k]
                f.flush()
                crc = _copy_range(f.fileno(), 0, self._fd, start, size, zlib.crc32(header))
            zip_stored.pwrite_all(self._fd, header, start - len(header))
            name = f"{k}.npy"
            offset = start - len(header) - zip_stored.local_header_bytes(name)
            members.append(zip_stored.Member(name, offset, len(header) + size, crc))
        os.ftruncate(self._fd, zip_stored.write_structure(self._fd, members, end))

    def _abort(self, exc: BaseException) -> None:
        # closes the files, then atomic_path removes the temporary (it sees the exception)
        self._stack.__exit__(type(exc), exc, exc.__traceback__)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._stack.__exit__(exc_type, exc, tb)
        return False


#: Bytes per read of :func:`_copy_range`.
_COPY_BYTES = 16 << 20


def _copy_range(src: int, src_offset: int, dst: int, dst_offset: int, size: int,
                crc: int = 0) -> int:
    """Copy ``size`` bytes between file descriptors (front to back: safe within one file
    when ``dst_offset <= src_offset``; nothing is written where source and destination are
    the same bytes) and return the CRC-32 of the bytes, continued from ``crc``."""
    same = src == dst and src_offset == dst_offset
    done = 0
    while done < size:
        block = os.pread(src, min(_COPY_BYTES, size - done), src_offset + done)
        if not block:
            raise OSError(f"unexpected end of file at byte {src_offset + done} of a flow column")
        crc = zlib.crc32(block, crc)
        if not same:
            zip_stored.pwrite_all(dst, block, dst_offset + done)
        done += len(block)
    return crc


def read_flow_npz(path) -> dict[str, np.ndarray]:
    """Read a flow file back; checks the required columns and their lengths."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise EventFileError(path, f"not a readable flow .npz ({exc})") from None
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise EventFileError(path, f"flow file lacks columns {missing}")
    n = len(data["t_us"])
    bad = [k for k in REQUIRED if len(data[k]) != n]
    if bad:
        raise EventFileError(path, f"flow columns {bad} do not have {n} rows")
    return data


def _suffix(path) -> str:
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    if suffix not in SUFFIXES:
        raise ConfigError(f"a flow file must end in {' or '.join(SUFFIXES)}, got {path}")
    return suffix


def open_flow_writer(path, width: int, height: int, method: str, rows_hint: int | None = None):
    """The flow writer for ``path``'s suffix: :class:`FlowFileWriter` for ``.npz`` (with
    ``rows_hint``, see there), :class:`~pcaflow.datasets.formats.flow_file_h5.FlowH5Writer` for
    ``.h5`` (which needs no hint); a ConfigError for any other suffix."""
    if _suffix(path) == ".h5":
        from pcaflow.datasets.formats.flow_file_h5 import FlowH5Writer
        return FlowH5Writer(path, width, height, method)
    return FlowFileWriter(path, width, height, method, rows_hint)


class _NpzColumns:
    """The 1-D ``.npy`` members of a flow ``.npz`` opened for streaming, without loading them."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.scalars: dict[str, np.ndarray] = {}
        self._members: dict[str, tuple] = {}   # name -> (zip member stream, dtype, rows)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except FileNotFoundError:
            raise EventFileError(path, "no such file") from None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise EventFileError(path, f"not a readable flow .npz ({exc})") from None
        try:
            for info in self._zip.infolist():
                name = info.filename.removesuffix(".npy")
                m = self._zip.open(info)
                version = np.lib.format.read_magic(m)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(m)
                if dtype.hasobject or fortran and len(shape) > 1:
                    raise ValueError(f"member {info.filename} is not a plain column")
                if len(shape) == 0:
                    m.close()
                    with self._zip.open(info) as s:
                        self.scalars[name] = np.lib.format.read_array(s, allow_pickle=False)
                elif len(shape) == 1:
                    self._members[name] = (m, dtype, shape[0])
                else:
                    m.close()
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            self.close()
            raise EventFileError(path, f"not a readable flow .npz ({exc})") from None
        except BaseException:
            self.close()
            raise
        self.names = list(self._members)
        self.rows = self._members["t_us"][2] if "t_us" in self._members else 0
        bad = [k for k, (_, _, n) in self._members.items() if n != self.rows]
        if bad:
            self.close()
            raise EventFileError(path, f"flow columns {bad} do not have {self.rows} rows")

    def chunks(self, rows: int) -> Iterator[dict[str, np.ndarray]]:
        for start in range(0, self.rows, rows):
            k_rows = min(rows, self.rows - start)
            out = {}
            for k, (m, dtype, _) in self._members.items():
                try:
                    raw = m.read(k_rows * dtype.itemsize)
                except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                    raise EventFileError(self.path, f"member {k}.npy unreadable ({exc})",
                                         position=f"{k}.npy row {start}") from None
                if len(raw) != k_rows * dtype.itemsize:
                    raise EventFileError(self.path, f"member {k}.npy is truncated",
                                         position=f"{k}.npy row {start}")
                out[k] = np.frombuffer(raw, dtype).copy()
            yield out

    def close(self) -> None:
        for m, _, _ in self._members.values():
            m.close()
        self._zip.close()


def _open_columns(path):
    if _suffix(path) == ".h5":
        from pcaflow.datasets.formats.flow_file_h5 import FlowH5Reader
        reader = FlowH5Reader(path)
        scalars = {"width": np.array(reader.width), "height": np.array(reader.height),
                   "method": np.array(reader.method)}
    else:
        reader = _NpzColumns(path)
        scalars = reader.scalars
    missing = [k for k in REQUIRED if k not in reader.names]
    if missing:
        reader.close()
        raise EventFileError(path, f"flow file lacks columns {missing}")
    return reader, scalars


def iter_flow_file(path, chunk_rows: int = READ_CHUNK_ROWS) -> Iterator[dict[str, np.ndarray]]:
    """Stream a flow file (``.npz`` or ``.h5``): dicts of its columns, ``chunk_rows`` rows at a
    time, in row order (bounded memory). Each dict also holds the scalars ``width``,
    ``height``, ``method`` (0-d arrays). Columns and order are the same for both layouts; the
    ``.h5`` gives the flow columns as float32 (see :mod:`.flow_file_h5`)."""
    if chunk_rows <= 0:
        raise ConfigError(f"chunk size must be positive, got {chunk_rows}")
    reader, scalars = _open_columns(path)
    try:
        for cols in reader.chunks(chunk_rows):
            yield {**scalars, **cols}
    finally:
        reader.close()


def read_flow_file(path) -> dict[str, np.ndarray]:
    """Read a flow file (``.npz`` or ``.h5``, by suffix) whole: its columns (one row per input
    event) and the scalars ``width``, ``height``, ``method`` (0-d arrays), as
    :func:`read_flow_npz` returns them. The ``.h5`` gives the flow columns as float32."""
    if _suffix(path) == ".npz":
        return read_flow_npz(path)
    reader, scalars = _open_columns(path)
    try:
        parts = list(reader.chunks(max(reader.rows, 1)))
        names = reader.names
    finally:
        reader.close()
    if parts:
        return {**scalars, **parts[0]}
    from pcaflow.datasets.formats.flow_file_h5 import DTYPES
    return {**scalars, **{k: np.empty(0, DTYPES.get(k, np.float64)) for k in names}}


def is_flow_file(path) -> bool:
    """True for a path ``pcaflow info`` reads as a flow file: a ``.npz`` (no event format uses
    it), or an ``.h5`` whose root has the ``pcaflow_flow_file`` attribute (an ``.h5`` without it
    is read as events; one h5py cannot open is left to that reader's error)."""
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    if suffix == ".npz":
        return True
    if suffix != ".h5" or not os.path.isfile(path):
        return False
    import h5py
    from pcaflow.datasets.formats.hdf5 import H5PY_ERRORS
    try:
        with h5py.File(path, "r") as f:
            return "pcaflow_flow_file" in f.attrs
    except (OSError, *H5PY_ERRORS):
        return False


#: log10 bin edges of :func:`flow_file_info`'s speed and lifetime quantiles: 0.002 dex wide, so
#: a quantile is within 0.5 % of the exact one, in bounded memory.
_QUANTILE_EDGES = np.linspace(-6.0, 8.0, 7001)
#: Quantiles :func:`flow_file_info` reports.
INFO_QUANTILES = (0.1, 0.5, 0.9)


def _log_quantiles(hist: np.ndarray) -> list[float] | None:
    """:data:`INFO_QUANTILES` of the values a :data:`_QUANTILE_EDGES` histogram counts (bin
    centres), None when it is empty."""
    total = int(hist.sum())
    if not total:
        return None
    cum = np.cumsum(hist)
    centres = 10.0 ** (0.5 * (_QUANTILE_EDGES[:-1] + _QUANTILE_EDGES[1:]))
    return [float(centres[int(np.searchsorted(cum, q * total, side="left"))])
            for q in INFO_QUANTILES]


def flow_file_info(path, progress=None) -> dict:
    """What a flow file (``.npz`` or ``.h5``) holds, in one streaming pass: method, sensor,
    rows, time span, the rows with flow and the count of each ``reason`` code (``reasons``:
    code -> rows; :class:`pcaflow.flow.result.Reason` names them), the 10 / 50 / 90 %
    quantiles of the speed ``|(vx, vy)|`` (px/s) and of the lifetime (s) over the rows with
    flow (:data:`_QUANTILE_EDGES`: within 0.5 %), and the columns. ``progress(rows_done)`` is
    called after each chunk."""
    reader, scalars = _open_columns(path)
    rows = valid = 0
    t_first = t_last = None
    reasons = np.zeros(256, np.int64)
    speed_hist = np.zeros(len(_QUANTILE_EDGES) - 1, np.int64)
    life_hist = np.zeros_like(speed_hist)
    try:
        names = list(reader.names)
        layout = (f".h5, layout {reader.layout_version}" if _suffix(path) == ".h5" else ".npz")
        for cols in reader.chunks(READ_CHUNK_ROWS):
            n = len(cols["t_us"])
            if not n:
                continue
            if t_first is None:
                t_first = int(cols["t_us"][0])
            t_last = int(cols["t_us"][-1])
            ok = cols["valid"].astype(bool)
            valid += int(ok.sum())
            reasons += np.bincount(cols["reason"].astype(np.int64), minlength=256)[:256]
            speed = np.hypot(cols["vx"][ok].astype(np.float64), cols["vy"][ok].astype(np.float64))
            life = cols["lifetime_s"][ok].astype(np.float64)
            for values, hist in ((speed, speed_hist), (life, life_hist)):
                values = values[np.isfinite(values) & (values > 0)]
                hist += np.histogram(np.log10(values), _QUANTILE_EDGES)[0]
            rows += n
            if progress is not None:
                progress(rows)
    finally:
        reader.close()
    return {"path": os.fspath(path), "layout": layout, "method": str(scalars["method"]),
            "sensor": f"{int(scalars['width'])}x{int(scalars['height'])}", "rows": rows,
            "t_first_us": t_first, "t_last_us": t_last,
            "duration_s": None if t_first is None else (t_last - t_first) * 1e-6,
            "with_flow": valid, "with_flow_fraction": valid / rows if rows else None,
            "reasons": {k: int(c) for k, c in enumerate(reasons) if c},
            "speed_px_s_quantiles": _log_quantiles(speed_hist),
            "lifetime_s_quantiles": _log_quantiles(life_hist), "columns": names}
