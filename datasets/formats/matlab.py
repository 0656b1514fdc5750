"""MATLAB ``.mat`` event files in the layout of the event-lifetime code (rpg_event_lifetime).

Layout: one variable ``events``, an (N, 4) numeric array with columns ``x``, ``y``, polarity,
``t``: pixel coordinates, polarity +1 / -1 (0 is read as -1), time in microseconds. The four
recordings of ``shared/data/lifetime`` store it as MATLAB class double holding integers (the file
keeps them as int32).

Coordinates: although MATLAB indexes from 1, these files are 0-based: in all four recordings
both x and y span exactly 0..127 (each value 0 and 127 occurs; 128 never does), so they are
taken as they are. ``one_based=True`` subtracts 1 for files exported with MATLAB indices.
The sensor is a DVS128 (128x128) unless ``width`` / ``height`` are given.

MAT versions: v5 / v7 files (zlib-compressed variables) are read with ``scipy.io.loadmat``; a
compressed variable can only be decompressed whole, so the array is held in memory (16 bytes an
event as int32) and handed out in chunks. v7.3 files are HDF5: read with ``h5py``, in slices of
the dataset (bounded memory). MATLAB stores arrays column-major, so an (N, 4) variable is an
HDF5 dataset of shape (4, N); a (N, 4) dataset (written by other tools) is accepted too.
Positions in errors are MATLAB's 1-based ``events(row,column)`` (or the HDF5 object of a v7.3
file's corrupt metadata). Times must be >= 0 us.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import h5py
import numpy as np
import scipy.io
from scipy.io.matlab import matfile_version

from pcaflow.datasets.events import DEFAULT_CHUNK_EVENTS, EventArray, EventSource
from pcaflow.datasets.formats.hdf5 import H5PY_ERRORS, h5_error
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError, PcaflowError, relayed

#: DVS128 sensor size, the default.
DVS128_WIDTH, DVS128_HEIGHT = 128, 128

_COLUMNS = ("x", "y", "polarity", "t")


def _version(path: str) -> tuple[int, int]:
    if not os.path.exists(path):
        raise EventFileError(path, "no such file")
    if os.path.getsize(path) == 0:
        raise EventFileError(path, "file is empty (0 bytes)", position="byte 0")
    try:
        return matfile_version(path)
    except Exception as err:  # scipy raises ValueError, MatReadError, IndexError, ...
        raise EventFileError(path, f"not a MATLAB .mat file: {err}", position="byte 0") from err


class MatSource(EventSource):
    """Events of the ``events`` variable of a ``.mat`` file (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 variable: str = "events", one_based: bool = False,
                 chunk_events: int = DEFAULT_CHUNK_EVENTS):
        path = os.fspath(path)
        if chunk_events <= 0:
            raise ConfigError(f"chunk size must be positive, got {chunk_events}")
        self.variable = variable
        self.one_based = bool(one_based)
        self.chunk_events = int(chunk_events)
        major, minor = _version(path)
        self.mat_version = {0: "4", 1: "5/7", 2: "7.3 (HDF5)"}.get(major, str(major))
        self._array: np.ndarray | None = None
        if major == 2:
            self.n_events, self._transposed = self._inspect_v73(path)
        elif major == 1:
            self._array = self._load_v5(path)
            self.n_events = self._array.shape[0]
        else:
            raise EventFileError(path, f"MAT version {self.mat_version} is not supported "
                                 f"(only v5/v7 and v7.3)", position="byte 0")
        super().__init__(path, DVS128_WIDTH if width is None else width,
                         DVS128_HEIGHT if height is None else height, sort=sort,
                         drop_off_sensor=drop_off_sensor)

    # -- v5 / v7 ----------------------------------------------------------------------------
    def _load_v5(self, path: str) -> np.ndarray:
        where = f"variable {self.variable!r}"
        try:
            names = {name: (shape, cls) for name, shape, cls in scipy.io.whosmat(path)}
        except Exception as err:
            raise EventFileError(path, f"cannot read the variable table ({relayed(err)})",
                                 position="byte 128 (the variables after the header)") from err
        if self.variable not in names:
            raise EventFileError(path, f"no variable {self.variable!r} (variables: "
                                 f"{', '.join(map(str, names)) or 'none'})",
                                 position="byte 128 (the variables after the header)")
        try:
            data = scipy.io.loadmat(path, variable_names=[self.variable])[self.variable]
        except Exception as err:  # zlib.error, OSError, ValueError on cut / corrupt files
            raise EventFileError(path, f"cannot read variable {self.variable!r}, truncated or "
                                 f"corrupt ({relayed(err)})", position=where) from err
        if not isinstance(data, np.ndarray) or data.dtype.kind not in "iuf":
            raise EventFileError(path, f"variable {self.variable!r} is {names[self.variable][1]}, "
                                 f"expected a numeric (N, 4) array", position=where)
        if data.size == 0:
            return np.empty((0, 4), np.int64)
        if data.ndim != 2 or data.shape[1] != 4:
            raise EventFileError(path, f"variable {self.variable!r} has shape {data.shape}, "
                                 f"expected (N, 4): x, y, polarity, t", position=where)
        return data

    # -- v7.3 -------------------------------------------------------------------------------
    def _open_h5(self, path: str) -> h5py.File:
        try:
            return h5py.File(path, "r")
        except H5PY_ERRORS as err:
            raise EventFileError(path, f"cannot read MAT v7.3 (HDF5) file ({relayed(err)})",
                                 position="byte 512 (HDF5 superblock)") from err

    def _inspect_v73(self, path: str) -> tuple[int, bool]:
        with self._open_h5(path) as f:
            try:
                return self._inspect_open_v73(path, f)
            except PcaflowError:
                raise
            except H5PY_ERRORS as err:
                raise h5_error(path, f"/{self.variable}", err) from err

    def _inspect_open_v73(self, path: str, f: h5py.File) -> tuple[int, bool]:
        where = f"HDF5 object /{self.variable}"
        ds = f.get(self.variable)
        if not isinstance(ds, h5py.Dataset):
            raise EventFileError(path, f"no variable {self.variable!r} (variables: "
                                 f"{', '.join(k for k in f if not k.startswith('#')) or 'none'})",
                                 position="HDF5 object /")
        empty = np.asarray(ds.attrs.get("MATLAB_empty", 0)).reshape(-1)
        if empty.size and empty.dtype.kind in "iub" and int(empty[0]):
            return 0, True
        if ds.dtype.kind not in "iuf" or ds.ndim != 2 or 4 not in ds.shape:
            raise EventFileError(path, f"variable {self.variable!r} is {ds.dtype} "
                                 f"{ds.shape}, expected a numeric (N, 4) array", position=where)
        transposed = ds.shape[0] == 4  # MATLAB's column-major layout
        return (ds.shape[1] if transposed else ds.shape[0]), transposed

    # -- chunks -----------------------------------------------------------------------------
    def _raw_chunks(self) -> Iterator[EventArray]:
        if self._array is not None:
            for start in range(0, self.n_events, self.chunk_events):
                yield self._convert(self._array[start:start + self.chunk_events], start)
            return
        if self.n_events == 0:
            return
        with self._open_h5(self.path) as f:
            try:
                ds = f[self.variable]
            except H5PY_ERRORS as err:
                raise h5_error(self.path, f"/{self.variable}", err) from err
            for start in range(0, self.n_events, self.chunk_events):
                stop = min(start + self.chunk_events, self.n_events)
                try:
                    rows = ds[:, start:stop].T if self._transposed else ds[start:stop, :]
                except H5PY_ERRORS as err:
                    raise EventFileError(self.path, f"cannot read events ({relayed(err)})",
                                         position=f"{self.variable}({start + 1}:{stop},:)") from err
                yield self._convert(rows, start)

    def _convert(self, rows: np.ndarray, start: int) -> EventArray:
        """(n, 4) numbers -> EventArray, checking that every value is what the layout says."""
        cols = [rows[:, j] for j in range(4)]
        for j, c in enumerate(cols):
            if c.dtype.kind == "f":
                # a signalling NaN (a flipped bit of a double) makes rint warn: it is refused
                # here anyway, and a warning would be a second line before the error's one
                with np.errstate(invalid="ignore"):
                    bad = ~np.isfinite(c) | (c != np.round(c)) | (np.abs(c) > 2.0**62)
                if bad.any():
                    i = int(np.argmax(bad))
                    raise EventFileError(self.path,
                                         f"{_COLUMNS[j]} = {float(c[i])!r} is not an integer",
                                         position=self._cell(start + i, j))
        x, y, p, t = (c.astype(np.int64) for c in cols)
        if self.one_based:
            x, y = x - 1, y - 1
        for j, c in ((0, x), (1, y)):
            bad = (c < 0) | (c > 65535)
            if bad.any():
                i = int(np.argmax(bad))
                raise EventFileError(self.path, f"{_COLUMNS[j]} = {c[i] + self.one_based} is not "
                                     f"a {'1' if self.one_based else '0'}-based pixel coordinate",
                                     position=self._cell(start + i, j))
        bad = (p != 1) & (p != -1) & (p != 0)
        if bad.any():
            i = int(np.argmax(bad))
            raise EventFileError(self.path, f"polarity {p[i]} is not +1 or -1",
                                 position=self._cell(start + i, 2))
        if len(t) and int(t.min()) < 0:
            i = int(np.argmin(t))
            raise EventFileError(self.path, f"t = {int(t[i])} us is negative (event times must "
                                 f"be >= 0)", position=self._cell(start + i, 3))
        return EventArray(t, x.astype(np.uint16), y.astype(np.uint16),
                          np.where(p > 0, 1, -1).astype(np.int8), self.width, self.height)

    def _cell(self, event_index: int, column: int) -> str:
        return f"{self.variable}({event_index + 1},{column + 1})"

    def position_of(self, event_index: int) -> str:
        return f"{self.variable}({event_index + 1},:)"

    def metadata(self) -> dict[str, Any]:
        return {"format": f"MATLAB MAT {self.mat_version}", "variable": self.variable,
                "events": self.n_events, "one_based": self.one_based}


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False, variable: str = "events",
                one_based: bool = False) -> MatSource:
    """Open a lifetime-layout ``.mat`` file as an event source (see the module docstring)."""
    return MatSource(path, width=width, height=height, sort=sort,
                     drop_off_sensor=drop_off_sensor, variable=variable, one_based=one_based)


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False, variable: str = "events",
                  one_based: bool = False) -> Sequence:
    """A lifetime ``.mat`` file holds events only: no IMU, no ground truth."""
    events = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, variable=variable, one_based=one_based)
    return Sequence(path=events.path, events=events)
