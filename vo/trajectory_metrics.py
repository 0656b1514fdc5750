"""Trajectory errors against ground truth: ATE, RPE over time deltas and over travelled
distance, and drift as a percentage of the distance travelled.

Definitions (docs/algorithms.md, "Trajectory evaluation", has the full text):

* ATE (absolute trajectory error; Sturm et al., IROS 2012): after alignment, per pose
  ``e_k = |p_est,k - p_gt,k|`` (m) and the angle of ``R_est,k^-1 R_gt,k`` (deg) -- evo's
  ``APE`` with ``translation_part`` / ``rotation_angle_deg``.
* RPE over a time delta (evo's ``RPE``): for pose pairs (i, j) ``E = (Q_i^-1 Q_j)^-1
  (P_i^-1 P_j)`` with ground truth Q and aligned estimate P; ``|trans(E)|`` (m), ``angle(E)``
  (deg).
* RPE over sub-trajectories of a travelled distance (rpg_trajectory_evaluation; Zhang &
  Scaramuzza, IROS 2018): pairs (i, j) whose ground-truth path between them is closest to d;
  ``E`` as above, expressed in the world frame through the estimate's rotation at j;
  translation error in m and as % of d, rotation angle, yaw and "gravity" (roll/pitch) error
  in deg, rotation error in deg/m.
* Drift: mean position error over the run divided by the ground-truth path length, x 100
  (the "% of distance travelled" of the Event Camera Dataset literature).

Pure numpy: no file I/O, no printing. All functions take associated trajectories (pose k of
the estimate with pose k of the ground truth): see :func:`pcaflow.vo.align.associate`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import ConfigError
from pcaflow.vo.align import (ALIGN_METHODS, ASSOCIATION_METHODS, DEFAULT_MAX_DIFF_US,
                              MAX_ALIGN_ROT_SIGMA_DEG, ON_DEGENERATE, Alignment, AlignmentCheck,
                              Association, align_checked, associate)

#: Sub-trajectory lengths as fractions of the path (rpg_trajectory_evaluation's default).
DEFAULT_RPE_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
#: Accepted deviation of a sub-trajectory's length from its nominal d (rpg: 0.2 d).
SEGMENT_LENGTH_TOLERANCE = 0.2
#: Accepted excess of a pair's time span over the nominal delta, relative (evo: 0.1).
DELTA_TIME_TOLERANCE = 0.1


# -- statistics -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ErrorStats:
    """Statistics of an error array (its unit): root mean square, mean, median, standard
    deviation (population), min, max and count. NaN (count 0) for an empty array."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, errors) -> "ErrorStats":
        e = np.asarray(errors, np.float64).reshape(-1)
        if e.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, nan, 0)
        return cls(float(np.sqrt(np.mean(e * e))), float(e.mean()), float(np.median(e)),
                   float(e.std()), float(e.min()), float(e.max()), int(e.size))


# -- geometry helpers ---------------------------------------------------------------------------
def path_length(p: np.ndarray) -> float:
    """Length (m) of the polyline through positions ``p`` (N, 3)."""
    p = np.asarray(p, np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def distances_from_start(p: np.ndarray) -> np.ndarray:
    """(N,) travelled distance (m) from the first position to each one along the polyline."""
    p = np.asarray(p, np.float64).reshape(-1, 3)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def _relative(traj: Trajectory, i: np.ndarray, j: np.ndarray) -> tuple[Rotation, np.ndarray]:
    """``T_i^-1 T_j`` for index arrays: (rotation, translation (K, 3))."""
    R = traj.rotations()
    Ri = R[i]
    return Ri.inv() * R[j], Ri.inv().apply(traj.p_w_b[j] - traj.p_w_b[i]).reshape(-1, 3)


def _angle_deg(rot: Rotation) -> np.ndarray:
    return np.degrees(np.atleast_1d(rot.magnitude()))


def _check_pair(est: Trajectory, gt: Trajectory) -> None:
    if len(est) != len(gt):
        raise ValueError(f"associated trajectories differ in length: {len(est)} vs {len(gt)}; "
                         "associate() them first")


# -- absolute errors ----------------------------------------------------------------------------
def absolute_errors(est: Trajectory, gt: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose ATE of an aligned estimate: ``(|p_est - p_gt|`` m, angle of
    ``R_est^-1 R_gt`` deg), each (N,)."""
    _check_pair(est, gt)
    if len(est) == 0:
        return np.zeros(0), np.zeros(0)
    trans = np.linalg.norm(est.p_w_b - gt.p_w_b, axis=1)
    rot = _angle_deg(est.rotations().inv() * gt.rotations())
    return trans, rot


def drift_percent(est: Trajectory, gt: Trajectory) -> float:
    """Mean position error over the run as a percentage of the distance travelled:
    ``100 * mean_k |p_est,k - p_gt,k| / L_gt`` with ``L_gt`` the ground-truth path length over
    the associated poses. NaN when the ground truth does not move."""
    _check_pair(est, gt)
    length = path_length(gt.p_w_b)
    if len(est) == 0 or not length > 0:
        return float("nan")
    return float(100.0 * np.linalg.norm(est.p_w_b - gt.p_w_b, axis=1).mean() / length)


# -- relative errors over time / frame deltas ----------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class RelativeErrors:
    """Relative pose errors for pose pairs ``pairs`` (K, 2) (indices into the associated poses).

    ``trans_m``: (K,) ``|trans(E)|``; ``rot_deg``: (K,) ``angle(E)`` with ``E = (Q_i^-1
    Q_j)^-1 (P_i^-1 P_j)``. ``delta``, ``unit``: the nominal separation ("s" or "frames").
    """

    delta: float
    unit: str
    all_pairs: bool
    pairs: np.ndarray
    trans_m: np.ndarray
    rot_deg: np.ndarray

    @property
    def trans(self) -> ErrorStats:
        return ErrorStats.of(self.trans_m)

    @property
    def rot(self) -> ErrorStats:
        return ErrorStats.of(self.rot_deg)


def pairs_by_frames(n: int, delta: int, *, all_pairs: bool = True) -> np.ndarray:
    """Index pairs ``(i, i + delta)`` (evo ``filter_pairs_by_index``): every i with
    ``i + delta < n`` when ``all_pairs``, else the consecutive ``(0, d), (d, 2d), ...``."""
    if isinstance(delta, bool) or int(delta) != delta or delta < 1:
        raise ConfigError(f"RPE frame delta must be a positive integer, got {delta!r}")
    delta = int(delta)
    starts = np.arange(0, max(n - delta, 0), 1 if all_pairs else delta, dtype=np.int64)
    return np.stack([starts, starts + delta], axis=1).reshape(-1, 2)


def pairs_by_time(t_us: np.ndarray, delta_s: float, *, all_pairs: bool = True,
                  rel_tol: float = DELTA_TIME_TOLERANCE) -> np.ndarray:
    """Index pairs (i, j) whose time span is the delta ``delta_s`` (seconds).

    j is the first sample at or after ``t_i + delta`` (delta rounded to whole microseconds),
    accepted when it is at most ``rel_tol * delta`` later. ``all_pairs``: every i; otherwise
    consecutive, non-overlapping pairs (the next start is j, or after a gap the first sample
    at or after ``t_i + delta``). With equally spaced samples and ``delta = k`` sample periods
    this gives exactly the pairs of :func:`pairs_by_frames` with delta k.
    """
    if not np.isfinite(delta_s) or delta_s <= 0:
        raise ConfigError(f"RPE time delta must be positive seconds, got {delta_s!r}")
    if not rel_tol >= 0:
        raise ConfigError(f"rel_tol must be >= 0, got {rel_tol!r}")
    t = np.asarray(t_us, np.int64)
    d_us = int(round(delta_s * 1e6))
    if d_us < 1:
        raise ConfigError(f"RPE time delta {delta_s!r} s is below one microsecond")
    tol_us = rel_tol * d_us
    j_all = np.searchsorted(t, t + d_us, side="left")
    valid = j_all < len(t)
    ok = valid.copy()
    ok[valid] = t[j_all[valid]] - (t[valid] + d_us) <= tol_us
    if all_pairs:
        i = np.flatnonzero(ok)
        return np.stack([i, j_all[i]], axis=1).astype(np.int64).reshape(-1, 2)
    pairs = []
    i = 0
    while i < len(t) and valid[i]:
        if ok[i]:
            pairs.append((i, int(j_all[i])))
        i = int(j_all[i])
    return np.asarray(pairs, np.int64).reshape(-1, 2)


def relative_errors(est: Trajectory, gt: Trajectory, pairs: np.ndarray, *, delta: float = 0.0,
                    unit: str = "frames", all_pairs: bool = True) -> RelativeErrors:
    """Relative pose errors of the aligned estimate ``est`` against ``gt`` for ``pairs``
    (TUM RGB-D / evo definition, see the module docstring)."""
    _check_pair(est, gt)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return RelativeErrors(delta, unit, all_pairs, pairs, np.zeros(0), np.zeros(0))
    i, j = pairs[:, 0], pairs[:, 1]
    Rq, tq = _relative(gt, i, j)
    Rp, tp = _relative(est, i, j)
    # trans(E) = Rq^-1 (tp - tq): its norm is |tp - tq|
    trans = np.linalg.norm(tp - tq, axis=1)
    rot = _angle_deg(Rq.inv() * Rp)
    return RelativeErrors(delta, unit, all_pairs, pairs, trans, rot)


# -- relative errors over travelled distance (rpg_trajectory_evaluation) --------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class SegmentErrors:
    """Relative errors of sub-trajectories of travelled distance ``distance_m`` (box plots).

    ``fraction``: ``distance_m`` as a share of the path (None when given directly);
    ``pairs`` (K, 2): start and end index of each sub-trajectory; per sub-trajectory:
    ``trans_m`` translation error, ``trans_percent = 100 trans_m / distance_m``, ``rot_deg``
    rotation angle, ``yaw_deg`` |yaw| and ``gravity_deg`` ``sqrt(pitch^2 + roll^2)`` of the
    error rotation in the world frame (z-y-x Euler angles), ``rot_deg_per_m = rot_deg /
    distance_m``.
    """

    distance_m: float
    fraction: float | None
    pairs: np.ndarray
    trans_m: np.ndarray
    trans_percent: np.ndarray
    rot_deg: np.ndarray
    yaw_deg: np.ndarray
    gravity_deg: np.ndarray
    rot_deg_per_m: np.ndarray

    @property
    def n(self) -> int:
        return len(self.pairs)


def segment_lengths(total_m: float, fractions=DEFAULT_RPE_FRACTIONS) -> tuple[float, ...]:
    """Sub-trajectory lengths ``fraction * total_m``, truncated to whole centimetres (as
    rpg_trajectory_evaluation's ``compute_boxplot_distances``)."""
    out = []
    for f in fractions:
        if not 0 < f <= 1:
            raise ConfigError(f"RPE fraction must be in (0, 1], got {f!r}")
        out.append(float(np.floor(f * total_m * 100.0 + 1e-6) / 100.0))
    return tuple(out)


def pairs_by_distance(dist_from_start: np.ndarray, distance_m: float,
                      max_diff_m: float | None = None) -> np.ndarray:
    """Sub-trajectories of travelled length ``distance_m``: pairs (i, j), j >= i the index
    whose distance from i along the path is closest to ``distance_m`` (the first such on a
    tie) and differs from it by less than ``max_diff_m`` (default ``0.2 * distance_m``) --
    rpg_trajectory_evaluation's ``compute_comparison_indices_length``.
    ``dist_from_start``: (N,) non-decreasing, see :func:`distances_from_start`.
    """
    d = np.asarray(dist_from_start, np.float64).reshape(-1)
    if not distance_m > 0:
        raise ConfigError(f"sub-trajectory length must be positive, got {distance_m!r}")
    if max_diff_m is None:
        max_diff_m = SEGMENT_LENGTH_TOLERANCE * distance_m
    n = len(d)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    target = d + distance_m
    k = np.searchsorted(d, target, side="left")  # first index with d >= target (> i)
    kc = np.minimum(k, n - 1)
    # the nearest below target: the first index holding the largest value below it
    lo = np.searchsorted(d, d[np.maximum(k - 1, 0)], side="left")
    lo = np.maximum(lo, np.arange(n))
    err_hi = np.where(k < n, np.abs(d[kc] - target), np.inf)
    err_lo = np.abs(d[lo] - target)
    use_hi = err_hi < err_lo
    j = np.where(use_hi, kc, lo)
    err = np.where(use_hi, err_hi, err_lo)
    i = np.flatnonzero(err < max_diff_m)
    return np.stack([i, j[i]], axis=1).astype(np.int64).reshape(-1, 2)


def segment_errors(est: Trajectory, gt: Trajectory, distance_m: float, *,
                   max_diff_m: float | None = None,
                   fraction: float | None = None) -> SegmentErrors:
    """Relative errors of the aligned estimate over sub-trajectories of ``distance_m``.

    For each pair (i, j) of :func:`pairs_by_distance` on the ground-truth path:
    ``E_c = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` (the aligned estimate P carries the Sim(3) scale,
    which is rpg's ``T_c1_c2[:3, 3] *= scale``), ``E_w = R_Pj E_c R_Pj^-1`` (rpg's
    ``T_error_in_w``; here ``R_Pj`` is the *aligned* estimate's rotation, so yaw is about the
    ground-truth world z, the gravity axis of a mocap frame). See :class:`SegmentErrors`.
    """
    _check_pair(est, gt)
    pairs = pairs_by_distance(distances_from_start(gt.p_w_b), distance_m, max_diff_m)
    empty = np.zeros(0)
    if len(pairs) == 0:
        return SegmentErrors(distance_m, fraction, pairs, *(empty,) * 6)
    i, j = pairs[:, 0], pairs[:, 1]
    Rq, tq = _relative(gt, i, j)
    Rp, tp = _relative(est, i, j)
    Rq_inv = Rq.inv()
    R_err = Rq_inv * Rp
    trans = np.linalg.norm(tp - tq, axis=1)
    Rj = est.rotations()[j]
    R_err_w = Rj * R_err * Rj.inv()
    ypr = np.atleast_2d(R_err_w.as_euler("ZYX"))
    rot = _angle_deg(R_err)
    return SegmentErrors(distance_m, fraction, pairs, trans, 100.0 * trans / distance_m, rot,
                         np.degrees(np.abs(ypr[:, 0])),
                         np.degrees(np.hypot(ypr[:, 1], ypr[:, 2])), rot / distance_m)


# -- everything at once -------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EvaluationOptions:
    """Options of :func:`evaluate_trajectory` (its keyword arguments, with the same defaults).

    ``align``: "sim3", "se3", "posyaw" or "none"; ``n_align``: poses used for the alignment
    (None: all); ``max_diff_us``: association tolerance, int us (10 ms); ``offset_us``: added
    to the estimate's times, int us; ``association``: "nearest" or "interpolate";
    ``rpe_fractions``: sub-trajectory lengths as fractions of the path (0.1 ... 0.5);
    ``rpe_delta_s``: RPE time delta, seconds (None: no time RPE); ``rpe_all_pairs``: every
    start pose (True) or consecutive non-overlapping pairs; ``max_align_rot_sigma_deg``: the
    largest 1-sigma of the alignment's rotation for which it counts as determined (2 deg);
    ``on_degenerate``: what a degenerate alignment gets, "origin" (the first pose's instead,
    the default), "keep" or "error" (:func:`~pcaflow.vo.align.align_checked`).
    """

    align: str = "sim3"
    n_align: int | None = None
    max_diff_us: int = DEFAULT_MAX_DIFF_US
    offset_us: int = 0
    association: str = "nearest"
    rpe_fractions: tuple[float, ...] = DEFAULT_RPE_FRACTIONS
    rpe_delta_s: float | None = 1.0
    rpe_all_pairs: bool = True
    max_align_rot_sigma_deg: float = MAX_ALIGN_ROT_SIGMA_DEG
    on_degenerate: str = "origin"

    def __post_init__(self):
        if self.align not in ALIGN_METHODS:
            raise ConfigError(f"alignment method {self.align!r}; expected one of {ALIGN_METHODS}")
        if self.association not in ASSOCIATION_METHODS:
            raise ConfigError(f"association method {self.association!r}; expected one of "
                              f"{ASSOCIATION_METHODS}")
        fr = tuple(float(f) for f in self.rpe_fractions)
        if any(not 0 < f <= 1 for f in fr):
            raise ConfigError(f"RPE fractions must be in (0, 1], got {self.rpe_fractions!r}")
        object.__setattr__(self, "rpe_fractions", fr)
        if self.rpe_delta_s is not None and not (np.isfinite(self.rpe_delta_s)
                                                 and self.rpe_delta_s > 0):
            raise ConfigError(f"RPE time delta must be positive seconds, got {self.rpe_delta_s!r}")
        if self.on_degenerate not in ON_DEGENERATE:
            raise ConfigError(f"on_degenerate {self.on_degenerate!r}; expected one of "
                              f"{ON_DEGENERATE}")
        if not (np.isfinite(self.max_align_rot_sigma_deg) and self.max_align_rot_sigma_deg > 0):
            raise ConfigError(f"max_align_rot_sigma_deg must be positive degrees, got "
                              f"{self.max_align_rot_sigma_deg!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class TrajectoryErrors:
    """All errors of one estimate against ground truth (see :func:`evaluate_trajectory`).

    ``options``: the settings used; ``association``: the pairing (indices, time differences, settings); ``alignment``: the
    transform applied; ``est_aligned``, ``gt``: the associated poses, aligned estimate first;
    ``t_us``: (K,) the estimate's times of the associated poses (its own time base).
    ``ate_trans_m``, ``ate_rot_deg``: (K,) per-pose absolute errors, with their statistics
    ``ate_trans`` (m) and ``ate_rot`` (deg). ``path_length_m``: ground-truth path over the
    associated poses. ``drift_percent``: ``100 mean(ate_trans_m) / path_length_m``;
    ``final_drift_percent``: ``100 ate_trans_m[-1] / path_length_m``. ``rpe_time``: relative
    errors over ``rpe_delta_s`` (None when not asked for); ``rpe_segments``: one
    :class:`SegmentErrors` per sub-trajectory length. ``alignment_check``: whether the
    requested alignment was determined and what was done instead
    (:class:`~pcaflow.vo.align.AlignmentCheck`; its ``message`` is the warning to show).
    """

    options: EvaluationOptions
    association: Association
    alignment: Alignment
    est_aligned: Trajectory
    gt: Trajectory
    t_us: np.ndarray
    ate_trans_m: np.ndarray
    ate_rot_deg: np.ndarray
    ate_trans: ErrorStats
    ate_rot: ErrorStats
    path_length_m: float
    drift_percent: float
    final_drift_percent: float
    rpe_time: RelativeErrors | None
    rpe_segments: tuple[SegmentErrors, ...]
    alignment_check: AlignmentCheck | None = None

    @property
    def warnings(self) -> tuple[str, ...]:
        """What a reader of these numbers must be told (a degenerate alignment)."""
        c = self.alignment_check
        return (c.message,) if c is not None and c.degenerate else ()

    @property
    def ate_trans_rmse_m(self) -> float:
        """ATE translation RMSE, metres."""
        return self.ate_trans.rmse

    @property
    def ate_rot_rmse_deg(self) -> float:
        """ATE rotation RMSE, degrees."""
        return self.ate_rot.rmse

    @property
    def n(self) -> int:
        return len(self.t_us)


def evaluate_trajectory(est: Trajectory, gt: Trajectory, *, align: str = "sim3",
                        n_align: int | None = None, max_diff_us: int = DEFAULT_MAX_DIFF_US,
                        offset_us: int = 0, association: str = "nearest",
                        rpe_fractions=DEFAULT_RPE_FRACTIONS, rpe_delta_s: float | None = 1.0,
                        rpe_all_pairs: bool = True,
                        max_align_rot_sigma_deg: float = MAX_ALIGN_ROT_SIGMA_DEG,
                        on_degenerate: str = "origin") -> TrajectoryErrors:
    """Associate, align and compute every error of ``est`` against ``gt``.

    ``align``: "sim3", "se3", "posyaw" or "none" with ``n_align`` poses (None: all), see
    :func:`~pcaflow.vo.align.align_trajectory`; an alignment the positions do not determine
    (rotation 1-sigma above ``max_align_rot_sigma_deg``, too few or collinear poses) is
    replaced by the first pose's, kept, or refused as ``on_degenerate`` says
    (:func:`~pcaflow.vo.align.align_checked`; ``alignment_check`` of the result tells);
    ``max_diff_us``, ``offset_us`` (added to the
    estimate's times), ``association`` ("nearest" or "interpolate"): see
    :func:`~pcaflow.vo.align.associate`. Relative errors are computed on the aligned estimate
    (so a Sim(3) alignment corrects their scale; SE(3) and yaw alignments do not change them):
    over ``rpe_delta_s`` seconds (None: skipped; pairs of :func:`pairs_by_time`) and over
    sub-trajectories of ``rpe_fractions`` of the path length (:func:`segment_lengths`,
    :func:`segment_errors`; a length that truncates to 0 cm is skipped). The keywords are the
    fields of :class:`EvaluationOptions`: ``evaluate_trajectory(est, gt,
    **dataclasses.asdict(options))``.
    """
    o = EvaluationOptions(align, n_align, max_diff_us, offset_us, association,
                          tuple(rpe_fractions), rpe_delta_s, rpe_all_pairs,
                          max_align_rot_sigma_deg, on_degenerate)
    a = associate(est, gt, max_diff_us=o.max_diff_us, offset_us=o.offset_us, method=o.association)
    alignment, est_al, check = align_checked(a.est, a.gt, o.align, o.n_align,
                                             limit_deg=o.max_align_rot_sigma_deg,
                                             on_degenerate=o.on_degenerate)
    gt_a = a.gt
    trans, rot = absolute_errors(est_al, gt_a)
    length = path_length(gt_a.p_w_b)
    if length > 0:
        drift = float(100.0 * trans.mean() / length)
        final = float(100.0 * trans[-1] / length)
    else:
        drift = final = float("nan")
    rpe_time = None
    if o.rpe_delta_s is not None:
        pairs = pairs_by_time(est_al.t_us, o.rpe_delta_s, all_pairs=o.rpe_all_pairs)
        rpe_time = relative_errors(est_al, gt_a, pairs, delta=float(o.rpe_delta_s), unit="s",
                                   all_pairs=o.rpe_all_pairs)
    segments = tuple(segment_errors(est_al, gt_a, d, fraction=f)
                     for f, d in zip(o.rpe_fractions, segment_lengths(length, o.rpe_fractions))
                     if d > 0)
    return TrajectoryErrors(o, a, alignment, est_al, gt_a, est_al.t_us.copy(), trans, rot,
                            ErrorStats.of(trans), ErrorStats.of(rot), length, drift, final,
                            rpe_time, segments, check)
