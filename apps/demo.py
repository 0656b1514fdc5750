"""The demo pipeline: simulate, flow + VO, evaluate, report (``pcaflow demo``)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from pcaflow.config import to_toml
from pcaflow.atomic import atomic_open
from pcaflow.datasets.formats.flow_file import FlowFileWriter
from pcaflow.datasets.registry import open_sequence
from pcaflow.datasets.sim.simulator import read_groundtruth_flow, run_simulation
from pcaflow.flow.chunk import FlowChunk
from pcaflow.flow.estimator import with_normalized_flow
from pcaflow.flow.metrics import flow_errors, lifetime_errors
from pcaflow.apps.eval_report import write_report
from pcaflow.datasets.formats.trajectory_io import write_tum
from pcaflow.vo.pipeline import default_vo_options, run_vo
from pcaflow.vo.trajectory_metrics import evaluate_trajectory


def run_demo(outdir: Path, duration_s: float = 2.0, seed: int = 0, progress_factory=None,
             log=lambda msg: print(msg, file=sys.stderr)) -> Path:
    """Simulate, run flow and VO in one pass (the flow file is written as VO reads it),
    evaluate both against the simulator's ground truth, write the report; returns its path."""
    outdir = Path(outdir)
    seq_dir = outdir / "sequence"
    bar = progress_factory("simulating", 1.0) if progress_factory else None
    run_simulation(seq_dir, scene="checkerboard", motion="6dof", duration_s=duration_s, seed=seed,
                   progress=bar)
    if bar:
        bar.close()
    log(f"simulated sequence: {seq_dir}")
    seq = open_sequence(seq_dir)
    cfg = default_vo_options("pca")
    flow_path = outdir / "flow_pca.npz"
    traj_path = outdir / "trajectory.txt"
    bar = progress_factory("flow + vo") if progress_factory else None
    with FlowFileWriter(flow_path, seq.events.width, seq.events.height, "pca",
                        rows_hint=seq.events.count_bound()) as w:
        def write_flow(chunk):
            flow = with_normalized_flow(chunk.flow, chunk.events, seq.camera)
            w.append(chunk.events, FlowChunk(chunk.events, flow, chunk.method).columns())
        result = run_vo(seq, cfg, progress=bar, on_flow=write_flow)
    if bar:
        bar.close()
    write_tum(traj_path, result.trajectory)
    with atomic_open(str(traj_path) + ".toml") as f:
        f.write(to_toml(result.options, header=f"pcaflow demo: vo on {seq_dir}"))
    if result.imu is not None:
        write_tum(outdir / "trajectory.visual.txt", result.visual.as_trajectory())
    log(f"flow: {flow_path}")
    log(f"trajectory: {traj_path} ({result.degenerate} of {len(result.windows)} windows degenerate; "
        f"IMU: {result.imu_status})")
    errs = {}
    # visual-only: one global scale off, so Sim(3); visual-inertial: metric, no alignment (the
    # first keyframe is anchored at the ground truth). Rotation is given without alignment for
    # both: a Sim(3) rotation fitted to positions of a short path adds degrees of its own.
    variants = [("visual-only, ATE after Sim(3)", result.visual.as_trajectory(), "sim3")]
    if result.imu is not None:
        variants.append(("visual-inertial (metric), no alignment", result.trajectory, "none"))
    anchored = {}
    for name, traj, align in variants:
        errs[name] = evaluate_trajectory(traj, seq.groundtruth, align=align, rpe_delta_s=0.2)
        anchored[name] = evaluate_trajectory(traj, seq.groundtruth, align="none", rpe_delta_s=0.2)
        if align == "none":
            errs[name + " (Sim(3) scale check)"] = evaluate_trajectory(traj, seq.groundtruth, align="sim3",
                                                                       rpe_delta_s=0.2)
    eval_dir = outdir / "eval"
    main_name = variants[-1][0]
    write_report(errs[main_name], eval_dir, title=f"pcaflow demo: {main_name}",
                 est_path=str(traj_path), gt_path=str(seq_dir / "groundtruth.txt"))

    with np.load(flow_path) as z:
        flow = {k: z[k] for k in ("t_us", "vx", "vy", "lifetime_s", "valid")}
    gt = read_groundtruth_flow(seq_dir / "groundtruth_flow.npz")
    if not np.array_equal(gt["t_us"], flow["t_us"]):
        raise RuntimeError("ground truth and flow rows differ")  # a bug, not a user error
    sig = flow["valid"] & ~gt["is_noise"]
    en = flow_errors(flow["vx"], flow["vy"], sig, gt["normal_flow_px_s"][:, 0], gt["normal_flow_px_s"][:, 1])
    ef = flow_errors(flow["vx"], flow["vy"], sig, gt["flow_px_s"][:, 0], gt["flow_px_s"][:, 1])
    le = lifetime_errors(flow["lifetime_s"], sig, gt["lifetime_s"])
    report = outdir / "report.md"
    lines = [
        "# pcaflow demo report", "",
        f"Sequence: simulated checkerboard, 6-DoF motion, {duration_s} s, seed {seed}: `{seq_dir}` "
        f"({len(flow['t_us']):,} events).", "",
        f"Flow: PCA with filtering (`{flow_path.name}`, options in `{flow_path.name}.toml`).", "",
        "| against | events compared | coverage | AEPE px/s | rel. AEPE | rel. magnitude | AAE ° | median AAE ° |",
        "|---|---|---|---|---|---|---|---|",
        f"| normal flow | {en.n:,} | {en.coverage:.3f} | {en.aepe_px_s:.1f} | {en.rel_aepe:.3f} | {en.rel_magnitude:.3f} | {en.aae_deg:.2f} | {en.median_aae_deg:.2f} |",
        f"| full flow | {ef.n:,} | {ef.coverage:.3f} | {ef.aepe_px_s:.1f} | {ef.rel_aepe:.3f} | {ef.rel_magnitude:.3f} | {ef.aae_deg:.2f} | {ef.median_aae_deg:.2f} |",
        "",
        f"Lifetime: median relative error {le['median_rel']:.3f} over {le['n']:,} events.", "",
        "## Visual odometry", "",
        f"Trajectory: `{traj_path.name}` ({len(result.trajectory)} keyframes every "
        f"{cfg['vo'].window_us / 1000:g} ms; {result.degenerate} of {len(result.windows)} windows "
        f"degenerate; IMU: {result.imu_status}). Full report: `eval/report.html`.", "",
        "| estimate | ATE RMSE (m) | ATE % of path | rotation RMSE (°, no alignment) | alignment scale | path (m) |",
        "|---|---|---|---|---|---|",
    ] + [f"| {n} | {e.ate_trans.rmse:.4f} | {100 * e.ate_trans.rmse / e.path_length_m:.2f} | "
         f"{anchored[n.replace(' (Sim(3) scale check)', '')].ate_rot.rmse:.2f} | {e.alignment.scale:.3f} | "
         f"{e.path_length_m:.3f} |" for n, e in errs.items()] + [""]
    with atomic_open(report) as f:
        f.write("\n".join(lines))
    for line in lines[6:10] + lines[-len(errs) - 3:]:
        log(line)
    return report
