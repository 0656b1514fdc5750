"""Atomic outputs: temporaries removed on every exit path, leftovers of killed runs cleaned up by
the next run, live temporaries of other processes left alone, directory outputs whole."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from pcaflow import atomic
from pcaflow.errors import ConfigError


def _age(path, seconds=60):
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_exception_leaves_nothing(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_open(target) as f:
            f.write("new")
            raise RuntimeError("boom")
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["out.txt"]


def test_leftovers_of_a_killed_run_are_removed_with_a_note(tmp_path, capsys):
    part = tmp_path / ".out.txt.abcd1234.part"
    cols = tmp_path / ".flowcols.abcd1234"
    part.write_text("partial")
    cols.mkdir()
    (cols / "t_us").write_bytes(b"x")
    for p in (part, cols):
        _age(p)
    with atomic.atomic_open(tmp_path / "out.txt") as f:
        f.write("new")
    with atomic.scratch_dir(tmp_path, ".flowcols."):
        pass
    err = capsys.readouterr().err
    assert not part.exists() and not cols.exists()
    assert err.count("left behind by an interrupted run") == 2
    assert sorted(os.listdir(tmp_path)) == ["out.txt"]


def test_a_live_or_fresh_temporary_is_left_alone(tmp_path):
    live_code = textwrap.dedent(f"""
        import sys, time
        from pcaflow.atomic import atomic_open
        with atomic_open({str(tmp_path / 'out.txt')!r}) as f:
            print("ready", flush=True)
            time.sleep(30)
    """)
    proc = subprocess.Popen([sys.executable, "-c", live_code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        (live,) = tmp_path.glob(".out.txt.*.part")
        _age(live)  # old but locked: another process is writing it
        fresh = tmp_path / ".out.txt.zzzz9999.part"
        fresh.write_text("just created, not locked yet")
        assert atomic.remove_leftovers(tmp_path, atomic._part_patterns("out.txt")) == []
        assert live.exists() and fresh.exists()
    finally:
        proc.kill()
        proc.wait()
    # killed: its lock is gone, so the next writer removes it
    with atomic.atomic_open(tmp_path / "out.txt") as f:
        f.write("x")
    assert not live.exists()


def test_atomic_dir_replaces_an_earlier_output_and_refuses_a_foreign_folder(tmp_path):
    out = tmp_path / "report"
    with atomic.atomic_dir(out, marker="errors.json") as d:
        (d / "errors.json").write_text("1")
        assert not out.exists()  # nothing under the final name until it is complete
    with atomic.atomic_dir(out, marker="errors.json") as d:
        (d / "errors.json").write_text("2")
    assert (out / "errors.json").read_text() == "2"
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(ConfigError, match="not an earlier pcaflow output"):
        with atomic.atomic_dir(foreign, marker="errors.json"):
            pass
    assert (foreign / "thesis.tex").exists()
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_dir(out, marker="errors.json") as d:
            (d / "errors.json").write_text("3")
            raise KeyboardInterrupt
    assert (out / "errors.json").read_text() == "2"
    assert sorted(os.listdir(tmp_path)) == ["mine", "report"]


def test_two_writers_of_one_path_last_rename_wins_complete(tmp_path):
    code = textwrap.dedent("""
        import sys
        from pcaflow.atomic import atomic_open
        for k in range(200):
            with atomic_open(sys.argv[1]) as f:
                f.write(sys.argv[2] * 100_000)
    """)
    target = tmp_path / "shared.txt"
    procs = [subprocess.Popen([sys.executable, "-c", code, str(target), c]) for c in "ab"]
    seen = set()
    while any(p.poll() is None for p in procs):
        if target.exists():
            text = target.read_text()
            assert len(text) == 100_000 and len(set(text)) == 1  # always one whole file
            seen.add(text[0])
    assert all(p.returncode == 0 for p in procs)
    assert sorted(os.listdir(tmp_path)) == ["shared.txt"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_flow_removes_temporaries(shared_data, tmp_path, sig):
    """SIGTERM / SIGINT in the middle of ``pcaflow flow``: exit 128+sig, no temporaries left."""
    seq = shared_data / "ecd_windows" / "boxes_rotation"
    out = tmp_path / "f.npz"
    proc = subprocess.Popen([sys.executable, "-m", "pcaflow.apps.cli", "flow", str(seq),
                             "--out", str(out), "--chunk-events", "500"],
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".*")) and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:  # finished before the signal arrived: a complete file
        assert out.exists()
    else:
        assert proc.returncode == 128 + sig, err
        assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
