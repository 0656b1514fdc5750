"""The text-table machinery every text reader shares: exact decimal time, numbered lines,
whitespace and EuRoC-style CSV tables, time order, unit quaternions, positions, rows out.

Errors are :class:`~pcaflow.errors.TrajectoryError` naming the file and the line (IMU and
trajectory files alike). Decimal seconds are converted to microseconds exactly from the text
(no float round trip), rounding half to even below 1 us: see :func:`seconds_text_to_us`.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import TrajectoryError

#: A quaternion whose norm differs from 1 by more than this is an error, not a rounding effect.
QUAT_NORM_TOLERANCE = 1e-3
#: A norm deviation above this (and within QUAT_NORM_TOLERANCE) is counted as a repair.
QUAT_NORM_COUNT_ABOVE = 1e-6

#: Largest plausible position coordinate, metres per axis: Earth-centred and UTM coordinates
#: (a few 10**6 m) still fit; 1e300 does not.
POSITION_LIMIT_M = 1e7

#: A plain decimal number: sign, integer digits, fraction digits, exponent (groups 1-4).
DECIMAL = re.compile(r"^([+-]?)(\d*)(?:\.(\d*))?(?:[eE]([+-]?\d{1,3}))?$")

# -- time text ------------------------------------------------------------------------------
def decimal_text_to_int(text: str, shift: int) -> int:
    """The decimal number ``text`` times ``10**shift``, rounded half to even, exactly.

    The digits are read as an integer, never through a float: ``("1.5", 6)`` -> 1500000,
    ``("1403636579763555584", -3)`` -> 1403636579763556 (ns -> us). Raises ValueError for
    anything that is not a plain decimal number (``nan``, ``inf``, ``0x10``, empty) or whose
    result does not fit an int64.
    """
    m = DECIMAL.match(text.strip())
    if m is None:
        raise ValueError(f"{text!r} is not a decimal number")
    sign, whole, frac, exp = m.group(1), m.group(2), m.group(3) or "", m.group(4)
    if not whole and not frac:
        raise ValueError(f"{text!r} is not a decimal number")
    mantissa = int(whole + frac or "0")
    e10 = (int(exp) if exp else 0) - len(frac) + shift
    if e10 >= 0:
        value = mantissa * 10 ** e10
    else:
        div = 10 ** (-e10)
        value, rem = divmod(mantissa, div)
        if 2 * rem > div or (2 * rem == div and value % 2 == 1):
            value += 1
    if value >= 2 ** 63:
        raise ValueError(f"{text!r} is out of the int64 range once scaled")
    return -value if sign == "-" else value


def seconds_text_to_us(text: str) -> int:
    """Decimal seconds as text (``"1468940145.123456789"``, ``"12"``, ``"1.5e-3"``) -> int us.

    Exact: the digits are read as an integer, never as a float. Digits below one microsecond
    are rounded half to even (``"0.0000005"`` -> 0, ``"0.0000015"`` -> 2,
    ``"1468940145.123456789"`` -> 1468940145123457). Raises ValueError for anything that is
    not a plain decimal number.
    """
    return decimal_text_to_int(text, 6)


def us_to_seconds_text(t_us: int) -> str:
    """int microseconds -> decimal seconds with exactly six decimals (``1468940145.123457``)."""
    t = int(t_us)
    s, u = divmod(abs(t), 1_000_000)
    return f"{'-' if t < 0 else ''}{s}.{u:06d}"


# -- common text-table machinery -------------------------------------------------------------
def read_text(path: str | os.PathLike) -> list[str]:
    """The file's lines (split at ``\n`` only, so line numbers match an editor's)."""
    p = Path(path)
    if not p.exists():
        raise TrajectoryError(p, "no such file")
    if p.is_dir():
        raise TrajectoryError(p, "is a directory, expected a text file")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise TrajectoryError(p, f"cannot be read: {e.strerror}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise TrajectoryError(p, "is not a text file (not UTF-8)", position=f"line {line}") from None
    return [line.rstrip("\r") for line in text.split("\n")]


def parse_float(path, cell: str, lineno: int, col: int, name: str) -> float:
    """The finite float in ``cell`` (line ``lineno``, 1-based column ``col`` named ``name``)."""
    try:
        v = float(cell)
    except ValueError:
        raise TrajectoryError(path, f"column {col} ({name}): {cell!r} is not a number",
                              position=f"line {lineno}") from None
    if not math.isfinite(v):
        raise TrajectoryError(path, f"column {col} ({name}): {cell!r} is not a finite number",
                              position=f"line {lineno}")
    return v


def parse_time_s(path, cell: str, lineno: int, col: int = 1, name: str = "t") -> int:
    """Decimal seconds in ``cell`` -> int64 us, exactly (:func:`seconds_text_to_us`)."""
    try:
        return seconds_text_to_us(cell)
    except ValueError:
        raise TrajectoryError(path, f"column {col} ({name}): {cell!r} is not a time in seconds",
                              position=f"line {lineno}") from None


def whitespace_table(path, columns: tuple[str, ...], what: str):
    """Rows of a whitespace-separated table with ``#`` comments: (t_us, values, line numbers).

    Column 0 is decimal seconds, the others floats.
    """
    lines = read_text(path)
    n = len(columns)
    t_list, v_list, l_list = [], [], []
    for lineno, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        cells = line.replace(",", " ").split()
        if len(cells) != n:
            raise TrajectoryError(path, f"expected {n} columns ({' '.join(columns)}) in {what}, "
                                  f"found {len(cells)}", position=f"line {lineno}")
        t_list.append(parse_time_s(path, cells[0], lineno, 1, columns[0]))
        v_list.append([parse_float(path, c, lineno, k + 2, columns[k + 1])
                       for k, c in enumerate(cells[1:])])
        l_list.append(lineno)
    t = np.array(t_list, dtype=np.int64)
    v = np.array(v_list, dtype=np.float64).reshape(-1, n - 1)
    return t, v, np.array(l_list, dtype=np.int64)


def time_order(path, t_us: np.ndarray, lines: np.ndarray, *, strict: bool, sort: bool,
               hint: str = "sort=True repairs this") -> tuple[np.ndarray, dict[str, int]]:
    """Index array putting samples in time order, and the repair counts.

    ``strict``: timestamps must increase (trajectories); otherwise not decrease (IMU).
    """
    later, earlier = t_us[1:], t_us[:-1]  # compared, never subtracted (no int64 overflow)
    bad = np.flatnonzero(later <= earlier if strict else later < earlier)
    repairs = {"sorted_out_of_order": 0, "dropped_duplicate_time": 0}
    if bad.size == 0:
        return np.arange(len(t_us)), repairs
    if not sort:
        i = int(bad[0]) + 1
        rel = "not later than" if strict else "earlier than"
        raise TrajectoryError(path, f"timestamp {int(t_us[i])} us is {rel} the previous sample's "
                              f"{int(t_us[i - 1])} us (line {int(lines[i - 1])}); {hint}",
                              position=f"line {int(lines[i])}")
    order = np.argsort(t_us, kind="stable")
    repairs["sorted_out_of_order"] = int(np.count_nonzero(order != np.arange(len(t_us))))
    if strict:
        ts = t_us[order]
        keep = np.ones(len(order), dtype=bool)
        keep[1:] = ts[1:] != ts[:-1]
        repairs["dropped_duplicate_time"] = int(np.count_nonzero(~keep))
        order = order[keep]
    return order, repairs


def unit_quaternions(path, q: np.ndarray, lines: np.ndarray) -> tuple[np.ndarray, int]:
    """Rescale quaternions to unit norm; error if a norm is off by more than 1e-3."""
    with np.errstate(over="ignore", invalid="ignore"):  # 1e300 components: an error below
        norm = np.linalg.norm(q, axis=1)
    dev = np.abs(norm - 1.0)
    bad = np.flatnonzero(~(dev <= QUAT_NORM_TOLERANCE))
    if bad.size:
        i = int(bad[0])
        raise TrajectoryError(path, f"quaternion {q[i].tolist()} has norm {norm[i]:.6g}; expected a "
                              f"unit quaternion (within {QUAT_NORM_TOLERANCE:g})",
                              position=f"line {int(lines[i])}")
    # quaternions already unit to 1e-12 are kept bit for bit, so that write/read round-trips
    scale = np.where(dev > 1e-12, norm, 1.0)
    return q / scale[:, None], int(np.count_nonzero(dev > QUAT_NORM_COUNT_ABOVE))


def check_positions(path, p: np.ndarray, lines: np.ndarray) -> None:
    """Error naming the line of the first position (N, 3), m, that is not finite or beyond
    :data:`POSITION_LIMIT_M` per axis."""
    ok = np.all(np.abs(p) <= POSITION_LIMIT_M, axis=1)  # False for NaN too
    if not ok.all():
        i = int(np.argmin(ok))
        raise TrajectoryError(path, f"position {p[i].tolist()} m is not finite or beyond "
                              f"+-{POSITION_LIMIT_M:g} m per axis", position=f"line {int(lines[i])}")


def trajectory_from_rows(path, t_us, p, q, lines, *, sort: bool, fmt: str, repairs=None,
                         info=None) -> Trajectory:
    """A checked :class:`Trajectory` from a reader's columns: ``t_us`` (N,) int64, ``p`` (N, 3)
    m, ``q`` (N, 4) quaternions x y z w, ``lines`` (N,) their line numbers.

    Positions checked, quaternions made unit, samples put in time order (``sort``, see
    :func:`time_order`); ``repairs`` always holds ``normalized_quaternions``,
    ``sorted_out_of_order``, ``dropped_duplicate_time`` and ``dropped_missing`` (plus the
    reader's own ``repairs``); ``info`` gets ``path`` and ``format`` (``fmt``).
    """
    check_positions(path, p, lines)
    q, n_norm = unit_quaternions(path, q, lines)
    order, rep = time_order(path, t_us, lines, strict=True, sort=sort)
    all_repairs = {"normalized_quaternions": n_norm, **rep, "dropped_missing": 0}
    all_repairs.update(repairs or {})
    return Trajectory(t_us[order], p[order], q[order], repairs=all_repairs,
                      info={"path": os.fspath(path), "format": fmt, **(info or {})})


def float_text(x: float) -> str:
    """The shortest text that reads back to the same float64 (``repr``)."""
    return repr(float(x))


def write_rows(f, t_us: np.ndarray, values: np.ndarray) -> None:
    """Write ``t values...`` lines to the text file ``f``: times as :func:`us_to_seconds_text`,
    values (N, K) as :func:`float_text`."""
    buf = []
    for t, row in zip(t_us.tolist(), values.tolist()):
        buf.append(us_to_seconds_text(t) + " " + " ".join(map(float_text, row)) + "\n")
        if len(buf) >= 4096:
            f.write("".join(buf))
            buf.clear()
    f.write("".join(buf))


def euroc_column_name(cell: str) -> str:
    """``'#timestamp [ns]'`` -> ``'timestamp'``, ``' q_RS_w []'`` -> ``'q_rs_w'``."""
    return re.sub(r"\[.*?\]", "", cell).strip().lstrip("#").strip().lower()


def euroc_table(path, columns: tuple[str, ...], what: str):
    """Rows of an EuRoC-style CSV: (t_us, values in the order of ``columns[1:]``, lines).

    Columns are found by name in the ``#`` header line (units in brackets ignored, case
    ignored) or, without a header, taken as the first ``len(columns)``. Column 0 is integer
    (or decimal) nanoseconds, converted exactly to microseconds, half to even.
    """
    lines = read_text(path)
    cols: list[int] | None = None
    n_header = 0
    t_list, v_list, l_list = [], [], []
    for lineno, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if cols is None and not t_list and "timestamp" in line.lower():
                names = [euroc_column_name(c) for c in line.split(",")]
                while names and names[-1] == "":
                    names.pop()  # a trailing comma
                missing = [c for c in columns if c.lower() not in names]
                if missing:
                    raise TrajectoryError(path, f"{what} header has no column {', '.join(missing)} "
                                          f"(expected {', '.join(columns)})", position=f"line {lineno}")
                cols = [names.index(c.lower()) for c in columns]
                n_header = len(names)
            continue
        cells = [c.strip() for c in line.split(",")]
        while len(cells) > max(n_header, len(columns)) and cells[-1] == "":
            cells.pop()
        if cols is None:
            cols = list(range(len(columns)))
        need = n_header or len(columns)
        if (n_header and len(cells) != n_header) or len(cells) < need:
            raise TrajectoryError(path, f"expected {need} comma-separated columns in {what}, "
                                  f"found {len(cells)}", position=f"line {lineno}")
        try:
            t_list.append(decimal_text_to_int(cells[cols[0]], -3))
        except ValueError:
            raise TrajectoryError(path, f"column {cols[0] + 1} (timestamp): {cells[cols[0]]!r} is "
                                  "not a time in nanoseconds", position=f"line {lineno}") from None
        v_list.append([parse_float(path, cells[c], lineno, c + 1, columns[k + 1])
                       for k, c in enumerate(cols[1:])])
        l_list.append(lineno)
    return (np.array(t_list, dtype=np.int64),
            np.array(v_list, dtype=np.float64).reshape(-1, len(columns) - 1),
            np.array(l_list, dtype=np.int64))
