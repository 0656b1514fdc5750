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
the flow's own accuracy). Times stay int64, so they are exact.

**Packed columns** (:data:`PACKED`): a column that holds a value only on some rows is stored
at those rows only, in row order; its dataset's attribute ``rows_where`` names the boolean
dataset that marks them and ``fill`` says what the other rows read back as (``nan``, or
``t_us``: that row's own time). ``vx``, ``vy``, ``vx_n``, ``vy_n``, ``lifetime_s`` and
``t_ref_us`` are packed under ``valid`` (the flow result's contract: NaN, and for
``t_ref_us`` the event's own time, where not valid); ``planarity`` under ``masks/planarity``
(the rows a fit reached the planarity test). On the simulated 6-DoF checkerboard 15 % of the
rows are valid: the compressor then gets a seventh of the flow values instead of the NaN of
every row, which took two thirds of the write time (docs/benchmarks.md). The writer checks the
contract on every chunk: a value where the mask says none is an error, never dropped.
Readers return every column dense, one row per event, so the layout is invisible to them.

Root attributes: ``width``, ``height`` (int64), ``method`` (string), ``columns`` (the column
names in the writer's order) and ``pcaflow_flow_file`` (the layout version,
:data:`LAYOUT_VERSION`; version 1 files, every column dense, are read too).

Each dataset is chunked (:data:`CHUNK_ROWS` rows) and compressed with Blosc/lz4 level 9 with
bit shuffle (``hdf5plugin``): with the packed columns it wrote the 2.5 M-event simulated 6-DoF
sequence in 0.6x the time of Blosc/zstd-1 with byte shuffle, 6.8 against 7.0 bytes per event
(the seven real ECD windows: 7.4 against 7.2; docs/benchmarks.md). The writer streams chunk
by chunk into resizable datasets (bounded memory) and writes to a temporary renamed onto the
target when complete (:func:`pcaflow.atomic.atomic_path`, which also removes what a killed run
left).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import h5py
import hdf5plugin
import numpy as np

from pcaflow._jit import njit
from pcaflow.atomic import atomic_path
from pcaflow.datasets.events import EventArray
from pcaflow.datasets.formats.hdf5 import H5PY_ERRORS, h5_error
from pcaflow.errors import EventFileError, relayed

#: Layout version written to the root attribute ``pcaflow_flow_file`` (2: packed columns).
LAYOUT_VERSION = 2

#: Layout versions the reader understands.
READABLE_VERSIONS = (1, 2)

#: Rows per HDF5 chunk.
CHUNK_ROWS = 1 << 16

#: Stored dtype of every known column; unknown columns keep the dtype they arrive with.
DTYPES = {"t_us": np.int64, "x": np.uint16, "y": np.uint16, "p": np.int8, "valid": np.bool_,
          "reason": np.uint8, "t_ref_us": np.int64, "vx": np.float32, "vy": np.float32,
          "lifetime_s": np.float32, "vx_n": np.float32, "vy_n": np.float32,
          "planarity": np.float32}

#: Columns rounded from float64 to float32 on writing.
FLOAT32_COLUMNS = tuple(k for k, v in DTYPES.items() if v is np.float32)

#: Packed columns and the boolean dataset marking their rows: a column of the file, or a mask
#: under ``masks/`` that the writer makes (the rows where the column is not NaN).
PACKED = {"vx": "valid", "vy": "valid", "vx_n": "valid", "vy_n": "valid",
          "lifetime_s": "valid", "t_ref_us": "valid", "planarity": "masks/planarity"}

#: What a packed column's other rows read back as: NaN, or the row's ``t_us``.
FILLS = {"t_ref_us": "t_us"}


def _compression() -> dict:
    return dict(hdf5plugin.Blosc(cname="lz4", clevel=9, shuffle=hdf5plugin.Blosc.BITSHUFFLE))


def _stored_dtype(name: str, v: np.ndarray) -> np.dtype:
    """The dtype column ``name`` is stored in (floats as float32); ValueError for a wrong one."""
    want = DTYPES.get(name)
    if want is None:
        return v.dtype
    if want is np.float32:
        if v.dtype.kind != "f":
            raise ValueError(f"flow column {name} must be floating point, got {v.dtype}")
        return np.dtype(np.float32)
    if v.dtype != want:
        raise ValueError(f"flow column {name} must be {np.dtype(want)}, got {v.dtype}")
    return np.dtype(want)


@njit
def _pack_where(v, mask, ref, out):
    """Copy ``v[i]`` for the rows with ``mask[i]`` into ``out``, in order; return how many and
    the first row outside ``mask`` whose value is not its fill (``ref[i]``, or NaN when ``ref``
    is empty), -1 if none. ``out`` holds ``len(v)`` values. Branch-free on ``mask`` (every value
    is written at ``k``, which moves on only for the rows kept): a branch on the mask, as random
    as the flow's valid rows, made this 1.8x slower. The test suite has the numpy reference."""
    k = 0
    bad = -1
    use_ref = ref.shape[0] > 0
    for i in range(v.shape[0]):
        x = v[i]
        m = mask[i]
        out[k] = x
        k += m
        wrong = (x != ref[i]) if use_ref else (x == x)
        if wrong & (not m) & (bad < 0):
            bad = i
    return k, bad


@njit
def _pack_defined(v, out, mask):
    """Copy the values of ``v`` that are not NaN into ``out``, in order, and mark their rows
    in ``mask``; return how many. ``out`` holds ``len(v)`` values; branch-free as
    :func:`_pack_where` (4x faster than a branch per row). The test suite has the numpy
    reference."""
    k = 0
    for i in range(v.shape[0]):
        x = v[i]
        d = x == x
        mask[i] = d
        out[k] = x
        k += d
    return k


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _extend(ds: h5py.Dataset, v: np.ndarray) -> None:
    n = ds.shape[0]
    if len(v):
        ds.resize((n + len(v),))
        ds[n:] = v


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
        dtypes = {}
        for k, v in cols.items():
            v = cols[k] = np.asarray(v)
            if v.ndim != 1 or len(v) != len(events):
                raise ValueError(f"flow column {k} has shape {v.shape}, the chunk has "
                                 f"{len(events)} rows")
            dtypes[k] = _stored_dtype(k, v)
        if not self._ds:
            self._create(dtypes)
        if set(cols) != set(self._names):
            raise ValueError(f"columns {sorted(set(cols) ^ set(self._names))} appear in some "
                             f"chunks only (after {self.rows} rows)")
        for k, dtype in dtypes.items():
            if dtype != self._ds[k].dtype:
                raise ValueError(f"column {k} changed dtype from {self._ds[k].dtype} to {dtype}")
        stored = {k: cols[k].astype(dtypes[k], copy=False) for k in cols if k not in self._packed}
        packed = {}
        no_ref = np.empty(0, np.int64)
        for k, mask in self._packed.items():
            out = np.empty(len(events), dtypes[k])
            if mask in stored:
                fill = FILLS.get(k)
                n, bad = _pack_where(cols[k], stored[mask], stored[fill] if fill else no_ref, out)
                if bad >= 0:
                    raise ValueError(f"flow column {k} holds a value at row {self.rows + bad}, "
                                     f"where {mask} marks none (expected {fill or 'NaN'} there)")
            else:                       # a mask of its own: the rows that hold a value
                m = np.empty(len(events), np.bool_)
                n = _pack_defined(cols[k], out, m)
                _extend(self._ds[mask], m)
            packed[k] = out[:n]
        for k in self._names:
            _extend(self._ds[k], packed[k] if k in packed else stored[k])
        self.rows += len(events)

    def _create(self, dtypes: dict[str, np.dtype]) -> None:
        """The datasets of the first chunk's columns (and the masks of the packed ones)."""
        self._packed = {k: mask for k, mask in PACKED.items()
                        if k in dtypes and (mask.startswith("masks/") or mask in dtypes)}
        for k, dtype in dtypes.items():
            self._ds[k] = self._dataset(k, dtype)
            self._names.append(k)
            if k in self._packed:
                self._ds[k].attrs["rows_where"] = self._packed[k]
                self._ds[k].attrs["fill"] = FILLS.get(k, "nan")
        for mask in sorted(set(self._packed.values()) - set(dtypes)):
            self._ds[mask] = self._dataset(mask, np.dtype(np.bool_))

    def _dataset(self, name: str, dtype) -> h5py.Dataset:
        return self._f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                                      chunks=(CHUNK_ROWS,), **_compression())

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
    (columns in file order), ``rows``, ``layout_version``; :meth:`chunks` streams the columns,
    :meth:`close`.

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
        version = self._attr("pcaflow_flow_file")
        try:
            version = int(version)
            self.width = int(self._attr("width"))
            self.height = int(self._attr("height"))
            method = self._attr("method")
            self.method = method.decode() if isinstance(method, bytes) else str(method)
            self.names = [n.decode() if isinstance(n, bytes) else str(n)
                          for n in np.asarray(self._attr("columns")).reshape(-1)]
        except (TypeError, ValueError) as err:
            raise EventFileError(self.path, f"bad flow file attributes ({relayed(err)})",
                                 position="HDF5 attributes of /") from None
        self.layout_version = version
        if version not in READABLE_VERSIONS:
            raise EventFileError(self.path, f"flow file layout {version} is not one this pcaflow "
                                 f"reads ({', '.join(map(str, READABLE_VERSIONS))})",
                                 position="HDF5 attribute /@pcaflow_flow_file")
        self._ds = {k: self._dataset(k) for k in self._names_and_masks()}
        self._packed = {}                       # column -> (mask, fill)
        for k in self.names:
            try:
                attrs = dict(self._ds[k].attrs)
            except H5PY_ERRORS as err:
                raise h5_error(self.path, f"/{k}", err) from None
            if "rows_where" in attrs:
                mask, fill = (_text(attrs["rows_where"]), _text(attrs.get("fill", "nan")))
                if mask not in self._ds or (fill != "nan" and fill not in self.names):
                    raise EventFileError(self.path, f"packed column {k}: its mask {mask!r} or "
                                         f"fill {fill!r} is not in the file",
                                         position=f"HDF5 attributes of /{k}")
                self._packed[k] = (mask, fill)
        self.rows = self._ds["t_us"].shape[0] if "t_us" in self._ds else 0
        dense = [k for k in self._ds if k not in self._packed]
        bad = [k for k in dense if self._ds[k].shape[0] != self.rows]
        bad += [k for k in self._packed if self._ds[k].shape[0] > self.rows]
        if bad:
            raise EventFileError(self.path, f"flow columns {bad} do not have {self.rows} rows",
                                 position=f"HDF5 object /{bad[0]}")

    def _names_and_masks(self) -> list[str]:
        """The columns, then the ``masks/`` datasets of packed columns."""
        try:
            masks = [f"masks/{k}" for k in self._f["masks"]] if "masks" in self._f else []
        except H5PY_ERRORS as err:
            raise h5_error(self.path, "/masks", err) from None
        return self.names + masks

    def _dataset(self, k: str) -> h5py.Dataset:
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
        return ds

    def _read(self, k: str, start: int, stop: int) -> np.ndarray:
        try:
            return self._ds[k][start:stop]
        except H5PY_ERRORS as err:
            raise h5_error(self.path, f"/{k}", err) from None

    def chunks(self, rows: int = 1_000_000) -> Iterator[dict[str, np.ndarray]]:
        """The columns ``rows`` rows at a time, in file order (the last chunk may be shorter);
        packed columns come back dense, their other rows filled."""
        cursor = {k: 0 for k in self._packed}
        for start in range(0, self.rows, rows):
            stop = min(start + rows, self.rows)
            out = {k: self._read(k, start, stop) for k in self._ds if k not in self._packed}
            for k, (mask, fill) in self._packed.items():
                m = out[mask]
                if m.dtype != np.bool_:
                    raise EventFileError(self.path, f"mask {mask} of column {k} is not boolean",
                                         position=f"HDF5 object /{mask}")
                n = int(np.count_nonzero(m))
                values = self._read(k, cursor[k], cursor[k] + n)
                if len(values) != n:
                    raise EventFileError(self.path, f"packed column {k} ends at value "
                                         f"{cursor[k] + len(values)}, but {mask} marks more "
                                         f"rows (by row {stop})", position=f"HDF5 object /{k}")
                cursor[k] += n
                if fill == "nan":
                    dense = np.full(stop - start, np.nan, values.dtype)
                else:
                    dense = out[fill].astype(values.dtype, copy=True)
                dense[m] = values
                out[k] = dense
            yield {k: out[k] for k in self.names}
        short = [k for k, c in cursor.items() if c != self._ds[k].shape[0]] if self.rows else []
        if short:
            k = short[0]
            raise EventFileError(self.path, f"packed column {k} has {self._ds[k].shape[0]} "
                                 f"values, but {self._packed[k][0]} marks {cursor[k]} rows",
                                 position=f"HDF5 object /{k}")

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
