"""Fast CLI start: ``pcaflow --help`` and ``pcaflow info`` import only what they use."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from pcaflow.apps import cli

HEAVY = ("numba", "gtsam", "rerun", "matplotlib", "scipy.spatial", "scipy.stats", "cv2")


def imported_by(argv: list[str]) -> set[str]:
    """Top-level names in sys.modules after ``pcaflow argv`` ran in a fresh interpreter."""
    code = ("import json, sys\n"
            "from pcaflow.apps.cli import main\n"
            "try:\n"
            f"    main({argv!r})\n"
            "except SystemExit:\n"
            "    pass\n"
            "print('\\n' + json.dumps(sorted(sys.modules)))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return set(json.loads(res.stdout.strip().splitlines()[-1]))


def loaded(modules: set[str], name: str) -> bool:
    return name in modules or any(m.startswith(name + ".") for m in modules)


def test_help_imports_no_command_and_no_heavy_library():
    mods = imported_by(["--help"])
    assert not [h for h in HEAVY if loaded(mods, h)]
    assert not [m for m in mods if m.startswith("pcaflow.apps.cmd_")]
    assert not loaded(mods, "pcaflow.flow") and not loaded(mods, "pcaflow.vo")


def test_info_imports_no_gtsam_rerun_matplotlib(shared_data):
    mods = imported_by(["info", str(shared_data / "ecd_windows" / "shapes_translation")])
    assert "pcaflow.apps.cmd_info" in mods
    assert not [h for h in ("gtsam", "rerun", "matplotlib", "scipy.spatial", "pcaflow.vo",
                            "pcaflow.flow") if loaded(mods, h)]


def test_listed_help_is_each_commands_own():
    full = cli.build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    own = {a.dest: a.help for a in sub._choices_actions}
    assert own == {name: help_line for name, (_, help_line) in cli.COMMANDS.items()}


@pytest.mark.parametrize("argv", [["--version"], ["info", "--help"]])
def test_help_and_version_still_work(argv):
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *argv], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.startswith(("pcaflow ", "usage: pcaflow info"))


def test_unknown_command_lists_the_commands():
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "nope"], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 2 and "invalid choice: 'nope'" in res.stderr
    assert all(name in res.stderr for name in cli.COMMANDS)


def test_command_of():
    assert cli.command_of(["--version"]) is None
    assert cli.command_of(["flow", "seq", "--method", "pca"]) == "flow"
    assert cli.command_of(["--help"]) is None and cli.command_of([]) is None
