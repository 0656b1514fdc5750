"""``pcaflow bench {io,flow,vo,batch,simulate}``: speed and memory benchmarks (medians of several
runs)."""

from __future__ import annotations

import datetime
import importlib
import inspect
from pathlib import Path

from pcaflow.apps.common import Steps, add_verbosity_options, quiet


BENCHES = {
    "io": ("pcaflow.apps.bench_io", "bench_text_parse",
           "ECD text parse rate, and peak RSS while streaming a large events.txt"),
    "flow": ("pcaflow.apps.bench_flow", "bench_flow",
             "us/event of every flow method in one process (medians, ratios to PCA), peak "
             "RSS of `pcaflow flow` on a 50 M-event file, and `pcaflow flow` end to end "
             "(events/s, pinned to one core) from ECD text and HDF5, small and large, and at "
             "1280x720 from HDF5 and Prophesee RAW EVT 3.0"),
    "vo": ("pcaflow.apps.bench_vo", "bench_vo",
           "the whole VO pipeline (read, filter, flow, ego-motion, fusion) against real time: "
           "visual and visual-inertial, and the general scene model on the boxes scene"),
    "batch": ("pcaflow.apps.bench_batch", "bench_batch",
              "pcaflow batch with 2 workers against 1 on 6 sequences x 2 configurations "
              "(sequences of 2 s and of 6 s) "
              "(speed-up, jobs/s, events/s), and its overhead per job against a plain loop"),
    "simulate": ("pcaflow.apps.bench_simulate", "bench_simulate",
                 "pcaflow simulate at 1280x720 (imx636): events/s and peak RSS at two durations"),
}


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="speed and memory benchmarks",
                       description="Run a benchmark and print medians of several runs measured "
                       "in one process, with a line describing the machine. " +
                       "; ".join(f"'{k}': {v[2]}" for k, v in BENCHES.items()) + ".")
    p.add_argument("which", choices=sorted(BENCHES), help="which benchmark")
    p.add_argument("--record", metavar="FILE.md", default=None,
                   help="append the results, with machine and date, to this Markdown file "
                        "(e.g. docs/benchmarks.md)")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    module, func, _ = BENCHES[args.which]
    fn = getattr(importlib.import_module(module), func)
    lines: list[str] = []
    steps = Steps(f"bench {args.which}", quiet=quiet(args))

    def log(msg: str) -> None:
        steps.log(msg)
        lines.append(msg)

    kwargs = {"log": log}
    if "progress" in inspect.signature(fn).parameters:
        kwargs["progress"] = steps
    if args.quick:
        kwargs.update(QUICK.get(args.which, {}))
    result = fn(**kwargs)
    steps.close()
    if args.record:
        path = Path(args.record)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(f"\n### `pcaflow bench {args.which}` — {datetime.date.today()}\n\n")
            f.write(f"Machine: {result['environment']}\n\n")
            for line in lines:
                f.write(f"- {line}\n")
        print(f"recorded in {path}")
    return 0


QUICK = {"io": {"size_mb": 20, "repeats": 3, "rss_size_mb": 0, "aedat2_events": 1_000_000},
         "flow": {"duration_s": 0.2, "repeats": 2, "memory_events": 0},
         "vo": {"duration_s": 0.4, "repeats": 1},
         "batch": {"n_sequences": 2, "durations_s": (0.3,), "repeats": 1},
         "simulate": {"durations_s": (0.01, 0.02)}}
