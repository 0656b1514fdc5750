"""HDF5 (DSEC layout): writer / reader round trips, DSEC-made files, damaged files."""

from __future__ import annotations

import subprocess
import sys

import h5py
import hdf5plugin
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcaflow.datasets import registry

from pcaflow.datasets.formats import aedat4, hdf5
from pcaflow.datasets.events import ArraySource, EventArray
from pcaflow.errors import ConfigError, EventFileError


def random_events(rng, n, width=346, height=260, t0=1_633_953_690_975_950, span_us=3_000_000):
    t = np.sort(rng.integers(t0, t0 + span_us, n))
    return EventArray.from_arrays(t, rng.integers(0, width, n), rng.integers(0, height, n),
                                  rng.choice([-1, 1], n), width, height)


def ms_to_idx_reference(t_rel):
    """DSEC's definition, one millisecond at a time: first index with t >= ms * 1000.

    (The scan goes on from the previous millisecond's index: t is sorted.)
    """
    if len(t_rel) == 0:
        return np.empty(0, np.uint64)
    out, i = [], 0
    for ms in range(int(t_rel[-1]) // 1000 + 1):
        while t_rel[i] < ms * 1000:
            i += 1
        out.append(i)
    return np.asarray(out, np.uint64)


def write_dsec_file(path, t_rel, x, y, p, t_offset, *, compress=True):
    """A file laid out the way DSEC's events.h5 is, made with h5py directly."""
    opts = dict(hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)) \
        if compress else {}
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g.create_dataset("x", data=np.asarray(x, np.uint16), chunks=True, **opts)
        g.create_dataset("y", data=np.asarray(y, np.uint16), chunks=True, **opts)
        g.create_dataset("t", data=np.asarray(t_rel, np.uint32), chunks=True, **opts)
        g.create_dataset("p", data=np.asarray(p, np.uint8), chunks=True, **opts)
        f.create_dataset("ms_to_idx", data=ms_to_idx_reference(np.asarray(t_rel)), **opts)
        f.create_dataset("t_offset", data=np.int64(t_offset))
    return path


# -- round trips ----------------------------------------------------------------------------------

@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 300),
       chunk=st.integers(1, 400), compression=st.sampled_from(["blosc-zstd", "gzip", None]),
       t0=st.integers(0, 10**16))  # event times are >= 0
def test_round_trip_is_lossless(tmp_path, seed, n, chunk, compression, t0):
    rng = np.random.default_rng(seed)
    ev = random_events(rng, n, t0=t0, span_us=int(rng.integers(1, 10**8)))
    path = tmp_path / f"rt_{seed}_{n}.h5"
    assert hdf5.write_h5(path, ArraySource(ev, chunk_events=chunk), compression=compression,
                         chunk_events=chunk) == n
    back = hdf5.open_events(path, chunk_events=max(1, chunk // 2 + 1)).read()
    assert back.equals(ev)
    with h5py.File(path) as f:
        t_rel = f["events/t"][:]
        assert f["events/t"].dtype == np.uint32
        assert int(f["t_offset"][()]) == (int(ev.t[0]) if n else 0)
        assert np.array_equal(f["ms_to_idx"][:], ms_to_idx_reference(t_rel))
        assert set(np.unique(f["events/p"][:])) <= {0, 1}


def test_ms_to_idx_matches_dsec_example_for_any_chunking(tmp_path):
    # the worked example in DSEC's EventSlicer documentation
    t = np.array([0, 500, 2100, 5000, 5000, 7100, 7200, 7200, 8100, 9000])
    expected = [0, 2, 2, 3, 3, 3, 5, 5, 8, 9]
    t_offset = 1_000_000_000
    ev = EventArray.from_arrays(t + t_offset, np.arange(10), np.zeros(10), np.ones(10), 640, 480)
    for chunk in (1, 3, 4, 10):
        path = tmp_path / f"ex{chunk}.h5"
        hdf5.write_h5(path, ArraySource(ev, chunk_events=chunk), chunk_events=chunk)
        with h5py.File(path) as f:
            assert f["ms_to_idx"][:].tolist() == expected
            assert int(f["t_offset"][()]) == t_offset
            assert f["events/t"][:].tolist() == t.tolist()


def test_long_recording_widens_t_to_int64(tmp_path):
    t0 = 1_600_000_000_000_000
    t = np.array([t0, t0 + 5, t0 + 2**32 - 1, t0 + 2**32 + 5, t0 + 2**33])
    ev = EventArray.from_arrays(t, [1, 2, 3, 4, 5], [0, 0, 0, 0, 0], [1, -1, 1, -1, 1], 10, 10)
    path = tmp_path / "long.h5"
    hdf5.write_h5(path, ArraySource(ev, chunk_events=2), chunk_events=2)
    with h5py.File(path) as f:
        assert f["events/t"].dtype == np.int64
        assert len(f["ms_to_idx"]) == 2**33 // 1000 + 1
    assert hdf5.open_events(path).read().equals(ev)


def test_writes_a_real_recording_chunk_by_chunk(shared_data, tmp_path):
    src = aedat4.open_events(shared_data / "aedat4" / "davis346.aedat4")
    path = tmp_path / "davis.h5"
    assert hdf5.write_h5(path, src, chunk_events=10_000) == 117_667
    back = registry.open_events(path)
    assert isinstance(back, hdf5.Hdf5Source)
    assert (back.width, back.height) == (346, 260)
    assert back.read().equals(src.read())


def test_writer_refuses_unsorted_input_and_leaves_no_file(tmp_path):
    ev = EventArray.from_arrays([5, 3, 9], [0, 1, 2], [0, 0, 0], [1, 1, -1], 4, 4)
    path = tmp_path / "bad.h5"
    with pytest.raises(EventFileError, match="earlier than the previous"):
        hdf5.write_h5(path, ev)
    assert list(tmp_path.iterdir()) == []
    # the source's own repair works through the writer
    hdf5.write_h5(path, ArraySource(ev, sort=True))
    assert hdf5.open_events(path).read().t.tolist() == [3, 5, 9]


def test_unknown_compression(tmp_path):
    with pytest.raises(ConfigError):
        hdf5.write_h5(tmp_path / "x.h5", EventArray.empty(4, 4), compression="lz77")


# -- files laid out the DSEC way -----------------------------------------------------------------

def test_reads_a_dsec_layout_file(tmp_path):
    rng = np.random.default_rng(3)
    n = 50_000
    t_rel = np.sort(rng.integers(0, 2_000_000, n))
    x, y, p = rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n)
    t_offset = 51_648_500_000  # DSEC's offsets are tens of seconds of its own clock
    path = write_dsec_file(tmp_path / "events.h5", t_rel, x, y, p, t_offset)
    src = hdf5.open_events(path, chunk_events=8_192)
    assert (src.width, src.height) == (hdf5.DSEC_WIDTH, hdf5.DSEC_HEIGHT) == (640, 480)
    assert src.metadata()["filters"] == ["blosc"]
    raw = list(src._raw_chunks())
    assert len(raw) == -(-n // 8_192) and max(len(c) for c in raw) == 8_192
    ev = src.read()
    assert np.array_equal(ev.t, t_rel.astype(np.int64) + t_offset)
    assert np.array_equal(ev.x, x) and np.array_equal(ev.y, y)
    assert np.array_equal(ev.p, np.where(p == 1, 1, -1))
    # arguments win over defaults and attributes
    assert hdf5.open_events(path, width=1280, height=720).width == 1280


def test_file_without_t_offset_or_ms_to_idx(tmp_path):
    path = tmp_path / "bare.h5"
    with h5py.File(path, "w") as f:
        for name, v in dict(x=[1, 2], y=[3, 4], t=[10, 20], p=[0, 1]).items():
            f.create_dataset(f"events/{name}", data=np.asarray(v, np.uint32))
    ev = hdf5.open_events(path).read()
    assert ev.t.tolist() == [10, 20] and ev.p.tolist() == [-1, 1]


# -- bad files -----------------------------------------------------------------------------------

@pytest.fixture
def written(tmp_path):
    ev = random_events(np.random.default_rng(11), 200_000)
    path = tmp_path / "good.h5"
    hdf5.write_h5(path, ev)
    return path, ev


@pytest.mark.parametrize("fraction", [0.3, 0.9, 0.999])
def test_truncated_file(written, tmp_path, fraction):
    path, _ = written
    data = path.read_bytes()
    bad = tmp_path / "cut.h5"
    bad.write_bytes(data[:int(len(data) * fraction)])
    with pytest.raises(EventFileError) as info:
        hdf5.open_events(bad).read()
    assert str(bad) in str(info.value)


def test_corrupt_compressed_chunk_names_the_slice(written, tmp_path):
    path, _ = written
    with h5py.File(path) as f:
        chunk = f["events/x"].id.get_chunk_info(1)
    data = bytearray(path.read_bytes())
    start = chunk.byte_offset + 16
    data[start:start + 64] = bytes(64)
    bad = tmp_path / "corrupt.h5"
    bad.write_bytes(bytes(data))
    with pytest.raises(EventFileError) as info:
        hdf5.open_events(bad, chunk_events=hdf5.H5_CHUNK_EVENTS).read()
    assert info.value.position == f"events[{hdf5.H5_CHUNK_EVENTS}:{2 * hdf5.H5_CHUNK_EVENTS}]"


def test_garbage_and_empty_file(tmp_path):
    bad = tmp_path / "garbage.h5"
    bad.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(EventFileError, match="not a readable HDF5 file") as info:
        hdf5.open_events(bad)
    assert str(bad) in str(info.value)
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    with pytest.raises(EventFileError, match="empty"):
        hdf5.open_events(empty)


def test_empty_stream_gives_zero_events(tmp_path):
    path = write_dsec_file(tmp_path / "none.h5", [], [], [], [], 0)
    src = hdf5.open_events(path)
    assert len(src.read()) == 0
    out = tmp_path / "none2.h5"
    assert hdf5.write_h5(out, EventArray.empty(100, 50)) == 0
    back = hdf5.open_events(out)
    assert (back.width, back.height) == (100, 50) and len(back.read()) == 0


def test_wrong_layouts(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("data", data=np.zeros(3))
    with pytest.raises(EventFileError, match="no 'events' group"):
        hdf5.open_events(path)
    path = write_dsec_file(tmp_path / "short.h5", [1, 2, 3], [0, 0, 0], [0, 0, 0], [0, 1, 1], 0)
    with h5py.File(path, "a") as f:
        del f["events/p"]
        f["events/p"] = np.array([0, 1], np.uint8)
    with pytest.raises(EventFileError, match="differ in length"):
        hdf5.open_events(path)
    path = write_dsec_file(tmp_path / "pol.h5", [1, 2, 3], [0, 0, 0], [0, 0, 0], [0, 2, 1], 0)
    with pytest.raises(EventFileError, match="polarity 2") as info:
        hdf5.open_events(path).read()
    assert info.value.position == "events[1]"


def test_timestamps_backwards(tmp_path):
    t = np.array([0, 10, 20, 15, 30, 25, 40])
    path = write_dsec_file(tmp_path / "back.h5", t, np.arange(7), np.zeros(7), np.ones(7), 1000)
    with pytest.raises(EventFileError,
                       match="1015 us is earlier than the previous event's 1020") as info:
        hdf5.open_events(path, chunk_events=2).read()
    assert info.value.position == "events[3]"
    src = hdf5.open_events(path, sort=True, chunk_events=2)
    ev = src.read()
    assert ev.t.tolist() == sorted((t + 1000).tolist())
    assert ev.x.tolist() == [0, 1, 3, 2, 5, 4, 6]
    assert src.repairs["sorted_out_of_order"] == 4


def test_off_sensor(tmp_path):
    path = tmp_path / "off.h5"
    ev = EventArray.from_arrays([1, 2, 3, 4], [10, 150, 20, 99], [5, 5, 120, 5], [1, 1, 1, 1],
                                200, 200)
    hdf5.write_h5(path, ev)
    with h5py.File(path, "a") as f:
        f["events"].attrs["width"] = 100
        f["events"].attrs["height"] = 100
    with pytest.raises(EventFileError, match="x=150, y=5 is outside the 100x100") as info:
        hdf5.open_events(path).read()
    assert info.value.position == "events[1]"
    src = hdf5.open_events(path, drop_off_sensor=True)
    assert src.read().x.tolist() == [10, 99]
    assert src.repairs["dropped_off_sensor"] == 2
    assert hdf5.open_events(path, width=200, height=200).read().equals(ev)


# -- convert to HDF5: compression and progress ----------------------------------------------------

@pytest.mark.parametrize("compression, filters", [(None, ["shuffle", "deflate"]),
                                                  ("gzip", ["shuffle", "deflate"]),
                                                  ("blosc", ["blosc"]), ("none", [])])
def test_convert_compressions_and_what_reads_them(tmp_path, compression, filters):
    from pcaflow.datasets.convert import convert
    rng = np.random.default_rng(8)
    n = 200_000
    ev = EventArray.from_arrays(np.sort(rng.integers(0, 3_000_000, n)) + 10**9, rng.integers(0, 240, n),
                    rng.integers(0, 180, n), rng.choice([-1, 1], n), 240, 180)
    src = tmp_path / "in.h5"
    hdf5.write_h5(src, ev, compression=None)
    out = tmp_path / "out.h5"
    seen = []
    convert(src, out, compression=compression, progress=seen.append)
    assert seen and seen[-1] == n
    with h5py.File(out) as f:
        assert hdf5._filter_names(f["events/x"]) == filters
    assert np.array_equal(hdf5.open_events(out).read().t, ev.t)
    # gzip and none open in an h5py that has never seen hdf5plugin's filters
    code = ("import h5py, sys; f = h5py.File(sys.argv[1]); print(int(f['events/x'][:].sum()))")
    res = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True,
                         timeout=120)
    if compression == "blosc":
        assert res.returncode != 0
    else:
        assert res.returncode == 0 and int(res.stdout) == int(ev.x.astype(np.int64).sum())


def test_write_h5_reports_progress_per_chunk(tmp_path):
    ev = EventArray.from_arrays(np.arange(10**6, 10**6 + 2_500), np.zeros(2_500), np.zeros(2_500),
                                np.ones(2_500), 4, 4)
    seen = []
    assert hdf5.write_h5(tmp_path / "e.h5", ev, chunk_events=1_000, progress=seen.append) == 2_500
    assert seen == [1_000, 2_000, 2_500]


def test_convert_refuses_compression_it_cannot_apply(tmp_path):
    from pcaflow.datasets.convert import convert
    hdf5.write_h5(tmp_path / "in.h5", EventArray.empty(4, 4))
    with pytest.raises(ConfigError, match="for HDF5 outputs"):
        convert(tmp_path / "in.h5", tmp_path / "out.txt", compression="gzip")
    with pytest.raises(ConfigError, match="expected one of gzip, blosc, none"):
        convert(tmp_path / "in.h5", tmp_path / "out.h5", compression="lzma")
