"""Pose-graph fusion of relative-pose measurements between keyframes (GTSAM).

The ego-motion front end measures relative poses ``T_i_j`` (keyframe ``j`` in the frame of
keyframe ``i``) over several baselines (k->k+1, k->k+2, ...), each with a 6x6 covariance. The
poses ``T_w_c`` of all keyframes are the maximum a-posteriori estimate of a factor graph
(Dellaert & Kaess, *Factor Graphs for Robot Perception*, 2017, eq. 2.7):

* one ``PriorFactorPose3`` on keyframe 0 at ``prior_pose`` (fixes the gauge: the world frame);
* one ``BetweenFactorPose3`` per measurement, error ``e = Log(T_i_j_meas^-1 T_w_i^-1 T_w_j)``
  in GTSAM's Pose3 tangent order ``(rotation rad, translation)``, with the noise model
  ``Robust(m-estimator, Gaussian.Covariance(covariance))``.

The m-estimator acts on the Mahalanobis norm of ``e`` (GTSAM's "Block" reweighting), so its
threshold ``robust_k`` is in standard deviations of a 6-D residual: the default
``sqrt(chi2_6(0.95)) = 3.55`` leaves 95 % of inliers in the quadratic region.

Monocular translation carries an unknown global scale: the graph does not care, its output
translations are in the measurements' units. :mod:`pcaflow.vo.imu_fusion` recovers metres.

Initial guess: keyframes in order, each from the measurement (of those from earlier keyframes)
that agrees best with the others, so a gross outlier on k->k+1 does not throw the chain off
while k->k+2 and k->k+3 agree.

Two solvers give the same optimum: batch Levenberg-Marquardt (:class:`PoseGraph`, offline) and
iSAM2 (:class:`IncrementalPoseGraph`, one keyframe at a time; Kaess et al., IJRR 2012). Pure
math: no file I/O, no printing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import ConfigError, TrajectoryError

ROBUST_CHOICES = ("huber", "cauchy", None)
METHOD_CHOICES = ("batch", "isam2")
#: Default m-estimator threshold, in standard deviations of the 6-D whitened residual:
#: ``sqrt(chi2.ppf(0.95, 6))``.
DEFAULT_ROBUST_K = 3.5485
#: Mahalanobis distance (std devs) beyond which a measurement counts as disagreeing with an
#: initial-guess candidate (:func:`_consensus_guess`).
CONSENSUS_GATE = 3.0 * DEFAULT_ROBUST_K
#: Largest accepted deviation of ``R_i_j^T R_i_j`` from the identity (max abs entry).
ROTATION_TOLERANCE = 1e-6


# -- inputs / options / outputs -----------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class RelativePoseMeasurement:
    """Measured pose of keyframe ``j`` in the frame of keyframe ``i`` (``0 <= i < j``).

    ``R_i_j``: float64 (3, 3) rotation frame j -> frame i; ``t_i_j``: float64 (3,) position of
    keyframe j in frame i, in the front end's translation units (metres, or an unknown common
    scale for monocular vision); ``covariance``: float64 (6, 6) symmetric positive definite
    covariance of the error ``Log(T_true^-1 T_meas)`` in GTSAM's tangent order: rotation (rad^2)
    first, then translation (units^2). Arrays are copied; shapes are checked here, values
    (finite, orthonormal, positive definite, indices) by the fusion functions.
    """

    i: int
    j: int
    R_i_j: np.ndarray
    t_i_j: np.ndarray
    covariance: np.ndarray

    def __post_init__(self):
        R = np.array(self.R_i_j, dtype=np.float64).reshape(3, 3)
        t = np.array(self.t_i_j, dtype=np.float64).reshape(3)
        c = np.array(self.covariance, dtype=np.float64).reshape(6, 6)
        for name, value in (("i", self.i), ("j", self.j)):
            if int(value) != value:
                raise ValueError(f"keyframe index {name} must be an integer, got {value!r}")
        object.__setattr__(self, "i", int(self.i))
        object.__setattr__(self, "j", int(self.j))
        object.__setattr__(self, "R_i_j", R)
        object.__setattr__(self, "t_i_j", t)
        object.__setattr__(self, "covariance", c)

    def T_i_j(self) -> np.ndarray:
        """The measurement as a (4, 4) homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_i_j, self.t_i_j
        return T


@dataclasses.dataclass(frozen=True)
class PoseGraphOptions:
    """Solver settings of the pose graph (the robust kernel is an argument of its own).

    ``prior_sigma_rot_rad`` / ``prior_sigma_trans``: standard deviations of the prior that pins
    keyframe 0 to ``prior_pose`` (rad; translation units). ``max_iterations`` and
    ``relative_error_tol`` / ``absolute_error_tol``: Levenberg-Marquardt stopping rules (GTSAM's
    meaning: change of the total error between iterations). ``isam2_relinearize_threshold``:
    tangent-space step (rad / units) above which iSAM2 relinearizes a variable;
    ``isam2_max_extra_updates``: at most this many update() calls without new factors in
    :meth:`IncrementalPoseGraph.estimate` until the estimate moves less than
    ``isam2_convergence``, which brings iSAM2 onto the batch optimum.
    """

    prior_sigma_rot_rad: float = 1e-6
    prior_sigma_trans: float = 1e-6
    max_iterations: int = 100
    relative_error_tol: float = 1e-10
    absolute_error_tol: float = 1e-12
    isam2_relinearize_threshold: float = 1e-5
    isam2_max_extra_updates: int = 10
    isam2_convergence: float = 1e-9

    def __post_init__(self):
        for name in ("prior_sigma_rot_rad", "prior_sigma_trans", "isam2_relinearize_threshold"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PoseGraphOptions.{name} must be > 0, "
                                  f"got {getattr(self, name)!r}")
        if self.max_iterations < 1 or self.isam2_max_extra_updates < 0:
            raise ConfigError("PoseGraphOptions: max_iterations must be >= 1 and "
                              "isam2_max_extra_updates >= 0")


@dataclasses.dataclass(frozen=True, eq=False)
class FusionResult:
    """Fused keyframe poses.

    ``t_us``: int64 (K,) keyframe times as given (same time base); ``T_w_c``: float64 (K, 4, 4)
    camera-to-world poses, ``T_w_c[0]`` at the prior pose, translations in the measurements'
    units; ``covariances``: float64 (K, 6, 6) marginal covariance of each pose in its local
    tangent space (``T_true = T_est Exp(d)``, ``d`` = (rotation rad, translation)), or None when
    not requested; ``iterations``: Levenberg-Marquardt iterations (batch) or iSAM2 update calls;
    ``initial_error`` / ``final_error``: the graph's total error ``sum_f rho_f(|e_f|_Sigma)``
    (``0.5 chi^2`` without a robust kernel) at the initial guess (chained measurements; nan
    from :meth:`IncrementalPoseGraph.estimate`, whose guesses come one keyframe at a time) and
    at the estimate; ``method``: "batch" or "isam2".
    """

    t_us: np.ndarray
    T_w_c: np.ndarray
    covariances: np.ndarray | None
    iterations: int
    initial_error: float
    final_error: float
    method: str

    def __len__(self) -> int:
        return len(self.t_us)

    def as_trajectory(self) -> Trajectory:
        """The poses as a :class:`~pcaflow.datasets.trajectory.Trajectory` (body = camera)."""
        quat = Rotation.from_matrix(self.T_w_c[:, :3, :3]).as_quat()
        return Trajectory(self.t_us.copy(), self.T_w_c[:, :3, 3].copy(), quat,
                          info={"source": f"pose graph ({self.method})"})


# -- helpers shared with imu_fusion -----------------------------------------------------------
def pose3(T: np.ndarray) -> gtsam.Pose3:
    """(4, 4) homogeneous matrix -> gtsam.Pose3 (rotation projected onto SO(3))."""
    T = np.asarray(T, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3.ClosestTo(T[:3, :3]), T[:3, 3].copy())


def robust_noise(covariance: np.ndarray, robust: str | None, robust_k: float | None):
    """GTSAM noise model ``Robust(m-estimator(k), Gaussian.Covariance(covariance))`` (or the
    plain Gaussian for ``robust=None``); ``robust_k`` None gives :data:`DEFAULT_ROBUST_K`."""
    gaussian = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=np.float64))
    if robust is None:
        return gaussian
    k = DEFAULT_ROBUST_K if robust_k is None else float(robust_k)
    estimator = {"huber": gtsam.noiseModel.mEstimator.Huber,
                 "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[robust].Create(k)
    return gtsam.noiseModel.Robust.Create(estimator, gaussian)


def check_robust(robust: str | None, robust_k: float | None) -> None:
    """Raise ConfigError unless ``robust`` is one of :data:`ROBUST_CHOICES` and k > 0."""
    if robust not in ROBUST_CHOICES:
        raise ConfigError(f"robust must be one of {ROBUST_CHOICES}, got {robust!r}")
    if robust_k is not None and not (np.isfinite(robust_k) and robust_k > 0):
        raise ConfigError(f"robust_k must be a finite number > 0, got {robust_k!r}")


def checked_times(times_us) -> np.ndarray:
    """Keyframe times as int64 (K,), strictly increasing, K >= 1; else TrajectoryError."""
    t = np.asarray(times_us)
    if t.ndim != 1 or len(t) == 0:
        raise TrajectoryError(None, f"keyframe times must be a non-empty 1-D array, got shape "
                              f"{t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise TrajectoryError(None, f"keyframe times must be integer microseconds, got {t.dtype}")
    t = t.astype(np.int64)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise TrajectoryError(None, f"keyframe time {t[k]} us is not later than the previous "
                              f"keyframe's {t[k - 1]} us", position=f"keyframe {k}")
    return t


def check_measurement(m: RelativePoseMeasurement, n_keyframes: int, position: str) -> None:
    """Raise TrajectoryError (at ``position``) unless ``m`` is usable in a K-keyframe graph."""
    if not isinstance(m, RelativePoseMeasurement):
        raise TypeError(f"{position}: expected a RelativePoseMeasurement, got {type(m).__name__}")
    if not (0 <= m.i < m.j < n_keyframes):
        raise TrajectoryError(None, f"keyframe indices must satisfy 0 <= i < j < {n_keyframes}, "
                              f"got i={m.i}, j={m.j}", position=position)
    if not (np.isfinite(m.R_i_j).all() and np.isfinite(m.t_i_j).all()
            and np.isfinite(m.covariance).all()):
        raise TrajectoryError(None, "measurement is not finite", position=position)
    dev = np.abs(m.R_i_j.T @ m.R_i_j - np.eye(3)).max()
    if dev > ROTATION_TOLERANCE or np.linalg.det(m.R_i_j) <= 0:
        raise TrajectoryError(None, f"R_i_j is not a rotation (|R^T R - I| = {dev:.3g}, "
                              f"det = {np.linalg.det(m.R_i_j):.3g})", position=position)
    c = m.covariance
    if np.abs(c - c.T).max() > 1e-9 * max(1.0, np.abs(c).max()):
        raise TrajectoryError(None, "covariance is not symmetric", position=position)
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise TrajectoryError(None, "covariance is not positive definite",
                              position=position) from None


def _consensus_guess(poses: np.ndarray, incoming: list[RelativePoseMeasurement]) -> np.ndarray:
    """Pose of a keyframe from the measurement (among ``incoming``, all from placed keyframes)
    whose prediction agrees best with the others: least sum of squared Mahalanobis distances,
    each truncated at ``CONSENSUS_GATE^2`` (wider than the m-estimator's threshold because
    the placed keyframes have drifted), ties to the shortest baseline. One gross outlier
    among three baselines thus does not spoil the initial guess."""
    candidates = [poses[m.i] @ m.T_i_j() for m in incoming]
    if len(candidates) == 1:
        return candidates[0]
    infos = [np.linalg.inv(m.covariance) for m in incoming]
    best, best_cost = candidates[0], np.inf
    for c in candidates:
        cost = 0.0
        for m, info in zip(incoming, infos):
            e = gtsam.Pose3.Logmap(pose3(m.T_i_j()).between(pose3(np.linalg.inv(poses[m.i]) @ c)))
            cost += min(float(e @ info @ e), CONSENSUS_GATE ** 2)
        if cost < best_cost - 1e-12:
            best, best_cost = c, cost
    return best


def chain_initial_poses(n_keyframes: int, measurements: Sequence[RelativePoseMeasurement],
                        T_w_0: np.ndarray) -> np.ndarray:
    """Initial guess (K, 4, 4): keyframe 0 at ``T_w_0``, each later keyframe from its
    measurements from earlier keyframes (:func:`_consensus_guess`), then any keyframe still
    unplaced through any measurement touching a placed one. TrajectoryError names a keyframe
    that no chain of measurements connects to keyframe 0."""
    poses = np.full((n_keyframes, 4, 4), np.nan)
    poses[0] = T_w_0
    incoming: dict[int, list[RelativePoseMeasurement]] = {}
    for m in measurements:
        incoming.setdefault(m.j, []).append(m)
    for k in range(1, n_keyframes):
        ms = sorted((m for m in incoming.get(k, []) if not np.isnan(poses[m.i, 0, 0])),
                    key=lambda m: -m.i)
        if ms:
            poses[k] = _consensus_guess(poses, ms)
    placed = ~np.isnan(poses[:, 0, 0])
    changed = True
    while changed and not placed.all():
        changed = False
        for m in measurements:
            if placed[m.i] and not placed[m.j]:
                poses[m.j], placed[m.j], changed = poses[m.i] @ m.T_i_j(), True, True
            elif placed[m.j] and not placed[m.i]:
                poses[m.i] = poses[m.j] @ np.linalg.inv(m.T_i_j())
                placed[m.i], changed = True, True
    if not placed.all():
        k = int(np.argmin(placed))
        raise TrajectoryError(None, "no chain of relative-pose measurements connects this "
                              "keyframe to keyframe 0", position=f"keyframe {k}")
    return poses


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values,
                        options, python_factors: bool = False) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt with ``options.max_iterations``, ``relative_error_tol`` and
    ``absolute_error_tol``; returns the solution and the number of iterations.

    ``python_factors``: the graph holds ``gtsam.CustomFactor`` s (Python callbacks). Inside
    GTSAM's optimizer every callback receives a copy of the optimizer's whole ``Values``, so
    one linearization costs O(variables) per such factor and the solve O(keyframes^2)
    (docs/benchmarks.md: 999 keyframes, 8 iterations, 7.95 s); the iterations are then
    driven from Python (:func:`_levenberg_marquardt_from_python`), where the callbacks see the
    caller's own ``Values``, with the same steps and the same result."""
    if python_factors:
        return _levenberg_marquardt_from_python(graph, initial, options)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(options.max_iterations)
    params.setRelativeErrorTol(options.relative_error_tol)
    params.setAbsoluteErrorTol(options.absolute_error_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    values = optimizer.optimize()
    return values, int(optimizer.iterations())


#: GTSAM's ``LevenbergMarquardtParams`` defaults, which :func:`_levenberg_marquardt_from_python`
#: follows: initial lambda, its fixed factor, its bounds, the least model fidelity of a step.
LM_LAMBDA_INITIAL, LM_LAMBDA_FACTOR, LM_LAMBDA_UPPER, LM_LAMBDA_LOWER = 1e-5, 10.0, 1e5, 0.0
LM_MIN_MODEL_FIDELITY = 1e-3


def _levenberg_marquardt_from_python(graph, initial, options) -> tuple[gtsam.Values, int]:
    """GTSAM's Levenberg-Marquardt (isotropic damping ``lambda I`` per variable, a fixed lambda
    factor, COLAMD ordering, multifrontal Cholesky; ``NonlinearOptimizer::defaultOptimize`` and
    ``LevenbergMarquardtOptimizer::tryLambda``) with its iterations driven from Python: each
    linearization and error evaluation runs on a ``Values`` Python holds. The same steps and,
    to rounding, the same result (``tests/test_vo_fusion.py``; bit for bit on the fusion's
    graphs, whose ``pcaflow vo`` outputs are identical byte for byte)."""
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    values = gtsam.Values(initial)
    zero = values.zeroVectors()
    keys = list(values.keys())
    dims = [zero.at(k).shape[0] for k in keys]
    lam, iterations = LM_LAMBDA_INITIAL, 0
    error = graph.error(values)
    if options.max_iterations <= 0:
        return values, 0
    while True:
        before = error
        linear = graph.linearize(values)
        while True:                                   # tryLambda until a step is taken
            damped = linear.clone()
            sigma = 1.0 / np.sqrt(lam)
            for k, d in zip(keys, dims):
                damped.add(gtsam.JacobianFactor(k, np.eye(d), np.zeros(d),
                                                gtsam.noiseModel.Isotropic.Sigma(d, sigma)))
            success = stop = False
            try:
                delta = damped.optimize(ordering)
            except RuntimeError:                      # an indeterminant system: more damping
                delta = None
            if delta is not None:
                old_linear = linear.error(zero)
                linear_change = old_linear - linear.error(delta)
                if linear_change >= 0:
                    candidate = values.retract(delta)
                    candidate_error = graph.error(candidate)
                    change = error - candidate_error
                    if linear_change > np.finfo(float).eps * old_linear:
                        success = change / linear_change > LM_MIN_MODEL_FIDELITY
                    else:
                        success = True
                    stop = abs(change) < options.relative_error_tol * error
            if success:
                values, error = candidate, candidate_error
                lam = max(LM_LAMBDA_LOWER, lam / LM_LAMBDA_FACTOR)
                iterations += 1
                break
            if stop:
                break
            lam *= LM_LAMBDA_FACTOR
            if lam >= LM_LAMBDA_UPPER:
                break
        decrease = before - error
        if (iterations >= options.max_iterations or error <= 0.0 or not np.isfinite(before)
                or decrease / before <= options.relative_error_tol
                or decrease <= options.absolute_error_tol):
            return values, iterations


def _prior_noise(options: PoseGraphOptions):
    return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, options.prior_sigma_rot_rad),
                                                  np.full(3, options.prior_sigma_trans)])


def _between(m: RelativePoseMeasurement, robust, robust_k) -> gtsam.BetweenFactorPose3:
    return gtsam.BetweenFactorPose3(X(m.i), X(m.j), pose3(m.T_i_j()),
                                    robust_noise(m.covariance, robust, robust_k))


def _matrices(values: gtsam.Values, n: int) -> np.ndarray:
    return np.stack([values.atPose3(X(k)).matrix() for k in range(n)])


def _prior_matrix(prior_pose) -> np.ndarray:
    T = np.eye(4) if prior_pose is None else np.asarray(prior_pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ConfigError(f"prior_pose must be a finite (4, 4) matrix, got shape {T.shape}")
    if np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > ROTATION_TOLERANCE:
        raise ConfigError("prior_pose's rotation block is not orthonormal")
    return T


# -- batch ------------------------------------------------------------------------------------
class PoseGraph:
    """The factor graph of a whole sequence, solved in one batch.

    ``times_us``: int64 (K,) keyframe times; ``measurements``: relative poses between them;
    ``prior_pose``: (4, 4) ``T_w_c`` of keyframe 0 (identity by default); ``robust``: "huber",
    "cauchy" or None; ``robust_k``: m-estimator threshold (std devs, default
    :data:`DEFAULT_ROBUST_K`). ``graph`` and ``initial`` are the GTSAM objects (read-only use).
    """

    def __init__(self, times_us, measurements: Iterable[RelativePoseMeasurement], *,
                 prior_pose=None, robust: str | None = "huber", robust_k: float | None = None,
                 options: PoseGraphOptions | None = None):
        check_robust(robust, robust_k)
        self.options = options or PoseGraphOptions()
        self._robust, self._robust_k = robust, robust_k
        self.t_us = checked_times(times_us)
        self.measurements = list(measurements)
        for n, m in enumerate(self.measurements):
            check_measurement(m, len(self.t_us), f"measurement {n}")
        T0 = self._T0 = _prior_matrix(prior_pose)
        self.graph = self._factor_graph(T0, robust)
        self.initial = gtsam.Values()
        for k, T in enumerate(chain_initial_poses(len(self.t_us), self.measurements, T0)):
            self.initial.insert(X(k), pose3(T))

    def _factor_graph(self, T0: np.ndarray, robust: str | None) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(0), pose3(T0), _prior_noise(self.options)))
        for m in self.measurements:
            graph.add(_between(m, robust, self._robust_k))
        return graph

    def optimize(self, *, method: str = "batch", covariances: bool = False) -> FusionResult:
        """Solve with Levenberg-Marquardt ("batch") or by feeding the keyframes one at a time
        to iSAM2 ("isam2"); ``covariances``: also compute the marginal covariances.

        Batch with the (non-convex) Cauchy kernel first solves with Huber at the same ``k``
        and starts Cauchy from there, so that a keyframe whose initial guess came through an
        outlier is pulled back before Cauchy gives its factors near-zero weight."""
        if method not in METHOD_CHOICES:
            raise ConfigError(f"method must be one of {METHOD_CHOICES}, got {method!r}")
        if method == "isam2":
            return self._optimize_isam2(covariances)
        start, iterations = self.initial, 0
        if self._robust == "cauchy":
            huber = self._factor_graph(self._T0, "huber")
            start, iterations = levenberg_marquardt(huber, start, self.options)
        values, more = levenberg_marquardt(self.graph, start, self.options)
        cov = None
        if covariances:
            marginals = gtsam.Marginals(self.graph, values)
            cov = np.stack([marginals.marginalCovariance(X(k)) for k in range(len(self.t_us))])
        return FusionResult(self.t_us.copy(), _matrices(values, len(self.t_us)), cov,
                            iterations + more, float(self.graph.error(self.initial)),
                            float(self.graph.error(values)), "batch")

    def _optimize_isam2(self, covariances: bool) -> FusionResult:
        inc = IncrementalPoseGraph(prior_pose=self._T0,
                                   robust=self._robust, robust_k=self._robust_k,
                                   options=self.options)
        by_j: dict[int, list[RelativePoseMeasurement]] = {}
        for m in self.measurements:
            by_j.setdefault(m.j, []).append(m)
        for k, t in enumerate(self.t_us):
            inc.add_keyframe(int(t), by_j.get(k, []))
        result = inc.estimate(covariances=covariances)
        return dataclasses.replace(result, initial_error=float(self.graph.error(self.initial)))


def fuse_relative_poses(times_us, measurements: Iterable[RelativePoseMeasurement], *,
                        prior_pose=None, robust: str | None = "huber",
                        robust_k: float | None = None, method: str = "batch",
                        covariances: bool = False,
                        options: PoseGraphOptions | None = None) -> FusionResult:
    """Fuse relative-pose measurements into keyframe poses ``T_w_c`` (one call).

    ``times_us`` int64 (K,) strictly increasing; ``measurements`` with ``0 <= i < j < K``, all
    keyframes connected to keyframe 0; ``prior_pose`` (4, 4) pose of keyframe 0 (identity);
    ``robust`` "huber" | "cauchy" | None and ``robust_k`` (std devs of the 6-D residual);
    ``method`` "batch" (Levenberg-Marquardt) or "isam2" (incremental, same optimum);
    ``covariances``: marginal covariances too. Raises TrajectoryError for bad input (position
    "measurement n" or "keyframe k"), ConfigError for bad options.
    """
    graph = PoseGraph(times_us, measurements, prior_pose=prior_pose, robust=robust,
                      robust_k=robust_k, options=options)
    return graph.optimize(method=method, covariances=covariances)


#: Median of the chi-square distribution with 6 degrees of freedom (``chi2.median(6)``).
CHI2_6_MEDIAN = 5.3481


def chi2_ratio(result: FusionResult,
                            measurements: Sequence[RelativePoseMeasurement]) -> float:
    """How much the measurements disagree with the fused poses, in units of their covariances:
    the median over measurements of ``e^T Sigma^-1 e`` (``e = Log(T_i_j_meas^-1 T_w_i^-1
    T_w_j)``) over the median of chi-square with 6 degrees of freedom (:data:`CHI2_6_MEDIAN`).
    About 1 (or below) when the covariances describe the disagreement; the median ignores the
    few outliers a robust kernel handles. It sees the graph's redundancy only (k -> k+1
    against k -> k+2 ..., whose windows share events), so it bounds the true inconsistency
    from below. nan without measurements."""
    chi = []
    for m in measurements:
        e = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(m.T_i_j()) @ np.linalg.inv(
            result.T_w_c[m.i]) @ result.T_w_c[m.j]))
        chi.append(float(e @ np.linalg.solve(m.covariance, e)))
    return float(np.median(chi)) / CHI2_6_MEDIAN if chi else float("nan")


# -- incremental ------------------------------------------------------------------------------
class IncrementalPoseGraph:
    """The same graph grown one keyframe at a time and solved by iSAM2.

    :meth:`add_keyframe` appends keyframe ``k`` (0, 1, 2, ... in order) with its measurements
    from earlier keyframes (``j == k``, ``i < k``; none for keyframe 0, at least one after);
    :meth:`estimate` returns the current solution. Arguments as :class:`PoseGraph`.

    A new keyframe starts at :func:`_consensus_guess` of its measurements. Unlike the batch
    solver there is no Huber warm start for Cauchy: when all of a keyframe's measurements
    disagree (two outliers of three) Cauchy can stay in a wrong minimum, so prefer Huber here.
    """

    def __init__(self, *, prior_pose=None, robust: str | None = "huber",
                 robust_k: float | None = None, options: PoseGraphOptions | None = None):
        check_robust(robust, robust_k)
        self.options = options or PoseGraphOptions()
        self._robust, self._robust_k = robust, robust_k
        self._T0 = _prior_matrix(prior_pose)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.options.isam2_relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()
        self._times: list[int] = []
        self._updates = 0
        self._last = gtsam.Values()

    def __len__(self) -> int:
        return len(self._times)

    def add_keyframe(self, t_us: int, measurements_to_previous: Iterable[RelativePoseMeasurement]
                     ) -> int:
        """Add the next keyframe at ``t_us`` (int us, later than the last) with its relative
        poses from earlier keyframes; returns its index."""
        k = len(self._times)
        if int(t_us) != t_us:
            raise TrajectoryError(None, f"keyframe time must be integer microseconds, got "
                                  f"{t_us!r}", position=f"keyframe {k}")
        if self._times and t_us <= self._times[-1]:
            raise TrajectoryError(None, f"keyframe time {t_us} us is not later than the previous "
                                  f"keyframe's {self._times[-1]} us", position=f"keyframe {k}")
        ms = list(measurements_to_previous)
        if k == 0 and ms:
            raise TrajectoryError(None, "keyframe 0 cannot have measurements to previous "
                                  "keyframes", position="keyframe 0")
        for n, m in enumerate(ms):
            where = f"keyframe {k}, measurement {n}"
            if isinstance(m, RelativePoseMeasurement) and m.j != k:
                raise TrajectoryError(None, f"measurement ends at keyframe {m.j}, expected the "
                                      f"new keyframe {k}", position=where)
            check_measurement(m, k + 1, where)
        new_factors, new_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            new_factors.add(gtsam.PriorFactorPose3(X(0), pose3(self._T0),
                                                   _prior_noise(self.options)))
            new_values.insert(X(0), pose3(self._T0))
        else:
            if not ms:
                raise TrajectoryError(None, "a keyframe after the first needs at least one "
                                      "measurement from an earlier keyframe",
                                      position=f"keyframe {k}")
            placed = np.full((k + 1, 4, 4), np.nan)
            for i in {m.i for m in ms}:
                placed[i] = self._last.atPose3(X(i)).matrix()
            guess = _consensus_guess(placed, sorted(ms, key=lambda m: -m.i))
            new_values.insert(X(k), pose3(guess))
            for m in ms:
                new_factors.add(_between(m, self._robust, self._robust_k))
        self._isam.update(new_factors, new_values)
        self._updates += 1
        for n in range(new_factors.size()):
            self._graph.add(new_factors.at(n))
        self._times.append(int(t_us))
        self._last = self._isam.calculateEstimate()
        return k

    def estimate(self, *, covariances: bool = False) -> FusionResult:
        """Current poses: iSAM2 is updated without new factors until the estimate moves less
        than ``options.isam2_convergence`` (at most ``options.isam2_max_extra_updates`` times)."""
        n = len(self._times)
        if n == 0:
            raise TrajectoryError(None, "no keyframe has been added", position="keyframe 0")
        values = self._isam.calculateEstimate()
        for _ in range(self.options.isam2_max_extra_updates):
            self._isam.update()
            self._updates += 1
            new = self._isam.calculateEstimate()
            step = max(np.abs(values.atPose3(X(k)).localCoordinates(new.atPose3(X(k)))).max()
                       for k in range(n))
            values = new
            if step < self.options.isam2_convergence:
                break
        self._last = values
        cov = None
        if covariances:
            cov = np.stack([self._isam.marginalCovariance(X(k)) for k in range(n)])
        err = float(self._graph.error(values))
        return FusionResult(np.asarray(self._times, dtype=np.int64), _matrices(values, n), cov,
                            self._updates, float("nan"), err, "isam2")
