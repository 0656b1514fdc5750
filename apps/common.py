"""Helpers shared by the subcommands: the reader options, verbosity, notes and progress."""

from __future__ import annotations

import argparse
import os
import sys

from pcaflow.errors import ConfigError


def add_reader_options(p: argparse.ArgumentParser) -> None:
    """Options every command that reads events accepts."""
    g = p.add_argument_group("reading events")
    g.add_argument("--sensor", metavar="WxH", default=None,
                   help="sensor size, for formats that do not store it (ECD text defaults to "
                        "240x180, MATLAB .mat to 128x128) or to override the file's")
    g.add_argument("--sort", action="store_true",
                   help="repair timestamps that go backwards by sorting the whole stream "
                        "(reads it into memory; the number of events moved is reported) "
                        "instead of stopping with an error")
    g.add_argument("--drop-off-sensor", action="store_true",
                   help="drop events outside the sensor (counted and reported) instead of "
                        "stopping with an error")


def reader_options(args) -> dict:
    width = height = None
    if args.sensor:
        try:
            w, h = args.sensor.lower().split("x")
            width, height = int(w), int(h)
        except ValueError:
            raise ConfigError(f"--sensor must look like 240x180, got {args.sensor!r}") from None
        if width <= 0 or height <= 0:
            raise ConfigError(f"--sensor must be positive, got {args.sensor!r}")
    return dict(width=width, height=height, sort=args.sort, drop_off_sensor=args.drop_off_sensor)


def add_calibration_option(p: argparse.ArgumentParser) -> None:
    """``--calib FILE``: the camera calibration for a recording that has none beside it (an
    AEDAT 4 or Prophesee file) or to replace the sequence's own."""
    p.add_argument("--calib", metavar="FILE", default=None,
                   help="camera calibration: ECD calib.txt, Kalibr camchain YAML, ROS "
                        "camera_info YAML or OpenCV FileStorage (docs/formats.md); replaces the "
                        "sequence's own (default: the sequence's, e.g. calib.txt beside it)")


def with_calibration(seq, args):
    """``seq`` with the camera of ``--calib`` (checked against the sensor size) if given."""
    path = getattr(args, "calib", None)
    if not path:
        source = (seq.extra or {}).get("camera_source", "")
        if seq.camera is not None and str(source).startswith("nominal"):
            # a recording without a calibration: say what the reader assumed
            note(args, f"no calibration: the {source} (--calib FILE gives the real one)")
        return seq
    import dataclasses

    from pcaflow.calib.loaders import load_calibration
    camera = load_calibration(path, width=seq.events.width, height=seq.events.height)
    note(args, f"calibration from {path} ({camera.width}x{camera.height}, {camera.distortion})")
    return dataclasses.replace(seq, camera=camera)


def add_verbosity_options(p: argparse.ArgumentParser, config: bool = False) -> None:
    """``--quiet`` (no progress, no notes: only errors) and, for commands with a configuration,
    ``--verbose`` (also print the configuration used)."""
    g = p.add_argument_group("output on the terminal")
    m = g.add_mutually_exclusive_group()
    m.add_argument("-q", "--quiet", action="store_true",
                   help="print nothing but errors (no progress bar, no notes); outputs are "
                        "written as usual")
    if config:
        m.add_argument("-v", "--verbose", action="store_true",
                       help="also print the whole configuration used (the TOML saved beside the "
                            "output) before running")


def quiet(args) -> bool:
    return bool(getattr(args, "quiet", False))


def note(args, msg: str) -> None:
    """A note for the user on stderr (stdout stays for data), unless ``--quiet``."""
    if not quiet(args):
        print(msg, file=sys.stderr)


def report_repairs(source, args=None) -> None:
    """Print counted repairs and skipped records of a consumed source to stderr (not with
    ``--quiet``)."""
    if args is not None and quiet(args):
        return
    for k, v in {**source.repairs, **{f"skipped {k}": v for k, v in source.skipped.items()}}.items():
        if v:
            print(f"pcaflow: {k.replace('_', ' ')}: {v}", file=sys.stderr)


def event_total(source) -> int | None:
    """How many events ``source`` holds, for a progress bar's total: the count its header gives
    (HDF5, MATLAB), else an estimate from the file size (fixed 8-byte
    Prophesee ``.dat`` records; ECD text: the size over the mean line length of its first
    64 kB), else None (the bar then counts without a total)."""
    n = getattr(source, "n_events", None)
    if isinstance(n, int) and n >= 0:
        return n
    path = getattr(source, "path", None)
    try:
        size = os.path.getsize(path) if path and os.path.isfile(path) else 0
    except OSError:
        return None
    low = (path or "").lower()
    if size and low.endswith(".dat"):
        return size // 8
    if size and low.endswith(".txt"):
        with open(path, "rb") as f:
            head = f.read(1 << 16)
        lines = head.count(b"\n")
        return int(size * lines / len(head)) if lines else None
    return None


def _bar_width() -> dict:
    """tqdm's size options: follow the terminal, or 80 x 24 where it reports 0 x 0 (a
    pseudo-terminal nobody sized: tqdm would take 0 rows and hide the bar)."""
    try:
        cols = os.get_terminal_size(sys.stderr.fileno()).columns
    except (OSError, ValueError):
        cols = 0
    return {"dynamic_ncols": True} if cols > 0 else {"ncols": 80, "nrows": 24}


class Progress:
    """A progress bar on stderr (tqdm): with a total, the bar, %, ETA and rate (events/s);
    without one, the count and rate.

    Callable with the amount done so far (``progress(events_done)``, as the library's
    ``progress=`` callbacks are). Off when stderr is not a terminal (``enabled=None``), with
    ``quiet`` or ``enabled=False``. An estimated total that turns out too small is raised to
    the count reached. ``fraction=True`` takes fractions 0..1 and shows percent.
    """

    def __init__(self, label: str, total: float | None = None, unit: str = "events",
                 enabled: bool | None = None, quiet: bool = False, fraction: bool = False):
        from tqdm import tqdm
        self.enabled = (sys.stderr.isatty() if enabled is None else enabled) and not quiet
        self._scale = 100.0 if fraction else 1.0
        if fraction:
            total, unit = 100.0, "%"
        fmt = ("{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]" if fraction else None)
        self._bar = tqdm(total=total or None, desc=label, unit=" " + unit.lstrip() if not fraction else unit,
                         unit_scale=not fraction, file=sys.stderr, disable=not self.enabled,
                         mininterval=0.2, leave=True, **_bar_width(),
                         **({"bar_format": fmt} if fmt else {}))

    def __call__(self, value: float) -> None:
        if not self.enabled:
            return
        value = value * self._scale
        if self._bar.total and value > self._bar.total:
            self._bar.total = value
        self._bar.update(value - self._bar.n)

    def close(self) -> None:
        self._bar.close()


class Steps:
    """"k of N" on stderr for evaluations and benchmarks made of N steps.

    Callable as ``steps(k, n, what)`` when step ``k`` (0-based) of ``n`` starts, the way the
    ``progress=`` callbacks of :func:`run_vo_eval`, :func:`run_flow_eval` and the benchmarks
    call it: a tqdm bar "label: k of N | what [elapsed<remaining]". :meth:`log` prints a line
    (to stdout, as before) above the bar. Off when stderr is not a terminal, or ``quiet``.
    """

    def __init__(self, label: str, quiet: bool = False, enabled: bool | None = None):
        self.label = label
        self.enabled = (sys.stderr.isatty() if enabled is None else enabled) and not quiet
        self._bar = None

    def __call__(self, k: int, n: int, what: str = "") -> None:
        if not self.enabled:
            return
        from tqdm import tqdm
        if self._bar is None:
            self._bar = tqdm(total=n, desc=self.label, file=sys.stderr, **_bar_width(),
                             bar_format="{desc}: {n_fmt} of {total_fmt}{postfix} |{bar}| "
                                        "[{elapsed}<{remaining}]")
        self._bar.total = n
        self._bar.set_postfix_str(what, refresh=False)
        self._bar.update(k - self._bar.n)
        self._bar.refresh()          # steps are seconds apart: show each one

    def log(self, msg: str) -> None:
        if self._bar is not None:
            from tqdm import tqdm
            with tqdm.external_write_mode(file=sys.stderr):
                print(msg, flush=True)
        else:
            print(msg, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.update(self._bar.total - self._bar.n)
            self._bar.close()
