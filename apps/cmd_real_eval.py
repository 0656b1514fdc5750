"""``pcaflow real-eval``: VO and flow on the real recordings against motion capture and gyro."""

from __future__ import annotations

from pathlib import Path

from pcaflow.apps.common import Steps, add_verbosity_options, quiet

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def add_parser(sub) -> None:
    p = sub.add_parser("real-eval", help="VO and flow on the real recordings against their motion "
                       "capture and gyro; writes a report (out/results/real.md; make docs: "
                       "docs/results/real.md)",
                       description="Run the default VO (and each solver) on the real ECD "
                       "shapes_rotation window against its motion capture and on the jAER "
                       "IMU_translBoxes recording against its gyro, and every flow method on "
                       "the ECD window against the motion field of the mocap's angular and "
                       "linear velocity; write a Markdown report.")
    p.add_argument("--data", default=str(DEFAULT_DATA),
                   help="folder of the real recordings (default: %(default)s)")
    p.add_argument("--out", default="out/results/real.md", help="report path (default: "
                   "%(default)s, git-ignored; `make docs` writes the tracked docs/results/real.md)")
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from pcaflow.apps.real_report import AEDAT2_IMU, ECD_MOCAP, run_real_eval
    from pcaflow.errors import ConfigError
    data = Path(args.data)
    for rel in (ECD_MOCAP, AEDAT2_IMU):
        if not (data / rel).exists():
            raise ConfigError(f"--data {data}: {rel} is missing (see ../shared/data/README.md)")
    steps = Steps("real-eval", quiet=quiet(args))
    run_real_eval(Path(args.out), data, log=(lambda msg: None) if quiet(args) else steps.log,
                  progress=steps)
    steps.close()
    return 0
