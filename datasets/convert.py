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


def convert(src_path: str | os.PathLike, dst_path: str | os.PathLike, *, progress=None,
            **open_options) -> EventSource:
    """Stream the events of ``src_path`` into ``dst_path`` (format by its suffix), atomically.

    Returns the (consumed) source, whose ``repairs`` and ``skipped`` say what was repaired or
    skipped on the way.
    """
    dst = Path(dst_path)
    kind = dst.suffix.lower()
    if kind not in OUTPUTS:
        raise ConfigError(f"{dst}: cannot write {kind or 'files without a suffix'!r}; "
                          f"writable: " + ", ".join(f"{k} ({v})" for k, v in OUTPUTS.items()))
    if Path(src_path).resolve() == dst.resolve():
        raise ConfigError(f"{dst}: output would overwrite the input")
    src = open_events(src_path, **open_options)
    if kind == ".txt":
        from pcaflow.datasets.formats.ecd import write_events_txt
        write_events_txt(dst, src, progress=progress)
    else:
        from pcaflow.datasets.formats.hdf5 import write_h5
        write_h5(dst, src)
    return src
