"""``pcaflow vo SEQUENCE --out traj.txt``: visual odometry on per-event flow."""

from __future__ import annotations

import contextlib
import csv
import sys
from pathlib import Path

from pcaflow.apps.common import (Progress, add_calibration_option, add_reader_options,
                                 add_verbosity_options, event_total, note, quiet, reader_options,
                                 report_repairs, with_calibration)
from pcaflow.apps.options_cli import add_options_arguments, overrides_from_args
from pcaflow.config import apply_overrides, load_toml, to_toml
from pcaflow.errors import ConfigError


#: Lifetime-sharpened event images ``vo`` keeps for the report (``OUT.images.npz``), at windows
#: spread evenly over the run.
KEYFRAME_IMAGES = 6


def write_keyframe_images(path: str, snaps) -> None:
    """``OUT.images.npz``: ``k`` (n,) window indices, ``t_us`` (n,) image times (the windows'
    last microsecond), ``images`` (n, height, width) float32 lifetime-sharpened event images,
    ``n_drawn`` (n,) events drawn in each; read by ``eval --report``."""
    from pcaflow.atomic import atomic_path
    import numpy as np
    ks = sorted(snaps.images)
    ims = [snaps.images[k] for k in ks]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, k=np.array(ks, np.int64),
                                t_us=np.array([im.t_us for im in ims], np.int64),
                                images=np.stack([im.image for im in ims]) if ims
                                else np.zeros((0, 0, 0), np.float32),
                                n_drawn=np.array([im.n_drawn for im in ims], np.int64))


def add_parser(sub) -> None:
    from pcaflow.vo.pipeline import default_vo_options
    p = sub.add_parser(
        "vo", help="visual odometry: estimated camera trajectory (TUM) from per-event flow",
        description="Per-event PCA flow in normalized camera coordinates feeds a flow-based "
        "ego-motion estimator over windows whose boundaries are keyframes; relative poses over "
        "several baselines are fused in a GTSAM pose graph; with an IMU in the sequence, "
        "preintegrated IMU factors give metric scale and gravity. Writes the camera trajectory "
        "in TUM format (t tx ty tz qx qy qz qw; t in s; pose of the camera in the sequence's "
        "world frame when it has ground truth to anchor the first keyframe), the configuration "
        "beside it (OUT.toml), per-window velocities (OUT.windows.csv) and, with an IMU, the "
        "visual-only trajectory (OUT.visual.txt). Monocular without IMU: off from the truth by "
        "one global scale.")
    p.add_argument("sequence", help="ECD directory or any readable sequence with a calibration "
                   "(its own, or --calib)")
    p.add_argument("--out", required=True, help="output trajectory, TUM text")
    p.add_argument("--config", metavar="FILE.toml", help="options from TOML (tables [vo], "
                   "[egomotion], [pca], [refractory], [activity]); command-line options override it")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording: trajectory "
                   "and camera frustum over time, ground truth, lifetime-sharpened event images, flow")
    add_reader_options(p)
    add_calibration_option(p)
    add_verbosity_options(p, config=True)
    add_options_arguments(p, default_vo_options())
    p.set_defaults(run=run)


def run(args) -> int:
    from pcaflow.atomic import atomic_open
    from pcaflow.datasets.registry import open_sequence
    from pcaflow.datasets.formats.trajectory_io import write_tum
    from pcaflow.vo.pipeline import default_vo_options, run_vo

    out = Path(args.out)
    toml = load_toml(args.config) if args.config else {}
    cli = overrides_from_args(args)
    # the flow method decides which option components exist: take it from the command line,
    # else the file, then build that method's defaults and apply both on top
    method = (cli.get("vo", {}).get("flow_method") or toml.get("vo", {}).get("flow_method")
              or default_vo_options()["vo"].flow_method)
    try:
        cfg = default_vo_options(method)
    except ConfigError as exc:
        raise ConfigError(f"vo.flow_method: {exc}") from None
    cfg = apply_overrides(cfg, toml, source=args.config or "")
    cfg = apply_overrides(cfg, cli, source="command line")
    seq = with_calibration(open_sequence(args.sequence, **reader_options(args)), args)
    header = f"pcaflow vo {args.sequence}"
    if args.verbose:
        print(to_toml(cfg, header=header), file=sys.stderr)
    bar = Progress("vo", total=event_total(seq.events), quiet=quiet(args))
    from pcaflow.vo.event_image import KeyframeSnapshots
    snaps = KeyframeSnapshots(max_images=KEYFRAME_IMAGES)
    with contextlib.ExitStack() as stack:
        flow_hooks, window_hooks = [snaps.add], [lambda k, t_end_us, est: snaps.window(k, t_end_us)]
        rec = None
        if args.rerun:
            from pcaflow.vo.event_image import LifetimeImageBuilder
            from pcaflow.vo.rerun_bridge import VoRecording
            rec = stack.enter_context(VoRecording(args.rerun, seq.camera))
            builder = LifetimeImageBuilder(seq.events.width, seq.events.height)
            last = {}

            def rerun_flow(chunk):
                f = chunk.flow
                builder.add(chunk.events, f.vx, f.vy, f.lifetime_s, f.valid)
                last["chunk"] = chunk

            def rerun_window(k, t_end_us, est):
                T = t_end_us - 1          # the window is [start, end): every event <= T is in
                rec.log_image(T, builder.image_at(T).image)
                ev, f = last["chunk"].events, last["chunk"].flow
                ok = f.valid & (ev.t <= T) & (ev.t > T - cfg["vo"].window_us)
                rec.log_flow(T, ev.x[ok], ev.y[ok], f.vx[ok], f.vy[ok])
            flow_hooks.append(rerun_flow)
            window_hooks.append(rerun_window)

        def on_flow(chunk):
            for hook in flow_hooks:
                hook(chunk)

        def on_window(k, t_end_us, est):
            for hook in window_hooks:
                hook(k, t_end_us, est)
        result = run_vo(seq, cfg, progress=bar, on_flow=on_flow, on_window=on_window)
        bar.close()
        if rec is not None:
            rec.log_trajectories(result.trajectory, seq.groundtruth)
    write_tum(out, result.trajectory)
    with atomic_open(str(out) + ".toml") as f:
        f.write(to_toml(result.options, header=header))
    with atomic_open(str(out) + ".windows.csv", newline="") as f:
        w = csv.writer(f)
        w.writerow(["k", "t_start_us", "t_end_us", "flow_events", "valid", "reason", "model",
                    "wx_rad_s", "wy_rad_s", "wz_rad_s", "vx_units_s", "vy_units_s", "vz_units_s", "inliers"])
        for r in result.windows:
            w.writerow([r.k, r.t_start_us, r.t_end_us, r.n_flow_events, int(r.valid), r.reason, r.model,
                        *(f"{a:.6g}" for a in r.omega_rad_s), *(f"{a:.6g}" for a in r.v_units_s), r.n_inliers])
    write_keyframe_images(str(out) + ".images.npz", snaps)
    if result.imu is not None:
        write_tum(out.with_suffix(".visual.txt"), result.visual.as_trajectory())
        note(args, f"IMU fused: metric scale {result.imu.scale:.4f} ± {result.imu.scale_std:.4f} m "
                   f"per visual unit")
    if result.scene_model is not None:
        chosen, ratio, n = result.scene_model
        note(args, f"scene model: {chosen} (solver auto: planar / general residual ratio "
                   f"{ratio:.2f} over {n} probe windows, general from "
                   f"{cfg['vo'].scene_model_ratio:g})")
    if result.scene_check:
        note(args, f"scene model checked: {result.scene_check}")
    if result.imu is None:
        note(args, f"IMU not fused: {result.imu_status}")
    if cfg["vo"].gyro_prior_sigma_rad_s > 0 and (seq.imu is None or not len(seq.imu)):
        note(args, "pcaflow: warning: vo.gyro_prior_sigma_rad_s is set but the sequence has no "
                   "IMU: the general windows were solved without a gyro prior")
    elif cfg["vo"].gyro_prior_sigma_rad_s > 0 and result.solver != "general":
        note(args, f"vo.gyro_prior_sigma_rad_s applies to the general solver only; this run used "
                   f"the {result.solver} one")
    if result.chi2_ratio > cfg["vo"].max_chi2_ratio:
        note(args, f"pcaflow: warning: the windows' relative poses disagree with each other "
                   f"{result.chi2_ratio:.1f}x more than their covariances allow (median over "
                   f"the pose graph's {len(result.measurements)} measurements; about 1 when "
                   f"consistent; vo.max_chi2_ratio {cfg['vo'].max_chi2_ratio:g}): the "
                   f"{result.solver} solver's motions are not reliable on this recording")
    report_repairs(seq.events, args)
    models: dict = {}
    for r in result.windows:
        models[r.model] = models.get(r.model, 0) + 1
    if models.get("slowed"):
        note(args, f"{models['slowed']} windows slowed: fewer than "
                   f"{cfg['vo'].min_rate_share:.0%} of the events of the window before them "
                   f"that was measured, so their motion is its motion scaled down (about zero: "
                   f"the camera at rest; vo.min_rate_share sets the share)")
    note(args, f"wrote {out}: {len(result.trajectory)} keyframes from {result.n_events:,} events; "
          f"{sum(r.valid for r in result.windows)} of {len(result.windows)} windows measured "
          f"(models: " + ", ".join(f"{k} {v}" for k, v in sorted(models.items())) + "), "
          f"{result.degenerate} with a stand-in translation (the previous one, scaled where "
          f"the window slowed)"
          + (f"; rerun recording {args.rerun}" if args.rerun else ""))
    return 0
