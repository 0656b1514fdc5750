"""Which reader opens which path.

Every format module (``ecd``, ``prophesee``, ``aedat2``, ``aedat3``, ``aedat4``, ``hdf5``,
``rosbag``, ``matlab``)
exposes the same two functions::

    open_events(path, *, width=None, height=None, sort=False, drop_off_sensor=False) -> EventSource
    open_sequence(path, *, width=None, height=None, sort=False, drop_off_sensor=False) -> Sequence

``width`` / ``height`` override (or, for formats that do not store it, give) the sensor size.
This module only picks the module from the path (for ``.aedat``, from the file's first line:
``#!AER-DAT2.0`` jAER, ``#!AER-DAT3.1`` cAER).
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from pcaflow.datasets.events import EventArray, EventSource
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import EventFileError

_BY_SUFFIX = {
    ".txt": "ecd",
    ".zip": "ecd",
    ".dat": "prophesee",
    ".raw": "prophesee",
    ".aedat4": "aedat4",
    ".aedat": "aedat",
    ".h5": "hdf5",
    ".hdf5": "hdf5",
    ".bag": "rosbag",
    ".db3": "rosbag",
    ".mcap": "rosbag",
    ".mat": "matlab",
}

#: Human-readable list of what can be opened, for help texts.
SUPPORTED = ("ECD directory (events.txt / events.zip) or events.txt / .zip; Prophesee .dat and "
             ".raw (EVT 2.0, EVT 3.0); jAER AEDAT 2.0 and cAER AEDAT 3.1 .aedat; AEDAT4 "
             ".aedat4; HDF5 .h5 (DSEC layout); ROS 1 .bag and ROS 2 bag directories / .db3 / "
             ".mcap; MATLAB .mat (lifetime layout)")


def format_module(path: str | os.PathLike):
    """The format module that reads ``path`` (raises EventFileError if none does)."""
    p = Path(path)
    if not p.exists():
        raise EventFileError(p, "no such file or directory")
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            name = "rosbag"
        elif (p / "events.txt").exists() or (p / "events.zip").exists():
            name = "ecd"
        else:
            raise EventFileError(p, "directory is neither an Event Camera Dataset sequence "
                                 "(events.txt or events.zip) nor a ROS 2 bag (metadata.yaml)")
    else:
        name = _BY_SUFFIX.get(p.suffix.lower())
        if name is None:
            raise EventFileError(p, f"unknown event file type {p.suffix!r}; readable: {SUPPORTED}")
        if name == "aedat":
            name = _aedat_version(p)
    return importlib.import_module(f"pcaflow.datasets.formats.{name}")


_AEDAT_VERSIONS = {b"#!AER-DAT2.0": "aedat2", b"#!AER-DAT3.1": "aedat3", b"#!AER-DAT4.0": "aedat4"}


def _aedat_version(p: Path) -> str:
    """The reader of a ``.aedat`` file, from its first line (``#!AER-DATx.y``)."""
    try:
        with open(p, "rb") as f:
            head = f.read(12)
    except OSError as e:
        raise EventFileError(p, f"cannot open: {e.strerror or e}") from None
    name = _AEDAT_VERSIONS.get(head)
    if name is None:
        what = f"AEDAT version {head[9:].decode('ascii', 'replace')!r}" if head.startswith(b"#!AER-DAT") \
            else f"first bytes {head!r}"
        raise EventFileError(p, f"{what} is not readable: a .aedat file must start with "
                             "#!AER-DAT2.0 (jAER) or #!AER-DAT3.1 (cAER); AEDAT 4 files are .aedat4",
                             position="byte 0")
    return name


def open_events(path: str | os.PathLike, **options) -> EventSource:
    """Open any readable event file or sequence directory as a streaming :class:`EventSource`."""
    return format_module(path).open_events(path, **options)


def open_sequence(path: str | os.PathLike, **options) -> Sequence:
    """Open a sequence: events plus calibration, IMU and ground-truth poses where present."""
    return format_module(path).open_sequence(path, **options)


def read_events(path: str | os.PathLike, **options) -> EventArray:
    """Read all events of ``path`` into one :class:`EventArray`."""
    return open_events(path, **options).read()
