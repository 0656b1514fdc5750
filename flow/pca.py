"""PCA plane fit on the surface of active events (paper §4.2, Algorithm 1).

Streaming state: ``surface`` int64 ``(2, height + 2 PAD, width + 2 PAD)``, per polarity plane
(0: p = +1, 1: p = -1) the time (µs) of the latest event at each pixel that passed both filters;
the border of :data:`PAD` pixels stays "never", so neighbourhoods need no bounds checks.

For one event at ``(x, y, t)`` and a neighbourhood of ``n x n`` pixels (``r = n // 2``):

1. the active events: the pixels of the event's polarity whose latest event is at most
   ``max_age_us`` old (the event itself included), as points ``(dx, dy, dt)``: offsets from the
   event in px, px and s;
2. their centred scatter matrix (eqs. (6)-(7); sums, not means: the eigenvectors are the same),
   with time multiplied by the scale ``s`` (px/s; adaptive ``s = sqrt((S_xx + S_yy) / (2 S_tt))``
   when the option is 0);
3. plane normal = eigenvector of the smallest eigenvalue (:func:`_smallest_eigvec`, no LAPACK),
   mapped back to (px, px, s) units: ``(a, b, c) = (e_x, e_y, s e_t)``;
4. consensus, eqs. (8)-(10): the plane with that normal through the *event under test*
   (``d = -(a x + b y + c t)``); a neighbour is an outlier if ``|t_est - t| > delta``,
   ``delta = max(inlier_px / |v|, inlier_min_us)``; the plane is rejected if the inliers are fewer
   than ``(1 - eps) * max(m, n^2 / 2)`` (``m``: active events);
5. flow, eq. (11): ``v = -c / (a^2 + b^2) * (a, b)`` px/s; lifetime ``1 / |v| =
   sqrt(a^2 + b^2) / |c|`` s (eq. (12) as printed, ``(a^2 + b^2) / c``, is not a time: see
   ``docs/algorithms.md``);
6. reference time ``t_ref`` µs: the time the plane's flow describes, the mean timestamp
   ``mu_t`` (eqs. (6)-(7)) of the points of the final fit (the inliers when ``refit_inliers``),
   ``t_ref = t - round(mean age)``, rounded to the nearest µs, ties toward the earlier time
   (:func:`ref_time`). The support of a fit lies behind the edge, so ``t_ref < t``.

The device functions read the surface directly (no per-event scratch): moment sums are taken
over square bands of rings (Chebyshev distance from the event), so that the multi-level variant
gets its 5x5, 7x7 and 9x9 sums from one pass over the 9x9 window. Surface indices are cast to
unsigned (they are >= 0 by construction: checked events, padded planes), which spares numba's
negative-index wraparound test at every read.

The compiled building blocks (:func:`band_sums`, :func:`add_sums`, :func:`fit_plane`,
:func:`ref_time`, :func:`write_surface`) are public: the regularized kernels of
``pcaflow.flow.regularize`` are made of them; :func:`pca_flow_kernel` is the raw kernel behind
``pcaflow.flow.estimator``'s validating wrapper.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pcaflow._jit import njit
from pcaflow.flow.filters import filter_event
from pcaflow.flow.options import PcaFlowOptions
from pcaflow.flow.result import Reason

#: Padding (px) of the surface and flow buffers: supports neighbourhoods up to 15 x 15.
PAD = 7

_OK = int(Reason.OK)
_TOO_FEW = int(Reason.TOO_FEW_NEIGHBOURS)
_REJECTED = int(Reason.PLANE_REJECTED)
_DEGENERATE = int(Reason.DEGENERATE)
_REFRACTORY = int(Reason.FILTERED_REFRACTORY)

#: The adaptive planarity limit (``PcaFlowOptions.eigen_ratio_factor``) keeps the planarity
#: ratios of the last fits as bins of ``1 / RATIO_BINS_PER_DECADE`` decade over
#: ``[10^RATIO_LOG_MIN, 1]`` (smaller ratios fall in the first bin).
RATIO_BINS_PER_DECADE = 16
RATIO_LOG_MIN = -6
RATIO_BINS = -RATIO_LOG_MIN * RATIO_BINS_PER_DECADE
#: Columns of the planarity window's bookkeeping row: next slot of the ring, ratios held,
#: bin of their quantile (``eigen_ratio_quantile``), ratios in the bins below it.
(W_HEAD, W_COUNT, W_QUANTILE, W_BELOW) = range(4)

#: Planarity a fit must pass when its window had to grow past ``max_age_us``: a fast edge's
#: first arrival, grown back to the previous passage of an edge, is a step, not a plane.
GROWN_MAX_RATIO = 0.05
#: Outlier ratio (instead of ``outlier_ratio``) a fit from a grown window may have.
GROWN_MAX_OUTLIERS = 0.1

#: Relative eigenvalue gap below which the plane normal is not unique (e.g. collinear points).
_GAP_RTOL = 1e-9
#: Newton stops when its step is below this fraction of the trace (or after the max steps).
_NEWTON_RTOL = 1e-15
_NEWTON_MAX_STEPS = 64


class PcaParams(NamedTuple):
    """:class:`~pcaflow.flow.options.PcaFlowOptions` as the device functions take them
    (validated; each field the option of the same name, ``inlier_min_s`` in seconds, and
    ``limit_by_bin`` made from two of them by :func:`limit_by_bin`)."""

    max_age_us: float
    time_scale_px_s: float
    inlier_px: float
    inlier_min_s: float
    outlier_ratio: float
    min_speed_px_s: float
    max_speed_px_s: float
    horizon_lifetimes: float
    min_horizon_us: float
    max_horizon_us: float
    max_eigen_ratio: float
    refit_inliers: bool
    surface_refresh_us: float
    eigen_ratio_factor: float
    eigen_ratio_quantile: float
    limit_by_bin: np.ndarray


def pca_params(options: PcaFlowOptions) -> PcaParams:
    """The :class:`PcaParams` of validated ``options``."""
    o = options.validate()
    return PcaParams(float(o.max_age_us), float(o.time_scale_px_s), float(o.inlier_px),
                     o.inlier_min_us * 1e-6, float(o.outlier_ratio), float(o.min_speed_px_s),
                     float(o.max_speed_px_s), float(o.horizon_lifetimes),
                     float(o.min_horizon_us), float(o.max_horizon_us), float(o.max_eigen_ratio),
                     bool(o.refit_inliers), float(o.surface_refresh_us),
                     float(o.eigen_ratio_factor), float(o.eigen_ratio_quantile),
                     limit_by_bin(float(o.max_eigen_ratio), float(o.eigen_ratio_factor)))


@njit
def limit_by_bin(floor, k):
    """The adaptive planarity limit ``max(floor, k x q)`` for each quantile bin of the window,
    ``q`` the bin's centre: the table :func:`planarity_limit` reads instead of computing a
    power per fit."""
    out = np.empty(RATIO_BINS)
    for m in range(RATIO_BINS):
        out[m] = max(floor, k * 10.0 ** ((m + 0.5) / RATIO_BINS_PER_DECADE + RATIO_LOG_MIN))
    return out


def planarity_window(options: PcaFlowOptions, levels: int = 1) -> tuple[np.ndarray, ...]:
    """Empty state of the adaptive planarity limit, one row per neighbourhood size (``levels``),
    the ``window`` tuple of the device functions: ``(ring, hist, meta)``, the ring of the last
    ``eigen_ratio_window`` tested ratios' bins (int16), the count of each bin among them (int64)
    and the bookkeeping row (``W_*``, int64)."""
    n = options.eigen_ratio_window
    return (np.zeros((levels, n), np.int16), np.zeros((levels, RATIO_BINS), np.int64),
            np.zeros((levels, 4), np.int64))


@njit(inline="always")
def ratio_bin(ratio):
    """Bin of a planarity ratio in the planarity window (0 for ratios <= 10^RATIO_LOG_MIN)."""
    if not ratio > 0.0:
        return 0
    b = int(math.floor((math.log10(ratio) - RATIO_LOG_MIN) * RATIO_BINS_PER_DECADE))
    return min(max(b, 0), RATIO_BINS - 1)


@njit(inline="always")
def planarity_limit(prm, window, lv):
    """The planarity limit of the next fit at level ``lv``: ``max(max_eigen_ratio, k x q)``,
    ``q`` the centre of the bin of the window's quantile (``k = eigen_ratio_factor``; the fixed
    ``max_eigen_ratio`` while ``k = 0`` or the window is empty)."""
    meta = window[2]
    if not prm.eigen_ratio_factor > 0.0 or meta[lv, W_COUNT] == 0:
        return prm.max_eigen_ratio
    return prm.limit_by_bin[meta[lv, W_QUANTILE]]


@njit(inline="always")
def quantile_rank(quantile, count):
    """1-based rank of the window's quantile among ``count`` ratios: ``ceil(quantile count)``,
    at least 1."""
    return max(int(math.ceil(quantile * count)), 1)


@njit(inline="always")
def record_planarity(ratio, window, lv, prm):
    """Add a tested planarity ratio (NaN: none, ignored) to level ``lv``'s window, dropping the
    oldest once it holds ``ring.shape[1]``, and move its quantile bin (the bin of the
    :func:`quantile_rank`-th smallest ratio) by the counts of the bins it passes. Nothing is
    kept where the window cannot move the limit (a fixed limit, or the test off: the VO's
    flow)."""
    if not (ratio == ratio and prm.eigen_ratio_factor > 0.0 and prm.max_eigen_ratio < 1.0):
        return
    ring, hist, meta = window
    quantile = prm.eigen_ratio_quantile
    n = ring.shape[1]
    v = ratio_bin(ratio)
    head = meta[lv, W_HEAD]
    count = meta[lv, W_COUNT]
    m = meta[lv, W_QUANTILE]
    below = meta[lv, W_BELOW]
    if count == n:
        u = ring[lv, head]
        hist[lv, u] -= 1
        if u < m:
            below -= 1
    else:
        count += 1
    ring[lv, head] = v
    hist[lv, v] += 1
    if v < m:
        below += 1
    rank = quantile_rank(quantile, count)
    while below >= rank:
        m -= 1
        below -= hist[lv, m]
    while below + hist[lv, m] < rank:
        below += hist[lv, m]
        m += 1
    meta[lv, W_HEAD] = head + 1 if head + 1 < n else 0
    meta[lv, W_COUNT] = count
    meta[lv, W_QUANTILE] = m
    meta[lv, W_BELOW] = below


@njit
def _smallest_eigvec(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector ``(ex, ey, et)`` of the smallest eigenvalue of a symmetric positive
    semi-definite 3x3 matrix, ``ok`` = False when that eigenvalue is not simple (normal not
    unique), and the planarity ratio ``l_min / l_mid`` of the two smallest eigenvalues.

    The smallest eigenvalue is the smallest root of the characteristic polynomial
    ``p(l) = l^3 - c2 l^2 + c1 l - c0``; Newton's iteration from ``l = 0`` converges to it
    monotonically from below (``p`` is increasing and concave on ``[0, l_min]`` when all roots
    are >= 0), quadratically. The two other eigenvalues follow from ``l1 + l2 = c2 - l_min`` and
    ``l1 l2 = c1 - l_min (c2 - l_min)``. The eigenvector is the largest of the cross products of
    two rows of ``A - l_min I`` (rank 2 when l_min is simple).
    """
    c2 = a00 + a11 + a22
    if not c2 > 0.0:
        return 0.0, 0.0, 0.0, False, 1.0
    n00 = a11 * a22 - a12 * a12
    n11 = a00 * a22 - a02 * a02
    n22 = a00 * a11 - a01 * a01
    c1 = n00 + n11 + n22
    c0 = a00 * n00 - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)
    l3 = 0.0
    if c0 > 0.0:
        for _ in range(_NEWTON_MAX_STEPS):
            f = ((l3 - c2) * l3 + c1) * l3 - c0
            df = (3.0 * l3 - 2.0 * c2) * l3 + c1
            if not (f < 0.0 and df > 0.0):
                break
            step = f / df
            l3 -= step
            if -step <= _NEWTON_RTOL * c2:
                break
    s12 = c2 - l3
    p12 = c1 - l3 * s12
    l1 = 0.5 * (s12 + math.sqrt(max(s12 * s12 - 4.0 * p12, 0.0)))
    l2 = p12 / l1 if l1 > 0.0 else 0.0
    if not (l2 - l3) > _GAP_RTOL * l1:
        return 0.0, 0.0, 0.0, False, 1.0
    m00 = a00 - l3
    m11 = a11 - l3
    m22 = a22 - l3
    # cross products of the rows (m00, a01, a02), (a01, m11, a12), (a02, a12, m22)
    c0x = a01 * a12 - a02 * m11
    c0y = a02 * a01 - m00 * a12
    c0z = m00 * m11 - a01 * a01
    c1x = a01 * m22 - a02 * a12
    c1y = a02 * a02 - m00 * m22
    c1z = m00 * a12 - a01 * a02
    c2x = m11 * m22 - a12 * a12
    c2y = a12 * a02 - a01 * m22
    c2z = a01 * a12 - m11 * a02
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        ex, ey, ez, nn = c0x, c0y, c0z, n0
    elif n1 >= n2:
        ex, ey, ez, nn = c1x, c1y, c1z, n1
    else:
        ex, ey, ez, nn = c2x, c2y, c2z, n2
    if not nn > 0.0:
        return 0.0, 0.0, 0.0, False, 1.0
    inv = 1.0 / math.sqrt(nn)
    return ex * inv, ey * inv, ez * inv, True, max(l3, 0.0) / l2


@njit(inline="always")
def band_sums(flat, centre, wp, t, r_in, r_out, max_age_us):
    """Raw moment sums ``(n, Sx, Sy, St, Sxx, Sxy, Sxt, Syy, Syt, Stt)`` of the active events
    with ring ``r_in < max(|dx|, |dy|) <= r_out`` around flat index ``centre`` of one polarity
    plane (row length ``wp``); ``dx``, ``dy`` px, ``dt`` s (<= 0). ``r_in = -1``: full square.

    The sums are accumulated exactly in int64 (pixel offsets and ages in µs; ``max_age_us`` <=
    10 s keeps ``sum age^2`` far from overflow), branch-free over the cells and factored by row,
    then converted to float64 once.
    """
    n = 0
    sx = 0
    sy = 0
    st = 0
    sxx = 0
    sxy = 0
    sxt = 0
    syy = 0
    syt = 0
    stt = 0
    for dy in range(-r_out, r_out + 1):
        base = centre + dy * wp
        inner = abs(dy) <= r_in
        rn = 0
        rx = 0
        rxx = 0
        rt = 0
        rxt = 0
        rtt = 0
        for dx in range(-r_out, r_out + 1):
            if inner and abs(dx) <= r_in:
                continue
            age = t - flat[np.uint64(base + dx)]
            on = age <= max_age_us
            w = 1 if on else 0
            a = age if on else 0
            rn += w
            rx += w * dx
            rxx += w * dx * dx
            rt += a
            rxt += dx * a
            rtt += a * a
        n += rn
        sx += rx
        sy += dy * rn
        st += rt
        sxx += rxx
        sxy += dy * rx
        sxt += rxt
        syy += dy * dy * rn
        syt += dy * rt
        stt += rtt
    # dt = -age * 1e-6 s
    return (float(n), float(sx), float(sy), -1e-6 * float(st), float(sxx), float(sxy),
            -1e-6 * float(sxt), float(syy), -1e-6 * float(syt), 1e-12 * float(stt))


@njit(inline="always")
def add_sums(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5],
            a[6] + b[6], a[7] + b[7], a[8] + b[8], a[9] + b[9])


@njit(inline="always")
def _plane(sums, scale):
    """Plane normal ``(a, b, c)`` in (px, px, s) units from raw moment sums (eqs. (6)-(7):
    centred scatter matrix, smallest eigenvector); returns ``(ok, a, b, c, ratio)`` with the
    planarity ratio ``l_min / l_mid`` of the scaled scatter matrix."""
    n, sx, sy, st, sxx, sxy, sxt, syy, syt, stt = sums
    mx = sx / n
    my = sy / n
    mt = st / n
    cxx = sxx - sx * mx
    cxy = sxy - sx * my
    cxt = sxt - sx * mt
    cyy = syy - sy * my
    cyt = syt - sy * mt
    ctt = stt - st * mt
    if not ctt > 0.0:
        return False, 0.0, 0.0, 0.0, 1.0   # all at one time: plane parallel to the image
    s = scale
    if s <= 0.0:
        s = math.sqrt((cxx + cyy) / (2.0 * ctt))
        if not s > 0.0:
            return False, 0.0, 0.0, 0.0, 1.0
    ex, ey, et, ok, ratio = _smallest_eigvec(cxx, cxy, cxt * s, cyy, cyt * s, ctt * s * s)
    return ok, ex, ey, et * s, ratio


@njit
def _masked_sums(flat, centre, wp, t, r, horizon_us, a, b, c, tol):
    """Raw moment sums (as :func:`band_sums`) of the active events of the ``(2 r + 1)^2``
    window with age ``<= horizon_us`` (float µs) and ``|a dx + b dy + c dt| <= tol`` (the
    consensus of eq. (10) for the plane through the event).

    Branch-free over the cells and factored by row as :func:`band_sums` (exact int64 sums: the
    order of the additions does not matter); the residual is the same float64 expression per
    cell as a plain loop's, so the inlier test is bit for bit the same."""
    n = 0
    sx = 0
    sy = 0
    st = 0
    sxx = 0
    sxy = 0
    sxt = 0
    syy = 0
    syt = 0
    stt = 0
    c6 = c * 1e-6
    for dy in range(-r, r + 1):
        base = centre + dy * wp
        by = b * float(dy)
        rn = 0
        rx = 0
        rxx = 0
        rt = 0
        rxt = 0
        rtt = 0
        for dx in range(-r, r + 1):
            age = t - flat[np.uint64(base + dx)]
            fage = float(age)
            res = abs(a * float(dx) + by - c6 * fage)
            on = (fage <= horizon_us) & (res <= tol)
            w = 1 if on else 0
            ag = age if on else 0
            rn += w
            rx += w * dx
            rxx += w * dx * dx
            rt += ag
            rxt += dx * ag
            rtt += ag * ag
        n += rn
        sx += rx
        sy += dy * rn
        st += rt
        sxx += rxx
        sxy += dy * rx
        sxt += rxt
        syy += dy * dy * rn
        syt += dy * rt
        stt += rtt
    return (float(n), float(sx), float(sy), -1e-6 * float(st), float(sxx), float(sxy),
            -1e-6 * float(sxt), float(syy), -1e-6 * float(syt), 1e-12 * float(stt))


@njit
def _masked_count(flat, centre, wp, t, r, horizon_us, a, b, c, tol):
    """How many events :func:`_masked_sums` sums (the same per-cell test, bit for bit): the
    consensus alone, without the sums that only a refit on the inliers needs."""
    n = 0
    c6 = c * 1e-6
    for dy in range(-r, r + 1):
        base = centre + dy * wp
        by = b * float(dy)
        for dx in range(-r, r + 1):
            fage = float(t - flat[np.uint64(base + dx)])
            res = abs(a * float(dx) + by - c6 * fage)
            n += 1 if (fage <= horizon_us) & (res <= tol) else 0
    return float(n)


@njit
def _horizon_sums(flat, centre, wp, t, r, horizon_us):
    """Raw moment sums (as :func:`band_sums`) of the active events of the ``(2 r + 1)^2``
    window with age ``<= horizon_us`` (float µs): :func:`_masked_sums` without the plane (ages
    are >= 0, so its residual with ``a = b = c = 0`` is 0 and passes ``tol = inf``)."""
    return _masked_sums(flat, centre, wp, t, r, horizon_us, 0.0, 0.0, 0.0, math.inf)


@njit(inline="always")
def fit_plane(sums, flat, centre, wp, t, r, max_age_us, prm, max_ratio):
    """PCA plane and consensus of the ``(2 r + 1)^2`` window whose moment sums (events at most
    ``max_age_us`` old) are ``sums``; the steps of :class:`~pcaflow.flow.options.PcaFlowOptions`:
    fit (over 2, 4, ... times ``max_age_us``, at most ``max_horizon_us``, where ``max_age_us``
    holds too few events), speed-relative
    horizon and refit, planarity test (reject above ``max_ratio``: :func:`planarity_limit`),
    consensus, refit on the inliers.

    Returns ``(reason, vx px/s, vy px/s, lifetime s, n, age_sum_us, planarity)``: ``n`` points
    of the final fit (the inliers when refitting) and the sum of their ages ``t - t_i``, µs (an
    exact integer in float64); ``n = 0`` unless the reason is OK; ``planarity``: the ratio
    ``l_min / l_mid`` the planarity test saw (NaN if the fit failed before that test).
    """
    nan = math.nan
    n = sums[0]
    n_pixels = float((2 * r + 1) * (2 * r + 1))
    need = (1.0 - prm.outlier_ratio) * 0.5 * n_pixels
    horizon = float(max_age_us)
    adaptive = prm.horizon_lifetimes > 0.0
    grown = False
    while (n < 3.0 or n < need) and adaptive and horizon < prm.max_horizon_us:
        # too few events for the first fit: a slow edge has crossed less than the window
        # within max_age; the first fit looks back twice as far, up to max_horizon (the
        # shortest such window, so that an older passage of an edge stays out where it can)
        horizon = min(2.0 * horizon, prm.max_horizon_us)
        sums = _horizon_sums(flat, centre, wp, t, r, horizon)
        n = sums[0]
        grown = True
    if n < 3.0 or n < need:
        return _TOO_FEW, nan, nan, nan, 0.0, 0.0, nan
    ok, a, b, c, ratio = _plane(sums, prm.time_scale_px_s)
    if not ok:
        return _DEGENERATE, nan, nan, nan, 0.0, 0.0, nan
    ab2 = a * a + b * b
    if not ab2 > 0.0:
        return _DEGENERATE, nan, nan, nan, 0.0, 0.0, nan
    speed = abs(c) / math.sqrt(ab2)
    if not (speed >= prm.min_speed_px_s and speed <= prm.max_speed_px_s):
        return _DEGENERATE, nan, nan, nan, 0.0, 0.0, nan
    if adaptive:
        h = min(max(prm.horizon_lifetimes * 1e6 / speed, prm.min_horizon_us), prm.max_horizon_us)
        if h != horizon:
            horizon = h
            sums = _horizon_sums(flat, centre, wp, t, r, horizon)
            n = sums[0]
            if n < 3.0 or n < need:
                return _TOO_FEW, nan, nan, nan, 0.0, 0.0, nan
            ok, a, b, c, ratio = _plane(sums, prm.time_scale_px_s)
            ab2 = a * a + b * b
            if not (ok and ab2 > 0.0):
                return _DEGENERATE, nan, nan, nan, 0.0, 0.0, nan
            speed = abs(c) / math.sqrt(ab2)
            if not (speed >= prm.min_speed_px_s and speed <= prm.max_speed_px_s):
                return _DEGENERATE, nan, nan, nan, 0.0, 0.0, nan
    tested = ratio
    if ratio > max_ratio or (grown and ratio > GROWN_MAX_RATIO):
        return _REJECTED, nan, nan, nan, 0.0, 0.0, tested
    lifetime = 1.0 / speed
    delta = max(prm.inlier_px * lifetime, prm.inlier_min_s)
    # |t_est - t| <= delta  <=>  |a dx + b dy + c dt| <= delta |c|   (plane through the event)
    tol = delta * abs(c)
    n_in = _masked_count(flat, centre, wp, t, r, horizon, a, b, c, tol)
    eps = min(prm.outlier_ratio, GROWN_MAX_OUTLIERS) if grown else prm.outlier_ratio
    if n_in < (1.0 - eps) * max(n, 0.5 * n_pixels):
        return _REJECTED, nan, nan, nan, 0.0, 0.0, tested
    fit = sums
    # every event an inlier: the inliers' sums are the fit's own (exact integer sums of the
    # same events), so the refit would return the same plane; only a refit needs the sums
    if prm.refit_inliers and n_in < n:
        inl = _masked_sums(flat, centre, wp, t, r, horizon, a, b, c, tol)
        fit = inl
        ok, a, b, c, ratio = _plane(inl, prm.time_scale_px_s)
        ab2 = a * a + b * b
        if not (ok and ab2 > 0.0):
            return _DEGENERATE, nan, nan, nan, 0.0, 0.0, tested
        speed = abs(c) / math.sqrt(ab2)
        if not (speed >= prm.min_speed_px_s and speed <= prm.max_speed_px_s):
            return _DEGENERATE, nan, nan, nan, 0.0, 0.0, tested
    f = -c / ab2
    # the moment sums hold -1e-6 * (sum of ages in µs): undo the scaling exactly
    return _OK, f * a, f * b, 1.0 / speed, fit[0], float(round(-1e6 * fit[3])), tested


@njit(inline="always")
def ref_time(t, lag_us):
    """Reference time ``t - lag_us`` (µs, int64) rounded to the nearest µs, ties toward the
    earlier time; ``lag_us`` >= 0 is the (weighted) mean age of the fit's points, float µs."""
    return t - np.int64(math.floor(lag_us + 0.5))


@njit(inline="always")
def write_surface(flat, fire, centre, t, refresh_us):
    """Write the accepted event at flat index ``centre``, time ``t`` µs, into the surface and
    return True, unless the pixel's previous accepted event (same polarity, ``fire``) is less
    than ``refresh_us`` old (``PcaFlowOptions.surface_refresh_us``): then the event continues
    the same edge passage, the surface keeps the passage's first event and False is returned
    (the event gets no flow). ``fire`` holds every accepted event's time, so a passage lasts as
    long as its pixel keeps firing with gaps below ``refresh_us``, however slow the edge."""
    at = np.uint64(centre)
    prev = fire[at]
    fire[at] = t
    if refresh_us > 0 and t - prev < refresh_us:
        return False
    flat[at] = t
    return True


#: Neighbourhood radius ``r`` (``n = 2 r + 1``) whose loops :func:`pca_flow_kernel` compiles
#: with ``r`` a constant (unrolled): the default 7 x 7 (``PcaFlowOptions.neighbourhood``).
#: Other sizes run the same code with ``r`` a variable (same results); the constant saved
#: about 15 % of the kernel's time at 7 x 7 (docs/benchmarks.md).
SPECIALIZED_RADIUS = 3


def pca_flow_kernel(t, x, y, p, state, fp, surface, fire, r, prm, window,
                    vx, vy, life, reason, t_ref, planarity):
    """Filters (§4.1) + PCA flow (§4.2) for a chunk; state arrays updated in place (``state``,
    ``fp``: the filters', ``pcaflow.flow.filters.EventFilter.state`` and ``FilterParams``;
    ``prm``: :class:`PcaParams`; ``window``: the planarity window, :func:`planarity_window`).

    Outputs per event: ``vx``, ``vy`` px/s, ``life`` s (NaN unless OK), ``reason`` uint8,
    ``t_ref`` int64 µs (centroid time of the final fit, step 6; the event's time unless OK),
    ``planarity``: the ``l_min / l_mid`` of the planarity test (NaN where no fit reached it).

    Runs the compiled loop for the default radius (:data:`SPECIALIZED_RADIUS`, a constant) or
    for any other; each is compiled on its first use only.
    """
    kernel = _pca_kernel_default if r == SPECIALIZED_RADIUS else _pca_kernel_any
    kernel(t, x, y, p, state, fp, surface, fire, r, prm, window, vx, vy, life, reason, t_ref,
           planarity)


@njit
def _pca_kernel_default(t, x, y, p, state, fp, surface, fire, r, prm, window,
                        vx, vy, life, reason, t_ref, planarity):
    """:func:`pca_flow_kernel` at ``r = SPECIALIZED_RADIUS``: a constant argument makes numba
    compile :func:`_pca_flow_chunk` for that literal value, so that the window loops of the
    default size have fixed trip counts (same arithmetic)."""
    _pca_flow_chunk(t, x, y, p, state, fp, surface, fire, SPECIALIZED_RADIUS, prm, window,
                    vx, vy, life, reason, t_ref, planarity)


@njit
def _pca_kernel_any(t, x, y, p, state, fp, surface, fire, r, prm, window,
                    vx, vy, life, reason, t_ref, planarity):
    """:func:`pca_flow_kernel` for any radius ``r``."""
    _pca_flow_chunk(t, x, y, p, state, fp, surface, fire, r, prm, window,
                    vx, vy, life, reason, t_ref, planarity)


@njit
def _pca_flow_chunk(t, x, y, p, state, fp, surface, fire, r, prm, window,
                    vx, vy, life, reason, t_ref, planarity):
    """:func:`pca_flow_kernel`'s loop over the events, for one neighbourhood radius ``r``."""
    nan = math.nan
    hp = surface.shape[1]
    wp = surface.shape[2]
    flat = surface.reshape(surface.size)
    fire_flat = fire.reshape(fire.size)
    max_age = np.int64(prm.max_age_us)
    refresh = np.int64(prm.surface_refresh_us)
    # filter_event, write_surface, band_sums, fit_plane, ... are inlined (inline="always"):
    # a call to a compiled function passes every array as its fields (pca 0.87x inlined)
    last_t, rate_a, clock_a = state
    rates = (rate_a[0], rate_a[1], rate_a[2], clock_a[1])
    clock = clock_a[0]
    for i in range(t.shape[0]):
        pi = 0 if p[i] > 0 else 1
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        ti = t[i]
        code, rates = filter_event(last_t, rates, clock, fp, xi, yi, pi, ti)
        clock = ti
        if code != _OK:
            reason[i] = code
            vx[i] = nan
            vy[i] = nan
            life[i] = nan
            t_ref[i] = ti
            planarity[i] = nan
            continue
        centre = (pi * hp + yi + PAD) * wp + xi + PAD
        if not write_surface(flat, fire_flat, centre, ti, refresh):
            reason[i] = _REFRACTORY
            vx[i] = nan
            vy[i] = nan
            life[i] = nan
            t_ref[i] = ti
            planarity[i] = nan
            continue
        sums = band_sums(flat, centre, wp, ti, -1, r, max_age)
        code, fx, fy, lt, nf, age_sum, ratio = fit_plane(sums, flat, centre, wp, ti, r, max_age,
                                                         prm, planarity_limit(prm, window, 0))
        record_planarity(ratio, window, 0, prm)
        planarity[i] = ratio
        reason[i] = code
        vx[i] = fx
        vy[i] = fy
        life[i] = lt
        t_ref[i] = ref_time(ti, age_sum / nf) if code == _OK else ti
    rate_a[0], rate_a[1], rate_a[2], clock_a[1] = rates
    clock_a[0] = clock
