"""The VO front-end: flow chunks in, one relative-pose measurement per keyframe window out.

:class:`VoFrontend` cuts the per-event flow (normalized coordinates, needs a calibration) into
windows whose boundaries are the keyframes, estimates each window's camera twist with a tracker
that keeps one scale across windows (:class:`~pcaflow.vo.egomotion.PlanarTracker` or
:class:`~pcaflow.vo.egomotion.DepthScaleTracker`), and turns it into relative poses over several
baselines (k -> k+1 from each window; k -> k+b from windows b times as long). Its fallbacks live
here: a window whose estimate fails is bridged with the windows before it, its rotation is taken
from the rotation-only model where that is well posed, and the rest of its twist is the previous
one (constant velocity) with a large covariance, so the pose graph stays connected. The fusion
(:mod:`pcaflow.vo.fusion`, :mod:`pcaflow.vo.imu_fusion`) is outside, in
:func:`pcaflow.vo.pipeline.run_vo`.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable

import numpy as np

from pcaflow.errors import ConfigError
from pcaflow.flow.chunk import FlowChunk
from pcaflow.flow.estimator import METHODS, normalized_normal_flow
from pcaflow.flow.run import check_camera
from pcaflow.flow.result import Reason
from pcaflow.vo.egomotion import (DepthScaleTracker, EgoMotionEstimate, EgoMotionOptions,
                                  MotionPrior, PlanarTracker, estimate_window, grid_cell_keys,
                                  relative_pose)
from pcaflow.vo.fusion import RelativePoseMeasurement
from pcaflow.vo.motion_field import se3_exp


#: ``VoOptions.solver`` values.
SOLVERS = ("auto", "planar", "general", "rotation")
#: Window models whose motion nothing measured (:class:`WindowRecord`).
STAND_INS = ("constant-velocity", "slowed")


@dataclasses.dataclass(frozen=True)
class VoOptions:
    """Options of :func:`run_vo` (the ``[vo]`` table of a configuration).

    ``flow_method``: per-event flow method (``pca`` and its variants); ``window_us``: keyframe
    spacing and ego-motion window, µs; ``solver``: ``planar`` (one scene plane; tracks its
    distance as the scale), ``general`` (unknown depths, per-cell inverse depth map carries the
    scale), ``rotation`` (pure rotation) or ``auto``: the scene model chosen on the recording's
    first ``window_probe_us`` (the probe that also sets the window length), per recording
    because the tracked scale lives in one model: every probe window is fitted with the planar
    and the general model, and the scene is taken as not one plane (``general``) where the
    median ratio of their robust residual scales, planar over general, is at least the
    threshold ``scene_model_ratio``, else ``planar``. ``scene_model_ratio``: the planar /
    general residual ratio from which ``auto`` takes the general model. The per-cell depths
    of the general model absorb part of the flow's (spatially correlated) errors, so the ratio
    exceeds 1 on planes too: medians 1.04-1.33 on the simulated checkerboard planes (every
    motion, both sensors), 1.11-1.47 on the real ECD poster, shapes and dynamic windows,
    1.18 / 1.62 on the real ECD boxes windows (the two models on the same events: those in the
    general model's dense cells), 1.08-2.36 on the simulator's boxes scene; fewer than three
    probe windows with enough events keep ``planar``. The choice is right about the scene but
    not yet about the result: on the boxes scene (seeds 0-5) the general solver
    (``--vo-solver general``) gives visual ATE 3.17 % / rotation 2.57 deg on average (planar
    5.39 % / 3.81 deg), but its windows disagree 10-22x beyond their covariances (planar 0.6x),
    as they do on planes (18-55x on checkerboard seeds 0-2, where it gives 3.9-6.2 % /
    2.6-5.0 deg against the planar 0.5-0.7 % / 0.5-0.7 deg), so
    :func:`pcaflow.vo.pipeline.run_vo` checks a
    general choice on its result and keeps the planar run there. Rotation-only or translating is
    decided per window either way (``EgoMotionOptions``: ``translation_f_quantile``,
    ``min_translation_share``). ``baselines``: measured keyframe gaps (1 = k -> k+1; 2 adds
    k -> k+2 from windows of twice the length, ...); ``max_events_per_window``: valid-flow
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
    k = 1.5, 12.2 % with k = 2. The delay is capped at ``max_flow_delay_us`` either way. At
    that time the edge was ``v (t - t_flow)`` behind the event (``v`` its pixel normal flow):
    the estimate's bearing and flow Jacobian are taken there (docs/algorithms.md, "Flow
    position").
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
    (DAVIS240C, sparse edges) ~130, which a 20 ms window cannot solve. ``min_windows``,
    ``min_window_us``: a recording shorter than ``min_windows`` windows of ``window_us`` (the
    probe saw all of it) gets that many shorter windows, at least ``min_window_us`` each, where
    its flow fills them with ``min_window_flow_events`` each (the real ECD windows of 30,000
    events span 5-50 ms).
    ``max_chi2_ratio``: above this :func:`~pcaflow.vo.fusion.chi2_ratio` of the visual pose
    graph (how much more the windows' relative poses disagree than their covariances allow)
    the IMU is not fused and ``vo`` warns. Measured: the planar solver 0.56-0.85 on the
    simulator's plane and box scenes and 0.02-0.52 on the real ECD and IMU_translBoxes
    recordings; the general solver 10-22 on the box scene and 18-55 on planes, covariances
    an IMU must not be weighed against.
    ``check_imu_axes``: before fusing, compare the gyroscope with the windows' visual rotation
    (:func:`pcaflow.vo.imu_check.check_imu_axes`) and do not fuse (``vo`` warns, naming the
    axis mapping the rotation supports) where another mapping of the IMU's axes explains it
    far better than the one given: a reader's axis convention that does not hold for the
    camera, or an IMU mounted turned. A recording that turns too little to tell (the real
    IMU_translBoxes) is fused as given.
    ``min_rate_share``: an edge fires events in proportion to its image speed, so a window
    with fewer events than this share of those of the window (or the mean of the windows) the
    last measured twist came from has **slowed**: where its own events cannot be fitted it is
    not merged with the windows before it (a bridge assumes their twist held) and its
    stand-in twist is the last one times its share of their events (about 0 for a camera at
    rest; the previous twist would carry on through the pause). Model ``slowed`` in the
    windows CSV. The events counted are those the flow's refractory and activity filters
    keep, by their own time: not the background activity and hot pixels, which a camera at
    rest still records, and not only those with flow, since slow edges give few flow
    estimates (long lifetimes, little support): at the turnarounds of the simulator's motions the flow events of a window fall
    to 1-6 % of the window before while all its events fall to 30-75 %. A window more than
    half of which passed without any event is a gap in the data (dropped packets), not a
    camera at rest, which records its background activity: it keeps the constant-velocity
    stand-in. Measured in ``docs/algorithms.md`` (a 0.4 s pause turned a rotating camera by
    23.8 deg; 1.24 deg with the rule). 0 turns it off.
    ``plane_normal_gain``: planar solver, the tracker's ``normal_gain``: the smallest gain with
    which the tracked plane normal moves towards each window's own (a Kalman gain from the two
    normals' variances when larger); the k -> k+1 twist, the long baselines and the bridges are
    fitted with the tracked plane. 0: each window's own 8-parameter fit, no tracked plane.
    Measured on the 6-DoF simulation: ``docs/algorithms.md``, "Tracked plane normal" and "The
    plane, once known, everywhere".
    ``depth_map_windows``: general solver, the tracker's ``map_windows``: the inverse-depth map
    that carries the scale holds the points of this many valid windows (1: the last window's
    only). Measured on the boxes scene: ``docs/algorithms.md``, "Scale across windows".
    ``gyro_prior_sigma_rad_s``, ``gyro_bias_rad_s``: general solver, where the sequence has an
    IMU: each window's (and long baseline's and bridge's) angular velocity is held to the
    gyroscope's mean rate over its events' time span, minus ``gyro_bias_rad_s``, by a prior of
    this standard deviation (:class:`~pcaflow.vo.egomotion.MotionPrior`); 0 (the default)
    turns it off. Off by default because the gyro's bias enters each window through it and the
    VO does not estimate that bias before the windows: give a known bias (an IMU calibration,
    a static start). Measured in ``docs/algorithms.md`` ("Scene model per recording").
    """

    flow_method: str = "pca"
    window_us: int = 20_000
    solver: str = "auto"
    scene_model_ratio: float = 1.6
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
    min_windows: int = 4
    min_window_us: int = 1_000
    max_chi2_ratio: float = 5.0
    check_imu_axes: bool = True
    min_rate_share: float = 0.1
    depth_map_windows: int = 10
    gyro_prior_sigma_rad_s: float = 0.0
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def validate(self) -> "VoOptions":
        def bad(name, expected):
            raise ConfigError(f"option vo.{name}={getattr(self, name)!r} is invalid: expected {expected}")
        if self.flow_method not in METHODS:
            bad("flow_method", "a flow method name")
        if not (isinstance(self.window_us, int) and self.window_us >= 500):
            bad("window_us", "an integer >= 500 µs")
        if self.solver not in SOLVERS:
            bad("solver", "auto, planar, general or rotation")
        if not (isinstance(self.scene_model_ratio, (int, float)) and self.scene_model_ratio >= 1):
            bad("scene_model_ratio", "a ratio >= 1")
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
        if not (isinstance(self.depth_map_windows, int) and self.depth_map_windows >= 1):
            bad("depth_map_windows", "an integer >= 1")
        if not (isinstance(self.gyro_prior_sigma_rad_s, (int, float))
                and 0 <= self.gyro_prior_sigma_rad_s < math.inf):
            bad("gyro_prior_sigma_rad_s", "a number >= 0 (rad/s; 0: off)")
        if not (isinstance(self.gyro_bias_rad_s, tuple) and len(self.gyro_bias_rad_s) == 3
                and all(isinstance(b, (int, float)) and math.isfinite(b)
                        for b in self.gyro_bias_rad_s)):
            bad("gyro_bias_rad_s", "three finite numbers (rad/s)")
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
        if not (isinstance(self.min_windows, int) and self.min_windows >= 1):
            bad("min_windows", "an integer >= 1")
        if not (isinstance(self.min_window_us, int) and 100 <= self.min_window_us <= self.window_us):
            bad("min_window_us", f"an integer in 100..window_us = {self.window_us} µs")
        if not (isinstance(self.max_chi2_ratio, (int, float)) and self.max_chi2_ratio > 0):
            bad("max_chi2_ratio", "a number > 0")
        if not isinstance(self.check_imu_axes, bool):
            bad("check_imu_axes", "true or false")
        if not (isinstance(self.min_rate_share, (int, float)) and 0 <= self.min_rate_share <= 1):
            bad("min_rate_share", "a share in [0, 1]")
        return self


@dataclasses.dataclass(frozen=True)
class WindowRecord:
    """One window's ego-motion, for reports: times in µs, twist in the camera frame.

    ``model``: what measured the window's k -> k+1 motion: the solver's (``planar``,
    ``general``, ``rotation``) when its estimate is valid; ``rotation`` where the model
    selection chose the rotation-only model (the translation did not pass it,
    ``reason`` ``TRANSLATION_UNOBSERVABLE``: ``EgoMotionOptions.translation_f_quantile`` and
    ``min_translation_share``), its translation then coming from a bridge (below) or being
    the previous one, and also where the full model failed for another reason (``reason``)
    and the rotation-only model measured omega; ``bridge`` where the window was estimated
    together with the windows before it; ``rotation-bridge`` where only the rotation-only
    model, on the window merged with the windows before it, measured omega (translation the
    previous one); ``constant-velocity`` where nothing measured it (the previous twist);
    ``slowed`` where nothing measured it and its events fell below ``VoOptions.min_rate_share``
    of the previous measured window's (the previous twist scaled by that share). ``valid``:
    the window's motion was measured (every model but ``constant-velocity`` and ``slowed``):
    from its own events, or, where they could not be fitted alone, merged with its neighbours
    (``bridge``, ``rotation-bridge``)."""

    k: int
    t_start_us: int
    t_end_us: int
    n_flow_events: int
    valid: bool
    reason: str
    omega_rad_s: tuple[float, float, float]
    v_units_s: tuple[float, float, float]
    n_inliers: int
    model: str = ""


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


#: Windows of the probe that ``solver = auto`` fits with both scene models (evenly spread).
_PROBE_WINDOWS = 5
#: Probe windows that must give both models' residuals for ``auto`` to leave the planar model.
_MIN_PROBE_RATIOS = 3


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


class VoFrontend:
    """Flow chunks in (:meth:`add`, in stream order, then :meth:`finish`), window estimates and
    relative-pose measurements out.

    After :meth:`finish`: ``records`` (one :class:`WindowRecord` per window, from the first
    window), ``measurements`` (k -> k+1 of every window, bridges and long baselines, in keyframe
    indices from window 0), ``t0_us`` and ``window_us`` (keyframe k is at ``t0 + k w``),
    ``degenerate`` (windows whose translation is a stand-in: the previous one, or that scaled
    for a ``slowed`` window), ``bridged``, ``n_events``.
    ``on_window(k, t_end_us, estimate)`` is called for each window as it is solved.
    """

    def __init__(self, camera, vo: VoOptions, ego: EgoMotionOptions,
                 on_window: Callable[[int, int, EgoMotionEstimate], None] | None = None,
                 imu=None):
        self.camera = camera
        self.vo = vo
        #: the gyro prior of the general solver (``vo.gyro_prior_sigma_rad_s``), or None
        self.gyro = (GyroPrior(imu, vo.gyro_prior_sigma_rad_s, vo.gyro_bias_rad_s)
                     if imu is not None and len(imu) and vo.gyro_prior_sigma_rad_s > 0 else None)
        self.on_window = on_window
        self.ego = ego
        #: ``auto``: ``(chosen solver, median planar / general residual ratio, probe windows)``
        self.scene_model: tuple[str, float, int] | None = None
        self.tracker = None
        if vo.solver != "auto":
            self._use_solver(vo.solver)
        self.rotation_solver = dataclasses.replace(ego, solver="rotation")
        self.history: deque = deque(maxlen=max(max(vo.baselines), vo.bridge_windows))
        self.measurements: list[RelativePoseMeasurement] = []
        self.records: list[WindowRecord] = []
        self.degenerate = 0
        self.bridged = 0
        self.n_events = 0
        #: events whose flow the ego-motion can use (valid, fast enough, within the lens limit)
        self.n_flow_events = 0
        #: events per flow :class:`~pcaflow.flow.result.Reason` code
        self.reason_counts = np.zeros(len(Reason), np.int64)
        self._windows: _Windows | None = None     # made once the probe has chosen its length
        self._pending: list = []                   # flow not yet in windows (the probe's)
        self._t_first = None                       # time of the first event with flow
        self._t_last = None
        self._last_twist = (np.zeros(3), np.zeros(3))
        self._twist_events = 0.0   # events of the window(s) _last_twist was measured in
        # per window, by the events' own time: those the noise filters kept
        self._window_events = np.zeros(0, np.int64)
        self._event_times: list = []   # (times, kept) before the windows exist (the probe's)
        self._silences: list = []      # (t_a, t_b): no event at all for over half a window
        self._t_event = None           # the last event's time
        # planar tracker: update index -> (index in measurements, index in records) of the
        # k -> k+1 measurement taken from it, so that a later branch decision revises it
        self._planar_taken: dict[int, tuple[int, int]] = {}

    def _use_solver(self, solver: str) -> None:
        vo, ego = self.vo, self.ego
        self.vo = dataclasses.replace(vo, solver=solver)
        if solver == "planar":
            self.tracker = PlanarTracker(ego, distance=vo.initial_scale,
                                         normal_gain=vo.plane_normal_gain)
        elif solver == "general":
            self.tracker = DepthScaleTracker(ego, initial_speed=vo.initial_scale,
                                             map_windows=vo.depth_map_windows)
        else:
            self.tracker = None
        self.ego_solver = dataclasses.replace(ego, solver=solver)

    def _choose_scene_model(self, w_us: int, whole: bool) -> None:
        """``solver = auto``: planar or general from the probe's windows (:class:`VoOptions`).
        Only windows the stream has completed (flow times lag event times by up to
        ``max_flow_delay_us``) take part, so that the choice does not depend on the chunks."""
        parts = [tuple(q[:6]) for q in self._pending]
        data = tuple(np.concatenate([p[i] for p in parts]) for i in range(6))
        k = (data[0] - self._t_first) // w_us
        if whole:   # the stream ended within the probe: all of it is there
            span = self._t_last - self._t_first
        else:       # the probe's span less the flow's lag, whatever the chunks brought beyond
            lag = self.vo.max_flow_delay_us if self.vo.flow_delay_lifetimes > 0 else 0
            span = max(self.vo.window_probe_us - lag, w_us)
        n_full = max(1, span // w_us)
        planar = dataclasses.replace(self.ego, solver="planar")
        # a residual scale needs no fine direction search: a third of the sphere grid and of
        # the IRLS rounds (a probe fit of 4,000 events then takes ~7 ms instead of ~13 ms); both
        # scene models with a constant twist, so that the ratio compares the scenes only
        general = dataclasses.replace(self.ego, solver="general",
                                      sphere_directions=max(20, self.ego.sphere_directions // 3),
                                      general_irls_rounds=max(1, self.ego.general_irls_rounds // 3),
                                      omega_rate=False)
        ratios = []
        for j in np.unique(np.linspace(0, n_full - 1, min(n_full, _PROBE_WINDOWS)).round().astype(int)):
            sel = k == j
            win = _planar_events(tuple(a[sel] for a in data), self.vo.max_eigen_ratio,
                                 self.vo.min_planar_events)
            t, xn, yn, vxn, vyn = _subsample(win, self.vo.max_events_per_window)
            # both models on the same events: those of the general model's dense cells (its
            # sparse cells' events, often isolated and noisy, would otherwise count against the
            # planar model only)
            _, inv, counts = np.unique(grid_cell_keys(xn, yn, self.ego.cell_size_n),
                                       return_inverse=True, return_counts=True)
            dense = counts[inv] >= self.ego.min_events_per_cell
            if dense.sum() < self.ego.min_events:
                continue
            args = (xn[dense], yn[dense], vxn[dense], vyn[dense], t[dense].astype(np.int64))
            sp = estimate_window(*args, planar).residual_std
            sg = estimate_window(*args, general).residual_std
            if sp > 0 and sg > 0 and np.isfinite(sp) and np.isfinite(sg):
                ratios.append(sp / sg)
        ratio = float(np.median(ratios)) if ratios else math.nan
        # the simpler model unless most probe windows say otherwise (a short or sparse
        # recording: one window of the real ECD boxes_rotation, a 6 rad/s rotation, gave 1.70;
        # two filling windows of a DAVIS240C-preset plane with its lens periphery left out, 1.64)
        chosen = ("general" if len(ratios) >= _MIN_PROBE_RATIOS
                  and ratio >= self.vo.scene_model_ratio else "planar")
        self.scene_model = (chosen, ratio, len(ratios))
        self._use_solver(chosen)

    @property
    def t0_us(self) -> int | None:
        return None if self._windows is None else self._windows.t0

    @property
    def window_us(self) -> int | None:
        return None if self._windows is None else self._windows.w

    def flow_reasons(self, top: int = 3) -> str:
        """Why the events so far have no flow, the ``top`` most common reasons with their
        shares of all events (e.g. ``"filtered activity 61 %, too few neighbours 19 %"``)."""
        n = int(self.reason_counts.sum())
        if n == 0:
            return "no events"
        order = [k for k in np.argsort(-self.reason_counts, kind="stable")
                 if k != Reason.OK and self.reason_counts[k] > 0][:top]
        return ", ".join(f"{Reason(int(k)).name.lower().replace('_', ' ')} "
                         f"{100 * self.reason_counts[k] / n:.0f} %" for k in order) or "none"

    # ------------------------------------------------------------------ stream
    def add(self, chunk: FlowChunk) -> None:
        """Add one chunk of flow; solves the windows it completes."""
        vo, events, f = self.vo, chunk.events, chunk.flow
        check_camera(self.camera, events.width, events.height)
        self.n_events += len(events)
        self.reason_counts += np.bincount(f.reason, minlength=len(Reason))[:len(Reason)]
        if len(events):
            self._t_last = int(events.t[-1])
            # the events the flow's noise filters kept (background activity and hot pixels out)
            kept = (f.reason != Reason.FILTERED_REFRACTORY) & (f.reason != Reason.FILTERED_ACTIVITY)
            if self._windows is not None:
                self._count_events(events.t, kept)
            elif self._t_first is not None:
                self._event_times.append((events.t, kept))
        ok = np.flatnonzero(f.valid)      # the tests below only on the rows with flow
        if vo.min_speed_px_s > 0:
            ok = ok[np.hypot(f.vx[ok], f.vy[ok]) >= vo.min_speed_px_s]
        if not len(ok):
            return
        self.n_flow_events += len(ok)
        if self._t_first is None:
            self._t_first = int(events.t[ok][0])   # keyframes start with the first flow event
            self._event_times.append((events.t, kept))
        if f.t_ref_us is not None:   # PCA methods: the centroid time of each estimate's support
            t_flow = np.maximum(f.t_ref_us[ok], events.t[ok] - vo.max_flow_delay_us)
        else:                        # baselines: the geometric estimate of that delay
            t_flow = events.t[ok] - np.minimum(vo.flow_delay_lifetimes * f.lifetime_s[ok] * 1e6,
                                               vo.max_flow_delay_us).astype(np.int64)
        # the estimate describes the edge at t_flow, when it was where its normal flow puts it
        # (about 1.7 px behind the event): bearing and flow Jacobian there, not at the event
        lag_s = (events.t[ok] - t_flow) * 1e-6
        vx, vy = f.vx[ok], f.vy[ok]
        x_ref = events.x[ok] - vx * lag_s
        y_ref = events.y[ok] - vy * lag_s
        xy = self.camera.normalize_points(x_ref, y_ref)
        vx_n, vy_n = normalized_normal_flow(vx, vy, self.camera.flow_jacobian_points(x_ref, y_ref))
        planarity = f.planarity[ok] if f.planarity is not None else np.full(len(ok), np.nan)
        self._pending.append((t_flow, xy[:, 0], xy[:, 1], vx_n, vy_n, planarity, self._t_last))
        if self._windows is None:
            if self._t_last - self._t_first < vo.window_probe_us:
                return
            self._start()
        self._feed()

    def finish(self) -> None:
        """Solve the windows the stream covers and apply the planar tracker's last revisions."""
        if self._windows is None:
            if self._t_first is None:
                return
            self._start(whole=True)
            self._feed()
        wins = self._windows
        for j in wins.remaining():
            # the stream ended inside the last window: keep it only if the stream covers it
            if wins.t0 + (j + 1) * wins.w - 1 > self._t_last:
                break
            self._fill_gaps(j)
            self._solve(j, wins.pop(j))
        if self.vo.solver == "planar":
            self._revise(self.tracker.finish())

    def _start(self, whole: bool = False) -> None:
        n = sum(len(q[0]) for q in self._pending)
        w_us = _window_length(n, self._t_last - self._t_first, self.vo, whole)
        if self.vo.solver == "auto":
            self._choose_scene_model(w_us, whole)
        vo = self.vo
        self._windows = _Windows(w_us, vo.max_flow_delay_us if vo.flow_delay_lifetimes > 0 else 0)
        self._windows.t0 = self._t_first
        for t, kept in self._event_times:
            self._count_events(t, kept)
        self._event_times = []
        self._dt = w_us * 1e-6
        self._big = np.diag([vo.degenerate_sigma ** 2 * self._dt * self._dt] * 6)

    def _feed(self) -> None:
        for item in self._pending:
            for j in self._windows.add(*item):
                self._fill_gaps(j)
                self._solve(j, self._windows.pop(j))
        self._pending = []

    def _fill_gaps(self, j: int) -> None:
        """Windows without any valid-flow event before ``j`` get an (empty, degenerate) estimate."""
        while len(self.records) < j:
            self._solve(len(self.records), self._windows.pop(len(self.records)))

    # ------------------------------------------------------------------ one window
    def _revise(self, revisions: dict) -> None:
        for u, new in revisions.items():
            m_i, r_i = self._planar_taken[u]
            R, tr, cov = relative_pose(new, self._dt)
            old = self.measurements[m_i]
            self.measurements[m_i] = RelativePoseMeasurement(old.i, old.j, R, tr, _graph_cov(cov))
            self.records[r_i] = dataclasses.replace(
                self.records[r_i], omega_rad_s=tuple(float(a) for a in new.omega_rad_s),
                v_units_s=tuple(float(a) for a in new.v))

    def _solve(self, j: int, data) -> None:
        vo, tracker, dt, big = self.vo, self.tracker, self._dt, self._big
        wins = self._windows
        n_flow = len(data[0])
        data = _planar_events(data, vo.max_eigen_ratio, vo.min_planar_events)
        sub = _subsample(data, vo.max_events_per_window)
        if tracker is not None:
            t_sub = sub[0].astype(np.int64)
            gyro = ({"omega_prior": _gyro_at(self.gyro, t_sub)} if vo.solver == "general"
                    else {})
            est = tracker.update(sub[1], sub[2], sub[3], sub[4], t_sub, **gyro)
            if vo.solver == "planar" and est.valid:
                self._planar_taken[tracker.n_updates - 1] = (len(self.measurements),
                                                             len(self.records))
        else:
            est = estimate_window(sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64),
                                  self.ego_solver)
        if self.on_window is not None:
            self.on_window(j, int(wins.t0 + (j + 1) * wins.w), est)
        model = vo.solver
        # the model selection chose the rotation-only model (the translation did not pass it):
        # the window's rotation is measured; its translation comes from a bridge when one works
        rotation_chosen = not est.valid and est.omega_valid
        if est.valid:
            R, tr, cov = relative_pose(est, dt)   # (planar: its index is in _planar_taken)
            if vo.solver == "rotation":
                cov = cov + np.diag([0, 0, 0] + [vo.degenerate_sigma ** 2 * dt * dt] * 3)
            omega, v = est.omega_rad_s, est.v if vo.solver != "rotation" else np.zeros(3)
            self._last_twist = (omega.copy(), v.copy())
            self._twist_events = self._events_in(j)
        else:
            share = self._slowed_share(j)   # None: not slowed
            scale = 1.0 if share is None else share
            # the window's own events failed: estimate it together with the windows before it
            # (the measurement j+1-b -> j+1 keeps its real covariance; not where it slowed:
            # a bridge assumes one twist), the k -> k+1 stand-in below keeps the graph
            # connected either way
            bridge = (None if share is not None else
                      _bridge(data, self.history, vo, self.ego_solver, tracker, dt,
                              self.gyro))
            if bridge is not None:
                self.bridged += 1
                model = "bridge"
                b, R_b, t_b, cov_b, self._last_twist = bridge
                # the twist of the merged windows: their mean count is its reference
                self._twist_events = np.mean([self._events_in(k) for k in range(j + 1 - b, j + 1)])
                self.measurements.append(RelativePoseMeasurement(j + 1 - b, j + 1, R_b, t_b, cov_b))
            else:
                self.degenerate += 1
                model = "constant-velocity" if share is None else "slowed"
            cov = big.copy()
            if rotation_chosen:
                omega = est.omega_rad_s
                cov[:3, :3] = _rotation_cov(est.omega_covariance, dt, big[:3, :3])
                model = "rotation"
            elif bridge is not None:
                omega = self._last_twist[0]
            else:
                # the full model failed (no plane, parallel directions, ...): the rotation-only
                # model on the same events still measures omega whenever it is well posed (its
                # translational flow then adds to its residual scale and covariance)
                rot = estimate_window(sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64),
                                      self.rotation_solver)
                if rot.valid:
                    model = "rotation"
                elif share is None:
                    # too few or too parallel events for that too: the rotation-only model on
                    # the window merged with the ones before it (the window's rotation is
                    # their mean, as a bridge's motion is)
                    rot = _rotation_bridge(data, self.history, vo, self.rotation_solver)
                    if rot is not None:
                        model = "rotation-bridge"
                if rot is not None and rot.valid:
                    omega = rot.omega_rad_s
                    cov[:3, :3] = _rotation_cov(rot.covariance, dt, big[:3, :3])
                else:
                    omega = scale * self._last_twist[0]
            v = scale * self._last_twist[1]
            R, tr = se3_exp(omega, v, dt)
        self.measurements.append(RelativePoseMeasurement(j, j + 1, R, tr, _graph_cov(cov)))
        self.records.append(WindowRecord(j, int(wins.t0 + j * wins.w), int(wins.t0 + (j + 1) * wins.w),
                                         n_flow, model not in STAND_INS, est.reason.name,
                                         tuple(float(a) for a in omega), tuple(float(a) for a in v),
                                         int(est.n_inliers), model))
        # longer baselines: one window over the last b windows, scaled like the tracker
        self.history.append(data)
        for b in vo.baselines[1:]:
            # (an open planar branch choice: which candidate of the long window would match it
            # is not known yet, so the long baselines wait for a resolved tracker)
            if len(self.history) < b or not est.valid or vo.solver == "rotation" or est.ambiguous:
                continue
            span = _span_pose(list(self.history)[-b:], tracker, vo, self.ego_solver, dt,
                              self.gyro)
            if span is not None:
                _, R, tr, cov = span
                self.measurements.append(RelativePoseMeasurement(j + 1 - b, j + 1, R, tr, cov))
        if vo.solver == "planar":
            self._revise(tracker.take_revisions())

    def _slowed_share(self, j: int) -> float | None:
        """Window ``j``'s share of the events of the window(s) the last twist was measured in,
        where it is below ``vo.min_rate_share`` (else None). A window more than half of which
        passed without any event is a gap in the recording (a sensor at rest still records its
        background activity), not a slowed one."""
        if self._twist_events <= 0 or self._silent_us(j) > self._windows.w / 2:
            return None
        share = self._events_in(j) / self._twist_events
        return share if share < self.vo.min_rate_share else None

    def _events_in(self, j: int) -> int:
        """Events of window ``j`` (by their own time) that the flow's noise filters kept."""
        counts = self._window_events
        return int(counts[j]) if j < len(counts) else 0

    def _silent_us(self, j: int) -> int:
        """How long window ``j`` went without any event, in silences over half a window."""
        a = self._windows.t0 + j * self._windows.w
        b = a + self._windows.w
        return sum(max(0, min(b, tb) - max(a, ta)) for ta, tb in self._silences)

    def _count_events(self, t: np.ndarray, kept: np.ndarray) -> None:
        """Add events at times ``t`` (``kept``: by the noise filters) to the per-window counts
        and their silences to ``_silences`` (the windows must exist)."""
        wins = self._windows
        if len(t):
            prev = t[0] if self._t_event is None else self._t_event
            d = np.diff(np.concatenate([[prev], t]))
            for i in np.flatnonzero(d > wins.w // 2):
                self._silences.append((int(t[i] - d[i]), int(t[i])))
            self._t_event = int(t[-1])
            if len(self._silences) > 64:   # those before the next window to solve are done
                start = wins.t0 + len(self.records) * wins.w
                self._silences = [q for q in self._silences if q[1] > start]
        sel = kept & (t >= wins.t0)
        k = (t[sel] - wins.t0) // wins.w
        if len(k):
            n = int(k.max()) + 1
            if n > len(self._window_events):
                grown = np.zeros(n, np.int64)
                grown[:len(self._window_events)] = self._window_events
                self._window_events = grown
            self._window_events[:n] += np.bincount(k, minlength=n)


def _window_length(n_flow: int, span_us: int, vo: VoOptions, whole: bool = False) -> int:
    """Keyframe spacing, µs: the smallest multiple of ``vo.window_us`` that holds
    ``vo.min_window_flow_events`` at ``n_flow`` valid-flow events per ``span_us``, at most
    ``vo.max_window_us``. ``whole``: ``span_us`` is the whole recording (it ended within the
    probe); if it is shorter than ``vo.min_windows`` windows of ``window_us`` and its flow
    allows, the windows shrink (to at least ``vo.min_window_us``) so that that many fit, each
    still holding ``min_window_flow_events``."""
    if n_flow <= 0 or span_us <= 0:
        return vo.window_us
    per_window = n_flow * vo.window_us / span_us
    if whole and span_us < vo.min_windows * vo.window_us:
        w = max(vo.min_window_us, span_us // vo.min_windows)
        if n_flow * w / span_us >= vo.min_window_flow_events:
            return int(w)
    k = max(1, math.ceil(vo.min_window_flow_events / per_window))
    return int(min(k, max(1, vo.max_window_us // vo.window_us)) * vo.window_us)


def _bridge(data, history: deque, vo: VoOptions, ego_solver: EgoMotionOptions, tracker,
            dt: float, gyro=None):
    """A failed window ``j`` estimated together with the windows before it.

    The events of windows ``j+1-b .. j`` (``history`` holds the windows before ``j``), for
    ``b = 2 .. bridge_windows``, the shortest that gives a valid estimate: over a longer window
    the flow directions spread more (a checkerboard moving along one of its axes fires one edge
    orientation at a time). Returns the measurement ``j+1-b -> j+1`` (:func:`_span_pose`: with
    the tracked plane when it is known) with the estimate's own covariance in the tracker's
    scale, as ``(b, R, t, cov)``, and the twist ``(omega rad/s, v units/s)``; None when no span
    works (or the solver has no scale to carry: rotation-only)."""
    for b, parts in _merged_windows(data, history, vo):
        span = _span_pose(parts, tracker, vo, ego_solver, dt, gyro)
        if span is not None:
            est, R, tr, cov = span
            return b, R, tr, cov, (est.omega_rad_s.copy(), est.v.copy())
    return None


def _rotation_bridge(data, history: deque, vo: VoOptions, rotation_solver: EgoMotionOptions):
    """The rotation-only estimate of a failed window ``j`` merged with the windows before it:
    the events of windows ``j+1-b .. j``, ``b = 2 .. bridge_windows``, the shortest that gives a
    valid estimate (or None)."""
    for _, parts in _merged_windows(data, history, vo):
        est = estimate_window(*_joined_events(parts, vo), rotation_solver)
        if est.valid:
            return est
    return None


def _merged_windows(data, history: deque, vo: VoOptions):
    """``(b, parts)`` for ``b = 2 .. bridge_windows``: window ``j``'s events ``data`` after
    the ``b - 1`` windows before it (``history``), as far back as the history goes."""
    past = list(history)
    for b in range(2, vo.bridge_windows + 1):
        if len(past) < b - 1:
            return
        yield b, past[len(past) - (b - 1):] + [data]


def _joined_events(parts, vo: VoOptions) -> tuple:
    """The events of consecutive windows ``parts`` as the solvers take them, ``(xn, yn, vxn,
    vyn, t_us)``, subsampled to ``vo.max_events_per_window``."""
    joined = tuple(np.concatenate([h[i] for h in parts]) for i in range(5))
    sub = _subsample(joined, vo.max_events_per_window)
    return sub[1], sub[2], sub[3], sub[4], sub[0].astype(np.int64)


def _span_pose(parts, tracker, vo: VoOptions, ego_solver, dt: float, gyro=None):
    """One estimate over the consecutive windows ``parts`` (each ``(t, xn, yn, vxn, vyn)``):
    with the planar tracker's plane when it is known (:meth:`PlanarTracker.span_estimate`),
    else the solver's own fit with its translation scaled like the tracker's. Returns
    ``(estimate, R, t, cov)`` of the ``len(parts)``-window relative pose, or None when there is
    no valid estimate (or no scale to carry: rotation-only). ``gyro``: the general solver's
    :class:`GyroPrior` or None."""
    args = _joined_events(parts, vo)
    est = tracker.span_estimate(*args) if vo.solver == "planar" else None
    if est is None:
        scale = _tracker_scale(tracker, vo.solver)
        if scale is None:
            return None
        prior = _gyro_at(gyro, args[4]) if vo.solver == "general" else None
        est = estimate_window(*args, ego_solver, prior=prior)
        if not est.valid:
            return None
        est = dataclasses.replace(est, v=est.v * scale, covariance=_scale_cov(est.covariance, scale))
    R, tr, cov = relative_pose(est, len(parts) * dt)
    return est, R, tr, _graph_cov(cov)


class GyroPrior:
    """The gyroscope's mean rate over a time span as a prior on a window's angular velocity
    (``VoOptions.gyro_prior_sigma_rad_s``): the IMU samples are in the camera frame, as the
    readers give them; ``bias`` (rad/s) is subtracted."""

    def __init__(self, imu, sigma_rad_s: float, bias_rad_s=(0.0, 0.0, 0.0)):
        self.t_us = np.asarray(imu.t_us, np.int64)
        self.gyro = np.asarray(imu.gyro_rad_s, float)
        self.sigma = float(sigma_rad_s)
        self.bias = np.asarray(bias_rad_s, float)
        # running sums: the mean over any span in O(log n)
        self._cum = np.concatenate([np.zeros((1, 3)), np.cumsum(self.gyro, axis=0)])

    def rate(self, t0_us: int, t1_us: int) -> np.ndarray | None:
        """Mean gyro rate minus the bias over the samples in ``[t0_us, t1_us]`` (rad/s); with
        no sample inside, the rate interpolated at the span's middle; None outside the IMU's
        time range."""
        if t1_us < self.t_us[0] or t0_us > self.t_us[-1]:
            return None
        a = int(np.searchsorted(self.t_us, t0_us, "left"))
        b = int(np.searchsorted(self.t_us, t1_us, "right"))
        if b > a:
            g = (self._cum[b] - self._cum[a]) / (b - a)
        else:
            tm = 0.5 * (t0_us + t1_us)
            g = np.array([np.interp(tm, self.t_us, self.gyro[:, i]) for i in range(3)])
        return g - self.bias


def _gyro_at(gyro: GyroPrior | None, t_us: np.ndarray) -> MotionPrior | None:
    """The gyro prior over the events' time span, or None (no gyro, no events, no samples)."""
    if gyro is None or t_us.size == 0:
        return None
    g = gyro.rate(int(t_us.min()), int(t_us.max()))
    return None if g is None else MotionPrior(omega_rad_s=g, omega_sigma_rad_s=gyro.sigma)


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
