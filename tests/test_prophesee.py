"""Prophesee .dat / .raw (EVT 2.0, EVT 3.0) readers: real files, references, bad input, fuzz."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import naive_prophesee as N
from pcaflow.datasets import registry
from pcaflow.datasets.events import ArraySource, EventArray
from pcaflow.datasets.formats.prophesee import (PropheseeDatSource, PropheseeRawSource, open_events,
                                        open_sequence, read_header)
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import ConfigError, EventFileError

EVT3_SIZE, EVT2_SIZE, NCARS_SIZE = (1280, 720), (640, 480), (120, 100)


# -- helpers ----------------------------------------------------------------------------------
def write(tmp_path, name: str, content: bytes):
    path = tmp_path / name
    path.write_bytes(content)
    return path


def source_for(path, encoding, **kw):
    cls = PropheseeDatSource if encoding == "dat" else PropheseeRawSource
    return cls(path, **kw)


def kernel_decode(src):
    """(t, x, y, p, off) arrays of the unchecked decoded stream, and the error (if any)."""
    parts, error = [], None
    try:
        for ev, off in src.decode_chunks():
            parts.append((ev.t, ev.x, ev.y, ev.p, off))
    except EventFileError as e:
        error = e
    cols = [np.concatenate([q[k] for q in parts]) if parts else np.empty(0, np.int64)
            for k in range(5)]
    return cols, error


def assert_matches_naive(src, data: bytes, encoding: str):
    """Kernel decode of ``src`` equals the pure-Python reference on the same bytes."""
    (t, x, y, p, off), error = kernel_decode(src)
    ref = N.DECODERS[encoding](data)
    assert t.tolist() == ref.t and x.tolist() == ref.x and y.tolist() == ref.y
    assert p.tolist() == ref.p
    assert (off - src.data_offset).tolist() == ref.off
    assert src.skipped == ref.skipped
    if ref.error is None:
        assert error is None
    else:
        assert error is not None and error.position == f"byte {src.data_offset + ref.error[0]}"
    return t, x, y, p


def header_for(encoding, size=(2048, 2048)):
    return N.dat_header(*size) if encoding == "dat" else N.raw_header(encoding, *size)


def encode(encoding, t, x, y, p, rng, extra_rate=0.0):
    if encoding == "dat":
        return N.encode_dat(t, x, y, p), {}
    if encoding == "evt2":
        return N.encode_evt2(t, x, y, p, rng, extra_rate)
    return N.encode_evt3(t, x, y, p, rng, extra_rate=extra_rate)


#: Gaps below half of each format's time range, so every wrap is detectable.
MAX_GAP = {"evt2": 2**32, "evt3": 2**22, "dat": 2**30}
RANGE = {"evt2": 2**34, "evt3": 2**24, "dat": 2**32}


# -- real recordings ----------------------------------------------------------------------------
def evt3_time_low_steps_back(path) -> np.ndarray:
    """Per word of the file's data: how many EVT_TIME_LOW words so far stepped back in value."""
    header = read_header(path)
    words = np.frombuffer(path.read_bytes()[header.data_offset:], "<u2")
    is_low = (words >> 12) == 0x6
    lows = (words[is_low] & 0xFFF).astype(np.int64)
    back = np.zeros(len(words), np.int64)
    back[np.flatnonzero(is_low)[1:]] = np.diff(lows) < 0
    return np.cumsum(back)


def test_evt3_sample_matches_reference_decode(shared_data):
    path = shared_data / "prophesee" / "evt3_sample.raw"
    ref = np.load(shared_data / "prophesee" / "evt3_sample.npy")
    src = open_events(path, width=1280, height=720)
    chunks = list(src.decode_chunks())
    ev = src.read()
    off = np.concatenate([o for _, o in chunks])
    assert len(ev) == len(ref) == 219_596
    assert np.array_equal(ev.x, ref["x"]) and np.array_equal(ev.y, ref["y"])
    assert np.array_equal(ev.p, np.where(ref["p"] == 1, 1, -1).astype(np.int8))
    # The reference decoder adds 4096 us whenever an EVT_TIME_LOW value is smaller than the
    # previous one, on top of the EVT_TIME_HIGH words (which already carry every wrap of the
    # low 12 bits). Its times equal ours plus exactly that, event for event:
    steps_back = evt3_time_low_steps_back(path)[(off - src.data_offset) // 2]
    assert steps_back[-1] == 11
    assert np.array_equal(ref["t"], ev.t + 4096 * steps_back)
    # ... and ours is what the TIME_HIGH words allow: three values 0xb2d..0xb2f, < 3 * 4096 us.
    assert ev.t[0] == 0xB2D000 and ev.t[-1] < 0xB30000
    assert np.all(np.diff(ev.t) >= 0)
    assert src.metadata()["encoding"] == "EVT 3.0"


def test_evt2_sample_count_and_time(shared_data):
    src = open_events(shared_data / "prophesee" / "evt2_sample.raw", width=640, height=480)
    ev = src.read()
    assert len(ev) == 539_481
    assert np.all(np.diff(ev.t) >= 0)
    assert 0 < ev.duration_us < 100_000          # "over 0.05 s"
    assert ev.x.max() < 640 and ev.y.max() < 480
    assert src.skipped == {"ext_trigger": 0, "others": 0, "continued": 0, "before_time_high": 0}
    assert set(np.unique(ev.p)) == {-1, 1}
    assert src.metadata()["header"]["evt"] == "2.0"


def test_ncars_dat_header_and_events(shared_data, tmp_path):
    path = shared_data / "prophesee" / "ncars_sample.dat"
    header = read_header(path)
    assert header.fields["Version"] == "2"
    assert header.fields["Data file containing"].startswith("N9Chronocam7Event2dE")
    with pytest.raises(EventFileError, match="sensor size"):
        open_events(path)                   # N-CARS crops carry no geometry
    src = open_events(path, width=120, height=100)
    ev = src.read()
    meta = src.metadata()
    assert meta["event_type"] == "Event2d" and meta["event_size"] == 8
    assert len(ev) == meta["data_bytes"] // 8 == 2009
    assert np.all(np.diff(ev.t) >= 0)
    assert ev.t[0] >= 0 and ev.duration_us <= 100_000   # N-CARS samples last 100 ms
    assert ev.x.max() < 120 and ev.y.max() < 100
    assert set(np.unique(ev.p)) == {-1, 1}
    # the flow writer's bound: one event per 8-byte record, a cut last record counted whole
    assert src.count_bound() == 2009
    cut = tmp_path / "cut.dat"
    cut.write_bytes(path.read_bytes()[:-3])
    assert open_events(cut, width=120, height=100).count_bound() == 2009
    assert open_events(path, width=120, height=100, drop_off_sensor=True).count_bound() >= 2009
    assert open_events(shared_data / "prophesee" / "evt3_sample.raw").count_bound() is None


@pytest.mark.parametrize("name,encoding,size", [("evt3_sample.raw", "evt3", EVT3_SIZE),
                                                ("evt2_sample.raw", "evt2", EVT2_SIZE),
                                                ("ncars_sample.dat", "dat", NCARS_SIZE)])
def test_real_files_kernel_matches_reference(shared_data, name, encoding, size):
    path = shared_data / "prophesee" / name
    src = source_for(path, encoding, width=size[0], height=size[1])
    data = path.read_bytes()[src.data_offset:]
    t, *_ = assert_matches_naive(src, data, encoding)
    assert len(t) > 2000


@pytest.mark.parametrize("name,size", [("evt3_sample.raw", EVT3_SIZE),
                                       ("evt2_sample.raw", EVT2_SIZE)])
def test_real_files_block_size_independent(shared_data, name, size):
    path = shared_data / "prophesee" / name
    whole = PropheseeRawSource(path, width=size[0], height=size[1], block_bytes=1 << 30).read()
    for block, chunk in [(1_000_003, 1_000_000), (65_537, 4_099), (4_099, 65_536)]:
        ev = PropheseeRawSource(path, width=size[0], height=size[1], block_bytes=block,
                                chunk_events=chunk).read()
        assert ev.equals(whole), (block, chunk)


@pytest.mark.parametrize("name,encoding,size", [("evt3_sample.raw", "evt3", EVT3_SIZE),
                                                ("evt2_sample.raw", "evt2", EVT2_SIZE),
                                                ("ncars_sample.dat", "dat", NCARS_SIZE)])
def test_real_slices_tiny_odd_blocks(shared_data, tmp_path, name, encoding, size):
    path = shared_data / "prophesee" / name
    header = read_header(path)
    raw = path.read_bytes()
    data_offset = header.data_offset + (2 if encoding == "dat" else 0)
    piece = write(tmp_path, name, raw[:data_offset + 6000])     # a few thousand words
    whole = kernel_decode(source_for(piece, encoding, width=size[0], height=size[1]))[0]
    assert len(whole[0]) > 300
    for block in (1, 3, 5, 7, 13):
        got = kernel_decode(source_for(piece, encoding, width=size[0], height=size[1],
                                       block_bytes=block, chunk_events=48))[0]
        assert all(np.array_equal(a, b) for a, b in zip(got, whole)), block


# -- synthetic streams: encoder -> decoder round trips ------------------------------------------
@pytest.mark.parametrize("encoding", ["evt2", "evt3", "dat"])
@pytest.mark.parametrize("seed", [1, 2])
def test_round_trip_with_wraps_and_extra_words(tmp_path, encoding, seed):
    rng = np.random.default_rng(seed)
    t0 = int(rng.integers(0, RANGE[encoding] // 2))
    t, x, y, p = N.random_events(rng, 3000, 1280, 720, MAX_GAP[encoding], t0=t0)
    assert t[-1] > RANGE[encoding]            # the time counter wraps at least once
    data, extra = encode(encoding, t, x, y, p, rng, extra_rate=0.05)
    path = write(tmp_path, f"s.{'dat' if encoding == 'dat' else 'raw'}",
                 header_for(encoding, (1280, 720)) + data)
    src = open_events(path)
    ev = src.read()
    assert (ev.width, ev.height) == (1280, 720)
    assert np.array_equal(ev.t, t) and np.array_equal(ev.x, x) and np.array_equal(ev.y, y)
    assert np.array_equal(ev.p, p)
    for name, k in extra.items():
        assert src.skipped[name] == k
    if encoding != "dat":
        assert sum(extra.values()) > 0
    assert_matches_naive(source_for(path, encoding), data, encoding)


def test_evt3_encoder_uses_vectors_and_tiny_blocks_agree(tmp_path):
    rng = np.random.default_rng(7)
    t, x, y, p = N.random_events(rng, 1500, 640, 480, MAX_GAP["evt3"], t0=2**24 - 10**6)
    data, _ = N.encode_evt3(t, x, y, p, rng)
    kinds = np.frombuffer(data, "<u2") >> 12
    assert (kinds == 0x4).sum() > 10 and (kinds == 0x5).sum() > 10 and (kinds == 0x2).sum() > 10
    path = write(tmp_path, "v.raw", N.raw_header("evt3", 640, 480) + data)
    whole = kernel_decode(PropheseeRawSource(path))[0]
    assert np.array_equal(whole[0], t) and np.array_equal(whole[1], x)
    for block in (1, 2, 3, 7, 4097):
        src = PropheseeRawSource(path, block_bytes=block, chunk_events=48)
        assert max(len(ev) for ev, _ in src.decode_chunks()) <= 48    # bounded output
        got = kernel_decode(src)[0]
        assert all(np.array_equal(a, b) for a, b in zip(got, whole)), block


@pytest.mark.parametrize("chunk_events", [1, 37, 100_000])
def test_write_evt3_round_trip_with_wraps(tmp_path, chunk_events):
    """write_evt3 -> our reader and the plain decoder: the same events, whatever the chunks
    the writer encodes, with the 24-bit time wrapping twice and gaps up to the largest."""
    from pcaflow.datasets.formats.prophesee import EVT3_MAX_GAP_US, write_evt3
    rng = np.random.default_rng(3)
    t, x, y, p = N.random_events(rng, 4000, 1280, 720, MAX_GAP["evt3"], t0=2**24 - 10**6)
    t[2000:] += EVT3_MAX_GAP_US - (t[2000] - t[1999])      # the largest step it encodes
    assert t[-1] > 2 * RANGE["evt3"] and np.all(np.diff(t) >= 0)
    ev = EventArray(t, x.astype(np.uint16), y.astype(np.uint16), p.astype(np.int8), 1280, 720)
    path = tmp_path / "w.raw"
    assert write_evt3(path, ArraySource(ev, path="<test>"), chunk_events=chunk_events) == 4000
    got = open_events(path).read()
    assert (got.width, got.height) == (1280, 720)
    assert all(np.array_equal(a, b) for a, b in zip((got.t, got.x, got.y, got.p), (t, x, y, p)))
    data = path.read_bytes()
    body = data[data.index(b"% end\n") + 6:]
    ref = N.decode_evt3(body)
    assert ref.error is None and np.array_equal(ref.t, t) and np.array_equal(ref.x, x)
    kinds = np.frombuffer(body, "<u2") >> 12
    assert (kinds == 0x2).sum() == 4000 and set(np.unique(kinds)) == {0x0, 0x2, 0x6, 0x8}


def test_write_evt3_refuses_what_it_cannot_encode(tmp_path):
    from pcaflow.datasets.formats.prophesee import EVT3_MAX_GAP_US, write_evt3
    one = np.zeros(3, np.uint16)
    ev = EventArray(np.array([5, 10, 10 + EVT3_MAX_GAP_US + 1]), one, one,
                    np.ones(3, np.int8), 64, 64)
    with pytest.raises(ConfigError, match=r"event 2: 8384513 us after"):
        write_evt3(tmp_path / "gap.raw", ev)
    with pytest.raises(ConfigError, match="11-bit coordinates"):
        write_evt3(tmp_path / "big.raw", EventArray(ev.t[:1], one[:1], one[:1], ev.p[:1], 4096, 64))
    assert not list(tmp_path.iterdir())       # nothing written, no temporary left


def test_evt3_vector_expansion_order(tmp_path):
    words = [0x8000 | 0x001, 0x6000 | 0x005, 0x0000 | 10,       # t = 4096 + 5, y = 10
             0x3000 | (1 << 11) | 100,                          # base x 100, polarity ON
             0x4000 | 0b100000000101,                           # x 100, 102, 111
             0x5000 | 0b10000001,                               # x 112, 119
             0x2000 | 7]                                        # single OFF event at x 7
    path = write(tmp_path, "o.raw", N.raw_header("evt3", 640, 480)
                 + b"".join(w.to_bytes(2, "little") for w in words))
    ev = open_events(path).read()
    assert ev.x.tolist() == [100, 102, 111, 112, 119, 7]
    assert ev.p.tolist() == [1, 1, 1, 1, 1, -1]
    assert set(ev.t.tolist()) == {4101} and set(ev.y.tolist()) == {10}


@pytest.mark.parametrize("encoding,words,expected_t", [
    # EVT 3.0: TIME_HIGH 0xfff -> 0x000 is a wrap of the 24-bit time (+2**24 us).
    ("evt3", [0x8FFF, 0x6FFE, 0x0001, 0x2001, 0x8000, 0x6003, 0x2002], [2**24 - 2, 2**24 + 3]),
    # EVT 2.0: TIME_HIGH 2**28-1 -> 0 is a wrap of the 34-bit time.
    ("evt2", [0x8FFFFFFF, (5 << 22) | (1 << 11) | 1, 0x80000000, (7 << 22) | (2 << 11) | 1],
     [2**34 - 64 + 5, 2**34 + 7]),
])
def test_time_high_wrap(tmp_path, encoding, words, expected_t):
    size = 2 if encoding == "evt3" else 4
    path = write(tmp_path, "w.raw", N.raw_header(encoding, 640, 480)
                 + b"".join(w.to_bytes(size, "little") for w in words))
    assert open_events(path).read().t.tolist() == expected_t


def test_dat_timestamp_wrap(tmp_path):
    t = [2**32 - 3, 2**32 + 4, 2**32 + 2**31 + 10, 2**33 + 1]
    path = write(tmp_path, "w.dat", N.dat_header(64, 64)
                 + N.encode_dat(t, [1, 2, 3, 4], [4, 5, 6, 7], [1, -1, 1, 1]))
    assert open_events(path).read().t.tolist() == t


def test_dat_version_1_has_no_type_bytes(tmp_path):
    path = write(tmp_path, "v1.dat", N.dat_header(64, 64, version=1)
                 + N.encode_dat([5, 9], [1, 2], [3, 4], [1, -1]))
    src = open_events(path)
    assert src.read().t.tolist() == [5, 9] and src.metadata()["dat_version"] == 1


def test_position_of_names_the_word(tmp_path):
    rng = np.random.default_rng(3)
    t, x, y, p = N.random_events(rng, 400, 640, 480, 1000)
    data, _ = N.encode_evt3(t, x, y, p, rng)
    path = write(tmp_path, "p.raw", N.raw_header("evt3", 640, 480) + data)
    src = PropheseeRawSource(path, chunk_events=64)
    ref = N.decode_evt3(data)
    first = 0
    for ev, off in src.decode_chunks():
        for i in range(first, first + len(ev), 17):
            assert src.position_of(i) == f"byte {src.data_offset + ref.off[i]}"
        first += len(ev)
    assert re.fullmatch(r"event #0, bytes \d+-\d+", src.position_of(0))


# -- bad input ------------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding,cut", [("evt2", 1), ("evt2", 3), ("evt3", 1), ("dat", 5)])
def test_truncated_final_word(tmp_path, encoding, cut):
    t, x, y, p = N.random_events(np.random.default_rng(0), 50, 64, 64, 100)
    data, _ = encode(encoding, t, x, y, p, np.random.default_rng(0))
    head = header_for(encoding, (64, 64))
    path = write(tmp_path, "t.dat" if encoding == "dat" else "t.raw", head + data[:-cut])
    src = open_events(path)
    with pytest.raises(EventFileError, match="trailing byte") as e:
        src.read()
    size = {"evt2": 4, "evt3": 2, "dat": 8}[encoding]
    assert e.value.position == f"byte {len(head) + (len(data) - cut) // size * size}"
    assert str(path) in str(e.value)


def test_dat_truncated_before_type_bytes(tmp_path):
    path = write(tmp_path, "t.dat", N.dat_header(64, 64)[:-1])
    with pytest.raises(EventFileError, match="type and size") as e:
        open_events(path)
    assert e.value.position.startswith("byte ")


@pytest.mark.parametrize("encoding,bad", [("evt3", 0x9123), ("evt3", 0x1000), ("evt2", 0x30000000),
                                          ("evt2", 0xB0000000)])
def test_reserved_word_type_is_an_error(tmp_path, encoding, bad):
    size = 2 if encoding == "evt3" else 4
    good = [0x8001, 0x0005, 0x2003] if encoding == "evt3" else [0x80000001, (1 << 11) | 2]
    data = b"".join(w.to_bytes(size, "little") for w in good + [bad] + good)
    head = N.raw_header(encoding, 64, 64)
    path = write(tmp_path, "g.raw", head + data)
    src = open_events(path)
    got = []
    with pytest.raises(EventFileError, match="reserved type") as e:
        for chunk in src.chunks(max_events=1):
            got.append(chunk)
    assert e.value.position == f"byte {len(head) + len(good) * size}"
    assert sum(len(c) for c in got) == 1          # the event before the bad word was handed out


def test_dat_garbage_polarity(tmp_path):
    rec = (10).to_bytes(4, "little") + ((3 << 28) | 5).to_bytes(4, "little")
    head = N.dat_header(64, 64)
    path = write(tmp_path, "g.dat", head + N.encode_dat([1], [2], [3], [1]) + rec)
    with pytest.raises(EventFileError, match="polarity 3") as e:
        open_events(path).read()
    assert e.value.position == f"byte {len(head) + 8}"


def test_garbage_bytes_read_as_wrong_encoding(tmp_path):
    rng = np.random.default_rng(5)
    path = write(tmp_path, "x.raw", N.raw_header("evt3", 1280, 720)
                 + rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(EventFileError):
        open_events(path).read()


@pytest.mark.parametrize("encoding", ["evt2", "evt3"])
def test_events_before_first_time_high_are_dropped_and_counted(tmp_path, encoding):
    if encoding == "evt3":
        words = [0x0003, 0x2001, 0x3005, 0x4007, 0x8002, 0x6001, 0x2009]   # 4 events before
        size = 2
    else:
        words = [(1 << 11) | 3, (2 << 11) | 3, 0x80000002, (1 << 28) | (9 << 11) | 3]
        size = 4
    path = write(tmp_path, "b.raw", N.raw_header(encoding, 64, 64)
                 + b"".join(w.to_bytes(size, "little") for w in words))
    src = open_events(path)
    ev = src.read()
    assert ev.x.tolist() == [9]
    assert src.skipped["before_time_high"] == (4 if encoding == "evt3" else 2)


def test_evt3_events_before_row_and_base_x_are_dropped_and_counted(tmp_path):
    words = [0x8001, 0x2004,           # no row yet: 1 event dropped
             0x0002, 0x4003,           # row, but no VECT_BASE_X: 2 events dropped
             0x3010, 0x4001]           # now valid: x 16
    path = write(tmp_path, "r.raw", N.raw_header("evt3", 64, 64)
                 + b"".join(w.to_bytes(2, "little") for w in words))
    src = open_events(path)
    assert src.read().x.tolist() == [16]
    assert src.skipped["before_addr_y"] == 1 and src.skipped["before_vect_base_x"] == 2


@pytest.mark.parametrize("encoding", ["evt2", "evt3", "dat"])
def test_time_going_backwards_raises_and_sort_repairs(tmp_path, encoding):
    t = np.array([100, 5000, 9000, 2000, 12000])       # 9000 -> 2000: not a wrap, a step back
    x, y, p = np.arange(5), np.arange(5), np.array([1, -1, 1, -1, 1])
    rng = np.random.default_rng(0)
    if encoding == "evt3":
        data, _ = N.encode_evt3(t, x, y, p, rng, vector_rate=0)
    else:
        data, _ = encode(encoding, t, x, y, p, rng)
    path = write(tmp_path, "b.dat" if encoding == "dat" else "b.raw",
                 header_for(encoding, (64, 64)) + data)
    ref = N.DECODERS[encoding](data)
    with pytest.raises(EventFileError, match="earlier than") as e:
        open_events(path).read()
    assert e.value.position == f"byte {open_events(path).data_offset + ref.off[3]}"
    src = open_events(path, sort=True)
    ev = src.read()
    assert ev.t.tolist() == sorted(t.tolist()) and ev.x.tolist() == [0, 3, 1, 2, 4]
    assert src.repairs["sorted_out_of_order"] > 0


@pytest.mark.parametrize("encoding", ["evt2", "evt3", "dat"])
def test_off_sensor_raises_and_drop_repairs(tmp_path, encoding):
    t, x, y, p = np.array([1, 2, 3]), np.array([5, 70, 6]), np.array([1, 2, 3]), np.array([1, 1, 1])
    data, _ = encode(encoding, t, x, y, p, np.random.default_rng(0))
    path = write(tmp_path, "o.dat" if encoding == "dat" else "o.raw",
                 header_for(encoding, (64, 64)) + data)
    ref = N.DECODERS[encoding](data)
    with pytest.raises(EventFileError, match="outside the 64x64 sensor") as e:
        open_events(path).read()
    assert e.value.position == f"byte {open_events(path).data_offset + ref.off[1]}"
    src = open_events(path, drop_off_sensor=True)
    assert src.read().x.tolist() == [5, 6] and src.repairs["dropped_off_sensor"] == 1


@pytest.mark.parametrize("encoding", ["evt2", "evt3", "dat"])
def test_header_only_file_has_no_events(tmp_path, encoding):
    path = write(tmp_path, "e.dat" if encoding == "dat" else "e.raw",
                 header_for(encoding, (64, 64)))
    src = open_events(path)
    ev = src.read()
    assert len(ev) == 0 and (ev.width, ev.height) == (64, 64) and src.count() == 0


@pytest.mark.parametrize("suffix", [".raw", ".dat"])
def test_missing_header(tmp_path, suffix):
    with pytest.raises(EventFileError, match="no '%' header") as e:
        open_events(write(tmp_path, "n" + suffix, b"\x01\x02\x03\x04"))
    assert e.value.position == "byte 0"
    with pytest.raises(EventFileError, match="no '%' header"):
        open_events(write(tmp_path, "z" + suffix, b""))


def test_missing_encoding_version_and_geometry(tmp_path):
    with pytest.raises(EventFileError, match="does not name the encoding"):
        open_events(write(tmp_path, "a.raw", b"% Date 2024-01-01\n% end\n"))
    with pytest.raises(EventFileError, match="not supported"):
        open_events(write(tmp_path, "b.raw", b"% evt 2.1\n% end\n"), width=64, height=64)
    with pytest.raises(EventFileError, match="two encodings"):
        open_events(write(tmp_path, "c.raw", b"% evt 2.0\n% format EVT3\n"), width=9, height=9)
    with pytest.raises(EventFileError, match="sensor size"):
        open_events(write(tmp_path, "d.raw", b"% evt 3.0\n"))
    with pytest.raises(EventFileError, match="Version"):
        open_events(write(tmp_path, "e.dat", b"% Date 2024-01-01\n\x0c\x08"), width=9, height=9)
    with pytest.raises(EventFileError, match="external triggers"):
        open_events(write(tmp_path, "f.dat", N.dat_header(9, 9, event_type=0x0E)))
    with pytest.raises(ConfigError):
        open_events(write(tmp_path, "g.raw", b"% evt 3.0\n"), width=64)


def test_geometry_from_header_styles_and_override(tmp_path):
    fmt = write(tmp_path, "f.raw", N.raw_header("evt3", 1280, 720, style="format"))
    geo = write(tmp_path, "g.raw", N.raw_header("evt2", 640, 480, style="evt"))
    dat = write(tmp_path, "h.dat", N.dat_header(304, 240))
    assert (open_events(fmt).width, open_events(fmt).height) == (1280, 720)
    assert open_events(fmt).metadata()["encoding"] == "EVT 3.0"
    assert (open_events(geo).width, open_events(geo).height) == (640, 480)
    assert (open_events(dat).width, open_events(dat).height) == (304, 240)
    over = open_events(fmt, width=100, height=50)
    assert (over.width, over.height) == (100, 50)
    assert over.metadata()["geometry_source"] == "arguments"
    assert over.metadata()["header_geometry"] == (1280, 720)


def test_header_without_end_line_stops_at_binary(tmp_path):
    # A data word starting with '%' but not printable up to a newline is not a header line.
    data = b"%\x80\x01\x02\n\x00"
    path = write(tmp_path, "h.raw", b"% evt 3.0\n% geometry 64x64\n" + data)
    header = read_header(path)
    assert header.lines == ("evt 3.0", "geometry 64x64") and not header.has_end
    assert header.data_offset == len(b"% evt 3.0\n% geometry 64x64\n")


def test_registry_and_sequence(shared_data):
    path = shared_data / "prophesee" / "evt3_sample.raw"
    src = registry.open_events(path, width=1280, height=720)
    assert isinstance(src, PropheseeRawSource)
    seq = registry.open_sequence(path, width=1280, height=720)
    assert isinstance(seq, Sequence) and seq.camera is None and seq.imu is None
    assert seq.extra["metadata"]["encoding"] == "EVT 3.0"
    assert seq.events.count() == 219_596
    dat = open_sequence(shared_data / "prophesee" / "ncars_sample.dat", width=120, height=100)
    assert isinstance(dat.events, PropheseeDatSource)


def test_other_suffix_is_told_apart_by_header(tmp_path):
    raw = write(tmp_path, "a.bin", N.raw_header("evt3", 64, 64))
    dat = write(tmp_path, "b.bin", N.dat_header(64, 64))
    assert isinstance(open_events(raw), PropheseeRawSource)
    assert isinstance(open_events(dat), PropheseeDatSource)
    with pytest.raises(EventFileError, match="no such file"):
        open_events(tmp_path / "missing.raw")


def test_bad_options(tmp_path):
    path = write(tmp_path, "o.raw", N.raw_header("evt3", 64, 64))
    with pytest.raises(ConfigError):
        PropheseeRawSource(path, block_bytes=0)
    with pytest.raises(ConfigError):
        PropheseeRawSource(path, chunk_events=8)


# -- fuzz ----------------------------------------------------------------------------------------
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

_EVT3_KINDS = [0x0, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7, 0x8, 0xA, 0xE, 0xF]
_EVT2_KINDS = [0x0, 0x1, 0x8, 0xA, 0xE, 0xF]


def _fuzz_one(tmp_path, encoding, data, size=(2048, 2048)):
    """Decode ``data`` after a valid header: kernel == reference, only EventFileError escapes."""
    path = write(tmp_path, "fz.dat" if encoding == "dat" else "fz.raw",
                 header_for(encoding, size) + data)
    assert_matches_naive(source_for(path, encoding, block_bytes=61), data, encoding)
    for options in ({}, {"sort": True, "drop_off_sensor": True}):
        try:
            open_events(path, **options).read()
        except EventFileError:
            pass


@pytest.mark.parametrize("encoding", ["evt2", "evt3", "dat"])
@FUZZ
@given(data=st.binary(max_size=600))
def test_fuzz_random_bytes(tmp_path, encoding, data):
    _fuzz_one(tmp_path, encoding, data, size=(640, 480))


@FUZZ
@given(words=st.lists(st.tuples(st.sampled_from(_EVT3_KINDS), st.integers(0, 0xFFF)),
                      max_size=300))
def test_fuzz_evt3_valid_word_types(tmp_path, words):
    _fuzz_one(tmp_path, "evt3",
              b"".join(((k << 12) | v).to_bytes(2, "little") for k, v in words))


@FUZZ
@given(words=st.lists(st.tuples(st.sampled_from(_EVT2_KINDS), st.integers(0, 2**28 - 1)),
                      max_size=200))
def test_fuzz_evt2_valid_word_types(tmp_path, words):
    _fuzz_one(tmp_path, "evt2",
              b"".join(((k << 28) | v).to_bytes(4, "little") for k, v in words))


@pytest.mark.parametrize("suffix", [".raw", ".dat"])
@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(head=st.binary(max_size=40), lines=st.lists(st.sampled_from(
    [b"% evt 3.0\n", b"% evt 2.0\n", b"% format EVT3;width=64;height=48\n", b"% Version 2\n",
     b"% geometry 20x10\n", b"% Width 32\n", b"% Height 16\n", b"% end\n", b"%\n", b"% x\r\n"]),
    max_size=5), tail=st.binary(max_size=200))
def test_fuzz_whole_file(tmp_path, suffix, head, lines, tail):
    path = write(tmp_path, "w" + suffix, b"".join(lines) + head + tail)
    for options in ({}, {"width": 64, "height": 64, "sort": True, "drop_off_sensor": True}):
        try:
            src = open_events(path, **options)
            src.read()
            src.metadata()
        except EventFileError:
            pass


# -- sensor size from the plugin / system ID ----------------------------------------------------
@pytest.mark.slow
def test_evt3_sample_without_sensor_converts_like_with_it(shared_data, tmp_path):
    import subprocess
    import sys
    src = shared_data / "prophesee" / "evt3_sample.raw"
    outs = []
    for extra in ([], ["--sensor", "1280x720"]):
        out = tmp_path / f"out{len(outs)}.txt"
        subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "convert", str(src), str(out),
                        *extra], check=True, capture_output=True)
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] and outs[0].count(b"\n") == 219_596
    meta = open_events(src).metadata()
    assert meta["geometry_source"] == "plugin" and "hal_plugin_gen41_evk3" in meta["sensor_source"]


def test_evt2_sample_opens_without_sensor(shared_data):
    src = open_events(shared_data / "prophesee" / "evt2_sample.raw")
    assert (src.width, src.height) == EVT2_SIZE and src.count() == 539_481
    assert "Gen3" in src.metadata()["sensor_source"]


@pytest.mark.parametrize("lines, size", [
    (b"% plugin_name hal_plugin_imx636_evk4\n", (1280, 720)),
    (b"% plugin_name hal_plugin_gen31_fx3\n", (640, 480)),
    (b"% plugin_name hal_plugin_genx320\n", (320, 320)),
    (b"% system_ID 48\n", (1280, 720)),
    (b"% plugin_name hal_plugin_gen41_evk3\n% geometry 320x240\n", (320, 240)),   # header wins
])
def test_plugin_and_system_id_tables(tmp_path, lines, size):
    path = write(tmp_path, "p.raw", b"% evt 3.0\n" + lines + b"% end\n")
    assert (open_events(path).width, open_events(path).height) == size
    assert (open_events(path, width=8, height=9).width, open_events(path, width=8, height=9).height) == (8, 9)


def test_unknown_plugin_asks_for_sensor(tmp_path):
    path = write(tmp_path, "q.raw", b"% evt 3.0\n% plugin_name hal_plugin_future\n% end\n")
    with pytest.raises(EventFileError, match=r"unknown plugin 'hal_plugin_future': pass the "
                       r"sensor size with --sensor WxH"):
        open_events(path)
