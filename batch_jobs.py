"""The work of one batch job, run inside a Ray worker (or any process): flow, VO, evaluation,
and per-event flow on time shards whose concatenation equals the single-process run.

Nothing here imports Ray: :mod:`pcaflow.batch` wraps these functions in Ray tasks. Every
output is written atomically (:mod:`pcaflow.atomic`) into the job's folder; the functions
return small dicts of numbers for the job's status file and the report.

Time shards (:func:`flow_shard`, :func:`merge_shards`): shard ``k`` owns the events with
``a_k <= t < b_k``. Its worker streams the events from ``a_k - warmup_us`` through a fresh
estimator and keeps the rows of its own range. The flow of an event is a deterministic
function of the estimator state before it and the event, so shard ``k``'s rows equal the
single run's exactly when its state at ``a_k`` does. That is checked, not assumed: each shard
returns a digest of its state at ``a_k`` (after the warm-up) and at ``b_k`` (after its range),
both reduced by :func:`pcaflow.flow.state.state_digest` to what can still influence a later event; the merge
compares shard ``k``'s start digest with shard ``k-1``'s end digest, and recomputes a shard
whose seam does not match with twice the warm-up (at most back to the start of the recording,
where the state is the single run's by construction). Shard 0 is exact by construction.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import time
import traceback
from pathlib import Path

import numpy as np

from pcaflow.atomic import atomic_open, atomic_path
from pcaflow.config import to_toml
from pcaflow.errors import ConfigError, one_line
from pcaflow.flow.state import SHARDABLE_METHODS, state_digest

#: Warm-up factor on the longest memory horizon of the options (see :func:`default_warmup_us`).
HORIZON_FACTOR = 4
#: Warm-up in time constants of the activity filter's event-rate smoothing: after 40 tau the
#: start value weighs exp(-40) = 4e-18 of the rate, below float64 rounding (2^-53 = 1.1e-16).
RATE_TAU_FACTOR = 40
#: Events per chunk inside a job.
CHUNK_EVENTS = 500_000


def datasets_module(name: str):
    """``pcaflow.datasets.<name>``, wherever the datasets package keeps it (formats/, sim/ or
    top level)."""
    for prefix in ("pcaflow.datasets.formats.", "pcaflow.datasets.sim.", "pcaflow.datasets."):
        try:
            return importlib.import_module(prefix + name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and not (prefix + name).startswith(exc.name):
                raise
    raise ModuleNotFoundError(f"pcaflow.datasets has no module {name!r}")


# -- flow -----------------------------------------------------------------------------------------
def flow_options(method: str, overrides: dict) -> dict:
    """Flow defaults of ``method`` with the tables of ``overrides`` that apply to it."""
    from pcaflow.config import apply_overrides
    from pcaflow.flow.run import default_options
    opts = default_options(method)
    return apply_overrides(opts, {k: v for k, v in overrides.items() if k in opts},
                           source="configuration")


def default_warmup_us(method: str, options: dict) -> int:
    """Warm-up before a shard, µs: ``HORIZON_FACTOR`` times the longest memory of the options
    (refractory periods, the activity filter's longest support time, the oldest surface time
    a PCA fit may read and ``surface_refresh_us``, weighted ``max_age_us``), and at least
    ``RATE_TAU_FACTOR`` time constants of the event-rate smoothing when the activity filter is
    on. Defaults: 4 s (the activity support at the lowest rates and the PCA horizon of slow
    edges, 1 s each). The planarity window remembers fits, not time (its last
    ``pca.eigen_ratio_window``); a warm-up with fewer fits than that leaves a seam whose digest
    differs, and the merge recomputes it with a longer one."""
    h = [0]
    ref, act, pca = options.get("refractory"), options.get("activity"), options.get("pca")
    if ref is not None and ref.enabled:
        h += [ref.same_polarity_us, ref.opposite_polarity_us]
    if act is not None and act.enabled:
        h.append(act.longest_support_us())
    if pca is not None:
        h += [pca.longest_age_us(), pca.surface_refresh_us]
    if options.get("weighted") is not None:
        h.append(options["weighted"].max_age_us)
    w = HORIZON_FACTOR * max(h)
    if act is not None and act.enabled:
        w = max(w, RATE_TAU_FACTOR * act.rate_tau_us)
    return int(w)


def _flow_pass(seq, method, options, t_from, t_begin, t_end, progress=None):
    """Flow of ``seq``'s events with ``t_from <= t < t_end`` through one estimator
    (:func:`pcaflow.flow.run.run_flow`); returns (the ``(events, flow file columns)`` of the
    chunks with ``t >= t_begin``, the state digest at ``t_begin``, the digest at ``t_end``,
    events processed). ``None`` bounds are open; a digest is None where its bound is, or where
    the method's state has no digest (:data:`pcaflow.flow.state.SHARDABLE_METHODS`)."""
    from pcaflow.datasets.events import TimeRange
    from pcaflow.flow.run import run_flow
    src = seq.events if t_from is None and t_end is None else TimeRange(seq.events, t_from, t_end)
    marks = {k: t for k, t in (("start", t_begin), ("end", t_end)) if t is not None}
    digests = {}

    def on_state(t, est):
        for k, mark in marks.items():
            if mark == t and method in SHARDABLE_METHODS:
                digests[k] = state_digest(est, t)
    parts, n = [], 0
    for chunk in run_flow(src, method, options=options, camera=seq.camera,
                          chunk_events=CHUNK_EVENTS, progress=progress,
                          state_at=sorted(set(marks.values())), on_state=on_state):
        n += len(chunk)
        # run_flow cuts its chunks at t_begin: a chunk is all warm-up or all own rows
        if len(chunk) and (t_begin is None or chunk.events.t[0] >= t_begin):
            parts.append((chunk.events, chunk.columns()))
    return parts, digests.get("start"), digests.get("end"), n


def _write_flow(path: Path, width, height, method, parts_iter, rows: int | None) -> tuple[int, int]:
    """Write ``(events, columns)`` parts into the flow file ``path``; ``rows``: how many rows
    they hold, where known (the writer then places its columns in one pass)."""
    writer_cls = datasets_module("flow_file").FlowFileWriter
    n = n_valid = 0
    with writer_cls(path, width, height, method, rows_hint=rows) as w:
        for events, cols in parts_iter:
            w.append(events, cols)
            n += len(events)
            n_valid += int(cols["valid"].sum())
    return n, n_valid


def _write_flow_config(job_dir: Path, method, seq_path, options) -> None:
    with atomic_open(job_dir / "flow.npz.toml") as f:
        f.write(to_toml({"run": {"method": method, "sequence": str(seq_path)}, **options},
                        header=f"pcaflow batch: flow --method {method} {seq_path}"))


def run_flow_task(seq_path: str, job_dir: str, method: str, overrides: dict,
                  progress=None) -> dict:
    """Flow of the whole sequence into ``job_dir/flow.npz`` (+ ``flow.npz.toml``)."""
    from pcaflow.datasets import open_sequence
    job = Path(job_dir)
    options = flow_options(method, overrides)
    seq = open_sequence(seq_path)
    t0 = time.monotonic()
    parts, _, _, n_read = _flow_pass(seq, method, options, None, None, None, progress)
    n, n_valid = _write_flow(job / "flow.npz", seq.events.width, seq.events.height, method, parts,
                             sum(len(ev) for ev, _ in parts))
    _write_flow_config(job, method, seq_path, options)
    return {"events": n, "flow_valid": n_valid, "flow_coverage": n_valid / n if n else 0.0,
            "wall_s": time.monotonic() - t0}


def time_range(seq_path: str) -> tuple[int, int, int]:
    """(first t, last t, count) of a sequence's events, µs (one pass over the stream)."""
    from pcaflow.datasets import open_sequence
    first = last = None
    n = 0
    for chunk in open_sequence(seq_path).events.chunks(CHUNK_EVENTS):
        if len(chunk):
            first = int(chunk.t[0]) if first is None else first
            last = int(chunk.t[-1])
            n += len(chunk)
    if first is None:
        raise ConfigError(f"{seq_path}: no events to shard")
    return first, last, n


def shard_bounds(first_us: int, last_us: int, shard_us: int) -> list[tuple[int, int]]:
    """[a_k, b_k) of shards of ``shard_us`` covering ``first_us..last_us`` (the first shard
    starts at the first event)."""
    if shard_us <= 0:
        raise ConfigError(f"shard length must be positive, got {shard_us} us")
    edges = list(range(first_us, last_us + 1, shard_us)) + [last_us + 1]
    edges = sorted(set(edges))
    return list(zip(edges[:-1], edges[1:]))


def flow_shard(seq_path: str, job_dir: str, method: str, overrides: dict, k: int,
               bounds: tuple[int, int], first_us: int, warmup_us: int, progress=None) -> dict:
    """Flow rows of shard ``k`` (``bounds`` = [a, b) µs) into ``job_dir/shards/k.npz``, after
    a warm-up from ``a - warmup_us`` (shard 0 starts at the first event, no warm-up)."""
    from pcaflow.datasets import open_sequence
    a, b = bounds
    options = flow_options(method, overrides)
    seq = open_sequence(seq_path)
    t0 = time.monotonic()
    t_from = None if k == 0 else max(first_us, a - warmup_us)
    parts, d_start, d_end, n_read = _flow_pass(seq, method, options, t_from,
                                               None if k == 0 else a, b, progress)
    if k == 0:
        d_start = "exact"
    if t_from is not None and t_from <= first_us:
        d_start = "exact"           # the warm-up started at the recording's first event
    path = Path(job_dir) / "shards" / f"{k:05d}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **_stack(parts, seq.events.width, seq.events.height))
    return {"k": k, "path": str(path), "start": d_start, "end": d_end, "warmup_us": warmup_us,
            "t_from": t_from, "events_read": n_read, "wall_s": time.monotonic() - t0,
            "width": seq.events.width, "height": seq.events.height,
            "rows": sum(len(ev) for ev, _ in parts)}


def _stack(parts, width, height) -> dict[str, np.ndarray]:
    from pcaflow.datasets import EventArray
    if not parts:
        return {"t_us": np.empty(0, np.int64)}
    ev = EventArray.concatenate([p[0] for p in parts], width, height)
    out = {"t_us": ev.t, "x": ev.x, "y": ev.y, "p": ev.p}
    for name in parts[0][1]:
        out["col_" + name] = np.concatenate([p[1][name] for p in parts])
    return out


def _read_shard(path: str, width: int, height: int):
    from pcaflow.datasets import EventArray
    with np.load(path, allow_pickle=False) as z:
        if len(z["t_us"]) == 0:
            return None
        ev = EventArray.from_arrays(z["t_us"], z["x"], z["y"], z["p"], width, height)
        cols = {k[4:]: z[k] for k in z.files if k.startswith("col_")}
    return ev, cols


def merge_shards(seq_path: str, job_dir: str, method: str, overrides: dict, shards: list[dict],
                 bounds: list[tuple[int, int]], first_us: int) -> dict:
    """Check every seam (see the module docstring), recompute a shard with twice the warm-up
    until its start state matches the previous shard's end state, then concatenate the shards
    into ``job_dir/flow.npz``. Returns the counts and, per seam, the warm-up that made it
    exact and how many recomputations it took."""
    t0 = time.monotonic()
    shards = sorted(shards, key=lambda s: s["k"])
    seams = []
    for k in range(1, len(shards)):
        s, recomputed = shards[k], 0
        while s["start"] != "exact" and s["start"] != shards[k - 1]["end"]:
            wider = 2 * s["warmup_us"]
            s = flow_shard(seq_path, job_dir, method, overrides, k, bounds[k], first_us, wider)
            recomputed += 1
        shards[k] = s
        seams.append({"k": k, "warmup_us": s["warmup_us"], "recomputed": recomputed,
                      "from_start": s["start"] == "exact"})
    w, h = shards[0]["width"], shards[0]["height"]
    options = flow_options(method, overrides)

    def parts():
        for s in shards:
            part = _read_shard(s["path"], w, h)
            if part is not None:
                yield part

    rows = [s.get("rows") for s in shards]
    n, n_valid = _write_flow(Path(job_dir) / "flow.npz", w, h, method, parts(),
                             None if None in rows else sum(rows))
    _write_flow_config(Path(job_dir), method, seq_path, options)
    for s in shards:
        Path(s["path"]).unlink(missing_ok=True)
    with __import__("contextlib").suppress(OSError):
        (Path(job_dir) / "shards").rmdir()
    return {"events": n, "flow_valid": n_valid, "flow_coverage": n_valid / n if n else 0.0,
            "shards": len(shards), "seams": seams,
            "shard_wall_s": sum(s["wall_s"] for s in shards), "merge_wall_s": time.monotonic() - t0}


# -- simulated sequences -----------------------------------------------------------------------
def simulate_sequence(seq_dir: str, options) -> dict:
    """Simulate ``options`` (SimulatorOptions) into ``seq_dir``, an ECD folder that appears
    whole or not at all (:func:`write_simulation`); returns its event count and seconds."""
    sim = datasets_module("simulator")
    t0 = time.monotonic()
    result = sim.simulate(options)
    sim.write_simulation(seq_dir, result)
    return {"events": len(result.events), "wall_s": time.monotonic() - t0}


# -- VO and evaluation ----------------------------------------------------------------------------
def omega_error(result, gt) -> float:
    """Median over the valid windows of |omega_est - omega_gt| / |omega_gt| (the ground truth's
    body angular velocity at each window's middle)."""
    t_mid = np.array([(w.t_start_us + w.t_end_us) // 2 for w in result.windows], np.int64)
    if not len(t_mid):
        return float("nan")
    om_gt = gt.velocities(t_mid, outside="clip")[0]
    om = np.array([w.omega_rad_s for w in result.windows])
    ok = np.array([w.valid for w in result.windows])
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(om - om_gt, axis=1)[ok] / np.linalg.norm(om_gt, axis=1)[ok]
    err = err[np.isfinite(err)]
    return float(np.median(err)) if err.size else float("nan")


def run_vo_task(seq_path: str, job_dir: str, vo_config: dict, eval_options: dict | None,
                progress=None) -> dict:
    """VO into ``job_dir/traj.txt`` (+ ``traj.visual.txt`` with an IMU); with
    ``eval_options`` also the errors against the sequence's ground truth into ``eval.json``."""
    from pcaflow.datasets import open_sequence
    from pcaflow.vo.pipeline import run_vo
    seq = open_sequence(seq_path)
    t0 = time.monotonic()
    result = run_vo(seq, dict(vo_config), progress=progress)
    return _vo_outputs(seq, seq_path, Path(job_dir), result, time.monotonic() - t0, eval_options)


def _vo_outputs(seq, seq_path: str, job: Path, result, wall: float,
                eval_options: dict | None) -> dict:
    """Write a VO result's trajectories (and, with ``eval_options``, ``eval.json``); returns
    the job's metrics. The same for a single run and for joined shards."""
    import json
    tio = datasets_module("trajectory_io")
    tio.write_tum(job / "traj.txt", result.trajectory)
    if result.imu is not None:
        tio.write_tum(job / "traj.visual.txt", result.visual.as_trajectory())
    out = {"events": int(result.n_events), "keyframes": len(result.trajectory),
           "windows": len(result.windows), "degenerate_windows": int(result.degenerate),
           "imu": result.imu_status, "vo_wall_s": wall}
    if eval_options is None:
        return out
    if seq.groundtruth is None:
        raise ConfigError(f"{seq_path}: eval needs ground truth; the sequence has none")
    from pcaflow.vo.trajectory_metrics import evaluate_trajectory
    t1 = time.monotonic()
    e = evaluate_trajectory(result.trajectory, seq.groundtruth, **eval_options)
    rpe = e.rpe_time
    metrics = {
        "ate_m": float(e.ate_trans.rmse),
        "ate_percent": float(100 * e.ate_trans.rmse / e.path_length_m)
        if e.path_length_m > 0 else float("nan"),
        "rot_deg": float(e.ate_rot.rmse),
        "rpe_trans_m": float(np.sqrt(np.mean(rpe.trans_m ** 2)))
        if rpe is not None and len(rpe.trans_m) else float("nan"),
        "rpe_rot_deg": float(np.sqrt(np.mean(rpe.rot_deg ** 2)))
        if rpe is not None and len(rpe.rot_deg) else float("nan"),
        "omega_err": omega_error(result, seq.groundtruth),
        "drift_percent": float(e.drift_percent),
        "poses_compared": int(len(e.t_us)), "path_length_m": float(e.path_length_m),
        "scale": float(e.alignment.scale), "alignment": e.alignment.method,
    }
    with atomic_open(job / "eval.json") as f:
        json.dump({k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                   for k, v in metrics.items()}, f, indent=1)
    return {**out, **metrics, "eval_wall_s": time.monotonic() - t1}


# -- VO on time shards (pcaflow.vo.shards) -----------------------------------------------------
def vo_warmup_us(vo_config: dict) -> int:
    """Flow warm-up before a VO shard, µs: :func:`default_warmup_us` of the VO's flow options."""
    flow = {k: v for k, v in vo_config.items() if k not in ("vo", "egomotion")}
    return default_warmup_us(vo_config["vo"].flow_method, flow)


def vo_plan(seq_path: str, vo_config: dict, shard_us: int, warmup_us: int = 0,
            overlap_us: int = 0):
    """The VO shards of a sequence (:func:`pcaflow.vo.shards.plan_vo_shards`) on the whole
    run's keyframe grid; ``warmup_us`` 0: :func:`vo_warmup_us`; ``overlap_us`` 0:
    ``OVERLAP_WINDOWS`` windows. One pass to find the last event, plus the front-end's
    probe."""
    from pcaflow.datasets import open_sequence
    from pcaflow.vo.shards import plan_vo_shards
    _, last, _ = time_range(seq_path)
    return plan_vo_shards(open_sequence(seq_path), dict(vo_config), shard_us, last,
                          warmup_us=warmup_us or vo_warmup_us(vo_config),
                          overlap_us=overlap_us or None)


def vo_shard(seq_path: str, vo_config: dict, plan, k: int) -> dict:
    """Shard ``k``'s front-end (:func:`pcaflow.vo.shards.run_vo_shard`): its windows and
    measurements (small: a few per window), returned, not written."""
    from pcaflow.datasets import open_sequence
    from pcaflow.vo.shards import run_vo_shard
    t0 = time.monotonic()
    shard = run_vo_shard(open_sequence(seq_path), dict(vo_config), plan, k)
    return {"shard": shard, "wall_s": time.monotonic() - t0}


def vo_join(seq_path: str, job_dir: str, vo_config: dict, eval_options: dict | None, plan,
            shards: list[dict]) -> dict:
    """The shards joined into one trajectory (:func:`pcaflow.vo.shards.join_vo_shards`),
    written as :func:`run_vo_task` writes a single run's, with the join's scales."""
    from pcaflow.datasets import open_sequence
    from pcaflow.vo.shards import join_vo_shards
    seq = open_sequence(seq_path)
    t0 = time.monotonic()
    result, join = join_vo_shards(seq, dict(vo_config), plan, [s["shard"] for s in shards])
    out = _vo_outputs(seq, seq_path, Path(job_dir), result, time.monotonic() - t0, eval_options)
    out["vo_wall_s"] += sum(s["wall_s"] for s in shards)
    return {**out, "vo_shards": join.shards, "vo_scales": list(join.scales),
            "vo_scale_pairs": list(join.pairs), "vo_flow_exact": list(join.flow_exact),
            "vo_window_us": plan.window_us,
            "vo_warmup_us": plan.warmup_us, "vo_shard_wall_s": sum(s["wall_s"] for s in shards),
            "vo_join_wall_s": time.monotonic() - t0}


def guarded(fn, *args, **kwargs) -> dict:
    """``{"ok": True, "result": fn(...)}``, or ``{"ok": False, "error": one line,
    "traceback": text}`` for an exception a job raises (a job's failure is data, not a Ray
    retry: Ray retries only a lost worker)."""
    try:
        return {"ok": True, "result": fn(*args, **kwargs)}
    except Exception as exc:  # noqa: BLE001 -- every failure of one job is recorded, others go on
        return {"ok": False, "error": f"{type(exc).__name__}: {one_line(exc, 400)}"
                if not _is_user_error(exc) else one_line(exc, 400),
                "traceback": traceback.format_exc(), "pid": os.getpid()}


def _is_user_error(exc: BaseException) -> bool:
    from pcaflow.errors import PcaflowError
    return isinstance(exc, PcaflowError)


def asdict_options(cfg: dict) -> dict:
    """``{component: {field: value}}`` of a configuration of option dataclasses."""
    return {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else dict(v)
            for k, v in cfg.items()}
