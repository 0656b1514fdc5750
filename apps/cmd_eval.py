"""``pcaflow eval REF EST --report DIR``: trajectory errors against motion capture.

Reference first, as ``evo_ape REF EST``; ``--ref`` / ``--est`` name them instead."""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(sub) -> None:
    from pcaflow.apps.common import add_verbosity_options
    from pcaflow.vo.align import MAX_ALIGN_ROT_SIGMA_DEG, ON_DEGENERATE
    p = sub.add_parser("eval", help="trajectory errors (ATE, RPE, drift) of an estimate against "
                       "ground truth, with an HTML/Markdown report",
                       description="Arguments in evo's order: the reference (ground truth) "
                       "first, then the estimate (or name them: --ref, --est). Associate the estimated trajectory (TUM) with ground truth "
                       "by timestamp, align them (Umeyama Sim(3) by default), and report ATE "
                       "RMSE, rotation error, RPE over fixed time deltas and over "
                       "sub-trajectories of 10-50 % of the path length, and the mean position "
                       "error as a percentage of distance travelled. Ground truth: TUM, ECD "
                       "groundtruth.txt (or its directory), EuRoC CSV, OptiTrack Motive CSV, Vicon "
                       "CSV, or a bag with geometry_msgs/PoseStamped.")
    p.add_argument("paths", nargs="*", metavar="REF EST",
                   help="the reference (ground-truth trajectory or sequence directory), then the "
                        "estimated trajectory (TUM: t tx ty tz qx qy qz qw, t in s)")
    p.add_argument("--ref", default=None, help="the reference, instead of the first positional")
    p.add_argument("--est", default=None, help="the estimate, instead of the second positional")
    p.add_argument("--report", metavar="DIR", help="write report.md, report.html, errors.json and figures here")
    p.add_argument("--align", default="sim3", choices=["sim3", "se3", "posyaw", "none"],
                   help="alignment before the errors (default: %(default)s; posyaw for visual-inertial runs)")
    p.add_argument("--n-align", type=int, default=None, help="align on the first N poses only (default: all)")
    p.add_argument("--max-diff-ms", type=float, default=10.0, help="association tolerance (default: %(default)s ms)")
    p.add_argument("--offset-ms", type=float, default=0.0, help="added to the estimate's times (default: %(default)s ms)")
    p.add_argument("--estimate-offset", action="store_true", help="estimate the time offset first "
                   "(angular-velocity correlation) and use it")
    p.add_argument("--rpe-delta", type=float, default=1.0, help="RPE time delta, s (default: %(default)s)")
    p.add_argument("--max-align-sigma-deg", type=float, default=MAX_ALIGN_ROT_SIGMA_DEG,
                   metavar="DEG", help="an alignment whose rotation the positions determine "
                   "only to more than this (1 sigma, degrees) is degenerate: too short a path or "
                   "too little motion across its main direction (default: %(default)s)")
    p.add_argument("--on-degenerate", default="origin", choices=list(ON_DEGENERATE),
                   help="what a degenerate alignment gets: origin = align the first pose instead "
                   "(evo's --align_origin; for sim3 its rotation with scale and translation "
                   "fitted to the positions, for posyaw its position and yaw), keep = keep it "
                   "with the warning, error = stop (default: %(default)s)")
    p.add_argument("--gt-format", default=None, help="ground-truth format, if detection is wrong "
                   "(tum, ecd, euroc, motive, vicon, bag)")
    p.add_argument("--gt-t0", type=float, default=None, help="for Motive/Vicon exports: time of their "
                   "first frame in the recording's time base, s")
    p.add_argument("--gt-body", default=None, help="rigid body name in a mocap export")
    add_verbosity_options(p)
    p.set_defaults(run=run)


def ref_and_est(args) -> tuple[str, str]:
    """REF and EST from the positionals and ``--ref`` / ``--est``; ConfigError when one is
    missing, given twice, or when they look swapped (the estimate is a directory: a sequence)."""
    import os
    from pcaflow.errors import ConfigError
    pos = list(args.paths)
    ref = args.ref if args.ref is not None else (pos.pop(0) if pos else None)
    est = args.est if args.est is not None else (pos.pop(0) if pos else None)
    if pos:
        raise ConfigError(f"eval takes REF EST (or --ref / --est); extra arguments: {' '.join(pos)}")
    if ref is None or est is None:
        raise ConfigError("eval needs the reference and the estimate: pcaflow eval REF EST "
                          "(evo's order) or --ref REF --est EST")
    if os.path.isdir(est) and not os.path.isdir(ref):
        raise ConfigError(f"the estimate {est} is a directory (a sequence's ground truth?) and "
                          f"the reference {ref} a file: they look swapped; the order is REF EST, "
                          f"as evo_ape: pcaflow eval {est} {ref}")
    return ref, est


def run(args) -> int:
    from pcaflow.apps.common import note
    from pcaflow.datasets.formats.trajectory_io import read_tum
    from pcaflow.datasets.registry import read_trajectory
    from pcaflow.vo.trajectory_metrics import evaluate_trajectory

    ref_path, est_path = ref_and_est(args)
    est = read_tum(est_path)
    gt = read_trajectory(ref_path, fmt=args.gt_format, body=args.gt_body,
                         t0_us=None if args.gt_t0 is None else int(round(args.gt_t0 * 1e6)))
    offset_us = int(round(args.offset_ms * 1000))
    if args.estimate_offset:
        from pcaflow.vo.handeye import estimate_time_offset
        off = estimate_time_offset(est, gt, center_us=offset_us)
        offset_us = off.offset_us
        note(args, f"estimated time offset: {off.offset_us / 1000:.3f} ms")
    e = evaluate_trajectory(est, gt, align=args.align, n_align=args.n_align,
                            max_diff_us=int(round(args.max_diff_ms * 1000)), offset_us=offset_us,
                            rpe_delta_s=args.rpe_delta, max_align_rot_sigma_deg=args.max_align_sigma_deg,
                            on_degenerate=args.on_degenerate)
    for w in e.warnings:
        note(args, f"pcaflow: warning: {w}")
    from pcaflow.apps.eval_report import error_summary, write_report
    summary = error_summary(e) if not args.report else write_report(
        e, Path(args.report), title="pcaflow trajectory evaluation", est_path=est_path, gt_path=ref_path,
        gt=gt)
    for k, v in summary.items():
        if k == "rpe_segments":
            for s in v:
                name = f"rpe_over_{s['length_m']:g}m"
                print(f"{name:<40} {s['trans_percent_median']:.6g} % of length, "
                      f"{s['rot_deg_per_m_median']:.6g} deg/m (medians of {s['pairs']} pairs)")
        elif k == "alignment_warning":
            continue
        else:
            print(f"{k:<40} {v:.6g}" if isinstance(v, float) else f"{k:<40} {v}")
    if args.report:
        note(args, f"report: {Path(args.report).resolve() / 'report.html'}")
    return 0
