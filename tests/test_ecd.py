"""ECD text reader/writer: kernel vs reference, chunking, real files, bad input."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from naive_ecd import format_line, parse_lines
from pcaflow.datasets import open_events, open_sequence, read_events
from pcaflow.datasets.formats.ecd import format_events_txt, write_events_txt
from pcaflow.datasets.events import EventArray
from pcaflow.errors import CalibrationError, ConfigError, EventFileError

ECD_SEQS = ["boxes_rotation", "boxes_translation", "dynamic_rotation", "dynamic_translation",
            "poster_rotation", "poster_translation", "shapes_translation"]


def _random_events(n, seed=0, t0=1_468_940_145_000_000):
    rng = np.random.default_rng(seed)
    return EventArray.from_arrays(t0 + np.cumsum(rng.integers(0, 40, n)), rng.integers(0, 240, n),
                                  rng.integers(0, 180, n), rng.integers(0, 2, n), 240, 180)


def _as_tuples(ev):
    return list(zip(ev.t.tolist(), ev.x.tolist(), ev.y.tolist(), ev.p.tolist()))


@pytest.mark.parametrize("name", ECD_SEQS)
def test_real_windows_match_reference(shared_data, name):
    path = shared_data / "ecd_windows" / name / "events.txt"
    ev = read_events(path)
    assert len(ev) == 30000
    assert _as_tuples(ev) == parse_lines(path.read_text())
    assert (ev.width, ev.height) == (240, 180)
    assert np.all(np.diff(ev.t) >= 0)


def test_real_sequence_has_calibration(shared_data):
    seq = open_sequence(shared_data / "ecd_windows" / "shapes_translation")
    assert seq.camera is not None and seq.imu is None and seq.groundtruth is None


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-10**12, 10**13), st.integers(0, 239), st.integers(0, 179),
                          st.sampled_from([-1, 1])), max_size=50))
def test_format_matches_reference_and_round_trips(rows):
    ev = EventArray.from_arrays([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows],
                                np.array([r[3] for r in rows], np.int8), 240, 180)
    text = format_events_txt(ev).decode()
    assert text == "".join(format_line(*r) for r in rows)
    assert parse_lines(text) == [tuple(r) for r in rows]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 9), st.integers(0, 999),
                          st.integers(0, 239), st.integers(0, 179), st.integers(0, 1),
                          st.sampled_from([" ", "  ", "\t"]), st.sampled_from(["\n", "\r\n", " \n"])),
                max_size=40))
def test_parser_matches_reference_on_varied_text(tmp_path_factory, rows):
    # decimals of varying length (including 7th-digit rounding), separators, CRLF
    lines = []
    for sec, extra, frac, x, y, p, sep, eol in rows:
        lines.append(f"{sec}.{frac:03d}{extra}{extra}{extra}{extra}{sep}{x}{sep}{y}{sep}{p}{eol}")
    text = "".join(lines)
    path = tmp_path_factory.mktemp("t") / "events.txt"
    path.write_text(text, newline="")
    ev = open_events(path, sort=True).read()  # arbitrary times: compare unsorted content
    ref = sorted(parse_lines(text), key=lambda r: r[0])
    assert sorted(_as_tuples(ev), key=lambda r: r[0]) == ref


@pytest.mark.parametrize("block", [16, 37, 1000, 8 << 20])
def test_result_independent_of_block_size(tmp_path, block):
    ev = _random_events(5000)
    path = tmp_path / "events.txt"
    write_events_txt(path, ev)
    got = open_events(path, block_bytes=block).read()
    assert got.equals(ev)
    # and of the chunk size asked for
    chunks = list(open_events(path).chunks(777))
    assert all(len(c) == 777 for c in chunks[:-1])
    assert EventArray.concatenate(chunks).equals(ev)


def test_zip_and_directory(tmp_path):
    ev = _random_events(2000, seed=3)
    write_events_txt(tmp_path / "events.txt", ev)
    with zipfile.ZipFile(tmp_path / "events.zip", "w", zipfile.ZIP_DEFLATED) as z:
        z.write(tmp_path / "events.txt", "events.txt")
    assert read_events(tmp_path / "events.zip").equals(ev)
    (tmp_path / "events.txt").unlink()
    assert read_events(tmp_path).equals(ev)  # directory with events.zip only


def test_time_windows_cover_fixed_intervals(tmp_path):
    ev = _random_events(20000, seed=5)
    write_events_txt(tmp_path / "events.txt", ev)
    wins = list(open_events(tmp_path / "events.txt").time_windows(1000))
    start = int(ev.t[0])
    assert sum(len(w) for w in wins) == len(ev)
    for k, w in enumerate(wins):
        if len(w):
            assert w.t.min() >= start + 1000 * k and w.t.max() < start + 1000 * (k + 1)


# --- bad input ------------------------------------------------------------------------------

def _write(tmp_path, text, name="events.txt"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


@pytest.mark.parametrize("text, line, what", [
    ("0.1 1 2 1\n0.2 3 4\n", 2, "4 fields"),
    ("0.1 1 2 1\n0.2 3 4 1 5\n", 2, "4 fields"),
    ("0.1 1 2 1\nabc 3 4 1\n", 2, "non-number"),
    ("0.1 1 2 1\n0.2 3 x 1\n", 2, "non-number"),
    ("0.1 1 2 1\n0.2 3 4 7\n", 2, "polarity"),
    ("0.1 1 2 1\n0.2 70000 4 1\n", 2, "out of range"),
    ("0.1 1 2 1\n0.2 3 4 1\n0.3 5", 3, "4 fields"),   # truncated last line
    (b"0.1 1 2 1\n\x00\xff\xfe 1 2 1\n", 2, "non-number"),
])
def test_malformed_lines_name_file_and_line(tmp_path, text, line, what):
    p = _write(tmp_path, text)
    with pytest.raises(EventFileError) as e:
        read_events(p)
    msg = str(e.value)
    assert str(p) in msg and f"line {line}" in msg and what in msg


def test_error_line_is_right_across_blocks(tmp_path):
    good = "".join(f"0.{i:06d} 1 2 1\n" for i in range(1000))
    p = _write(tmp_path, good + "0.5 1 2\n")
    with pytest.raises(EventFileError, match="line 1001"):
        open_events(p, block_bytes=100).read()


def test_backwards_time_is_an_error_unless_sorted(tmp_path):
    p = _write(tmp_path, "0.1 1 2 1\n0.3 1 2 0\n0.2 5 5 1\n0.4 6 6 0\n")
    with pytest.raises(EventFileError, match=r"line 3.*earlier than"):
        read_events(p)
    # also across chunk boundaries
    with pytest.raises(EventFileError, match="earlier than"):
        open_events(p, block_bytes=12).read()
    src = open_events(p, sort=True)
    ev = src.read()
    assert ev.t.tolist() == [100000, 200000, 300000, 400000]
    assert src.repairs["sorted_out_of_order"] == 2


def test_off_sensor_is_an_error_unless_dropped(tmp_path):
    p = _write(tmp_path, "0.1 1 2 1\n0.2 240 2 0\n0.3 5 5 1\n")
    with pytest.raises(EventFileError, match=r"line 2.*outside the 240x180 sensor"):
        read_events(p)
    src = open_events(p, drop_off_sensor=True)
    assert len(src.read()) == 2 and src.repairs["dropped_off_sensor"] == 1
    assert len(read_events(p, width=346, height=260)) == 3


def test_empty_and_comment_only_files_give_no_events(tmp_path):
    assert len(read_events(_write(tmp_path, ""))) == 0
    assert len(read_events(_write(tmp_path, "# header\n\n", "b.txt"))) == 0


def test_missing_and_corrupt_containers(tmp_path):
    with pytest.raises(EventFileError, match="no such"):
        read_events(tmp_path / "nope.txt")
    with pytest.raises(EventFileError, match="neither an Event Camera Dataset"):
        open_sequence(tmp_path)
    bad = _write(tmp_path, b"PK\x03\x04garbage", "events.zip")
    with pytest.raises(EventFileError, match="zip"):
        read_events(bad)


def test_truncated_zip_is_an_error(tmp_path):
    ev = _random_events(20000, seed=7)
    write_events_txt(tmp_path / "events.txt", ev)
    with zipfile.ZipFile(tmp_path / "full.zip", "w", zipfile.ZIP_DEFLATED) as z:
        z.write(tmp_path / "events.txt", "events.txt")
    data = (tmp_path / "full.zip").read_bytes()
    cut = _write(tmp_path, data[: len(data) // 2], "cut.zip")
    with pytest.raises(EventFileError):
        read_events(cut)


def test_writer_is_atomic(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("previous content\n")

    def chunks_then_fail():
        yield _random_events(10)
        raise RuntimeError("interrupted")

    class Failing(type(open_events(_write(tmp_path, "0.1 1 1 1\n", "x.txt")))):
        def _raw_chunks(self):
            return chunks_then_fail()

    with pytest.raises(RuntimeError):
        write_events_txt(target, Failing(tmp_path / "x.txt"))
    assert target.read_text() == "previous content\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out")] == []


def test_malformed_or_missing_calibration(tmp_path):
    from pcaflow.errors import CalibrationError
    ev = _random_events(100)
    write_events_txt(tmp_path / "events.txt", ev)
    seq = open_sequence(tmp_path)
    assert seq.camera is None  # missing calibration is not an error: the sequence has none
    (tmp_path / "calib.txt").write_text("199.0 199.0 120 90 oops 0 0 0 0\n")
    with pytest.raises(CalibrationError, match=r"calib.txt.*line 1"):
        open_sequence(tmp_path)
    (tmp_path / "calib.txt").write_text("199.0 199.0 120\n")
    with pytest.raises(CalibrationError, match="calib.txt"):
        open_sequence(tmp_path)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=300),
                 st.text(alphabet="0123456789 .-\n\r\t#e", max_size=300).map(str.encode)))
def test_any_bytes_decode_or_raise_our_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fuzz") / "events.txt"
    path.write_bytes(data)
    try:
        ev = open_events(path, block_bytes=64).read()
    except EventFileError as exc:
        assert str(path) in str(exc)
    else:
        assert len(ev) <= data.count(b"\n") + 1


# -- calibration of an ECD folder: calib.txt or camchain.yaml --------------------------------
def _fisheye(tmp_path):
    from pcaflow.datasets.sim.simulator import SENSOR_PRESETS

    out = tmp_path / "fish"
    subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(out), "--preset",
                    "davis346", "--duration", "0.01", "--quiet"], check=True)
    return out, SENSOR_PRESETS["davis346"]


def test_a_simulated_fisheye_folder_opens_with_its_camchain(tmp_path):
    """The simulator writes an equidistant lens as camchain.yaml (calib.txt cannot hold it):
    the reader loads it, with the sensor size of its resolution, and info says so."""
    from pcaflow.datasets.info import sequence_info

    out, preset = _fisheye(tmp_path)
    assert (out / "camchain.yaml").is_file() and not (out / "calib.txt").exists()
    seq = open_sequence(out)
    cam = seq.camera
    assert cam is not None and cam.distortion == "equidistant"
    assert cam.dist_coeffs == tuple(preset["dist_coeffs"])
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (preset["fx"], preset["fy"], preset["cx"], preset["cy"])
    assert (seq.events.width, seq.events.height) == (cam.width, cam.height) == (346, 260)
    ev = seq.events.read()
    assert ev.x.max() > 239 and ev.y.max() > 179      # not cut to the 240x180 default
    info = sequence_info(seq)
    assert info["calib_source"] == "camchain.yaml" and info["calib_model"] == "equidistant"
    assert info["sensor_source"] == "camchain.yaml resolution"
    # a size given that the camchain contradicts is refused, naming the file
    with pytest.raises(CalibrationError, match="camchain.yaml.*width is 346 in the file but 240"):
        open_sequence(out, width=240, height=180)
    text = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "info", str(out)],
                          capture_output=True, text=True, check=True).stdout
    assert "(from camchain.yaml)" in text and "not loaded by the reader" not in text
    assert "346x260 (from camchain.yaml resolution)" in text


def test_a_simulated_radtan_folder_opens_at_its_simulated_size(tmp_path):
    """A simulated 640x480 sequence through a radtan lens (calib.txt, no camchain.yaml) opens
    at the size its simulation.toml states, not the ECD's 240x180 default (whose calibration
    check then refused its principal point); a size given that contradicts it is refused."""
    from pcaflow.datasets.info import sequence_info

    out = tmp_path / "vga"
    subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(out), "--preset",
                    "gen3_vga", "--duration", "0.005", "--quiet"], check=True)
    assert (out / "calib.txt").is_file() and not (out / "camchain.yaml").exists()
    seq = open_sequence(out)
    assert (seq.events.width, seq.events.height) == (seq.camera.width, seq.camera.height) == (640, 480)
    ev = seq.events.read()
    assert ev.x.max() > 239 and ev.y.max() > 179
    assert sequence_info(seq)["sensor_source"] == "simulation.toml [simulator] width, height"
    assert open_sequence(out, width=640, height=480).events.width == 640
    with pytest.raises(ConfigError, match=r"sensor 240x180 given, but .*simulation.toml "
                                          r"simulated 640x480"):
        open_sequence(out, width=240, height=180)
    text = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "flow", str(out), "--out",
                           str(tmp_path / "f.npz"), "--quiet"], capture_output=True, text=True)
    assert text.returncode == 0, text.stderr


def test_calib_txt_and_camchain_must_agree(tmp_path):
    from pcaflow.calib import CameraModel, write_ecd_calib
    from pcaflow.datasets.sim.simulator import kalibr_camchain_yaml

    write_events_txt(tmp_path / "events.txt", _random_events(100))
    cam = CameraModel(240, 180, 199.5, 198.25, 120.5, 90.25, "radtan", (-0.3, 0.1, 0.001, -0.002, 0.0))
    write_ecd_calib(tmp_path / "calib.txt", cam)
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain_yaml(cam))
    got = open_sequence(tmp_path).camera             # the same camera twice: fine
    assert got.distortion == "radtan" and np.allclose(got.dist_coeffs[:4], cam.dist_coeffs[:4])
    other = CameraModel(240, 180, 199.5, 198.25, 120.5, 90.25, "radtan", (-0.25, 0.1, 0.001, -0.002))
    (tmp_path / "camchain.yaml").write_text(kalibr_camchain_yaml(other))
    with pytest.raises(CalibrationError, match=r"calib.txt.*disagrees with camchain.yaml"):
        open_sequence(tmp_path)
    (tmp_path / "calib.txt").unlink()
    assert open_sequence(tmp_path).camera.dist_coeffs[0] == -0.25
