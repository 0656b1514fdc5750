"""``pcaflow demo [OUTDIR]``: the main job on the built-in simulated sequence."""

from __future__ import annotations

from pathlib import Path

from pcaflow.apps.common import Progress, add_verbosity_options, quiet


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="simulate the built-in sequence, run flow and visual "
                       "odometry on it, evaluate both, and print where the report is",
                       description="The main job end to end on the built-in simulated sequence "
                       "(checkerboard plane, 6-DoF motion, 2 s, 240x180, with IMU): simulate it "
                       "into an ECD directory, run PCA flow and visual odometry in one pass, "
                       "evaluate flow and lifetimes against the simulator's per-event ground "
                       "truth and the trajectory against its poses, and write a report "
                       "(report.md, eval/report.html).")
    p.add_argument("outdir", nargs="?", default="demo_out", help="output directory (default: %(default)s)")
    p.add_argument("--duration", type=float, default=2.0, help="seconds to simulate (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (default: %(default)s)")
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from pcaflow.apps.demo import run_demo
    out = Path(args.outdir)
    q = quiet(args)
    kw = {"log": lambda msg: None} if q else {}
    report = run_demo(out, duration_s=args.duration, seed=args.seed,
                      progress_factory=lambda label, total=None: Progress(
                          label, fraction=total == 1.0, quiet=q), **kw)
    if not q:
        print(f"demo outputs in {out.resolve()}")
        print(f"report: {report.resolve()}")
    return 0
