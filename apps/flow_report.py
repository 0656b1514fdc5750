"""``pcaflow flow-eval``: the paper's flow experiments, written to ``--out``

Runs :mod:`pcaflow.flow.experiments` on the simulator (checkerboard translation and rotation,
stripes), each sequence through every sensor preset (:data:`DEFAULT_PRESETS`: the ideal
simulator and the realistic DAVIS240C), and on the real ``stripes.mat``, then writes Markdown
tables laid out like the paper's Tables 1, 2 and 4 with the paper's numbers beside ours, a table
of each realistic preset's errors beside the ideal ones, and figures (lifetime PDF as in Fig. 5,
error histograms, a flow field over events). Timing (Table 4) and figures come from one preset
(``ideal`` when run); the other presets' methods run once each, untimed.
"""

from __future__ import annotations

import datetime
from pathlib import Path

import numpy as np

from pcaflow.atomic import atomic_open, atomic_path
from pcaflow.apps.bench_io import environment_line
from pcaflow.datasets.registry import read_events
from pcaflow.datasets.sim.simulator import preset_options, simulate
from pcaflow.flow import experiments as X
from pcaflow.apps.vo_report import DEFAULT_PRESETS, check_presets, preset_description


def _fmt(v, spec=".3f"):
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _sim_options(preset: str, scene: str, **options):
    """Simulator options of ``scene`` through sensor ``preset`` (``ideal``: the defaults). The
    stripes scene is a 2-D image without a lens: a preset gives it its sensor, not its lens."""
    if scene == "stripes" and preset != "ideal":
        options.update(distortion="none", dist_coeffs=())
    return preset_options("" if preset == "ideal" else preset, scene=scene, **options)


def _log_rows(rows, log) -> None:
    for r in rows:
        log(f"  {r.method:13s} coverage {r.vs_normal.coverage:.3f} rel.mag {r.vs_normal.rel_magnitude:.3f} "
            f"rel.AEPE {r.vs_normal.rel_aepe:.3f} "
            f"AAE {r.vs_normal.aae_deg:.2f} deg (normal flow)"
            + (f", rel.mag {r.vs_normal_at_ref.rel_magnitude:.3f} at t_ref" if r.vs_normal_at_ref else "")
            + f"; {r.us_per_event:.3f} us/event")


def _twin_lines(acc: dict, presets: tuple, ideal: str) -> list[str]:
    """Each other preset's errors against normal flow beside ``ideal``'s, per motion and method."""
    out = ["## Realistic sensors against the ideal one", "",
           f"Per method, each cell: the error on sensor `{ideal}` / on the preset (/ the ratio "
           "preset / ideal, in the columns marked so); against normal flow unless the column "
           "says full flow. A lens changes the image speeds themselves (a barrel distortion "
           "slows the periphery), so the AEPE in px/s of two sensors is not one quantity; the "
           "relative errors and the angles compare. The full tables of every preset follow.", ""]
    for preset in presets:
        if preset == ideal:
            continue
        for motion in ("translation", "rotation"):
            base = {r.method: r for r in acc[ideal, motion][1]}
            out += [f"### {motion}-dominant motion: `{ideal}` / `{preset}`", "",
                    "| method | coverage | AEPE px/s / ratio | rel. AEPE | AAE ° / ratio | rel. magnitude | AAE ° (full flow) |",
                    "|---|---|---|---|---|---|---|"]
            for r in acc[preset, motion][1]:
                a, b = base[r.method].vs_normal, r.vs_normal
                fa, fb = base[r.method].vs_full, r.vs_full
                out.append(
                    f"| {r.method} | {a.coverage:.3f} / {b.coverage:.3f} | "
                    f"{_fmt(a.aepe_px_s, '.1f')} / {_fmt(b.aepe_px_s, '.1f')} / {_fmt(b.aepe_px_s / a.aepe_px_s, '.2f')} | "
                    f"{_fmt(a.rel_aepe)} / {_fmt(b.rel_aepe)} | "
                    f"{_fmt(a.aae_deg, '.2f')} / {_fmt(b.aae_deg, '.2f')} / {_fmt(b.aae_deg / a.aae_deg, '.2f')} | "
                    f"{_fmt(a.rel_magnitude)} / {_fmt(b.rel_magnitude)} | "
                    f"{_fmt(fa.aae_deg, '.2f')} / {_fmt(fb.aae_deg, '.2f')} |")
            out.append("")
    return out


def run_flow_eval(out_md: Path, *, duration_s: float = 1.0, repeats: int = 3, seed: int = 0,
                  stripes_mat: Path | None = None, methods=X.ALL_METHODS, log=print,
                  progress=None, presets=DEFAULT_PRESETS) -> dict:
    """Run every experiment on every sensor preset and write the report to ``out_md`` (figures
    beside it). ``repeats`` timed runs per method on the timed preset (``ideal`` if in
    ``presets``, else the first), one untimed run on the others. ``progress(k, n, what)`` is
    called as step k (0-based) of n starts."""
    presets = tuple(dict.fromkeys(presets))
    check_presets(presets)
    timed = "ideal" if "ideal" in presets else presets[0]
    n_steps = 3 * len(presets) + 3

    def step(k, what):
        if progress is not None:
            progress(k, n_steps, what)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_md = Path(out_md)
    fig_dir = out_md.parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    summary: dict = {"environment": environment_line()}

    # -- Table 2: accuracy -------------------------------------------------------------------
    acc = {}                 # (preset, motion) -> (simulation, rows, runs)
    for preset in presets:
        for motion in ("translation", "rotation"):
            step(len(acc), f"accuracy, {motion}, {preset}")
            log(f"simulating checkerboard, {motion}, sensor {preset}, {duration_s} s ...")
            sim = simulate(_sim_options(preset, "checkerboard", motion=motion,
                                        duration_s=duration_s, seed=seed))
            log(f"  {len(sim.events):,} events; running {', '.join(methods)}")
            rows, runs = X.accuracy_table(sim.events, sim.normal_flow_px_s, sim.flow_px_s,
                                          sim.lifetime_s, methods=tuple(methods) + tuple(X.VARIANTS),
                                          repeats=repeats if preset == timed else 1,
                                          signal=~sim.is_noise, gt_normal_at=sim.normal_flow_at)
            # the figures draw the timed preset's per-event results only: free the others'
            acc[preset, motion] = (sim, rows, runs if preset == timed else None)
            _log_rows(rows, log)
    summary["accuracy"] = {p: {m: [dataclass_row(r) for r in rows]
                               for (q, m), (_, rows, _) in acc.items() if q == p} for p in presets}

    # -- Table 2b: scenes and seeds held out of every choice of defaults ----------------------
    held_out = []
    step(2 * len(presets), "accuracy, held-out scenes and seeds")
    for scene, motion, h_seed, h_preset in X.HELD_OUT:
        log(f"simulating {scene}, {motion}, seed {h_seed}, sensor {h_preset} (held out) ...")
        sim = simulate(_sim_options(h_preset, scene, motion=motion, duration_s=duration_s,
                                    seed=h_seed))
        held_out += X.held_out_rows(sim, scene, motion, h_seed, h_preset,
                                    methods=tuple(m for m in ("pca", "pca-weighted", "pca-levels")
                                                  if m in methods))
        del sim
    summary["held_out"] = [dataclass_row(r) for r in held_out]

    # -- Table 1: lifetimes ------------------------------------------------------------------
    pca_methods = tuple(m for m in ("pca", "pca-weighted", "pca-levels") if m in methods) + tuple(X.VARIANTS)
    sim_life = {}            # preset -> (rows, runs)
    sim_ref_check = {}       # preset -> band -> median reference / true lifetime
    for preset in presets:
        step(2 * len(presets) + 1 + len(sim_life), f"lifetimes, simulated stripes, {preset}")
        log(f"simulating stripes, sensor {preset} ...")
        stripes = simulate(_sim_options(preset, "stripes", duration_s=duration_s, seed=seed))
        true_ms = stripes.lifetime_s * 1e3
        group = np.where(np.isclose(true_ms, 6.0, atol=0.05), 0,
                         np.where(np.isclose(true_ms, 12.0, atol=0.05), 1, -1))
        group[stripes.is_noise] = -1
        rows, runs = X.lifetime_table(stripes.events, group, methods=pca_methods)
        sim_life[preset] = (rows, runs if preset == timed else None)
        bands = X.stripes_rows(stripes.scene_info)
        ref, _ = X.reference_lifetimes(stripes.events, bands)
        sim_ref_check[preset] = X.reference_check(stripes.events, ref, stripes.lifetime_s,
                                                  ~stripes.is_noise, bands)
    real_life = real_runs = None
    if stripes_mat is not None and Path(stripes_mat).exists():
        step(3 * len(presets) + 1, "lifetimes, real stripes")
        log(f"real stripes: {stripes_mat}")
        real_ev = read_events(stripes_mat)
        real_life, real_runs = X.lifetime_table(real_ev, None, methods=pca_methods)
        real_ref, real_speeds = X.reference_lifetimes(real_ev, X.REAL_STRIPES_ROWS)
        real_ref_rows = X.reference_table(real_runs, real_ev, real_ref, X.REAL_STRIPES_ROWS)

    step(3 * len(presets) + 2, "tables and figures")
    # -- write -------------------------------------------------------------------------------
    lines += [
        "# PCA event-based optical flow: our numbers beside the paper's",
        "",
        f"Generated by `pcaflow flow-eval --presets {' '.join(presets)}` on {datetime.date.today()} "
        f"({summary['environment']}).",
        f"Simulated sequences: {duration_s} s, seed {seed}, the checkerboard plane at 2 m "
        "(`pcaflow simulate --scene checkerboard --motion translation|rotation`) and the stripes "
        "scene, each through every sensor preset:",
        "",
        *[f"- {preset_description(p)}." for p in presets],
        "",
        "The stripes scene is a 2-D image without a lens: a preset gives it its sensor "
        "(intrinsics, noise, hot pixels, leak, jitter), not its lens distortion. Ground-truth "
        "flow is in the sensor's (distorted) pixels, where the methods estimate it. The paper's "
        "sequences are real ATIS recordings with VICON-derived ground truth, so the numbers "
        "compare methods, not data sets.",
        "",
        "Errors are over the events that got an estimate and are not simulated noise; coverage is "
        "the share of all input events with an estimate. Against **normal flow** (the simulator's "
        "motion field projected on the intensity gradient: what an event-based local method can "
        "observe) and against the **full flow** (the motion field; differs by the aperture "
        "problem). rel. magnitude = mean ||u| − |u_gt|| / mean |u_gt| (± std of ||u| − |u_gt|| / "
        "mean |u_gt|), the error of the speed alone; rel. AEPE = AEPE / mean |u_gt| (± std of "
        "|u − u_gt| / mean |u_gt|); the median column gives the medians of the per-event "
        "||u| − |u_gt|| / |u_gt|, |u − u_gt| / |u_gt| and of the angular error; AAE = eq. (15), "
        "mean ± std.",
        "",
        "We compare the paper's \"Magnitude (rel.)\" with our rel. magnitude, not with the "
        "relative end-point error: any estimate at angle θ from u_gt has |u − u_gt| ≥ |u_gt| sin θ, "
        "so the paper's mean AAE of 7.87° (PCA, translation) forces a relative end-point error of "
        "about 0.13 or more, while its table gives 0.069 (rotation: 11.85° forces ≈ 0.2, the table "
        "gives 0.081). Its column can only be an error of the magnitude.",
        "",
        "*At t_ref*: the same errors against the normal flow at the estimate's reference time "
        "`t_ref_us` (the mean time of the plane's support, which lies behind the edge: "
        "1.6–1.7 lifetimes before the event) instead of at the event's time: the motion field at "
        "the event's pixel at t_ref, projected on the event's normal. A plane fitted to the last "
        "few lifetimes describes the edge's average motion over them, so where the motion "
        "changes fast relative to its speed (the slow image motion near the sinusoidal "
        "trajectories' reversals) the error at the event's time is mostly this lag, not a "
        "wrong plane. The baselines report no reference time (–). The main columns stay at the "
        "event's time, as in the paper.",
        "",
    ]
    if len(presets) > 1:
        lines += _twin_lines(acc, presets, timed)
    for (preset, motion), (sim, rows, runs) in acc.items():
        lines += [f"## Table 2 — {motion}-dominant motion, sensor `{preset}` ({len(sim.events):,} events)", "",
                  "| method | coverage | rel. magnitude (normal) | rel. AEPE (normal) | AAE ° (normal) | median rel. mag. / rel. EPE / ° (normal) | rel. magnitude / rel. AEPE (normal at t_ref) | rel. AEPE (full) | AAE ° (full) | lifetime median rel. error | paper Magnitude (rel.) | paper AAE ° |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            p = X.PAPER_TABLE2[motion].get(r.method) or (X.PAPER_TABLE2[motion].get("plane") if r.method == "plane-sg" else None)
            n, f = r.vs_normal, r.vs_full
            lines.append(
                f"| {r.method} | {n.coverage:.3f} | {_fmt(n.rel_magnitude)} ± {_fmt(n.rel_magnitude_std)} | "
                f"{_fmt(n.rel_aepe)} ± {_fmt(n.rel_aepe_std)} | "
                f"{_fmt(n.aae_deg, '.2f')} ± {_fmt(n.aae_std, '.2f')} | "
                f"{_fmt(n.median_rel_magnitude)} / {_fmt(n.median_rel_aepe)} / {_fmt(n.median_aae_deg, '.2f')} | "
                + (f"{_fmt(q.rel_magnitude)} / {_fmt(q.rel_aepe)} | " if (q := r.vs_normal_at_ref) else "– | ")
                + f"{_fmt(f.rel_aepe)} ± {_fmt(f.rel_aepe_std)} | {_fmt(f.aae_deg, '.2f')} ± {_fmt(f.aae_std, '.2f')} | "
                f"{_fmt(r.lifetime_rel_error_median)} | "
                + (f"{p[0]:.3f} ± {p[1]:.3f} | {p[2]:.2f} ± {p[3]:.2f} |" if p else "– | – |"))
        lines.append("")
    lines += ["The paper's \"Local Plane\" row is listed beside both our plane variants. "
              "Every PCA method runs the planarity test (a plane whose λmin/λmid is above "
              "max(0.02, 3 × the lower quartile of the last 1000 fits' ratios) is rejected) on "
              "the refresh-free surface (a pixel's re-fires within 40 ms of its previous event "
              "leave the surface alone) and takes the flow of a second fit on the consensus "
              "inliers. `-paper`: Algorithm 1 as printed, without the three "
              "(`--pca-max-eigen-ratio 1 --no-pca-refit-inliers --pca-surface-refresh-us 0`). "
              "`pca-weighted+orient`: "
              "the weighted regularization with each stored flow's weight also multiplied by "
              "max(cos θ, 0)^64, θ the angle to the event's own PCA flow "
              "(`--weighted-orientation-power 64`; the paper weights by time only): "
              "neighbours of another orientation no longer pull the mean.", ""]

    def held_out_lines(rows):
        out = ["## Table 2b — other scenes and seeds, held out of every choice of defaults", "",
               f"{duration_s} s each; seeds and scenes no default was tuned on (the tuning set: "
               "docs/algorithms.md); cards and boxes have depth and occlusions. Against the normal "
               "flow, signal events. *Off / near edge*: events more / less than 2 px from an "
               "occlusion boundary (`near_edge` of the simulator); the normal flow of an event "
               "made by an edge between two surfaces sweeping its pixel (a boundary or a crease) "
               "is that edge's motion across itself (docs/formats.md). *Own normal* = median "
               "||u| / (u_full · u/|u|) − 1|, the estimate's speed against the true motion along "
               "the estimate's own direction, which is the constraint the ego-motion uses. *At "
               "t_ref*: off the boundaries, against the normal flow at the estimate's reference "
               "time (as in Table 2): most of the magnitude error at the event's time is the "
               "plane's lag behind an edge whose speed changes. The `natural` texture (1/f "
               "noise, features down to 3 px) has no edges: a pixel's last events belong to "
               "different intensity levels, so the surface of active events is not a plane, "
               "every method's direction is that of the structure at its neighbourhood's scale "
               "rather than the point gradient the truth takes (the own-normal column: the "
               "speeds along it are consistent), and no method reaches the edge scenes' "
               "errors there.", "",
               "| sequence | method | coverage | rel. AEPE / AAE ° (all) | off edge: rel. AEPE / AAE ° | off edge at t_ref: rel. AEPE / rel. magnitude | near edge: share, rel. AEPE / AAE ° | own normal off / near edge |",
               "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            near = (f"{r.near_edge.n / max(r.all.n, 1):.3f}, {_fmt(r.near_edge.rel_aepe)} / "
                    f"{_fmt(r.near_edge.aae_deg, '.2f')}" if r.near_edge is not None else "–")
            out.append(f"| {r.scene} {r.motion} seed {r.seed}, `{r.preset}` | {r.method} | "
                       f"{r.all.coverage:.3f} | {_fmt(r.all.rel_aepe)} / {_fmt(r.all.aae_deg, '.2f')} | "
                       f"{_fmt(r.off_edge.rel_aepe)} / {_fmt(r.off_edge.aae_deg, '.2f')} | "
                       + (f"{_fmt(q.rel_aepe)} / {_fmt(q.rel_magnitude)}" if (q := r.off_edge_at_ref) else "–")
                       + f" | {near} | "
                       f"{_fmt(r.own_normal_off)} / {_fmt(r.own_normal_near)} |")
        return out + [""]

    def life_rows(rows, title, note):
        out = [f"## Table 1 — lifetimes, {title}", "", note, "",
               "| method | slow_stripes max bin (ms) | share % | error % | density mode (ms) | fast_stripes max bin (ms) | share % | error % | density mode (ms) | coverage | paper slow (ms, %) | paper fast (ms, %) |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            ps, pf = X.PAPER_TABLE1.get(r.method, (("–", "–"), ("–", "–")))
            out.append(f"| {r.method} | {_fmt(r.slow.max_bin_ms, '.2f')} | {100 * r.slow.share:.2f} | "
                       f"{_fmt(100 * r.slow.rel_error_of_max_bin if r.slow.rel_error_of_max_bin is not None else None, '.2f')} | "
                       f"{_fmt(r.slow.density_mode_ms, '.2f')} | "
                       f"{_fmt(r.fast.max_bin_ms, '.2f')} | {100 * r.fast.share:.2f} | "
                       f"{_fmt(100 * r.fast.rel_error_of_max_bin if r.fast.rel_error_of_max_bin is not None else None, '.2f')} | "
                       f"{_fmt(r.fast.density_mode_ms, '.2f')} | "
                       f"{r.coverage:.3f} | {ps[0]}, {ps[1]} | {pf[0]}, {pf[1]} |")
        return out + [""]

    def reference_rows(rows, speeds, check):
        names = list(X.REAL_STRIPES_ROWS)
        span = []
        for name in names:
            v = speeds[name][np.isfinite(speeds[name])]
            span.append(f"`{name}` at {v.min():.0f}-{v.max():.0f} px/s (lifetime "
                        f"{1e3 / v.max():.1f}-{1e3 / v.min():.1f} ms, median {1e3 / np.median(v):.2f} ms)")
        per_window = np.concatenate([np.nanmean(speeds[n], axis=1) for n in names])
        both = np.concatenate([speeds[n] for n in names])
        both = both[np.isfinite(both).all(axis=1)]
        on_off = np.abs(both[:, 0] / both[:, 1] - 1)
        quarter = max(1, len(speeds[names[0]]) // 4)
        slow_down = [np.nanmean(speeds[n][:quarter]) / np.nanmean(speeds[n][-quarter:]) - 1
                     for n in names]
        valid = "; ".join(f"`{p}` " + ", ".join(f"{n} {100 * (q - 1):+.1f} %" for n, q in c.items())
                          for p, c in check.items())
        out = ["## Table 1b — real `stripes.mat`: lifetimes against the stripes' measured speeds", "",
               "The stripes do not move at constant speed. Measured per 100 ms window and polarity "
               "by contrast maximization (the speed along x that makes the histogram of the "
               "events' x, moved back to the window's middle, sharpest: no neighbourhood, no plane "
               f"fit), the rows of {' and '.join(span)}. The first quarter of the recording is "
               + " and ".join(f"{100 * d:.0f} %" for d in slow_down) + " faster than the last; "
               f"ON and OFF edges of one window agree within {100 * np.median(on_off):.1f} % "
               f"(median; largest {100 * on_off.max():.1f} %) over {len(per_window)} windows. "
               "So the fullest bin of "
               "Table 1 says as much about how many events each speed made as about the "
               "estimator. Here each event's lifetime is compared with the reference of its band, "
               "polarity and window. The reference on the simulated stripes (true 6 and 12 ms), "
               f"median reference / true per band: {valid}.", "",
               "| method | " + " | ".join(f"{n}: events | median estimate / reference | median \\|estimate / reference − 1\\|"
                                          for n in names) + " |",
               "|---|" + "---|---|---|" * len(names)]
        for r in rows:
            cells = []
            for n in names:
                k, ratio, err = r.bands[n]
                cells.append(f"{k:,} | {ratio:.3f} | {err:.3f}")
            out.append(f"| {r.method} | " + " | ".join(cells) + " |")
        return out + [""]

    lines += held_out_lines(held_out)
    for preset, (rows, _) in sim_life.items():
        lines += life_rows(rows, f"simulated stripes, sensor `{preset}`",
                           "True lifetimes 6.0 ms (the stripes the paper calls `slow_stripes`) and "
                           "12.0 ms (`fast_stripes`): the paper's own errors (10.83 % for 5.35 ms, "
                           "11.25 % for 10.65 ms) imply these values, although a 6 ms lifetime is the "
                           "*faster* edge. Events are grouped by their true lifetime (noise events in "
                           "neither group); share = events of the group in the "
                           "fullest 0.1 ms bin / events of the group with an estimate; density mode = "
                           "the mode of a Gaussian kernel density estimate of the group's lifetimes "
                           "(Silverman's bandwidth), which a plateau of nearly equal 0.1 ms bins does "
                           "not leave to chance as it does the fullest bin.")
    if real_life is not None:
        lines += life_rows(real_life, "real `stripes.mat` (DVS128)",
                           "No labels: events are grouped by their estimated lifetime (below / above "
                           "9 ms, the midpoint of 6 and 12 ms); errors against 6.0 and 12.0 ms, the "
                           "nominal values, which the recording does not hold (Table 1b).")
        lines += reference_rows(real_ref_rows, real_speeds, sim_ref_check)
    else:
        lines += ["(The real `stripes.mat` was not found: Table 1 on real data skipped.)", ""]

    lines += ["## Table 4 — computation time per event", "",
              "Whole pipeline (filters included), one core, median of "
              f"{repeats} runs on the translation sequence, sensor `{timed}`, in one process (the "
              "other presets' runs are not timed). The paper's numbers are from a Core i5 3.1 GHz; "
              "compare ratios.", "",
              "| method | ours µs/event | ours ratio to pca | paper µs/event | paper ratio to pca |",
              "|---|---|---|---|---|"]
    t_ours = {r.method: r.us_per_event for r in acc[timed, "translation"][1]}
    for m in tuple(methods) + tuple(X.VARIANTS):
        p = X.PAPER_TIMES.get(m)
        ratio = t_ours[m] / t_ours["pca"] if "pca" in t_ours else float("nan")
        pratio = p[0] / X.PAPER_TIMES["pca"][0] if p else None
        lines.append(f"| {m} | {t_ours[m]:.3f} | {ratio:.2f} | "
                     + (f"{p[0]:.2f} ± {p[1]:.2f} | {pratio:.2f} |" if p else "– | – |"))
    lines += ["", "## Figures", ""]

    # -- figures -----------------------------------------------------------------------------
    figs = []
    # colour-blind safe (Okabe and Ito), with line styles for the methods beyond its 7 colours
    from cycler import cycler
    okabe_ito = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000"]
    styles = (cycler(linestyle=["-", "--", ":"]) * cycler(color=okabe_ito))
    life_src = real_runs if real_runs is not None else sim_life[timed][1]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    ax.set_prop_cycle(styles)
    for m, run in life_src.items():
        lt = run.result.lifetime_s[run.result.valid] * 1e3
        ax.hist(lt[(lt > 0) & (lt < 25)], bins=250, density=True, histtype="step", label=m)
    for v in (6.0, 12.0):
        ax.axvline(v, color="k", lw=0.6, ls="--")
    ax.set_xlabel("estimated lifetime (ms)")
    ax.set_ylabel("probability density (1/ms)")
    ax.set_title("Lifetime PDF, " + ("real stripes.mat" if real_runs is not None
                                     else f"simulated stripes, sensor {timed}"))
    ax.legend()
    fig.tight_layout()
    figs.append(("lifetime_pdf.png", fig, "Lifetime PDF (as the paper's Fig. 5); dashed: 6 and 12 ms."))

    sim, rows, runs = acc[timed, "translation"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax in axes:
        ax.set_prop_cycle(styles)
    for m, run in runs.items():
        r = run.result
        ok = r.valid & ~sim.is_noise & (np.hypot(*sim.normal_flow_px_s.T) > 0)
        g = sim.normal_flow_px_s[ok]
        e = np.hypot(r.vx[ok] - g[:, 0], r.vy[ok] - g[:, 1]) / np.hypot(g[:, 0], g[:, 1])
        c = (r.vx[ok] * g[:, 0] + r.vy[ok] * g[:, 1]) / (np.hypot(r.vx[ok], r.vy[ok]) * np.hypot(g[:, 0], g[:, 1]))
        a = np.degrees(np.arccos(np.clip(c, -1, 1)))
        # cumulative: nine methods stay apart where nine densities overlap
        for ax, v in ((axes[0], np.clip(e, 0, 1)), (axes[1], a)):
            v = np.sort(v)
            ax.plot(v, np.arange(1, len(v) + 1) / max(len(v), 1), lw=1.2, label=m)
    axes[0].set_xlabel("relative end-point error (clipped at 1)")
    axes[1].set_xlabel("angular error (deg)")
    axes[1].set_xlim(0, 90)
    for ax in axes:
        ax.set_ylabel("share of events with a smaller error")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), title="method")
    fig.tight_layout()
    figs.append(("error_histograms.png", fig, "Cumulative error distributions against normal "
                 f"flow, translation sequence, sensor `{timed}`: the higher a curve, the more events have small "
                 "errors."))

    ev = sim.events
    t_mid = ev.t[len(ev) // 2]
    w = (ev.t >= t_mid - 5000) & (ev.t < t_mid + 5000)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, m in zip(axes, ("pca", "pca-levels" if "pca-levels" in runs else "pca")):
        r = runs[m].result
        ax.scatter(ev.x[w], ev.y[w], s=0.3, c=np.where(ev.p[w] > 0, "#E69F00", "#56B4E9"))
        sel = np.flatnonzero(w & r.valid)[::15]
        gsel = sel
        ax.quiver(ev.x[sel], ev.y[sel], r.vx[sel], r.vy[sel], color="black", angles="xy",
                  scale_units="xy", scale=20, width=0.002)
        ax.quiver(ev.x[gsel], ev.y[gsel], sim.normal_flow_px_s[gsel, 0], sim.normal_flow_px_s[gsel, 1],
                  color="#009E73", angles="xy", scale_units="xy", scale=20, width=0.002, alpha=0.7)
        ax.set_xlim(0, ev.width)
        ax.set_ylim(ev.height, 0)
        ax.set_aspect("equal")
        ax.set_title(m, fontsize=9)
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], ls="", marker="o", ms=4, color="#E69F00", label="event, brighter (+1)"),
               Line2D([], [], ls="", marker="o", ms=4, color="#56B4E9", label="event, darker (-1)"),
               Line2D([], [], color="black", label="estimated flow"),
               Line2D([], [], color="#009E73", label="true normal flow")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    figs.append(("flow_field.png", fig, f"Flow over a 10 ms window of events (translation, sensor `{timed}`), every "
                 "15th estimate; dots: the window's events by polarity; arrows: flow x 50 ms, "
                 "estimated (black) and true normal flow (green)."))

    for name, fig, caption in figs:
        with atomic_path(fig_dir / name) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)
        lines += [f"![{caption}](figures/{name})", "", caption, ""]

    with atomic_open(out_md) as f:
        f.write("\n".join(lines) + "\n")
    log(f"wrote {out_md}")
    summary["lifetime_sim"] = {p: [dataclass_row(r) for r in rows] for p, (rows, _) in sim_life.items()}
    if real_life is not None:
        summary["lifetime_real"] = [dataclass_row(r) for r in real_life]
        summary["lifetime_real_reference"] = [dataclass_row(r) for r in real_ref_rows]
    return summary


def dataclass_row(r) -> dict:
    import dataclasses
    return dataclasses.asdict(r) if dataclasses.is_dataclass(r) else dict(r)
