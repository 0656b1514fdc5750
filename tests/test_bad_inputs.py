"""Every corrupt file of ``../shared/data/bad`` ends in one clean line naming file and position.

Each case goes through what a user runs: ``open_sequence`` plus a full read (as ``pcaflow
info`` does), or ``--config`` loading; and once through the real CLI in a subprocess, which
must print exactly one line on stderr and exit with status 2.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pcaflow.errors import ConfigError, FileFormatError

# file -> (what must be named as the position, a word of the message)
CASES = {
    "hdf5_bad_object_header.h5": ("HDF5 object /", "corrupt"),
    "hdf5_bad_symbol_table.h5": ("HDF5 object /", "corrupt"),
    "hdf5_attr_off_end.h5": ("HDF5 object /events", "attributes"),
    "ecd_zip_bad_deflate/events.zip": ("byte 0 of zip member events.txt", "corrupt"),
    # refused before the decoder panics on the non-ASCII byte of its stream description
    "aedat4_decoder_panic.aedat4": ("byte 1024 (IOHeader stream description)", "non-ASCII"),
    "ecd_time_overflow/events.txt": ("line 1", "12 integer digits"),
    "ros2_multiline_error/ros2_db3": ("metadata.yaml", "malformed database schema"),
}


@pytest.fixture(scope="module")
def bad(shared_data):
    folder = shared_data / "bad"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    return folder


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_file_is_one_clean_line(bad, name):
    from pcaflow.datasets import open_sequence
    from pcaflow.datasets.info import sequence_info

    position, word = CASES[name]
    with pytest.raises(FileFormatError) as info:
        sequence_info(open_sequence(bad / name))
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 500
    assert str(bad / name) in msg and position in info.value.position and word in msg
    # the original exception is chained where a library raised one
    assert info.value.__cause__ is not None or "12 integer digits" in msg or "non-ASCII" in msg


def test_config_not_utf8(bad):
    from pcaflow.config import load_toml

    with pytest.raises(ConfigError, match=r"config_not_utf8\.toml, line 6 \(byte 94\): not UTF-8"):
        load_toml(bad / "config_not_utf8.toml")


@pytest.mark.parametrize("argv", [["info", "aedat4_decoder_panic.aedat4"],
                                  ["info", "ros2_multiline_error/ros2_db3"],
                                  ["info", "ecd_time_overflow"],
                                  ["flow", "ecd_time_overflow", "--out", "{tmp}/f.npz",
                                   "--config", "config_not_utf8.toml"]])
def test_cli_prints_one_line(bad, argv, tmp_path):
    args = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    r = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *args], cwd=bad,
                       capture_output=True, text=True, timeout=120,
                       env={**os.environ, "RUST_BACKTRACE": "1"})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pcaflow: error: "), r.stderr
    assert not list(tmp_path.iterdir())
