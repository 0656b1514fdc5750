"""IMU samples: ECD imu.txt and EuRoC imu0/data.csv, slicing and checks."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pcaflow.datasets.formats.imu_io import read_ecd_imu, read_euroc_imu, write_ecd_imu
from pcaflow.datasets.imu import ImuSamples
from pcaflow.errors import TrajectoryError


def random_imu(n: int, seed: int) -> ImuSamples:
    rng = np.random.default_rng(seed)
    t = 1_468_940_145_000_000 + np.cumsum(rng.integers(0, 2_000, n))  # equal stamps allowed
    return ImuSamples(t, rng.normal(scale=2.0, size=(n, 3)), rng.normal(scale=9.0, size=(n, 3)))


def write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_ecd_imu_round_trip_is_exact(tmp_path):
    imu = random_imu(2_000, seed=1)
    p = tmp_path / "seq" / "imu.txt"
    write_ecd_imu(p, imu)
    back = read_ecd_imu(p)
    np.testing.assert_array_equal(back.t_us, imu.t_us)
    np.testing.assert_array_equal(back.gyro_rad_s, imu.gyro_rad_s)
    np.testing.assert_array_equal(back.accel_m_s2, imu.accel_m_s2)
    assert back.repairs == {"sorted_out_of_order": 0}
    # file columns: t ax ay az gx gy gz
    cells = p.read_text().splitlines()[0].split()
    assert float(cells[1]) == imu.accel_m_s2[0, 0] and float(cells[4]) == imu.gyro_rad_s[0, 0]


def test_ecd_imu_writer_is_atomic(tmp_path):
    p = tmp_path / "imu.txt"
    write_ecd_imu(p, random_imu(10, seed=2))
    before = p.read_bytes()
    bad = ImuSamples([1, 2], np.zeros((2, 3)), np.zeros((2, 3)))
    object.__setattr__(bad, "gyro_rad_s", np.zeros((3, 3)))  # corrupt: hstack fails
    with pytest.raises(ValueError):
        write_ecd_imu(p, bad)
    assert p.read_bytes() == before and os.listdir(tmp_path) == ["imu.txt"]


def test_ecd_imu_realistic_lines(tmp_path):
    text = ("1468940145.245982000 0.1733 9.7817 -0.5489 -0.0027 0.0112 0.0043\n"
            "1468940145.246982000 0.1699 9.7775 -0.5506 -0.0013 0.0128 0.0040\n"
            "1468940145.246982000 0.1701 9.7790 -0.5499 -0.0016 0.0125 0.0041\n")
    imu = read_ecd_imu(write(tmp_path, "imu.txt", text))
    np.testing.assert_array_equal(imu.t_us, [1468940145245982, 1468940145246982, 1468940145246982])
    np.testing.assert_array_equal(imu.accel_m_s2[0], [0.1733, 9.7817, -0.5489])
    np.testing.assert_array_equal(imu.gyro_rad_s[0], [-0.0027, 0.0112, 0.0043])
    assert imu.info["format"] == "ecd"


def test_ecd_imu_decreasing_time_is_an_error_or_a_counted_repair(tmp_path):
    text = "1.0 0 0 9.81 0 0 0\n2.0 1 0 9.81 0 0 0\n1.5 2 0 9.81 0 0 0\n3.0 3 0 9.81 0 0 0\n"
    p = write(tmp_path, "imu.txt", text)
    with pytest.raises(TrajectoryError, match="earlier than") as e:
        read_ecd_imu(p)
    assert e.value.position == "line 3"
    imu = read_ecd_imu(p, sort=True)
    np.testing.assert_array_equal(imu.t_us, [1_000_000, 1_500_000, 2_000_000, 3_000_000])
    np.testing.assert_array_equal(imu.accel_m_s2[:, 0], [0, 2, 1, 3])
    assert imu.repairs == {"sorted_out_of_order": 2}


@pytest.mark.parametrize("text, position, fragment", [
    ("1.0 0 0 9.81 0 0 0\n2.0 0 0 9.81 0 0\n", "line 2", "expected 7 columns"),
    ("1.0 0 0 9.81 0 0 0\n\n2.0 0 0 9.81 0 O 0\n", "line 3", "column 6 (gy): 'O'"),
    ("1.0 0 0 9.81 0 0 0\n2.0 0 0 inf 0 0 0\n", "line 2", "not a finite number"),
    ("one 0 0 9.81 0 0 0\n", "line 1", "not a time in seconds"),
])
def test_ecd_imu_malformed(tmp_path, text, position, fragment):
    p = write(tmp_path, "imu.txt", text)
    with pytest.raises(TrajectoryError) as e:
        read_ecd_imu(p)
    assert e.value.path == str(p) and e.value.position == position and fragment in e.value.detail


def test_ecd_imu_missing_file(tmp_path):
    with pytest.raises(TrajectoryError, match="no such file"):
        read_ecd_imu(tmp_path / "imu.txt")


def test_euroc_imu_gyro_first(tmp_path):
    text = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
            "1403636579758555392,-0.099134701513277898,0.14730578886832138,0.02722713633111154,"
            "8.1476917083333333,-0.37592158333333331,-2.4026292499999999\n"
            "1403636579763555584,-0.099134701513277898,0.14032447186034408,0.029321531433504733,"
            "8.033280791666666,-0.40861950000000001,-2.4026292499999999\n")
    imu = read_euroc_imu(write(tmp_path, "data.csv", text))
    np.testing.assert_array_equal(imu.t_us, [1403636579758555, 1403636579763556])
    np.testing.assert_array_equal(imu.gyro_rad_s[1], [-0.099134701513277898, 0.14032447186034408,
                                                      0.029321531433504733])
    np.testing.assert_array_equal(imu.accel_m_s2[0], [8.1476917083333333, -0.37592158333333331,
                                                      -2.4026292499999999])
    with pytest.raises(TrajectoryError, match="no column a_RS_S_z") as e:
        read_euroc_imu(write(tmp_path, "bad.csv", "#timestamp,w_RS_S_x,w_RS_S_y,w_RS_S_z,"
                                                  "a_RS_S_x,a_RS_S_y\n"))
    assert e.value.position == "line 1"


def test_slice_time_is_half_open_and_windows_partition_the_samples():
    imu = random_imu(3_000, seed=3)
    edges = np.linspace(imu.t_us[0], imu.t_us[-1] + 1, 17).astype(np.int64)
    parts = [imu.slice_time(a, b) for a, b in zip(edges[:-1], edges[1:])]
    for part, a, b in zip(parts, edges[:-1], edges[1:]):
        assert np.all((part.t_us >= a) & (part.t_us < b))
    joined = ImuSamples.concatenate(parts)
    np.testing.assert_array_equal(joined.t_us, imu.t_us)
    np.testing.assert_array_equal(joined.gyro_rad_s, imu.gyro_rad_s)
    t = int(imu.t_us[100])
    assert imu.slice_time(t, t).t_us.size == 0
    assert np.all(imu.slice_time(t).t_us >= t) and np.all(imu.slice_time(None, t).t_us < t)


def test_check_and_helpers():
    imu = random_imu(50, seed=4)
    imu.check()
    shifted = imu.with_time_offset(250)
    np.testing.assert_array_equal(shifted.t_us, imu.t_us + 250)
    assert imu[3].t_us.tolist() == [imu.t_us[3]] and len(imu[-1]) == 1
    assert len(imu[imu.t_us > imu.t_us[10]]) == np.count_nonzero(imu.t_us > imu.t_us[10])
    unsorted = ImuSamples(imu.t_us[::-1], imu.gyro_rad_s, imu.accel_m_s2, info={"path": "imu.txt"})
    with pytest.raises(TrajectoryError, match="earlier than") as e:
        unsorted.check()
    assert e.value.path == "imu.txt" and e.value.position == "sample 1"
    with pytest.raises(TrajectoryError):
        unsorted.slice_time(0, 1)
    nan = ImuSamples([0, 1], [[0, 0, 0], [np.nan, 0, 0]], np.zeros((2, 3)))
    with pytest.raises(TrajectoryError, match="not finite") as e:
        nan.check()
    assert e.value.position == "sample 1"
