"""The paper's flow experiments (§5), on the simulator and on the real stripes recording.

Pure computation: runs methods on sequences and returns numbers and the per-event arrays the
report needs; writing Markdown and figures is the job of ``pcaflow.apps.flow_report``.

- Tables 2 (accuracy): checkerboard, translation- and rotation-dominant motion, every method,
  against the simulator's normal flow and against its full flow, with coverage.
- Table 1 (lifetime): the stripes scene (simulated, true lifetimes 6.0 and 12.0 ms) and the real
  ``stripes.mat``; the fullest 0.1 ms bin of each stripe's lifetime histogram and its share.
- Table 3/4 (time): µs per event of every method, median of several runs in one process.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from pcaflow.datasets.events import EventArray
from pcaflow.flow.estimator import METHODS, make_estimator
from pcaflow.flow.options import PAPER_PCA
from pcaflow.flow.metrics import FlowErrors, LifetimeStats, flow_errors, lifetime_stats
from pcaflow.flow.result import FlowResult

#: Every flow method, in the paper's order (:data:`pcaflow.flow.estimator.METHODS`).
ALL_METHODS = tuple(METHODS)

#: Variants reported beside the paper's methods: label -> (method, option overrides per
#: component). ``-paper``: :data:`pcaflow.flow.options.PAPER_PCA` (Algorithm 1 as printed: no
#: planarity test, no inlier refit, no refresh-free surface). ``+orient``: the weighted
#: regularization with the orientation weight ``cos^64`` (WeightedOptions.orientation_power; the
#: paper weights by time only).
ORIENTED_WEIGHTS = {"weighted": {"orientation_power": 64.0}}
VARIANTS = {"pca-paper": ("pca", PAPER_PCA), "pca-levels-paper": ("pca-levels", PAPER_PCA),
            "pca-weighted+orient": ("pca-weighted", ORIENTED_WEIGHTS)}


def variant_options(method: str, overrides: dict) -> dict:
    """Option dataclasses of ``method`` (its defaults) with ``overrides``:
    component name -> {field: value}."""
    import dataclasses as _dc
    from pcaflow.flow.run import default_options
    opts = default_options(method)
    for component, fields in overrides.items():
        opts[component] = _dc.replace(opts[component], **fields)
    return opts

#: The paper's Table 2: (relative AEPE, its std, AAE deg, its std) per sequence and method.
PAPER_TABLE2 = {
    "translation": {"pca": (0.069, 0.024, 7.872, 4.665), "pca-weighted": (0.061, 0.023, 5.671, 4.667),
                    "pca-levels": (0.046, 0.015, 6.599, 5.108), "plane": (0.158, 0.099, 13.158, 7.542),
                    "lk": (0.237, 0.085, 19.540, 8.25)},
    "rotation": {"pca": (0.081, 0.032, 11.854, 4.513), "pca-weighted": (0.075, 0.0401, 11.236, 3.345),
                 "pca-levels": (0.071, 0.048, 12.014, 4.868), "plane": (0.173, 0.054, 15.568, 6.540),
                 "lk": (0.275, 0.082, 22.634, 8.215)},
}
#: The paper's Table 1: (max bin ms, share %) for slow (6 ms) and fast (12 ms) stripes.
PAPER_TABLE1 = {"pca": ((5.35, 52.19), (10.65, 17.95)), "pca-weighted": ((5.55, 57.72), (11.05, 19.44)),
                "pca-levels": ((5.65, 38.58), (11.45, 15.11))}
#: The paper's Table 4 (µs/event, mean ± std); the paper's "Plane Fitting" is our "plane-sg".
PAPER_TIMES = {"lk": (3.32, 1.07), "plane-sg": (1.18, 0.74), "pca": (0.29, 0.05),
               "pca-weighted": (0.51, 0.06), "pca-levels": (0.78, 0.07)}
#: True lifetimes of the stripes, ms: the paper's errors (10.83 % for 5.35 ms, 11.25 % for
#: 10.65 ms) imply 6.0 ms for the stripes it calls "slow" and 12.0 ms for "fast".
STRIPES_TRUE_MS = {"slow_stripes": 6.0, "fast_stripes": 12.0}


@dataclasses.dataclass
class MethodRun:
    method: str
    result: FlowResult
    us_per_event: float          #: median over repeats, whole pipeline incl. filtering
    us_per_event_runs: list[float]


def run_method(events: EventArray, method: str, repeats: int = 3, options: dict | None = None,
               chunk_events: int = 1_000_000) -> MethodRun:
    """Run ``method`` over ``events`` ``repeats`` times (after a warm-up that compiles the
    kernels); returns the last result and the median time per event."""
    def once():
        est = make_estimator(method, events.width, events.height, **(options or {}))
        t0 = time.perf_counter()
        parts = [est.process(events[i:i + chunk_events]) for i in range(0, len(events), chunk_events)]
        dt = time.perf_counter() - t0
        return FlowResult.concatenate(parts) if parts else est.process(events), dt

    once() if len(events) < 50_000 else make_estimator(method, events.width, events.height,
                                                       **(options or {})).process(events[:20_000])
    runs = []
    res = None
    for _ in range(max(1, repeats)):
        res, dt = once()
        runs.append(dt * 1e6 / max(len(events), 1))
    return MethodRun(method, res, statistics.median(runs), runs)


@dataclasses.dataclass
class AccuracyRow:
    method: str
    vs_normal: FlowErrors
    vs_full: FlowErrors
    us_per_event: float
    lifetime_rel_error_median: float
    #: against the normal flow at the estimate's reference time ``t_ref_us`` (None: the method
    #: reports no reference time, or no ``gt_normal_at`` was given)
    vs_normal_at_ref: FlowErrors | None = None


def accuracy_table(events: EventArray, gt_normal: np.ndarray, gt_full: np.ndarray,
                   gt_lifetime_s: np.ndarray, methods=ALL_METHODS, repeats: int = 3,
                   signal: np.ndarray | None = None,
                   gt_normal_at=None) -> tuple[list[AccuracyRow], dict[str, MethodRun]]:
    """Errors of every method against the simulator's normal and full flow (px/s).

    ``signal``: mask of events that are not background noise; noise events have no ground
    truth and are excluded from the error statistics (but count in the coverage denominator).
    ``gt_normal_at(t_us, index)``: the normal flow (len(index), 2) of the events ``index`` at the
    times ``t_us`` (e.g. :meth:`SimulationResult.normal_flow_at`); with it, methods that report a
    reference time (``t_ref_us``, the PCA family) are also scored at that time.
    """
    rows, runs = [], {}
    m = np.ones(len(events), bool) if signal is None else np.asarray(signal, bool)
    for method in methods:
        if method in VARIANTS:
            base, ov = VARIANTS[method]
            run = run_method(events, base, repeats=repeats, options=variant_options(base, ov))
        else:
            run = run_method(events, method, repeats=repeats)
        run.method = method
        r = run.result
        ok = r.valid & m
        vn = flow_errors(r.vx, r.vy, ok, gt_normal[:, 0], gt_normal[:, 1])
        vf = flow_errors(r.vx, r.vy, ok, gt_full[:, 0], gt_full[:, 1])
        lt_ok = ok & np.isfinite(r.lifetime_s) & np.isfinite(gt_lifetime_s) & (gt_lifetime_s > 0)
        rel = np.abs(r.lifetime_s[lt_ok] - gt_lifetime_s[lt_ok]) / gt_lifetime_s[lt_ok]
        vr = None
        if gt_normal_at is not None and r.t_ref_us is not None:
            idx = np.flatnonzero(ok)
            at_ref = np.full((len(events), 2), np.nan)
            at_ref[idx] = gt_normal_at(r.t_ref_us[idx], idx)
            vr = flow_errors(r.vx, r.vy, ok, at_ref[:, 0], at_ref[:, 1])
        rows.append(AccuracyRow(method, vn, vf, run.us_per_event,
                                float(np.median(rel)) if rel.size else float("nan"), vr))
        runs[method] = run
    return rows, runs


@dataclasses.dataclass
class LifetimeRow:
    method: str
    slow: LifetimeStats    #: the stripes the paper calls "slow" (true 6.0 ms)
    fast: LifetimeStats    #: the stripes the paper calls "fast" (true 12.0 ms)
    coverage: float


def lifetime_table(events: EventArray, group: np.ndarray | None, methods=("pca", "pca-weighted", "pca-levels"),
                   bin_ms: float = 0.1) -> tuple[list[LifetimeRow], dict[str, MethodRun]]:
    """Table 1: per method, the fullest lifetime bin of each stripe group and its share.

    ``group`` per event: 0 = slow_stripes (6 ms), 1 = fast_stripes (12 ms), -1 = neither; None
    (a recording without labels): each method's events are grouped by their own estimated
    lifetime (:func:`stripe_groups_by_lifetime`). The share is the fraction of that group's events with a lifetime estimate that fall in the
    fullest bin.
    """
    rows, runs = [], {}
    for method in methods:
        if method in VARIANTS:
            base, ov = VARIANTS[method]
            run = run_method(events, base, repeats=1, options=variant_options(base, ov))
        else:
            run = run_method(events, method, repeats=1)
        r = run.result
        g = stripe_groups_by_lifetime(r.lifetime_s, r.valid) if group is None else group
        s = lifetime_stats(r.lifetime_s, r.valid & (g == 0), bin_ms=bin_ms,
                           true_ms=STRIPES_TRUE_MS["slow_stripes"])
        f = lifetime_stats(r.lifetime_s, r.valid & (g == 1), bin_ms=bin_ms,
                           true_ms=STRIPES_TRUE_MS["fast_stripes"])
        rows.append(LifetimeRow(method, s, f, float(r.valid.mean()) if len(r) else 0.0))
        runs[method] = run
    return rows, runs


def stripe_groups_by_lifetime(lifetime_s: np.ndarray, valid: np.ndarray, split_ms: float = 9.0) -> np.ndarray:
    """Groups for a recording without labels: estimated lifetime below ``split_ms`` -> slow
    stripes (6 ms), above -> fast stripes (12 ms) (the midpoint of the two true values)."""
    g = np.full(len(lifetime_s), -1, np.int8)
    lt = lifetime_s * 1e3
    g[valid & (lt < split_ms)] = 0
    g[valid & (lt >= split_ms)] = 1
    return g


#: Rows of the two stripe bands of the real ``stripes.mat`` (DVS128), as ``[start, stop)``:
#: the event histogram has the 12 ms band on rows 36-68 and the 6 ms band on rows 76-124 (both
#: moving toward -x, edges vertical within 1.5 deg); two rows of margin are left out.
REAL_STRIPES_ROWS = {"fast_stripes": (38, 66), "slow_stripes": (78, 122)}


def reference_lifetimes(events: EventArray, bands: dict, window_us: int = 100_000,
                        min_events: int = 200) -> tuple[np.ndarray, dict]:
    """Per-event reference lifetime (s) of a stripes recording from the stripes' own motion:
    per band of rows, polarity and ``window_us`` window, the speed along x by contrast
    maximization (:func:`pcaflow.flow.metrics.contrast_speed_x`), lifetime ``1 / |v|``. NaN
    outside the bands and in windows with fewer than ``min_events`` events.

    ``bands``: name -> (row start, row stop). Also returns, per band, the windows' speeds
    (px/s, absolute): an array (windows, 2) of the ON and OFF edges' speeds in time order, NaN
    where a window had too few events of that polarity. The window must let an edge move several pixels: on the
    simulated stripes (true 6 and 12 ms) the median reference is within 0.2 % of the truth with
    100 ms (8 px for a 12 ms edge) and reads 2 % / 6 % short with 50 / 25 ms (tests).
    """
    from pcaflow.flow.metrics import contrast_speed_x
    ref = np.full(len(events), np.nan)
    speeds = {}
    if len(events) == 0:
        return ref, {name: np.empty((0, 2)) for name in bands}
    t, x, y, pos = events.t, events.x, events.y, events.p > 0
    edges = np.arange(int(t[0]), int(t[-1]) + window_us, window_us)
    for name, (r0, r1) in bands.items():
        in_band = (y >= r0) & (y < r1)
        found = np.full((len(edges) - 1, 2), np.nan)
        for w, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            lo, hi = np.searchsorted(t, a), np.searchsorted(t, b)
            for k, polarity in enumerate((True, False)):
                idx = lo + np.flatnonzero(in_band[lo:hi] & (pos[lo:hi] == polarity))
                if idx.size < min_events:
                    continue
                v = abs(contrast_speed_x(t[idx], x[idx]))
                if v > 0:
                    ref[idx] = 1.0 / v
                    found[w, k] = v
        speeds[name] = found
    return ref, speeds


def stripes_rows(scene_info: dict, margin: int = 2) -> dict:
    """Bands of a simulated stripes scene (``SimulationResult.scene_info``) as
    :func:`reference_lifetimes` takes them, ``margin`` rows left out at each border."""
    return {b["name"]: (b["rows"][0] + margin, b["rows"][1] - margin) for b in scene_info["bands"]}


def reference_check(events: EventArray, reference_s: np.ndarray, true_s: np.ndarray,
                    signal: np.ndarray, bands: dict) -> dict:
    """Median reference / true lifetime per band, over the signal events that have both."""
    out = {}
    for name, (r0, r1) in bands.items():
        m = (np.asarray(signal, bool) & (events.y >= r0) & (events.y < r1)
             & np.isfinite(reference_s) & np.isfinite(true_s))
        out[name] = float(np.median(reference_s[m] / true_s[m])) if m.any() else float("nan")
    return out


@dataclasses.dataclass
class ReferenceRow:
    """Per-event lifetimes of one method against a per-event reference, per stripe band:
    band -> (events compared, median estimate / reference, median |estimate / reference - 1|)."""
    method: str
    bands: dict


def reference_table(runs: dict[str, MethodRun], events: EventArray, reference_s: np.ndarray,
                    bands: dict) -> list[ReferenceRow]:
    """:class:`ReferenceRow` of every run (``runs`` of :func:`lifetime_table`)."""
    rows = []
    for method, run in runs.items():
        r = run.result
        out = {}
        for name, (r0, r1) in bands.items():
            m = r.valid & (events.y >= r0) & (events.y < r1) & np.isfinite(reference_s)
            q = r.lifetime_s[m] / reference_s[m]
            out[name] = (int(m.sum()), float(np.median(q)) if q.size else float("nan"),
                         float(np.median(np.abs(q - 1))) if q.size else float("nan"))
        rows.append(ReferenceRow(method, out))
    return rows


#: Sequences no default was chosen on (the PCA defaults were tuned on other seeds and scenes,
#: docs/algorithms.md): (scene, motion, seed, sensor preset). Two with depth and occlusion.
HELD_OUT = (("checkerboard", "rotation", 11, "ideal"), ("shapes", "6dof", 12, "ideal"),
            ("cards", "translation", 13, "davis240c"), ("boxes", "6dof", 14, "davis240c"),
            ("natural", "6dof", 15, "davis240c"))


@dataclasses.dataclass
class HeldOutRow:
    """One method on one held-out sequence. ``all``: every signal event with an estimate
    against the normal flow; ``off_edge`` / ``near_edge``: those more / less than 2 px from an
    occlusion boundary (``near_edge`` None in a scene without one). ``own_normal_*``: median
    ``| |u| / (u_full . u / |u|) - 1 |``, the estimate's speed against the full flow projected
    on the estimate's own direction, off and near the boundaries."""
    scene: str
    motion: str
    seed: int
    preset: str
    method: str
    all: FlowErrors
    off_edge: FlowErrors
    near_edge: FlowErrors | None
    own_normal_off: float
    own_normal_near: float
    #: off the boundaries, against the normal flow at the estimate's reference time ``t_ref_us``
    #: (None for methods without one)
    off_edge_at_ref: FlowErrors | None = None


def own_normal_error(vx, vy, full: np.ndarray, mask: np.ndarray) -> float:
    """Median ``| |u| / (u_full . u_hat) - 1 |`` over ``mask``: how well an estimate's speed
    matches the true motion along its own direction (NaN where nothing is compared)."""
    m = np.asarray(mask, bool) & np.isfinite(vx) & np.isfinite(full).all(axis=1)
    speed = np.hypot(vx[m], vy[m])
    m_idx = np.flatnonzero(m)[speed > 0]
    speed = speed[speed > 0]
    if speed.size == 0:
        return float("nan")
    along = (full[m_idx, 0] * vx[m_idx] + full[m_idx, 1] * vy[m_idx]) / speed
    return float(np.median(np.abs(speed / np.abs(along) - 1)))


def held_out_rows(sim, scene: str, motion: str, seed: int, preset: str,
                  methods=("pca", "pca-weighted", "pca-levels")) -> list[HeldOutRow]:
    """:class:`HeldOutRow` of every method on one simulated sequence (``SimulationResult``)."""
    rows = []
    signal = ~sim.is_noise
    near = getattr(sim, "near_edge", None)
    near = np.zeros(len(sim.events), bool) if near is None else np.asarray(near, bool)
    gt = sim.normal_flow_px_s
    for method in methods:
        r = run_method(sim.events, method, repeats=1).result
        ok = r.valid & signal
        at_ref = None
        if r.t_ref_us is not None:
            idx = np.flatnonzero(ok & ~near)
            gt_ref = np.full((len(sim.events), 2), np.nan)
            gt_ref[idx] = sim.normal_flow_at(r.t_ref_us[idx], idx)
            at_ref = flow_errors(r.vx, r.vy, ok & ~near, gt_ref[:, 0], gt_ref[:, 1])
        rows.append(HeldOutRow(
            scene, motion, seed, preset, method, flow_errors(r.vx, r.vy, ok, gt[:, 0], gt[:, 1]),
            flow_errors(r.vx, r.vy, ok & ~near, gt[:, 0], gt[:, 1]),
            flow_errors(r.vx, r.vy, ok & near, gt[:, 0], gt[:, 1]) if near.any() else None,
            own_normal_error(r.vx, r.vy, sim.flow_px_s, ok & ~near),
            own_normal_error(r.vx, r.vy, sim.flow_px_s, ok & near), at_ref))
    return rows
