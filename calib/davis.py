"""A default pinhole camera for iniVation / jAER chips recorded without a calibration.

The focal length in pixels is the lens focal length over the pixel pitch; the principal point is
the centre of the pixel array, ``((W-1)/2, (H-1)/2)`` in pcaflow's pixel-centre convention; no
distortion. It is a nominal model (a real lens's focal length and centre are off by a few per
cent), good enough to run the visual odometry; a calibration file replaces it.
"""

from __future__ import annotations

import os
from pathlib import Path

from pcaflow.calib.camera import CameraModel
from pcaflow.errors import ConfigError

#: Pixel pitch in micrometres by chip family (jAER's ``setPixelWidthUm``).
PIXEL_PITCH_UM = {"DVS128": 40.0, "DAVIS240": 18.5, "DAVIS346": 18.5, "DAVIS128": 18.5}

#: Lens focal length (mm) assumed when the recording does not name one: the 4.5 mm lens of
#: jAER's optical-flow filters (``ImuFlow.lensFocalLengthMm``), the lens of the DAVIS240 kits.
DEFAULT_LENS_MM = 4.5


def pixel_pitch_um(chip: str) -> float | None:
    """Pixel pitch (µm) of a chip name such as ``DAVIS240C`` or ``Davis346B``, or None."""
    name = chip.upper()
    for family, pitch in PIXEL_PITCH_UM.items():
        if name.startswith(family):
            return pitch
    return None


def default_davis_camera(chip: str, width: int, height: int,
                         lens_focal_mm: float | None = None) -> CameraModel:
    """The nominal pinhole camera of ``chip`` (``fx = fy = lens_focal_mm / pitch``, pixels).

    ``lens_focal_mm`` defaults to :data:`DEFAULT_LENS_MM`. Raises ConfigError for a chip whose
    pixel pitch is not in :data:`PIXEL_PITCH_UM`.
    """
    pitch = pixel_pitch_um(chip)
    if pitch is None:
        raise ConfigError(f"no pixel pitch known for chip {chip!r} (known: "
                          f"{', '.join(PIXEL_PITCH_UM)}); give a calibration file")
    focal_mm = DEFAULT_LENS_MM if lens_focal_mm is None else float(lens_focal_mm)
    if not focal_mm > 0:
        raise ConfigError(f"lens focal length must be positive, got {focal_mm} mm")
    f_px = focal_mm * 1000.0 / pitch
    return CameraModel(width, height, f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0)


def recording_camera(path: str | os.PathLike, chip: str | None, width: int, height: int,
                     lens_focal_mm: float | None = None, lens_key: str | None = None):
    """The calibration of an iniVation recording read without one: ``calib.txt`` beside the
    file (ECD layout), else the nominal camera of ``chip`` (:func:`default_davis_camera`; the
    lens from ``lens_focal_mm``, read from the recording's ``lens_key``, else
    :data:`DEFAULT_LENS_MM`). Returns ``(camera or None, where it came from)``: None for a chip
    of unknown pixel pitch."""
    beside = Path(path).parent / "calib.txt"
    if beside.is_file():
        from pcaflow.calib import load_ecd_calib
        return load_ecd_calib(beside, width=width, height=height), os.fspath(beside)
    if chip is None or pixel_pitch_um(chip) is None:
        return None, f"none (no pixel pitch known for chip {chip or 'unnamed'})"
    cam = default_davis_camera(chip, width, height, lens_focal_mm)
    focal = DEFAULT_LENS_MM if lens_focal_mm is None else lens_focal_mm
    lens = f"{focal} mm lens from '{lens_key}'" if lens_key else f"default {DEFAULT_LENS_MM} mm lens"
    return cam, (f"nominal {chip} camera: {lens}, {pixel_pitch_um(chip)} um pixels, "
                 f"f = {cam.fx:.1f} px, centre ({cam.cx}, {cam.cy})")
