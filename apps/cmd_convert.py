"""``pcaflow convert IN OUT``: any readable event file to ECD text or HDF5."""

from __future__ import annotations

from pcaflow.apps.common import (Progress, add_reader_options, add_verbosity_options, event_total,
                                 note, quiet, reader_options, report_repairs)
from pcaflow.datasets.convert import OUTPUTS, convert
from pcaflow.datasets.registry import SUPPORTED


def add_parser(sub) -> None:
    outs = ", ".join(f"{k} -> {v}" for k, v in OUTPUTS.items())
    p = sub.add_parser("convert", help="convert an event file to ECD text (.txt) or HDF5 (.h5)",
                       description=f"Stream the events of IN into OUT; the suffix of OUT decides "
                       f"the format ({outs}). OUT is written atomically: an interrupted run "
                       f"leaves no partial file under its name. Readable: {SUPPORTED}.")
    p.add_argument("input", help="event file or sequence directory")
    p.add_argument("output", help="output file (.txt or .h5)")
    add_reader_options(p)
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from pcaflow.datasets.registry import open_events
    total = None if quiet(args) else event_total(open_events(args.input, **reader_options(args)))
    bar = Progress("converting", total=total, quiet=quiet(args))
    src = convert(args.input, args.output, progress=bar, **reader_options(args))
    bar.close()
    report_repairs(src, args)
    note(args, f"wrote {args.output}")
    return 0
