"""MATLAB .mat (event-lifetime layout): the four real recordings, v7.3 copies, bad files."""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest
import scipy.io

from pcaflow.datasets import registry

from pcaflow.datasets.formats import matlab
from pcaflow.datasets.events import EventArray
from pcaflow.errors import EventFileError

RECORDINGS = {"stripes": 340_394, "garfield": 202_235, "flip": 175_136, "building": 115_839}


def write_v73(path, rows, *, empty=False):
    """A MAT v7.3 file as MATLAB lays it out: HDF5 with a 512-byte MATLAB header, (4, N) data."""
    with h5py.File(path, "w", userblock_size=512) as f:
        if empty:
            ds = f.create_dataset("events", data=np.array([0, 4], np.uint64))
            ds.attrs["MATLAB_empty"] = np.uint8(1)
        else:
            ds = f.create_dataset("events", data=np.asarray(rows, np.float64).T)
        ds.attrs["MATLAB_class"] = np.bytes_("double")
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Sat Dec 13 2025 HDF5 schema 1.00 ."
    with open(path, "r+b") as f:
        f.write(head.ljust(116, b" ") + bytes(8) + b"\x00\x02IM")
    return path


def savemat(path, rows, **kw):
    scipy.io.savemat(path, {"events": np.asarray(rows, dtype=kw.pop("dtype", np.float64))}, **kw)
    return path


@pytest.fixture(scope="module")
def lifetime(shared_data):
    return shared_data / "lifetime"


# -- real recordings ---------------------------------------------------------------------------

@pytest.mark.realdata
@pytest.mark.parametrize("name, count", RECORDINGS.items())
def test_real_recordings(lifetime, name, count):
    path = lifetime / f"{name}.mat"
    src = registry.open_events(path)
    assert isinstance(src, matlab.MatSource)
    ev = src.read()
    assert (ev.width, ev.height) == (128, 128) and len(ev) == count
    raw = scipy.io.loadmat(path)["events"]
    assert np.array_equal(ev.x, raw[:, 0]) and np.array_equal(ev.y, raw[:, 1])
    assert np.array_equal(ev.p, raw[:, 2]) and np.array_equal(ev.t, raw[:, 3])
    # what the module docstring claims about these files: 0-based, full 0..127 range, +1/-1
    for c in (ev.x, ev.y):
        assert c.min() == 0 and c.max() == 127
    assert set(np.unique(ev.p)) == {-1, 1}
    assert ev.t[0] == 0  # the recording's own time base, left as it is
    assert src.repairs == {}


@pytest.mark.realdata
def test_chunking_does_not_change_the_stream(lifetime):
    src = matlab.MatSource(lifetime / "building.mat", chunk_events=10_000)
    raw = list(src._raw_chunks())
    assert len(raw) == 12
    whole = src.read()
    parts = list(src.chunks(max_events=33_333))
    assert EventArray.concatenate(parts).equals(whole)


@pytest.mark.realdata
def test_v73_copy_reads_the_same_in_slices(lifetime, tmp_path):
    rows = scipy.io.loadmat(lifetime / "stripes.mat")["events"]
    path = write_v73(tmp_path / "stripes73.mat", rows)
    with pytest.raises(NotImplementedError):  # why the module needs its own v7.3 path
        scipy.io.loadmat(path)
    src = matlab.MatSource(path, chunk_events=50_000)
    assert src.metadata()["format"] == "MATLAB MAT 7.3 (HDF5)"
    assert len(list(src._raw_chunks())) == 7
    assert src.read().equals(matlab.open_events(lifetime / "stripes.mat").read())


# -- options --------------------------------------------------------------------------------------

def test_one_based_files(tmp_path):
    rows = [[1, 1, 1, 10], [128, 64, -1, 20], [5, 128, 1, 30]]
    path = savemat(tmp_path / "one.mat", rows)
    with pytest.raises(EventFileError, match="x=128, y=64 is outside the 128x128") as info:
        matlab.open_events(path).read()
    assert info.value.position == "events(2,:)"
    ev = matlab.open_events(path, one_based=True).read()
    assert ev.x.tolist() == [0, 127, 4] and ev.y.tolist() == [0, 63, 127]
    zero = savemat(tmp_path / "zero.mat", [[0, 3, 1, 5]])
    with pytest.raises(EventFileError, match="not a 1-based pixel coordinate") as info:
        matlab.open_events(zero, one_based=True).read()
    assert info.value.position == "events(1,1)"


def test_sensor_size_and_variable_options(tmp_path):
    path = tmp_path / "other.mat"
    scipy.io.savemat(path, {"td": np.array([[300, 200, 1, 7]], np.int32)})
    with pytest.raises(EventFileError, match="no variable 'events' \\(variables: td\\)"):
        matlab.open_events(path)
    ev = matlab.open_events(path, variable="td", width=346, height=260).read()
    assert (ev.width, ev.height, ev.x[0], ev.t[0]) == (346, 260, 300, 7)


# -- bad files ----------------------------------------------------------------------------------------

@pytest.mark.realdata
@pytest.mark.parametrize("cut", [100, 200, 0.4, 0.95])
def test_truncated_file(lifetime, tmp_path, cut):
    data = (lifetime / "stripes.mat").read_bytes()
    bad = tmp_path / "cut.mat"
    bad.write_bytes(data[:cut if isinstance(cut, int) else int(len(data) * cut)])
    with pytest.raises(EventFileError) as info:
        matlab.open_events(bad).read()
    assert str(bad) in str(info.value)


@pytest.mark.realdata
def test_corrupt_compressed_data(lifetime, tmp_path):
    data = bytearray((lifetime / "stripes.mat").read_bytes())
    data[200_000:200_100] = bytes(100)
    bad = tmp_path / "corrupt.mat"
    bad.write_bytes(bytes(data))
    with pytest.raises(EventFileError, match="truncated or corrupt"):
        matlab.open_events(bad)


def test_truncated_v73(tmp_path):
    rng = np.random.default_rng(0)
    rows = np.column_stack([rng.integers(0, 128, (50_000, 2)), rng.choice([-1, 1], 50_000),
                            np.arange(50_000)])
    data = write_v73(tmp_path / "full.mat", rows).read_bytes()
    bad = tmp_path / "cut73.mat"
    bad.write_bytes(data[:len(data) // 2])
    with pytest.raises(EventFileError, match="MAT v7.3") as info:
        matlab.open_events(bad).read()
    assert str(bad) in str(info.value)


def test_garbage_and_empty_file(tmp_path):
    bad = tmp_path / "garbage.mat"
    bad.write_bytes(np.random.default_rng(2).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(EventFileError, match="not a MATLAB .mat file") as info:
        matlab.open_events(bad)
    assert str(bad) in str(info.value) and info.value.position == "byte 0"
    empty = tmp_path / "empty.mat"
    empty.write_bytes(b"")
    with pytest.raises(EventFileError, match="empty"):
        matlab.open_events(empty)


def test_zero_events(tmp_path):
    for path in (savemat(tmp_path / "none.mat", np.zeros((0, 4))),
                 write_v73(tmp_path / "none73.mat", None, empty=True)):
        src = matlab.open_events(path)
        assert src.n_events == 0 and len(src.read()) == 0


def test_wrong_shape_and_values(tmp_path):
    with pytest.raises(EventFileError, match=r"shape \(2, 3\), expected \(N, 4\)"):
        matlab.open_events(savemat(tmp_path / "shape.mat", np.zeros((2, 3))))
    frac = savemat(tmp_path / "frac.mat", [[1, 2, 1, 10], [3, 4, -1, 10.5]])
    with pytest.raises(EventFileError, match="t = 10.5 is not an integer") as info:
        matlab.open_events(frac).read()
    assert info.value.position == "events(2,4)"
    pol = savemat(tmp_path / "pol.mat", [[1, 2, 1, 10], [3, 4, 2, 11]])
    with pytest.raises(EventFileError, match="polarity 2") as info:
        matlab.open_events(pol).read()
    assert info.value.position == "events(2,3)"
    neg = savemat(tmp_path / "neg.mat", [[-1, 2, 1, 10]])
    with pytest.raises(EventFileError, match="x = -1 is not a 0-based pixel coordinate"):
        matlab.open_events(neg).read()


def test_signalling_nan_is_one_error_without_a_warning(tmp_path):
    """A flipped bit can make a double a signalling NaN, on which numpy's rint warns: the file is
    refused with its one error line and no RuntimeWarning before it (found by the fuzzer:
    tests/test_fuzz.py, mat_v73, seed 1, case 90)."""
    rows = np.array([[1, 2, 1, 10], [3, 4, -1, 11], [5, 6, 1, 12]], np.float64)
    rows.view(np.uint64)[1, 3] = 0x7FF0000000000001  # sNaN: exponent all ones, quiet bit clear
    for path in (write_v73(tmp_path / "snan73.mat", rows), savemat(tmp_path / "snan5.mat", rows)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with pytest.raises(EventFileError, match="t = nan is not an integer") as info:
                matlab.open_events(path).read()
        assert info.value.position == "events(2,4)" and str(path) in str(info.value)


def test_timestamps_backwards(tmp_path):
    rows = [[0, 0, 1, 5], [1, 0, -1, 9], [2, 0, 1, 7], [3, 0, 1, 12], [4, 0, -1, 11]]
    path = savemat(tmp_path / "back.mat", rows, dtype=np.int32)
    with pytest.raises(EventFileError, match="7 us is earlier than the previous event's 9") as info:
        matlab.open_events(path).read()
    assert info.value.position == "events(3,:)"
    src = matlab.open_events(path, sort=True)
    ev = src.read()
    assert ev.t.tolist() == [5, 7, 9, 11, 12] and ev.x.tolist() == [0, 2, 1, 4, 3]
    assert src.repairs["sorted_out_of_order"] == 4


def test_off_sensor(tmp_path):
    rows = [[0, 0, 1, 1], [130, 5, 1, 2], [5, 200, -1, 3], [127, 127, 1, 4]]
    path = savemat(tmp_path / "off.mat", rows)
    with pytest.raises(EventFileError, match="x=130, y=5 is outside the 128x128") as info:
        matlab.open_events(path).read()
    assert info.value.position == "events(2,:)" and str(path) in str(info.value)
    src = matlab.open_events(path, drop_off_sensor=True)
    assert src.read().x.tolist() == [0, 127]
    assert src.repairs["dropped_off_sensor"] == 2
    assert len(matlab.open_events(path, width=256, height=256).read()) == 4
