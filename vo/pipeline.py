"""Visual odometry on per-event flow: events -> flow -> front-end -> pose graph.

:func:`run_vo` streams a sequence through one flow method (:func:`pcaflow.flow.run.run_flow`,
normal flow in normalized camera coordinates, needs a calibration) into the front-end
(:class:`~pcaflow.vo.frontend.VoFrontend`: keyframe windows, ego-motion per window, relative
poses over several baselines, the fallbacks of failed windows), fuses its measurements in a
GTSAM pose graph (batch Levenberg-Marquardt or iSAM2) and, with an IMU, with preintegrated IMU
factors for metric scale and gravity (:func:`~pcaflow.vo.imu_fusion.fuse_with_imu`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from pcaflow.datasets.sequence import Sequence
from pcaflow.errors import CalibrationError, ConfigError, TrajectoryError
from pcaflow.flow.chunk import FlowChunk
from pcaflow.flow.run import default_options, run_flow
from pcaflow.vo.egomotion import EgoMotionEstimate, EgoMotionOptions
from pcaflow.vo.frontend import VoFrontend, VoOptions, WindowRecord
from pcaflow.vo.fusion import (FusionResult, RelativePoseMeasurement, fuse_relative_poses,
                               chi2_ratio)

__all__ = ["VO_EGOMOTION", "VoOptions", "VoResult", "WindowRecord", "check_scene_model",
           "default_vo_options", "run_vo"]


@dataclasses.dataclass(frozen=True, eq=False)
class VoResult:
    """``trajectory``: the final estimate (visual-inertial when an IMU was fused, else visual);
    ``visual``: the visual-only pose graph; ``imu``: the visual-inertial result or None;
    ``windows``: per-window ego-motion; ``degenerate``: windows replaced by constant velocity;
    ``measurements``: the relative poses that went into the graph; ``keyframes_us``: keyframe
    times, from the start of the first window with a valid estimate (``windows`` lists all);
    ``n_events``: events read;
    ``options``: the configuration used (component name -> options); ``imu_status``: "fused"
    or why the IMU was not used; ``solver``: the translating model the run used (``auto``
    resolved: ``planar`` or ``general``, or ``rotation``); ``scene_model``: with
    ``solver = auto``, ``(chosen, median planar / general residual ratio, probe windows)``;
    ``chi2_ratio``: :func:`~pcaflow.vo.fusion.chi2_ratio` of the visual graph (about 1 when
    the windows' covariances describe how their relative poses disagree; above
    ``VoOptions.max_chi2_ratio`` the IMU is not fused); ``scene_check``: with ``auto``, what
    the check of the probe's ``general`` choice found (:func:`run_vo`; "" when not made)."""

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
    solver: str = ""
    scene_model: tuple | None = None
    chi2_ratio: float = float("nan")
    scene_check: str = ""


#: Ego-motion settings of the VO pipeline. The IRLS starts from the least-squares solution, not
#: from LMedS (``robust_init = "none"``): a window's residuals are mostly the structured error of
#: a constant twist over 20 ms, and on flow that clean LMedS picks a subset that fits part of
#: the window, from which the Cauchy IRLS does not leave (the simulator's noiseless normal flow,
#: checkerboard 6-DoF seed 1: visual ATE / rotation 4.33 % / 3.00 deg with LMedS, 0.19 % /
#: 0.14 deg without; median per-window angular-velocity error 7.4 % / 1.3 %). On PCA flow the
#: two agree (checkerboard 6-DoF seeds 0-5, ideal / DAVIS240C preset with 0.5 Hz background and
#: 0.1 % hot pixels / the same without the lens: 0.562 / 0.904 / 0.588 % and 0.648 / 0.963 /
#: 0.635 deg with LMedS, 0.565 / 0.905 / 0.589 % and 0.636 / 0.964 / 0.634 deg without; boxes
#: 5.34 / 5.39 %, 3.80 / 3.85 deg), and so do the real recordings (the ECD mocap window 8.6 %
#: either way, IMU_translBoxes 214 %); the VO is 7 % faster (1.19 -> 1.10 s for 2 s of 6-DoF,
#: one core). ``lmeds_iterations`` applies where a configuration asks for LMedS. Fewer IRLS
#: iterations than the solver's defaults, tolerance 1e-4 instead of 1e-6: the same visual and
#: visual-inertial ATE and rotation to 0.01 on six 6-DoF seeds, the pipeline ~5 % faster.
VO_EGOMOTION = EgoMotionOptions(robust_init="none", lmeds_iterations=50, irls_max_iterations=10,
                                irls_tolerance=1e-4)


def default_vo_options(flow_method: str = "pca") -> dict:
    """The full configuration of a VO run with its defaults: ``vo``, ``egomotion``
    (:data:`VO_EGOMOTION`) and the flow method's defaults (for the PCA methods: the planarity
    test, the inlier refit and the refresh-free surface; on the 6-DoF simulation they halve the
    robust rms of the normal-flow equations the ego-motion solves, pca 6.9 -> 3.2 px/s, and the
    visual ATE: docs/algorithms.md). For ``pca`` the planarity test moves to the VO, which
    applies it per window with an event budget (``VoOptions.max_eigen_ratio``,
    ``min_planar_events``): the flow runs with ``max_eigen_ratio = 1`` and reports each
    estimate's ratio."""
    flow = default_options(flow_method)
    vo = VoOptions(flow_method=flow_method)
    if flow_method == "pca":
        flow["pca"] = dataclasses.replace(flow["pca"], max_eigen_ratio=1.0)
    return {"vo": vo, "egomotion": VO_EGOMOTION, **flow}


#: The error of a VO run on a sequence without a camera calibration.
NO_CALIBRATION = ("visual odometry needs a camera calibration (calib.txt beside the events, or "
                  "`pcaflow vo --calib FILE`; in Python a Sequence whose camera is set, e.g. from "
                  "pcaflow.calib.load_calibration); this sequence has none")


def run_vo(seq: Sequence, config: dict | None = None,
           progress: Callable[[int], None] | None = None,
           on_window: Callable[[int, int, EgoMotionEstimate], None] | None = None,
           on_flow: Callable[[FlowChunk], None] | None = None,
           chunk_events: int | None = None) -> VoResult:
    """Visual odometry over a whole sequence (see the module docstring): flow chunks through
    the front-end (:class:`~pcaflow.vo.frontend.VoFrontend`), then the pose graph and, with an
    IMU, the visual-inertial fusion.

    ``config``: component name -> options (defaults: :func:`default_vo_options`);
    ``progress(events_done)``; ``on_flow(chunk)`` (each :class:`FlowChunk`, pixel flow only:
    :func:`~pcaflow.flow.estimator.with_normalized_flow` adds the normalized columns) and
    ``on_window(k, t_end_us, estimate)`` (each window, ``t_end_us`` its exclusive end) are
    called as the run goes (for visualization). ``chunk_events``: events per flow chunk
    (default: the flow module's); the result does not depend on it.

    With ``solver = auto``, a ``general`` choice of the probe is checked against the result:
    where the general solver's windows disagree with each other beyond their covariances
    (:func:`~pcaflow.vo.fusion.chi2_ratio` above ``vo.max_chi2_ratio``), the recording is run
    again with the planar model, and the result whose windows agree better is kept
    (``VoResult.scene_check`` says which and why; the second pass calls no hooks: its flow is
    the first's). The check guards a probe that takes a plane for a general scene: on the
    simulator's planes the general solver's windows disagree 18-55x beyond their covariances
    and its ATE is 6-12x the planar solver's (:class:`~pcaflow.vo.frontend.VoOptions`).
    """
    cfg = dict(config or default_vo_options())
    vo: VoOptions = cfg.pop("vo").validate()
    ego: EgoMotionOptions = cfg.pop("egomotion").validate()
    flow_options = cfg
    if seq.camera is None:
        raise CalibrationError(seq.path, NO_CALIBRATION)
    chunking = {} if chunk_events is None else {"chunk_events": int(chunk_events)}
    result = _vo_pass(seq, vo, ego, flow_options, progress, on_window, on_flow, chunking)
    return check_scene_model(seq, {"vo": vo, "egomotion": ego, **flow_options}, result,
                             chunk_events)


def check_scene_model(seq: Sequence, config: dict, result: VoResult,
                      chunk_events: int | None = None) -> VoResult:
    """:func:`run_vo`'s check of ``auto``'s ``general`` choice: ``result`` unchanged unless
    ``config``'s solver is ``auto``, the run's is ``general`` and its chi-square ratio is above
    ``vo.max_chi2_ratio``; then the better of it and a planar pass over ``seq`` (whose events
    must not have been read yet), with ``scene_check`` saying which and why."""
    cfg = dict(config)
    vo: VoOptions = cfg.pop("vo")
    ego: EgoMotionOptions = cfg.pop("egomotion")
    if vo.solver != "auto" or result.solver != "general" or not (
            result.chi2_ratio > vo.max_chi2_ratio):
        return result
    chunking = {} if chunk_events is None else {"chunk_events": int(chunk_events)}
    planar = _vo_pass(seq, dataclasses.replace(vo, solver="planar"), ego, cfg, None, None, None,
                      chunking)
    keep = planar if planar.chi2_ratio < result.chi2_ratio else result
    check = (f"the general model's windows disagree {result.chi2_ratio:.1f}x beyond their "
             f"covariances (vo.max_chi2_ratio {vo.max_chi2_ratio:g}), the planar model's "
             f"{planar.chi2_ratio:.1f}x: {keep.solver} kept")
    return dataclasses.replace(keep, options={**keep.options, "vo": vo},
                               scene_model=result.scene_model, scene_check=check)


def _vo_pass(seq: Sequence, vo: VoOptions, ego: EgoMotionOptions, flow_options: dict,
             progress, on_window, on_flow, chunking: dict) -> VoResult:
    """One pass of :func:`run_vo`: the flow through the front-end, then the fusion."""
    front = VoFrontend(seq.camera, vo, ego, on_window=on_window, imu=seq.imu)
    # pixel flow: the front-end takes each estimate into normalized coordinates itself
    for chunk in run_flow(seq.events, vo.flow_method, options=flow_options, progress=progress,
                          **chunking):
        if on_flow is not None:
            on_flow(chunk)
        front.add(chunk)
    front.finish()
    records, measurements = front.records, front.measurements
    if len(measurements) == 0:
        raise ConfigError(f"{seq.path}: no window of {front.window_us or vo.window_us} µs with "
                          f"valid flow ({front.n_flow_events:,} of {front.n_events:,} events "
                          f"have flow the ego-motion can use; without flow: "
                          f"{front.flow_reasons()}): the sequence is too short or has too few "
                          f"events for visual odometry (`pcaflow flow` gives each event's "
                          f"reason)")
    fused = fuse_keyframes(seq, vo, records, measurements, front.t0_us, front.window_us)
    config_used = {"vo": vo, "egomotion": ego, **flow_options}
    return VoResult(fused.trajectory, fused.visual, fused.imu, records, front.degenerate,
                    fused.measurements, fused.times, front.n_events, config_used,
                    fused.imu_note or "fused", front.bridged, front.vo.solver, front.scene_model,
                    fused.chi2_ratio)


class Fused(NamedTuple):
    """:func:`fuse_keyframes`' result: the visual pose graph's, the visual-inertial one's (None
    when not fused, ``imu_note`` saying why), the trajectory (the fused one, else the visual),
    the visual graph's :func:`~pcaflow.vo.fusion.chi2_ratio`, and the ``measurements`` and
    keyframe ``times`` from the trajectory's first keyframe on."""

    visual: object
    imu: object
    trajectory: object
    imu_note: str | None
    chi2_ratio: float
    measurements: list
    times: np.ndarray


def fuse_keyframes(seq: Sequence, vo: VoOptions, records: list,
                   measurements: list[RelativePoseMeasurement], t0_us: int, window_us: int,
                   source: str = "pose graph") -> Fused:
    """The keyframes' poses from the windows' ``records`` and relative poses (window ``k``
    spans ``t0_us + k window_us`` to the next keyframe): the visual pose graph, its
    :func:`~pcaflow.vo.fusion.chi2_ratio`, and with an IMU that covers the keyframes (and
    ``vo.use_imu``, and a ratio within ``vo.max_chi2_ratio``) the visual-inertial fusion.
    ``source`` names the trajectory's origin in its info.

    The trajectory starts at the first window the solver's full model estimated: before it
    the flow is still filling its surfaces (6-DoF seed 3: 30-84 flow events in each of the
    first four windows) and its keyframes would carry stand-ins only, or rotations measured
    on a few events (starting at the first rotation-only window instead: DAVIS240C-preset
    6-DoF seed 3 rotation 1.02 -> 1.16 deg); a recording the full model never estimates (a
    pure rotation) starts at its first window."""
    k0 = next((r.k for r in records if r.reason == "OK"), 0)
    if k0 > 0:
        measurements = [dataclasses.replace(m, i=m.i - k0, j=m.j - k0) for m in measurements
                        if m.i >= k0]
    times = t0_us + window_us * np.arange(k0, len(records) + 1, dtype=np.int64)
    prior = _anchor(seq, vo, int(times[0]))
    robust = None if vo.robust == "none" else vo.robust
    visual = fuse_relative_poses(times, measurements, prior_pose=prior, robust=robust, method=vo.fusion)
    ratio = chi2_ratio(visual, measurements)
    imu_result = None
    imu_note = "no IMU in the sequence" if seq.imu is None or not len(seq.imu) else (
        "disabled (vo.use_imu = false)" if not vo.use_imu else None)
    if imu_note is None and ratio > vo.max_chi2_ratio:
        # the IMU would be weighed against visual motions whose covariances understate their
        # errors this much: the box scenes' general-solver runs then fused to 14-70 deg of
        # rotation where the visual result is 3-9 deg
        imu_note = (f"the windows' relative poses disagree with each other "
                    f"{ratio:.1f}x more than their covariances allow (vo.max_chi2_ratio "
                    f"{vo.max_chi2_ratio:g}): fused, the IMU would follow them")
    trajectory = visual.as_trajectory()
    if imu_note is None and (len(times) < 3 or seq.imu.t_us[0] > times[0] or seq.imu.t_us[-1] < times[-1]):
        imu_note = (f"IMU samples [{seq.imu.t_us[0]}, {seq.imu.t_us[-1]}] us do not cover the "
                    f"keyframes [{times[0]}, {times[-1]}] us (or fewer than 3 keyframes)")
    if imu_note is None and vo.check_imu_axes:
        from pcaflow.vo.imu_check import check_imu_axes
        axes = check_imu_axes(records, seq.imu)
        if axes is not None and axes.contradicted:
            imu_note = f"{axes.describe()} (vo.check_imu_axes)"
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
                                info={"source": f"visual-inertial {source}"})
    return Fused(visual, imu_result, trajectory, imu_note, ratio, measurements, times)


def _anchor(seq: Sequence, vo: VoOptions, t0_us: int) -> np.ndarray:
    """Pose of keyframe 0: the ground truth there (if asked and present), else the identity."""
    gt = seq.groundtruth
    if vo.anchor == "groundtruth" and gt is not None and len(gt) >= 2 and gt.t_us[0] <= t0_us <= gt.t_us[-1]:
        return gt.interpolate(np.array([t0_us])).as_matrices()[0]
    return np.eye(4)
