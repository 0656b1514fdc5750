"""Motion-capture CSV exports: OptiTrack Motive and Vicon Nexus / Tracker (see docs/formats.md).

Times in these exports are relative to the capture start: every reader takes ``t0_us``, the
time of the first frame in the recording's own time base.
"""

from __future__ import annotations

import csv
import os
import re
from fractions import Fraction

import numpy as np
from scipy.spatial.transform import Rotation

from pcaflow.datasets.formats.text_table import (DECIMAL, parse_float, parse_time_s, read_text,
                                                 trajectory_from_rows)
from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import TrajectoryError

# -- motion-capture CSV exports: shared pieces --------------------------------------------------
_LENGTH_UNITS = {"m": 1.0, "meters": 1.0, "metres": 1.0, "mm": 1e-3, "millimeters": 1e-3,
                 "millimetres": 1e-3, "cm": 1e-2, "centimeters": 1e-2, "centimetres": 1e-2}
_EULER_SEQ = re.compile(r"^(?:[XYZ]{3}|[xyz]{3})$")


def _csv_rows(path) -> list[list[str]]:
    lines = read_text(path)
    reader = csv.reader(lines)
    try:
        return [[c.strip() for c in row] for row in reader]
    except csv.Error as exc:  # a carriage return inside a field, an unterminated quote
        raise TrajectoryError(path, f"not a readable CSV line ({exc})",
                              position=f"line {reader.line_num}") from exc


def _blank(row: list[str]) -> bool:
    return not any(row)


def _check_euler_seq(path, seq: str) -> str:
    if not _EULER_SEQ.match(seq) or len(set(seq.upper())) != 3:
        raise TrajectoryError(path, f"Euler sequence {seq!r} is not one of XYZ, XZY, YXZ, YZX, ZXY, "
                              "ZYX (upper case: intrinsic, lower case: extrinsic rotations)")
    return seq


def _euler_to_quat(seq: str, angles_by_axis: np.ndarray, degrees: bool) -> np.ndarray:
    """angles_by_axis: (N, 3) angles about x, y, z; combined in the order of ``seq``."""
    idx = ["xyz".index(a) for a in seq.lower()]
    return Rotation.from_euler(seq, angles_by_axis[:, idx], degrees=degrees).as_quat()


def _length_scale(path, stated: str | None, given: str | None, where: str) -> tuple[float, str]:
    """Metres per file unit, from the file's statement or, where it has none, the argument."""
    s = _LENGTH_UNITS.get(stated.lower()) if stated else None
    if stated and s is None:
        raise TrajectoryError(path, f"unknown length unit {stated!r} (known: m, cm, mm)",
                              position=where)
    g = _LENGTH_UNITS.get(given.lower()) if given else None
    if given and g is None:
        raise TrajectoryError(path, f"length_unit={given!r} is not one of 'm', 'cm', 'mm'")
    if s is not None and g is not None and s != g:
        raise TrajectoryError(path, f"the file states length unit {stated!r} but "
                              f"length_unit={given!r} was given", position=where)
    if s is None and g is None:
        raise TrajectoryError(path, "the file does not state its length unit; pass "
                              "length_unit='m', 'cm' or 'mm'", position=where)
    return (s if s is not None else g), (stated or given)


def _mocap_rows(path, rows, first: int, stop: int, time_of, cols: list[int], n_cols: int):
    """Data rows ``first:stop`` -> (t_us, values (N, len(cols)), line numbers, n_missing).

    ``time_of(row, lineno)`` gives the row's time in us; a row with an empty cell among
    ``cols`` is dropped and counted; a row of the wrong length is an error.
    """
    t_list, v_list, l_list = [], [], []
    n_missing = 0
    for i in range(first, stop):
        row, lineno = rows[i], i + 1
        if _blank(row):
            continue
        if len(row) < n_cols or any(row[n_cols:]):
            raise TrajectoryError(path, f"expected {n_cols} comma-separated columns, found "
                                  f"{len(row)}", position=f"line {lineno}")
        t = time_of(row, lineno)
        cells = [row[c] for c in cols]
        if not all(cells):
            n_missing += 1
            continue
        v_list.append([parse_float(path, row[c], lineno, c + 1, "value") for c in cols])
        t_list.append(t)
        l_list.append(lineno)
    for t, lineno in zip(t_list, l_list):
        if not -2**63 <= t < 2**63:
            raise TrajectoryError(path, f"time {t} us (t0 + frame time) does not fit int64",
                                  position=f"line {lineno}")
    return (np.array(t_list, dtype=np.int64), np.array(v_list, dtype=np.float64).reshape(-1, len(cols)),
            np.array(l_list, dtype=np.int64), n_missing)


def _pick_body(path, names: list[str], body: str | None, kind: str, where: str) -> str:
    if not names:
        raise TrajectoryError(path, f"no {kind} with both rotation and position columns",
                              position=where)
    if body is None:
        if len(names) > 1:
            raise TrajectoryError(path, f"{len(names)} {kind}s in the file ({', '.join(names)}); "
                                  "choose one with body=", position=where)
        return names[0]
    if body in names:
        return body
    short = [n for n in names if n.split(":")[-1] == body]
    if len(short) == 1:
        return short[0]
    raise TrajectoryError(path, f"no {kind} named {body!r}; the file has {', '.join(names)}",
                          position=where)


# -- OptiTrack Motive ---------------------------------------------------------------------------
_MOTIVE_BODY_TYPES = ("Rigid Body", "Bone")
_MOTIVE_LABELS = ("Type", "Name", "ID", "Parent")


def read_motive_csv(path: str | os.PathLike, *, t0_us: int, body: str | None = None,
                    length_unit: str | None = None, euler_seq: str | None = None,
                    sort: bool = False) -> Trajectory:
    """Read one rigid body from an OptiTrack Motive CSV export (format versions 1.1x-1.2x).

    Layout (the export needs "Header information" enabled)::

        Format Version,1.23,Take Name,...,Rotation Type,Quaternion,Length Units,Meters,...
        <blank>
        ,Type,Rigid Body,Rigid Body,...,Marker,...
        ,Name,Wand,Wand,...
        ,ID,1,1,...
        ,Parent,...                        (Motive 3, optional)
        ,,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,...
        Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,...
        0,0.000000,0.01,0.02,...

    Older exports leave the ``Type`` / ``Name`` / ``ID`` labels out (rows start ``,,``); they
    are then taken in that order. Columns of type ``Rigid Body`` (or skeleton ``Bone``) are
    grouped by name; ``body`` picks one (a full name, or the part after ``:`` when unique;
    optional when the file has one body). Markers and quality columns are ignored.

    Time: ``t_us = t0_us + Time (Seconds)`` (the export's time is relative to the take's start,
    so the caller gives the time base). Positions: scaled to metres by the header's
    ``Length Units`` (Meters, Centimeters, Millimeters); a file without that field needs
    ``length_unit=``. Rotation: ``X Y Z W`` columns are a quaternion (x y z w); three ``X Y Z``
    columns are Euler angles in **degrees** about the x, y, z axes, combined in the order the
    header's ``Rotation Type`` names (``XYZ``, ``ZYX``, ...) as *intrinsic* rotations (rotating
    axes; ``XYZ``: ``R = Rx(X) Ry(Y) Rz(Z)``), which is Motive's convention for its Euler
    exports. ``euler_seq`` overrides it (scipy convention: upper case intrinsic, lower case
    extrinsic), and is required when an Euler export does not state its Rotation Type.
    Frames where the body is untracked (empty cells) are dropped and counted in
    ``repairs["dropped_missing"]``.
    """
    rows = _csv_rows(path)
    meta_i = next((i for i, r in enumerate(rows) if r and r[0] == "Format Version"), None)
    if meta_i is None:
        raise TrajectoryError(path, "no 'Format Version' line: not a Motive CSV export, or "
                              "exported without header information", position="line 1")
    meta_row = rows[meta_i]
    meta = {meta_row[k]: meta_row[k + 1] for k in range(0, len(meta_row) - 1, 2) if meta_row[k]}
    axis_i = next((i for i in range(meta_i + 1, len(rows)) if len(rows[i]) >= 2
                   and rows[i][0].lower() == "frame" and rows[i][1].lower().startswith("time")), None)
    if axis_i is None:
        raise TrajectoryError(path, "no 'Frame,Time (Seconds),...' column header row",
                              position=f"lines {meta_i + 1}-{len(rows)}")
    where = f"line {axis_i + 1}"
    head = [i for i in range(meta_i + 1, axis_i) if not _blank(rows[i])]
    labelled = {rows[i][1]: i for i in head if len(rows[i]) > 1 and rows[i][1] in _MOTIVE_LABELS}
    if labelled:
        type_i, name_i = labelled.get("Type"), labelled.get("Name")
    else:  # older exports: unlabelled Type, Name, ID rows, then the component row
        type_i, name_i = (head[0], head[1]) if len(head) >= 3 else (None, None)
    comp_i = head[-1] if head else None
    if type_i is None or name_i is None or comp_i is None or comp_i in (type_i, name_i):
        raise TrajectoryError(path, "expected the Type, Name, ID and Rotation/Position header "
                              "rows above the Frame,Time row", position=where)
    axis_row = rows[axis_i]

    def cell(i, c):
        r = rows[i]
        return r[c] if c < len(r) else ""

    # the table's width: trailing header cells empty in every header row are padding
    n_cols = max(len(rows[i]) for i in head + [axis_i])
    while n_cols > 2 and not any(cell(i, n_cols - 1) for i in head + [axis_i]):
        n_cols -= 1

    bodies: dict[str, dict[tuple[str, str], int]] = {}
    for c in range(2, len(axis_row)):
        if cell(type_i, c) in _MOTIVE_BODY_TYPES and cell(comp_i, c) in ("Rotation", "Position"):
            bodies.setdefault(cell(name_i, c), {})[(cell(comp_i, c), axis_row[c].upper())] = c
    usable = [n for n, m in bodies.items() if all(("Position", a) in m for a in "XYZ")
              and all(("Rotation", a) in m for a in "XYZ")]
    name = _pick_body(path, usable, body, "rigid body", where)
    m = bodies[name]

    rot_type = meta.get("Rotation Type")
    quaternion = ("Rotation", "W") in m
    if quaternion and rot_type not in (None, "Quaternion"):
        raise TrajectoryError(path, f"Rotation Type is {rot_type!r} but body {name!r} has a W "
                              "rotation column", position=f"line {meta_i + 1}")
    if not quaternion:
        if rot_type == "Quaternion":
            raise TrajectoryError(path, f"Rotation Type is Quaternion but body {name!r} has no W "
                                  "rotation column", position=where)
        seq = euler_seq or rot_type
        if seq is None:
            raise TrajectoryError(path, "Euler-angle export without a Rotation Type in the "
                                  "header; pass euler_seq= (e.g. 'XYZ')", position=f"line {meta_i + 1}")
        seq = _check_euler_seq(path, seq)
    scale, unit = _length_scale(path, meta.get("Length Units"), length_unit, f"line {meta_i + 1}")
    rot_axes = "XYZW" if quaternion else "XYZ"
    cols = [m[("Position", a)] for a in "XYZ"] + [m[("Rotation", a)] for a in rot_axes]

    def time_of(row, lineno):
        return int(t0_us) + parse_time_s(path, row[1], lineno, 2, "Time (Seconds)")

    t, v, lines, n_missing = _mocap_rows(path, rows, axis_i + 1, len(rows), time_of, cols, n_cols)
    p = v[:, 0:3] * scale
    q = v[:, 3:7] if quaternion else _euler_to_quat(seq, v[:, 3:6], degrees=True)
    info = {"body": name, "take": meta.get("Take Name"), "format_version": meta.get("Format Version"),
            "rotation_type": "Quaternion" if quaternion else seq, "length_unit": unit,
            "coordinate_space": meta.get("Coordinate Space"),
            "capture_start_time": meta.get("Capture Start Time"),
            "export_frame_rate": meta.get("Export Frame Rate"), "t0_us": int(t0_us)}
    return trajectory_from_rows(path, t, p, q, lines, sort=sort, fmt="motive",
                       repairs={"dropped_missing": n_missing}, info=info)


# -- Vicon Nexus / Tracker ----------------------------------------------------------------------
_VICON_AXES = ("RX", "RY", "RZ", "TX", "TY", "TZ")
_ANGLE_UNITS = {"deg": True, "degrees": True, "rad": False, "radians": False}


def _vicon_sections(rows) -> list[tuple[str, int]]:
    """(name, row index of the name line) of every section: a name line, then a rate line."""
    out = []
    for i in range(len(rows) - 1):
        r, nxt = rows[i], rows[i + 1]
        if (r and r[0] and not any(r[1:]) and nxt and nxt[0] and not any(nxt[1:])
                and DECIMAL.match(nxt[0]) and not DECIMAL.match(r[0])):
            out.append((r[0], i))
    return out


def read_vicon_csv(path: str | os.PathLike, *, t0_us: int, body: str | None = None,
                   section: str | None = None, rotation: str = "helical",
                   sort: bool = False) -> Trajectory:
    """Read one segment / object from a Vicon Nexus or Tracker CSV export.

    Layout (one or more sections, each ended by a blank line)::

        Segments                              <- section name
        100                                   <- frame rate, Hz
        ,,Subject:Pelvis,,,,,,Subject:Head,,,,,,
        Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,RX,RY,RZ,TX,TY,TZ
        ,,deg,deg,deg,mm,mm,mm,deg,deg,deg,mm,mm,mm
        1,0,12.1,-3.5,88.0,1021.4,-310.2,980.7,...

    Supported: sections whose column row has ``RX RY RZ TX TY TZ`` groups (Nexus
    ``Segments``, Tracker object exports; a ``Global Angle`` prefix of Tracker object names is
    dropped). ``section`` picks a section by name (default: the first with such columns);
    ``Trajectories`` / ``Model Outputs`` sections hold marker positions without orientation
    and are refused. ``body`` picks a group by full name or by the part after ``:`` (optional
    when there is one).

    Units come from the units row: translations ``mm`` / ``cm`` / ``m`` (scaled to metres),
    angles ``deg`` / ``rad``. The file does not say how RX RY RZ encode the rotation; the
    export setting decides. ``rotation="helical"`` (the Nexus default): ``(RX, RY, RZ)`` is
    the rotation vector, axis times angle, world <- segment. Otherwise ``rotation`` is a
    scipy Euler sequence, e.g. ``"XYZ"`` (intrinsic ``R = Rx(RX) Ry(RY) Rz(RZ)``, Vicon's
    "Euler XYZ") or ``"xyz"`` (extrinsic); angles are taken by axis letter.

    Time: ``t_us = t0_us + (Frame - first Frame of the section) / rate``, exact (rate read
    as a decimal fraction, rounded half to even to 1 us); ``Sub Frame`` must be 0. Frames with
    empty cells for the chosen body (occlusion) are dropped and counted in
    ``repairs["dropped_missing"]``.
    """
    if rotation != "helical":
        rotation = _check_euler_seq(path, rotation)
    rows = _csv_rows(path)
    sections = _vicon_sections(rows)
    if not sections:
        raise TrajectoryError(path, "no Vicon section header (a name line such as 'Segments' "
                              "followed by a frame-rate line)", position="line 1")

    def has_pose(i):
        cols_row = rows[i + 3] if i + 3 < len(rows) else []
        return all(a in cols_row for a in _VICON_AXES)

    if section is None:
        chosen = next(((n, i) for n, i in sections if has_pose(i)), None)
        if chosen is None:
            raise TrajectoryError(path, "no section with RX RY RZ TX TY TZ columns (sections: "
                                  f"{', '.join(n for n, _ in sections)}); marker trajectories "
                                  "carry no orientation", position=f"line {sections[0][1] + 1}")
    else:
        chosen = next(((n, i) for n, i in sections if n.lower() == section.lower()), None)
        if chosen is None:
            raise TrajectoryError(path, f"no section {section!r}; the file has "
                                  f"{', '.join(n for n, _ in sections)}")
    sec_name, s0 = chosen
    names_i, cols_i, units_i = s0 + 2, s0 + 3, s0 + 4
    if units_i >= len(rows):
        raise TrajectoryError(path, f"section {sec_name!r} ends inside its header",
                              position=f"line {len(rows)}")
    cols_row, names_row, units_row = rows[cols_i], rows[names_i], rows[units_i]
    if len(cols_row) < 2 or cols_row[0].lower() != "frame" or cols_row[1].lower() != "sub frame":
        raise TrajectoryError(path, "expected the 'Frame,Sub Frame,...' column row",
                              position=f"line {cols_i + 1}")
    if not all(a in cols_row for a in _VICON_AXES):
        raise TrajectoryError(path, f"section {sec_name!r} has no RX RY RZ TX TY TZ columns: it "
                              "holds positions without orientation, not poses",
                              position=f"line {cols_i + 1}")
    if units_row and units_row[0] and DECIMAL.match(units_row[0]):
        raise TrajectoryError(path, "expected a units row (',,deg,deg,deg,mm,mm,mm') under the "
                              "column row", position=f"line {units_i + 1}")
    rate_text = rows[s0 + 1][0]
    try:
        rate = Fraction(rate_text)
    except (ValueError, ZeroDivisionError):
        rate = Fraction(0)
    if rate <= 0:
        raise TrajectoryError(path, f"frame rate {rate_text!r} is not a positive number",
                              position=f"line {s0 + 2}")

    groups: dict[str, dict[str, int]] = {}
    current = None
    for c in range(2, len(cols_row)):
        if c < len(names_row) and names_row[c]:
            current = re.sub(r"^Global (Angle|Position) ", "", names_row[c])
        if current is not None and cols_row[c] in _VICON_AXES:
            groups.setdefault(current, {}).setdefault(cols_row[c], c)
    usable = [n for n, g in groups.items() if all(a in g for a in _VICON_AXES)]
    name = _pick_body(path, usable, body, "segment", f"line {names_i + 1}")
    cols = [groups[name][a] for a in ("TX", "TY", "TZ", "RX", "RY", "RZ")]

    def unit(c):
        return units_row[c].lower() if c < len(units_row) else ""

    t_units = {unit(c) for c in cols[:3]}
    r_units = {unit(c) for c in cols[3:]}
    if len(t_units) != 1 or len(r_units) != 1 or next(iter(r_units)) not in _ANGLE_UNITS:
        raise TrajectoryError(path, f"units of {name!r} are {[unit(c) for c in cols]}; "
                              "expected one length unit (mm, cm, m) for TX TY TZ and one angle "
                              "unit (deg, rad) for RX RY RZ", position=f"line {units_i + 1}")
    scale, t_unit = _length_scale(path, next(iter(t_units)), None, f"line {units_i + 1}")
    degrees = _ANGLE_UNITS[next(iter(r_units))]

    stop = next((i for i in range(units_i + 1, len(rows)) if _blank(rows[i])), len(rows))
    first_frame: list[int] = []

    def time_of(row, lineno):
        try:
            frame, sub = int(row[0]), int(row[1] or "0")
        except ValueError:
            raise TrajectoryError(path, f"Frame / Sub Frame {row[0]!r}, {row[1]!r} are not "
                                  "integers", position=f"line {lineno}") from None
        if sub != 0:
            raise TrajectoryError(path, f"Sub Frame {sub}: sub-frame rows (device rate) are not "
                                  "poses", position=f"line {lineno}")
        if not first_frame:
            first_frame.append(frame)
        return int(t0_us) + round(Fraction(frame - first_frame[0]) * 1_000_000 / rate)

    n_cols = len(cols_row)
    while n_cols > 2 and not cols_row[n_cols - 1]:
        n_cols -= 1
    t, v, lines, n_missing = _mocap_rows(path, rows, units_i + 1, stop, time_of, cols, n_cols)
    p = v[:, 0:3] * scale
    if rotation == "helical":
        rv = np.deg2rad(v[:, 3:6]) if degrees else v[:, 3:6]
        q = Rotation.from_rotvec(rv).as_quat()
    else:
        q = _euler_to_quat(rotation, v[:, 3:6], degrees=degrees)
    info = {"body": name, "section": sec_name, "rate_hz": float(rate), "rotation": rotation,
            "length_unit": t_unit, "angle_unit": "deg" if degrees else "rad",
            "first_frame": first_frame[0] if first_frame else None, "t0_us": int(t0_us)}
    return trajectory_from_rows(path, t, p, q, lines, sort=sort, fmt="vicon",
                       repairs={"dropped_missing": n_missing}, info=info)
