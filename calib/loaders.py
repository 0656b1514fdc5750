"""Calibration file loaders: Kalibr camchain YAML, ROS ``camera_info`` YAML, and format detection.

Each loader returns a :class:`~pcaflow.calib.camera.CameraModel` and raises
:class:`~pcaflow.errors.CalibrationError` naming the file and line for a missing file, a
missing key, a wrong number of values or a non-numeric value. ECD ``calib.txt`` lives in
:mod:`pcaflow.calib.ecd`, OpenCV FileStorage in :mod:`pcaflow.calib.opencv_fs`;
:func:`load_calibration` picks one by content.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from pcaflow.calib import _yaml as Y
from pcaflow.calib.camera import CameraModel
from pcaflow.calib.ecd import load_ecd_calib, read_text
from pcaflow.calib.opencv_fs import load_opencv_calib
from pcaflow.errors import CalibrationError, ConfigError

#: Kalibr ``distortion_model`` names -> ours. ``plumb_bob`` is not Kalibr's but appears in
#: hand-written camchains that follow the Kalibr layout.
KALIBR_DISTORTIONS = {
    "radtan": ("radtan", (4,)),
    "plumb_bob": ("radtan", (4, 5)),
    "equidistant": ("equidistant", (4,)),
    "none": ("none", (0,)),
}
#: ROS ``sensor_msgs/CameraInfo`` ``distortion_model`` names -> ours (with coefficient counts).
ROS_DISTORTIONS = {
    "plumb_bob": ("radtan", (4, 5)),
    "rational_polynomial": ("radtan", (8,)),
    "equidistant": ("equidistant", (4,)),
}


def _make_camera(path, position, *args) -> CameraModel:
    try:
        return CameraModel(*args)
    except ConfigError as exc:
        raise CalibrationError(path, str(exc), position=position) from None


def _top_mapping(path, text: str) -> Y.YamlMap:
    doc = Y.load_yaml(path, text)
    if doc is None:
        raise CalibrationError(path, "empty calibration file", position="line 1")
    return Y.require_map(path, doc, "the top level", "line 1")


def _kalibr_cam_name(cam) -> str:
    if isinstance(cam, int) and not isinstance(cam, bool):
        return f"cam{cam}"
    return str(cam)


def load_kalibr_camchain(path: str | os.PathLike, cam: str | int = "cam0") -> CameraModel:
    """One camera of a Kalibr camchain YAML (``camera_model: pinhole`` only).

    ``cam`` names the camera (``"cam1"`` or ``1``). Fields read: ``camera_model``,
    ``intrinsics: [fu, fv, pu, pv]`` (pixels), ``distortion_model: radtan | equidistant | none``,
    ``distortion_coeffs`` (radtan ``k1 k2 r1 r2``, equidistant ``k1 k2 k3 k4``),
    ``resolution: [width, height]``. Extrinsics (``T_cam_imu``, ``T_cn_cnm1``) are ignored.
    """
    text = read_text(path)
    top = _top_mapping(path, text)
    name = _kalibr_cam_name(cam)
    if name not in top:
        cams = sorted(k for k in top if isinstance(k, str) and re.fullmatch(r"cam\d+", k))
        raise CalibrationError(path, f"no camera '{name}' in camchain (cameras: {', '.join(cams) or 'none'})",
                               position="line 1 (top level)")
    node = Y.require_map(path, top[name], name, Y.line_of(top, name))

    model = Y.get(path, node, "camera_model", f"{name}.camera_model")
    if model != "pinhole":
        raise CalibrationError(
            path, f"{name}.camera_model {model!r} is not supported (only 'pinhole')",
            position=Y.line_of(node, "camera_model"),
        )
    intr = Y.as_numbers(
        path, Y.get(path, node, "intrinsics", f"{name}.intrinsics"), f"{name}.intrinsics [fu fv pu pv]",
        (4,), Y.line_of(node, "intrinsics"),
    )
    dname = Y.get(path, node, "distortion_model", f"{name}.distortion_model")
    if dname not in KALIBR_DISTORTIONS:
        raise CalibrationError(
            path, f"{name}.distortion_model {dname!r} is not supported (expected one of"
            f" {', '.join(sorted(KALIBR_DISTORTIONS))})", position=Y.line_of(node, "distortion_model"),
        )
    distortion, counts = KALIBR_DISTORTIONS[dname]
    raw = node.get("distortion_coeffs", [] if distortion == "none" else None)
    if raw is None:
        Y.get(path, node, "distortion_coeffs", f"{name}.distortion_coeffs")  # raises 'missing key'
    coeffs = Y.as_numbers(
        path, raw, f"{name}.distortion_coeffs", counts,
        Y.line_of(node, "distortion_coeffs") or Y.line_of(node),
    )
    res_pos = Y.line_of(node, "resolution")
    res = Y.get(path, node, "resolution", f"{name}.resolution")
    if not isinstance(res, list) or len(res) != 2:
        raise CalibrationError(path, f"{name}.resolution must be [width, height], got {res!r}", position=res_pos)
    width = Y.as_int(path, res[0], f"{name}.resolution width", res_pos)
    height = Y.as_int(path, res[1], f"{name}.resolution height", res_pos)
    return _make_camera(path, Y.line_of(node), width, height, *intr, distortion, tuple(coeffs))


def _ros_matrix(path, node: Y.YamlMap, key: str, rows: int, cols: int) -> list[float]:
    """A ROS YAML ``{rows, cols, data}`` matrix of the given shape, row-major."""
    m = Y.require_map(path, Y.get(path, node, key, key), key, Y.line_of(node, key))
    r = Y.as_int(path, Y.get(path, m, "rows", f"{key}.rows"), f"{key}.rows", Y.line_of(m, "rows"))
    c = Y.as_int(path, Y.get(path, m, "cols", f"{key}.cols"), f"{key}.cols", Y.line_of(m, "cols"))
    if (r, c) != (rows, cols):
        raise CalibrationError(path, f"{key} must be {rows}x{cols}, got {r}x{c}", position=Y.line_of(m))
    return Y.as_numbers(path, Y.get(path, m, "data", f"{key}.data"), f"{key}.data", (r * c,), Y.line_of(m, "data"))


def _pinhole_from_matrix(path, k: list[float], what: str, position) -> tuple[float, float, float, float]:
    """``fx fy cx cy`` of a row-major 3x3 camera matrix; rejects skew and a bad last row."""
    fx, skew, cx, zero1, fy, cy, zero2, zero3, one = k
    if skew != 0.0 or zero1 != 0.0 or zero2 != 0.0 or zero3 != 0.0 or one != 1.0:
        raise CalibrationError(
            path, f"{what} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k}", position=position
        )
    return fx, fy, cx, cy


def load_ros_camera_info(path: str | os.PathLike) -> CameraModel:
    """A ROS ``camera_info`` YAML (``camera_calibration_parsers`` layout).

    Fields read: ``image_width``, ``image_height``, ``camera_matrix: {rows: 3, cols: 3, data}``,
    ``distortion_model: plumb_bob | rational_polynomial | equidistant`` (absent: ``plumb_bob``, as
    camera_calibration_parsers assumes), ``distortion_coefficients: {rows, cols, data}`` or a plain
    list (an empty list means no distortion). Rectification/projection matrices are ignored.
    """
    text = read_text(path)
    top = _top_mapping(path, text)
    width = Y.as_int(path, Y.get(path, top, "image_width", "image_width"), "image_width", Y.line_of(top, "image_width"))
    height = Y.as_int(
        path, Y.get(path, top, "image_height", "image_height"), "image_height", Y.line_of(top, "image_height")
    )
    k = _ros_matrix(path, top, "camera_matrix", 3, 3)
    fx, fy, cx, cy = _pinhole_from_matrix(path, k, "camera_matrix", Y.line_of(top, "camera_matrix"))
    dname = top.get("distortion_model", "plumb_bob")
    if dname not in ROS_DISTORTIONS:
        raise CalibrationError(
            path, f"distortion_model {dname!r} is not supported (expected one of {', '.join(ROS_DISTORTIONS)})",
            position=Y.line_of(top, "distortion_model"),
        )
    distortion, counts = ROS_DISTORTIONS[dname]
    raw = Y.get(path, top, "distortion_coefficients", "distortion_coefficients")
    pos = Y.line_of(top, "distortion_coefficients")
    if isinstance(raw, dict):
        m = raw
        # an empty D is written as rows: 1, cols: 0
        r = Y.as_int(path, Y.get(path, m, "rows", "distortion_coefficients.rows"), "distortion_coefficients.rows", pos, 0)
        c = Y.as_int(path, Y.get(path, m, "cols", "distortion_coefficients.cols"), "distortion_coefficients.cols", pos, 0)
        raw = Y.get(path, m, "data", "distortion_coefficients.data")
        pos = Y.line_of(m, "data")
        if isinstance(raw, list) and r * c != len(raw):
            raise CalibrationError(
                path, f"distortion_coefficients says {r}x{c} but has {len(raw)} values", position=pos
            )
    if isinstance(raw, list) and len(raw) == 0:
        distortion, counts = "none", (0,)
    if isinstance(raw, list) and len(raw) not in counts:
        raise CalibrationError(
            path, f"distortion_coefficients for {dname} must have {' or '.join(map(str, counts))} values,"
            f" got {len(raw)}", position=pos,
        )
    coeffs = Y.as_numbers(path, raw, "distortion_coefficients", counts, pos)
    return _make_camera(path, "line 1", width, height, fx, fy, cx, cy, distortion, tuple(coeffs))


# ----------------------------------------------------------------------------- detection
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def detect_format(path: str | os.PathLike) -> str:
    """``"ecd"``, ``"opencv"``, ``"kalibr"`` or ``"ros"`` from the file's content and extension."""
    p = Path(path)
    text = read_text(p)
    head = text.lstrip()
    if p.suffix.lower() == ".xml" or head.startswith("<"):
        return "opencv"
    if head.startswith("%YAML") or "!!opencv-matrix" in text:
        return "opencv"
    first = head.splitlines()[0].split() if head else []
    if p.suffix.lower() == ".txt" or (first and all(_NUMBER.match(tok) for tok in first)):
        return "ecd"
    top = _top_mapping(p, text)
    for key, value in top.items():
        if isinstance(key, str) and re.fullmatch(r"cam\d+", key) and isinstance(value, dict):
            return "kalibr"
    if "camera_matrix" in top:
        return "ros"
    raise CalibrationError(
        p, "unrecognised calibration format: expected ECD calib.txt, Kalibr camchain (cam0: ...),"
        " ROS camera_info (camera_matrix: ...) or OpenCV FileStorage", position="line 1"
    )


def load_calibration(
    path: str | os.PathLike, *, cam: str | int | None = None, width: int | None = None, height: int | None = None
) -> CameraModel:
    """Load any supported calibration file (see :func:`detect_format`).

    ``cam`` selects the camera of a Kalibr camchain (default ``cam0``; an error for other formats).
    ``width``/``height`` give the sensor size where the file has none (ECD: default 240x180;
    OpenCV files without ``image_width``); where the file has one, a different value is an error.
    """
    fmt = detect_format(path)
    if cam is not None and fmt != "kalibr" and _kalibr_cam_name(cam) != "cam0":
        raise ConfigError(f"cam={cam!r} applies to Kalibr camchain files; {os.fspath(path)} is {fmt}")
    if fmt == "ecd":
        return load_ecd_calib(path, width=240 if width is None else width, height=180 if height is None else height)
    if fmt == "opencv":
        return load_opencv_calib(path, width=width, height=height)
    camera = load_kalibr_camchain(path, cam="cam0" if cam is None else cam) if fmt == "kalibr" else (
        load_ros_camera_info(path)
    )
    for name, want in (("width", width), ("height", height)):
        if want is not None and getattr(camera, name) != want:
            raise CalibrationError(
                path, f"sensor {name} is {getattr(camera, name)} in the file but {want} was requested"
            )
    return camera
