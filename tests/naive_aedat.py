"""Slow reference decoders and small writers of jAER AEDAT 2.0 and cAER AEDAT 3.1, for tests.

The decoders follow the format descriptions in docs/formats.md record by record in plain
Python; the writers build files from the same descriptions (no real AEDAT 3.1 recording exists
in the shared data, so the 3.1 files of the tests are written here from the specification).
"""

from __future__ import annotations

import struct

import numpy as np

RESET_BACKSTEP_US = 100_000


# -- AEDAT 2.0 ----------------------------------------------------------------------------------
def aedat2_header(chip_class="eu.seebetter.ini.chips.davis.DAVIS240C", prefs=None) -> bytes:
    lines = [b"#!AER-DAT2.0\r\n", b"# This is a raw AE data file - do not edit\r\n",
             b"# Data format is int32 address, int32 timestamp (8 bytes total)\r\n"]
    if chip_class:
        lines.append(f"# AEChip: {chip_class}\r\n".encode())
    if prefs:
        lines.append(b"#Start of Preferences for this AEChip\r\n")
        for k, v in prefs.items():
            lines.append(f'#                <entry key="{k}" value="{v}"/>\r\n'.encode())
        lines.append(b"#End of Preferences for this AEChip\r\n")
    return b"".join(lines)


def davis_dvs(x, y, p, width=240, height=180) -> int:
    """Raw DAVIS address of a DVS event at top-left (x, y) (inverse of the reader's flip)."""
    return ((height - 1 - y) << 22) | ((width - 1 - x) << 12) | ((1 if p > 0 else 0) << 11)


def dvs128_dvs(x, y, p) -> int:
    return ((127 - y) << 8) | ((127 - x) << 1) | (0 if p > 0 else 1)


def davis_imu_words(values) -> list[int]:
    """The 7 raw IMU addresses of one sample (ax, ay, az, temp, gx, gy, gz as int16)."""
    return [0x80000C00 | (code << 28) | ((int(v) & 0xFFFF) << 12) for code, v in enumerate(values)]


def aedat2_records(addresses, timestamps) -> bytes:
    a = np.asarray(addresses, np.int64) & 0xFFFFFFFF
    t = np.asarray(timestamps, np.int64) & 0xFFFFFFFF
    rec = np.empty((len(a), 2), ">u4")
    rec[:, 0], rec[:, 1] = a, t
    return rec.tobytes()


def decode_aedat2(data: bytes, layout: str, width: int, height: int):
    """Events (t, x, y, p lists), IMU samples [(t, [7 raw])], counts dict of a record stream."""
    ev = ([], [], [], [])
    imu = []
    counts = {"aps": 0, "special": 0, "imu_broken": 0, "resets": 0, "wraps": 0}
    wraps = offset = 0
    last_raw = last_t = None
    open_sample = None        # (t, values, next code)
    for i in range(len(data) // 8):
        addr, raw = struct.unpack_from(">II", data, 8 * i)
        if last_raw is not None and raw < last_raw and last_raw - raw > 2 ** 31:
            wraps += 1
            counts["wraps"] += 1
        last_raw = raw
        t = wraps * 2 ** 32 + raw + offset
        if last_t is not None and last_t - t >= RESET_BACKSTEP_US:
            offset += last_t - t
            counts["resets"] += 1
            t = last_t
        last_t = t
        is_imu = layout == "davis" and addr >> 31 and (addr & 0xC00) == 0xC00
        if is_imu:
            code = (addr >> 28) & 7
            value = (addr >> 12) & 0xFFFF
            value = value - 65536 if value >= 32768 else value
            if code == 0:
                if open_sample is not None:
                    counts["imu_broken"] += 1
                open_sample = (t, [value], 1)
            elif open_sample is not None and code == open_sample[2]:
                open_sample = (open_sample[0], open_sample[1] + [value], code + 1)
                if code == 6:
                    imu.append((open_sample[0], open_sample[1]))
                    open_sample = None
            elif open_sample is not None:
                counts["imu_broken"] += 1
                open_sample = None
            continue
        if open_sample is not None:
            counts["imu_broken"] += 1
            open_sample = None
        if layout == "davis":
            if addr >> 31:
                counts["aps"] += 1
                continue
            if (addr >> 10) & 3 == 1:
                counts["special"] += 1
                continue
            rx, ry, p = (addr >> 12) & 0x3FF, (addr >> 22) & 0x1FF, 1 if addr & 0x800 else -1
        else:
            if addr & 0x8000:
                counts["special"] += 1
                continue
            rx, ry, p = (addr >> 1) & 0x7F, (addr >> 8) & 0x7F, -1 if addr & 1 else 1
        for lst, v in zip(ev, (t, width - 1 - rx if rx < width else 65535,
                                height - 1 - ry if ry < height else 65535, p)):
            lst.append(v)
    if open_sample is not None:
        counts["imu_broken"] += 1
    return ev, imu, counts


# -- AEDAT 3.1 ----------------------------------------------------------------------------------
def aedat3_header(source="DAVIS240C") -> bytes:
    lines = [b"#!AER-DAT3.1\r\n", b"#Format: RAW\r\n"]
    if source:
        lines.append(f"#Source 1: {source}\r\n".encode())
    lines += [b"#Start-Time: 2017-01-01 00:00:00 (TZ+0000)\r\n", b"#!END-HEADER\r\n"]
    return b"".join(lines)


def aedat3_packet(etype, events: bytes, event_size, ts_offset=4, overflow=0, number=None,
                  valid=None, source=1) -> bytes:
    """A packet: the 28-byte header (capacity = number) and its events."""
    n = len(events) // event_size if number is None else number
    v = n if valid is None else valid
    return struct.pack("<hhiiiiii", etype, source, event_size, ts_offset, overflow, n, n, v) + events


def polarity_events(x, y, p, ts, valid=None) -> bytes:
    valid = np.ones(len(x), bool) if valid is None else np.asarray(valid)
    data = (np.asarray(x, np.int64) << 17) | (np.asarray(y, np.int64) << 2) | \
        (np.asarray(p) > 0).astype(np.int64) << 1 | valid.astype(np.int64)
    rec = np.empty((len(data), 2), "<u4")
    rec[:, 0], rec[:, 1] = data & 0xFFFFFFFF, np.asarray(ts, np.int64)
    return rec.tobytes()


def imu6_events(ts, accel_g, gyro_deg_s, temp_c) -> bytes:
    out = b""
    for t, a, g, c in zip(ts, accel_g, gyro_deg_s, temp_c):
        out += struct.pack("<Ii7f", 1, int(t), *a, *g, c)
    return out


def special_events(ts, kinds) -> bytes:
    return b"".join(struct.pack("<Ii", (int(k) << 1) | 1, int(t)) for t, k in zip(ts, kinds))


def frame_event(t_start_exposure, w=2, h=2) -> bytes:
    """One frame event: info, 4 timestamps, lengths, positions, w*h uint16 pixels."""
    return struct.pack("<Iiiiiiiii", 1, t_start_exposure - 10, t_start_exposure + 1000,
                       t_start_exposure, t_start_exposure + 900, w, h, 0, 0) + bytes(2 * w * h)


def decode_aedat3_polarity(data: bytes, data_offset: int):
    """(t, x, y, p) lists of every valid polarity event of a packet stream, reset repairs applied."""
    out = ([], [], [], [])
    pos = data_offset
    last_t = None
    offset = 0
    while pos < len(data):
        etype, _src, esize, tso, ovf, cap, num, _v = struct.unpack_from("<hhiiiiii", data, pos)
        body = pos + 28
        for i in range(num):
            b = body + i * esize
            (ts,) = struct.unpack_from("<i", data, b + tso)
            t = (ovf << 31) + ts + offset
            valid = data[b] & 1
            if not valid:
                continue
            if last_t is not None and last_t - t >= RESET_BACKSTEP_US:
                offset += last_t - t
                t = last_t
            last_t = t
            if etype == 1:
                (d,) = struct.unpack_from("<I", data, b)
                for lst, v in zip(out, (t, (d >> 17) & 0x7FFF, (d >> 2) & 0x7FFF, 1 if d & 2 else -1)):
                    lst.append(v)
        pos = body + cap * esize
    return out
