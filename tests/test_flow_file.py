"""Flow files: ``.npz`` and ``.h5`` hold the same columns in the same order; the HDF5 writer
streams in bounded memory, appears atomically, and a corrupt file is one clear error."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import tracemalloc
import zipfile

import h5py
import numpy as np
import pytest

from pcaflow.datasets import open_sequence, read_events
from pcaflow.datasets.events import EventArray
from pcaflow.datasets.formats.flow_file import (FlowFileWriter, iter_flow_file, open_flow_writer,
                                                read_flow_file, read_flow_npz)
from pcaflow.datasets.formats.flow_file_h5 import FLOAT32_COLUMNS, FlowH5Writer
from pcaflow.errors import ConfigError, EventFileError
from pcaflow.flow.run import run_flow

SEQ = "ecd_windows/shapes_translation"


def _write_both(seq, tmp_path, chunk_events):
    paths = tmp_path / "f.npz", tmp_path / "f.h5"
    ev = seq.events
    writers = [open_flow_writer(p, ev.width, ev.height, "pca") for p in paths]
    for chunk in run_flow(ev, "pca", camera=seq.camera, chunk_events=chunk_events):
        for w in writers:
            w.append(chunk.events, chunk.columns())
    for w in writers:
        w.close()
    return paths


def _same(a, b, *, float32_in_b):
    assert list(a) == list(b)
    for k in a:
        want = a[k]
        if float32_in_b and k in FLOAT32_COLUMNS:
            assert b[k].dtype == np.float32
            want = want.astype(np.float32)
        else:
            assert b[k].dtype == want.dtype, k
        np.testing.assert_array_equal(b[k], want, err_msg=k)


def test_npz_and_h5_hold_the_same_columns(shared_data, tmp_path):
    seq = open_sequence(shared_data / SEQ)
    npz, h5 = _write_both(seq, tmp_path, chunk_events=7_000)   # 5 chunks
    a, b = read_flow_file(npz), read_flow_file(h5)
    assert set(FLOAT32_COLUMNS) <= set(a)       # a calibration and pca: every column is there
    _same(a, read_flow_npz(npz), float32_in_b=False)
    _same(a, b, float32_in_b=True)
    v = a["valid"]
    assert 0.05 < v.mean() < 1
    # float32 keeps the flow to 2**-24 relative
    np.testing.assert_allclose(b["vx"][v], a["vx"][v], rtol=2.0 ** -24, atol=0)
    ev = read_events(shared_data / SEQ)
    np.testing.assert_array_equal(b["t_us"], ev.t)
    np.testing.assert_array_equal(b["x"], ev.x)
    # the streaming read of either layout, joined, is the whole read
    for path, whole in ((npz, a), (h5, b)):
        parts = list(iter_flow_file(path, chunk_rows=4_096))
        assert len(parts) == -(-len(whole["t_us"]) // 4_096)
        joined = {k: (np.concatenate([p[k] for p in parts]) if whole[k].ndim else parts[0][k])
                  for k in parts[0]}
        _same(whole, joined, float32_in_b=False)


def test_flow_file_info_summarizes_both_layouts(shared_data, tmp_path):
    """``flow_file_info`` (``pcaflow info`` of a flow file): the same counts from the ``.npz``
    and the ``.h5``, equal to the whole file's; its speed and lifetime quantiles within 0.5 %
    of numpy's exact ones; an events ``.h5`` is not taken for a flow file."""
    from pcaflow.datasets.formats.flow_file import INFO_QUANTILES, flow_file_info, is_flow_file
    from pcaflow.datasets.formats.hdf5 import write_h5
    seq = open_sequence(shared_data / SEQ)
    npz, h5 = _write_both(seq, tmp_path, chunk_events=7_000)
    whole = read_flow_file(npz)
    v = whole["valid"]
    infos = [flow_file_info(p, progress=(seen := []).append) for p in (npz, h5)]
    assert seen[-1] == len(v)
    for info in infos:
        assert info["rows"] == len(v) and info["with_flow"] == int(v.sum())
        assert info["method"] == "pca" and info["sensor"] == "240x180"
        assert (info["t_first_us"], info["t_last_us"]) == (whole["t_us"][0], whole["t_us"][-1])
        counts = np.bincount(whole["reason"])
        assert info["reasons"] == {k: int(c) for k, c in enumerate(counts) if c}
        assert info["columns"] == [k for k in whole if k not in ("width", "height", "method")]
        for key, exact in (("speed_px_s_quantiles", np.hypot(whole["vx"][v], whole["vy"][v])),
                           ("lifetime_s_quantiles", whole["lifetime_s"][v])):
            np.testing.assert_allclose(info[key], np.quantile(exact, INFO_QUANTILES), rtol=5e-3)
    assert infos[0]["layout"] == ".npz" and infos[1]["layout"] == ".h5, layout 2"
    assert is_flow_file(npz) and is_flow_file(h5) and not is_flow_file(tmp_path / "none.h5")
    write_h5(tmp_path / "events.h5", seq.events)
    assert not is_flow_file(tmp_path / "events.h5")


def test_cli_info_of_a_flow_file(shared_data, tmp_path):
    from pcaflow.apps.cli import main
    seq = open_sequence(shared_data / SEQ)
    _, h5 = _write_both(seq, tmp_path, chunk_events=30_000)
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "info", str(h5)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = {line[:15].strip(): line[16:] for line in res.stdout.splitlines()}
    assert lines["flow file"] == ".h5, layout 2, method pca"
    assert lines["events"] == "30,000 (one row per input event)"
    assert lines["with flow"].endswith("%)") and lines["speed"].startswith("median ")
    assert lines["reasons"].startswith("ok ") and "filtered refractory" in lines["reasons"]
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "info", str(h5), "--sort"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "is a flow file" in res.stderr and "Traceback" not in res.stderr
    assert main(["info", str(h5), "--json", "-q"]) == 0


@pytest.mark.slow
def test_cli_writes_h5_and_refuses_other_suffixes(shared_data, tmp_path):
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                              capture_output=True, text=True, timeout=600)
    for name in ("c.npz", "c.h5"):
        res = cli("flow", shared_data / SEQ, "--out", tmp_path / name, "--chunk-events", "9000")
        assert res.returncode == 0, res.stderr
    _same(read_flow_file(tmp_path / "c.npz"), read_flow_file(tmp_path / "c.h5"), float32_in_b=True)
    with h5py.File(tmp_path / "c.h5") as f:
        assert f.attrs["method"] == "pca" and f["vx"].chunks
        assert f["vx"].id.get_create_plist().get_filter(0)[0] == 32001   # Blosc
    res = cli("flow", shared_data / SEQ, "--out", tmp_path / "c.hdf")
    assert res.returncode != 0 and "must end in .npz or .h5" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "c.hdf").exists()
    with pytest.raises(ConfigError, match="must end in .npz or .h5"):
        open_flow_writer(tmp_path / "x.csv", 4, 4, "pca")


def _synthetic_chunk(k: int, n: int):
    t = np.arange(k * n, (k + 1) * n, dtype=np.int64) * 3 + 1_468_940_000_000_000
    ev = EventArray(t, (t % 240).astype(np.uint16), (t % 180).astype(np.uint16),
                    np.where(t % 2 == 0, 1, -1).astype(np.int8), 240, 180)
    valid = t % 5 == 0
    vx = np.where(valid, (t % 1000 + 1) * 0.25, np.nan)
    cols = {"vx": vx, "vy": -vx, "lifetime_s": 1 / np.abs(vx), "valid": valid,
            "reason": (~valid).astype(np.uint8), "t_ref_us": np.where(valid, t - 10, t)}
    return ev, cols


def test_h5_writer_streams_in_bounded_memory(tmp_path):
    n, chunks = 50_000, 120           # 6 M rows, 250 MB as float64 columns in memory
    path = tmp_path / "long.h5"
    tracemalloc.start()
    try:
        with open_flow_writer(path, 240, 180, "pca") as w:
            for k in range(chunks):
                w.append(*_synthetic_chunk(k, n))
                if k == 0:
                    tracemalloc.reset_peak()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    one_chunk = sum(v.nbytes for v in _synthetic_chunk(0, n)[1].values()) + n * 13
    assert peak < 4 * one_chunk, (peak, one_chunk)
    # the streaming reader is bounded too, and gives every row back in order
    tracemalloc.start()
    try:
        rows, last_t = 0, None
        for k, part in enumerate(iter_flow_file(path, chunk_rows=n)):
            ev, cols = _synthetic_chunk(k, n)
            np.testing.assert_array_equal(part["t_us"], ev.t)
            np.testing.assert_array_equal(part["vx"], cols["vx"].astype(np.float32))
            rows += len(part["t_us"])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert rows == n * chunks and peak < 8 * one_chunk
    assert os.path.getsize(path) < 0.25 * n * chunks * 47   # compressed


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("name, hint", [("f.h5", None), ("f.npz", None), ("f.npz", 1000),
                                        ("f.npz", 300)])
def test_flow_writers_are_atomic_and_remove_leftovers(tmp_path, name, hint):
    """An exception while writing (or a wrong column) leaves the old file and no temporary,
    for the HDF5 writer and the ``.npz`` writer in each of its modes (columns placed by a
    hint, spilled past it, in scratch files without one)."""
    path = tmp_path / name
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with open_flow_writer(path, 240, 180, "pca", hint) as w:
            w.append(*_synthetic_chunk(0, 500))
            w.append(*_synthetic_chunk(1, 500))
            assert _leftovers(tmp_path)          # the temporary exists while writing
            raise RuntimeError("boom")
    assert path.read_bytes() == b"old" and _leftovers(tmp_path) == []
    # a wrong column mid-stream is an error and leaves nothing either
    with pytest.raises(ValueError, match="appear in some chunks"):
        with open_flow_writer(path, 240, 180, "pca", hint) as w:
            ev, cols = _synthetic_chunk(0, 100)
            w.append(ev, cols)
            w.append(ev, {k: v for k, v in cols.items() if k != "t_ref_us"})
    assert path.read_bytes() == b"old" and _leftovers(tmp_path) == []
    # what a killed run left behind is removed by the next writer into the same folder
    stale = tmp_path / f".{name}.abcdefgh.part"
    stale.write_bytes(b"partial")
    old = time.time() - 60
    os.utime(stale, (old, old))
    with open_flow_writer(path, 240, 180, "pca", hint) as w:
        w.append(*_synthetic_chunk(0, 1000))
    assert not stale.exists() and _leftovers(tmp_path) == []
    assert len(read_flow_file(path)["t_us"]) == 1000


def _members(path):
    """Name, header offset, size and bytes of every member of a zip."""
    with zipfile.ZipFile(path) as z:
        assert z.testzip() is None                       # every CRC checks
        return [(i.filename, i.header_offset, i.file_size, z.read(i)) for i in z.infolist()]


@pytest.mark.parametrize("hint", [None, 3, 2507, 2500, 2400, 2499])
def test_npz_writer_gives_one_file_however_its_columns_went(tmp_path, hint):
    """With the exact row count, a count above it (the columns move together at the end),
    below it (they spill to scratch files mid-stream) or none (scratch files from the start):
    the same members at the same places, holding what ``numpy.savez`` holds; ``unzip`` and
    ``np.load`` read it."""
    chunks = [_synthetic_chunk(0, 1000), _synthetic_chunk(1, 0), _synthetic_chunk(2, 1500)]
    ref_path, path = tmp_path / "ref.npz", tmp_path / "f.npz"
    with FlowFileWriter(ref_path, 240, 180, "pca", rows_hint=2500) as w:
        for c in chunks:
            w.append(*c)
    with FlowFileWriter(path, 240, 180, "pca", rows_hint=hint) as w:
        for c in chunks:
            w.append(*c)
    assert _members(path) == _members(ref_path)
    got = read_flow_npz(path)
    cols = {"t_us": np.concatenate([ev.t for ev, _ in chunks]),
            "x": np.concatenate([ev.x for ev, _ in chunks]),
            "p": np.concatenate([ev.p for ev, _ in chunks])}
    for k in _synthetic_chunk(0, 1)[1]:
        cols[k] = np.concatenate([c[k] for _, c in chunks])
    for k, v in cols.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v, equal_nan=v.dtype.kind == "f"), k
    assert str(got["method"]) == "pca" and int(got["width"]) == 240 and int(got["height"]) == 180
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.npz", "ref.npz"]
    if shutil.which("unzip"):
        out = subprocess.run(["unzip", "-t", str(path)], capture_output=True, text=True)
        assert out.returncode == 0 and "No errors detected" in out.stdout, out.stdout


def test_count_bound_of_the_sources(tmp_path):
    """``count_bound``: the lines of an ECD text (a last line without its newline too, blank
    lines counted), None inside a zip; the length of HDF5 events; never below the events
    read."""
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "events.txt").write_text("0.1 1 2 1\n0.2 3 4 0\n\n0.3 5 6 1")
    src = open_sequence(tmp_path / "a").events
    assert src.count_bound() == 4 and src.count() == 3
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "events.txt").write_text("0.1 1 2 1\n0.2 3 4 0\n")
    assert open_sequence(tmp_path / "b").events.count_bound() == 2
    with zipfile.ZipFile(tmp_path / "c.zip", "w") as z:
        z.writestr("events.txt", "0.1 1 2 1\n")
    assert open_sequence(tmp_path / "c.zip").events.count_bound() is None
    from pcaflow.datasets.formats.hdf5 import write_h5
    write_h5(tmp_path / "d.h5", open_sequence(tmp_path / "a").events)
    src = open_sequence(tmp_path / "d.h5").events
    assert src.count_bound() == src.count() == 3


def test_corrupt_h5_flow_file_is_one_clear_error(tmp_path):
    path = tmp_path / "f.h5"
    with FlowH5Writer(path, 240, 180, "pca") as w:
        for k in range(3):
            w.append(*_synthetic_chunk(k, 100_000))
    with h5py.File(path) as f:
        info = f["lifetime_s"].id.get_chunk_info(0)   # packed: 60,000 values, one chunk
    data = bytearray(path.read_bytes())
    data[info.byte_offset + 16: info.byte_offset + info.size] = np.random.default_rng(0).bytes(info.size - 16)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(bytes(data))
    with pytest.raises(EventFileError, match=r"bad\.h5, HDF5 object /lifetime_s: corrupt"):
        read_flow_file(bad)
    with pytest.raises(EventFileError, match="HDF5 object /lifetime_s"):
        for _ in iter_flow_file(bad, chunk_rows=50_000):
            pass
    # not HDF5 at all, or an HDF5 file that is not a flow file
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"\x89HDF\r\n\x1a\n" + np.random.default_rng(1).bytes(500))
    with pytest.raises(EventFileError, match=r"junk\.h5, byte 0 \(HDF5 superblock\)"):
        read_flow_file(junk)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["events/t"] = np.arange(3)
    with pytest.raises(EventFileError, match="not a pcaflow flow file: attribute pcaflow_flow_file"):
        read_flow_file(other)
    # a listed column whose dataset is gone
    with h5py.File(path, "a") as f:
        del f["reason"]
    with pytest.raises(EventFileError, match=r"f\.h5, HDF5 object /reason: column reason"):
        read_flow_file(path)


def test_h5_packs_the_columns_that_hold_values_on_some_rows_only(tmp_path):
    path = tmp_path / "f.h5"
    ev, cols = _synthetic_chunk(0, 10_000)
    planarity = np.where(ev.t % 3 == 0, 0.01 * (ev.t % 7), np.nan)    # other rows than valid
    cols = {**cols, "planarity": planarity}
    with FlowH5Writer(path, 240, 180, "pca") as w:
        w.append(ev, cols)
        empty_ev, empty = _synthetic_chunk(1, 0)
        w.append(empty_ev, {**empty, "planarity": np.empty(0)})   # appends nothing
    valid = cols["valid"]
    with h5py.File(path) as f:
        assert f.attrs["pcaflow_flow_file"] == 2
        for k in ("vx", "vy", "lifetime_s", "t_ref_us"):
            assert f[k].shape == (valid.sum(),) and f[k].attrs["rows_where"] == "valid"
        assert f["t_ref_us"].attrs["fill"] == "t_us" and f["vx"].attrs["fill"] == "nan"
        assert f["planarity"].shape == (np.isfinite(planarity).sum(),)
        np.testing.assert_array_equal(f["masks/planarity"][:], np.isfinite(planarity))
        assert f["t_us"].shape == (10_000,) and "rows_where" not in f["t_us"].attrs
    back = read_flow_file(path)
    assert list(back)[3:] == ["t_us", "x", "y", "p", *cols]      # after width, height, method
    for k, v in cols.items():
        want = v.astype(np.float32) if k in FLOAT32_COLUMNS else v
        np.testing.assert_array_equal(back[k], want, err_msg=k)
    # streamed in chunks that split the packed runs anywhere: the same rows
    parts = list(iter_flow_file(path, chunk_rows=777))
    for k in cols:
        np.testing.assert_array_equal(np.concatenate([p[k] for p in parts]), back[k], err_msg=k)


def test_h5_writer_refuses_a_value_its_layout_would_drop(tmp_path):
    path = tmp_path / "f.h5"
    ev, cols = _synthetic_chunk(0, 1000)
    for name, bad in (("vx", cols["vx"].copy()), ("t_ref_us", cols["t_ref_us"].copy())):
        bad[1] = 5.0 if name == "vx" else bad[1] - 1       # row 1 is not valid
        with pytest.raises(ValueError, match=f"flow column {name} holds a value at row 1001, "
                                             f"where valid marks none"):
            with FlowH5Writer(path, 240, 180, "pca") as w:
                w.append(ev, cols)
                w.append(*_synthetic_chunk(1, 1000)[:1], {**cols, name: bad})
        assert not path.exists() and _leftovers(tmp_path) == []


def test_h5_reads_layout_1_and_refuses_a_broken_packed_column(tmp_path):
    ev, cols = _synthetic_chunk(0, 5000)
    # layout 1: every column dense, no packing attributes
    old = tmp_path / "v1.h5"
    with h5py.File(old, "w") as f:
        f.attrs.update(pcaflow_flow_file=1, width=240, height=180, method="pca")
        names = ["t_us", "x", "y", "p", *cols]
        f.attrs["columns"] = np.array(names, dtype=h5py.string_dtype())
        for k, v in {"t_us": ev.t, "x": ev.x, "y": ev.y, "p": ev.p, **cols}.items():
            f[k] = v.astype(np.float32) if k in FLOAT32_COLUMNS else v
    new = tmp_path / "v2.h5"
    with FlowH5Writer(new, 240, 180, "pca") as w:
        w.append(ev, cols)
    _same(read_flow_file(old), read_flow_file(new), float32_in_b=False)
    # a packed column shorter or longer than its mask, a mask that is gone, a newer layout
    for name, edit, message in (
            ("short.h5", lambda f: f["vx"].resize((f["vx"].shape[0] - 3,)),
             r"packed column vx ends at value 997, but valid marks more rows"),
            ("long.h5", lambda f: f["vy"].resize((f["vy"].shape[0] + 3,)),
             r"packed column vy has 1003 values, but valid marks 1000 rows"),
            ("nomask.h5", lambda f: f["vx"].attrs.modify("rows_where", "masks/vx"),
             r"packed column vx: its mask 'masks/vx'"),
            ("v9.h5", lambda f: f.attrs.modify("pcaflow_flow_file", 9),
             r"layout 9 is not one this pcaflow reads")):
        bad = tmp_path / name
        bad.write_bytes(new.read_bytes())
        with h5py.File(bad, "a") as f:
            edit(f)
        with pytest.raises(EventFileError, match=message):
            read_flow_file(bad)
        with pytest.raises(EventFileError, match=message):
            for _ in iter_flow_file(bad, chunk_rows=999):
                pass


def test_h5_reads_files_of_any_blosc_codec(tmp_path, monkeypatch):
    """The writer's codec (Blosc/lz4 + bit shuffle) is stored in each dataset's filter, so a
    file written with another (Blosc/zstd + byte shuffle, the earlier default) reads the same."""
    import hdf5plugin
    from pcaflow.datasets.formats import flow_file_h5
    ev, cols = _synthetic_chunk(0, 20_000)
    lz4 = tmp_path / "lz4.h5"
    with FlowH5Writer(lz4, 240, 180, "pca") as w:
        w.append(ev, cols)
    monkeypatch.setattr(flow_file_h5, "_compression", lambda: dict(
        hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)))
    zstd = tmp_path / "zstd.h5"
    with FlowH5Writer(zstd, 240, 180, "pca") as w:
        w.append(ev, cols)
    with h5py.File(lz4) as a, h5py.File(zstd) as b:
        assert a["vx"]._filters != b["vx"]._filters
    _same(read_flow_file(zstd), read_flow_file(lz4), float32_in_b=False)


def test_pack_kernels_agree_with_numpy():
    from pcaflow.datasets.formats.flow_file_h5 import _pack_defined, _pack_where
    rng = np.random.default_rng(3)
    n = 5000
    mask = rng.random(n) < 0.2
    v = np.where(mask, rng.normal(size=n) * 1e3, np.nan)
    v[np.flatnonzero(mask)[:5]] = [np.nan, np.inf, -np.inf, 0.0, -0.0]   # kept where marked
    ref = rng.integers(0, 10**15, n)
    tv = np.where(mask, ref - rng.integers(1, 10**4, n), ref)
    none = np.empty(0, np.int64)
    for values, fill, dtype in ((v, none, np.float32), (v, none, np.float64), (tv, ref, np.int64)):
        out = np.empty(n, dtype)
        k, bad = _pack_where(values, mask, fill, out)
        assert (k, bad) == (mask.sum(), -1)
        np.testing.assert_array_equal(out[:k], values[mask].astype(dtype))
        # the first row outside the mask that breaks the fill is found
        rows = np.flatnonzero(~mask)[[7, 40]]
        broken = values.copy()
        broken[rows] = 1 if fill.size else 2.5
        assert _pack_where(broken, mask, fill, out)[1] == rows[0]
    w = rng.normal(size=n)
    w[rng.random(n) < 0.7] = np.nan
    w[:3] = [np.inf, -np.inf, np.nan]
    out, m = np.empty(n, np.float32), np.empty(n, np.bool_)
    k = _pack_defined(w, out, m)
    np.testing.assert_array_equal(m, ~np.isnan(w))
    np.testing.assert_array_equal(out[:k], w[~np.isnan(w)].astype(np.float32))
