"""cAER AEDAT 3.1, on files written from the format's specification (tests/naive_aedat.py; no
real 3.1 recording is in the shared data)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import naive_aedat as N
from pcaflow.datasets import registry
from pcaflow.datasets.formats import aedat3
from pcaflow.errors import EventFileError


def write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def polarity_packets(rng, n_packets=6, per=500, overflow_at=3):
    """Packets of random events with increasing time; from packet ``overflow_at`` on the
    31-bit timestamp has overflowed once."""
    out, t = [], 2**31 - 300_000
    for k in range(n_packets):
        ts = t + np.cumsum(rng.integers(0, 400, per))
        t = int(ts[-1])
        ovf = 0
        if k >= overflow_at:
            ovf, ts = 1, ts - 2**31
        valid = rng.random(per) > 0.05
        body = N.polarity_events(rng.integers(0, 240, per), rng.integers(0, 180, per),
                                 rng.choice([-1, 1], per), ts, valid)
        out.append(N.aedat3_packet(1, body, 8, overflow=ovf))
    return out


def test_polarity_kernel_agrees_with_naive_and_overflow(tmp_path):
    rng = np.random.default_rng(7)
    data = N.aedat3_header() + b"".join(polarity_packets(rng))
    path = write(tmp_path, "p.aedat", data)
    _, offset = aedat3.read_header(str(path))
    t, x, y, p = N.decode_aedat3_polarity(data, offset)
    for chunk in (1, 333, 10**6):
        src = aedat3.Aedat3Source(path, chunk_events=chunk)
        ev = src.read()
        assert ev.t.tolist() == t and ev.x.tolist() == x and ev.y.tolist() == y and ev.p.tolist() == p
    assert (ev.width, ev.height) == (240, 180) and src.metadata()["chip"] == "DAVIS240C"
    assert ev.t.max() > 2**31 and np.all(np.diff(ev.t) >= 0)     # overflow unwrapped
    assert 0 < src.skipped["invalid_events"] < 6 * 500 * 0.2
    assert registry.format_module(path).__name__.endswith("aedat3")


def test_imu_triggers_frames_and_skipped_types(tmp_path):
    ts = [100, 200, 300]
    pol = N.aedat3_packet(1, N.polarity_events([1, 2, 3], [4, 5, 6], [1, -1, 1], ts), 8)
    imu = N.aedat3_packet(3, N.imu6_events([150, 250], [(0, -1, 0), (0.5, 0, 0)],
                                           [(0, 0, 90), (-180, 0, 0)], [30, 31]), 36)
    special = N.aedat3_packet(0, N.special_events([210, 220, 230], [2, 3, 5]), 8)
    frame = N.aedat3_packet(2, N.frame_event(260), 36 + 8, ts_offset=12)
    point = N.aedat3_packet(9, b"\x01\x00\x00\x00" + bytes(8) + (270).to_bytes(4, "little"), 16,
                            ts_offset=12)
    path = write(tmp_path, "s.aedat", N.aedat3_header("DAVIS346B") + pol + imu + special + frame + point)
    seq = registry.open_sequence(path)
    assert (seq.events.width, seq.events.height) == (346, 260)
    assert seq.events.read().t.tolist() == ts
    assert seq.imu.t_us.tolist() == [150, 250]
    assert np.allclose(seq.imu.accel_m_s2, [[0, -9.80665, 0], [0.5 * 9.80665, 0, 0]], atol=1e-6)
    assert np.allclose(seq.imu.gyro_rad_s, [[0, 0, np.pi / 2], [-np.pi, 0, 0]], atol=1e-6)
    assert seq.extra["triggers"]["t_us"].tolist() == [210, 220]        # rising, falling edge
    assert seq.extra["frames_t_us"].tolist() == [260]                  # start of exposure
    assert seq.events.skipped["point2d"] == 1 and seq.events.skipped["special"] == 3
    # no calibration: the nominal pinhole of the #Source chip (18.5 um, 4.5 mm lens)
    assert seq.camera.fx == seq.camera.fy == pytest.approx(4500.0 / 18.5)
    assert (seq.camera.cx, seq.camera.cy) == (172.5, 129.5)
    assert seq.extra["camera_source"].startswith("nominal DAVIS346B camera")


def test_timestamp_reset_is_repaired_and_counted(tmp_path):
    a = N.aedat3_packet(1, N.polarity_events([1, 2], [1, 2], [1, 1], [5_000_000, 5_000_010]), 8)
    b = N.aedat3_packet(1, N.polarity_events([3, 4], [3, 4], [1, 1], [0, 20]), 8)
    src = registry.open_events(write(tmp_path, "r.aedat", N.aedat3_header() + a + b))
    assert src.read().t.tolist() == [5_000_000, 5_000_010, 5_000_010, 5_000_030]
    assert src.repairs["timestamp_resets"] == 1


@pytest.mark.parametrize("mutate, message", [
    (lambda d, h: d[:-5], r"byte \d+: impossible packet header: .*run past the end"),
    (lambda d, h: d[:h + 10], r"byte \d+: file ends inside a packet header"),
    (lambda d, h: d[:h + 4] + (12).to_bytes(4, "little") + d[h + 8:], r"eventSize 12 \(type 1 events are 8 bytes\)"),
    (lambda d, h: d[:h + 20] + (99).to_bytes(4, "little") + d[h + 24:], r"eventNumber 99"),
    (lambda d, h: d[:h + 8] + (6).to_bytes(4, "little") + d[h + 12:], r"eventTSOffset 6"),
])
def test_bad_packets_are_one_clear_error(tmp_path, mutate, message):
    data = N.aedat3_header() + N.aedat3_packet(1, N.polarity_events([1, 2], [1, 2], [1, 1], [1, 2]), 8)
    h = len(N.aedat3_header())
    path = write(tmp_path, "b.aedat", mutate(data, h))
    with pytest.raises(EventFileError, match=message) as e:
        registry.read_events(path)
    assert "b.aedat" in str(e.value)


def test_header_errors_and_unknown_source(tmp_path):
    with pytest.raises(EventFileError, match="without the '#!END-HEADER'"):
        registry.open_events(write(tmp_path, "h.aedat", b"#!AER-DAT3.1\r\n#Format: RAW\r\n\x01\x00"))
    unknown = write(tmp_path, "u.aedat", N.aedat3_header("MyCam") +
                    N.aedat3_packet(1, N.polarity_events([1], [1], [1], [1]), 8))
    with pytest.raises(EventFileError, match=r"unknown chip 'MyCam': pass the sensor size with --sensor"):
        registry.open_events(unknown)
    assert len(registry.read_events(unknown, width=64, height=64)) == 1
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "info", str(unknown)],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1
    wide = write(tmp_path, "w.aedat", N.aedat3_header() +
                 N.aedat3_packet(1, N.polarity_events([300], [1], [1], [1]), 8))
    with pytest.raises(EventFileError, match=r"byte \d+.*outside the 240x180"):
        registry.read_events(wide)
