"""Ego-motion of the camera from per-event normal flow over a short window.

Each event with normal flow gives one equation of the motion field (eq. MF-3 of
:mod:`pcaflow.vo.motion_field`): ``n . (rho A(x) v + B(x) omega) = m``. Over a window of events
(tens of ms or N events) :func:`estimate_window` solves it for the camera twist with one of
three solvers (:mod:`pcaflow.vo.egomotion_solvers`):

``"rotation"``  3 unknowns (omega), linear least squares; translation assumed zero.
``"planar"``    the scene is one plane: the 8-parameter quadratic flow, linear, decomposed into
                ``(omega, v/d, normal)``; two physical candidates. :class:`PlanarTracker` picks
                one over time by continuity of the plane normal and keeps the distance ``d``.
``"general"``   unknown depth: one inverse depth per image cell (default 0.05 x 0.05 normalized
                units, about 10 x 10 px at f = 200 px), eliminated in closed form together with
                omega for each translation direction ``t``; ``t`` searched over the sphere.
                Monocular: ``v`` is a unit direction; :class:`DepthScaleTracker` carries one
                scale across windows through a propagated inverse-depth map.

All are robust (IRLS with Cauchy or Huber weights, LMedS start for the linear ones), flag
degenerate windows with a :class:`EgoReason` instead of returning garbage, and give the
covariance of the estimate. :func:`relative_pose` integrates the twist over the window (constant
twist, SE(3) exponential) into ``T_k_k+1`` with its covariance.
"""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np

from pcaflow.errors import ConfigError
from pcaflow.vo import egomotion_solvers as S
from pcaflow.vo.egomotion_solvers import EgoReason, PlaneCandidate
from pcaflow.vo.motion_field import normal_flow_from_vectors, normal_flow_rows, se3_exp

__all__ = ["EgoMotionOptions", "EgoMotionEstimate", "EgoReason", "PlaneCandidate",
           "CellDepths", "MotionPrior", "estimate_window", "relative_pose", "grid_cell_keys",
           "PlanarTracker", "DepthScaleTracker", "SOLVERS"]

SOLVERS = ("rotation", "planar", "general")
#: ``EgoMotionEstimate.v_units``: what the linear velocity ``v`` is measured in.
V_NONE, V_PER_DISTANCE, V_DIRECTION, V_SCALED = "none", "per_plane_distance", "direction", "scaled"


def _require(ok: bool, name: str, value, expected: str) -> None:
    if not ok:
        raise ConfigError(f"option egomotion.{name}={value!r} is invalid: expected {expected}")


@dataclasses.dataclass(frozen=True)
class EgoMotionOptions:
    """Options of :func:`estimate_window`. Flow units are 1/s (normalized coordinates per s).

    ``solver``: ``"rotation"``, ``"planar"`` or ``"general"``.
    ``min_events``: fewer usable events (finite, non-zero flow) than this give
    ``TOO_FEW_EVENTS``; at least 3x the unknowns are always required.
    ``robust_loss``: ``"cauchy"``, ``"huber"`` or ``"none"``; ``robust_k``: its tuning constant in
    units of the robust residual scale (``None``: 2.385 / 1.345, 95 % Gaussian efficiency).
    ``robust_init``: ``"lmeds"`` (least median of squares over ``lmeds_iterations`` random
    minimal sets, seeded by ``seed``) or ``"none"`` (least squares) for the linear solvers.
    ``irls_max_iterations`` / ``irls_tolerance``: linear IRLS stops when the parameter step is
    below ``tolerance * |theta|``; ``general_irls_rounds``: rounds of the general solver, each a
    full direction search. ``inlier_sigma``: an event is an inlier if ``|r| <= inlier_sigma * s``.
    ``min_inlier_fraction``: fewer inliers give ``TOO_FEW_INLIERS``.
    ``min_direction_spread``: smallest / largest eigenvalue of ``sum n n^T`` below this gives
    ``PARALLEL_DIRECTIONS`` (0.02 ~ directions spread evenly within +-14 deg; 0.05 ~ +-22).
    The gate only guards the aperture problem's limit, where the fit's covariance no longer
    describes it; nearer-parallel windows are still well posed as the motion field varies over
    the image, and their covariance says how weakly each axis is seen. Measured with 0.05 /
    0.02 / 0 the real IMU_translBoxes (vertical box edges, 60 ms windows) had 11 / 29 / 29 of
    its 33 windows estimated from their own events (the others merged with their neighbours),
    and over the 16 simulated
    sequences (6-DoF ideal and DAVIS240C preset, translation, rotation) the mean visual ATE and
    rotation changed within their seed-to-seed spread (6-DoF ideal 0.58 -> 0.56 %, 0.64 ->
    0.65 deg; DAVIS240C preset 0.92 -> 0.90 %, 0.96 -> 0.96 deg). ``max_condition``: condition of
    the column-equilibrated normal matrix above this gives ``ILL_CONDITIONED``.
    ``translation_f_quantile``: the translation must pass an F-test against the rotation-only
    model at this quantile, otherwise ``TRANSLATION_UNOBSERVABLE``. The default is strict
    (1 - 1e-6) because the general solver's null F is wider than Fisher's (its direction search
    picks the best of many ``t``): 40 zero-translation windows gave p-values down to 3.5e-5,
    while 0.1 m/s at 1-5 m (translational flow about the noise level) gave F = 2.1-2.3
    (p ~ 1e-22).
    ``min_translation_share``: and, when above 0, the translational normal flow of the fit
    must be at least this share of its rotational normal flow (RMS over the inliers),
    otherwise ``TRANSLATION_UNOBSERVABLE`` too. The F-test and this size test are the
    per-window model selection between the rotation-only model and the translating one (the
    VO counts a window the selection gives to the rotation model as measured, model
    ``rotation``). The F-test alone calls most pure rotations translating: the flow's errors
    are correlated (neighbouring estimates share their support), so the residuals hold fewer
    independent events than they count, and on pure rotations it passed 70 % (DAVIS240C
    preset, shapes) to 100 % (ideal pinhole) of the windows, F up to 160. The size test
    separates them: there the planar fit's translational flow is 6 % of the rotational
    (median; 90th percentile 11-12 %), against 26-31 % on the real ECD shapes_rotation windows
    (the mocap's 0.09 m/s at the fitted 0.56 m poster depth: 28 %) and 20-40 % at the 10th
    percentile of the 6-DoF simulations. It is off by default because the rotation-only model
    measures the rotation worse, even of a pure rotation: with 0.15 the pure rotations were
    solved as rotations (98 / 98 and 91 / 99 windows) but the ideal-pinhole rotation's
    per-window error rose from 1.9 % to 3.5 % and its trajectory's rotation error from 0.62 to
    1.22 deg (the planar fit's extra parameters absorb part of the flow's systematic errors),
    and over the six DAVIS240C-preset 6-DoF seeds the mean rotation error rose from 0.96 to
    1.32 deg (ATE 0.92 -> 1.14 %), the windows it moves to the rotation model losing their
    translation.
    ``min_positive_depth``: a plane candidate must put this share of the events in front.
    ``cell_size_n``: side of the general solver's depth cells (normalized units; 0.1 is about
    20 px at 200 px focal length). Each cell's free depth also absorbs part of the flow's
    errors and, with them, of the rotation (the bas-relief ambiguity), so finer cells cost
    accuracy: simulator's boxes scene (its box tops then with 4 mm shapes texels), 6-DoF,
    seeds 0-5, PCA flow, ``--vo-solver general``,
    visual ATE % / rotation deg: 0.05 -> 5.71 / 5.85, 0.1 -> 2.88 / 2.35, 0.15 -> 3.70 / 2.60,
    0.2 -> 3.69 / 2.13; DAVIS240C preset 0.05 -> 6.66 / 6.27, 0.1 -> 4.49 / 2.86.
    ``omega_rate``: the general solver also fits the angular velocity's rate of change over the
    window, ``omega(t) = omega + alpha (t - t_mid)`` (3 more unknowns; ``omega`` is the value at
    the window's middle). A twist that changes within the window leaves a structured residual
    that the free depths turn into rotation error: on the simulator's boxes scene (6-DoF,
    seed 0, windows 20-29, events placed at their flow's time) the exact motion field along the
    PCA estimates' normals gives omega errors of 9-75 % with a constant twist and 2-6 % with
    its rate; over seeds 0-5 with the simulator's exact normal flow the per-window omega error
    falls from 4.4 to 1.0 % and the visual ATE / rotation from 2.02 % / 3.38 deg to 1.77 % /
    1.25 deg, with the PCA flow (``--vo-solver general``) omega 14.5 -> 11.5 %, ATE 2.88 ->
    2.60 %, rotation 2.35 -> 2.61 deg (DAVIS240C preset: 13.8 -> 11.7 %, 4.49 -> 4.25 %,
    2.86 -> 3.77 deg; checkerboard plane seeds 0-2: 14.0 -> 9.5 %, 4.85 -> 3.94 %, 3.45 ->
    2.44 deg). Off by default: on the real ECD shapes_rotation window (a hand-held rotation,
    four 20 ms windows) the general solver's rotation error against the mocap rises from 13.9
    to 31.1 % with it; the simulator's sinusoidal 6-DoF motion accelerates much faster than
    that hand.
    ``min_events_per_cell``: events of sparser cells are not used. ``sphere_directions``: coarse
    search grid (600 ~ 8 deg spacing); ``refine_levels``: pattern-search levels (step / 3 each);
    """

    solver: str = "general"
    min_events: int = 100
    robust_loss: str = "cauchy"
    robust_k: float | None = None
    robust_init: str = "lmeds"
    lmeds_iterations: int = 200
    seed: int = 0
    irls_max_iterations: int = 30
    irls_tolerance: float = 1e-9
    general_irls_rounds: int = 8
    inlier_sigma: float = 3.0
    min_inlier_fraction: float = 0.5
    min_direction_spread: float = 0.02
    max_condition: float = 1e10
    translation_f_quantile: float = 0.999999
    min_translation_share: float = 0.0
    min_positive_depth: float = 0.9
    cell_size_n: float = 0.1
    omega_rate: bool = False
    min_events_per_cell: int = 5
    sphere_directions: int = 600
    refine_levels: int = 6
    direction_sigma_rad: float = 0.0

    def validate(self) -> "EgoMotionOptions":
        _require(self.solver in SOLVERS, "solver", self.solver, f"one of {SOLVERS}")
        _require(isinstance(self.omega_rate, bool), "omega_rate", self.omega_rate, "true or false")
        _require(self.robust_loss in S.LOSSES, "robust_loss", self.robust_loss,
                 f"one of {S.LOSSES}")
        _require(self.robust_k is None or (isinstance(self.robust_k, (int, float))
                                           and 0 < self.robust_k < math.inf),
                 "robust_k", self.robust_k, "None or a positive number")
        _require(self.robust_init in ("lmeds", "none"), "robust_init", self.robust_init,
                 "'lmeds' or 'none'")
        for name, lo in (("min_events", 1), ("lmeds_iterations", 1), ("irls_max_iterations", 0),
                         ("general_irls_rounds", 1), ("min_events_per_cell", 2),
                         ("sphere_directions", 20), ("refine_levels", 0)):
            v = getattr(self, name)
            _require(isinstance(v, int) and not isinstance(v, bool) and v >= lo, name, v,
                     f"an integer >= {lo}")
        _require(isinstance(self.seed, int), "seed", self.seed, "an integer")
        for name, lo, hi in (("irls_tolerance", 0.0, 1.0), ("inlier_sigma", 0.0, math.inf),
                             ("min_inlier_fraction", 0.0, 1.0),
                             ("min_direction_spread", -1e-300, 1.0),
                             ("translation_f_quantile", 0.0, 1.0),
                             ("min_translation_share", -1e-300, 1.0),
                             ("min_positive_depth", 0.5, 1.0), ("cell_size_n", 0.0, math.inf),
                             ("direction_sigma_rad", -1e-300, 1.0)):
            v = getattr(self, name)
            _require(isinstance(v, (int, float)) and lo < v <= hi, name, v, f"in ({lo:g}, {hi:g}]")
        _require(isinstance(self.max_condition, (int, float)) and self.max_condition > 1,
                 "max_condition", self.max_condition, "a number > 1")
        return self


@dataclasses.dataclass(frozen=True)
class MotionPrior:
    """What is known before a window: a translation direction (unit, camera frame) to search
    around, and/or a plane normal (camera frame) that orders the planar candidates, and/or an
    angular velocity ``omega_rad_s`` (camera frame, e.g. the gyro's mean rate over the window)
    with standard deviation ``omega_sigma_rad_s`` per axis, which the general solver adds to
    its cost as a quadratic prior (``solve_general``'s ``omega_prior``; the other solvers do not
    use it)."""

    translation_direction: np.ndarray | None = None
    plane_normal: np.ndarray | None = None
    omega_rad_s: np.ndarray | None = None
    omega_sigma_rad_s: float | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class CellDepths:
    """Per-cell depths of the general solver. ``key`` int64 (J,) cell ids; ``x``, ``y``: event
    centroids (normalized); ``n_events``; ``inverse_depth``: ``rho |v|`` (1/s) for
    ``v_units == "direction"``, or ``rho`` in 1/(scale unit) once scaled; ``active``: the cell's
    depth is free and positive (others are clamped to 0, i.e. at infinity)."""

    key: np.ndarray
    x: np.ndarray
    y: np.ndarray
    n_events: np.ndarray
    inverse_depth: np.ndarray
    active: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class EgoMotionEstimate:
    """The camera twist over one window, in the camera frame.

    ``omega_rad_s`` (3,) rad/s. ``v`` (3,): linear velocity in ``v_units``: ``"none"`` (rotation
    solver: zero by assumption), ``"per_plane_distance"`` (``v/d``, 1/s), ``"direction"`` (unit
    vector, scale unknown), ``"scaled"`` (units of a tracker's scale per second: m/s when its
    initial distance / speed was metric). ``covariance``: 3x3 of omega (rotation solver) or 6x6 of
    ``(omega, v)``. Values are NaN where not estimated: everything when the window failed, ``v``
    when the translation is unobservable (``omega`` then comes from the rotation-only model and
    ``omega_valid`` is True). ``valid``, ``reason``, ``detail``: usable or why not.
    ``t_start_us``, ``t_end_us``: window boundaries (first / last event time, the input's own
    time base). ``n_events``: events used; ``n_inliers``; ``inliers``: bool per input event.
    ``residual_std``: robust residual scale (1/s). ``condition``: of the equilibrated normal
    matrix. ``translation_F``: F statistic of the translation against rotation only.
    Planar: ``plane_candidates`` (best first), ``plane_normal`` (the chosen one), ``ambiguous``
    (two candidates left), ``plane_distance`` (trackers only). General: ``translation_direction``
    and ``cells``.
    """

    omega_rad_s: np.ndarray
    v: np.ndarray
    covariance: np.ndarray
    valid: bool
    reason: EgoReason
    detail: str
    solver: str
    v_units: str
    t_start_us: int
    t_end_us: int
    n_events: int
    n_inliers: int
    inliers: np.ndarray
    residual_std: float = math.nan
    condition: float = math.nan
    translation_F: float = math.nan
    translation_direction: np.ndarray | None = None
    plane_candidates: tuple = ()
    plane_normal: np.ndarray | None = None
    plane_distance: float | None = None
    ambiguous: bool = False
    cells: CellDepths | None = None

    @property
    def omega_valid(self) -> bool:
        return self.valid or self.reason == EgoReason.TRANSLATION_UNOBSERVABLE

    @property
    def omega_covariance(self) -> np.ndarray:
        return self.covariance[:3, :3]

    @property
    def dt_s(self) -> float:
        return (self.t_end_us - self.t_start_us) * 1e-6

    @property
    def t_mid_us(self) -> float:
        return (self.t_start_us + self.t_end_us) / 2.0


def grid_cell_keys(xn, yn, cell_size_n: float) -> np.ndarray:
    """int64 id of the ``cell_size_n`` square (normalized units) containing each point."""
    ix = np.floor(np.asarray(xn, float) / cell_size_n).astype(np.int64)
    iy = np.floor(np.asarray(yn, float) / cell_size_n).astype(np.int64)
    return (ix + (1 << 20)) * (1 << 21) + (iy + (1 << 20))


def _arrays(xn, yn, vx_n, vy_n, t_us, normal_speed):
    arrs = [np.asarray(a) for a in (xn, yn, vx_n, vy_n, t_us)]
    if normal_speed is not None:
        arrs.append(np.asarray(normal_speed))
    shapes = {a.shape for a in arrs}
    if len(shapes) != 1 or arrs[0].ndim != 1:
        raise ValueError(f"xn, yn, vx_n, vy_n, t_us (and normal_speed) must be 1-D of one "
                         f"length, got shapes {[a.shape for a in arrs]}")
    x, y, vx, vy = (a.astype(float) for a in arrs[:4])
    if normal_speed is None:
        nx, ny, m = normal_flow_from_vectors(vx, vy)
    else:
        norm = np.hypot(vx, vy)
        with np.errstate(divide="ignore", invalid="ignore"):
            nx, ny = vx / norm, vy / norm
        m = arrs[5].astype(float)
    t = arrs[4].astype(np.int64)
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(nx) & np.isfinite(ny) & np.isfinite(m)
    return x, y, nx, ny, m, t, ok


def _failed(opts, reason, detail, t, n_input, n_used, v_units) -> EgoMotionEstimate:
    d = 3 if opts.solver == "rotation" else 6
    nan3 = np.full(3, np.nan)
    return EgoMotionEstimate(nan3, nan3.copy(), np.full((d, d), np.nan), False, reason, detail,
                             opts.solver, v_units, *_bounds(t), n_used, 0,
                             np.zeros(n_input, bool))


def _bounds(t):
    return (int(t.min()), int(t.max())) if t.size else (0, 0)


def estimate_window(xn, yn, vx_n, vy_n, t_us, options: EgoMotionOptions | None = None, *,
                    normal_speed=None, prior: MotionPrior | None = None,
                    cell_id=None) -> EgoMotionEstimate:
    """Estimate the camera twist from the normal flow of one window of events.

    ``xn``, ``yn``: normalized image points (N,); ``vx_n``, ``vy_n``: normal-flow vectors, 1/s
    (the flow module's output: NaN rows are skipped), or, with ``normal_speed`` (N,) given,
    unit normal directions and the signed normal speed ``m = n . u`` (1/s); ``t_us`` (N,) int64.
    ``prior``: optional :class:`MotionPrior`. ``cell_id``: optional int (N,) depth-cell of each
    event for the general solver (e.g. ``(x_px // 8) * 1000 + y_px // 8``), default
    :func:`grid_cell_keys` with ``options.cell_size_n``. Inputs are not modified.
    """
    opts = (options or EgoMotionOptions()).validate()
    x, y, nx, ny, m, t, ok = _arrays(xn, yn, vx_n, vy_n, t_us, normal_speed)
    n_input = len(x)
    if cell_id is not None:
        cell_id = np.asarray(cell_id)
        if cell_id.shape != x.shape:
            raise ValueError(f"cell_id has shape {cell_id.shape}, expected {x.shape}")
    v_units = {"rotation": V_NONE, "planar": V_PER_DISTANCE, "general": V_DIRECTION}[opts.solver]
    p = {"rotation": 3, "planar": 8, "general": 5}[opts.solver]
    idx = np.flatnonzero(ok)
    cells = None
    if opts.solver == "general" and idx.size:
        keys = (grid_cell_keys(x[idx], y[idx], opts.cell_size_n) if cell_id is None
                else cell_id[idx].astype(np.int64))
        ukeys, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
        dense = counts[inv] >= opts.min_events_per_cell
        idx, keys = idx[dense], keys[dense]
        ukeys, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
        cells = (ukeys, inv, counts)
    need = max(opts.min_events, 3 * p)
    if idx.size < need:
        return _failed(opts, EgoReason.TOO_FEW_EVENTS, f"{idx.size} usable events < {need}"
                       + (f" (in cells of >= {opts.min_events_per_cell} events)"
                          if opts.solver == "general" else ""), t, n_input, idx.size, v_units)
    x, y, nx, ny, m = x[idx], y[idx], nx[idx], ny[idx], m[idx]
    spread = S.direction_spread(nx, ny)
    if not spread >= opts.min_direction_spread:
        return _failed(opts, EgoReason.PARALLEL_DIRECTIONS, f"flow directions nearly parallel: "
                       f"spread {spread:.3g} < {opts.min_direction_spread:.3g}", t, n_input,
                       idx.size, v_units)
    c, b = normal_flow_rows(x, y, nx, ny)
    common = dict(solver=opts.solver, v_units=v_units, t_start_us=_bounds(t)[0],
                  t_end_us=_bounds(t)[1], n_events=int(idx.size))

    def mask(inl):
        out = np.zeros(n_input, bool)
        out[idx[inl]] = True
        return out

    if opts.solver == "rotation":
        bt = normal_flow_rows(x, y, -ny, nx)[1] if opts.direction_sigma_rad > 0 else None
        fit = S.solve_rotation(b, m, opts, bt)
        return EgoMotionEstimate(fit.theta, np.zeros(3), fit.cov, fit.status.reason ==
                                 EgoReason.OK, fit.status.reason, fit.status.detail,
                                 n_inliers=int(fit.inliers.sum()), inliers=mask(fit.inliers),
                                 residual_std=fit.sigma, condition=fit.condition, **common)
    if opts.solver == "planar":
        return _planar_estimate(S.solve_planar(x, y, nx, ny, m, c, b, opts), prior, mask, common)
    ukeys, inv, counts = cells
    prior_t = None if prior is None else prior.translation_direction
    tau = None
    if opts.omega_rate:     # omega at the estimate's t_mid_us
        t0, t1 = _bounds(t)
        tau = (t[idx].astype(float) - 0.5 * (t0 + t1)) * 1e-6
    omega_prior = None
    if prior is not None and prior.omega_rad_s is not None:
        omega_prior = (np.asarray(prior.omega_rad_s, float), float(prior.omega_sigma_rad_s))
    fit = S.solve_general(c, b, m, inv, len(ukeys), opts, prior_t, tau, omega_prior)
    cx = np.bincount(inv, weights=x, minlength=len(ukeys)) / counts
    cy = np.bincount(inv, weights=y, minlength=len(ukeys)) / counts
    depths = CellDepths(ukeys, cx, cy, counts, fit.sigma_cells, fit.active)
    return _with_rotation_fallback(EgoMotionEstimate(
        fit.omega, fit.t.copy(), fit.cov, fit.status.reason == EgoReason.OK, fit.status.reason,
        fit.status.detail, n_inliers=int(fit.inliers.sum()), inliers=mask(fit.inliers),
        residual_std=fit.sigma, condition=fit.condition, translation_F=fit.F,
        translation_direction=fit.t.copy(), cells=depths, **common), fit.rotation, mask)


def _with_rotation_fallback(est: EgoMotionEstimate, rotation, mask) -> EgoMotionEstimate:
    """Translation not observable: omega and its covariance from the rotation-only fit; no
    translation direction, depths or plane (they would be fitted noise)."""
    if est.reason != EgoReason.TRANSLATION_UNOBSERVABLE or rotation is None:
        return est
    cov = np.full((6, 6), np.nan)
    cov[:3, :3] = rotation.cov[:3, :3]      # (with omega's rate: its block, marginalized)
    return dataclasses.replace(est, omega_rad_s=rotation.theta[:3], v=np.full(3, np.nan),
                               covariance=cov, translation_direction=None, cells=None,
                               plane_candidates=(), plane_normal=None, ambiguous=False,
                               n_inliers=int(rotation.inliers.sum()),
                               inliers=mask(rotation.inliers),
                               residual_std=rotation.sigma, condition=rotation.condition)


def _planar_estimate(fit, prior, mask, common) -> EgoMotionEstimate:
    lin = fit.linear
    cands = list(fit.solutions)
    if prior is not None and prior.plane_normal is not None and cands:
        pn = np.asarray(prior.plane_normal, float)
        cands.sort(key=lambda s: -float(s.normal @ pn) / np.linalg.norm(pn))
    valid = fit.status.reason == EgoReason.OK
    nan3 = np.full(3, np.nan)
    best = cands[0] if cands else None
    est = EgoMotionEstimate(
        best.omega_rad_s if best else nan3, best.v_over_d if best else nan3.copy(),
        best.covariance if best else np.full((6, 6), np.nan), valid, fit.status.reason,
        fit.status.detail, n_inliers=int(lin.inliers.sum()), inliers=mask(lin.inliers),
        residual_std=lin.sigma, condition=lin.condition, translation_F=fit.F,
        plane_candidates=tuple(cands), plane_normal=best.normal if best else None,
        ambiguous=len(cands) > 1, **common)
    return _with_rotation_fallback(est, fit.rotation, mask)


def relative_pose(estimate: EgoMotionEstimate, dt_s: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``T_k_k+1 = Exp(dt (omega, v))``: rotation (3, 3), translation (3,), covariance (6, 6).

    Constant twist over ``dt_s`` seconds (default: the window duration): the pose of the camera
    at the window end in the camera frame at its start, translation in ``estimate.v_units`` x s.
    The covariance is that of the right perturbation ``T = T_hat Exp(delta)``, ``delta``
    ordered (rotation, translation) as GTSAM's ``Pose3``: ``J Sigma_xi J^T`` with
    ``J = d Log(T_hat^-1 Exp(dt xi)) / d xi = dt J_r(dt xi)`` (``J_r`` the right Jacobian of
    SE(3), GTSAM's ``Pose3.ExpmapDerivative``; the tests check it against central differences).
    The rotation solver's
    translation is zero by assumption and gets zero covariance: inflate it if the camera may
    translate. Raises ValueError for an invalid estimate.
    """
    if not estimate.valid:
        raise ValueError(f"no relative pose from an invalid estimate ({estimate.reason.name}: "
                         f"{estimate.detail})")
    dt = estimate.dt_s if dt_s is None else float(dt_s)
    xi = np.concatenate([estimate.omega_rad_s, estimate.v])
    cov_xi = np.zeros((6, 6))
    k = estimate.covariance.shape[0]
    cov_xi[:k, :k] = estimate.covariance
    R, t = se3_exp(xi[:3], xi[3:], dt)
    J = dt * gtsam.Pose3.ExpmapDerivative(dt * xi)
    cov = J @ cov_xi @ J.T
    return R, t, (cov + cov.T) / 2.0


# -- trackers: one scale across windows ------------------------------------------------------
def _propagate_plane(normal, distance, omega, v, dt):
    """Plane ``N . X = d`` seen from the camera after moving with twist ``(omega, v)`` for dt:
    ``X_k = R X_k+1 + t`` gives ``N_k+1 = R^T N_k``, ``d_k+1 = d_k - N_k . t``."""
    R, t = se3_exp(omega, v, dt)
    return R.T @ normal, float(distance - normal @ t)


@dataclasses.dataclass
class _PlaneHypothesis:
    normal: np.ndarray
    distance: float
    rel_var_distance: float
    omega: np.ndarray
    v: np.ndarray
    t_us: float
    score: float = 0.0
    key: int = 0
    normal_cov: np.ndarray | None = None
    normal_var: float = 0.0


class PlanarTracker:
    """Planar ego-motion over a sequence of windows, with one scale: the plane distance.

    State: plane normal ``N`` and distance ``d`` (camera frame) at the middle of the last
    window, in the units of ``distance`` (the initial distance: 1 by default, so the run is
    off from truth by one global scale; give the metric value, e.g. a camera height, for m/s).
    Each :meth:`update` estimates the planar flow of a window (solver ``"planar"``), propagates
    the state to the window middle with the previous twist (constant velocity,
    :func:`_propagate_plane`), takes ``v = (v/d) d`` there and keeps the measured normal.

    Two-fold ambiguity: without ``normal``, the first window's two candidates start two
    hypotheses. Each later window, every hypothesis takes the candidate nearest its predicted
    normal and adds ``angle^2 / (var_normal + normal_noise_rad^2)`` to its score; once the
    scores differ by more than ``resolve_chi2`` the worse hypothesis is dropped (``resolved``).
    One window adds at most ``max_step_chi2`` (default 4): the per-window normals have outliers
    (6-DoF simulation, seed 2: single windows with chi2 jumps of 50-100 on the true branch), and
    without the bound one such window dropped the true hypothesis at the second window.
    The false candidate's normal is the translation direction, which does not turn with the
    camera as a static plane's normal does, so rotation (or a turning velocity) resolves it.
    The relative variance of ``d`` accumulates ``dt^2 N^T Cov(v/d) N`` per window.

    While two hypotheses live, :meth:`update` returns the better one's estimate and remembers
    both; once one is dropped, the survivor's estimates of those windows become *revisions*
    (:meth:`take_revisions`, keyed by update index, :attr:`n_updates` - 1 for the last call), so
    that an offline caller can replace what it took from the loser. A camera whose velocity
    turns with it gives both hypotheses the same normal prediction, and the choice is only
    settled when the false candidate disappears (measured on the 6-DoF simulation, seed 2:
    half a second later). A window with one physical candidate only (the other fails the
    positive-depth test) gives both hypotheses the same state: they are merged at once, the
    better score surviving (6-DoF seeds 3 and 5: before this, two identical hypotheses lived to
    the end, and the tracked normal and long baselines never started). A first window with one
    physical candidate (the other fails the positive-depth test) starts one hypothesis. Where
    that candidate's normal is uncertain by more than ``tentative_sigma_rad`` (10 deg; standard
    deviation per tangent axis), the test cannot have told the branches apart, and the next
    window, if it has both candidates, starts the other one as a rival at the same score (no
    given ``normal``). A slow simulated sequence (DAVIS240C preset, ``--speed-scale 0.2``, seed
    8) began on 220 events whose only candidate was the false one, its normal uncertain by 44
    deg, and the run stayed on it for 0.6 s at omega errors of 0.1-0.15 rad/s (visual ATE
    17.6 % after Sim(3), rotation 6.0 deg; with the rival 1.31 %, 1.14 deg anchored). Where the
    founding normal is well known (0.75 deg on the 6-DoF checkerboard, 3.1 deg on the DAVIS346
    preset), a rival costs more than it can find: while two hypotheses live the normal is not
    tracked and the long baselines wait, and on the checkerboard the false one lived 18
    windows (ATE 0.8 -> 3.2 %). A later window starts no rival: one that starts once the
    normal is tracked can cross it (held-out DAVIS240C-preset 6-DoF seed 9, founded correctly
    at 12 deg: a rival nine windows later took the run from 0.52 to 4.32 %). :meth:`finish`
    settles the hypotheses still open at the end of a run in favour of the better score.

    Tracked normal (``normal_gain`` > 0, once resolved): the window's own normal is noisy
    (6-DoF simulation: median 6.8 deg off the true one), so the tracker keeps
    ``N = normalize((1 - g) N_pred + g N_window)`` and refits the window's ``(omega, v/d)`` with
    that normal known (6 unknowns, robust as the other fits; the covariance adds the normal's,
    taken as the window normal's own, through ``d theta / d N``). The gain is that of a scalar
    Kalman filter on the normal's direction, ``g = P / (P + R)`` (``R``: the window normal's
    variance per tangent axis plus ``normal_noise_rad^2``; ``P``: the tracked normal's, the
    first window's ``R`` and then ``(1 - g) P``), but at least ``normal_gain``: a tracker
    started on a poor window (6-DoF seed 3: 21 deg off, claimed 7 deg) takes the next, better
    windows' normals at once instead of converging over 15 windows, and the floor lets the
    normal follow what the propagation with the estimated rotation gets wrong. With
    ``normal_gain`` 0 the window's 8-parameter candidate is used as it is.
    The plane, once known, also serves spans of several windows (:meth:`span_estimate`).
    """

    def __init__(self, options: EgoMotionOptions | None = None, *, distance: float = 1.0,
                 normal=None, resolve_chi2: float = 9.0, normal_noise_rad: float = 0.005,
                 max_step_chi2: float = 4.0, normal_gain: float = 0.0,
                 tentative_sigma_rad: float = math.radians(10.0)):
        self.options = dataclasses.replace(options or EgoMotionOptions(), solver="planar")
        self.options.validate()
        if not (isinstance(distance, (int, float)) and 0 < distance < math.inf):
            raise ConfigError(f"plane distance {distance!r} is invalid: expected a number > 0")
        if not (isinstance(max_step_chi2, (int, float)) and max_step_chi2 > 0):
            raise ConfigError(f"max_step_chi2 {max_step_chi2!r} is invalid: expected a number > 0")
        self._normal0 = (None if normal is None
                         else np.asarray(normal, float) / np.linalg.norm(normal))
        self._d0 = float(distance)
        self.resolve_chi2 = float(resolve_chi2)
        self.normal_noise_rad = float(normal_noise_rad)
        self.max_step_chi2 = float(max_step_chi2)
        if not (isinstance(normal_gain, (int, float)) and 0.0 <= normal_gain < 1.0):
            raise ConfigError(f"normal_gain {normal_gain!r} is invalid: expected a number in [0, 1)")
        self.normal_gain = float(normal_gain)
        if not (isinstance(tentative_sigma_rad, (int, float)) and tentative_sigma_rad > 0):
            raise ConfigError(f"tentative_sigma_rad {tentative_sigma_rad!r} is invalid: expected "
                              f"a number > 0")
        self.tentative_sigma_rad = float(tentative_sigma_rad)
        self._hyps: list[_PlaneHypothesis] = []
        #: the hypothesis was started by a window with one physical candidate and has not met
        #: a window with two since
        self._unchallenged = False
        #: while ambiguous: (update index, key of the hypothesis returned, key -> estimate)
        self._pending: list[tuple[int, int, dict[int, EgoMotionEstimate]]] = []
        self._revisions: dict[int, EgoMotionEstimate] = {}
        self.n_updates = 0      #: calls of :meth:`update` so far

    def take_revisions(self) -> dict[int, EgoMotionEstimate]:
        """Estimates of earlier updates (update index -> estimate) that the hypothesis chosen
        since replaces, where it differs from the one returned then; cleared by the call."""
        out, self._revisions = self._revisions, {}
        return out

    def finish(self) -> dict[int, EgoMotionEstimate]:
        """Settle open hypotheses in favour of the better score (dropping the other) and return
        :meth:`take_revisions`."""
        if len(self._hyps) > 1:
            self._settle(self._best())
        return self.take_revisions()

    def _settle(self, survivor: _PlaneHypothesis) -> None:
        for k, returned, ests in self._pending:
            if returned != survivor.key:
                self._revisions[k] = ests[survivor.key]
        self._pending.clear()
        self._hyps = [survivor]

    @property
    def resolved(self) -> bool:
        return len(self._hyps) == 1

    @property
    def normal(self) -> np.ndarray | None:
        return self._best().normal.copy() if self._hyps else None

    @property
    def distance(self) -> float | None:
        return self._best().distance if self._hyps else None

    def _best(self) -> _PlaneHypothesis:
        return min(self._hyps, key=lambda h: h.score)

    def update(self, xn, yn, vx_n, vy_n, t_us, *, normal_speed=None) -> EgoMotionEstimate:
        """Estimate one window (see :func:`estimate_window`) and update the plane state. The
        returned estimate has ``v`` in ``"scaled"`` units (distance units / s), ``plane_normal``
        and ``plane_distance`` at the window middle, ``ambiguous`` until resolved."""
        index = self.n_updates
        self.n_updates += 1
        prior = MotionPrior(plane_normal=self.normal) if self._hyps else None
        est = estimate_window(xn, yn, vx_n, vy_n, t_us, self.options,
                              normal_speed=normal_speed, prior=prior)
        t_mid = est.t_mid_us
        for h in self._hyps:
            dt = (t_mid - h.t_us) * 1e-6
            h.normal, h.distance = _propagate_plane(h.normal, h.distance, h.omega, h.v, dt)
            h.t_us = t_mid
        if not est.valid:
            if est.omega_valid:
                for h in self._hyps:        # translation insignificant: keep v, take omega
                    h.omega = est.omega_rad_s.copy()
            return est
        cands = est.plane_candidates
        created = not self._hyps        # this window starts the hypotheses: nothing to fuse yet
        if created:
            if self._normal0 is not None:
                cands = sorted(cands, key=lambda c: -float(c.normal @ self._normal0))[:1]
            self._hyps = [_PlaneHypothesis(c.normal.copy(), self._d0, 0.0, c.omega_rad_s,
                                           c.v_over_d * self._d0, t_mid, key=k)
                          for k, c in enumerate(cands)]
            chosen = {id(h): c for h, c in zip(self._hyps, cands)}
            # one physical candidate (and no given normal) whose normal is too uncertain for
            # the positive-depth test to have told the branches apart
            self._unchallenged = (len(cands) == 1 and self._normal0 is None
                                  and self._normal_var(cands[0]) > self.tentative_sigma_rad ** 2)
        else:
            chosen = {}
            for h in self._hyps:
                c = max(cands, key=lambda c: float(c.normal @ h.normal))
                ang = float(np.arccos(np.clip(c.normal @ h.normal, -1.0, 1.0)))
                var = np.trace(c.normal_covariance) / 2.0 + self.normal_noise_rad ** 2
                h.score += min(ang * ang / var, self.max_step_chi2)
                chosen[id(h)] = c
            if self._unchallenged and len(cands) == 2:
                # the first window with both branches physical: the one not taken becomes a
                # rival at the same score, carrying the plane distance (the scale) on
                h = self._hyps[0]
                other = cands[1] if chosen[id(h)] is cands[0] else cands[0]
                rival = _PlaneHypothesis(other.normal.copy(), h.distance, h.rel_var_distance,
                                         other.omega_rad_s, other.v_over_d * h.distance,
                                         t_mid, score=h.score, key=h.key + 1)
                self._hyps.append(rival)
                chosen[id(rival)] = other
            # only the window right after the founding one may start the rival
            self._unchallenged = False
        fused_var = {}
        if len(self._hyps) == 1 and self.normal_gain > 0.0 and not created:
            h = self._hyps[0]
            c = chosen[id(h)]
            var_w = self._normal_var(c)
            # the gain of a scalar Kalman filter on the normal's direction, at least normal_gain
            g = max(self.normal_gain, h.normal_var / (h.normal_var + var_w))
            k = self._known_normal_candidate(h.normal, c, xn, yn, vx_n, vy_n, t_us, normal_speed, g)
            if k is not c:
                chosen[id(h)] = k
                fused_var[id(h)] = (1.0 - g) * h.normal_var
        dt = est.dt_s
        for h in self._hyps:
            c = chosen[id(h)]
            h.normal_var = fused_var.get(id(h), self._normal_var(c))
            h.normal = c.normal.copy()
            h.omega = c.omega_rad_s.copy()
            h.v = c.v_over_d * h.distance
            h.rel_var_distance += dt * dt * float(c.normal @ c.covariance[3:, 3:] @ c.normal)
            h.normal_cov = c.normal_covariance
        ests = {h.key: self._estimate_of(h, chosen[id(h)], est) for h in self._hyps}
        best = self._best()
        if len(self._hyps) > 1:
            self._pending.append((index, best.key, ests))
            a, b = sorted(self._hyps, key=lambda h: h.score)
            # one candidate taken by both: from here on they are the same state
            merged = len({id(c) for c in chosen.values()}) < len(self._hyps)
            if merged or b.score - a.score > self.resolve_chi2:
                self._settle(a)
        out = ests[best.key]
        return dataclasses.replace(out, ambiguous=len(self._hyps) > 1)

    def _normal_var(self, c: PlaneCandidate) -> float:
        """Variance (rad^2, per tangent axis) of a window candidate's normal direction."""
        return float(np.trace(c.normal_covariance)) / 2.0 + self.normal_noise_rad ** 2

    def _known_normal_candidate(self, normal_pred, c: PlaneCandidate, xn, yn, vx_n, vy_n,
                                t_us, normal_speed, g: float) -> PlaneCandidate:
        """The window's twist with the plane normal known: the tracked normal ``normal_pred``
        (propagated to the window) moved towards the window's own ``c.normal`` by the gain
        ``g``, and ``(omega, v/d)`` refitted robustly with it, 6 unknowns instead of the 8 of
        the planar flow. ``c`` itself if that fit fails."""
        N = (1.0 - g) * normal_pred + g * c.normal
        N /= np.linalg.norm(N)
        out = self._fit_known_normal(N, np.concatenate([c.omega_rad_s, c.v_over_d]),
                                     c.normal_covariance,
                                     _arrays(xn, yn, vx_n, vy_n, t_us, normal_speed))
        return c if out is None else out[0]

    def span_estimate(self, xn, yn, vx_n, vy_n, t_us, *, normal_speed=None
                      ) -> EgoMotionEstimate | None:
        """The twist over any span of events (e.g. several windows: a long baseline) with the
        tracked plane known: ``N`` and ``d`` propagated from the last window to the span's
        middle with the last twist, ``(omega, v/d)`` fitted robustly from that twist (6
        unknowns, as a window's refit), ``v`` in the tracker's scale. Does not change the
        tracker. None while the plane is not known (ambiguous, ``normal_gain`` 0, no window
        yet) or when the fit fails.

        A span's own 8-parameter planar fit would give its own noisy normal, and a normal off
        by ``delta`` moves the fitted rotation rate by about ``|v/d| delta`` (the antisymmetric
        part of ``(v/d) N^T``): on the 6-DoF simulation such two-window fits were biased by
        0.022 rad/s, the tracked-normal ones by 0.003."""
        if not (len(self._hyps) == 1 and self.normal_gain > 0.0):
            return None
        arrays = _arrays(xn, yn, vx_n, vy_n, t_us, normal_speed)
        t, ok = arrays[5], arrays[6]
        if not ok.any():
            return None
        t0, t1 = _bounds(t[ok])
        h = self._hyps[0]
        N, d = _propagate_plane(h.normal, h.distance, h.omega, h.v, ((t0 + t1) / 2.0 - h.t_us) * 1e-6)
        if not d > 0:
            return None
        fit = self._fit_known_normal(N, np.concatenate([h.omega, h.v / d]), h.normal_cov, arrays)
        if fit is None:
            return None
        c, lin, _ = fit
        dt = (t1 - t0) * 1e-6
        rel_var = h.rel_var_distance + dt * dt * float(N @ c.covariance[3:, 3:] @ N)
        v = c.v_over_d * d
        T = np.eye(6)
        T[3:, 3:] *= d
        cov = T @ c.covariance @ T.T
        cov[3:, 3:] += rel_var * np.outer(v, v)
        inliers = np.zeros(len(ok), bool)
        inliers[np.flatnonzero(ok)[lin.inliers]] = True
        return EgoMotionEstimate(
            c.omega_rad_s.copy(), v, cov, True, EgoReason.OK, "plane known (span)", "planar",
            V_SCALED, t0, t1, int(ok.sum()), int(lin.inliers.sum()), inliers,
            residual_std=lin.sigma, condition=lin.condition, plane_candidates=(c,),
            plane_normal=c.normal.copy(), plane_distance=d)

    def _fit_known_normal(self, N, theta0, cov_n, arrays):
        """Robust fit of ``(omega, v/d)`` with the unit plane normal ``N`` known, from
        ``theta0``, on the events ``arrays`` (as :func:`_arrays` returns them); the covariance
        adds ``cov_n`` (the normal's, 3x3) through ``d theta / d N``. ``(PlaneCandidate,
        LinearFit, used events mask)`` or None."""
        x, y, nx, ny, m, _, ok = arrays
        if ok.sum() < max(self.options.min_events, 18):
            return None
        x, y, nx, ny, m = x[ok], y[ok], nx[ok], ny[ok], m[ok]
        rho = x * N[0] + y * N[1] + N[2]            # inverse depth times the distance
        cr, br = normal_flow_rows(x, y, nx, ny)
        J = np.concatenate([br, rho[:, None] * cr], axis=1)
        Jt = None
        if self.options.direction_sigma_rad > 0:
            ct, bt = normal_flow_rows(x, y, -ny, nx)
            Jt = np.concatenate([bt, rho[:, None] * ct], axis=1)
        fit = S.robust_linear(J, m, self.options, Jt, theta0=theta0)
        if fit.status.reason != EgoReason.OK:
            return None
        # the normal is not exact: first-order propagation of its covariance into the twist,
        # d theta / d N = -(J^T W J)^-1 J^T W D with rows D_i = (c_i . w) xbar_i
        xbar = np.stack([x, y, np.ones_like(x)], axis=1)
        D = (cr @ fit.theta[3:])[:, None] * xbar
        WJ = fit.weights[:, None] * J
        G = -np.linalg.solve(J.T @ WJ, WJ.T @ D)
        cov = fit.cov + G @ cov_n @ G.T
        return PlaneCandidate(fit.theta[:3].copy(), fit.theta[3:].copy(), N, 0.5 * (cov + cov.T),
                              cov_n, float(np.mean(rho > 0))), fit, ok

    @staticmethod
    def _estimate_of(h: _PlaneHypothesis, c, est: EgoMotionEstimate) -> EgoMotionEstimate:
        """The window's estimate under hypothesis ``h`` (which took candidate ``c``)."""
        T = np.eye(6)
        T[3:, 3:] *= h.distance
        cov = T @ c.covariance @ T.T
        cov[3:, 3:] += h.rel_var_distance * np.outer(h.v, h.v)
        return dataclasses.replace(
            est, omega_rad_s=h.omega.copy(), v=h.v.copy(), covariance=cov, v_units=V_SCALED,
            plane_normal=h.normal.copy(), plane_distance=h.distance, ambiguous=True)


class DepthScaleTracker:
    """General-scene ego-motion over a sequence of windows with one scale (monocular).

    The general solver gives per window a unit translation direction ``t`` and per depth cell
    ``sigma_j = rho_j |v|`` (1/s). The tracker keeps an inverse-depth map: one 3-D point per
    inlier event of each of the last ``map_windows`` valid windows in a cell with positive
    depth, at the event's image position with its cell's ``rho_j = sigma_j / speed``, in the
    camera frame at the last window's middle (points at every event, not one per cell centroid:
    a new cell then averages the old map over its own area, whereas cell centroids, moved away
    from the focus of expansion, sample each new cell off-centre and bias the speed by ~1 % per
    window on slanted walls). The points of several windows make the scale a reference to all
    of them rather than a chain of one window to the next, whose few-event windows (under
    ~1,500 events) step the scale by up to 30-40 % (docs/algorithms.md, "Scale across
    windows"). For a new window it moves the map to the new window middle with the last twist
    (constant velocity), projects it into the new window's cells (grid of ``cell_size_n``),
    averaging the inverse depth of the points that fall in a cell, and takes the speed
    ``|v| = median_j(sigma_j / rho_pred_j)`` over cells present in both (at least
    ``min_common_cells``; otherwise the last speed is kept and ``detail`` says so). The first
    window has ``|v| = initial_speed`` (1 by default: the run is then off from truth by one
    global scale; a metric initial speed gives m/s). The speed variance is
    ``(1.2533 * 1.4826 MAD)^2 / n`` of the ratios (median of n samples);
    ``Cov(v) = speed^2 Cov(t) + var(speed) t t^T``.
    """

    def __init__(self, options: EgoMotionOptions | None = None, *, initial_speed: float = 1.0,
                 min_common_cells: int = 5, map_windows: int = 10):
        self.options = dataclasses.replace(options or EgoMotionOptions(), solver="general")
        self.options.validate()
        if not (isinstance(initial_speed, (int, float)) and 0 < initial_speed < math.inf):
            raise ConfigError(f"initial speed {initial_speed!r} is invalid: expected a number > 0")
        if not (isinstance(map_windows, int) and not isinstance(map_windows, bool)
                and map_windows >= 1):
            raise ConfigError(f"map_windows {map_windows!r} is invalid: expected an integer >= 1")
        self._speed = float(initial_speed)
        self.min_common_cells = int(min_common_cells)
        self.map_windows = map_windows
        # (X (P, 3) points in the camera frame at t_us, age (P,) in valid windows, t_us)
        self._map = None
        self._twist = None   # (omega, v) of the last window, scaled units
        self.speed = None    #: speed of the last valid window, scale units / s

    def _map_points(self, xn, yn, est: EgoMotionEstimate, rho: np.ndarray) -> np.ndarray:
        """3-D points (camera frame) of the window's inlier events in cells with a positive
        depth, each at its own image position with its cell's inverse depth."""
        x = np.asarray(xn, float)[est.inliers]
        y = np.asarray(yn, float)[est.inliers]
        keys = grid_cell_keys(x, y, self.options.cell_size_n)
        j = np.clip(np.searchsorted(est.cells.key, keys), 0, len(est.cells.key) - 1)
        ok = (est.cells.key[j] == keys) & (rho[j] > 0)
        xbar = np.stack([x[ok], y[ok], np.ones(int(ok.sum()))], axis=1)
        return xbar / rho[j[ok]][:, None]

    def _moved_map(self, t_mid: float) -> tuple[np.ndarray, np.ndarray]:
        """The map's points moved to ``t_mid`` with the last twist, those in front of the
        camera, and their ages."""
        X, age, t_map = self._map
        omega, v = self._twist
        R, t = se3_exp(omega, v, (t_mid - t_map) * 1e-6)
        Xn = (X - t) @ R                       # R^T (X - t) row by row
        front = Xn[:, 2] > 1e-9
        return Xn[front], age[front]

    def _predicted_inverse_depth(self, Xn: np.ndarray):
        """Cell keys and the mean inverse depth of the points ``Xn`` in each."""
        keys = grid_cell_keys(Xn[:, 0] / Xn[:, 2], Xn[:, 1] / Xn[:, 2], self.options.cell_size_n)
        ukeys, inv = np.unique(keys, return_inverse=True)
        rho = np.bincount(inv, weights=1.0 / Xn[:, 2]) / np.bincount(inv)
        return ukeys, rho

    def update(self, xn, yn, vx_n, vy_n, t_us, *, normal_speed=None,
               omega_prior: MotionPrior | None = None) -> EgoMotionEstimate:
        """Estimate one window (see :func:`estimate_window`, solver ``"general"``) and return it
        with ``v`` and the cell inverse depths in the tracker's scale (``v_units == "scaled"``).
        ``omega_prior``: a :class:`MotionPrior` whose ``omega_rad_s`` and ``omega_sigma_rad_s``
        the window's solve takes (e.g. the gyro's), or None."""
        prior = None
        if self._twist is not None and np.linalg.norm(self._twist[1]) > 0:
            prior = MotionPrior(translation_direction=self._twist[1])
        if omega_prior is not None and omega_prior.omega_rad_s is not None:
            prior = dataclasses.replace(prior or MotionPrior(),
                                        omega_rad_s=omega_prior.omega_rad_s,
                                        omega_sigma_rad_s=omega_prior.omega_sigma_rad_s)
        est = estimate_window(xn, yn, vx_n, vy_n, t_us, self.options, normal_speed=normal_speed,
                              prior=prior)
        if not est.valid:
            return est
        cells, t_dir = est.cells, est.translation_direction
        speed, var_speed, detail = self._speed, 0.0, est.detail
        moved = None
        if self._map is not None:
            moved = self._moved_map(est.t_mid_us)
            pkeys, prho = self._predicted_inverse_depth(moved[0])
            common, i_new, i_pred = np.intersect1d(cells.key[cells.active], pkeys,
                                                   return_indices=True)
            sig = cells.inverse_depth[cells.active][i_new]
            ratio = sig / prho[i_pred]
            good = np.isfinite(ratio) & (ratio > 0)
            ratio = ratio[good]
            if ratio.size >= self.min_common_cells:
                speed = float(np.median(ratio))
                mad = 1.4826 * float(np.median(np.abs(ratio - speed)))
                var_speed = (1.2533 * mad) ** 2 / ratio.size
            else:
                detail = (f"{ratio.size} cells shared with the last window < "
                          f"{self.min_common_cells}: speed carried over")
        self._speed = speed
        self.speed = speed
        v = speed * t_dir
        rho = np.where(cells.active, cells.inverse_depth / speed, 0.0)
        X = self._map_points(xn, yn, est, rho)
        age = np.zeros(len(X), np.int64)
        if moved is not None:
            keep = moved[1] + 1 < self.map_windows
            X = np.concatenate([moved[0][keep], X])
            age = np.concatenate([moved[1][keep] + 1, age])
        self._map = (X, age, est.t_mid_us)
        self._twist = (est.omega_rad_s.copy(), v.copy())
        cov = est.covariance.copy()
        cov[3:, :] *= speed
        cov[:, 3:] *= speed
        cov[3:, 3:] += var_speed * np.outer(t_dir, t_dir)
        return dataclasses.replace(est, v=v, covariance=cov, v_units=V_SCALED, detail=detail,
                                   cells=dataclasses.replace(cells, inverse_depth=rho))
