"""OpenCV FileStorage calibration files (YAML ``%YAML:1.0`` / ``%YAML 1.2`` or XML), read with cv2.FileStorage.

Keys read (first present name wins):

- camera matrix: ``camera_matrix``, ``K`` or ``cameraMatrix``: an ``!!opencv-matrix`` 3x3 (or a
  sequence of 9 numbers), row-major, pixels; no skew.
- distortion: ``distortion_coefficients``, ``D``, ``dist_coeffs`` or ``distCoeffs``: 4, 5 or 8
  numbers (OpenCV order ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``); 12 or 14 are accepted when the extra
  thin-prism/tilt terms are zero.
- optional ``distortion_model``: ``plumb_bob``/``radtan``/``rational_polynomial`` (the default) or
  ``equidistant``/``fisheye`` (4 coefficients ``k1..k4``).
- ``image_width``, ``image_height`` (pixels); where absent, the caller's ``width``/``height``.

FileStorage reports no line numbers for nodes, so errors name the key (parse errors carry
OpenCV's line number).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from pcaflow.calib.camera import CameraModel
from pcaflow.errors import CalibrationError, ConfigError

CAMERA_MATRIX_KEYS = ("camera_matrix", "K", "cameraMatrix")
DISTORTION_KEYS = ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs")
OPENCV_DISTORTIONS = {
    "plumb_bob": "radtan",
    "radtan": "radtan",
    "rational_polynomial": "radtan",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
}


def _cv_error(path, exc: Exception) -> CalibrationError:
    msg = str(exc.__cause__ or exc)
    m = re.search(r"\((\d+)\):\s*([^'\n]*)", msg)
    if m:
        return CalibrationError(path, f"OpenCV FileStorage: {m.group(2).strip()}", position=f"line {m.group(1)}")
    m = re.search(r"error: \([^)]*\) (.*?)(?: in function|$)", msg)
    return CalibrationError(path, f"OpenCV FileStorage: {(m.group(1) if m else msg).strip()}")


def _body_start(path: Path) -> str:
    """The line where the document's content starts, after the ``%YAML`` directive, ``---``,
    blank and comment lines (``end of document`` when there is none)."""
    with open(path, "rb") as f:
        for n, line in enumerate(f, 1):
            text = line.strip()
            if text and not text.startswith((b"%", b"#")) and text != b"---":
                return f"line {n}"
    return "end of document"


def _find(fs, keys) -> tuple[str | None, object]:
    for key in keys:
        node = fs.getNode(key)
        if not node.isNone():
            return key, node
    return None, None


def _numbers(path, key: str, node) -> np.ndarray:
    """A matrix or sequence node as a flat float64 array (row-major)."""
    where = f"key '{key}'"
    if node.isMap() and node.getNode("dt").isNone() and node.getNode("data").isSeq():
        # a ROS-style {rows, cols, data} mapping without the !!opencv-matrix tag
        values = _numbers(path, f"{key}.data", node.getNode("data"))
        rows, cols = node.getNode("rows"), node.getNode("cols")
        if rows.isNone() or cols.isNone() or rows.real() * cols.real() != values.size:
            raise CalibrationError(path, f"{key}: rows x cols does not match the {values.size} data values", position=where)
        return values
    if node.isMap():
        try:
            mat = node.mat()
        except (cv2.error, SystemError):
            raise CalibrationError(
                path, f"{key}: opencv-matrix is inconsistent (data count vs rows x cols, or dt)", position=where
            ) from None
        if mat is None:
            raise CalibrationError(path, f"{key} must be an opencv-matrix or a sequence of numbers", position=where)
        return np.asarray(mat, dtype=np.float64).ravel()
    if node.isSeq():
        out = []
        for i in range(node.size()):
            item = node.at(i)
            if not (item.isInt() or item.isReal()):
                raise CalibrationError(path, f"{key}[{i}] must be a number", position=where)
            out.append(item.real())
        return np.asarray(out, dtype=np.float64)
    raise CalibrationError(path, f"{key} must be an opencv-matrix or a sequence of numbers", position=where)


def _size(path, fs, key: str, fallback: int | None) -> int:
    node = fs.getNode(key)
    if node.isNone():
        if fallback is None:
            raise CalibrationError(path, f"missing key '{key}' (pass width=/height= if the file has none)")
        return int(fallback)
    value = node.real() if (node.isInt() or node.isReal()) else None
    if value is None or not float(value).is_integer() or value <= 0:
        raise CalibrationError(path, f"{key} must be a positive integer", position=f"key '{key}'")
    if fallback is not None and int(value) != int(fallback):
        raise CalibrationError(
            path, f"{key} is {int(value)} in the file but {fallback} was requested", position=f"key '{key}'"
        )
    return int(value)


def load_opencv_calib(
    path: str | os.PathLike, *, width: int | None = None, height: int | None = None
) -> CameraModel:
    """Read an OpenCV FileStorage YAML/XML calibration as a :class:`CameraModel` (keys above)."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(p, "calibration file not found")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        raise _cv_error(p, exc) from None
    try:
        return _read_storage(p, fs, width, height)
    except (cv2.error, SystemError) as exc:  # an accessor on a node of the wrong kind
        raise _cv_error(p, exc) from None
    finally:
        fs.release()


def _read_storage(p: Path, fs, width: int | None, height: int | None) -> CameraModel:
    if not fs.isOpened():
        raise CalibrationError(p, "OpenCV FileStorage cannot open this file")
    root = fs.root()
    if not root.isMap():  # getNode() on anything else fails an assertion that names no place
        what = "a sequence" if root.isSeq() else "empty" if root.isNone() else "a single value"
        raise CalibrationError(p, f"the top level is {what}, expected a map of keys "
                               f"({CAMERA_MATRIX_KEYS[0]}: ..., {DISTORTION_KEYS[0]}: ...)",
                               position=_body_start(p))
    kkey, knode = _find(fs, CAMERA_MATRIX_KEYS)
    if kkey is None:
        raise CalibrationError(p, f"missing key '{CAMERA_MATRIX_KEYS[0]}' (or {', '.join(CAMERA_MATRIX_KEYS[1:])})")
    k = _numbers(p, kkey, knode)
    if k.size != 9:
        raise CalibrationError(p, f"{kkey} must have 9 values (3x3), got {k.size}", position=f"key '{kkey}'")
    if not np.all(np.isfinite(k)):
        raise CalibrationError(p, f"{kkey} must be finite", position=f"key '{kkey}'")
    fx, skew, cx, z1, fy, cy, z2, z3, one = k
    if skew != 0.0 or z1 != 0.0 or z2 != 0.0 or z3 != 0.0 or one != 1.0:
        raise CalibrationError(
            p, f"{kkey} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k.tolist()}",
            position=f"key '{kkey}'",
        )
    dkey, dnode = _find(fs, DISTORTION_KEYS)
    if dkey is None:
        raise CalibrationError(p, f"missing key '{DISTORTION_KEYS[0]}' (or {', '.join(DISTORTION_KEYS[1:])})")
    d = _numbers(p, dkey, dnode)
    mnode = fs.getNode("distortion_model")
    if mnode.isNone():
        mname = "plumb_bob"
    elif mnode.isString() and mnode.string() in OPENCV_DISTORTIONS:
        mname = mnode.string()
    else:
        raise CalibrationError(
            p, f"distortion_model must be one of {', '.join(OPENCV_DISTORTIONS)}", position="key 'distortion_model'"
        )
    distortion = OPENCV_DISTORTIONS[mname] if d.size else "none"
    if distortion == "radtan" and d.size in (12, 14):
        if np.any(d[8:] != 0.0):
            raise CalibrationError(
                p, f"{dkey}: thin-prism/tilt coefficients (beyond 8) are not supported", position=f"key '{dkey}'"
            )
        d = d[:8]
    w = _size(p, fs, "image_width", width)
    h = _size(p, fs, "image_height", height)
    try:
        return CameraModel(w, h, fx, fy, cx, cy, distortion, tuple(d.tolist()))
    except ConfigError as exc:
        raise CalibrationError(p, str(exc), position=f"keys '{kkey}', '{dkey}'") from None
