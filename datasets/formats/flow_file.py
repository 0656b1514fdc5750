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
"""

from __future__ import annotations

import contextlib
import os
import shutil
import zipfile

import numpy as np

from pcaflow.atomic import atomic_path, scratch_dir
from pcaflow.datasets.events import EventArray
from pcaflow.errors import EventFileError

REQUIRED = ("t_us", "x", "y", "p", "vx", "vy", "lifetime_s", "valid")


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
            f.write(v.tobytes())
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
