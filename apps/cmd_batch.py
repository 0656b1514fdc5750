"""``pcaflow batch SPEC.toml --out DIR``: a grid of flow / VO / evaluation jobs on Ray."""

from __future__ import annotations

import sys

from pcaflow.apps.common import add_verbosity_options, quiet
from pcaflow.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "batch", help="run sequences x configurations x tasks (flow, vo, eval) on Ray, with "
        "an aggregate report",
        description="Run every job of SPEC.toml (sequences, a base configuration with a "
        "parameter grid, tasks flow / vo / eval; see docs/batch.md) on Ray: a local instance "
        "with the machine's cores, or a cluster (--address). Outputs go to "
        "DIR/<sequence>/<config-hash>/ with the configuration used and a status file; a "
        "re-run skips the jobs already done; a failing job is recorded and the others go on. "
        "Writes DIR/report.md, report.html and report.csv. Needs the cluster extra: "
        "pip install 'pcaflow[cluster]'.")
    p.add_argument("spec", help="batch specification, TOML")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--address", default=None, help="join a running Ray cluster: 'auto' (the "
                   "one started on this node by 'ray start') or ray://HOST:PORT (default: start "
                   "a local Ray instance)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local instance "
                   "(default: the machine's cores; ignored with --address)")
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from pcaflow.batch import load_spec, run_batch
    if args.num_cpus is not None and args.num_cpus <= 0:
        raise ConfigError(f"--num-cpus must be a positive integer, got {args.num_cpus}")
    spec = load_spec(args.spec)
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError("pcaflow batch needs Ray: pip install 'pcaflow[cluster]'") from None
    kw = {"progress": False, "log": lambda msg: None} if quiet(args) else {}
    result = run_batch(spec, args.out, address=args.address, num_cpus=args.num_cpus, **kw)
    if result["failed"] and quiet(args):   # the one thing --quiet still says: what failed
        print(f"pcaflow: error: batch: {result['failed']} job(s) failed; their errors are in "
              f"{result['report']}", file=sys.stderr)
    return 1 if result["failed"] else 0
