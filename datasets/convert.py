"""Convert any readable event file to the ECD text layout or to HDF5 (DSEC layout)."""

from __future__ import annotations

import os
from pathlib import Path

from pcaflow.datasets.events import EventSource
from pcaflow.datasets.registry import open_events
from pcaflow.errors import ConfigError

#: Output suffix -> what is written.
OUTPUTS = {".txt": "Event Camera Dataset events.txt", ".h5": "HDF5, DSEC layout",
           ".hdf5": "HDF5, DSEC layout"}
#: ``convert``'s HDF5 compressions (``--compression``) and the ``write_h5`` name of each; the
#: first is the default. gzip: any HDF5 reader (plain h5py, MATLAB, HDFView); blosc:
#: Blosc/zstd as DSEC writes it, a reader needs ``hdf5plugin``; none: any reader, 3.6x the
#: size (see :data:`pcaflow.datasets.formats.hdf5.H5_COMPRESSIONS`).
COMPRESSIONS = {"gzip": "gzip", "blosc": "blosc-zstd", "none": None}


def convert(src_path: str | os.PathLike, dst_path: str | os.PathLike, *, progress=None,
            compression: str | None = None, **open_options) -> EventSource:
    """Stream the events of ``src_path`` into ``dst_path`` (format by its suffix), atomically.

    ``compression`` (HDF5 outputs only): a key of :data:`COMPRESSIONS`, None for its default
    ("gzip", readable without plugins). ``progress``, if given, is called with the number of events written so far.

    Returns the (consumed) source, whose ``repairs`` and ``skipped`` say what was repaired or
    skipped on the way.
    """
    dst = Path(dst_path)
    kind = dst.suffix.lower()
    if kind not in OUTPUTS:
        raise ConfigError(f"{dst}: cannot write {kind or 'files without a suffix'!r}; "
                          f"writable: " + ", ".join(f"{k} ({v})" for k, v in OUTPUTS.items()))
    if compression is not None and kind == ".txt":
        raise ConfigError(f"{dst}: compression {compression!r} is for HDF5 outputs; "
                          f"ECD text is not compressed")
    if compression is not None and compression not in COMPRESSIONS:
        raise ConfigError(f"compression {compression!r}; expected one of "
                          f"{', '.join(COMPRESSIONS)}")
    if Path(src_path).resolve() == dst.resolve():
        raise ConfigError(f"{dst}: output would overwrite the input")
    src = open_events(src_path, **open_options)
    if kind == ".txt":
        from pcaflow.datasets.formats.ecd import write_events_txt
        write_events_txt(dst, src, progress=progress)
    else:
        from pcaflow.datasets.formats.hdf5 import write_h5
        write_h5(dst, src, progress=progress,
                 compression=COMPRESSIONS[compression or next(iter(COMPRESSIONS))])
    return src
