"""Visual odometry on per-event flow: events -> flow -> ego-motion per window -> pose graph.

:func:`run_vo` streams a sequence through one flow estimator (normal flow in normalized camera
coordinates, needs a calibration), cuts the flow into windows of ``window_us`` whose boundaries
are the keyframes, estimates the camera twist of every window with a tracker that keeps one
scale across windows (:class:`~pcaflow.vo.egomotion.PlanarTracker` or
:class:`~pcaflow.vo.egomotion.DepthScaleTracker`), turns it into relative poses over several
baselines (k -> k+1 from each window; k -> k+b from windows b times as long) and fuses them in
a GTSAM pose graph (batch Levenberg-Marquardt or iSAM2). With an IMU, preintegrated IMU
factors give metric scale and gravity (:func:`~pcaflow.vo.imu_fusion.fuse_with_imu`).

Windows whose estimate fails (too few events, parallel flow directions, ...) do not stop the
run: their k -> k+1 measurement is the previous twist (constant velocity) with a large
covariance, so the graph stays connected; they are counted in ``VoResult.degenerate``.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable

import numpy as np

from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import CalibrationError, ConfigError, TrajectoryError
from pcaflow.flow.options import PLANAR_PCA
from pcaflow.flow.run import default_options, iter_flow
from pcaflow.vo.egomotion import (DepthScaleTracker, EgoMotionEstimate, EgoMotionOptions,
                                  PlanarTracker, estimate_window, relative_pose)
from pcaflow.vo.fusion import FusionResult, RelativePoseMeasurement, fuse_relative_poses
from pcaflow.vo.motion_field import se3_exp


@dataclasses.dataclass(frozen=True)
class VoOptions:
    """Options of :func:`run_vo` (the ``[vo]`` table of a configuration).

    ``flow_method``: per-event flow method (``pca`` and its variants); ``window_us``: keyframe
    spacing and ego-motion window, µs; ``solver``: ``planar`` (one scene plane; tracks its
    distance as the scale), ``general`` (unknown depths, per-cell inverse depth map carries the
    scale) or ``rotation`` (pure rotation); ``baselines``: measured keyframe gaps (1 = k -> k+1;
    2 adds k -> k+2 from windows of twice the length, ...); ``max_events_per_window``: valid-flow
    events used per window (an evenly spaced, deterministic subsample); ``robust``: kernel of the
    pose-graph factors (``huber``, ``cauchy``, ``none``); ``fusion``: ``batch`` or ``isam2``;
    ``use_imu``: fuse the sequence's IMU when it has one; ``anchor``: ``groundtruth`` puts the
    first keyframe at the ground-truth pose when the sequence has one (so that the estimate is in
    the sequence's world frame), ``identity`` at the origin; ``initial_scale``: the plane
    distance (planar) or the first speed (general) in the output's units (1: the run is off from
    the truth by one global scale); ``degenerate_sigma``: standard deviation (rad/s, units/s)
    of the constant-velocity stand-in for a failed window; ``min_speed_px_s``: events with a
    slower normal flow (px/s) are not used by the ego-motion (slow edges have long lifetimes,
    few supporting events in the PCA neighbourhood and over-estimated speeds);
    ``flow_delay_lifetimes``, ``max_flow_delay_us``: an event's flow describes the edge over the
    support behind it, so it is assigned to the window of its flow's time, not of ``t``: the
    PCA methods report that time (``t_ref_us``, the centroid of the fit's support; median 1.66
    lifetimes before ``t`` on the checkerboard); for the baselines it is estimated as
    ``t - min(k lifetime, max)``. Measured with the estimate on the 6-DoF simulation (seed 0):
    per-window angular-velocity error 15.3 % without the delay, 10.7 % with k = 1, 8.6 % with
    k = 1.5, 12.2 % with k = 2. The delay is capped at ``max_flow_delay_us`` either way.
    ``max_eigen_ratio``, ``min_planar_events``: the planarity test of the PCA flow, applied per
    window by the VO (the flow runs with its own test off and reports each estimate's
    ``planarity``, ``l_min / l_mid``): a window uses its events with a ratio of at most
    ``max_eigen_ratio``, or, where fewer than ``min_planar_events`` pass, its
    ``min_planar_events`` most planar ones (if it has that many). A fixed 0.05 keeps 77-85 %
    of the estimates on the simulator and 73 % / 55 % on the real ECD shapes_rotation /
    boxes_translation windows, but 0.01 % on the real IMU_translBoxes recording, whose sparse,
    dotted edges make every plane thick; the budget keeps the test where it costs little and
    relaxes it where it would leave a window without events. Flow methods without a planarity
    (the baselines) are not gated.
    ``min_window_flow_events``, ``max_window_us``, ``window_probe_us``: the keyframe spacing is
    the smallest multiple of ``window_us`` that holds ``min_window_flow_events`` valid-flow
    events at the flow rate of the recording's first ``window_probe_us`` (at most
    ``max_window_us``); a recording with enough flow keeps ``window_us``. The simulator gives
    ~10,000 flow events per 20 ms, the real ECD windows ~700-900, the real IMU_translBoxes
    (DAVIS240C, sparse edges) ~130, which a 20 ms window cannot solve.
    ``plane_normal_gain``: planar solver, the tracker's ``normal_gain``: the smallest gain with
    which the tracked plane normal moves towards each window's own (a Kalman gain from the two
    normals' variances when larger); the k -> k+1 twist, the long baselines and the bridges are
    fitted with the tracked plane. 0: each window's own 8-parameter fit, no tracked plane.
    Measured on the 6-DoF simulation: ``docs/algorithms.md``, "Tracked plane normal" and "The
    plane, once known, everywhere".
    """

    flow_method: str = "pca"
    window_us: int = 20_000
    solver: str = "planar"
    baselines: tuple[int, ...] = (1, 2)
    max_events_per_window: int = 4000
    robust: str = "huber"
    fusion: str = "batch"
    use_imu: bool = True
    anchor: str = "groundtruth"
    initial_scale: float = 1.0
    degenerate_sigma: float = 1.0
    min_speed_px_s: float = 0.0
    flow_delay_lifetimes: float = 1.5
    max_flow_delay_us: int = 50_000
    bridge_windows: int = 3
    plane_normal_gain: float = 0.1
    max_eigen_ratio: float = 0.05
    min_planar_events: int = 150
    min_window_flow_events: int = 400
    max_window_us: int = 200_000
    window_probe_us: int = 200_000

    def validate(self) -> "VoOptions":
        def bad(name, expected):
            raise ConfigError(f"option vo.{name}={getattr(self, name)!r} is invalid: expected {expected}")
        if self.flow_method not in ("pca", "pca-weighted", "pca-levels", "plane", "plane-sg", "lk"):
            bad("flow_method", "a flow method name")
        if not (isinstance(self.window_us, int) and self.window_us >= 500):
            bad("window_us", "an integer >= 500 µs")
        if self.solver not in ("planar", "general", "rotation"):
            bad("solver", "planar, general or rotation")
        if not (isinstance(self.baselines, tuple) and self.baselines and self.baselines[0] == 1
                and all(isinstance(b, int) and b >= 1 for b in self.baselines)
                and list(self.baselines) == sorted(set(self.baselines))):
            bad("baselines", "increasing integers starting with 1")
        if not (isinstance(self.max_events_per_window, int) and self.max_events_per_window >= 100):
            bad("max_events_per_window", "an integer >= 100")
        if self.robust not in ("huber", "cauchy", "none"):
            bad("robust", "huber, cauchy or none")
        if self.fusion not in ("batch", "isam2"):
            bad("fusion", "batch or isam2")
        if self.anchor not in ("groundtruth", "identity"):
            bad("anchor", "groundtruth or identity")
        if not (self.initial_scale > 0 and np.isfinite(self.initial_scale)):
            bad("initial_scale", "a positive number")
        if not (self.degenerate_sigma > 0):
            bad("degenerate_sigma", "a positive number")
        if not (0 <= self.flow_delay_lifetimes < 10):
            bad("flow_delay_lifetimes", "a number in [0, 10)")
        if not (isinstance(self.max_flow_delay_us, int) and self.max_flow_delay_us >= 0):
            bad("max_flow_delay_us", "an integer >= 0")
        if not (isinstance(self.bridge_windows, int) and 1 <= self.bridge_windows <= 8):
            bad("bridge_windows", "an integer in [1, 8]")
        if not (isinstance(self.plane_normal_gain, (int, float)) and 0 <= self.plane_normal_gain < 1):
            bad("plane_normal_gain", "a number in [0, 1)")
        if not (isinstance(self.max_eigen_ratio, (int, float)) and 0 < self.max_eigen_ratio <= 1):
            bad("max_eigen_ratio", "a ratio in (0, 1]")
        if not (isinstance(self.min_planar_events, int) and self.min_planar_events >= 0):
            bad("min_planar_events", "an integer >= 0")
        if not (isinstance(self.min_window_flow_events, int) and self.min_window_flow_events >= 0):
            bad("min_window_flow_events", "an integer >= 0")
        if not (isinstance(self.max_window_us, int) and self.max_window_us > 0):
            bad("max_window_us", "an integer > 0 µs (never below window_us in effect)")
        if not (isinstance(self.window_probe_us, int) and self.window_probe_us > 0):
            bad("window_probe_us", "an integer > 0 µs")
        return self


@dataclasses.dataclass(frozen=True)
class WindowRecord:
    """One window's ego-motion, for reports: times in µs, twist in the camera frame."""

    k: int
    t_start_us: int
    t_end_us: int
    n_flow_events: int
    valid: bool
    reason: str
    omega_rad_s: tuple[float, float, float]
    v_units_s: tuple[float, float, float]
    n_inliers: int


@dataclasses.dataclass(frozen=True, eq=False)
class VoResult:
    """``trajectory``: the final estimate (visual-inertial when an IMU was fused, else visual);
    ``visual``: the visual-only pose graph; ``imu``: the visual-inertial result or None;
    ``windows``: per-window ego-motion; ``degenerate``: windows replaced by constant velocity;
    ``measurements``: the relative poses that went into the graph; ``keyframes_us``: keyframe
    times, from the start of the first window with a valid estimate (``windows`` lists all);
    ``n_events``: events read;
    ``options``: the configuration used (component name -> options); ``imu_status``: "fused"
    or why the IMU was not used."""

    trajectory: object
    visual: FusionResult
    imu: object | None
    windows: list[WindowRecord]
    degenerate: int
    measurements: list[RelativePoseMeasurement]
    keyframes_us: np.ndarray
    n_events: int
    options: dict
    imu_status: str = ""
    bridged: int = 0


#: Ego-motion settings of the VO pipeline: fewer LMedS draws and IRLS iterations than the
#: solver's defaults keep the pipeline near real time. Measured on the 6-DoF simulation (2 s,
#: seeds 0 and 1): per-window angular-velocity error unchanged (9.3 % / 6.9 %), ATE within noise
#: (2.38 % / 1.53 % against 2.38 % / 1.44 %), ego-motion time down by a third. IRLS tolerance
#: 1e-4 instead of 1e-6: the same visual and visual-inertial ATE and rotation to 0.01 on six
#: 6-DoF seeds, the pipeline ~5 % faster (1e-3 changes rotations by up to 0.02 deg).
VO_EGOMOTION = EgoMotionOptions(lmeds_iterations=50, irls_max_iterations=10, irls_tolerance=1e-4)


def default_vo_options(flow_method: str = "pca") -> dict:
    """The full configuration of a VO run with its defaults: ``vo``, ``egomotion``
    (:data:`VO_EGOMOTION`) and the flow method's components; the PCA methods with the
    ``+planar`` options (:data:`pcaflow.flow.options.PLANAR_PCA`: corner and burst estimates
    rejected, each plane refitted on its inliers). On the 6-DoF simulation they halve the
    robust rms of the normal-flow equations the ego-motion solves (pca 6.9 -> 3.2 px/s) and
    the visual ATE (docs/algorithms.md). For ``pca`` the planarity test moves to the VO, which
    applies it per window with an event budget (``VoOptions.max_eigen_ratio``,
    ``min_planar_events``): the flow runs with ``max_eigen_ratio = 1`` and reports each
    estimate's ratio."""
    flow = default_options(flow_method)
    for component, fields in PLANAR_PCA.items():
        if component in flow:
            flow[component] = dataclasses.replace(flow[component], **fields)
    vo = VoOptions(flow_method=flow_method)
    if flow_method == "pca":
        vo = dataclasses.replace(vo, max_eigen_ratio=flow["pca"].max_eigen_ratio)
        flow["pca"] = dataclasses.replace(flow["pca"], max_eigen_ratio=1.0)
    return {"vo": vo, "egomotion": VO_EGOMOTION, **flow}


#: Share of planar estimates below which a window's planarity test is relaxed to its budget:
#: 77-85 % pass on the simulator, 55-73 % on the real ECD windows, 0.01 % on IMU_translBoxes.
_THICK_SHARE = 0.1


def _planar_events(data, max_ratio: float, budget: int):
    """The events of a window ``(t, xn, yn, vxn, vyn, planarity)`` that the ego-motion uses:
    planarity at most ``max_ratio``; or, where fewer than ``budget`` and fewer than
    :data:`_THICK_SHARE` of the window pass (a recording whose planes are all thick) and the
    window holds at least ``budget``, its ``budget`` most planar. A window with little flow
    (the surfaces filling at the start) or with a normal share of planar estimates gains only
    corners from relaxing: on 6-DoF seed 3 relaxing every window below 150 planar events
    started the trajectory 0.1 s earlier on poor windows (rotation 0.32 -> 0.97 deg). NaN
    planarity is not gated. Returns the 5 arrays without the planarity, in window order."""
    *arrs, ratio = data
    keep = ~(ratio > max_ratio)
    if keep.sum() < min(budget, _THICK_SHARE * len(ratio)) and budget <= len(ratio):
        order = np.argsort(np.where(np.isnan(ratio), -np.inf, ratio), kind="stable")
        keep = np.zeros(len(ratio), bool)
        keep[order[:budget]] = True
    if keep.all():
        return tuple(arrs)
    return tuple(a[keep] for a in arrs)


class _Windows:
    """Buffers valid-flow events by window: window k holds flow times in [t0 + k w, t0 + (k+1) w).

    Flow times are at most ``max_delay_us`` before the event times, so window k is complete once
    the stream has reached ``t0 + (k+1) w + max_delay_us``. ``t0`` is the time of the first
    event with flow (set by the caller, else the first flow time); events whose flow time falls
    before it are not used and are counted in ``dropped``.
    """

    def __init__(self, window_us: int, max_delay_us: int):
        self.w = window_us
        self.max_delay = max_delay_us
        self.t0 = None
        self.parts: dict[int, list] = {}
        self.dropped = 0

    def add(self, t_flow, xn, yn, vxn, vyn, planarity, t_now: int) -> list[int]:
        """Add events (any order of ``t_flow``); returns the windows completed once the stream
        has reached ``t_now`` (in order)."""
        if len(t_flow):
            if self.t0 is None:
                self.t0 = int(t_flow.min())
            k = (t_flow - self.t0) // self.w
            keep = k >= 0
            self.dropped += int((~keep).sum())
            order = np.argsort(k, kind="stable")
            order = order[keep[order]]
            ks = k[order]
            bounds = np.flatnonzero(np.diff(ks)) + 1
            for s, e in zip(np.r_[0, bounds], np.r_[bounds, len(ks)]):
                if e > s:
                    sel = order[s:e]
                    self.parts.setdefault(int(ks[s]), []).append(
                        (t_flow[sel], xn[sel], yn[sel], vxn[sel], vyn[sel], planarity[sel]))
        if self.t0 is None:
            return []
        last_complete = (t_now - self.max_delay - self.t0) // self.w - 1
        return sorted(j for j in self.parts if j <= last_complete)

    def pop(self, j: int):
        parts = self.parts.pop(j, [])
        if not parts:
            return tuple(np.empty(0) for _ in range(6))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(6))

    def remaining(self) -> list[int]:
        return sorted(self.parts)


def _subsample(arrs, n_max: int):
    n = len(arrs[0])
    if n <= n_max:
        return arrs
    idx = np.linspace(0, n - 1, n_max).round().astype(np.int64)
    return tuple(a[idx] for a in arrs)


def run_vo(seq: Sequence, config: dict | None = None,
           progress: Callable[[int], None] | None = None,
           on_window: Callable[[int, EgoMotionEstimate], None] | None = None,
           on_flow: Callable | None = None, chunk_events: int | None = None) -> VoResult:
    """Visual odometry over a whole sequence (see the module docstring).

    ``config``: component name -> options (defaults: :func:`default_vo_options`);
    ``progress(events_done)``; ``on_flow(events, columns)`` (each chunk) and
    ``on_window(k, t_end_us, estimate)`` (each window, ``t_end_us`` its exclusive end) are
    called as the run goes (for visualization). ``chunk_events``: events per flow chunk
    (default: the flow module's); the result does not depend on it.
    """
    cfg = dict(config or default_vo_options())
    vo: VoOptions = cfg.pop("vo").validate()
    ego: EgoMotionOptions = cfg.pop("egomotion").validate()
    flow_options = cfg
    if seq.camera is None:
        raise CalibrationError(seq.path, "visual odometry needs a camera calibration (calib.txt "
                               "or a calibration file); this sequence has none")
    camera = seq.camera
    if vo.solver == "planar":
        tracker = PlanarTracker(ego, distance=vo.initial_scale, normal_gain=vo.plane_normal_gain)
    elif vo.solver == "general":
        tracker = DepthScaleTracker(ego, initial_speed=vo.initial_scale)
    else:
        tracker = None
    ego_solver = dataclasses.replace(ego, solver=vo.solver)
    rotation_solver = dataclasses.replace(ego, solver="rotation")
    wins: _Windows | None = None    # made once the probe has chosen the window length
    history: deque = deque(maxlen=max(max(vo.baselines), vo.bridge_windows))
    measurements: list[RelativePoseMeasurement] = []
    records: list[WindowRecord] = []
    last_twist = (np.zeros(3), np.zeros(3))
    degenerate = 0
    bridged = 0
    n_events = 0
    t_last = None
    dt = big = None

    def start(w_us: int) -> None:
        nonlocal wins, dt, big
        wins = _Windows(w_us, vo.max_flow_delay_us if vo.flow_delay_lifetimes > 0 else 0)
        dt = w_us * 1e-6
        big = np.diag([vo.degenerate_sigma ** 2 * dt * dt] * 6)

    # planar tracker: update index -> (index in measurements, index in records) of the k -> k+1
    # measurement taken from it, so that a later branch decision can revise it
    planar_taken: dict[int, tuple[int, int]] = {}

    def revise(revisions: dict) -> None:
        for u, new in revisions.items():
            m_i, r_i = planar_taken[u]
            R, tr, cov = relative_pose(new, dt)
            old = measurements[m_i]
            measurements[m_i] = RelativePoseMeasurement(old.i, old.j, R, tr, _graph_cov(cov))
            records[r_i] = dataclasses.replace(
                records[r_i], omega_rad_s=tuple(float(a) for a in new.omega_rad_s),
                v_units_s=tuple(float(a) for a in new.v))

    def solve(j: int, data) -> None:
        nonlocal last_twist, degenerate, bridged
        n_flow = len(data[0])
        data = _planar_events(data, vo.max_eigen_ratio, vo.min_planar_events)
        sub = _subsample(data, vo.max_events_per_window)
        if tracker is not None:
            est = tracker.update(sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64))
            if vo.solver == "planar" and est.valid:
                planar_taken[tracker.n_updates - 1] = (len(measurements), len(records))
        else:
            est = estimate_window(sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64), ego_solver)
        if on_window is not None:
            on_window(j, int(wins.t0 + (j + 1) * wins.w), est)
        if est.valid:
            R, tr, cov = relative_pose(est, dt)   # (planar: its index is in planar_taken)
            if vo.solver == "rotation":
                cov = cov + np.diag([0, 0, 0] + [vo.degenerate_sigma ** 2 * dt * dt] * 3)
            omega, v = est.omega_rad_s, est.v if vo.solver != "rotation" else np.zeros(3)
            last_twist = (omega.copy(), v.copy())
        else:
            # the window's own events failed: estimate it together with the windows before it
            # (the measurement j+1-b -> j+1 keeps its real covariance); the k -> k+1 stand-in
            # below keeps the graph connected either way
            bridge = _bridge(data, history, vo, ego_solver, tracker, dt)
            if bridge is not None:
                bridged += 1
                b, R_b, t_b, cov_b, last_twist = bridge
                measurements.append(RelativePoseMeasurement(j + 1 - b, j + 1, R_b, t_b, cov_b))
            else:
                degenerate += 1
            cov = big.copy()
            if est.omega_valid:
                omega = est.omega_rad_s
                cov[:3, :3] = _rotation_cov(est.omega_covariance, dt, big[:3, :3])
            elif bridge is not None:
                omega = last_twist[0]
            else:
                # the full model failed (no plane, parallel directions, ...): the rotation-only
                # model on the same events still measures omega whenever it is well posed (its
                # translational flow then adds to its residual scale and covariance)
                rot = estimate_window(sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64),
                                      rotation_solver)
                if rot.valid:
                    omega = rot.omega_rad_s
                    cov[:3, :3] = _rotation_cov(rot.covariance, dt, big[:3, :3])
                else:
                    omega = last_twist[0]
            v = last_twist[1]
            R, tr = se3_exp(omega, v, dt)
        measurements.append(RelativePoseMeasurement(j, j + 1, R, tr, _graph_cov(cov)))
        records.append(WindowRecord(j, int(wins.t0 + j * wins.w), int(wins.t0 + (j + 1) * wins.w),
                                    n_flow, bool(est.valid), est.reason.name,
                                    tuple(float(a) for a in omega), tuple(float(a) for a in v),
                                    int(est.n_inliers)))
        # longer baselines: one window over the last b windows, scaled like the tracker
        history.append(data)
        for b in vo.baselines[1:]:
            # (an open planar branch choice: which candidate of the long window would match it
            # is not known yet, so the long baselines wait for a resolved tracker)
            if len(history) < b or not est.valid or vo.solver == "rotation" or est.ambiguous:
                continue
            span = _span_pose(list(history)[-b:], tracker, vo, ego_solver, dt)
            if span is not None:
                _, R, tr, cov = span
                measurements.append(RelativePoseMeasurement(j + 1 - b, j + 1, R, tr, cov))
        if vo.solver == "planar":
            revise(tracker.take_revisions())

    def feed(items) -> None:
        for item in items:
            for j in wins.add(*item):
                _fill_gaps(j, records, solve, wins)
                solve(j, wins.pop(j))

    t_first = None
    pending: list = []     # flow chunks not yet in windows (all of them during the probe)
    chunking = {} if chunk_events is None else {"chunk_events": int(chunk_events)}
    for events, cols in iter_flow(seq.events, vo.flow_method, options=flow_options, camera=camera,
                                  progress=progress, **chunking):
        n_events += len(events)
        if len(events):
            t_last = int(events.t[-1])
        if on_flow is not None:
            on_flow(events, cols)
        ok = cols["valid"]
        if vo.min_speed_px_s > 0:
            ok = ok & (np.hypot(cols["vx"], cols["vy"]) >= vo.min_speed_px_s)
        if not ok.any():
            continue
        xy = camera.normalize_events(events.x[ok], events.y[ok])
        if t_first is None:
            t_first = int(events.t[ok][0])   # keyframes start with the first flow event
        if "t_ref_us" in cols:   # PCA methods: the centroid time of each estimate's support
            t_flow = np.maximum(cols["t_ref_us"][ok], events.t[ok] - vo.max_flow_delay_us)
        else:                    # baselines: the geometric estimate of that delay
            t_flow = events.t[ok] - np.minimum(vo.flow_delay_lifetimes * cols["lifetime_s"][ok] * 1e6,
                                               vo.max_flow_delay_us).astype(np.int64)
        planarity = cols["planarity"][ok] if "planarity" in cols else np.full(int(ok.sum()), np.nan)
        pending.append((t_flow, xy[:, 0], xy[:, 1], cols["vx_n"][ok], cols["vy_n"][ok], planarity,
                        t_last))
        if wins is None:
            if t_last - t_first < vo.window_probe_us:
                continue
            start(_window_length(sum(len(q[0]) for q in pending), t_last - t_first, vo))
            wins.t0 = t_first
        feed(pending)
        pending = []
    if wins is None:
        if t_first is None:
            raise ConfigError(f"{seq.path}: no event with valid flow: the sequence is too short "
                              f"or has too few events for visual odometry")
        start(_window_length(sum(len(q[0]) for q in pending), t_last - t_first, vo))
        wins.t0 = t_first
        feed(pending)
    for j in wins.remaining():
        # the stream ended inside the last window: keep it only if the stream covers it
        if wins.t0 + (j + 1) * wins.w - 1 > t_last:
            break
        _fill_gaps(j, records, solve, wins)
        solve(j, wins.pop(j))
    if vo.solver == "planar":
        revise(tracker.finish())
    if len(measurements) == 0:
        raise ConfigError(f"{seq.path}: no window of {wins.w} µs with valid flow: the "
                          f"sequence is too short or has too few events for visual odometry")
    # the trajectory starts at the first window with a valid estimate: before it the flow is
    # still filling its surfaces (6-DoF seed 3: 30-84 flow events in each of the first four
    # windows) and its keyframes would carry stand-ins only
    k0 = next((r.k for r in records if r.valid), 0)
    if k0 > 0:
        measurements = [dataclasses.replace(m, i=m.i - k0, j=m.j - k0) for m in measurements
                        if m.i >= k0]
    times = wins.t0 + wins.w * np.arange(k0, len(records) + 1, dtype=np.int64)
    prior = _anchor(seq, vo, int(times[0]))
    robust = None if vo.robust == "none" else vo.robust
    visual = fuse_relative_poses(times, measurements, prior_pose=prior, robust=robust, method=vo.fusion)
    imu_result = None
    imu_note = "no IMU in the sequence" if seq.imu is None or not len(seq.imu) else (
        "disabled (vo.use_imu = false)" if not vo.use_imu else None)
    trajectory = visual.as_trajectory()
    if imu_note is None and (len(times) < 3 or seq.imu.t_us[0] > times[0] or seq.imu.t_us[-1] < times[-1]):
        imu_note = (f"IMU samples [{seq.imu.t_us[0]}, {seq.imu.t_us[-1]}] us do not cover the "
                    f"keyframes [{times[0]}, {times[-1]}] us (or fewer than 3 keyframes)")
    if imu_note is None:
        from pcaflow.vo.imu_fusion import fuse_with_imu
        try:
            imu_result = fuse_with_imu(times, measurements, seq.imu, prior_pose=prior, robust=robust,
                                       visual=visual if vo.fusion == "batch" else None)
        except TrajectoryError as exc:
            # keep the visual result; the reason is reported (VoResult.imu_status, CLI stderr)
            imu_note = f"visual-inertial fusion failed, visual-only result kept: {exc}"
    if imu_result is not None:
        from scipy.spatial.transform import Rotation
        from pcaflow.datasets.trajectory import Trajectory
        T = imu_result.T_w_c
        trajectory = Trajectory(times.copy(), T[:, :3, 3].copy(),
                                Rotation.from_matrix(T[:, :3, :3]).as_quat(),
                                info={"source": "visual-inertial pose graph"})
    config_used = {"vo": vo, "egomotion": ego, **flow_options}
    return VoResult(trajectory, visual, imu_result, records, degenerate, measurements, times,
                    n_events, config_used, imu_note or "fused", bridged)


def _window_length(n_flow: int, span_us: int, vo: VoOptions) -> int:
    """Keyframe spacing, µs: the smallest multiple of ``vo.window_us`` that holds
    ``vo.min_window_flow_events`` at ``n_flow`` valid-flow events per ``span_us``, at most
    ``vo.max_window_us``."""
    if n_flow <= 0 or span_us <= 0:
        return vo.window_us
    per_window = n_flow * vo.window_us / span_us
    k = max(1, math.ceil(vo.min_window_flow_events / per_window))
    return int(min(k, max(1, vo.max_window_us // vo.window_us)) * vo.window_us)


def _fill_gaps(j: int, records: list, solve, wins: _Windows) -> None:
    """Windows without any valid-flow event before ``j`` get an (empty, degenerate) estimate."""
    while len(records) < j:
        solve(len(records), wins.pop(len(records)))


def _bridge(data, history: deque, vo: VoOptions, ego_solver: EgoMotionOptions, tracker,
            dt: float):
    """A failed window ``j`` estimated together with the windows before it.

    The events of windows ``j+1-b .. j`` (``history`` holds the windows before ``j``), for
    ``b = 2 .. bridge_windows``, the shortest that gives a valid estimate: over a longer window
    the flow directions spread more (a checkerboard moving along one of its axes fires one edge
    orientation at a time). Returns the measurement ``j+1-b -> j+1`` (:func:`_span_pose`: with
    the tracked plane when it is known) with the estimate's own covariance in the tracker's
    scale, as ``(b, R, t, cov)``, and the twist ``(omega rad/s, v units/s)``; None when no span
    works (or the solver has no scale to carry: rotation-only)."""
    past = list(history)
    for b in range(2, vo.bridge_windows + 1):
        if len(past) < b - 1:
            break
        span = _span_pose(past[len(past) - (b - 1):] + [data], tracker, vo, ego_solver, dt)
        if span is not None:
            est, R, tr, cov = span
            return b, R, tr, cov, (est.omega_rad_s.copy(), est.v.copy())
    return None


def _span_pose(parts, tracker, vo: VoOptions, ego_solver, dt: float):
    """One estimate over the consecutive windows ``parts`` (each ``(t, xn, yn, vxn, vyn)``):
    with the planar tracker's plane when it is known (:meth:`PlanarTracker.span_estimate`),
    else the solver's own fit with its translation scaled like the tracker's. Returns
    ``(estimate, R, t, cov)`` of the ``len(parts)``-window relative pose, or None when there is
    no valid estimate (or no scale to carry: rotation-only)."""
    joined = tuple(np.concatenate([h[i] for h in parts]) for i in range(5))
    sub = _subsample(joined, vo.max_events_per_window)
    args = (sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64))
    est = tracker.span_estimate(*args) if vo.solver == "planar" else None
    if est is None:
        scale = _tracker_scale(tracker, vo.solver)
        if scale is None:
            return None
        est = estimate_window(*args, ego_solver)
        if not est.valid:
            return None
        est = dataclasses.replace(est, v=est.v * scale, covariance=_scale_cov(est.covariance, scale))
    R, tr, cov = relative_pose(est, len(parts) * dt)
    return est, R, tr, _graph_cov(cov)


def _graph_cov(cov: np.ndarray) -> np.ndarray:
    """A measurement covariance as the pose graph takes it: symmetric, with a 1e-12 floor."""
    return 0.5 * (cov + cov.T) + 1e-12 * np.eye(6)


def _rotation_cov(cov_omega: np.ndarray, dt: float, cap: np.ndarray) -> np.ndarray:
    """Covariance (rad^2) of the rotation ``dt omega`` of a window, no larger than ``cap``."""
    c = cov_omega * dt * dt
    if not np.all(np.isfinite(c)) or np.trace(c) > np.trace(cap):
        return cap.copy()
    return c


def _tracker_scale(tracker, solver: str) -> float | None:
    """Factor from the single-window solver's translation units to the tracker's scale."""
    if solver == "planar":
        return tracker.distance
    if solver == "general":
        return tracker.speed
    return None


def _scale_cov(cov: np.ndarray, s: float) -> np.ndarray:
    T = np.eye(cov.shape[0])
    T[3:, 3:] *= s
    return T @ cov @ T.T


def _anchor(seq: Sequence, vo: VoOptions, t0_us: int) -> np.ndarray:
    """Pose of keyframe 0: the ground truth there (if asked and present), else the identity."""
    gt = seq.groundtruth
    if vo.anchor == "groundtruth" and gt is not None and len(gt) >= 2 and gt.t_us[0] <= t0_us <= gt.t_us[-1]:
        return gt.interpolate(np.array([t0_us])).as_matrices()[0]
    return np.eye(4)
