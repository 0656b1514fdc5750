"""The real CLI in a subprocess: help texts, errors as one line, info and convert."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pcaflow.apps.cli import COMMANDS
from pcaflow.datasets import read_events


def pcaflow(*args, check=True):
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                         capture_output=True, text=True, timeout=600)
    if check and res.returncode != 0:
        raise AssertionError(f"exit {res.returncode}: {res.stderr}")
    return res


def test_help_lists_every_command():
    out = pcaflow("--help").stdout
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_help(name):
    res = pcaflow(name, "--help")
    assert "usage: pcaflow " + name in res.stdout and len(res.stdout) > 200


def test_user_error_is_one_line_without_traceback(tmp_path):
    bad = tmp_path / "events.txt"
    bad.write_text("0.1 1 2 1\n0.2 oops\n")
    res = pcaflow("info", bad, check=False)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert res.stderr.strip().startswith("pcaflow: error:") and "line 2" in res.stderr
    res = pcaflow("convert", bad, tmp_path / "out.xyz", check=False)
    assert res.returncode == 2 and "cannot write" in res.stderr


def test_info_on_real_window(shared_data):
    res = pcaflow("info", shared_data / "ecd_windows" / "boxes_translation", "--json")
    info = json.loads(res.stdout)
    assert info["events"] == 30000 and info["sensor"] == "240x180" and info["calibration"]
    assert info["t_first_us"] > 0  # time keeps its base
    assert 0 < info["positive_fraction"] < 1 and info["peak_rate_ev_s"] >= info["mean_rate_ev_s"]


@pytest.mark.parametrize("times_us", [
    list(range(0, 5_500, 5)),                                   # 5.5 ms: shorter than a bin
    [0] * 500 + [15_000] * 500,                                 # 1.5 bins, events at both ends
    list(range(0, 1_000_000, 100)) + [1_000_000 + i for i in range(3_000)]])  # a burst at the end
def test_info_peak_rate_is_never_below_the_mean(tmp_path, times_us):
    import numpy as np
    from pcaflow.datasets.events import EventArray
    from pcaflow.datasets.formats.hdf5 import write_h5
    n = len(times_us)
    write_h5(tmp_path / "e.h5", EventArray.from_arrays(np.array(times_us) + 10**6, np.zeros(n),
                                                       np.zeros(n), np.ones(n), 4, 4))
    info = json.loads(pcaflow("info", tmp_path / "e.h5", "--json").stdout)
    assert info["peak_rate_ev_s"] >= info["mean_rate_ev_s"] * (1 - 1e-12)
    assert 0 < info["peak_window_s"] <= 0.010
    if times_us[-1] < 10_000:
        assert info["peak_rate_ev_s"] == pytest.approx(info["mean_rate_ev_s"])
    if times_us[-1] > 1_000_000:        # the 3 ms burst of 1 M ev/s shows in its 10 ms bin
        assert info["peak_rate_ev_s"] > 2.5e5


def test_convert_text_round_trip(shared_data, tmp_path):
    src = shared_data / "ecd_windows" / "poster_rotation" / "events.txt"
    out = tmp_path / "copy.txt"
    pcaflow("convert", src, out)
    assert read_events(out).equals(read_events(src))


@pytest.mark.slow
def test_convert_text_to_h5_and_back_is_lossless(shared_data, tmp_path):
    src = shared_data / "ecd_windows" / "dynamic_translation" / "events.txt"
    pcaflow("convert", src, tmp_path / "e.h5")
    pcaflow("convert", tmp_path / "e.h5", tmp_path / "back.txt")
    # lossless at the container's resolution (1 us); the dataset's own text has CRLF line ends
    # and float-printing noise below the microsecond (32.886658999), which is not information
    assert read_events(tmp_path / "back.txt").equals(read_events(src))
    again = tmp_path / "again.txt"
    pcaflow("convert", tmp_path / "back.txt", tmp_path / "e2.h5")
    pcaflow("convert", tmp_path / "e2.h5", again)
    assert again.read_bytes() == (tmp_path / "back.txt").read_bytes()  # our text: byte-exact


@pytest.mark.parametrize("rel, extra, events", [
    ("prophesee/evt3_sample.raw", ["--sensor", "1280x720"], 219596),
    ("prophesee/evt2_sample.raw", ["--sensor", "640x480"], 539481),
    ("aedat4/davis346.aedat4", [], 117667),
    ("lifetime/stripes.mat", [], 340394),
])
def test_info_on_every_real_format(shared_data, rel, extra, events):
    info = json.loads(pcaflow("info", shared_data / rel, "--json", *extra).stdout)
    assert info["events"] == events and info["duration_s"] > 0


def test_raw_without_sensor_size_is_a_clear_error(shared_data, tmp_path):
    # a header that names an unknown plugin and no size: one line asking for --sensor
    raw = (shared_data / "prophesee" / "evt3_sample.raw").read_bytes()
    assert b"hal_plugin_gen41_evk3" in raw
    bad = tmp_path / "unknown_plugin.raw"
    raw = raw.replace(b"hal_plugin_gen41_evk3", b"hal_plugin_unknown_x", 1)
    bad.write_bytes(raw.replace(b"system_ID 48", b"system_ID 99", 1))
    res = pcaflow("info", bad, check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "unknown_plugin.raw" in res.stderr
    assert "--sensor" in res.stderr


@pytest.mark.slow
@pytest.mark.parametrize("which", ["io", "flow", "vo"])
def test_bench_quick_runs_and_records(tmp_path, which):
    rec = tmp_path / "bench.md"
    res = pcaflow("bench", which, "--quick", "--record", rec)
    text = rec.read_text()
    assert f"pcaflow bench {which}" in text and "Machine:" in text and "cores" in text
    assert res.stdout.count("\n") >= 2
    if which == "vo":
        assert "visual-inertial" in text and "general scene model" in text and "boxes" in text


def test_progress_shows_total_percent_eta_and_rate(capsys):
    from pcaflow.apps.common import Progress, Steps
    bar = Progress("flow pca", total=1000, enabled=True)
    bar(400)
    bar(1200)                      # an estimated total that was too small grows
    bar.close()
    err = capsys.readouterr().err
    assert "flow pca" in err and "100%" in err and "events/s" in err and "1.20k/1.20k" in err
    steps = Steps("vo-eval", enabled=True)
    steps(0, 18, "6dof seed 0")
    steps(3, 18, "6dof seed 3")
    steps.close()
    err = capsys.readouterr().err
    assert "vo-eval: 3 of 18, 6dof seed 3" in err and "18 of 18" in err
    # off when stderr is not a terminal (as under pytest) and with quiet
    for bar in (Progress("x", total=10), Progress("x", total=10, enabled=True, quiet=True)):
        bar(5)
        bar.close()
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("name", ["flow", "vo", "eval"])
def test_help_teaches_without_markup(name):
    import re
    out = pcaflow(name, "--help").stdout
    assert "``" not in out and ":func:" not in out and ":class:" not in out and "%%" not in out
    # no option whose help only repeats its name ("--vo-window-us  window us (default ...)")
    for m in re.finditer(r"--([a-z][a-z-]*)(?: [A-Z]+(?: \[[A-Z]+ \.\.\.\])?)?\s+(.+?) \(default", out):
        words = m.group(1).split("-")
        assert m.group(2).strip().lower() not in (" ".join(words), " ".join(words[1:])), m.group(0)
    if name == "vo":
        assert "keyframe spacing and ego-motion window, µs (default: 20000)" in " ".join(out.split())


def test_unknown_option_shows_the_commands_usage():
    res = pcaflow("flow", "seq", "--out", "x.npz", "--bogus", check=False)
    assert res.returncode == 2 and "usage: pcaflow flow" in res.stderr and "--bogus" in res.stderr


def _on_a_terminal(*args, size=(24, 100)):
    """Run the CLI with stderr on a pseudo-terminal of ``size`` (rows, columns; 0 x 0 as an
    unsized one); returns (exit code, what the terminal showed, stdout)."""
    import fcntl
    import os
    import pty
    import struct
    import termios
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", *size, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    out, shown = proc.communicate(timeout=600)[0], b""
    while True:
        try:
            data = os.read(master, 1 << 16)
        except OSError:
            break
        if not data:
            break
        shown += data
    os.close(master)
    return proc.returncode, shown.decode("utf-8", "replace"), out


@pytest.mark.parametrize("size", [(24, 100), (0, 0)])
def test_convert_to_h5_shows_a_bar_on_a_terminal_only(shared_data, tmp_path, size):
    src = shared_data / "ecd_mocap" / "shapes_rotation_2s"
    code, shown, _ = _on_a_terminal("convert", src, tmp_path / "a.h5", size=size)
    assert code == 0 and "converting: 100%" in shown and "20.0k/20.0k" in shown
    assert "events/s" in shown and "wrote" in shown
    code, shown, _ = _on_a_terminal("convert", src, tmp_path / "b.h5", "--quiet", size=size)
    assert code == 0 and shown == ""
    res = pcaflow("convert", src, tmp_path / "c.h5", "--compression", "blosc")
    assert "converting" not in res.stderr and res.stderr.startswith("wrote")
