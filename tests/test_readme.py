"""The README's quick tour, run as written (on short simulated inputs) in a temporary folder."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

#: end-to-end runs of several seconds each: not in the fast lane (pytest -m "not slow")
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]

#: Commands that take minutes (they regenerate the results docs, benchmark or start Ray): only
#: their --help is run.
LONG = {"flow-eval": "writes out/results/flow.md (minutes; make docs regenerates the docs')",
        "vo-eval": "writes out/results/vo.md (minutes; make docs regenerates the docs')",
        "real-eval": "writes out/results/real.md (seconds; make docs regenerates the docs')",
        "bench": "benchmarks take 20-60 s each",
        "batch": "needs a spec file and starts Ray"}

#: Seconds of simulation for the commands that take --duration (the tour's 2 s take minutes).
SHORT_S = "0.3"


def quick_tour() -> list[list[str]]:
    """The ``pcaflow ...`` lines of the quick tour's sh block, comments stripped."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## A quick tour of the CLI", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    out = []
    for line in block.splitlines():
        words = shlex.split(line, comments=True)
        if words and words[0] == "pcaflow":
            assert "|" not in words, f"a shell pipeline in the tour: {line}"
            out.append(words)
    return out


def test_tour_activates_the_environment_and_writes_under_out():
    text = (ROOT / "README.md").read_text().split("## A quick tour of the CLI", 1)[1]
    assert ". .venv/bin/activate" in text
    ignored = (ROOT / ".gitignore").read_text().split()
    assert "out/" in ignored and "/demo_out/" in ignored
    for words in quick_tour():
        for w in words[2:]:
            if w.endswith((".h5", ".npz", ".txt", ".rrd")) and not w.startswith("../"):
                assert w.startswith("out/"), f"{' '.join(words)} writes {w} outside out/"


def _short(words: list[str]) -> list[str]:
    """The same command on a short input: only --duration and the paths are rewritten."""
    words = list(words)
    if "--duration" in words:
        words[words.index("--duration") + 1] = SHORT_S
    elif words[1] == "demo":
        words += ["--duration", SHORT_S]
    return [str(ROOT.parent / w[3:]) if w.startswith("../") else w for w in words]


def test_quick_tour_runs_as_written(tmp_path, shared_data):
    tour = quick_tour()
    names = [w[1] for w in tour]
    for needed in ("info", "convert", "simulate", "flow", "vo", "eval", "demo", *LONG):
        assert needed in names, f"the tour has no `pcaflow {needed}`"
    for words in tour:
        cmd = [sys.executable, "-m", "pcaflow.apps.cli"]
        if words[1] in LONG:        # too long for a test (see LONG): its help must work
            args = [words[1], "--help"]
        else:
            args = _short(words)[1:]
        res = subprocess.run(cmd + args, cwd=tmp_path, capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 0, f"`{' '.join(words)}` failed: {res.stderr[-2000:]}"
    for made in ("out/evt3.h5", "out/flow.npz", "out/flow.npz.toml", "out/traj.txt",
                 "out/traj.txt.toml", "out/report/report.html", "out/demo/report.md"):
        assert (tmp_path / made).is_file(), made
