"""Event Camera Dataset (Mueggler et al., IJRR 2017) ``calib.txt``: read and write.

Layout: one line of nine whitespace-separated numbers ``fx fy cx cy k1 k2 p1 p2 k3`` (pixels for
the first four; OpenCV radial-tangential coefficients after). The file does not store the sensor
size: the DAVIS240C of the dataset is 240x180, the default. We also accept four numbers
(``fx fy cx cy``, no distortion) and eight (``k3`` omitted). Blank lines and CRLF endings are
ignored.
"""

from __future__ import annotations

import os
from pathlib import Path

from pcaflow.atomic import atomic_open
from pcaflow.calib.camera import CameraModel
from pcaflow.errors import CalibrationError, ConfigError

ECD_FIELDS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def read_text(path: str | os.PathLike) -> str:
    """The UTF-8 text of a calibration file; CalibrationError if it is missing or unreadable."""
    p = Path(path)
    if not p.exists():
        raise CalibrationError(p, "calibration file not found")
    if not p.is_file():
        raise CalibrationError(p, "not a regular file")
    try:
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CalibrationError(p, "not a UTF-8 text file", position=f"byte {exc.start}") from None
    except OSError as exc:
        raise CalibrationError(p, f"cannot read: {exc.strerror or exc}") from None


def parse_float(path, token: str, what: str, position: str) -> float:
    """``float(token)`` or a CalibrationError naming the file, position and field."""
    try:
        return float(token)
    except (TypeError, ValueError):
        raise CalibrationError(path, f"{what} must be a number, got {token!r}", position=position) from None


def load_ecd_calib(path: str | os.PathLike, width: int = 240, height: int = 180) -> CameraModel:
    """Read an ECD ``calib.txt`` (``fx fy cx cy k1 k2 p1 p2 k3``) as a radtan :class:`CameraModel`
    (``none`` when every coefficient is zero)."""
    text = read_text(path)
    lines = [(i + 1, line.split()) for i, line in enumerate(text.splitlines()) if line.strip()]
    if not lines:
        raise CalibrationError(path, "empty file, expected one line 'fx fy cx cy k1 k2 p1 p2 k3'",
                               position="line 1")
    if len(lines) > 1:
        raise CalibrationError(
            path, "expected exactly one line 'fx fy cx cy k1 k2 p1 p2 k3', found more", position=f"line {lines[1][0]}"
        )
    lineno, tokens = lines[0]
    if len(tokens) not in (4, 8, 9):
        raise CalibrationError(
            path, f"expected 9 numbers 'fx fy cx cy k1 k2 p1 p2 k3' (or 4 or 8), got {len(tokens)}",
            position=f"line {lineno}",
        )
    values = [
        parse_float(path, tok, ECD_FIELDS[i], f"line {lineno}, field {i + 1}") for i, tok in enumerate(tokens)
    ]
    fx, fy, cx, cy = values[:4]
    coeffs = tuple(values[4:])
    try:
        # all-zero coefficients are an undistorted camera (what write_ecd_calib writes for "none")
        distorted = any(c != 0.0 for c in coeffs)
        return CameraModel(width, height, fx, fy, cx, cy, "radtan" if distorted else "none",
                           coeffs if distorted else ())
    except ConfigError as exc:
        raise CalibrationError(path, str(exc), position=f"line {lineno}") from None


def write_ecd_calib(path: str | os.PathLike, camera: CameraModel) -> None:
    """Write ``camera`` as an ECD ``calib.txt`` atomically (the sensor size is not stored).

    ``"none"`` is written with zero coefficients; ``"equidistant"`` and 8-coefficient rational
    models have no ECD representation and raise ConfigError.
    """
    if camera.distortion == "none":
        coeffs = (0.0,) * 5
    elif camera.distortion == "radtan" and len(camera.dist_coeffs) in (4, 5):
        coeffs = tuple(camera.dist_coeffs) + (0.0,) * (5 - len(camera.dist_coeffs))
    else:
        raise ConfigError(
            f"ECD calib.txt stores only radtan k1 k2 p1 p2 k3; cannot write {camera.distortion!r}"
            f" with {len(camera.dist_coeffs)} coefficients"
        )
    values = (camera.fx, camera.fy, camera.cx, camera.cy) + coeffs
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(" ".join(repr(float(v)) for v in values) + "\n")
