"""Trajectory files: TUM, ECD groundtruth.txt, EuRoC, OptiTrack Motive and Vicon CSV exports."""

from __future__ import annotations

import decimal
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcaflow.datasets.formats import trajectory_io as tio
from pcaflow.datasets.formats.mocap_io import read_motive_csv, read_vicon_csv
from pcaflow.datasets.formats.text_table import (decimal_text_to_int, seconds_text_to_us,
                                                 us_to_seconds_text)
from pcaflow.datasets.formats.trajectory_io import (read_ecd_groundtruth, read_euroc_groundtruth,
                                                    read_tum, write_ecd_groundtruth, write_tum)
from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import TrajectoryError


def random_trajectory(n: int, seed: int, t0_us: int = 1_468_940_145_000_000) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = t0_us + np.cumsum(rng.integers(1, 20_000, n))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    return Trajectory(t, rng.normal(scale=3.0, size=(n, 3)), q)


def write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotvec_matrix(rv):
    """Rodrigues' formula, written out (independent of scipy)."""
    rv = np.asarray(rv, dtype=float)
    th = np.linalg.norm(rv)
    if th == 0:
        return np.eye(3)
    k = rv / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def matrices(traj: Trajectory) -> np.ndarray:
    return traj.as_matrices()[:, :3, :3]


# -- decimal time text ----------------------------------------------------------------------------
@pytest.mark.parametrize("text, us", [
    ("1468940145.123456789", 1468940145123457),
    ("1468940145.1234565", 1468940145123456),   # half to even: down
    ("1468940145.1234575", 1468940145123458),   # half to even: up
    ("0.0000005", 0), ("0.0000015", 2), ("0.00000150001", 2),
    ("12", 12_000_000), ("12.", 12_000_000), (".5", 500_000), ("+3.25", 3_250_000),
    ("-1.5e-3", -1500), ("1.5E2", 150_000_000), ("-0.0000025", -2), ("0", 0),
])
def test_seconds_text_to_us_is_exact(text, us):
    assert seconds_text_to_us(text) == us


@pytest.mark.parametrize("text", ["", ".", "nan", "inf", "1.2.3", "0x10", "1e", "- 1", "1,5", "abc",
                                  "1e9999", "9223372036854.775808", "-9223372036854.775809"])
def test_seconds_text_to_us_rejects_non_numbers(text):
    with pytest.raises(ValueError):
        seconds_text_to_us(text)


def test_nanoseconds_to_us_rounds_half_even():
    assert decimal_text_to_int("1403636579763555584", -3) == 1403636579763556
    assert decimal_text_to_int("1403636579763555500", -3) == 1403636579763556
    assert decimal_text_to_int("1403636579763554500", -3) == 1403636579763554
    assert decimal_text_to_int("1.403636579763555584e18", -3) == 1403636579763556


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=-10**6, max_value=9 * 10**12), st.integers(min_value=0, max_value=10**9 - 1),
       st.integers(min_value=0, max_value=9))
def test_seconds_text_matches_decimal_module(whole, frac, ndig):
    text = f"{whole}.{str(frac).zfill(9)[:ndig]}" if ndig else str(whole)
    ref = decimal.Decimal(text).scaleb(6).quantize(decimal.Decimal(1), rounding=decimal.ROUND_HALF_EVEN)
    assert seconds_text_to_us(text) == int(ref)


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=-(2**62), max_value=2**62))
def test_us_text_round_trip(t_us):
    text = us_to_seconds_text(t_us)
    assert len(text.split(".")[1]) == 6
    assert seconds_text_to_us(text) == t_us


# -- TUM and ECD groundtruth.txt ----------------------------------------------------------------
def test_tum_round_trip_is_exact(tmp_path):
    traj = random_trajectory(500, seed=1)
    path = tmp_path / "out" / "traj.txt"
    write_tum(path, traj)
    back = read_tum(path)
    assert back.t_us.dtype == np.int64
    np.testing.assert_array_equal(back.t_us, traj.t_us)
    np.testing.assert_array_equal(back.p_w_b, traj.p_w_b)
    np.testing.assert_array_equal(back.quat_xyzw, traj.quat_xyzw)
    assert back.repairs == {"normalized_quaternions": 0, "sorted_out_of_order": 0,
                            "dropped_duplicate_time": 0, "dropped_missing": 0}
    assert back.info["format"] == "tum"
    first = path.read_text().splitlines()[:2]
    assert first[0] == "# t tx ty tz qx qy qz qw"
    assert first[1].split()[0] == us_to_seconds_text(int(traj.t_us[0]))


def test_tum_writer_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "traj.txt"
    write_tum(path, random_trajectory(5, seed=2))
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(tio, "write_rows", boom)
    with pytest.raises(RuntimeError):
        write_tum(path, random_trajectory(5, seed=3))
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["traj.txt"]


def test_tum_reads_comments_blank_lines_tabs_and_negative_time(tmp_path):
    p = write(tmp_path, "t.txt", "# timestamp tx ty tz qx qy qz qw\n\n"
              "-0.5\t1 2 3  0 0 0 1   # first\n"
              "  1.25 4 5 6 0 0 1 0\n# end\n")
    tr = read_tum(p)
    np.testing.assert_array_equal(tr.t_us, [-500_000, 1_250_000])
    np.testing.assert_array_equal(tr.p_w_b, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(tr.quat_xyzw, [[0, 0, 0, 1], [0, 0, 1, 0]])


ECD_GT = """1468940145.246624947 -0.2393 -0.5470 1.3117 0.6436 -0.3041 0.3032 -0.6335
1468940145.251624947 -0.2393 -0.5471 1.3117 0.6436 -0.3040 0.3033 -0.6335
1468940145.256624999 -0.2394 -0.5471 1.3116 0.6435 -0.3040 0.3033 -0.6336
"""


def test_ecd_groundtruth_realistic_lines(tmp_path):
    tr = read_ecd_groundtruth(write(tmp_path, "groundtruth.txt", ECD_GT))
    np.testing.assert_array_equal(tr.t_us, [1468940145246625, 1468940145251625, 1468940145256625])
    np.testing.assert_allclose(tr.p_w_b[0], [-0.2393, -0.5470, 1.3117])
    # four-decimal quaternions are unit only to ~1e-4: rescaled and counted
    np.testing.assert_allclose(np.linalg.norm(tr.quat_xyzw, axis=1), 1.0, atol=1e-15)
    q0 = np.array([0.6436, -0.3041, 0.3032, -0.6335])
    np.testing.assert_allclose(tr.quat_xyzw[0], q0 / np.linalg.norm(q0), rtol=0, atol=1e-15)
    assert tr.repairs["normalized_quaternions"] == 3
    assert tr.info == {"path": str(tmp_path / "groundtruth.txt"), "format": "ecd", "frame": "camera"}


def test_ecd_groundtruth_writer_has_no_header(tmp_path):
    traj = random_trajectory(20, seed=4)
    p = tmp_path / "groundtruth.txt"
    write_ecd_groundtruth(p, traj)
    assert not p.read_text().startswith("#")
    back = read_ecd_groundtruth(p)
    np.testing.assert_array_equal(back.t_us, traj.t_us)
    np.testing.assert_array_equal(back.p_w_b, traj.p_w_b)
    np.testing.assert_array_equal(back.quat_xyzw, traj.quat_xyzw)


def test_sort_repairs_are_counted(tmp_path):
    p = write(tmp_path, "t.txt", "3 3 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n2 2 0 0 0 0 0 1\n"
              "2 9 9 9 0 0 0 1\n4 4 0 0 0 0 0 1\n")
    tr = read_tum(p, sort=True)
    np.testing.assert_array_equal(tr.t_us, [1_000_000, 2_000_000, 3_000_000, 4_000_000])
    np.testing.assert_array_equal(tr.p_w_b[:, 0], [1, 2, 3, 4])  # the first "2 s" line is kept
    assert tr.repairs["sorted_out_of_order"] == 4
    assert tr.repairs["dropped_duplicate_time"] == 1


def test_slightly_non_unit_quaternion_is_normalized_and_counted(tmp_path):
    p = write(tmp_path, "t.txt", "1 0 0 0 0 0 0 1.0005\n2 0 0 0 0 0 0 1\n")
    tr = read_tum(p)
    np.testing.assert_array_equal(tr.quat_xyzw[0], [0, 0, 0, 1])
    assert tr.repairs["normalized_quaternions"] == 1


# -- EuRoC --------------------------------------------------------------------------------------
EUROC_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
                "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
                "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n")
EUROC_ROWS = ("1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,"
              "-0.082152,-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,"
              "0.136696,0.075593\n"
              "1403636580843555328,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,"
              "-0.082863,-0.029272,0.033992,0.804932,-0.003172,0.021267,0.078502,-0.025266,"
              "0.136696,0.075593\n")


def test_euroc_groundtruth_takes_columns_by_name_w_first(tmp_path):
    tr = read_euroc_groundtruth(write(tmp_path, "data.csv", EUROC_HEADER + EUROC_ROWS))
    np.testing.assert_array_equal(tr.t_us, [1403636580838556, 1403636580843555])
    np.testing.assert_array_equal(tr.p_w_b[1], [4.688177, -1.786770, 0.787350])
    q = np.array([-0.152990, -0.826976, -0.082863, 0.534640])
    np.testing.assert_allclose(tr.quat_xyzw[1], q / np.linalg.norm(q), atol=1e-15)
    assert tr.info["format"] == "euroc"


def test_euroc_reordered_header_and_trailing_commas(tmp_path):
    text = ("#timestamp [ns],q_RS_x [],q_RS_y [],q_RS_z [],q_RS_w [],p_RS_R_x [m],p_RS_R_y [m],"
            "p_RS_R_z [m],\n1000,0,0,1,0,7,8,9,\n2000,0,0,0,1,1,2,3,\n")
    tr = read_euroc_groundtruth(write(tmp_path, "data.csv", text))
    np.testing.assert_array_equal(tr.t_us, [1, 2])
    np.testing.assert_array_equal(tr.p_w_b, [[7, 8, 9], [1, 2, 3]])
    np.testing.assert_array_equal(tr.quat_xyzw, [[0, 0, 1, 0], [0, 0, 0, 1]])


def test_euroc_without_header_uses_the_standard_order(tmp_path):
    tr = read_euroc_groundtruth(write(tmp_path, "data.csv", "5000,1,2,3,0,1,0,0\n6000,1,2,3,1,0,0,0\n"))
    np.testing.assert_array_equal(tr.t_us, [5, 6])
    np.testing.assert_array_equal(tr.quat_xyzw, [[1, 0, 0, 0], [0, 0, 0, 1]])


# -- OptiTrack Motive -----------------------------------------------------------------------------
MOTIVE_QUAT = """Format Version,1.23,Take Name,Take 2023-06-02 12.09.45 PM,Take Notes,,Capture Frame Rate,120.000000,Export Frame Rate,120.000000,Capture Start Time,2023-06-02 12.09.45.344 PM,Capture Start Frame,246045,Total Frames in Take,4,Total Exported Frames,4,Rotation Type,Quaternion,Length Units,Millimeters,Coordinate Space,Global

,Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body Marker,Rigid Body Marker,Rigid Body Marker,Rigid Body Marker,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Marker,Marker,Marker
,Name,DAVIS,DAVIS,DAVIS,DAVIS,DAVIS,DAVIS,DAVIS,DAVIS,DAVIS:Marker1,DAVIS:Marker1,DAVIS:Marker1,DAVIS:Marker1,Wand,Wand,Wand,Wand,Wand,Wand,Wand,Wand,Unlabeled 1000,Unlabeled 1000,Unlabeled 1000
,ID,1,1,1,1,1,1,1,1,1:1,1:1,1:1,1:1,2,2,2,2,2,2,2,2,9F:D842698F,9F:D842698F,9F:D842698F
,,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,Position,Position,Position,Marker Quality,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,Position,Position,Position
Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,X,Y,Z,,X,Y,Z,W,X,Y,Z,,X,Y,Z
0,0.000000,0.000000,0.000000,0.000000,1.000000,1000.000000,2000.000000,3000.000000,0.000120,1010.1,2020.2,3030.3,0.95,0,0,0,1,0,0,0,0.0002,5,6,7
1,0.008333,0.000000,0.000000,0.008727,0.999962,1001.500000,2000.000000,3000.000000,0.000121,1011.6,2020.2,3030.3,0.95,0,0,0,1,1,0,0,0.0002,,,
2,0.016667,,,,,,,,,,,,,0,0,0,1,2,0,0,0.0002,5,6,7
3,0.025000,0.000000,0.000000,0.017452,0.999848,1004.500000,2000.000000,3000.000000,0.000119,1014.6,2020.2,3030.3,0.95,0,0,0,1,3,0,0,0.0002,5,6,7
"""


def test_motive_quaternion_export(tmp_path):
    p = write(tmp_path, "take.csv", MOTIVE_QUAT)
    tr = read_motive_csv(p, t0_us=1_700_000_000_000_000, body="DAVIS")
    np.testing.assert_array_equal(tr.t_us - 1_700_000_000_000_000, [0, 8333, 25000])
    np.testing.assert_allclose(tr.p_w_b, [[1.0, 2.0, 3.0], [1.0015, 2.0, 3.0], [1.0045, 2.0, 3.0]],
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(tr.quat_xyzw[2], [0, 0, 0.017452, 0.999848], atol=1e-6)
    assert tr.repairs["dropped_missing"] == 1
    assert tr.info["body"] == "DAVIS" and tr.info["length_unit"] == "Millimeters"
    wand = read_motive_csv(p, t0_us=0, body="Wand")
    assert len(wand) == 4 and wand.repairs["dropped_missing"] == 0
    np.testing.assert_array_equal(wand.p_w_b[:, 0], [0, 1e-3, 2e-3, 3e-3])


def test_motive_needs_a_body_choice_when_there_are_several(tmp_path):
    p = write(tmp_path, "take.csv", MOTIVE_QUAT)
    with pytest.raises(TrajectoryError, match="DAVIS, Wand") as e:
        read_motive_csv(p, t0_us=0)
    assert e.value.position == "line 7"
    with pytest.raises(TrajectoryError, match="no rigid body named 'Nope'"):
        read_motive_csv(p, t0_us=0, body="Nope")


# A Motive 1.22 export as the exporter writes it: no Rotation Type / Length Units in the first
# line, unlabelled Type/Name/ID rows, Euler angles in degrees.
MOTIVE_EULER_122 = """Format Version,1.22,Take Name,Test,Capture Frame Rate,240,Export Frame Rate,60,Capture Start Time,2020-06-16 07.51.41.245 PM,Total Frames in Take,904,Total Exported Frames,3,,,,,,
,,,,,,,,,,,,,,,,,,,
,,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Marker,Marker,Marker
,,RigidBody 01,RigidBody 01,RigidBody 01,RigidBody 01,RigidBody 01,RigidBody 01,RigidBody 01:Marker1,RigidBody 01:Marker1,RigidBody 01:Marker1
,,751B74DC4DA011E9,751B74DC4DA011E9,751B74DC4DA011E9,751B74DC4DA011E9,751B74DC4DA011E9,751B74DC4DA011E9,FB9B0,FB9B0,FB9B0
,,Rotation,Rotation,Rotation,Position,Position,Position,Position,Position,Position
Frame,Time (Seconds),X,Y,Z,X,Y,Z,X,Y,Z
0,0,-5.911591,29.923708,2.317891,-10.650912,155.687256,-27.749178,-7.707328,157.726471,-31.802454
1,0.016667,-5.885699,29.938076,2.334441,-10.655323,155.690857,-27.733902,,,
2,0.033333,-5.854484,29.946001,2.338602,-10.65933,155.695389,-27.719658,-7.718393,157.740479,-31.771078
"""


def test_motive_122_euler_export_needs_the_sequence_and_the_unit(tmp_path):
    p = write(tmp_path, "old.csv", MOTIVE_EULER_122)
    with pytest.raises(TrajectoryError, match="euler_seq") as e:
        read_motive_csv(p, t0_us=0)
    assert e.value.position == "line 1"
    with pytest.raises(TrajectoryError, match="length_unit"):
        read_motive_csv(p, t0_us=0, euler_seq="XYZ")
    tr = read_motive_csv(p, t0_us=500, euler_seq="XYZ", length_unit="mm")
    np.testing.assert_array_equal(tr.t_us, [500, 500 + 16667, 500 + 33333])
    np.testing.assert_allclose(tr.p_w_b[0], [-0.010650912, 0.155687256, -0.027749178], atol=1e-15)
    a, b, c = np.deg2rad([-5.911591, 29.923708, 2.317891])
    # intrinsic X-Y-Z: R = Rx(a) Ry(b) Rz(c), built here from elementary matrices
    np.testing.assert_allclose(matrices(tr)[0], rot_x(a) @ rot_y(b) @ rot_z(c), atol=1e-12)
    tr_zyx = read_motive_csv(p, t0_us=0, euler_seq="ZYX", length_unit="mm")
    np.testing.assert_allclose(matrices(tr_zyx)[0], rot_z(c) @ rot_y(b) @ rot_x(a), atol=1e-12)
    tr_ext = read_motive_csv(p, t0_us=0, euler_seq="xyz", length_unit="mm")
    np.testing.assert_allclose(matrices(tr_ext)[0], rot_z(c) @ rot_y(b) @ rot_x(a), atol=1e-12)


def test_motive_euler_rotation_type_from_header_and_parent_row(tmp_path):
    a, b, c = 10.0, -20.0, 30.0
    text = ("Format Version,1.25,Take Name,T,Rotation Type,ZXY,Length Units,Meters,Coordinate Space,Global\n"
            "\n"
            ",Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body\n"
            ",Name,Cam,Cam,Cam,Cam,Cam,Cam\n"
            ",ID,1,1,1,1,1,1\n"
            ",Parent,,,,,,\n"
            ",,Rotation,Rotation,Rotation,Position,Position,Position\n"
            "Frame,Time (Seconds),X,Y,Z,X,Y,Z\n"
            f"0,1.500000,{a},{b},{c},0.5,0.25,-1\n")
    tr = read_motive_csv(write(tmp_path, "m3.csv", text), t0_us=0)
    assert tr.info["rotation_type"] == "ZXY" and tr.info["body"] == "Cam"
    np.testing.assert_array_equal(tr.t_us, [1_500_000])
    np.testing.assert_array_equal(tr.p_w_b, [[0.5, 0.25, -1]])
    ar, br, cr = np.deg2rad([a, b, c])
    np.testing.assert_allclose(matrices(tr)[0], rot_z(cr) @ rot_x(ar) @ rot_y(br), atol=1e-12)


def test_motive_stated_unit_conflicting_with_argument(tmp_path):
    with pytest.raises(TrajectoryError, match="Millimeters"):
        read_motive_csv(write(tmp_path, "t.csv", MOTIVE_QUAT), t0_us=0, body="DAVIS",
                        length_unit="m")


# -- Vicon --------------------------------------------------------------------------------------
VICON = """Segments
120
,,Rig:DAVIS,,,,,,Rig:Board,,,,,
Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,RX,RY,RZ,TX,TY,TZ
,,deg,deg,deg,mm,mm,mm,deg,deg,deg,mm,mm,mm
100,0,0,0,90,1000,-250.5,1500,0,0,0,0,0,0
101,0,,,,,,,0,0,0,0,0,0
102,0,30,-40,50,1002,-250.5,1500,0,0,0,0,0,0
103,0,0,0,-45,1003,-250.5,1500,0,0,0,0,0,0

Trajectories
120
,,Rig:M1,,,Rig:M2,,
Frame,Sub Frame,X,Y,Z,X,Y,Z
,,mm,mm,mm,mm,mm,mm
100,0,1,2,3,4,5,6
"""


def test_vicon_segments_helical(tmp_path):
    p = write(tmp_path, "trial.csv", VICON)
    tr = read_vicon_csv(p, t0_us=2_000_000, body="DAVIS")
    # 120 Hz: frame 102 is 2/120 s = 16666.67 us after frame 100, frame 103 25000 us
    np.testing.assert_array_equal(tr.t_us, [2_000_000, 2_016_667, 2_025_000])
    np.testing.assert_allclose(tr.p_w_b, [[1.0, -0.2505, 1.5], [1.002, -0.2505, 1.5],
                                          [1.003, -0.2505, 1.5]], rtol=0, atol=1e-15)
    for k, rv_deg in enumerate([(0, 0, 90), (30, -40, 50), (0, 0, -45)]):
        np.testing.assert_allclose(matrices(tr)[k], rotvec_matrix(np.deg2rad(rv_deg)), atol=1e-12)
    assert tr.repairs["dropped_missing"] == 1
    assert tr.info["body"] == "Rig:DAVIS" and tr.info["section"] == "Segments"
    assert tr.info["first_frame"] == 100


def test_vicon_euler_and_radians(tmp_path):
    text = ("Segments\n100.000000\n,,Cam,,,,,\nFrame,Sub Frame,RX,RY,RZ,TX,TY,TZ\n"
            ",,rad,rad,rad,m,m,m\n1,0,0.1,0.2,0.3,1,2,3\n2,0,0.1,0.2,0.35,1,2,3\n")
    p = write(tmp_path, "t.csv", text)
    tr = read_vicon_csv(p, t0_us=0, rotation="XYZ")
    np.testing.assert_array_equal(tr.t_us, [0, 10_000])
    np.testing.assert_array_equal(tr.p_w_b[0], [1, 2, 3])
    np.testing.assert_allclose(matrices(tr)[0], rot_x(0.1) @ rot_y(0.2) @ rot_z(0.3), atol=1e-12)
    helical = read_vicon_csv(p, t0_us=0)
    np.testing.assert_allclose(matrices(helical)[1], rotvec_matrix([0.1, 0.2, 0.35]), atol=1e-12)


def test_vicon_marker_section_is_refused(tmp_path):
    p = write(tmp_path, "trial.csv", VICON)
    with pytest.raises(TrajectoryError, match="without orientation") as e:
        read_vicon_csv(p, t0_us=0, section="Trajectories")
    assert e.value.position == "line 14"
    with pytest.raises(TrajectoryError, match="Rig:DAVIS, Rig:Board"):
        read_vicon_csv(p, t0_us=0)


# -- malformed files: every one names the file and the line ------------------------------------
TUM_OK = "1.0 0 0 0 0 0 0 1\n"

MALFORMED = [
    # (reader, kwargs, text, expected position, message fragment)
    (read_tum, {}, TUM_OK + "2.0 0 0 0 0 0 1\n", "line 2", "expected 8 columns"),
    (read_tum, {}, TUM_OK + "2.0 0 0 0 0 0 0 1 5\n", "line 2", "found 9"),
    (read_tum, {}, TUM_OK + "# c\n2.0 0 zero 0 0 0 0 1\n", "line 3", "'zero' is not a number"),
    (read_tum, {}, TUM_OK + "2.0 0 0 nan 0 0 0 1\n", "line 2", "not a finite number"),
    (read_tum, {}, TUM_OK + "2,5 0 0 0 0 0 0 1\n", "line 2", "found 9"),
    (read_tum, {}, TUM_OK + "2.0s 0 0 0 0 0 0 1\n", "line 2", "not a time in seconds"),
    (read_tum, {}, TUM_OK + "0.5 0 0 0 0 0 0 1\n", "line 2", "not later than"),
    (read_tum, {}, TUM_OK + "1e300 0 0 0 0 0 0 1\n", "line 2", "not a time in seconds"),
    (read_tum, {}, TUM_OK + "1.0000001 0 0 0 0 0 0 1\n", "line 2", "not later than"),
    (read_tum, {}, TUM_OK + "2.0 0 0 0 0 0 0 1.01\n", "line 2", "norm 1.01"),
    (read_tum, {}, TUM_OK + "2.0 0 0 0 0 0 0 0\n", "line 2", "norm 0"),
    (read_ecd_groundtruth, {}, TUM_OK + "\n\n3.0 1 1 1 1 1 1 1\n", "line 4", "norm 2"),
    (read_euroc_groundtruth, {}, "#timestamp,p_RS_R_x,p_RS_R_y,p_RS_R_z,q_RS_x,q_RS_y,q_RS_z\n",
     "line 1", "no column q_RS_w"),
    (read_euroc_groundtruth, {}, EUROC_HEADER + EUROC_ROWS + "1403636580848555520,1,2,3\n",
     "line 4", "expected 17"),
    (read_euroc_groundtruth, {}, EUROC_HEADER + "14036365808385a5648" + EUROC_ROWS[19:],
     "line 2", "not a time in nanoseconds"),
    (read_euroc_groundtruth, {}, EUROC_HEADER + "".join(EUROC_ROWS.splitlines(True)[::-1]),
     "line 3", "not later than"),
    (read_motive_csv, {"t0_us": 0}, MOTIVE_QUAT.split("\n", 1)[1], "line 1", "Format Version"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace("Frame,Time", "Frame,Zeit"),
     "lines 1-12", "Frame,Time"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace(",0,0,0,1,3,0,0,", ",0,0,0,1,x3,0,0,"),
     "line 11", "'x3' is not a number"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace("\n2,0.016667", "\n2,"),
     "line 10", "not a time in seconds"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace(",0.0002,5,6,7\n3,", ",0.0002\n3,"),
     "line 10", "expected 25 comma-separated columns, found 22"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace("0.016667", "0.008333"),
     "line 10", "not later than"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace("Length Units,Millimeters", "Length Units,Feet"),
     "line 1", "unknown length unit 'Feet'"),
    (read_motive_csv, {"t0_us": 0, "body": "Wand"}, MOTIVE_QUAT.replace("Rotation Type,Quaternion", "Rotation Type,XYZ"),
     "line 1", "W rotation column"),
    (read_motive_csv, {"t0_us": 0, "length_unit": "mm", "euler_seq": "XYX"}, MOTIVE_EULER_122, None,
     "Euler sequence 'XYX'"),
    (read_vicon_csv, {"t0_us": 0}, "Frame,Sub Frame,RX\n1,0,2\n", "line 1", "no Vicon section"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace("Segments\n120", "Segments\n-120"),
     "line 2", "not a positive number"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace("\n102,0,", "\n102,3,"),
     "line 8", "Sub Frame 3"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace("\n102,0,", "\n10x2,0,"),
     "line 8", "not integers"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace("\n102,0,30", "\n102,0,3O"),
     "line 8", "'3O' is not a number"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace(",,deg,deg,deg,mm,mm,mm,deg", ",,deg,deg,deg,mm,mm,in,deg"),
     "line 5", "one length unit"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace(",,deg,deg,deg,mm,mm,mm,deg,deg,deg,mm,mm,mm\n", ""),
     "line 5", "expected a units row"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace("\n103,0,", "\n101,0,"),
     "line 9", "not later than"),
    (read_vicon_csv, {"t0_us": 0, "body": "DAVIS"}, VICON.replace("\n102,0,30,-40,50,1002,-250.5,1500,0,0,0,0,0,0",
                                                               "\n102,0,30,-40,50,1002,-250.5,1500,0,0,0,0,0,0,7"),
     "line 8", "found 15"),
    (read_vicon_csv, {"t0_us": 0, "section": "Joints"}, VICON, None, "no section 'Joints'"),
    (read_vicon_csv, {"t0_us": 0, "rotation": "euler"}, VICON, None, "Euler sequence 'euler'"),
]


@pytest.mark.parametrize("reader, kwargs, text, position, fragment", MALFORMED,
                         ids=[f"{m[0].__name__}-{i}" for i, m in enumerate(MALFORMED)])
def test_malformed_files_raise_with_the_position(tmp_path, reader, kwargs, text, position, fragment):
    p = write(tmp_path, "bad.txt", text)
    with pytest.raises(TrajectoryError) as e:
        reader(p, **kwargs)
    assert e.value.path == str(p)
    assert e.value.position == position
    assert fragment in e.value.detail
    assert str(p) in str(e.value)


@pytest.mark.parametrize("reader, kwargs", [(read_tum, {}), (read_ecd_groundtruth, {}),
                                            (read_euroc_groundtruth, {}),
                                            (read_motive_csv, {"t0_us": 0}),
                                            (read_vicon_csv, {"t0_us": 0})])
def test_missing_directory_and_binary_files(tmp_path, reader, kwargs):
    with pytest.raises(TrajectoryError, match="no such file"):
        reader(tmp_path / "absent.txt", **kwargs)
    with pytest.raises(TrajectoryError, match="is a directory"):
        reader(tmp_path, **kwargs)
    binary = tmp_path / "bin.txt"
    binary.write_bytes(b"1.0 0 0 0 0 0 0 1\n\xff\xfe\x00garbage\n")
    with pytest.raises(TrajectoryError, match="not UTF-8") as e:
        reader(binary, **kwargs)
    assert e.value.position == "line 2"


# -- agreement with evo (the project's reference for trajectory files) -------------------------
def test_evo_reads_our_tum_and_we_read_evo_tum_and_euroc(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    traj = random_trajectory(200, seed=5)
    ours = tmp_path / "ours.txt"
    write_tum(ours, traj)
    ev = file_interface.read_tum_trajectory_file(str(ours))
    np.testing.assert_allclose(ev.timestamps, traj.t_us * 1e-6, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ev.positions_xyz, traj.p_w_b)
    np.testing.assert_array_equal(ev.orientations_quat_wxyz, traj.quat_xyzw[:, [3, 0, 1, 2]])

    theirs = tmp_path / "theirs.txt"
    file_interface.write_tum_trajectory_file(str(theirs), ev)
    back = read_tum(theirs)
    # evo writes float seconds (%.18e): microseconds survive at this epoch
    np.testing.assert_array_equal(back.t_us, traj.t_us)
    np.testing.assert_array_equal(back.p_w_b, traj.p_w_b)

    euroc = write(tmp_path, "data.csv", EUROC_HEADER + EUROC_ROWS)
    ev_e = file_interface.read_euroc_csv_trajectory(str(euroc))
    ours_e = read_euroc_groundtruth(euroc)
    np.testing.assert_allclose(ev_e.timestamps, ours_e.t_us * 1e-6, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ev_e.positions_xyz, ours_e.p_w_b)
    np.testing.assert_allclose(ev_e.orientations_quat_wxyz, ours_e.quat_xyzw[:, [3, 0, 1, 2]],
                               rtol=0, atol=1e-5)


def test_windows_line_endings(tmp_path):
    p = tmp_path / "take.csv"
    p.write_bytes(MOTIVE_QUAT.replace("\n", "\r\n").encode())
    crlf = read_motive_csv(p, t0_us=0, body="DAVIS")
    lf = read_motive_csv(write(tmp_path, "lf.csv", MOTIVE_QUAT), t0_us=0, body="DAVIS")
    np.testing.assert_array_equal(crlf.t_us, lf.t_us)
    np.testing.assert_array_equal(crlf.p_w_b, lf.p_w_b)
    bad = tmp_path / "bad.txt"
    bad.write_bytes(b"1 0 0 0 0 0 0 1\r\n2 0 0 0 0 0 0\r\n")
    with pytest.raises(TrajectoryError) as e:
        read_tum(bad)
    assert e.value.position == "line 2"
