"""The per-event flow file as HDF5 (``pcaflow flow --out FILE.h5``): streaming writer and reader.

The same columns, in the same row order (one row per input event), as the ``.npz`` of
:mod:`pcaflow.datasets.formats.flow_file`, one 1-D dataset per column at the file's root::

    t_us, t_ref_us   int64    microseconds, the input's own time base
    x, y             uint16   pixel column, row
    p                int8     polarity +1 / -1
    valid            bool
    reason           uint8    pcaflow.flow.result.Reason
    vx, vy           float32  px/s (NaN where not valid)
    vx_n, vy_n       float32  1/s, normalized coordinates (with a calibration)
    lifetime_s       float32  s
    planarity        float32  l_min / l_mid of the pca planarity test

The flow columns are float64 in memory and in the ``.npz``; here they are rounded to float32
(24-bit mantissa: relative error at most 2**-24 = 6e-8, about 7 significant digits, far below
the flow's own accuracy). Times stay int64, so they are exact. Root attributes: ``width``,
``height`` (int64), ``method`` (string), ``columns`` (the column names in the writer's order)
and ``pcaflow_flow_file`` (the layout version, 1).

Each dataset is chunked (:data:`CHUNK_ROWS` rows) and compressed with Blosc/zstd level 1 with
byte shuffle (``hdf5plugin``): on the 2.5 M-event simulated 6-DoF sequence it was 13.5 bytes per
event against gzip-1's 13.4 at 0.38x gzip's write time, and zstd level 5 saved 12 % more bytes at
6x the write time (docs/benchmarks.md). The writer streams chunk by chunk into resizable
datasets (bounded memory) and writes to a temporary renamed onto the target when complete
(:func:`pcaflow.atomic.atomic_path`, which also removes what a killed run left).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import h5py
import hdf5plugin
import numpy as np

from pcaflow.atomic import atomic_path
from pcaflow.datasets.events import EventArray
from pcaflow.datasets.formats.hdf5 import H5PY_ERRORS, h5_error
from pcaflow.errors import EventFileError, relayed

#: Layout version written to the root attribute ``pcaflow_flow_file``.
LAYOUT_VERSION = 1

#: Rows per HDF5 chunk.
CHUNK_ROWS = 1 << 16

#: Stored dtype of every known column; unknown columns keep the dtype they arrive with.
DTYPES = {"t_us": np.int64, "x": np.uint16, "y": np.uint16, "p": np.int8, "valid": np.bool_,
          "reason": np.uint8, "t_ref_us": np.int64, "vx": np.float32, "vy": np.float32,
          "lifetime_s": np.float32, "vx_n": np.float32, "vy_n": np.float32,
          "planarity": np.float32}

#: Columns rounded from float64 to float32 on writing.
FLOAT32_COLUMNS = tuple(k for k, v in DTYPES.items() if v is np.float32)


def _compression() -> dict:
    return dict(hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE))


def _stored(name: str, v: np.ndarray) -> np.ndarray:
    """``v`` in the stored dtype of column ``name`` (floats rounded to float32)."""
    want = DTYPES.get(name)
    if want is None:
        return v
    if want is np.float32:
        if v.dtype.kind != "f":
            raise ValueError(f"flow column {name} must be floating point, got {v.dtype}")
        return v.astype(np.float32, copy=False)
    if v.dtype != want:
        raise ValueError(f"flow column {name} must be {np.dtype(want)}, got {v.dtype}")
    return v


class FlowH5Writer:
    """Append events and their flow columns chunk by chunk into an HDF5 flow file; :meth:`close`
    renames the complete file onto ``path``. Use as a context manager: on an exception nothing
    is left under ``path``. The interface of :class:`~pcaflow.datasets.formats.flow_file.FlowFileWriter`.
    """

    def __init__(self, path, width: int, height: int, method: str):
        self.path = os.fspath(path)
        self.rows = 0
        self._names: list[str] = []
        self._ds: dict[str, h5py.Dataset] = {}
        self._stack = contextlib.ExitStack()
        try:
            tmp = self._stack.enter_context(atomic_path(self.path))
            # atomic_path holds the temporary flock'ed; HDF5's own file locking would clash
            self._f = self._stack.enter_context(h5py.File(tmp, "w", locking=False))
            self._f.attrs["pcaflow_flow_file"] = np.int64(LAYOUT_VERSION)
            self._f.attrs["width"] = np.int64(width)
            self._f.attrs["height"] = np.int64(height)
            self._f.attrs["method"] = str(method)
        except BaseException as exc:
            self._abort(exc)
            raise

    def append(self, events: EventArray, columns: dict[str, np.ndarray]) -> None:
        cols = {"t_us": events.t, "x": events.x, "y": events.y, "p": events.p, **columns}
        stored = {}
        for k, v in cols.items():
            v = np.asarray(v)
            if v.ndim != 1 or len(v) != len(events):
                raise ValueError(f"flow column {k} has shape {v.shape}, the chunk has "
                                 f"{len(events)} rows")
            stored[k] = _stored(k, v)
        if not self._ds:
            for k, v in stored.items():
                self._ds[k] = self._f.create_dataset(
                    k, shape=(0,), maxshape=(None,), dtype=v.dtype, chunks=(CHUNK_ROWS,),
                    **_compression())
                self._names.append(k)
        if set(stored) != set(self._ds):
            raise ValueError(f"columns {sorted(set(stored) ^ set(self._ds))} appear in some "
                             f"chunks only (after {self.rows} rows)")
        n = self.rows + len(events)
        for k, v in stored.items():
            ds = self._ds[k]
            if v.dtype != ds.dtype:
                raise ValueError(f"column {k} changed dtype from {ds.dtype} to {v.dtype}")
            ds.resize((n,))
            ds[self.rows:n] = v
        self.rows = n

    def close(self) -> None:
        try:
            self._f.attrs["columns"] = np.array(self._names, dtype=h5py.string_dtype())
        except BaseException as exc:
            self._abort(exc)
            raise
        self._stack.close()

    def _abort(self, exc: BaseException) -> None:
        # closes the HDF5 file, then atomic_path removes the temporary (it sees the exception)
        self._stack.__exit__(type(exc), exc, exc.__traceback__)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._stack.__exit__(exc_type, exc, tb)
        return False


class FlowH5Reader:
    """An HDF5 flow file opened for reading: ``width``, ``height``, ``method``, ``names``
    (columns in file order), ``rows``; :meth:`chunks` streams the columns, :meth:`close`.

    Every HDF5 failure (not HDF5, missing attribute or dataset, corrupt metadata or a corrupt
    compressed chunk) is an :class:`EventFileError` naming the file and the HDF5 object."""

    def __init__(self, path):
        self.path = os.fspath(path)
        try:
            self._f = h5py.File(self.path, "r")
        except FileNotFoundError:
            raise EventFileError(self.path, "no such file") from None
        except H5PY_ERRORS as err:
            raise EventFileError(self.path, f"not a readable HDF5 flow file ({relayed(err)})",
                                 position="byte 0 (HDF5 superblock)") from None
        try:
            self._read_layout()
        except BaseException:
            self._f.close()
            raise

    def _attr(self, name: str):
        try:
            if name not in self._f.attrs:
                raise EventFileError(self.path, f"not a pcaflow flow file: attribute {name} is "
                                     f"missing", position=f"HDF5 attribute /@{name}")
            return self._f.attrs[name]
        except H5PY_ERRORS as err:
            raise h5_error(self.path, f"/@{name}", err) from None

    def _read_layout(self) -> None:
        self._attr("pcaflow_flow_file")
        try:
            self.width = int(self._attr("width"))
            self.height = int(self._attr("height"))
            method = self._attr("method")
            self.method = method.decode() if isinstance(method, bytes) else str(method)
            self.names = [n.decode() if isinstance(n, bytes) else str(n)
                          for n in np.asarray(self._attr("columns")).reshape(-1)]
        except (TypeError, ValueError) as err:
            raise EventFileError(self.path, f"bad flow file attributes ({relayed(err)})",
                                 position="HDF5 attributes of /") from None
        self._ds = {}
        for k in self.names:
            try:
                if k not in self._f:
                    raise EventFileError(self.path, f"column {k} listed in /@columns is missing",
                                         position=f"HDF5 object /{k}")
                ds = self._f[k]
                ok = isinstance(ds, h5py.Dataset) and ds.ndim == 1
            except H5PY_ERRORS as err:
                raise h5_error(self.path, f"/{k}", err) from None
            if not ok:
                raise EventFileError(self.path, f"column {k} is not a 1-D dataset",
                                     position=f"HDF5 object /{k}")
            self._ds[k] = ds
        lengths = {k: ds.shape[0] for k, ds in self._ds.items()}
        self.rows = lengths.get("t_us", 0)
        bad = [k for k, n in lengths.items() if n != self.rows]
        if bad:
            raise EventFileError(self.path, f"flow columns {bad} do not have {self.rows} rows",
                                 position=f"HDF5 object /{bad[0]}")

    def chunks(self, rows: int = 1_000_000) -> Iterator[dict[str, np.ndarray]]:
        """The columns ``rows`` rows at a time, in file order (the last chunk may be shorter)."""
        for start in range(0, self.rows, rows):
            out = {}
            for k, ds in self._ds.items():
                try:
                    out[k] = ds[start:start + rows]
                except H5PY_ERRORS as err:
                    raise h5_error(self.path, f"/{k}", err) from None
            yield out

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
