"""``pcaflow flow SEQUENCE --method M --out FILE.npz``: per-event flow and lifetime."""

from __future__ import annotations

import sys
from pathlib import Path

from pcaflow.apps.common import (Progress, event_total, add_calibration_option, add_reader_options,
                                 add_verbosity_options, note, quiet, with_calibration,
                                 reader_options, report_repairs)
from pcaflow.apps.options_cli import add_options_arguments, flag, overrides_from_args
from pcaflow.config import apply_overrides, load_toml, to_toml
from pcaflow.errors import ConfigError
from pcaflow.flow.estimator import METHODS

METHOD_HELP = {
    "pca": "PCA plane fit with filtering (paper Algorithm 1)",
    "pca-weighted": "PCA with the weighted 'active flow' regularization (eq. 13)",
    "pca-levels": "PCA averaged over neighbourhoods 5, 7, 9 (Algorithm 2)",
    "plane": "local plane fitting with iterative outlier rejection (Benosman et al. 2013)",
    "plane-sg": "local plane fitting with a Savitzky-Golay filter (Rueckauer & Delbruck 2016)",
    "lk": "event-based Lucas-Kanade (Benosman et al. 2012)",
}


def _components_by_method() -> dict[str, dict]:
    from pcaflow.flow.run import default_options
    return {m: default_options(m) for m in METHODS}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "flow", help="per-event optical flow and lifetime (flow-only mode for debugging)",
        description="Estimate per-event normal flow (px/s) and lifetime (s) with one of the "
        "methods below and write them to a flow file (.npz, or .h5: compressed) with one row per "
        "input event, in input order "
        "(t_us, x, y, p, vx, vy, lifetime_s, valid, reason; vx_n, vy_n with a calibration). "
        "Methods: " + "; ".join(f"{k}: {v}" for k, v in METHOD_HELP.items()) + ". Every "
        "parameter of a method is an option below; --config reads them from TOML (tables named "
        "like the option groups), and the configuration used is saved beside the output as "
        "FILE.npz.toml.")
    p.add_argument("sequence", help="ECD directory or any readable event file")
    p.add_argument("--method", default=None, choices=METHODS,
                   help="flow method (default: the [run] method of --config, else pca)")
    p.add_argument("--out", required=True, help="output .npz, or .h5 (HDF5: compressed "
                   "columns, flow as float32; see docs/formats.md)")
    p.add_argument("--config", metavar="FILE.toml", help="options from a TOML file (command-line "
                   "options override it)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording: events, "
                   "subsampled flow arrows coloured by direction, lifetimes")
    p.add_argument("--chunk-events", type=int, default=1_000_000,
                   help="events per processing chunk (does not change the result; default: %(default)s)")
    p.add_argument("--no-calibration", action="store_true",
                   help="do not add normalized-coordinate flow even if the sequence has a calibration")
    add_reader_options(p)
    add_calibration_option(p)
    add_verbosity_options(p, config=True)
    comps = _components_by_method()
    union: dict[str, object] = {}
    used_by: dict[str, list[str]] = {}
    for m, cs in comps.items():
        for name, opts in cs.items():
            union.setdefault(name, opts)
            used_by.setdefault(name, []).append(m)
    add_options_arguments(p, union, note={k: "methods: " + ", ".join(v) for k, v in used_by.items()})
    p.set_defaults(run=run)


#: Keys of the ``[run]`` table that flow saves beside its output: what was run, not options.
RUN_KEYS = ("method", "sequence")


def resolve_options(method: str | None, config_path: str | None, cli: dict) -> tuple[str, dict]:
    """The method (``--method``, else the file's ``[run] method``, else pca) and its options:
    its defaults, then the TOML file, then command-line overrides. A file saved by a previous
    run (``FILE.npz.toml``, with its ``[run]`` table) is read as is."""
    from pcaflow.flow.run import default_options
    toml = load_toml(config_path) if config_path else {}
    run_table = toml.pop("run", {})
    extra = sorted(set(run_table) - set(RUN_KEYS))
    if extra:
        raise ConfigError(f"{config_path}: [run] has unknown keys {', '.join(extra)}; expected "
                          f"{', '.join(RUN_KEYS)}")
    file_method = run_table.get("method")
    if file_method is not None and file_method not in METHODS:
        raise ConfigError(f"{config_path}: [run] method must be one of {', '.join(METHODS)}, got "
                          f"{file_method!r}")
    method = method or file_method or "pca"
    opts = default_options(method)
    if toml:
        opts = apply_overrides(opts, toml, source=config_path)
    unknown = {c for c in cli if c not in opts}
    if unknown:
        flags = [flag(c, f) for c in sorted(unknown) for f in cli[c]]
        raise ConfigError(f"{', '.join(flags)} do not apply to --method {method}")
    return method, apply_overrides(opts, cli, source="command line")


def run(args) -> int:
    from pcaflow.datasets.formats.flow_file import SUFFIXES, open_flow_writer
    from pcaflow.datasets.registry import open_sequence
    from pcaflow.flow.run import run_flow

    out = Path(args.out)
    if out.suffix.lower() not in SUFFIXES:
        raise ConfigError(f"--out must end in .npz or .h5 (compressed, float32 flow), got {out}")
    method, options = resolve_options(args.method, args.config, overrides_from_args(args))
    seq = with_calibration(open_sequence(args.sequence, **reader_options(args)), args)
    camera = None if args.no_calibration else seq.camera
    src = seq.events
    header = f"pcaflow flow --method {method} {args.sequence}"
    config_text = to_toml({"run": {"method": method, "sequence": str(args.sequence)}, **options},
                          header=header)
    if args.verbose:
        print(config_text, file=sys.stderr)
    import contextlib
    rec = None
    bar = Progress(f"flow {method}", total=event_total(src), quiet=quiet(args))
    n_valid = 0
    with contextlib.ExitStack() as stack:
        if args.rerun:
            from pcaflow.vo.rerun_bridge import FlowRecording
            rec = stack.enter_context(FlowRecording(args.rerun))
        hint = src.count_bound() if out.suffix.lower() == ".npz" else None
        w = stack.enter_context(open_flow_writer(out, src.width, src.height, method, hint))
        for chunk in run_flow(src, method, options=options, camera=camera,
                              chunk_events=args.chunk_events, progress=bar):
            w.append(chunk.events, chunk.columns())
            n_valid += int(chunk.flow.valid.sum())
            if rec is not None:
                rec.log_chunk(chunk)
        n = w.rows
    bar.close()
    from pcaflow.atomic import atomic_open
    with atomic_open(str(out) + ".toml") as f:
        f.write(config_text)
    report_repairs(src, args)
    share = n_valid / n if n else 0.0
    note(args, f"wrote {out}: {n:,} events, {n_valid:,} with flow ({100 * share:.1f} %)"
          + (f"; rerun recording {args.rerun}" if rec is not None else ""))
    return 0
