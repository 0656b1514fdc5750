"""Reading and writing trajectory text files: TUM, Event Camera Dataset, EuRoC.

Motion-capture exports (OptiTrack Motive, Vicon) are read by
:mod:`pcaflow.datasets.formats.mocap_io`, bags by :mod:`pcaflow.datasets.formats.rosbag`;
:func:`pcaflow.datasets.registry.read_trajectory` picks the reader of any of them. Every reader
returns a :class:`~pcaflow.datasets.trajectory.Trajectory` (``t_us`` int64
microseconds in the file's own time base, ``p_w_b`` metres, ``quat_xyzw`` unit Hamilton
quaternions world <- body) and raises :class:`~pcaflow.errors.TrajectoryError` naming the file and
the line for anything it cannot read. Changes a reader makes are counted in
``Trajectory.repairs``, always with these keys:

``normalized_quaternions``
    quaternions whose norm differed from 1 by more than 1e-6 but at most 1e-3, rescaled to unit
    norm (every quaternion off by more than 1e-12 is rescaled, so files with 4-6 decimals count
    most of their lines here; quaternions unit to 1e-12 are kept bit for bit). A norm further
    from 1 than 1e-3 is an error.
``sorted_out_of_order``, ``dropped_duplicate_time``
    with ``sort=True`` only: samples moved by the stable sort by time, and samples dropped
    because an earlier line (in file order) has the same timestamp. Without ``sort``, a
    timestamp not later than the previous one is an error.
``dropped_missing``
    mocap CSV only: frames with an empty / occluded cell for the chosen body, dropped.

Positions must be finite and within
:data:`~pcaflow.datasets.formats.text_table.POSITION_LIMIT_M` per axis (a larger value is a
corrupt file, not a pose): an error naming the line.

Decimal seconds are converted to microseconds exactly from the text (no float round trip),
rounding half to even below 1 us: see
:func:`~pcaflow.datasets.formats.text_table.seconds_text_to_us`.
"""

from __future__ import annotations

import os

import numpy as np

from pcaflow.atomic import atomic_open
from pcaflow.datasets.formats.text_table import (euroc_table, trajectory_from_rows, whitespace_table,
                                                 write_rows)
from pcaflow.datasets.trajectory import Trajectory

TUM_COLUMNS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


# -- TUM / Event Camera Dataset ---------------------------------------------------------------
def read_tum(path: str | os.PathLike, *, sort: bool = False) -> Trajectory:
    """Read a TUM RGB-D trajectory: one pose a line, ``t tx ty tz qx qy qz qw``.

    ``t`` decimal seconds, position metres, quaternion Hamilton x y z w (world <- body).
    Whitespace-separated (commas are accepted as separators too); blank lines and text after
    ``#`` are ignored.
    """
    t, v, lines = whitespace_table(path, TUM_COLUMNS, "a TUM trajectory")
    return trajectory_from_rows(path, t, v[:, 0:3], v[:, 3:7], lines, sort=sort, fmt="tum")


def write_tum(path: str | os.PathLike, traj: Trajectory, *, header: bool = True) -> None:
    """Write ``traj`` as a TUM trajectory (atomically: the file appears complete or not at all).

    Times with six decimals (exact microseconds), values as the shortest text that reads back to
    the same float64, so :func:`read_tum` returns the same arrays. ``header`` writes a
    ``# t tx ty tz qx qy qz qw`` comment line first.
    """
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        if header:
            f.write("# " + " ".join(TUM_COLUMNS) + "\n")
        write_rows(f, traj.t_us, np.hstack([traj.p_w_b, traj.quat_xyzw]))


def read_ecd_groundtruth(path: str | os.PathLike, *, sort: bool = False) -> Trajectory:
    """Read an Event Camera Dataset ``groundtruth.txt``: ``t px py pz qx qy qz qw`` a line.

    Same columns and units as TUM (seconds, metres, Hamilton x y z w); the pose is the camera's
    in the motion-capture world frame (Mueggler et al., IJRR 2017).
    """
    t, v, lines = whitespace_table(path, TUM_COLUMNS, "an ECD groundtruth.txt")
    return trajectory_from_rows(path, t, v[:, 0:3], v[:, 3:7], lines, sort=sort, fmt="ecd",
                                info={"frame": "camera"})


def write_ecd_groundtruth(path: str | os.PathLike, traj: Trajectory) -> None:
    """Write ``traj`` as an ECD ``groundtruth.txt`` (TUM columns, no header line; atomic)."""
    write_tum(path, traj, header=False)


# -- EuRoC -------------------------------------------------------------------------------------
EUROC_POSE_COLUMNS = ("timestamp", "p_RS_R_x", "p_RS_R_y", "p_RS_R_z",
                      "q_RS_w", "q_RS_x", "q_RS_y", "q_RS_z")


def read_euroc_groundtruth(path: str | os.PathLike, *, sort: bool = False) -> Trajectory:
    """Read an EuRoC MAV ``data.csv`` with poses (ground truth, ``vicon0``, estimator output).

    Layout: comma-separated, an optional ``#`` header line naming the columns, then one pose a
    line. The columns used are ``#timestamp [ns]``, ``p_RS_R_x/y/z [m]`` and
    ``q_RS_w/x/y/z []`` -- note **w first** -- found by name in the header, so extra columns
    (``v_RS_R_*``, ``b_w_RS_S_*``, ``b_a_RS_S_*`` of ``state_groundtruth_estimate0``) are
    ignored. Without a header the first eight columns are taken in that order. Timestamps are
    integer nanoseconds (decimal text also accepted), converted exactly to microseconds,
    rounding half to even. The pose is the body (IMU) frame R <- S of the EuRoC convention.
    """
    t, v, lines = euroc_table(path, EUROC_POSE_COLUMNS, "a EuRoC pose file")
    return trajectory_from_rows(path, t, v[:, 0:3], v[:, [4, 5, 6, 3]], lines, sort=sort,
                                fmt="euroc")
