"""Calibration file loaders: ECD calib.txt, Kalibr camchain, ROS camera_info, OpenCV FileStorage."""

from __future__ import annotations

import os
import textwrap

import cv2
import numpy as np
import pytest

from pcaflow.calib import (
    CameraModel,
    detect_format,
    load_calibration,
    load_ecd_calib,
    load_kalibr_camchain,
    load_opencv_calib,
    load_ros_camera_info,
    write_ecd_calib,
)
from pcaflow.errors import CalibrationError, ConfigError

KALIBR = """\
cam0:
  T_cam_imu:
  - [0.01779318, 0.99967549, -0.01822936, 0.07008565]
  - [-0.9998017, 0.01795239, 0.00860714, -0.01771023]
  - [0.00893160, 0.01807260, 0.99979678, 0.00399246]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.27695497, 0.06712482, 8.7538e-04, 1.1556e-04]
  distortion_model: radtan
  intrinsics: [461.629, 460.152, 362.680, 246.049]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: -8.121e-05
cam1:
  T_cn_cnm1:
  - [0.99998854, 0.00216014, 0.00427195, -0.11003785]
  - [-0.00221074, 0.99992702, 0.01187697, 0.00045675]
  - [-0.00424598, -0.01188627, 0.99992034, -0.00064992]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [-0.0422, 0.0175, -0.0123, 3.1e-3]
  distortion_model: equidistant
  intrinsics: [180.4, 180.9, 171.3, 128.6]
  resolution: [346, 260]
  rostopic: /dvs/events
"""

ROS = """\
image_width: 346
image_height: 260
camera_name: davis
camera_matrix:
  rows: 3
  cols: 3
  data: [258.1, 0.0, 170.9, 0.0, 257.6, 131.2, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.3811, 0.1692, 0.0012, -0.0006, -0.0391]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [258.1, 0, 170.9, 0, 0, 257.6, 131.2, 0, 0, 0, 1, 0]
"""

ECD_LINE = "199.092366542 198.82882047 132.192071378 110.712660011 -0.368436311798 0.150947243557 -0.000296130534385 -0.000759431726241 0.0\r\n"


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8", newline="")
    return p


def write_opencv(path, entries: dict):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        fs.write(key, value)
    fs.release()
    return path


OPENCV_OK = {
    "image_width": 640,
    "image_height": 480,
    "camera_matrix": np.array([[520.2, 0.0, 321.7], [0.0, 519.8, 238.1], [0.0, 0.0, 1.0]]),
    "distortion_coefficients": np.array([[0.42, -0.11, 0.0004, -0.0011, 0.003, 0.75, -0.05, 0.01]]),
}


# ----------------------------------------------------------------------------- good files
def test_ecd_calib_reads_and_round_trips(tmp_path):
    p = write(tmp_path, "calib.txt", ECD_LINE)
    cam = load_ecd_calib(p)
    assert (cam.width, cam.height, cam.distortion) == (240, 180, "radtan")
    assert cam.fx == 199.092366542 and cam.cy == 110.712660011
    assert cam.dist_coeffs == (-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0)
    assert load_ecd_calib(p, width=346, height=260).size == (346, 260)
    out = tmp_path / "sub" / "calib_out.txt"
    write_ecd_calib(out, cam)
    assert load_ecd_calib(out) == cam
    assert len(out.read_text().split()) == 9
    assert sorted(os.listdir(out.parent)) == ["calib_out.txt"]  # no temporary left behind


def test_ecd_write_is_atomic(tmp_path, monkeypatch):
    target = write(tmp_path, "calib.txt", ECD_LINE)
    cam = CameraModel(240, 180, 200.0, 200.0, 120.0, 90.0, "radtan", (0.1, 0.0, 0.0, 0.0))

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_ecd_calib(target, cam)
    monkeypatch.undo()
    assert target.read_bytes() == ECD_LINE.encode()
    assert os.listdir(tmp_path) == ["calib.txt"]
    # models without an ECD representation are refused before anything is written
    with pytest.raises(ConfigError):
        write_ecd_calib(target, CameraModel(240, 180, 200, 200, 120, 90, "equidistant", (0.1, 0, 0, 0)))
    assert load_ecd_calib(target).fx == 199.092366542


def test_ecd_pinhole_and_none_models(tmp_path):
    cam = load_ecd_calib(write(tmp_path, "c.txt", "200 201 120 90\n\n"))
    assert cam.distortion == "none" and cam.dist_coeffs == ()
    out = tmp_path / "o.txt"
    write_ecd_calib(out, cam)
    back = load_ecd_calib(out)
    px = np.array([[3.0, 4.0], [200.0, 170.0]])
    np.testing.assert_allclose(back.normalized_from_pixel(px), cam.normalized_from_pixel(px), atol=1e-15)


def test_kalibr_camchain_both_cameras(tmp_path):
    p = write(tmp_path, "camchain-imucam.yaml", KALIBR)
    cam0 = load_kalibr_camchain(p)
    assert cam0 == CameraModel(
        752, 480, 461.629, 460.152, 362.680, 246.049, "radtan", (-0.27695497, 0.06712482, 8.7538e-04, 1.1556e-04)
    )
    cam1 = load_kalibr_camchain(p, cam="cam1")
    assert cam1 == load_kalibr_camchain(p, cam=1)
    assert cam1 == CameraModel(346, 260, 180.4, 180.9, 171.3, 128.6, "equidistant", (-0.0422, 0.0175, -0.0123, 3.1e-3))
    assert load_calibration(p, cam=1) == cam1
    assert load_calibration(p) == cam0


def test_kalibr_none_distortion(tmp_path):
    text = "cam0:\n  camera_model: pinhole\n  intrinsics: [200, 200, 120, 90]\n  distortion_model: none\n  resolution: [240, 180]\n"
    cam = load_kalibr_camchain(write(tmp_path, "c.yaml", text))
    assert cam.distortion == "none" and cam.K[0, 0] == 200.0


def test_ros_camera_info_variants(tmp_path):
    cam = load_ros_camera_info(write(tmp_path, "davis.yaml", ROS))
    assert cam == CameraModel(346, 260, 258.1, 257.6, 170.9, 131.2, "radtan", (-0.3811, 0.1692, 0.0012, -0.0006, -0.0391))
    # a plain list of coefficients, and no distortion_model (camera_calibration_parsers: plumb_bob)
    plain = ROS.replace("distortion_model: plumb_bob\n", "").replace(
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [", "distortion_coefficients: ["
    )
    assert load_ros_camera_info(write(tmp_path, "plain.yaml", plain)) == cam
    rational = ROS.replace("plumb_bob", "rational_polynomial").replace("cols: 5", "cols: 8").replace(
        "-0.0391]", "-0.0391, 0.3, 0.02, -0.01]"
    )
    assert load_ros_camera_info(write(tmp_path, "rational.yaml", rational)).dist_coeffs[5:] == (0.3, 0.02, -0.01)
    fisheye = ROS.replace("plumb_bob", "equidistant").replace("cols: 5", "cols: 4").replace(", -0.0391]", "]")
    assert load_ros_camera_info(write(tmp_path, "fisheye.yaml", fisheye)).distortion == "equidistant"
    empty = ROS.replace("cols: 5", "cols: 0").replace("[-0.3811, 0.1692, 0.0012, -0.0006, -0.0391]", "[]")
    assert load_ros_camera_info(write(tmp_path, "empty.yaml", empty)).distortion == "none"
    assert load_calibration(tmp_path / "davis.yaml") == cam


@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".xml"])
def test_opencv_filestorage(tmp_path, suffix):
    p = write_opencv(tmp_path / f"calib{suffix}", OPENCV_OK)
    cam = load_opencv_calib(p)
    assert cam == CameraModel(640, 480, 520.2, 519.8, 321.7, 238.1, "radtan", (0.42, -0.11, 0.0004, -0.0011, 0.003, 0.75, -0.05, 0.01))
    assert detect_format(p) == "opencv"
    assert load_calibration(p) == cam


def test_opencv_yaml_with_untagged_ros_style_matrices(tmp_path):
    """ROS camera_info text under OpenCV's %YAML:1.0 header: matrices without !!opencv-matrix."""
    p = write(tmp_path, "hybrid.yaml", "%YAML:1.0\n---\n" + ROS)
    assert detect_format(p) == "opencv"
    assert load_calibration(p) == load_ros_camera_info(write(tmp_path, "ros.yaml", ROS))
    bad = write(tmp_path, "bad.yaml", "%YAML:1.0\n---\n" + ROS.replace("cols: 5", "cols: 4"))
    with pytest.raises(CalibrationError, match="rows x cols does not match the 5 data values") as info:
        load_calibration(bad)
    assert info.value.position == "key 'distortion_coefficients'"


def test_opencv_alternative_keys_fisheye_and_size_fallback(tmp_path):
    p = write_opencv(tmp_path / "k.xml", {
        "K": np.array([[180.4, 0.0, 171.3], [0.0, 180.9, 128.6], [0.0, 0.0, 1.0]]),
        "D": np.array([[-0.0422], [0.0175], [-0.0123], [0.0031]]),
        "distortion_model": "fisheye",
    })
    cam = load_opencv_calib(p, width=346, height=260)
    assert cam == CameraModel(346, 260, 180.4, 180.9, 171.3, 128.6, "equidistant", (-0.0422, 0.0175, -0.0123, 0.0031))
    assert load_calibration(p, width=346, height=260) == cam
    # 14 coefficients whose thin-prism and tilt terms are zero reduce to the 8-term model
    d14 = np.zeros((1, 14))
    d14[0, :5] = [-0.3, 0.1, 0.001, 0.002, 0.01]
    q = write_opencv(tmp_path / "d14.yaml", {**OPENCV_OK, "distortion_coefficients": d14})
    assert load_opencv_calib(q).dist_coeffs == (-0.3, 0.1, 0.001, 0.002, 0.01, 0.0, 0.0, 0.0)


def test_loaded_models_agree_across_formats(tmp_path):
    """The same calibration written in four formats gives the same model."""
    fx, fy, cx, cy, d = 199.092366542, 198.82882047, 132.192071378, 110.712660011, [-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0]
    ecd = load_calibration(write(tmp_path, "calib.txt", ECD_LINE))
    kal = load_calibration(write(tmp_path, "chain.yaml", textwrap.dedent(f"""\
        cam0:
          camera_model: pinhole
          intrinsics: [{fx}, {fy}, {cx}, {cy}]
          distortion_model: plumb_bob
          distortion_coeffs: {d}
          resolution: [240, 180]
        """)))
    ros = load_calibration(write(tmp_path, "info.yaml", textwrap.dedent(f"""\
        image_width: 240
        image_height: 180
        camera_matrix: {{rows: 3, cols: 3, data: [{fx}, 0, {cx}, 0, {fy}, {cy}, 0, 0, 1]}}
        distortion_model: plumb_bob
        distortion_coefficients: {{rows: 1, cols: 5, data: {d}}}
        """)))
    ocv = load_calibration(write_opencv(tmp_path / "ocv.xml", {
        "camera_matrix": np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]),
        "distortion_coefficients": np.array(d), "image_width": 240, "image_height": 180,
    }))
    assert ecd == kal == ros == ocv


# ----------------------------------------------------------------------------- bad files
ECD_BAD = [
    ("", "empty file", "line 1"),
    ("\n\n", "empty file", "line 1"),
    ("199 198 132", "got 3", "line 1"),
    (" ".join(["1"] * 10), "got 10", "line 1"),
    ("199 198 132 110 -0.36 0.15 abc -0.0007 0.0", "p1 must be a number", "line 1, field 7"),
    ("199 198 132 110 -0.36 0.15 0 0 0\n1 2 3 4\n", "found more", "line 2"),
    ("\n-199 198 132 110 -0.36 0.15 0 0 0", "focal lengths must be positive", "line 2"),
    ("199 198 nan 110 -0.36 0.15 0 0 0", "must be finite", "line 1"),
]


@pytest.mark.parametrize("text, message, position", ECD_BAD)
def test_ecd_malformed(tmp_path, text, message, position):
    p = write(tmp_path, "calib.txt", text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_ecd_calib(p)
    assert info.value.path == str(p) and str(p) in str(info.value)
    assert info.value.position == position
    with pytest.raises(CalibrationError):
        load_calibration(p)


def _kalibr_edit(old, new):
    assert old in KALIBR
    return KALIBR.replace(old, new, 1)


KALIBR_BAD = [
    (_kalibr_edit("  intrinsics: [461.629, 460.152, 362.680, 246.049]\n", ""), "missing key 'cam0.intrinsics'", "line 2"),
    (_kalibr_edit("[461.629, 460.152, 362.680, 246.049]", "[461.629, 460.152, 362.680]"), "must have 4 values, got 3", "line 11"),
    (_kalibr_edit("[461.629, 460.152, 362.680, 246.049]", "[461.629, fu, 362.680, 246.049]"), r"intrinsics \[fu fv pu pv\]\[1\] must be a number", "line 11"),
    (_kalibr_edit("camera_model: pinhole", "camera_model: omni"), "'omni' is not supported", "line 8"),
    (_kalibr_edit("distortion_model: radtan", "distortion_model: fov"), "'fov' is not supported", "line 10"),
    (_kalibr_edit("[-0.27695497, 0.06712482, 8.7538e-04, 1.1556e-04]", "[-0.27695497, 0.06712482]"), "must have 4 values, got 2", "line 9"),
    (_kalibr_edit("  distortion_coeffs: [-0.27695497, 0.06712482, 8.7538e-04, 1.1556e-04]\n", ""), "missing key 'cam0.distortion_coeffs'", "line 2"),
    (_kalibr_edit("resolution: [752, 480]", "resolution: [752]"), r"resolution must be \[width, height\]", "line 12"),
    (_kalibr_edit("resolution: [752, 480]", "resolution: [752, -480]"), "must be a positive integer", "line 12"),
    (_kalibr_edit("intrinsics: [461.629,", "intrinsics: [-461.629,"), "focal lengths must be positive", "line 2"),
    ("- cam0\n- cam1\n", "the top level must be a mapping", "line 1"),
    (KALIBR.replace("cam0:", "camA:").replace("cam1:", "camB:"), "no camera 'cam0'", "line 1 (top level)"),
]


@pytest.mark.parametrize("text, message, position", KALIBR_BAD)
def test_kalibr_malformed(tmp_path, text, message, position):
    p = write(tmp_path, "camchain.yaml", text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_kalibr_camchain(p)
    assert info.value.path == str(p) and str(p) in str(info.value)
    assert info.value.position == position


def test_kalibr_yaml_syntax_error_has_line(tmp_path):
    p = write(tmp_path, "camchain.yaml", "cam0:\n  intrinsics: [1, 2\n  resolution: [3, 4]\n")
    with pytest.raises(CalibrationError, match="invalid YAML") as info:
        load_kalibr_camchain(p)
    assert info.value.position.startswith("line 3")


ROS_BAD = [
    (ROS.replace("image_width: 346\n", ""), "missing key 'image_width'", "line 1"),
    (ROS.replace("image_height: 260", "image_height: tall"), "image_height must be a number", "line 2"),
    (ROS.replace("  rows: 3\n  cols: 3\n  data: [258.1", "  rows: 2\n  cols: 3\n  data: [258.1", 1), "camera_matrix must be 3x3, got 2x3", "line 5"),
    (ROS.replace("data: [258.1, 0.0, 170.9, 0.0,", "data: [258.1, 0.0, 170.9,"), "must have 9 values, got 8", "line 7"),
    (ROS.replace("data: [258.1, 0.0,", "data: [258.1, 0.5,"), "no skew", "line 4"),
    (ROS.replace("distortion_model: plumb_bob", "distortion_model: kannala"), "'kannala' is not supported", "line 8"),
    (ROS.replace(", -0.0391]", "]"), "says 1x5 but has 4 values", "line 12"),
    (ROS.replace("cols: 5", "cols: 3").replace(", -0.0006, -0.0391]", "]"), "for plumb_bob must have 4 or 5 values, got 3", "line 12"),
    (ROS.replace("0.0012", "'x'"), r"distortion_coefficients\[2\] must be a number", "line 12"),
    (ROS.replace("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [258.1, 0.0, 170.9, 0.0, 257.6, 131.2, 0.0, 0.0, 1.0]\n", "camera_matrix: [1, 2]\n"), "camera_matrix must be a mapping", "line 4"),
]


@pytest.mark.parametrize("text, message, position", ROS_BAD)
def test_ros_malformed(tmp_path, text, message, position):
    p = write(tmp_path, "camera_info.yaml", text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_ros_camera_info(p)
    assert info.value.path == str(p) and str(p) in str(info.value)
    assert info.value.position == position


def _opencv_without(key):
    return {k: v for k, v in OPENCV_OK.items() if k != key}


OPENCV_BAD = [
    (_opencv_without("camera_matrix"), {}, "missing key 'camera_matrix'"),
    (_opencv_without("distortion_coefficients"), {}, "missing key 'distortion_coefficients'"),
    (_opencv_without("image_width"), {}, "missing key 'image_width'"),
    (OPENCV_OK, {"width": 320, "height": 480}, "image_width is 640 in the file but 320 was requested"),
    ({**OPENCV_OK, "camera_matrix": np.eye(2)}, {}, "must have 9 values"),
    ({**OPENCV_OK, "camera_matrix": np.array([[520.0, 1.0, 321.0], [0, 519.0, 238.0], [0, 0, 1]])}, {}, "no skew"),
    ({**OPENCV_OK, "distortion_coefficients": np.zeros(3)}, {}, "takes 4 or 5 or 8 coefficients, got 3"),
    ({**OPENCV_OK, "distortion_coefficients": np.r_[np.zeros(8), 0.1, np.zeros(3)]}, {}, "thin-prism"),
    ({**OPENCV_OK, "distortion_model": "division"}, {}, "distortion_model must be one of"),
    ({**OPENCV_OK, "image_width": "wide"}, {}, "image_width must be a positive integer"),
    ({**OPENCV_OK, "camera_matrix": "K"}, {}, "camera_matrix must be an opencv-matrix"),
]


@pytest.mark.parametrize("entries, kw, message", OPENCV_BAD)
def test_opencv_malformed(tmp_path, entries, kw, message):
    p = write_opencv(tmp_path / "calib.yaml", entries)
    with pytest.raises(CalibrationError, match=message) as info:
        load_opencv_calib(p, **kw)
    assert info.value.path == str(p) and str(p) in str(info.value)


@pytest.mark.parametrize("text, message, position", [
    ("%YAML:1.0\n---\nimage_width: [3\n", "Missing , between the elements", "line 3"),
    ('<?xml version="1.0"?>\n<opencv_storage>\n<K type_id="opencv-matrix"><rows>3</rows>\n', "OpenCV FileStorage", "line 3"),
    ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [1, 2, 3]\n"
     "distortion_coefficients: [0, 0, 0, 0]\n", "opencv-matrix is inconsistent", "key 'camera_matrix'"),
    # a top level that is not a map failed OpenCV's isMap() assertion, which names no place
    # (found by the fuzzer: tests/test_fuzz.py, calib_opencv, seed 2, cases 97, 231, 233)
    ("%YAML:1.0\n--\n", "the top level is a sequence, expected a map of keys", "line 2"),
    ("%YAML:1.0\n---\n# intrinsics\n- 1\n- 2\n", "the top level is a sequence", "line 4"),
])
def test_opencv_syntax_errors(tmp_path, text, message, position):
    p = write(tmp_path, "calib.xml" if text.startswith("<") else "calib.yaml", text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_calibration(p)
    assert info.value.path == str(p)
    assert info.value.position == position


@pytest.mark.parametrize("loader", [load_ecd_calib, load_kalibr_camchain, load_ros_camera_info, load_opencv_calib, load_calibration])
def test_missing_file(tmp_path, loader):
    p = tmp_path / "nowhere" / "calib.yaml"
    with pytest.raises(CalibrationError, match="not found") as info:
        loader(p)
    assert info.value.path == str(p)


def test_binary_and_unrecognised_files(tmp_path):
    p = tmp_path / "calib.bin"
    p.write_bytes(b"\x00\xff\xfe\x80garbage")
    with pytest.raises(CalibrationError, match="not a UTF-8 text file") as info:
        load_calibration(p)
    assert info.value.position == "byte 1"
    q = write(tmp_path, "other.yaml", "hello: world\n")
    with pytest.raises(CalibrationError, match="unrecognised calibration format"):
        load_calibration(q)
    with pytest.raises(CalibrationError, match="directory|regular file"):
        load_ecd_calib(tmp_path)


def test_load_calibration_options(tmp_path):
    ros = write(tmp_path, "davis.yaml", ROS)
    with pytest.raises(CalibrationError, match="width is 346 in the file but 240 was requested"):
        load_calibration(ros, width=240)
    assert load_calibration(ros, width=346, height=260).size == (346, 260)
    with pytest.raises(ConfigError, match="cam=1 applies to Kalibr"):
        load_calibration(ros, cam=1)
    ecd = write(tmp_path, "calib.txt", ECD_LINE)
    assert load_calibration(ecd, width=346, height=260).size == (346, 260)


# ----------------------------------------------------------------------------- real files
def test_real_ecd_calibrations(shared_data):
    files = sorted((shared_data / "ecd_windows").glob("*/calib.txt"))
    assert len(files) == 7
    cams = [load_calibration(f) for f in files]
    assert all(detect_format(f) == "ecd" for f in files)
    assert all(c == cams[0] for c in cams)  # one DAVIS240C calibrated once for the whole dataset
    cam = cams[0]
    assert cam.size == (240, 180) and cam.distortion == "radtan" and len(cam.dist_coeffs) == 5
    # principal point inside the sensor, focal length of the DAVIS240C's 4.5 mm lens (~200 px)
    assert 0 < cam.cx < 240 and 0 < cam.cy < 180 and 150 < cam.fx < 250
    lut = cam.undistortion_lut()
    assert np.all(np.isfinite(lut))
    px = np.stack(np.meshgrid(np.arange(240.0), np.arange(180.0)), axis=-1).reshape(-1, 2)
    assert np.abs(cam.pixel_from_normalized(lut.reshape(-1, 2)) - px).max() < 1e-9
    # the real events sit on the sensor and normalize through the table
    ev = np.loadtxt(files[0].parent / "events.txt", max_rows=2000)
    n = cam.normalize_events(ev[:, 1].astype(np.uint16), ev[:, 2].astype(np.uint16))
    assert n.shape == (2000, 2) and np.all(np.isfinite(n))
