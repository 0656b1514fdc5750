"""IMU files: the Event Camera Dataset ``imu.txt`` (read and written) and EuRoC ``imu0/data.csv``.

Both return :class:`~pcaflow.datasets.imu.ImuSamples` and raise
:class:`~pcaflow.errors.TrajectoryError` naming the file and the line.
"""

from __future__ import annotations

import os

import numpy as np

from pcaflow.atomic import atomic_open
from pcaflow.datasets.formats.text_table import euroc_table, time_order, whitespace_table, write_rows
from pcaflow.datasets.imu import ImuSamples, imu_value_problem
from pcaflow.errors import TrajectoryError

ECD_IMU_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
EUROC_IMU_COLUMNS = ("timestamp", "w_RS_S_x", "w_RS_S_y", "w_RS_S_z", "a_RS_S_x", "a_RS_S_y",
                     "a_RS_S_z")


def read_ecd_imu(path: str | os.PathLike, *, sort: bool = False) -> ImuSamples:
    """Read an Event Camera Dataset ``imu.txt``: ``t ax ay az gx gy gz`` a line.

    ``t`` decimal seconds (converted exactly to int64 us), accelerometer m/s^2, gyroscope rad/s,
    in the IMU frame of the DAVIS. Blank lines and text after ``#`` are ignored. Timestamps must
    not decrease (equal ones are kept); ``sort=True`` stable-sorts instead of raising and counts
    the moved samples in ``repairs["sorted_out_of_order"]``.
    """
    t, v, lines = whitespace_table(path, ECD_IMU_COLUMNS, "an ECD imu.txt")
    _check_values(path, v[:, 3:6], v[:, 0:3], lines)
    order, rep = time_order(path, t, lines, strict=False, sort=sort)
    return ImuSamples(t[order], v[order, 3:6], v[order, 0:3],
                      repairs={"sorted_out_of_order": rep["sorted_out_of_order"]},
                      info={"path": os.fspath(path), "format": "ecd"})


def _check_values(path, gyro: np.ndarray, accel: np.ndarray, lines: np.ndarray) -> None:
    problem = imu_value_problem(gyro, accel)
    if problem is not None:
        raise TrajectoryError(path, problem[1], position=f"line {int(lines[problem[0]])}")


def write_ecd_imu(path: str | os.PathLike, imu: ImuSamples) -> None:
    """Write ``imu`` as an ECD ``imu.txt`` (``t ax ay az gx gy gz``, no header; atomic).

    Times with six decimals (exact microseconds); values as the shortest text that reads back to
    the same float64, so :func:`read_ecd_imu` returns the same arrays.
    """
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        write_rows(f, imu.t_us, np.hstack([imu.accel_m_s2, imu.gyro_rad_s]))


def read_euroc_imu(path: str | os.PathLike, *, sort: bool = False) -> ImuSamples:
    """Read an EuRoC MAV ``imu0/data.csv``: ``#timestamp [ns],w_RS_S_x [rad s^-1],...``.

    Comma-separated; **gyroscope first** (``w_RS_S_x/y/z``, rad/s), then accelerometer
    (``a_RS_S_x/y/z``, m/s^2), columns found by name in the ``#`` header (without a header the
    first seven columns are taken in that order). Timestamps are integer nanoseconds, converted
    exactly to microseconds (half to even). Order checks and ``sort`` as in :func:`read_ecd_imu`.
    """
    t, v, lines = euroc_table(path, EUROC_IMU_COLUMNS, "a EuRoC IMU file")
    _check_values(path, v[:, 0:3], v[:, 3:6], lines)
    order, rep = time_order(path, t, lines, strict=False, sort=sort)
    return ImuSamples(t[order], v[order, 0:3], v[order, 3:6],
                      repairs={"sorted_out_of_order": rep["sorted_out_of_order"]},
                      info={"path": os.fspath(path), "format": "euroc"})
