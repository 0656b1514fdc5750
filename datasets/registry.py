"""Which reader opens which path: event files and sequences, and trajectory files.

Every format module (``ecd``, ``prophesee``, ``aedat2``, ``aedat3``, ``aedat4``, ``hdf5``,
``rosbag``, ``matlab``)
exposes the same two functions::

    open_events(path, *, width=None, height=None, sort=False, drop_off_sensor=False) -> EventSource
    open_sequence(path, *, width=None, height=None, sort=False, drop_off_sensor=False) -> Sequence

``width`` / ``height`` override (or, for formats that do not store it, give) the sensor size.
This module only picks the module from the path (for ``.aedat``, from the file's first line:
``#!AER-DAT2.0`` jAER, ``#!AER-DAT3.1`` cAER). :func:`read_trajectory` does the same for
trajectories (TUM, ECD, EuRoC, OptiTrack Motive, Vicon, bags; see :data:`TRAJECTORY_FORMATS`).
The format modules are imported when a path needs them, so that opening one format never loads
the others' libraries.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from pcaflow.datasets.events import EventArray, EventSource
from pcaflow.datasets.sequence import Sequence
from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import EventFileError, TrajectoryError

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


# -- trajectories ----------------------------------------------------------------------------
#: Trajectory formats :func:`read_trajectory` recognizes.
TRAJECTORY_FORMATS = ("tum", "ecd", "euroc", "motive", "vicon", "bag")


def detect_trajectory_format(path: str | os.PathLike) -> str:
    """The format of a trajectory file, from its name and first line (see TRAJECTORY_FORMATS)."""
    p = Path(path)
    if not p.exists():
        raise TrajectoryError(p, "no such file or directory")
    if p.is_dir():
        if (p / "groundtruth.txt").is_file():
            return "ecd"
        if (p / "metadata.yaml").is_file():
            return "bag"
        raise TrajectoryError(p, "directory has no groundtruth.txt (ECD) and is not a ROS 2 bag")
    suffix = p.suffix.lower()
    if suffix in (".bag", ".db3", ".mcap"):
        return "bag"
    if suffix == ".csv":
        with open(p, "rb") as f:
            first = f.readline(4096).decode("utf-8", "replace").strip().lstrip("\ufeff")
        if first.startswith("#timestamp") or first.startswith("#time"):
            return "euroc"
        if first.startswith("Format Version"):
            return "motive"
        return "vicon"
    return "ecd" if p.name == "groundtruth.txt" else "tum"


def read_trajectory(path: str | os.PathLike, *, fmt: str | None = None, t0_us: int | None = None,
                    body: str | None = None, sort: bool = False) -> Trajectory:
    """Read a trajectory in any supported format (``fmt`` overrides detection).

    ``t0_us`` is required for Motive and Vicon exports (their times are relative); ``body`` picks
    the rigid body of a mocap export. An ECD directory gives its ``groundtruth.txt``; a bag its
    ``geometry_msgs/PoseStamped`` topic.
    """
    p = Path(path)
    fmt = fmt or detect_trajectory_format(p)
    if fmt not in TRAJECTORY_FORMATS:
        raise TrajectoryError(p, f"unknown trajectory format {fmt!r}; expected one of "
                              f"{', '.join(TRAJECTORY_FORMATS)}")
    if fmt in ("motive", "vicon") and t0_us is None:
        raise TrajectoryError(p, f"{fmt} exports have relative times: give the time of their "
                              f"first frame in the recording's time base (t0_us / --gt-t0)")
    from pcaflow.datasets.formats import trajectory_io
    if fmt == "tum":
        return trajectory_io.read_tum(p, sort=sort)
    if fmt == "ecd":
        return trajectory_io.read_ecd_groundtruth(p / "groundtruth.txt" if p.is_dir() else p,
                                                  sort=sort)
    if fmt == "euroc":
        return trajectory_io.read_euroc_groundtruth(p, sort=sort)
    if fmt in ("motive", "vicon"):
        from pcaflow.datasets.formats.mocap_io import read_motive_csv, read_vicon_csv
        reader = read_motive_csv if fmt == "motive" else read_vicon_csv
        return reader(p, t0_us=t0_us, body=body, sort=sort)
    from pcaflow.datasets.formats.rosbag import open_sequence as open_bag
    seq = open_bag(p)
    if seq.groundtruth is None:
        raise TrajectoryError(p, "bag has no geometry_msgs/PoseStamped topic")
    return seq.groundtruth
