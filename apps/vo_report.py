"""``pcaflow vo-eval``: VO accuracy on the simulator and velocities on the real ECD windows,
written to ``--out`` (``out/results/vo.md``; ``make docs``: ``docs/results/vo.md``).

For every scene (:data:`SCENE_MOTIONS`: the checkerboard plane with every motion preset, the
boxes scene with 6-DoF motion), sensor preset (:data:`DEFAULT_PRESETS`: the ideal simulator and
the realistic DAVIS240C) and seed: simulate 2 s, run the VO pipeline (visual-inertial, which
also yields the visual-only graph), and evaluate against the simulator's poses: ATE after
Sim(3) (visual) and without alignment (visual-inertial, metric), rotation RMSE with the first
keyframe anchored at the ground truth, the per-window angular-velocity error, the Sim(3) scale
of the metric result and the solver ``auto`` chose; each realistic preset's means are set
beside the ideal's (:func:`twin_summary`). Then run the rotation solver on the real ECD windows
(no ground truth) and list the estimated angular velocities.

The libraries (simulator, VO, metrics) are imported by the functions that run them, so that
``pcaflow --help`` can read :data:`DEFAULT_SEEDS`, :data:`DEFAULT_PRESETS` and
:data:`DEFAULT_SCENES` without loading them.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from pcaflow.atomic import atomic_open

#: Simulator seeds of the report: six, so that one lucky or unlucky sequence does not decide.
DEFAULT_SEEDS = (0, 1, 2, 3, 4, 5)
#: Sensors of the simulated runs: ``ideal`` (the simulator's defaults: pinhole, no sensor
#: non-idealities but threshold mismatch, refractory period and background activity) and the
#: realistic ``davis240c`` (:data:`pcaflow.datasets.sim.simulator.SENSOR_PRESETS`: the ECD
#: lens, noise, hot pixels, leak, jitter).
DEFAULT_PRESETS = ("ideal", "davis240c")
#: Scenes of the simulated runs and the motions each is run with: the checkerboard plane with
#: every motion; the boxes on it (depth and occlusion) with 6-DoF motion.
SCENE_MOTIONS = {"checkerboard": ("6dof", "rotation", "translation"), "boxes": ("6dof",)}
DEFAULT_SCENES = tuple(SCENE_MOTIONS)
ECD_WINDOWS = ("boxes_rotation", "boxes_translation", "dynamic_rotation", "dynamic_translation",
               "poster_rotation", "poster_translation", "shapes_translation")


def _omega_error(res, gt) -> float:
    t_mid = np.array([(w.t_start_us + w.t_end_us) // 2 for w in res.windows], np.int64)
    om_gt = gt.velocities(t_mid, outside="clip")[0]
    om = np.array([w.omega_rad_s for w in res.windows])
    ok = np.array([w.valid for w in res.windows])
    err = np.linalg.norm(om - om_gt, axis=1)[ok] / np.linalg.norm(om_gt, axis=1)[ok]
    return float(np.median(err)) if err.size else float("nan")


def sim_cases(scenes=DEFAULT_SCENES, presets=DEFAULT_PRESETS) -> list[tuple[str, str, str]]:
    """The simulated runs' ``(scene, preset, motion)``, in report order: per scene, per preset,
    the scene's motions (:data:`SCENE_MOTIONS`)."""
    return [(scene, preset, motion) for scene in scenes for preset in presets
            for motion in SCENE_MOTIONS[scene]]


def check_presets(presets) -> None:
    """ConfigError unless every name is ``ideal`` or a simulator sensor preset."""
    from pcaflow.datasets.sim.simulator import SENSOR_PRESETS
    from pcaflow.errors import ConfigError
    bad = [p for p in presets if p != "ideal" and p not in SENSOR_PRESETS]
    if bad:
        raise ConfigError(f"unknown sensor preset {', '.join(map(repr, bad))}; expected "
                          f"ideal or one of {', '.join(SENSOR_PRESETS)}")


def simulated_rows(cases=None, seeds=DEFAULT_SEEDS, duration_s=2.0, log=print,
                   progress=None) -> list[dict]:
    """One row per ``(scene, preset, motion)`` of ``cases`` (default :func:`sim_cases`) and seed.
    ``progress(k, n, what)`` is called as run k of n starts (n counting these runs only)."""
    from pcaflow.datasets.registry import open_sequence
    from pcaflow.datasets.sim.simulator import run_simulation
    from pcaflow.vo.pipeline import default_vo_options, run_vo
    from pcaflow.vo.trajectory_metrics import evaluate_trajectory

    cases = sim_cases() if cases is None else list(cases)
    check_presets({preset for _, preset, _ in cases})
    n_runs = len(cases) * len(seeds)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for scene, preset, motion in cases:
            for seed in seeds:
                what = f"{scene} {preset} {motion} seed {seed}"
                if progress is not None:
                    progress(len(rows), n_runs, what)
                path = Path(d) / f"{scene}_{preset}_{motion}_{seed}"
                run_simulation(path, scene=scene, motion=motion, duration_s=duration_s, seed=seed,
                               preset="" if preset == "ideal" else preset)
                seq = open_sequence(path)
                t0 = time.perf_counter()
                res = run_vo(seq, default_vo_options())
                wall = time.perf_counter() - t0
                gt = seq.groundtruth
                vis = res.visual.as_trajectory()
                e_sim3 = evaluate_trajectory(vis, gt, align="sim3")
                e_anch = evaluate_trajectory(vis, gt, align="none")
                row = {"scene": scene, "preset": preset, "motion": motion, "seed": seed,
                       "events": res.n_events, "wall_s": wall,
                       "duration_s": duration_s, "path_m": e_sim3.path_length_m,
                       "vis_ate_pct": 100 * e_sim3.ate_trans.rmse / e_sim3.path_length_m,
                       "vis_rot_anchored_deg": e_anch.ate_rot.rmse,
                       "omega_err_pct": 100 * _omega_error(res, gt),
                       "degenerate": f"{res.degenerate}/{len(res.windows)}",
                       "solver": res.solver, "scene_model": res.scene_model,
                       "scene_check": res.scene_check,
                       # the simulation's temporary folder would make every report differ
                       "imu": res.imu_status.replace(str(Path(d)) + os.sep, "")}
                if res.imu is not None:
                    e_m = evaluate_trajectory(res.trajectory, gt, align="none")
                    e_s = evaluate_trajectory(res.trajectory, gt, align="sim3")
                    row.update(vi_ate_metric_pct=100 * e_m.ate_trans.rmse / e_m.path_length_m,
                               vi_rot_deg=e_m.ate_rot.rmse, vi_scale=e_s.alignment.scale)
                rows.append(row)
                log(f"{what}: ATE {row['vis_ate_pct']:.2f} % (Sim(3)), omega error "
                    f"{row['omega_err_pct']:.1f} %, solver {res.solver}, IMU: {row['imu'][:40]}")
    return rows


def twin_summary(rows: list[dict], ideal: str = "ideal") -> list[dict]:
    """Per scene, motion and non-ideal preset: the means over seeds of visual ATE %, anchored
    rotation ° and ω error %, beside the ideal preset's, with the ratios preset / ideal (only
    where both were run)."""
    def mean(sel, key):
        return float(np.mean([r[key] for r in sel])) if sel else float("nan")
    keys = ("vis_ate_pct", "vis_rot_anchored_deg", "omega_err_pct")
    out = []
    groups = dict.fromkeys((r["scene"], r["motion"], r["preset"]) for r in rows)
    for scene, motion, preset in groups:
        base = [r for r in rows if (r["scene"], r["motion"], r["preset"]) == (scene, motion, ideal)]
        sel = [r for r in rows if (r["scene"], r["motion"], r["preset"]) == (scene, motion, preset)]
        if preset == ideal or not base:
            continue
        row = {"scene": scene, "motion": motion, "preset": preset, "seeds": len(sel)}
        for k in keys:
            a, b = mean(base, k), mean(sel, k)
            row[k] = (a, b, b / a if a > 0 else float("nan"))
        out.append(row)
    return out


def ecd_rows(data_dir: Path, log=print, progress=None) -> list[dict]:
    from pcaflow.datasets.registry import open_sequence
    from pcaflow.vo.pipeline import default_vo_options, run_vo

    rows = []
    for name in ECD_WINDOWS:
        path = data_dir / name
        if not path.is_dir():
            continue
        if progress is not None:
            progress(len(rows), len(ECD_WINDOWS), name)
        cfg = default_vo_options()
        cfg["vo"] = dataclasses.replace(cfg["vo"], solver="rotation", window_us=2000)
        cfg["egomotion"] = dataclasses.replace(cfg["egomotion"], min_events=50)
        res = run_vo(open_sequence(path), cfg)
        om = np.array([w.omega_rad_s for w in res.windows if w.valid])
        speeds = np.linalg.norm(om, axis=1) if len(om) else np.array([np.nan])
        rows.append({"name": name, "windows": len(res.windows), "valid": int(len(om)),
                     "omega_mean": om.mean(axis=0) if len(om) else np.full(3, np.nan),
                     "speed_min": float(speeds.min()), "speed_max": float(speeds.max())})
        log(f"{name}: {len(om)} valid 2 ms windows, |omega| {speeds.min():.2f}-{speeds.max():.2f} rad/s")
    return rows


IMAGE_KINDS = ("lifetime", "lifetime_warped", "window", "window_valid", "window_warped", "count_matched")


def sharpness_rows(sources: list[tuple[str, object]], window_us: int = 10_000, n_queries: int = 5,
                   log=print, progress=None) -> list[dict]:
    """Mean variance and gradient energy of each image kind over ``n_queries`` times spread
    over the middle of each sequence (PCA flow, count images, 1 px smoothing)."""
    from pcaflow.flow.run import estimate_flow
    from pcaflow.vo.sharpness import compare_sharpness

    rows = []
    for k, (name, source) in enumerate(sources):
        if progress is not None:
            progress(k, len(sources), f"sharpness {name}")
        ev = source.read()
        flow = estimate_flow(ev, method="pca")
        t0, t1 = int(ev.t[0]), int(ev.t[-1])
        times = np.linspace(t0 + 0.3 * (t1 - t0), t0 + 0.9 * (t1 - t0), n_queries).astype(np.int64)
        res = compare_sharpness(ev, flow.vx, flow.vy, flow.lifetime_s, flow.valid, times, window_us)
        row = {"name": name}
        for kind in IMAGE_KINDS:
            im = res["images"][kind]
            row[kind] = (float(np.mean(im["n_events"])), float(np.nanmean(im["variance"])),
                         float(np.nanmean(im["gradient_energy"])))
        rows.append(row)
        log(f"sharpness {name}: lifetime var {row['lifetime'][1]:.2f} vs count-matched "
            f"{row['count_matched'][1]:.2f} vs 10 ms window {row['window'][1]:.2f}")
    return rows


def preset_description(preset: str) -> str:
    """What a sensor preset of the reports is, from the simulator's own values: ``ideal`` by
    its defaults, any other by the options in which it differs from them."""
    from pcaflow.datasets.sim.simulator import SimulatorOptions, preset_options

    def fmt(v):
        if isinstance(v, tuple):
            return "(" + ", ".join(format(x, ".3g") for x in v) + ")"
        return format(v, ".6g") if isinstance(v, float) else str(v)
    d = SimulatorOptions()
    if preset == "ideal":
        return (f"`ideal`: the simulator's defaults, {d.width}x{d.height} pinhole (fx = fy = "
                f"{fmt(d.fx)} px), contrast threshold {fmt(d.contrast_threshold)} with per-pixel "
                f"σ {fmt(d.contrast_sigma)}, {d.refractory_us} µs refractory period, "
                f"{fmt(d.noise_rate_hz)} Hz/pixel background activity, no other non-ideality")
    o = preset_options(preset)
    diff = [f"{f.name} {fmt(getattr(o, f.name))}" for f in dataclasses.fields(o)
            if f.name != "preset" and getattr(o, f.name) != getattr(d, f.name)]
    return f"`{preset}` (`pcaflow simulate --preset {preset}`): " + ", ".join(diff)


def _solver_cell(r) -> str:
    m = r["scene_model"]
    if not m:
        return r["solver"]
    # no probe window gave both residuals: the ratio is NaN and auto kept the planar model;
    # "→": the probe chose general and the check of its result moved the run (run_vo)
    moved = "general → " if r.get("scene_check") and m[0] != r["solver"] else ""
    return (f"{moved}{r['solver']} ({m[1]:.2f})" if np.isfinite(m[1])
            else f"{r['solver']} (–)")


def _sim_table(rows: list[dict]) -> list[str]:
    L = ["| motion | seed | path (m) | visual ATE % (Sim(3)) | visual rotation ° (anchored) | ω error % (median per window) | degenerate windows | solver (planar / general ratio) | VI metric ATE % (no alignment) | VI rotation ° | VI Sim(3) scale | wall s / data s |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        vi = (f"{r['vi_ate_metric_pct']:.2f} | {r['vi_rot_deg']:.2f} | {r['vi_scale']:.3f}"
              if "vi_scale" in r else "– | – | –")
        L.append(f"| {r['motion']} | {r['seed']} | {r['path_m']:.2f} | {r['vis_ate_pct']:.2f} | "
                 f"{r['vis_rot_anchored_deg']:.2f} | {r['omega_err_pct']:.1f} | {r['degenerate']} | "
                 f"{_solver_cell(r)} | {vi} | {r['wall_s']:.1f} / {r['duration_s']:.1f} |")
    return L


def run_vo_eval(out_md: Path, data_dir: Path | None, seeds=DEFAULT_SEEDS, duration_s: float = 2.0, log=print,
                progress=None, presets=DEFAULT_PRESETS, scenes=DEFAULT_SCENES) -> list[dict]:
    """Run the simulated sequences of every scene and sensor preset (:func:`sim_cases`), the
    real ECD windows and the sharpness comparison, write the report, and return the simulated
    rows. ``progress(k, n, what)``: step k (0-based) of the n runs starts (simulated sequences,
    real windows, sharpness sources)."""
    presets, scenes = tuple(dict.fromkeys(presets)), tuple(dict.fromkeys(scenes))
    check_presets(presets)
    cases = sim_cases(scenes, presets)
    has_data = data_dir is not None and Path(data_dir).is_dir()
    n_sim = len(cases) * len(seeds)
    n_real = sum((Path(data_dir) / w).is_dir() for w in ECD_WINDOWS) if has_data else 0
    n_all = n_sim + 2 * n_real + 2

    def stage(offset):
        if progress is None:
            return None
        return lambda k, n, what: progress(offset + k, n_all, what)
    sim = simulated_rows(cases, seeds=seeds, duration_s=duration_s, log=log, progress=stage(0))
    real = ecd_rows(data_dir, log=log, progress=stage(n_sim)) if has_data else []
    from pcaflow.apps.bench_io import environment_line
    from pcaflow.datasets.events import ArraySource
    from pcaflow.datasets.registry import open_sequence
    from pcaflow.datasets.sim.simulator import SimulatorOptions, simulate
    sharp_sources = [(f"simulated {m}", ArraySource(simulate(SimulatorOptions(motion=m, duration_s=0.5)).events))
                     for m in ("6dof", "translation")]
    if data_dir is not None and Path(data_dir).is_dir():
        sharp_sources += [(n, open_sequence(Path(data_dir) / n).events) for n in ECD_WINDOWS
                          if (Path(data_dir) / n).is_dir()]
    sharp = sharpness_rows(sharp_sources, log=log, progress=stage(n_sim + n_real))
    command = (f"pcaflow vo-eval --seeds {' '.join(map(str, seeds))} --presets {' '.join(presets)} "
               f"--scenes {' '.join(scenes)}")
    runs = "; ".join(f"{scene}: {', '.join(SCENE_MOTIONS[scene])}" for scene in scenes)
    L = ["# Visual odometry: accuracy on the simulator, velocities on real data", "",
         f"Generated by `{command}` on {datetime.date.today()} ({environment_line()}).", "",
         f"Simulated sequences of {duration_s} s at 2 m from the checkerboard plane (`boxes`: the "
         "same plane with textured boxes standing on it, `pcaflow simulate --scene boxes`: depth "
         "and occlusion), "
         f"1 kHz IMU, seeds {' '.join(map(str, seeds))}, motions per scene ({runs}), each through "
         "every sensor preset:", ""]
    L += [f"- {preset_description(p)}." for p in presets]
    L += ["", "Default configuration (`pcaflow vo`: PCA flow with its planarity test applied per window, solver "
          "`auto`, 20 ms windows, baselines k→k+1 and k→k+2, Huber pose graph, IMU fused when "
          "present). The solver column is the model `auto` chose, with the probe's median "
          "planar / general residual ratio (–: no probe window gave both, and `auto` keeps the "
          "planar model; `general → planar`: the probe chose general, but its windows disagreed "
          "beyond their covariances and the planar model's did less, so the planar run was "
          "kept). Visual-only results are in units of the first plane "
          "distance (one global scale off); the visual-inertial result is metric.", "",
          "Targets (issue): 6-DoF ATE ≤ 1 % of the path after Sim(3), rotation ≤ 1°; rotation-dominant "
          "angular-velocity error ≤ 5 %; with IMU, metric scale within 5 %.", ""]
    summary = twin_summary(sim)
    if summary:
        L += ["## Realistic sensors against the ideal one", "",
              "Means over the seeds; ratio = preset / ideal.", "",
              "| scene | motion | preset | visual ATE % ideal / preset / ratio | visual rotation ° ideal / preset / ratio | ω error % ideal / preset / ratio |",
              "|---|---|---|---|---|---|"]
        for t in summary:
            L.append(f"| {t['scene']} | {t['motion']} | {t['preset']} | "
                     + " | ".join(f"{a:.2f} / {b:.2f} / {q:.2f}" for a, b, q in
                                  (t["vis_ate_pct"], t["vis_rot_anchored_deg"], t["omega_err_pct"]))
                     + " |")
        L.append("")
    for scene in scenes:
        for preset in presets:
            sel = [r for r in sim if (r["scene"], r["preset"]) == (scene, preset)]
            L += [f"## Simulated {scene}, sensor `{preset}`", ""] + _sim_table(sel) + [""]
    failed = [r for r in sim if "vi_scale" not in r]
    L += ["\"Anchored\": no alignment, the first keyframe placed at the ground-truth pose; a Sim(3) "
          "alignment fitted to a short path can itself add degrees of rotation error. VI rows missing: "
          + ("; ".join(f"{r['scene']} {r['preset']} {r['motion']} seed {r['seed']}: {r['imu']}"
                       for r in failed) if failed else "none") + ".", "",
          "Reading the tables: on the rotation preset the camera travels only about 0.14 m, so the "
          "ATE in % of that path means little and the metric scale is not observable (the IMU "
          "fusion detects this and the visual result is kept); its target is the angular-velocity "
          "error. On the translation preset |ω| is small, so the relative ω error is large while "
          "the rotation itself is accurate (anchored column).", ""]
    if real:
        L += ["## Real data: ECD windows (no ground truth)", "",
              "Rotation-only solver, 2 ms windows (the windows hold 30,000 events over 5-50 ms). Hand-held "
              "motion in the Event Camera Dataset stays below about 15 rad/s; the rotation sequences are "
              "taken at high speed.", "",
              "| sequence | valid / windows | mean ω (rad/s, camera x y z) | |ω| range (rad/s) |", "|---|---|---|---|"]
        for r in real:
            m = r["omega_mean"]
            L.append(f"| {r['name']} | {r['valid']} / {r['windows']} | {m[0]:.2f} {m[1]:.2f} {m[2]:.2f} | "
                     f"{r['speed_min']:.2f}-{r['speed_max']:.2f} |")
        L.append("")
    L += ["## Lifetime-sharpened event images against fixed windows", "",
          "PCA flow; count images at 5 query times over the middle of each sequence, nearest splat "
          "(a bilinear splat spreads warped events over four pixels and lowers their variance even "
          "with exact flow), "
          "1 px Gaussian before measuring; each cell: mean events drawn / variance / gradient "
          "energy of the event-normalized image (definitions in docs/algorithms.md). "
          "`count_matched` draws the most recent valid-flow events, as many as the lifetime image: "
          "the fair comparison for the lifetime selection itself.", "",
          "| sequence | " + " | ".join(IMAGE_KINDS) + " |", "|---|" + "---|" * len(IMAGE_KINDS)]
    for r in sharp:
        L.append(f"| {r['name']} | " + " | ".join(f"{r[k][0]:.0f} / {r[k][1]:.2f} / {r[k][2]:.3f}"
                                                  for k in IMAGE_KINDS) + " |")
    L.append("")
    Path(out_md).parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(out_md) as f:
        f.write("\n".join(L) + "\n")
    log(f"wrote {out_md}")
    return sim
