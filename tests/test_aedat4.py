"""AEDAT 4 reader: real DAVIS346 / DVXplorer files, and damaged or hand-assembled copies of them."""

from __future__ import annotations

import math
import struct

import aedat
import numpy as np
import pytest

from pcaflow.datasets import registry

from pcaflow.datasets.formats import aedat4
from pcaflow.datasets.events import EventArray
from pcaflow.errors import EventFileError

pytestmark = pytest.mark.realdata

MAGIC = b"#!AER-DAT4.0\r\n"


# -- helpers: take a real file apart into header + packets, and put pieces back together --------

def _fdp_field(header: bytes) -> int | None:
    """Byte offset (in the IOHeader flatbuffer) of ``file_data_position``, None if defaulted."""
    root = struct.unpack_from("<I", header, 0)[0]
    vtable = root - struct.unpack_from("<i", header, root)[0]
    vsize = struct.unpack_from("<H", header, vtable)[0]
    if vsize < 8:
        return None
    off = struct.unpack_from("<H", header, vtable + 6)[0]
    return root + off if off else None


def split_file(path):
    """(IOHeader flatbuffer bytes, [(stream id, raw packet bytes incl. its 8-byte header)])."""
    data = path.read_bytes()
    hlen = struct.unpack_from("<I", data, len(MAGIC))[0]
    header = data[len(MAGIC) + 4:len(MAGIC) + 4 + hlen]
    field = _fdp_field(header)
    end = struct.unpack_from("<q", header, field)[0] if field is not None else len(data)
    pos, packets = len(MAGIC) + 4 + hlen, []
    while pos < end:
        sid, size = struct.unpack_from("<iI", data, pos)
        packets.append((sid, data[pos:pos + 8 + size]))
        pos += 8 + size
    return header, packets


def build_file(path, header: bytes, packets, *, replace: tuple[bytes, bytes] | None = None):
    """Write an AEDAT 4 file of ``packets`` with no file-data table (position -1: read to EOF)."""
    header = bytearray(header)
    field = _fdp_field(bytes(header))
    if field is not None:
        header[field:field + 8] = struct.pack("<q", -1)
    if replace is not None:
        old, new = replace
        assert len(old) == len(new) and old in header
        header = bytearray(bytes(header).replace(old, new))
    path.write_bytes(MAGIC + struct.pack("<I", len(header)) + bytes(header)
                     + b"".join(raw for _, raw in packets))
    return path


def decoder_events(path):
    """All events of the first events stream, straight from the aedat package (reference)."""
    dec = aedat.Decoder(str(path))
    sid = min(i for i, s in dec.id_to_stream().items() if s["type"] == "events")
    parts = [p["events"] for p in dec if "events" in p and p["stream_id"] == sid]
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def davis(shared_data):
    return shared_data / "aedat4" / "davis346.aedat4"


@pytest.fixture(scope="module")
def dvx(shared_data):
    return shared_data / "aedat4" / "dvxplorer.aedat4"


# -- real files ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name, size, count", [("davis346", (346, 260), 117_667),
                                                ("dvxplorer", (320, 240), 111_954)])
def test_real_file_size_count_and_values(shared_data, name, size, count):
    path = shared_data / "aedat4" / f"{name}.aedat4"
    src = registry.open_events(path)
    assert isinstance(src, aedat4.Aedat4Source)
    ev = src.read()
    assert (ev.width, ev.height) == size
    assert len(ev) == count
    ref = decoder_events(path)
    assert np.array_equal(ev.t, ref["t"].astype(np.int64))
    assert np.array_equal(ev.x, ref["x"]) and np.array_equal(ev.y, ref["y"])
    assert np.array_equal(ev.p, np.where(ref["on"], 1, -1))
    assert set(np.unique(ev.p)) == {-1, 1}
    # the recording's own time base (DV writes Unix microseconds): not shifted to zero
    assert ev.t[0] > 1_500_000_000 * 10**6
    assert src.skipped.get("imus", 0) > 0


def test_chunking_does_not_change_the_stream(davis):
    src = aedat4.open_events(davis)
    whole = src.read()
    parts = list(src.chunks(max_events=7_777))
    assert all(len(c) == 7_777 for c in parts[:-1])
    assert EventArray.concatenate(parts).equals(whole)


def test_imu_units_converted_to_si(davis, dvx):
    for path, n in ((davis, 130), (dvx, 475)):
        seq = aedat4.open_sequence(path)
        imu = seq.imu
        assert len(imu) == n
        raw = np.concatenate([p["imus"] for p in aedat.Decoder(str(path)) if "imus" in p])
        gyro_deg_s = np.stack([raw[f"gyroscope_{a}"] for a in "xyz"], 1).astype(np.float64)
        accel_g = np.stack([raw[f"accelerometer_{a}"] for a in "xyz"], 1).astype(np.float64)
        assert np.array_equal(imu.t_us, raw["t"].astype(np.int64))
        np.testing.assert_allclose(imu.gyro_rad_s, np.deg2rad(gyro_deg_s), rtol=1e-15)
        np.testing.assert_allclose(imu.accel_m_s2, accel_g * 9.80665, rtol=1e-15)
        # a camera held still-ish: specific force about one g, rotation well below 1 rad/s
        g = np.linalg.norm(imu.accel_m_s2, axis=1).mean()
        assert 0.9 * 9.80665 < g < 1.15 * 9.80665
        assert np.abs(imu.gyro_rad_s).max() < math.radians(20)
        assert np.all(np.diff(imu.t_us) >= 0)


def test_sequence_extras(davis, dvx):
    seq = aedat4.open_sequence(davis)
    assert len(seq.extra["triggers"]) == 15
    assert set(np.unique(seq.extra["triggers"]["source"])) <= {6, 7, 8, 9}
    assert len(seq.extra["frames_t_us"]) == 3
    assert seq.groundtruth is None
    assert len(aedat4.open_sequence(dvx).extra["triggers"]) == 0


def test_camera_is_the_nominal_one_of_the_named_chip_or_a_calib_beside(davis, dvx, tmp_path):
    """DV names the camera of each stream (``DAVIS346_00000104``, ``DVXplorer_DXB00010``): a
    DAVIS346 gets the nominal pinhole of its 18.5 um pixels behind the default 4.5 mm lens
    (f = 4500 / 18.5 px, centre of the array), as an AEDAT 2.0 DAVIS recording does; a chip of
    unknown pitch gets none, and says so; a calib.txt beside the file wins."""
    seq = aedat4.open_sequence(davis)
    assert seq.events.source_name == "DAVIS346_00000104"
    cam = seq.camera
    assert (cam.width, cam.height) == (346, 260) and cam.distortion == "none"
    assert cam.fx == cam.fy == pytest.approx(4500.0 / 18.5)
    assert (cam.cx, cam.cy) == (172.5, 129.5)
    assert seq.extra["camera_source"].startswith("nominal DAVIS346 camera: default 4.5 mm lens")
    other = aedat4.open_sequence(dvx)
    assert other.events.source_name == "DVXplorer_DXB00010" and other.camera is None
    assert other.extra["camera_source"] == "none (no pixel pitch known for chip DVXplorer)"
    (tmp_path / "rec.aedat4").symlink_to(davis)
    (tmp_path / "calib.txt").write_text("300 301 170 130 -0.1 0.01 0 0 0\n")
    beside = aedat4.open_sequence(tmp_path / "rec.aedat4")
    assert (beside.camera.fx, beside.camera.fy, beside.camera.distortion) == (300, 301, "radtan")
    assert beside.extra["camera_source"] == str(tmp_path / "calib.txt")


# -- damaged files ------------------------------------------------------------------------------

@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_truncated_file_names_file_and_packet(davis, tmp_path, fraction):
    data = davis.read_bytes()
    bad = tmp_path / "cut.aedat4"
    bad.write_bytes(data[:int(len(data) * fraction)])
    src = aedat4.open_events(bad)
    with pytest.raises(EventFileError) as info:
        src.read()
    assert str(bad) in str(info.value)
    assert "packet #" in info.value.position and "truncated or corrupt" in str(info.value)


def test_truncated_inside_the_file_data_table(davis, tmp_path):
    """Every packet is whole, but the trailing table is cut: still reported as truncated."""
    _, fdp = aedat4.read_ioheader(str(davis))
    assert 0 < fdp < davis.stat().st_size
    bad = tmp_path / "cut_table.aedat4"
    bad.write_bytes(davis.read_bytes()[:fdp + 100])
    with pytest.raises(EventFileError, match="file-data table is truncated") as info:
        aedat4.open_events(bad).read()
    assert info.value.position == f"byte {fdp}"


def test_truncated_at_a_packet_boundary_is_detected(davis, tmp_path):
    """The header says where the file-data table starts: a file cut between packets is short."""
    header, packets = split_file(davis)
    bad = tmp_path / "boundary.aedat4"
    bad.write_bytes(davis.read_bytes()[:len(MAGIC) + 4 + len(header)
                                       + sum(len(r) for _, r in packets[:10])])
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(bad).read()
    assert info.value.position.startswith("packet #10")


def test_truncated_header(davis, tmp_path):
    bad = tmp_path / "head.aedat4"
    bad.write_bytes(davis.read_bytes()[:200])
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(bad)
    assert str(bad) in str(info.value) and info.value.position == "byte 14 (IOHeader)"


def test_corrupt_compressed_packet(davis, tmp_path):
    header, packets = split_file(davis)
    sid, raw = packets[5]
    broken = raw[:8] + bytes(b ^ 0x5A for b in raw[8:])
    bad = build_file(tmp_path / "corrupt.aedat4", header, packets[:5] + [(sid, broken)]
                     + packets[6:])
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(bad).read()
    assert info.value.position.startswith("packet #5")


def test_garbage_bytes(tmp_path):
    rng = np.random.default_rng(7)
    bad = tmp_path / "garbage.aedat4"
    bad.write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(bad)
    assert str(bad) in str(info.value) and info.value.position == "byte 0"
    # right magic, garbage after it
    bad2 = tmp_path / "garbage2.aedat4"
    bad2.write_bytes(MAGIC + rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(bad2)
    assert str(bad2) in str(info.value)


def test_other_aedat_version_is_refused_clearly(tmp_path):
    bad = tmp_path / "old.aedat4"
    bad.write_bytes(b"#!AER-DAT2.0\r\n" + bytes(100))
    with pytest.raises(EventFileError, match="version 2.0 is not supported"):
        aedat4.open_events(bad)


def test_empty_file(tmp_path):
    bad = tmp_path / "empty.aedat4"
    bad.write_bytes(b"")
    with pytest.raises(EventFileError, match="empty"):
        aedat4.open_events(bad)


def test_header_only_and_no_event_packets_give_zero_events(davis, tmp_path):
    header, packets = split_file(davis)
    only_header = build_file(tmp_path / "header_only.aedat4", header, [])
    src = aedat4.open_events(only_header)
    assert (src.width, src.height) == (346, 260)
    assert len(src.read()) == 0
    seq = aedat4.open_sequence(only_header)
    assert seq.imu is None and len(seq.extra["triggers"]) == 0
    events_id = aedat4.open_events(davis).stream_id
    no_events = [(s, r) for s, r in packets if s != events_id]
    path = build_file(tmp_path / "no_events.aedat4", header, no_events)
    src = aedat4.open_events(path)
    assert len(src.read()) == 0
    assert src.skipped["imus"] == 13
    assert len(aedat4.open_sequence(path).imu) == 130


def test_timestamps_backwards_raise_and_sort_repairs(davis, tmp_path):
    header, packets = split_file(davis)
    events_id = aedat4.open_events(davis).stream_id
    ev_idx = [i for i, (s, _) in enumerate(packets) if s == events_id]
    a, b = ev_idx[2], ev_idx[4]
    swapped = list(packets)
    swapped[a], swapped[b] = packets[b], packets[a]
    path = build_file(tmp_path / "swapped.aedat4", header, swapped)
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(path).read()
    assert "earlier than the previous" in str(info.value)
    # packet b now sits at a; the next events packet is the first to go back in time
    assert info.value.position.startswith(f"packet #{ev_idx[3]} (byte ")
    assert "event #0 of that packet" in info.value.position
    src = aedat4.open_events(path, sort=True)
    ev = src.read()
    ref = aedat4.open_events(davis).read()
    assert np.array_equal(ev.t, ref.t)
    assert len(ev) == len(ref)
    assert src.repairs["sorted_out_of_order"] > 0


def test_off_sensor_events(davis, tmp_path):
    ref = aedat4.open_events(davis).read()
    with pytest.raises(EventFileError) as info:
        aedat4.open_events(davis, width=200).read()
    assert "outside the 200x260 sensor" in str(info.value) and "packet #" in info.value.position
    src = aedat4.open_events(davis, width=200, drop_off_sensor=True)
    kept = src.read()
    assert len(kept) == int(np.count_nonzero(ref.x < 200))
    assert src.repairs["dropped_off_sensor"] == int(np.count_nonzero(ref.x >= 200))
    # a file whose own description states a smaller sensor than its events use
    header, packets = split_file(davis)
    old = b'<attr key="sizeX" type="int">346</attr>'
    path = build_file(tmp_path / "small.aedat4", header, packets,
                      replace=(old, old.replace(b"346", b"300")))
    src = aedat4.open_events(path)
    assert src.width == 300
    with pytest.raises(EventFileError, match="outside the 300x260 sensor"):
        src.read()


def test_stream_choice(davis):
    src = aedat4.open_events(davis)
    imu_id = next(i for i, s in src.streams.items() if s["type"] == "imus")
    with pytest.raises(EventFileError, match="not an events stream"):
        aedat4.open_events(davis, stream_id=imu_id)
    assert aedat4.open_events(davis, stream_id=src.stream_id).count() == 117_667


def test_decoder_panic_is_translated(davis, monkeypatch):
    """A Rust panic (pyo3 PanicException derives from BaseException) becomes EventFileError."""
    class PanicException(BaseException):
        pass

    class Panicking:
        def __init__(self, path):
            raise PanicException("index out of bounds")

    monkeypatch.setattr(aedat4.aedat, "Decoder", Panicking)
    with pytest.raises(EventFileError, match="PanicException: index out of bounds") as info:
        aedat4.open_events(davis)
    assert info.value.position == "byte 14 (IOHeader)"
    assert isinstance(info.value.__cause__, PanicException)
