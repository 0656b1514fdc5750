"""``pcaflow convert IN OUT``: any readable event file to ECD text or HDF5."""

from __future__ import annotations

from pcaflow.apps.common import (Progress, add_reader_options, add_verbosity_options, event_total,
                                 note, quiet, reader_options, report_repairs)
from pcaflow.datasets.convert import COMPRESSIONS, OUTPUTS, convert
from pcaflow.datasets.registry import SUPPORTED


def add_parser(sub) -> None:
    outs = ", ".join(f"{k} -> {v}" for k, v in OUTPUTS.items())
    p = sub.add_parser("convert", help="convert an event file to ECD text (.txt) or HDF5 (.h5)",
                       description=f"Stream the events of IN into OUT; the suffix of OUT decides "
                       f"the format ({outs}). OUT is written atomically: an interrupted run "
                       f"leaves no partial file under its name. Readable: {SUPPORTED}.")
    p.add_argument("input", help="event file or sequence directory")
    p.add_argument("output", help="output file (.txt or .h5)")
    p.add_argument("--compression", choices=list(COMPRESSIONS), default=None,
                   help="HDF5 compression: gzip = readable by any HDF5 reader (plain h5py, "
                        "MATLAB, HDFView); blosc = Blosc/zstd as DSEC writes it (same size, reads "
                        "faster; a reader needs the hdf5plugin filters: 'import hdf5plugin' "
                        "before h5py opens the file); none = uncompressed, about 3.6x larger. "
                        "ECD text outputs take none of these (default: gzip)")
    add_reader_options(p)
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from pcaflow.datasets.registry import open_events
    total = None if quiet(args) else event_total(open_events(args.input, **reader_options(args)))
    bar = Progress("converting", total=total, quiet=quiet(args))
    src = convert(args.input, args.output, progress=bar, compression=args.compression,
                  **reader_options(args))
    bar.close()
    report_repairs(src, args)
    note(args, f"wrote {args.output}")
    return 0
