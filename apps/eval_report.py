"""Trajectory-error report (``pcaflow eval``): Markdown + HTML with figures.

Figures: trajectory top (x-y) and side (x-z) views against ground truth, translation and rotation
error over time, RPE box plots per sub-trajectory length.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from pcaflow.atomic import atomic_dir, atomic_open, atomic_path
from pcaflow.vo.trajectory_metrics import TrajectoryErrors


def error_summary(e: TrajectoryErrors) -> dict:
    """The headline numbers of an evaluation, as plain floats."""
    out = {
        "alignment": e.alignment.method,
        "scale": float(e.alignment.scale),
        "poses_compared": int(len(e.t_us)),
        "path_length_m": float(e.path_length_m),
        "ate_trans_rmse_m": float(e.ate_trans.rmse),
        "ate_trans_mean_m": float(e.ate_trans.mean),
        "ate_trans_max_m": float(e.ate_trans.max),
        "ate_rot_rmse_deg": float(e.ate_rot.rmse),
        "ate_trans_rmse_percent_of_path": float(100 * e.ate_trans.rmse / e.path_length_m) if e.path_length_m > 0 else float("nan"),
        "drift_percent": float(e.drift_percent),
        "final_drift_percent": float(e.final_drift_percent),
    }
    if e.rpe_time is not None and len(e.rpe_time.trans_m):
        out["rpe_delta"] = f"{e.rpe_time.delta} {e.rpe_time.unit}"
        out["rpe_trans_rmse_m"] = float(np.sqrt(np.mean(e.rpe_time.trans_m ** 2)))
        out["rpe_rot_rmse_deg"] = float(np.sqrt(np.mean(e.rpe_time.rot_deg ** 2)))
    for s in e.rpe_segments:
        if len(s.trans_percent):
            out[f"rpe_{s.distance_m:g}m_trans_percent_median"] = float(np.median(s.trans_percent))
            out[f"rpe_{s.distance_m:g}m_rot_deg_per_m_median"] = float(np.median(s.rot_deg_per_m))
    return out


def _figures(e: TrajectoryErrors, est_full=None, gt_full=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    pe, pg = e.est_aligned.p_w_b, e.gt.p_w_b
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, (i, j, name) in zip(axes, ((0, 1, "top view (x-y)"), (0, 2, "side view (x-z)"))):
        ax.plot(pg[:, i], pg[:, j], "k-", lw=1.2, label="ground truth")
        ax.plot(pe[:, i], pe[:, j], "-", color="tab:red", lw=1.0, label=f"estimate ({e.alignment.method})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_title(name)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    figs.append(("trajectory.png", fig, "Estimated trajectory against ground truth after alignment."))

    t = (e.t_us - e.t_us[0]) * 1e-6
    fig, axes = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    axes[0].plot(t, e.ate_trans_m * 100, color="tab:red")
    axes[0].set_ylabel("translation error (cm)")
    axes[1].plot(t, e.ate_rot_deg, color="tab:blue")
    axes[1].set_ylabel("rotation error (deg)")
    axes[1].set_xlabel(f"time since {e.t_us[0] * 1e-6:.6f} s (s)")
    fig.tight_layout()
    figs.append(("errors_over_time.png", fig, "Absolute translation and rotation error over time."))

    segs = [s for s in e.rpe_segments if len(s.trans_percent)]
    if segs:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        labels = [f"{s.distance_m:g} m" for s in segs]
        axes[0].boxplot([s.trans_percent for s in segs], tick_labels=labels, showfliers=False)
        axes[0].set_ylabel("translation error (% of distance)")
        axes[1].boxplot([s.rot_deg_per_m for s in segs], tick_labels=labels, showfliers=False)
        axes[1].set_ylabel("rotation error (deg/m)")
        for ax in axes:
            ax.set_xlabel("sub-trajectory length")
        fig.tight_layout()
        figs.append(("rpe_boxplots.png", fig, "Relative errors over sub-trajectories of 10-50 % of the path length."))
    return figs


def write_report(e: TrajectoryErrors, report_dir: Path, *, title: str, est_path: str, gt_path: str) -> dict:
    """Write ``report.md``, ``report.html``, ``errors.json`` and figures into ``report_dir``.

    The directory appears complete or not at all (:func:`pcaflow.atomic.atomic_dir`); an
    existing one must be empty or an earlier report (it has ``errors.json``).
    """
    with atomic_dir(report_dir, marker="errors.json") as tmp:
        return _write_report(e, tmp, title=title, est_path=est_path, gt_path=gt_path)


def _write_report(e: TrajectoryErrors, report_dir: Path, *, title: str, est_path: str,
                  gt_path: str) -> dict:
    import matplotlib.pyplot as plt

    summary = error_summary(e)
    rows = [(k, v) for k, v in summary.items()]
    md = [f"# {title}", "", f"Estimate: `{est_path}`  ", f"Ground truth: `{gt_path}`", "",
          "| quantity | value |", "|---|---|"]
    md += [f"| {k} | {v:.6g} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in rows]
    md.append("")
    imgs = []
    for name, fig, caption in _figures(e):
        with atomic_path(report_dir / name) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        buf = io.BytesIO()
        fig.savefig(buf, dpi=90, format="png")
        plt.close(fig)
        imgs.append((name, caption, base64.b64encode(buf.getvalue()).decode()))
        md += [f"![{caption}]({name})", "", caption, ""]
    with atomic_open(report_dir / "report.md") as f:
        f.write("\n".join(md))
    table = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.6g}</td></tr>" if isinstance(v, float)
                    else f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>" for k, v in rows)
    figs = "".join(f'<figure><img src="data:image/png;base64,{b}" alt="{html.escape(c)}">'
                   f"<figcaption>{html.escape(c)}</figcaption></figure>" for _, c, b in imgs)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}td{padding:2px 10px}"
            "table{border-collapse:collapse}tr:nth-child(even){background:#f3f3f3}img{max-width:100%}</style>"
            f"</head><body><h1>{html.escape(title)}</h1><p>Estimate: <code>{html.escape(est_path)}</code><br>"
            f"Ground truth: <code>{html.escape(gt_path)}</code></p><table>{table}</table>{figs}</body></html>")
    with atomic_open(report_dir / "report.html") as f:
        f.write(page)
    with atomic_open(report_dir / "errors.json") as f:
        json.dump(summary, f, indent=2)
    return summary
