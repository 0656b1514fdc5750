"""Visual odometry on time shards of one sequence, joined into one trajectory.

A long recording's VO runs as independent shards (one process each, e.g. Ray tasks in
``pcaflow batch``), whose windows are joined into ONE pose graph over all keyframes.

**The grid.** :func:`plan_vo_shards` runs the front-end on the recording's first
``vo.window_probe_us`` (the probe the whole-sequence run makes) and reads off what that run
would fix there: keyframe 0 ``t0_us`` (the time of the first event with valid flow), the
keyframe spacing ``window_us`` (which adapts to sparse recordings, see
:class:`~pcaflow.vo.frontend.VoOptions`) and, with ``solver = auto``, the scene model. Every
shard runs with that spacing and solver forced (:func:`shard_config`), so keyframe ``k`` is at
``t0 + k window_us`` in every shard. Shard ``s`` *owns* windows ``[K_s, K_{s+1})`` and solves
``[K_s - overlap, K_{s+1} + TAIL_WINDOWS)``; its flow starts ``warmup_us`` before its first
window, and its front-end starts exactly on the grid (:func:`run_vo_shard`: one stand-in
event on the grid point, whose flow time lies before it, so the front-end takes it as
keyframe 0 and drops it from every window).

**The join** (:func:`join_vo_shards`). Window ``j`` and every measurement ending at keyframe
``j + 1`` (its k -> k+1 pose, and the long baselines and bridges that end there) come from
the shard that owns window ``j``. Of the two shards that solve an overlap window, that is the
earlier one up to the seam: the front-end is causal, so a window's measurement depends on the
windows before it (the tracked plane, depth map and scale, the history of the long
baselines) and only on a few after it (the planar tracker's revisions), and the earlier shard
has all of that history while the later one starts fresh ``overlap`` windows before the
seam. Each shard's tracker starts at its own scale (``vo.initial_scale``), so the translations
of shard ``s`` are rescaled to shard 0's by the product of the scale ratios of consecutive
shards; each ratio is the median of ``|t_prev| / |t_s|`` over the k -> k+1 measurements of
the windows around the seam (``SCALE_WINDOWS`` before it, ``TAIL_WINDOWS`` after it) that both
shards measured with their own events (``WindowRecord.valid``); covariances are rescaled with
them (translation block ``s^2``, rotation-translation block ``s``). Then the same steps as
:func:`pcaflow.vo.pipeline.run_vo`: the trajectory starts at the first window the full model
estimated, one :func:`~pcaflow.vo.fusion.fuse_relative_poses` graph over all keyframes and,
with an IMU covering them, :func:`~pcaflow.vo.imu_fusion.fuse_with_imu` over the joined
measurements.

**What is exact.** The keyframe times (the single run's grid); the graph (the same factors
and kernel over the same keyframes, one measurement set per window, each window exactly once,
one global optimisation, not a chain of per-shard solutions); the IMU preintegration
between keyframes. The events of each window are the single run's, and so is their flow when
the warm-up reaches back far enough that the flow state at the shard's start equals the
single run's. That is checked, as the flow shards do: each shard hashes its flow state
(:func:`pcaflow.flow.state.state_digest`) at its first window after the warm-up and at the
next shard's first window, and the join compares the two at every seam
(``ShardJoin.flow_exact``: True where they agree, so that shard's flow is the single run's
event for event; False where the warm-up was shorter than the flow's memory, the join then
warning; None for flow methods without a digest). Shard 0's flow, and that of a shard whose
overlap reaches back to the recording's start, is the single run's by construction.

**What is approximate.** Each shard's front-end state (tracked plane and its normal, depth
map, constant-velocity stand-in, history of the long baselines) starts fresh at the shard's
first window, so a shard's measurements differ from the single run's even away from its
edges, by what the tracker's memory of earlier windows changed; ``overlap`` windows of
warm-up make that small, not zero (shard 0's windows are the single run's, and so are those
of a shard whose warm-up reaches the recording's start). The scale ratios are
estimates (their spread is in :class:`ShardJoin`). Measured on 4 s 6-DoF simulations:
``docs/batch.md``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Iterator

import numpy as np

from pcaflow.datasets.events import EventArray, TimeRange
from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import CalibrationError, ConfigError, TrajectoryError
from pcaflow.flow.chunk import FlowChunk
from pcaflow.flow.result import FlowResult
from pcaflow.flow.run import run_flow
from pcaflow.flow.state import SHARDABLE_METHODS, state_digest
from pcaflow.vo.frontend import STAND_INS, VoFrontend, VoOptions, WindowRecord
from pcaflow.vo.fusion import RelativePoseMeasurement
from pcaflow.vo.pipeline import (NO_CALIBRATION, VoResult, check_scene_model, default_vo_options,
                                 fuse_keyframes)

__all__ = ["OVERLAP_WINDOWS", "SCALE_WINDOWS", "TAIL_WINDOWS", "ShardJoin", "ShardSpan", "VoShard", "VoShardPlan",
           "join_vo_shards", "plan_vo_shards", "run_vo_shard", "run_vo_sharded", "shard_config"]

#: Windows a shard's front-end runs before its own range: the tracker's warm-up (1 s at 20 ms
#: windows). Measured on 4 s 6-DoF simulations: a fresh tracker's k -> k+1 rotations differ
#: from the single run's by up to 0.2 deg per window over its first 20-45 windows; with 30
#: windows the joined visual rotation of seed 1 is 0.4 deg (rms) off the single run's, with 50
#: 0.001 deg (docs/batch.md). At least ``max(vo.baselines, vo.bridge_windows)``.
OVERLAP_WINDOWS = 50
#: Windows a shard runs after its own range, so that the planar tracker's revisions of its last
#: windows have arrived: the single run's measurements differ only in a shard's last 2 windows.
TAIL_WINDOWS = 5
#: Windows before a seam (plus the tail after it) whose translations give the scale ratio: the
#: ones nearest the seam, where the later shard's tracker has settled most.
SCALE_WINDOWS = 10


@dataclasses.dataclass(frozen=True)
class ShardSpan:
    """Shard ``k`` in window indices of the whole run: it solves ``[first, last)`` and owns
    ``[own_start, own_end)``; ``last`` / ``own_end`` None: to the end of the recording."""

    k: int
    first: int
    own_start: int
    own_end: int | None
    last: int | None


@dataclasses.dataclass(frozen=True)
class VoShardPlan:
    """The whole run's keyframe grid (``t0_us``, ``window_us``, µs), its ``solver`` (and
    ``scene_model`` when ``auto`` chose it), ``n_windows`` (windows the recording covers up to
    ``last_us``, its last event), the ``shards``, ``warmup_us`` (flow before a shard's first
    window, µs) and ``overlap_windows``."""

    t0_us: int
    window_us: int
    solver: str
    scene_model: tuple | None
    n_windows: int
    last_us: int
    shards: tuple
    warmup_us: int
    overlap_windows: int


@dataclasses.dataclass(frozen=True, eq=False)
class VoShard:
    """One shard's front-end output in window indices of the whole run: ``records`` (one per
    window solved), ``measurements`` (as the front-end made them, in its own scale),
    ``n_events`` (events in the shard's own time range, so that the shards' sum is the
    recording's), ``events_read`` (including the warm-up), ``digest_start`` / ``digest_end``:
    the flow state's digest at its first window and at the next shard's (None: shard 0's
    start, the last shard's end, or a flow method without a digest)."""

    k: int
    records: list
    measurements: list
    n_events: int
    events_read: int
    digest_start: str | None = None
    digest_end: str | None = None


@dataclasses.dataclass(frozen=True)
class ShardJoin:
    """How the shards were joined: per shard its ``scales`` (factor on its translations, shard
    0 = 1), and per seam the overlap windows the ratio used (``pairs``) and the spread of the
    ratios (``ratio_iqr``: interquartile range / median; NaN without pairs), and whether the
    flow state at the seam equals the previous shard's (``flow_exact``: True, False, or None
    where the flow method has no digest)."""

    shards: int
    scales: tuple
    pairs: tuple
    ratio_iqr: tuple
    flow_exact: tuple = ()


# -- the plan ----------------------------------------------------------------------------------
def _split(config: dict | None) -> tuple[VoOptions, object, dict]:
    cfg = dict(config or default_vo_options())
    vo = cfg.pop("vo").validate()
    ego = cfg.pop("egomotion").validate()
    return vo, ego, cfg


def plan_vo_shards(seq: Sequence, config: dict | None, shard_us: int, last_us: int, *,
                   warmup_us: int, overlap_windows: int = OVERLAP_WINDOWS,
                   overlap_us: int | None = None) -> VoShardPlan:
    """Shards of about ``shard_us`` (rounded to whole windows) on the whole run's keyframe grid
    (module docstring). ``last_us``: time of the recording's last event; ``warmup_us``: flow
    before each shard's first window, µs; ``overlap_windows``: the tracker's warm-up, windows
    (or ``overlap_us``, µs, rounded up to whole windows, when given). One shard (the run
    unsharded) when the recording ends within the probe or holds fewer than two shards.
    ConfigError for bad arguments."""
    vo, ego, flow_options = _split(config)
    if shard_us <= 0:
        raise ConfigError(f"shard length must be positive, got {shard_us} us")
    if warmup_us < 0:
        raise ConfigError(f"warm-up must be >= 0, got {warmup_us} us")
    if seq.camera is None:
        raise CalibrationError(seq.path, NO_CALIBRATION)
    front = VoFrontend(seq.camera, vo, ego, imu=seq.imu)
    for chunk in run_flow(seq.events, vo.flow_method, options=flow_options):
        front.add(chunk)
        if front.window_us is not None:      # the probe has fixed the grid and the solver
            break
    whole = front.window_us is None
    if whole:
        front.finish()
    if front.window_us is None:
        raise ConfigError(f"{seq.path}: no event with valid flow: nothing to shard")
    t0, w = int(front.t0_us), int(front.window_us)
    if overlap_us is not None:
        overlap_windows = -(-int(overlap_us) // w)
    need = max(max(vo.baselines), vo.bridge_windows)
    if overlap_windows < need:
        raise ConfigError(f"overlap of {overlap_windows} windows of {w} us is too short: the "
                          f"long baselines and bridges span up to {need} windows "
                          f"(vo.baselines, vo.bridge_windows)")
    n = max(0, (int(last_us) + 1 - t0) // w)
    per = max(1, round(shard_us / w))
    count = 1 if whole else max(1, round(n / per))     # the last shard takes the rest
    if count > 1 and per < overlap_windows:
        raise ConfigError(f"shards of {shard_us} us ({per} windows of {w} us) are shorter than "
                          f"their overlap of {overlap_windows} windows; use shard_us >= "
                          f"{overlap_windows * w}")
    spans = []
    for k in range(count):
        own_start = k * per
        own_end = None if k == count - 1 else (k + 1) * per
        spans.append(ShardSpan(k, max(0, own_start - overlap_windows), own_start, own_end,
                               None if own_end is None else own_end + TAIL_WINDOWS))
    return VoShardPlan(t0, w, front.vo.solver, front.scene_model, n, int(last_us), tuple(spans),
                       int(warmup_us), int(overlap_windows))


def shard_config(config: dict | None, plan: VoShardPlan) -> dict:
    """``config`` with the whole run's keyframe spacing and solver forced: a shard's own probe
    would see other events and could choose another window length or scene model."""
    cfg = dict(config or default_vo_options())
    vo = cfg["vo"]
    cfg["vo"] = dataclasses.replace(
        vo, window_us=plan.window_us, solver=plan.solver, min_window_flow_events=0,
        min_windows=1, window_probe_us=plan.window_us,
        max_window_us=max(vo.max_window_us, plan.window_us),
        min_window_us=min(vo.min_window_us, plan.window_us))
    return cfg


# -- one shard ---------------------------------------------------------------------------------
def _rows(chunk: FlowChunk, sel: slice) -> FlowChunk:
    f = chunk.flow
    return FlowChunk(chunk.events[sel], FlowResult(**{
        k.name: None if getattr(f, k.name) is None else getattr(f, k.name)[sel]
        for k in dataclasses.fields(FlowResult)}), chunk.method)


def _grid_anchor(t_us: int, width: int, height: int, vo: VoOptions, method: str) -> FlowChunk:
    """One stand-in event at ``t_us`` with valid (zero) flow whose flow time is
    ``max_flow_delay_us`` before it: the front-end takes its time as keyframe 0 and drops it
    from every window (its flow time is before keyframe 0). With no flow delay
    (``max_flow_delay_us = 0`` or ``flow_delay_lifetimes = 0``) it lands in the shard's first
    window, which the join never takes; its planarity (inf) keeps it out of the ego-motion."""
    ev = EventArray.from_arrays(np.array([t_us], np.int64), np.zeros(1, np.uint16),
                                np.zeros(1, np.uint16), np.ones(1, np.int8), width, height)
    one = np.zeros(1)
    fast = np.full(1, 1e9)      # pixel speed: only the ``vo.min_speed_px_s`` gate reads it
    flow = FlowResult(fast, one, np.full(1, 1e-9), np.ones(1, bool), np.zeros(1, np.uint8),
                      vx_n=one, vy_n=one,
                      t_ref_us=np.array([t_us - vo.max_flow_delay_us - 1], np.int64),
                      planarity=np.full(1, np.inf))
    return FlowChunk(ev, flow, method)


def run_vo_shard(seq: Sequence, config: dict | None, plan: VoShardPlan, k: int,
                 progress: Callable[[int], None] | None = None) -> VoShard:
    """The front-end of shard ``k`` of ``plan`` (module docstring): flow from ``warmup_us``
    before its first window, the front-end from that window on the grid (shard 0: from the
    recording's start, as the single run), to the end of its last window. Returns its records
    and measurements in window indices of the whole run (its own scale)."""
    span = plan.shards[k]
    vo, ego, flow_options = _split(shard_config(config, plan))
    w, t0 = plan.window_us, plan.t0_us
    t_grid = t0 + span.first * w
    delay = vo.max_flow_delay_us if vo.flow_delay_lifetimes > 0 else 0
    t_end = None if span.last is None else t0 + span.last * w + delay
    t_read = None if span.first == 0 else t_grid - plan.warmup_us
    src = TimeRange(seq.events, t_read, t_end)
    own_a = None if span.own_start == 0 else t0 + span.own_start * w
    own_b = None if span.own_end is None else t0 + span.own_end * w
    front = VoFrontend(seq.camera, vo, ego, imu=seq.imu)
    n_own = 0
    if span.first > 0:
        front.add(_grid_anchor(t_grid, src.width, src.height, vo, vo.flow_method))
    # the flow state where this shard starts and where the next one does (module docstring)
    marks = {}
    if span.first > 0:
        marks[t_grid] = "start"
    if k + 1 < len(plan.shards):
        marks[t0 + plan.shards[k + 1].first * w] = "end"
    digests = {}

    def on_state(t, est):
        digests[marks[t]] = state_digest(est, t)

    for chunk in run_flow(src, vo.flow_method, options=flow_options,
                          progress=progress, state_at=tuple(marks),
                          on_state=on_state if vo.flow_method in SHARDABLE_METHODS else None):
        t = chunk.events.t
        a = 0 if own_a is None else int(np.searchsorted(t, own_a, "left"))
        b = len(t) if own_b is None else int(np.searchsorted(t, own_b, "left"))
        n_own += max(0, b - a)
        if span.first > 0:          # the front-end starts on the grid: no flow before it
            cut = int(np.searchsorted(t, t_grid, "left"))
            if cut == len(t):
                continue
            chunk = _rows(chunk, slice(cut, None)) if cut else chunk
        front.add(chunk)
    front.finish()
    if front.t0_us is not None and (front.t0_us != t_grid if span.first > 0 else front.t0_us != t0):
        raise TrajectoryError(seq.path, f"shard {k}: its keyframe 0 is at {front.t0_us} us, "
                              f"not on the whole run's grid ({t_grid} us)")
    records = [dataclasses.replace(r, k=r.k + span.first) for r in front.records]
    meas = [dataclasses.replace(m, i=m.i + span.first, j=m.j + span.first)
            for m in front.measurements]
    return VoShard(k, records, meas, n_own, src.events_read, digests.get("start"),
                   digests.get("end"))


# -- the join ----------------------------------------------------------------------------------
def _owner(plan: VoShardPlan, j: int) -> int:
    for s in plan.shards:
        if j >= s.own_start and (s.own_end is None or j < s.own_end):
            return s.k
    return -1


def _steps(shard: VoShard) -> dict[int, RelativePoseMeasurement]:
    return {m.i: m for m in shard.measurements if m.j == m.i + 1}


def _scale_ratio(prev: VoShard, cur: VoShard, seam: int) -> tuple[float, int, float]:
    """Median of ``|t_prev| / |t_cur|`` over the k -> k+1 measurements of the windows from
    ``SCALE_WINDOWS`` before window ``seam`` (``cur``'s first own window) to the end of
    ``prev`` that both shards measured with their own events; (ratio, pairs, IQR / median).
    1 without pairs (a rotation-only run has no scale)."""
    valid_prev = {r.k for r in prev.records if r.valid}
    valid_cur = {r.k for r in cur.records if r.valid and r.k >= seam - SCALE_WINDOWS}
    sp, sc = _steps(prev), _steps(cur)
    ratios = []
    for j in sorted(valid_prev & valid_cur & set(sp) & set(sc)):
        a, b = np.linalg.norm(sp[j].t_i_j), np.linalg.norm(sc[j].t_i_j)
        if a > 0 and b > 0 and np.isfinite(a / b):
            ratios.append(a / b)
    if not ratios:
        return 1.0, 0, math.nan
    q1, med, q3 = np.percentile(ratios, [25, 50, 75])
    return float(med), len(ratios), float((q3 - q1) / med)


def _rescaled(m: RelativePoseMeasurement, s: float) -> RelativePoseMeasurement:
    if s == 1.0:
        return m
    T = np.diag([1.0, 1.0, 1.0, s, s, s])
    return RelativePoseMeasurement(m.i, m.j, m.R_i_j, s * m.t_i_j, T @ m.covariance @ T)


def join_vo_shards(seq: Sequence, config: dict | None, plan: VoShardPlan,
                   shards: list[VoShard]) -> tuple[VoResult, ShardJoin]:
    """One trajectory from the shards of ``plan`` (module docstring): each window and the
    measurements ending after it from the shard that owns it, translations in shard 0's scale,
    one pose graph over all keyframes and, with an IMU, the visual-inertial fusion. The
    result is a :class:`VoResult` like :func:`run_vo`'s (``options``: ``config``).
    TrajectoryError when a shard is missing or lacks a window it owns."""
    cfg = dict(config or default_vo_options())
    vo, ego, flow_options = _split(cfg)
    by_k = {s.k: s for s in shards}
    if sorted(by_k) != list(range(len(plan.shards))):
        raise TrajectoryError(seq.path, f"join: expected shards 0..{len(plan.shards) - 1}, got "
                              f"{sorted(by_k)}")
    scales, pairs, iqr, exact = [1.0], [], [], []
    for k in range(1, len(plan.shards)):
        r, n, q = _scale_ratio(by_k[k - 1], by_k[k], plan.shards[k].own_start)
        scales.append(scales[-1] * r)
        pairs.append(n)
        iqr.append(q)
        a, b = by_k[k - 1].digest_end, by_k[k].digest_start
        # a shard that runs from the recording's start has the single run's flow by construction
        exact.append(True if plan.shards[k].first == 0 else
                     None if a is None or b is None else a == b)
        if exact[-1] is False:
            warnings.warn(f"{seq.path}: VO shard {k}: its flow state after the "
                          f"{plan.warmup_us} us warm-up differs from shard {k - 1}'s at the same "
                          f"time, so its flow is not the single run's (a longer warm-up fixes "
                          f"it)", stacklevel=2)
    records, measurements = [], []
    for s in plan.shards:
        got = {r.k: r for r in by_k[s.k].records}
        end = s.own_end if s.own_end is not None else max(got, default=s.own_start - 1) + 1
        missing = [j for j in range(s.own_start, end) if j not in got]
        if missing:
            raise TrajectoryError(seq.path, f"join: shard {s.k} has no window {missing[0]} of "
                                  f"its range [{s.own_start}, {end}) (no flow up to its end?)")
        records += [got[j] for j in range(s.own_start, end)]
        measurements += [_rescaled(m, scales[s.k]) for m in by_k[s.k].measurements
                         if _owner(plan, m.j - 1) == s.k and m.j <= end]
    if not measurements:
        raise ConfigError(f"{seq.path}: no window of {plan.window_us} µs with valid flow: the "
                          f"sequence is too short or has too few events for visual odometry")
    fused = fuse_keyframes(seq, vo, records, measurements, plan.t0_us, plan.window_us,
                           source="pose graph (joined shards)")
    result = VoResult(fused.trajectory, fused.visual, fused.imu, records,
                      sum(r.model in STAND_INS for r in records), fused.measurements,
                      fused.times, sum(s.n_events for s in shards),
                      {"vo": vo, "egomotion": ego, **flow_options}, fused.imu_note or "fused",
                      sum(r.model == "bridge" for r in records), plan.solver, plan.scene_model,
                      fused.chi2_ratio)
    # as run_vo: a general choice whose windows disagree beyond their covariances is checked
    # against a planar pass, here over the whole recording in this process (the single run's)
    result = check_scene_model(seq, cfg, result)
    return result, ShardJoin(len(shards), tuple(scales), tuple(pairs), tuple(iqr), tuple(exact))


# -- all in one process ------------------------------------------------------------------------
def run_vo_sharded(seq_factory: Callable[[], Sequence], config: dict | None, shard_us: int, *,
                   warmup_us: int, last_us: int, overlap_windows: int = OVERLAP_WINDOWS,
                   overlap_us: int | None = None) -> tuple[VoResult, ShardJoin, VoShardPlan]:
    """Plan, every shard in turn and the join in this process (what ``pcaflow batch`` spreads
    over Ray tasks). ``seq_factory()`` opens the sequence afresh for each pass (a reader is
    read once per pass); ``last_us``: its last event's time."""
    plan = plan_vo_shards(seq_factory(), config, shard_us, last_us, warmup_us=warmup_us,
                          overlap_windows=overlap_windows, overlap_us=overlap_us)
    shards = [run_vo_shard(seq_factory(), config, plan, s.k) for s in plan.shards]
    result, join = join_vo_shards(seq_factory(), config, plan, shards)
    return result, join, plan
