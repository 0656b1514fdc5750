"""Generated command-line options take their types from the dataclass annotations."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from typing import Literal, Optional

import pytest

from pcaflow.apps.options_cli import add_options_arguments, argument_kind, overrides_from_args
from pcaflow.config import load_toml
from pcaflow.flow.estimator import default_options


@dataclasses.dataclass(frozen=True)
class Sample:
    """Every kind of field the generator handles."""

    count: int | None = None              #: an optional integer
    gain: Optional[float] = None          #: an optional float (typing.Optional)
    scale: float = 1                      #: a float whose default is written as an int
    name: str | None = None
    on: bool = True
    sizes: tuple[int, ...] = (3, 5)
    centre: tuple[float, float] = (0.0, 0.0)
    loss: Literal["huber", "cauchy"] = "huber"


def parse(*argv, components=None):
    p = argparse.ArgumentParser(exit_on_error=False)
    add_options_arguments(p, components or {"s": Sample()})
    return overrides_from_args(p.parse_args(list(argv)))


def test_types_come_from_the_annotations_not_the_defaults():
    got = parse("--s-count", "2", "--s-gain", "1.5", "--s-scale", "2", "--s-name", "x",
                "--no-s-on", "--s-sizes", "3", "5", "7", "--s-centre", "1", "2.5",
                "--s-loss", "cauchy")["s"]
    assert got == {"count": 2, "gain": 1.5, "scale": 2.0, "name": "x", "on": False,
                   "sizes": (3, 5, 7), "centre": (1.0, 2.5), "loss": "cauchy"}
    assert type(got["count"]) is int and type(got["gain"]) is float and type(got["scale"]) is float
    assert parse() == {}                    # nothing given, nothing overridden


@pytest.mark.parametrize("argv", [("--s-count", "2.5"), ("--s-gain", "fast"),
                                  ("--s-centre", "1"), ("--s-loss", "l2")])
def test_values_of_the_wrong_type_are_argparse_errors(argv, capsys):
    with pytest.raises((SystemExit, argparse.ArgumentError)):
        parse(*argv)


def test_argument_kinds():
    assert argument_kind(int | None, None).type is int
    assert argument_kind(Optional[float], None).type is float
    assert argument_kind(bool, True).kind == "bool"
    assert argument_kind(tuple[float, ...], ()).nargs == "+"
    assert argument_kind(tuple[int, int, int], (1, 2, 3)).nargs == 3
    assert argument_kind(int | float, 1).type is float
    # no annotation: the default's type, as before
    assert argument_kind(None, 3).type is int and argument_kind(None, None).type is str
    assert argument_kind(None, (1.0, 2.0)).kind == "tuple"


def test_the_issues_examples_on_the_real_components():
    from pcaflow.vo.pipeline import default_vo_options
    comps = {**default_options("pca-levels"), "egomotion": default_vo_options()["egomotion"]}
    got = parse("--levels-min-valid-levels", "2", "--egomotion-robust-k", "1.5",
                components=comps)
    assert got == {"levels": {"min_valid_levels": 2}, "egomotion": {"robust_k": 1.5}}


def test_cli_accepts_min_valid_levels(shared_data, tmp_path):
    seq = shared_data / "ecd_windows" / "shapes_translation"
    out = tmp_path / "f.npz"
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "flow", str(seq), "--method",
                          "pca-levels", "--levels-min-valid-levels", "2", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    saved = load_toml(out.with_name(out.name + ".toml"))
    assert saved["levels"]["min_valid_levels"] == 2
    bad = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "flow", str(seq), "--method",
                          "pca-levels", "--levels-min-valid-levels", "9", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "min_valid_levels" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
