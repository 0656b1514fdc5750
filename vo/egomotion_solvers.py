"""Ego-motion solvers on normal flow: rotation-only, planar scene, general scene.

Every solver works on the normal-flow equations of :mod:`pcaflow.vo.motion_field` (eq. MF-3),
one per event: ``rho_i c_i . v + b_i . omega = m_i`` (1/s). Shared machinery:

* Robust weights (IRLS) on the residual ``r_i`` scaled by the robust scale
  ``s = 1.4826 median|r|``: Cauchy ``w = 1 / (1 + (r / k s)^2)`` (``k = 2.385``) or Huber
  ``w = min(1, k s / |r|)`` (``k = 1.345``): 95 % efficiency on Gaussian noise.
* The linear solvers start IRLS from a least-median-of-squares (LMedS) fit on random minimal
  sets (3 events for rotation, 8 for the planar flow): no inlier threshold needed, breakdown 50 %.
* Covariance: the M-estimator sandwich ``H^-1 G H^-1`` (Huber 1981, §7.6) with
  ``H = J^T diag(psi'(r)) J`` and ``G = n/(n-p) J^T diag((w r)^2) J``. Note that
  ``s^2 (J^T W J)^-1`` with the IRLS weights underestimates the Cauchy estimator's variance by a
  factor 0.66 on Gaussian noise, so it is not used.
* Degeneracy: too few events, flow directions nearly parallel (aperture problem over the whole
  window: smallest / largest eigenvalue of ``sum n n^T``), equilibrated normal matrix
  ill-conditioned, too few inliers, translation not observed (the model selection against the
  rotation-only model: an F-test for significance and the translational flow's share for
  size, :class:`pcaflow.vo.egomotion.EgoMotionOptions`).

The options object is :class:`pcaflow.vo.egomotion.EgoMotionOptions` (read by attribute).
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np
from scipy import special

from pcaflow._jit import njit, njit_sum
from pcaflow.geometry import tangent_basis, vee
from pcaflow.vo.motion_field import normal_flow_rows, planar_flow_rows

#: Tuning constants (in units of the robust residual scale) for 95 % Gaussian efficiency.
DEFAULT_K = {"cauchy": 2.385, "huber": 1.345, "none": np.inf}
LOSSES = tuple(DEFAULT_K)


class EgoReason(enum.IntEnum):
    """Why a window has (or has no) valid ego-motion estimate."""

    OK = 0
    TOO_FEW_EVENTS = 1            #: fewer usable events than ``min_events`` (or than unknowns)
    PARALLEL_DIRECTIONS = 2       #: flow directions (nearly) all parallel: aperture problem
    ILL_CONDITIONED = 3           #: normal equations ill-conditioned (equilibrated condition)
    TOO_FEW_INLIERS = 4           #: robust fit left fewer than ``min_inlier_fraction`` inliers
    TRANSLATION_UNOBSERVABLE = 5  #: translation not significant: omega usable, v not
    NO_PLANE = 6                  #: no plane candidate with positive depth at most events
    NUMERICAL_FAILURE = 7         #: non-finite result


@dataclasses.dataclass(frozen=True, eq=False)
class Status:
    reason: EgoReason = EgoReason.OK
    detail: str = ""


# -- robust statistics -----------------------------------------------------------------------
def robust_weights(u: np.ndarray, loss: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """IRLS weight ``w(u) = psi(u)/u`` and ``max(psi'(u), 0)`` of scaled residuals ``u``."""
    if loss == "none":
        one = np.ones_like(u)
        return one, one
    a = np.abs(u) / k
    if loss == "cauchy":
        w = 1.0 / (1.0 + a * a)
        return w, np.maximum((1.0 - a * a) * w * w, 0.0)
    w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-300))
    return w, (a <= 1.0).astype(float)


def _median(a: np.ndarray) -> float:
    """``np.median`` of a 1-D float array (same value, NaN if any element is NaN), from one
    ``np.partition`` instead of the three ``np.median`` does; ``a`` may be reordered."""
    n = a.size
    if n == 0 or np.isnan(a.max()):
        return float(np.median(a))
    h = n // 2
    a.partition(h)
    if n % 2:
        return float(a[h])
    return float((a[:h].max() + a[h]) / 2.0)


def _column_medians(X: np.ndarray) -> np.ndarray:
    """``np.median(X, axis=0)`` of a 2-D float array (same values), by one partition per
    column of a contiguous transposed copy."""
    n = X.shape[0]
    if n == 0 or np.isnan(X.max()):
        return np.median(X, axis=0)
    h = n // 2
    Xt = np.array(X.T, order="C")      # a copy: X is not reordered
    Xt.partition(h, axis=1)
    if n % 2:
        return Xt[:, h].copy()
    return (Xt[:, :h].max(axis=1) + Xt[:, h]) / 2.0


def robust_scale(r: np.ndarray, floor: float) -> float:
    """``1.4826 median|r|`` (the residual standard deviation for Gaussian inliers), >= floor."""
    return max(1.4826 * _median(np.abs(np.ravel(r))), floor)


def direction_spread(nx: np.ndarray, ny: np.ndarray) -> float:
    """Smallest / largest eigenvalue of ``sum n n^T``: 1 for isotropic, 0 for parallel normals."""
    T = np.array([[nx @ nx, nx @ ny], [nx @ ny, ny @ ny]])
    ev = np.linalg.eigvalsh(T)
    return float(ev[0] / ev[1]) if ev[1] > 0 else 0.0


def _scaled(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``D H D`` with ``D = diag(H)^-1/2``, and ``D``."""
    D = 1.0 / np.sqrt(np.maximum(H.diagonal(), 1e-300))    # = clip(diag, 1e-300, None)
    return H * D[:, None] * D[None, :], D


def equilibrated(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``D H D`` with ``D = diag(H)^-1/2``, ``D``, and the 2-norm condition of ``D H D``."""
    Hs, D = _scaled(H)
    ev = np.linalg.eigvalsh(Hs)
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else np.inf
    return Hs, D, cond


def _solve_sym(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    Hs, D = _scaled(H)      # the condition (an eigen-decomposition) is not needed here
    return D * np.linalg.solve(Hs, D * g)


def sandwich(J: np.ndarray, r: np.ndarray, w: np.ndarray, dpsi: np.ndarray) -> np.ndarray:
    """M-estimator covariance ``H^-1 G H^-1`` of a linear(ized) least-squares fit."""
    return _sandwich(J, r, w, J.T @ (dpsi[:, None] * J))


def _sandwich(J: np.ndarray, r: np.ndarray, w: np.ndarray, H: np.ndarray) -> np.ndarray:
    """:func:`sandwich` with ``H = J^T diag(psi') J`` already computed."""
    n, p = J.shape
    G = J.T @ (((w * r) ** 2)[:, None] * J) * (n / max(n - p, 1))
    Hinv = np.linalg.inv(H)
    cov = Hinv @ G @ Hinv
    return (cov + cov.T) / 2.0


# -- robust linear least squares -------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class LinearFit:
    """Robust fit of ``J theta = m``: estimate, covariance, per-event residuals and weights."""

    theta: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    weights: np.ndarray
    dpsi: np.ndarray
    sigma: float
    inliers: np.ndarray
    condition: float
    status: Status
    scales: np.ndarray | None = None   #: relative residual scale q_i per event (1 = homoscedastic)


def _lmeds(J: np.ndarray, m: np.ndarray, iterations: int, rng, score_events: int = 500
           ) -> np.ndarray:
    """Least median of squares over random minimal sets, scored on at most ``score_events``
    random events (enough to locate the median to a few percent)."""
    n, p = J.shape
    idx = rng.integers(0, n, size=(iterations, p))
    srt = np.sort(idx, axis=1)
    idx = idx[np.all(srt[:, 1:] != srt[:, :-1], axis=1)]
    A, y = J[idx], m[idx]
    good = np.abs(np.linalg.det(A)) > 1e-12 * np.prod(np.linalg.norm(A, axis=2), axis=1)
    if not np.any(good):
        return np.linalg.lstsq(J, m, rcond=None)[0]
    thetas = np.linalg.solve(A[good], y[good][..., None])[..., 0]
    sub = rng.choice(n, score_events, replace=False) if n > score_events else np.arange(n)
    med = _column_medians((J[sub] @ thetas.T - m[sub, None]) ** 2)
    return thetas[int(np.argmin(med))]


def event_scales(Jt: np.ndarray | None, theta: np.ndarray, s0: float, sigma_dir: float
                 ) -> np.ndarray:
    """Relative residual scale ``sqrt(1 + (sigma_dir (t_i . u_i) / s0)^2)`` of each event.

    An event whose measured normal ``n'`` is off the true gradient direction ``n`` by a small
    angle ``delta`` measures ``n' . u = n . u + delta t . u`` (``t`` the unit tangent of the
    edge, ``t . u`` the tangential flow, 1/s): its residual has the extra standard deviation
    ``sigma_dir |t . u|``. On textures with long straight edges (checkerboards) the full flow
    is much larger than the normal flow and this term dominates. ``Jt @ theta``: the model's
    tangential flow per event (same rows as ``J`` with ``n`` replaced by ``t``)."""
    ut = Jt @ theta
    return np.sqrt(1.0 + (sigma_dir * ut / s0) ** 2)


_LOSS_CODE = {"none": 0, "cauchy": 1, "huber": 2}
_NO_ROWS = np.zeros((0, 0))


@njit
def _select_median(a):
    """``np.median(a)`` by quickselect (median-of-three pivots), reordering ``a`` in place;
    NaN if any element is NaN or ``a`` is empty. The test suite checks it against ``np.median``."""
    n = a.shape[0]
    if n == 0:
        return math.nan
    for i in range(n):
        if a[i] != a[i]:
            return math.nan
    h = n // 2
    lo, hi = 0, n - 1
    while lo < hi:
        x, y, z = a[lo], a[(lo + hi) // 2], a[hi]
        pivot = max(min(x, y), min(max(x, y), z))
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if h <= j:
            hi = j
        elif h >= i:
            lo = i
        else:
            break
    if n % 2:
        return a[h]
    lower = a[0]
    for i in range(1, h):
        lower = max(lower, a[i])
    return (lower + a[h]) / 2.0


@njit
def _abs_scale(r, q, scratch, floor):
    """``max(1.4826 median|r / q|, floor)`` (:func:`robust_scale` of ``r / q``)."""
    for i in range(r.shape[0]):
        scratch[i] = abs(r[i] / q[i])
    return max(1.4826 * _select_median(scratch), floor)


@njit
def _affine_rows(AT, theta, m, out):
    """``out = A theta - m`` from ``AT = A^T`` (p, n), row by row (contiguous, vectorized)."""
    for i in range(out.shape[0]):
        out[i] = -m[i]
    for a in range(AT.shape[0]):
        t = theta[a]
        row = AT[a]
        for i in range(out.shape[0]):
            out[i] += row[i] * t


@njit_sum
def _weighted_dot(w, x, y):
    """``sum_i w_i x_i y_i``, summed in any order (SIMD): the IRLS normal equations differ
    from a fixed-order sum by rounding only (the test suite's tolerance)."""
    s = 0.0
    for i in range(w.shape[0]):
        s += w[i] * x[i] * y[i]
    return s


@njit
def _robust_weights(r, q, s0, k, loss, w):
    """``w_i = w(r_i / (s0 q_i)) / q_i^2`` (:func:`robust_weights`' IRLS weight), one loop per
    loss so that each vectorizes."""
    c = 1.0 / (s0 * k)
    n = r.shape[0]
    if loss == 0:
        for i in range(n):
            w[i] = 1.0 / (q[i] * q[i])
    elif loss == 1:
        for i in range(n):
            u = r[i] / q[i] * c
            w[i] = 1.0 / ((1.0 + u * u) * (q[i] * q[i]))
    else:
        for i in range(n):
            u = abs(r[i] / q[i] * c)
            w[i] = (1.0 if u <= 1.0 else 1.0 / max(u, 1e-300)) / (q[i] * q[i])


@njit
def _irls_kernel(J, m, Jt, sigma_dir, theta, loss, k, floor, iterations, tol):
    """The IRLS loop of :func:`robust_linear`, compiled: from ``theta``, at most ``iterations``
    reweighted solves, until the step is ``<= tol (|theta| + floor)``. ``Jt`` with 0 rows:
    homoscedastic (``q = 1``); else the scales ``q_i`` of :func:`event_scales` with the residual
    scale from 3 fixed-point rounds, as in :func:`robust_linear`. ``loss``: 0 none, 1 Cauchy,
    2 Huber. Rows are kept transposed (one contiguous row per unknown) so that the residuals,
    weights and normal-equation sums vectorize. The test suite has the numpy reference."""
    n, p = J.shape
    hetero = Jt.shape[0] == n and sigma_dir > 0
    theta = theta.copy()
    JT = np.ascontiguousarray(J.T)
    JtT = np.ascontiguousarray(Jt.T) if hetero else JT
    zero = np.zeros(n)
    r, ut, w, scratch = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    q = np.ones(n)
    H = np.empty((p, p))
    g = np.empty(p)
    for _ in range(iterations):
        _affine_rows(JT, theta, m, r)
        q[:] = 1.0
        s0 = _abs_scale(r, q, scratch, floor)
        if hetero:
            _affine_rows(JtT, theta, zero, ut)
            for _round in range(4):     # 3 fixed-point rounds, then the final scales
                for i in range(n):
                    e = sigma_dir * ut[i] / s0
                    q[i] = np.sqrt(1.0 + e * e)
                if _round < 3:
                    s0 = _abs_scale(r, q, scratch, floor)
        _robust_weights(r, q, s0, k, loss, w)
        for a in range(p):
            for b in range(a, p):
                H[a, b] = _weighted_dot(w, JT[a], JT[b])
                H[b, a] = H[a, b]
            g[a] = _weighted_dot(w, JT[a], m)
        D = np.empty(p)
        for a in range(p):
            D[a] = 1.0 / np.sqrt(max(H[a, a], 1e-300))
        Hs = H * np.outer(D, D)
        new = D * np.linalg.solve(Hs, D * g)
        step = np.sqrt(np.sum((new - theta) ** 2))
        theta = new
        if step <= tol * (np.sqrt(np.sum(theta * theta)) + floor):
            break
    return theta


def robust_linear(J: np.ndarray, m: np.ndarray, opts, Jt: np.ndarray | None = None,
                  theta0: np.ndarray | None = None) -> LinearFit:
    """IRLS (from LMedS unless ``robust_init == "none"``, or from ``theta0`` when given, e.g.
    a robust estimate of a bigger model) for ``J theta = m``; see module doc.

    ``Jt``: rows of the tangential flow (see :func:`event_scales`); with it and
    ``opts.direction_sigma_rad > 0`` the residuals are heteroscedastic, event ``i`` having the
    scale ``s q_i`` with ``q_i`` from :func:`event_scales` at the current estimate; the fit
    minimises the robust loss of ``r_i / (s q_i)`` (weights ``w(r_i / s q_i) / q_i^2``) and the
    covariance is the sandwich of the scaled problem."""
    sigma_dir = float(getattr(opts, "direction_sigma_rad", 0.0)) if Jt is not None else 0.0
    if sigma_dir <= 0:
        Jt = None
    n, p = J.shape
    loss = opts.robust_loss
    k = opts.robust_k if opts.robust_k is not None else DEFAULT_K[loss]
    floor = 1e-12 * max(float(np.sqrt(np.mean(m * m))), 1e-300)
    _, _, cond0 = equilibrated(J.T @ J)
    if not cond0 <= opts.max_condition:
        return _failed_linear(n, p, cond0, EgoReason.ILL_CONDITIONED,
                              f"equilibrated normal matrix has condition {cond0:.3g} > "
                              f"max_condition={opts.max_condition:.3g}")
    if theta0 is not None:
        theta = np.array(theta0, dtype=float)
    elif loss != "none" and opts.robust_init == "lmeds":
        theta = _lmeds(J, m, opts.lmeds_iterations, np.random.default_rng(opts.seed))
    else:
        theta = _solve_sym(J.T @ J, J.T @ m)
    iterations = opts.irls_max_iterations if loss != "none" or Jt is not None else 0
    q = np.ones(n)

    def scales(theta):
        r = J @ theta - m
        if Jt is None:
            return r, robust_scale(r, floor), q
        s0 = robust_scale(r, floor)
        for _ in range(3):      # fixed point: s0 is the scale of the normalised residuals
            qi = event_scales(Jt, theta, s0, sigma_dir)
            s0 = robust_scale(r / qi, floor)
        return r, s0, event_scales(Jt, theta, s0, sigma_dir)

    if iterations > 0:
        theta = _irls_kernel(np.ascontiguousarray(J, dtype=float), np.ascontiguousarray(m, float),
                             _NO_ROWS if Jt is None else np.ascontiguousarray(Jt, dtype=float),
                             sigma_dir, theta, _LOSS_CODE[loss], float(k), floor, iterations,
                             float(opts.irls_tolerance))
    r, sigma, q = scales(theta)
    w, dpsi = robust_weights(r / (sigma * q), loss, k)
    inliers = np.abs(r) <= opts.inlier_sigma * sigma * q
    Jq, rq = (J, r) if Jt is None else (J / q[:, None], r / q)    # q = 1 without Jt
    H = Jq.T @ (dpsi[:, None] * Jq)
    _, _, cond = equilibrated(H)
    status = Status()
    if inliers.sum() < max(opts.min_inlier_fraction * n, p + 1):
        status = Status(EgoReason.TOO_FEW_INLIERS, f"{int(inliers.sum())} inliers of {n} events")
    elif not cond <= opts.max_condition:
        status = Status(EgoReason.ILL_CONDITIONED, f"weighted normal matrix has condition "
                                                   f"{cond:.3g} > {opts.max_condition:.3g}")
    try:
        cov = _sandwich(Jq, rq, w, H)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.nan)
    if status.reason == EgoReason.OK and not (np.all(np.isfinite(theta))
                                              and np.all(np.isfinite(cov))):
        status = Status(EgoReason.NUMERICAL_FAILURE, "non-finite estimate or covariance")
    if Jt is not None:
        w, dpsi = w / (q * q), dpsi / (q * q)
    return LinearFit(theta, cov, r, w, dpsi, sigma, inliers, cond, status, q)


def _failed_linear(n, p, cond, reason, detail) -> LinearFit:
    nan = np.full(p, np.nan)
    return LinearFit(nan, np.full((p, p), np.nan), np.full(n, np.nan), np.zeros(n),
                     np.zeros(n), np.nan, np.zeros(n, bool), cond, Status(reason, detail))


def f_test(cost_small: float, cost_big: float, extra: int, dof: int, quantile: float
           ) -> tuple[float, bool]:
    """F statistic of the ``extra`` parameters of the bigger model and whether it is significant."""
    if dof <= 0 or extra <= 0:
        return np.nan, False
    F = ((cost_small - cost_big) / extra) / max(cost_big / dof, 1e-300)
    return float(F), bool(F > special.fdtri(extra, dof, quantile))


def translation_f_test(b, m, inliers, residuals, extra: int, p: int, opts, bt=None,
                       scales=None) -> tuple[float, bool, "LinearFit"]:
    """F-test of a translating model against rotation only; also returns the rotation fit.

    The rotation-only model is fitted robustly (as :func:`solve_rotation`); both costs are
    unweighted sums of squares over the events that are inliers of both fits. Neither smooth
    robust weights nor the bigger model's inliers alone will do: weights taken from the bigger
    model's residuals favour it (Cauchy-weighted F ~1.5 under zero translation), and the few
    outliers a per-cell depth absorbs dominate a least-squares rotation cost (F ~ 10-25 under
    zero translation with 10 % outliers); on the common inliers F ~ 1.1.
    """
    rot = solve_rotation(b, m, opts, bt)
    common = inliers & rot.inliers
    if common.sum() <= p:
        return np.nan, rot.status.reason == EgoReason.OK, rot
    # heteroscedastic fits: compare the costs of the residuals in units of their own scale
    qb = np.ones(len(m)) if scales is None else scales
    qs = np.ones(len(m)) if rot.scales is None else rot.scales
    F, significant = f_test(float(np.sum((rot.residuals[common] / qs[common]) ** 2)),
                            float(np.sum((residuals[common] / qb[common]) ** 2)), extra,
                            int(common.sum()) - p, opts.translation_f_quantile)
    return F, significant, rot


def translation_share(rot_flow: np.ndarray, trans_flow: np.ndarray, inliers: np.ndarray) -> float:
    """Size of a fit's translational normal flow against its rotational one over the inliers:
    ``sqrt(sum trans^2 / sum rot^2)``; the effect size beside the F-test's significance."""
    num = float(np.sum(trans_flow[inliers] ** 2))
    den = float(np.sum(rot_flow[inliers] ** 2))
    return float(np.sqrt(num / den)) if den > 0 else (0.0 if num == 0 else np.inf)


# -- rotation only ---------------------------------------------------------------------------
def solve_rotation(b: np.ndarray, m: np.ndarray, opts, bt: np.ndarray | None = None
                   ) -> LinearFit:
    """Rotation-only model ``b_i . omega = m_i``: robust linear LS in omega (rad/s, 3 unknowns).
    ``bt``: rows ``B^T t`` of the tangential flow (heteroscedastic weights, see
    :func:`robust_linear`)."""
    return robust_linear(b, m, opts, bt)


# -- planar scene ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class PlaneCandidate:
    """One physical decomposition of the planar flow (eq. MF-4).

    ``omega_rad_s`` (3,); ``v_over_d`` (3,) linear velocity divided by the plane distance, 1/s;
    ``normal`` (3,) unit plane normal in the camera frame, oriented so that the inverse depth
    ``normal . xbar / d`` is positive; ``covariance`` 6x6 of ``(omega_rad_s, v_over_d)``;
    ``normal_covariance`` 3x3 (rank 2, tangent to the sphere); ``positive_fraction``: share of
    the window's events with positive inverse depth under this candidate.
    """

    omega_rad_s: np.ndarray
    v_over_d: np.ndarray
    normal: np.ndarray
    covariance: np.ndarray
    normal_covariance: np.ndarray
    positive_fraction: float


def decompose_planar(M: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All ``(omega, w, N)`` with ``-([omega]x + w N^T) = M + lambda I``, unit ``N``.

    Continuous-homography decomposition (Ma, Soatto, Kosecka, Sastry 2004, §5.3.4): ``lambda``
    is the middle eigenvalue of the symmetric part of ``H_L = -M``; ``S = H + H^T = w N^T + N w^T``
    has eigenvalues ``|w| (1 + a.N) >= 0 >= |w| (a.N - 1)`` with eigenvectors along ``a + N``
    and ``a - N`` (``a = w / |w|``). Four solutions: ``(w, N)``, ``(-w, -N)`` and the pair with
    ``a`` and ``N`` swapped; one of each sign pair is physical (positive depth). Returns the
    4 solutions (2 if ``a = +-N``, 1 with ``N = NaN`` if ``w = 0``).
    """
    HL = -np.asarray(M, float)
    sym = (HL + HL.T) / 2.0
    ev, U = np.linalg.eigh(sym)
    H = HL - ev[1] * np.eye(3)
    s1, s3 = 2.0 * (ev[2] - ev[1]), 2.0 * (ev[0] - ev[1])
    w_norm = (s1 - s3) / 2.0
    if not w_norm > 1e-14 * max(float(np.abs(HL).max()), 1e-300):
        return [(vee((H - H.T) / 2.0), np.zeros(3), np.full(3, np.nan))]
    c = float(np.clip((s1 + s3) / (s1 - s3), -1.0, 1.0))
    p, q = np.sqrt(2.0 + 2.0 * c) * U[:, 2], np.sqrt(2.0 - 2.0 * c) * U[:, 0]
    pairs = [((p + q) / 2.0, (p - q) / 2.0), ((p - q) / 2.0, (p + q) / 2.0)]   # (a, N)
    if min(c + 1.0, 1.0 - c) < 1e-12:
        pairs = pairs[:1]
    out = []
    for a, N in pairs:
        for sign in (1.0, -1.0):
            w, Nn = sign * w_norm * a, sign * N
            out.append((vee((H - np.outer(w, Nn) - (H - np.outer(w, Nn)).T) / 2.0), w, Nn))
    return out


def planar_jacobian(x, y, c, b, omega, w, N) -> np.ndarray:
    """Jacobian (n, 8) of the normal-flow residual in ``(omega, w, dN)``, ``dN`` in N's tangent.

    Residual ``r_i = (N . xbar_i) c_i . w + b_i . omega - m_i``.
    """
    xbar = np.stack([x, y, np.ones_like(x)], axis=1)
    E = tangent_basis(N)
    return np.concatenate([b, (xbar @ N)[:, None] * c, (c @ w)[:, None] * (xbar @ E)], axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class PlanarFit:
    linear: LinearFit             #: the robust 8-parameter fit (gauge ``M[2, 2] = 0``)
    solutions: tuple              #: physical PlaneCandidate solutions (up to 2)
    F: float                      #: F statistic of the translation against rotation only
    rotation: LinearFit | None    #: robust rotation-only fit when translation is not significant
    status: Status


def solve_planar(x, y, nx, ny, m, c, b, opts) -> PlanarFit:
    """Planar scene: robust 8-parameter fit (eq. MF-4), then decomposition into 2 candidates."""
    # tangential flow rows: the normal n = (nx, ny) replaced by the edge tangent (-ny, nx)
    hetero = float(getattr(opts, "direction_sigma_rad", 0.0)) > 0   # else the rows are unused
    lin = robust_linear(planar_flow_rows(x, y, nx, ny), m, opts,
                        planar_flow_rows(x, y, -ny, nx) if hetero else None)
    if lin.status.reason != EgoReason.OK:
        return PlanarFit(lin, (), np.nan, None, lin.status)
    th = lin.theta
    M = np.array([th[0:3], th[3:6], [th[6], th[7], 0.0]])
    wts = lin.weights
    # 5 extra parameters: the 8 of the planar flow against the 3 of omega
    F, significant, rot = translation_f_test(b, m, lin.inliers, lin.residuals, 5, 8, opts,
                                             normal_flow_rows(x, y, -ny, nx)[1] if hetero
                                             else None, lin.scales)
    xbar = np.stack([x, y, np.ones_like(x)], axis=1)
    sols = []
    for omega, w, N in decompose_planar(M):
        if not np.all(np.isfinite(N)):
            continue
        pos = float(np.mean(xbar @ N > 0))
        if pos < 0.5:
            continue
        try:
            cov8 = sandwich(planar_jacobian(x, y, c, b, omega, w, N), lin.residuals, wts,
                            lin.dpsi)
        except np.linalg.LinAlgError:
            cov8 = np.full((8, 8), np.nan)
        E = tangent_basis(N)
        sols.append(PlaneCandidate(omega, w, N, cov8[:6, :6], E @ cov8[6:, 6:] @ E.T, pos))
    sols.sort(key=lambda s: -s.positive_fraction)
    share = np.nan
    if significant and sols:
        best = sols[0]
        share = translation_share(b @ best.omega_rad_s, (xbar @ best.normal) * (c @ best.v_over_d),
                                  lin.inliers)
        significant = not share < opts.min_translation_share
    rot = None if significant else rot
    if rot is not None and rot.status.reason != EgoReason.OK:
        status = rot.status
    elif not significant:
        status = Status(EgoReason.TRANSLATION_UNOBSERVABLE,
                        f"planar translation not observed (F = {F:.3g}, translational flow "
                        f"{share:.0%} of the rotational): omega only")
    elif not sols or sols[0].positive_fraction < opts.min_positive_depth:
        best = sols[0].positive_fraction if sols else 0.0
        status = Status(EgoReason.NO_PLANE,
                        f"best plane candidate has positive depth at {best:.0%} of the events "
                        f"< {opts.min_positive_depth:.0%}")
    else:
        status = Status()
        sols = [s for s in sols if s.positive_fraction >= opts.min_positive_depth]
    return PlanarFit(lin, tuple(sols), F, rot, status)


# -- general scene: variable projection over the translation direction --------------------------
def fibonacci_sphere(k: int) -> np.ndarray:
    """``k`` nearly uniform unit vectors (k, 3) on the sphere (Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


class CellProblem:
    """Weighted sufficient statistics of the general-scene problem for fixed IRLS weights.

    Model (eq. MF-3 with one inverse depth per cell): ``r_i = sigma_j (c_i . t) + b_i . omega
    - m_i`` for event ``i`` in cell ``j``, ``t`` the unit translation direction and
    ``sigma_j = rho_j |v| >= 0`` (1/s). For fixed ``t`` the cost ``sum w r^2`` is quadratic in
    ``(omega, sigma)``; eliminating each ``sigma_j`` in closed form leaves 3x3 normal equations
    in omega (6x6 with its rate: ``b`` then has the 6 columns ``(b, tau b)``) built from
    per-cell sums (``sum w c c^T``, ``sum w c b^T``, ``sum w c m``), so one
    evaluation costs O(cells), not O(events), and many ``t`` are evaluated at once.
    Positivity: cells whose ``sigma_j`` comes out negative are clamped to 0 and omega re-solved
    (active set, a few rounds), which makes ``-t`` (all depths negative) as bad as no translation.
    ``prior``: ``(omega0 (3,), lam)`` adds ``lam |omega - omega0|^2`` to the cost (omega's
    first three components: not its rate).
    """

    def __init__(self, c, b, m, w, cell, n_cells, prior=None):
        self.n_cells = n_cells
        c, b = np.ascontiguousarray(c, float), np.ascontiguousarray(b, float)
        m, w = np.ascontiguousarray(m, float), np.ascontiguousarray(w, float)
        self.Ccc, self.Ccb, self.Ccm = _cell_sums(c, b, m, w, np.ascontiguousarray(cell, np.int64),
                                                  n_cells)
        self.Bbb = b.T @ (w[:, None] * b)
        self.Bbm = b.T @ (w * m)
        self.mm = float(w @ (m * m))
        if prior is not None:   # + lam |omega - omega0|^2 on the first three columns
            omega0, lam = prior
            self.Bbb[:3, :3] += lam * np.eye(3)
            self.Bbm[:3] += lam * omega0
            self.mm += lam * float(omega0 @ omega0)
        self.eps = 1e-10 * np.trace(self.Ccc, axis1=1, axis2=2) + 1e-300
        self.ridge = 1e-12 * np.trace(self.Bbb) * np.eye(b.shape[1])

    def evaluate(self, T: np.ndarray, rounds: int = 6):
        """Cost (K,), omega (K, q), sigma (K, J) and active cells (K, J) for directions T (K, 3);
        ``q`` the columns of ``b``: 3 (omega), or 6 (omega and its rate, ``solve_general``'s
        ``tau``). Compiled (:func:`_cell_evaluate`); the test suite has the numpy reference."""
        return _cell_evaluate(np.ascontiguousarray(T, float), self.Ccc, self.Ccb, self.Ccm,
                              self.Bbb, self.ridge, self.Bbm, self.mm, self.eps, int(rounds))


@njit
def _cell_sums(c, b, m, w, cell, n_cells):
    """Per-cell weighted sums of :class:`CellProblem`: ``sum w c c^T`` (J, 3, 3), ``sum w c b^T``
    (J, 3, q) and ``sum w m c`` (J, 3), in event order."""
    q = b.shape[1]
    Ccc = np.zeros((n_cells, 3, 3))
    Ccb = np.zeros((n_cells, 3, q))
    Ccm = np.zeros((n_cells, 3))
    for i in range(c.shape[0]):
        j = cell[i]
        wi = w[i]
        for a in range(3):
            wc = wi * c[i, a]
            for e in range(3):
                Ccc[j, a, e] += wc * c[i, e]
            for e in range(q):
                Ccb[j, a, e] += wc * b[i, e]
            Ccm[j, a] += wc * m[i]
    return Ccc, Ccb, Ccm


@njit
def _solve_small(A, b, x):
    """``x = A^-1 b`` for a small square ``A`` by Gaussian elimination with partial pivoting
    (``A`` and ``b`` are overwritten); a zero pivot gives non-finite ``x``, as a singular
    normal matrix should."""
    n = b.shape[0]
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(A[r, col]) > abs(A[piv, col]):
                piv = r
        if piv != col:
            for e in range(n):
                A[col, e], A[piv, e] = A[piv, e], A[col, e]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, n):
            f = A[r, col] / A[col, col]
            for e in range(col, n):
                A[r, e] -= f * A[col, e]
            b[r] -= f * b[col]
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for e in range(r + 1, n):
            acc -= A[r, e] * x[e]
        x[r] = acc / A[r, r]


@njit
def _cell_evaluate(T, Ccc, Ccb, Ccm, Bbb, ridge, Bbm, mm, eps, rounds):
    """:meth:`CellProblem.evaluate` for each direction of ``T`` (K, 3): for fixed ``t`` the
    per-cell quadratics ``saa = t^T Ccc t``, ``g = t^T Ccb``, ``s = t . Ccm``; cells with
    ``saa <= eps`` carry no depth; the omega normal equations with the free cells' ``sigma``
    eliminated, solved for the active set ``sigma > 0`` (at most ``rounds`` rounds, stopping
    when the set repeats); then the clamped ``sigma`` and the cost ``sum w r^2``."""
    K = T.shape[0]
    J = Ccc.shape[0]
    q = Ccb.shape[2]
    cost = np.empty(K)
    omega_out = np.empty((K, q))
    sigma_out = np.zeros((K, J))
    act_out = np.zeros((K, J), np.bool_)
    saa = np.empty(J)
    s = np.empty(J)
    g = np.empty((J, q))
    gw = np.empty(J)
    sig = np.empty(J)
    ok = np.empty(J, np.bool_)
    act = np.empty(J, np.bool_)
    new = np.empty(J, np.bool_)
    N = np.empty((q, q))
    rhs = np.empty(q)
    for k in range(K):
        t0, t1, t2 = T[k, 0], T[k, 1], T[k, 2]
        for j in range(J):
            a = 0.0
            for u in range(3):
                a += T[k, u] * (Ccc[j, u, 0] * t0 + Ccc[j, u, 1] * t1 + Ccc[j, u, 2] * t2)
            saa[j] = a
            s[j] = t0 * Ccm[j, 0] + t1 * Ccm[j, 1] + t2 * Ccm[j, 2]
            for e in range(q):
                g[j, e] = t0 * Ccb[j, 0, e] + t1 * Ccb[j, 1, e] + t2 * Ccb[j, 2, e]
            ok[j] = a > eps[j]
            act[j] = ok[j]
        omega = np.zeros(q)
        for _round in range(rounds):
            for u in range(q):
                rhs[u] = Bbm[u]
                for e in range(q):
                    N[u, e] = Bbb[u, e] + ridge[u, e]
            for j in range(J):
                if act[j]:
                    inv = 1.0 / saa[j]
                    for u in range(q):
                        gu = inv * g[j, u]
                        rhs[u] -= gu * s[j]
                        for e in range(q):
                            N[u, e] -= gu * g[j, e]
            _solve_small(N, rhs, omega)
            changed = False
            for j in range(J):
                a = 0.0
                for u in range(q):
                    a += g[j, u] * omega[u]
                gw[j] = a
                sig[j] = (s[j] - a) / saa[j] if ok[j] else 0.0
                new[j] = ok[j] and sig[j] > 0
                changed = changed or new[j] != act[j]
            if not changed:
                break
            act[:] = new
        c = mm
        for u in range(q):
            c -= 2.0 * omega[u] * Bbm[u]
            for e in range(q):
                c += omega[u] * Bbb[u, e] * omega[e]
        for j in range(J):
            sj = max(sig[j], 0.0) if act[j] else 0.0
            sigma_out[k, j] = sj
            act_out[k, j] = act[j]
            c += sj * sj * saa[j] + 2.0 * sj * (gw[j] - s[j])
        cost[k] = c
        for u in range(q):
            omega_out[k, u] = omega[u]
    return cost, omega_out, sigma_out, act_out


def _pattern():
    grid = np.arange(-2, 3, dtype=float)
    D = np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1).reshape(-1, 2)
    X = np.stack([np.ones(25), D[:, 0], D[:, 1], D[:, 0] ** 2, D[:, 0] * D[:, 1], D[:, 1] ** 2], 1)
    return D, np.linalg.pinv(X)


#: :func:`refine_direction`'s 5x5 tangent grid (25, 2) and the pseudo-inverse of its quadratic
#: design (6, 25).
_PATTERN, _PATTERN_PINV = _pattern()


def refine_direction(problem: CellProblem, t: np.ndarray, step: float, levels: int) -> np.ndarray:
    """Pattern search on the sphere: 5x5 tangent grid around ``t`` (:func:`tangent_basis`)
    plus the minimum of a quadratic fitted to it; the step (rad) shrinks by 3 per level unless
    the best point is on the border. Compiled (:func:`_refine_kernel`); the test suite has the
    numpy reference."""
    return _refine_kernel(problem.Ccc, problem.Ccb, problem.Ccm, problem.Bbb, problem.ridge,
                          problem.Bbm, problem.mm, problem.eps, np.asarray(t, float),
                          float(step), int(levels), _PATTERN, _PATTERN_PINV)


@njit
def _tangent_basis(n):
    """:func:`pcaflow.geometry.tangent_basis` (3, 2) of a unit 3-vector, compiled."""
    a = 0
    for k in (1, 2):
        if abs(n[k]) < abs(n[a]):
            a = k
    e = np.zeros(3)
    e[a] = 1.0
    t1 = np.cross(n, e)
    t1 = t1 / np.sqrt(np.sum(t1 * t1))
    E = np.empty((3, 2))
    E[:, 0] = t1
    E[:, 1] = np.cross(n, t1)
    return E


@njit
def _unit(v):
    return v / np.sqrt(np.sum(v * v))


@njit
def _refine_kernel(Ccc, Ccb, Ccm, Bbb, ridge, Bbm, mm, eps, t, step, levels, D, pinv):
    """:func:`refine_direction`'s loop."""
    P = np.empty((D.shape[0], 3))
    one = np.empty((1, 3))
    for _ in range(levels):
        E = _tangent_basis(t)
        for i in range(D.shape[0]):
            P[i] = _unit(t + step * (E[:, 0] * D[i, 0] + E[:, 1] * D[i, 1]))
        cost = _cell_evaluate(P, Ccc, Ccb, Ccm, Bbb, ridge, Bbm, mm, eps, 6)[0]
        a = pinv @ cost
        i_min = int(np.argmin(cost))
        best0, best1, best_cost = D[i_min, 0], D[i_min, 1], cost[i_min]
        h00, h01, h11 = 2.0 * a[3], a[4], 2.0 * a[5]
        det = h00 * h11 - h01 * h01
        if h00 + h11 > 0 and det > 0:      # both eigenvalues of the 2x2 Hessian positive
            d0 = -(h11 * a[1] - h01 * a[2]) / det
            d1 = -(h00 * a[2] - h01 * a[1]) / det
            if abs(d0) <= 2.0 and abs(d1) <= 2.0:
                one[0] = _unit(t + step * (E[:, 0] * d0 + E[:, 1] * d1))
                c = _cell_evaluate(one, Ccc, Ccb, Ccm, Bbb, ridge, Bbm, mm, eps, 6)[0][0]
                if c < best_cost:
                    best0, best1 = d0, d1
        t = _unit(t + step * (E[:, 0] * best0 + E[:, 1] * best1))
        if max(abs(best0), abs(best1)) < 1.5:
            step /= 3.0
    return t


def search_direction(problem: CellProblem, directions: np.ndarray, spacing: float, starts: int,
                     levels: int) -> np.ndarray:
    """Coarse search over ``directions`` (K, 3), then refinement of the ``starts`` best
    separated minima (more than 2.5 grid spacings apart); returns the best unit direction."""
    cost = problem.evaluate(directions, rounds=2)[0]
    chosen = []
    for i in np.argsort(cost):
        if all(directions[i] @ directions[j] < np.cos(2.5 * spacing) for j in chosen):
            chosen.append(i)
        if len(chosen) == starts:
            break
    refined = [refine_direction(problem, directions[i], spacing / 2.0, levels) for i in chosen]
    costs = problem.evaluate(np.array(refined))[0]
    return refined[int(np.argmin(costs))]


@dataclasses.dataclass(frozen=True, eq=False)
class GeneralFit:
    """General-scene estimate: ``omega`` (rad/s), unit ``t``, per-cell ``sigma = rho |v|`` (1/s).

    ``cov``: 6x6 of ``(omega, t)`` (the ``t`` block has rank 2, tangent to the sphere);
    ``active``: cells with a free, positive ``sigma`` (the others are clamped to 0);
    ``residuals``, ``weights``: per used event; ``F``: F statistic of the translation against
    the rotation-only model; ``rotation``: the robust rotation-only fit when not significant.
    """

    omega: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    sigma_cells: np.ndarray
    active: np.ndarray
    residuals: np.ndarray
    weights: np.ndarray
    sigma: float
    inliers: np.ndarray
    condition: float
    F: float
    rotation: LinearFit | None
    status: Status


def _event_residuals(c, b, m, cell, t, omega, sigma_cells):
    a = c @ t
    return sigma_cells[cell] * a + b @ omega - m, a


def general_covariance(c, b, cell, n_cells, t, sigma_cells, active, r, w, dpsi):
    """Sandwich covariance (q+2 square) of ``(omega, dt)`` (``omega`` the q rotational unknowns
    of ``b``'s columns) with the cell depths marginalized (Schur
    complement), from per-cell blocks; ``dt`` in the tangent basis of ``t``. Also returns the
    equilibrated condition of the Schur complement."""
    E = tangent_basis(t)
    a = c @ t
    act_ev = active[cell]
    jt = np.concatenate([b, np.where(act_ev, sigma_cells[cell], 0.0)[:, None] * (c @ E)], axis=1)
    ja = np.where(act_ev, a, 0.0)
    P = b.shape[1] + 2
    n, p = len(r), P + int(active.sum())
    q = (w * r) ** 2 * (n / max(n - p, 1))

    def blocks(h):
        Htt = jt.T @ (h[:, None] * jt)
        Hts = np.stack([np.bincount(cell, weights=h * ja * jt[:, k], minlength=n_cells)
                        for k in range(P)], axis=0)
        Hss = np.bincount(cell, weights=h * ja * ja, minlength=n_cells)
        return Htt, Hts[:, active], Hss[active]

    Htt, Hts, Hss = blocks(dpsi)
    Gtt, Gts, Gss = blocks(q)
    Dinv = 1.0 / np.maximum(Hss, 1e-300)
    S = Htt - (Hts * Dinv) @ Hts.T
    _, _, cond = equilibrated(S)
    Kt = np.linalg.inv(S)
    Ks = -Kt @ (Hts * Dinv)
    cov = (Kt @ Gtt @ Kt.T + Kt @ Gts @ Ks.T + Ks @ Gts.T @ Kt.T + (Ks * Gss) @ Ks.T)
    return (cov + cov.T) / 2.0, E, cond


def solve_general(c, b, m, cell, n_cells, opts, prior_t=None, tau=None,
                  omega_prior=None) -> GeneralFit:
    """General scene, unknown depth: IRLS around a variable-projection search over the sphere.

    Each IRLS round: per-cell statistics with the current weights, coarse search over
    ``opts.sphere_directions`` Fibonacci directions plus ``prior_t`` if given (a candidate, not
    a bound: a search kept within 30 deg of the last window's direction stayed 90-160 deg off
    for 30 windows of the simulator's boxes scene, seed 5, after a first window of 518 events
    started it wrong, even with the simulator's exact normal flow), pattern-search refinement of
    the 3 best separated minima, then new robust weights from the residuals.

    ``tau`` (n,): the events' times from the window's middle (s); given, the rotational rows
    ``b`` gain ``tau b`` for the angular velocity's rate (``omega + alpha tau``), which the
    covariance marginalizes; ``GeneralFit.omega`` is the value at the middle.

    ``omega_prior``: ``(omega0 (3,) rad/s, sigma rad/s)``, e.g. the gyro's mean rate over the
    window: the cost gains ``(s / sigma)^2 |omega - omega0|^2`` with ``s`` the robust residual
    scale (of the last round; first of ``m - b omega0``), i.e. the prior weighs as a
    measurement of omega with standard deviation ``sigma`` against events of residual scale
    ``s``. It breaks the general model's near-ambiguity between a lateral translation and a
    rotation (docs/algorithms.md). ``cov`` and the F-test stay those of the events alone (a
    visual-inertial fusion then does not count the gyro twice through the covariance).
    """
    n = len(m)
    if tau is not None:
        b = np.concatenate([b, tau[:, None] * b], axis=1)
    loss = opts.robust_loss
    k = opts.robust_k if opts.robust_k is not None else DEFAULT_K[loss]
    floor = 1e-12 * max(float(np.sqrt(np.mean(m * m))), 1e-300)
    dirs = fibonacci_sphere(opts.sphere_directions)
    spacing = float(np.sqrt(4.0 * np.pi / opts.sphere_directions))
    if prior_t is not None:
        prior_t = np.asarray(prior_t, float) / np.linalg.norm(prior_t)
        dirs = np.concatenate([prior_t[None], dirs])
    w = np.ones(n)
    t = None
    rounds = opts.general_irls_rounds if loss != "none" else 1
    prior = None
    if omega_prior is not None:
        omega0, prior_sigma = np.asarray(omega_prior[0], float), float(omega_prior[1])
        if not (omega0.shape == (3,) and np.all(np.isfinite(omega0)) and prior_sigma > 0):
            raise ValueError(f"omega_prior must be ((3,) finite rad/s, sigma > 0), got "
                             f"{omega_prior!r}")
        scale = robust_scale(m - b[:, :3] @ omega0, floor)
    for it in range(rounds):
        if omega_prior is not None:
            prior = (omega0, (scale / prior_sigma) ** 2)
        problem = CellProblem(c, b, m, w, cell, n_cells, prior)
        if t is None or it < 2:
            t_new = search_direction(problem, dirs, spacing, 3, opts.refine_levels)
        else:   # the weights have settled: refine locally
            t_new = refine_direction(problem, t, spacing / 4.0, opts.refine_levels)
        _, omega, sig, act = problem.evaluate(t_new[None])
        r, _ = _event_residuals(c, b, m, cell, t_new, omega[0], sig[0])
        scale = robust_scale(r, floor)
        if loss != "none":
            w, _ = robust_weights(r / scale, loss, k)
        done = t is not None and float(np.linalg.norm(t_new - t)) < 1e-7
        t = t_new
        if done:
            break
    if omega_prior is not None:
        prior = (omega0, (scale / prior_sigma) ** 2)
    problem = CellProblem(c, b, m, w, cell, n_cells, prior)
    cost, omega, sig, act = problem.evaluate(t[None])
    omega, sig, act = omega[0], sig[0], act[0]
    r, _ = _event_residuals(c, b, m, cell, t, omega, sig)
    scale = robust_scale(r, floor)
    w, dpsi = robust_weights(r / scale, loss, k)
    inliers = np.abs(r) <= opts.inlier_sigma * scale
    n_act = int(act.sum())
    # against rotation only with the same omega(t): the test is of the translation alone
    F, significant, rot = translation_f_test(b, m, inliers, r, n_act + 2, n_act + 2 + b.shape[1],
                                             opts)
    share = np.nan
    if significant:
        share = translation_share(b @ omega, sig[cell] * (c @ t), inliers)
        significant = not share < opts.min_translation_share
    try:
        covq, E, cond = general_covariance(c, b, cell, n_cells, t, sig, act, r, w, dpsi)
        sel = [0, 1, 2, covq.shape[0] - 2, covq.shape[0] - 1]
        cov5 = covq[np.ix_(sel, sel)]
        T6 = np.zeros((6, 5))
        T6[:3, :3] = np.eye(3)
        T6[3:, 3:] = E
        cov = T6 @ cov5 @ T6.T
    except np.linalg.LinAlgError:
        cov, cond = np.full((6, 6), np.nan), np.inf
    status = Status()
    rotation = None
    if inliers.sum() < max(opts.min_inlier_fraction * n, 6):
        status = Status(EgoReason.TOO_FEW_INLIERS, f"{int(inliers.sum())} inliers of {n} events")
    elif not significant and rot.status.reason != EgoReason.OK:
        status = rot.status
    elif not significant:
        rotation = rot
        status = Status(EgoReason.TRANSLATION_UNOBSERVABLE,
                        f"translation not observed (F = {F:.3g} over {n_act} depth cells, "
                        f"translational flow {share:.0%} of the rotational): omega only")
    elif not cond <= opts.max_condition:
        status = Status(EgoReason.ILL_CONDITIONED, f"reduced normal matrix has condition "
                                                   f"{cond:.3g} > {opts.max_condition:.3g}")
    elif not (np.all(np.isfinite(omega)) and np.all(np.isfinite(cov))):
        status = Status(EgoReason.NUMERICAL_FAILURE, "non-finite estimate or covariance")
    return GeneralFit(omega[:3], t, cov, sig, act, r, w, scale, inliers, cond, F, rotation, status)
