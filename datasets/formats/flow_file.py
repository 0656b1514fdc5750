"""The per-event flow file written by ``pcaflow flow --out FILE.npz``.

One row per input event, in input order: ``t_us`` (int64), ``x``, ``y`` (uint16), ``p`` (int8),
``vx``, ``vy`` (float64, px/s), ``lifetime_s`` (float64), ``valid`` (bool), and ``reason``
(uint8 code, see ``pcaflow.flow.result.Reason``). With a calibration also ``vx_n``, ``vy_n``
(normalized-coordinate flow, 1/s); for the PCA methods ``t_ref_us`` (int64, the time the flow
describes); for ``pca`` also ``planarity`` (float64, ``l_min / l_mid`` of its planarity
test, NaN where no fit reached it). Scalars ``width``, ``height`` and ``method`` (string).

The writer streams: columns go chunk by chunk to temporary files in a ``.flowcols.XXXXXXXX/``
folder beside the output, and the ``.npz`` (a zip of ``.npy`` members, as ``numpy.savez``
writes it) is assembled at the end, so memory stays bounded for any stream length; the final
file appears atomically. The column folder is removed on every exit path Python sees; one left
by a killed run is removed by the next writer in the same folder (:mod:`pcaflow.atomic`).

``FILE.h5`` holds the same columns in the same order, compressed, with the float64 flow
columns rounded to float32 (:mod:`pcaflow.datasets.formats.flow_file_h5`).
:func:`open_flow_writer` picks the writer by suffix; :func:`read_flow_file` reads either
whole, :func:`iter_flow_file` streams either chunk by chunk.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import zipfile
from collections.abc import Iterator

import numpy as np

from pcaflow.atomic import atomic_path, scratch_dir
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError, EventFileError

REQUIRED = ("t_us", "x", "y", "p", "vx", "vy", "lifetime_s", "valid")

#: Suffixes of the flow files written and read, by layout.
SUFFIXES = (".npz", ".h5")

#: Rows per chunk of :func:`iter_flow_file`.
READ_CHUNK_ROWS = 1_000_000


class FlowFileWriter:
    """Append events and their flow columns chunk by chunk; :meth:`close` writes the file.

    Use as a context manager: on an exception nothing is left under ``path``.
    """

    def __init__(self, path, width: int, height: int, method: str):
        self.path = os.fspath(path)
        self.scalars = {"width": np.array(width), "height": np.array(height),
                        "method": np.array(method)}
        self._scratch = contextlib.ExitStack()
        self._dir = os.fspath(self._scratch.enter_context(
            scratch_dir(os.path.dirname(os.path.abspath(self.path)), ".flowcols.")))
        self._files: dict[str, tuple] = {}   # name -> (file, dtype)
        self.rows = 0

    def append(self, events: EventArray, columns: dict[str, np.ndarray]) -> None:
        cols = {"t_us": events.t, "x": events.x, "y": events.y, "p": events.p, **columns}
        for k, v in cols.items():
            if len(v) != len(events):
                raise ValueError(f"flow column {k} has {len(v)} rows, the chunk has {len(events)}")
            v = np.ascontiguousarray(v)
            if k not in self._files:
                if self.rows:
                    raise ValueError(f"column {k} appeared after {self.rows} rows")
                self._files[k] = (open(os.path.join(self._dir, k), "wb"), v.dtype)
            f, dtype = self._files[k]
            if v.dtype != dtype:
                raise ValueError(f"column {k} changed dtype from {dtype} to {v.dtype}")
            f.write(v.data)   # the contiguous buffer itself: no bytes copy
        self.rows += len(events)

    def close(self) -> None:
        try:
            self._write()
        finally:
            self._cleanup()

    def _write(self) -> None:
        for f, _ in self._files.values():
            f.close()
        with atomic_path(self.path) as tmp:
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
                for k, v in self.scalars.items():
                    with z.open(f"{k}.npy", "w") as m:
                        np.lib.format.write_array(m, v)
                for k, (_, dtype) in self._files.items():
                    with z.open(f"{k}.npy", "w", force_zip64=True) as m:
                        np.lib.format.write_array_header_1_0(
                            m, {"descr": np.lib.format.dtype_to_descr(dtype),
                                "fortran_order": False, "shape": (self.rows,)})
                        with open(os.path.join(self._dir, k), "rb") as f:
                            shutil.copyfileobj(f, m, 1 << 20)

    def _cleanup(self) -> None:
        for f, _ in self._files.values():
            f.close()
        self._scratch.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._cleanup()
        return False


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


def open_flow_writer(path, width: int, height: int, method: str):
    """The flow writer for ``path``'s suffix: :class:`FlowFileWriter` for ``.npz``,
    :class:`~pcaflow.datasets.formats.flow_file_h5.FlowH5Writer` for ``.h5``; a ConfigError for
    any other suffix."""
    if _suffix(path) == ".h5":
        from pcaflow.datasets.formats.flow_file_h5 import FlowH5Writer
        return FlowH5Writer(path, width, height, method)
    return FlowFileWriter(path, width, height, method)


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
