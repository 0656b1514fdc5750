"""Slow, obviously-correct references of the flow kernels, and synthetic event streams.

The references follow the paper's formulas literally, one event at a time in plain Python:
dictionaries instead of padded arrays, bounds checks instead of borders, a centred data matrix
(eq. (6)) and ``np.linalg.eigh`` per event, ``t_est`` from the plane parameters (eqs. (8)-(10)).
They implement the same documented choices as ``pcaflow.flow`` (see ``docs/algorithms.md``).
Reference times ``t_ref`` (µs) are computed exactly with fractions from the support's own
timestamps and rounded to the nearest µs, ties toward the earlier time.
"""

from __future__ import annotations

import collections
import math
from fractions import Fraction

import numpy as np

from pcaflow.datasets.events import EventArray
from pcaflow.flow.options import (ActivityOptions, LevelsOptions, PcaFlowOptions,
                                  RefractoryOptions, WeightedOptions)
from pcaflow.flow.result import Reason

OK = int(Reason.OK)


# ------------------------------------------------------------------------------- filters
class NaiveFilter:
    """Refractory + adaptive activity filter (§4.1, eqs. (3)-(4))."""

    def __init__(self, width, height, refractory=RefractoryOptions(), activity=ActivityOptions()):
        self.w, self.h = width, height
        self.ref, self.act = refractory, activity
        self.last = {}          # (polarity, x, y) -> time of the last refractory-passed event
        self.rate = 0.0         # events per µs
        self.samples = {}       # bin of rate_sample_us -> the rate just before its first event
        self.clock = None

    def support_time_us(self, rate=None):
        a = self.act
        rate = self.rate if rate is None else rate
        f_e = rate * 1e6 * (240 * 180) / (self.w * self.h)   # reference-sensor rate
        k = 1.0
        alpha_min = k / math.log(a.rate_high_hz)
        alpha_max = k / math.log(a.rate_low_hz)
        alpha_slow = k / math.log(a.rate_slow_hz)
        alpha = alpha_slow if f_e <= 1.0 else min(max(k / math.log(f_e), alpha_min), alpha_slow)
        if alpha <= alpha_max:
            return (a.t_min_us                                 # eq. (4)
                    + (a.t_max_us - a.t_min_us) * (alpha - alpha_min) / (alpha_max - alpha_min))
        return a.t_max_us + (a.t_slow_us - a.t_max_us) * (alpha - alpha_max) / (alpha_slow - alpha_max)

    def __call__(self, x, y, p, t):
        tau = self.act.rate_tau_us
        if self.clock is not None and t > self.clock:
            self.rate *= math.exp(-(t - self.clock) / tau)
        b = t // self.act.rate_sample_us
        if b not in self.samples:
            self.samples[b] = self.rate
        # the sample of this bin and of the bin sampled before it (0 before the first)
        earlier = [k for k in self.samples if k < b]
        previous = self.samples[max(earlier)] if earlier else 0.0
        sampled = min(self.samples[b], previous)
        self.rate += 1.0 / tau
        self.clock = t
        if self.ref.enabled:
            same = self.last.get((p, x, y))
            other = self.last.get((-p, x, y))
            if same is not None and t - same < self.ref.same_polarity_us:
                return int(Reason.FILTERED_REFRACTORY)
            if other is not None and t - other < self.ref.opposite_polarity_us:
                return int(Reason.FILTERED_REFRACTORY)
        self.last[(p, x, y)] = t
        if not self.act.enabled:
            return OK
        t_f = self.support_time_us(sampled)
        support = 0
        for nx in (x - 1, x, x + 1):
            for ny in (y - 1, y, y + 1):
                if (nx, ny) != (x, y) and (p, nx, ny) in self.last:
                    if t - self.last[(p, nx, ny)] <= t_f:
                        support += 1
        return OK if support >= self.act.min_neighbours else int(Reason.FILTERED_ACTIVITY)


def naive_filter(events, refractory=RefractoryOptions(), activity=ActivityOptions()):
    f = NaiveFilter(events.width, events.height, refractory, activity)
    return np.array([f(int(x), int(y), int(p), int(t)) for t, x, y, p in
                     zip(events.t, events.x, events.y, events.p)], dtype=np.uint8)


# ------------------------------------------------------------------------------- PCA
def nearest_us(t_us):
    """A time (µs, int, Fraction) rounded to the nearest integer µs, ties toward the earlier."""
    return math.ceil(Fraction(t_us) - Fraction(1, 2))


class NaivePlanarityLimit:
    """The adaptive planarity limit of one neighbourhood size, plainly: the bins (1/16 decade
    of ``log10`` ratio from 1e-6, clamped) of the ratios of the last ``eigen_ratio_window``
    fits that reached the planarity test; the limit is ``max(max_eigen_ratio, k x the centre
    of the bin of their quantile)``, the quantile being the ``ceil(q n)``-th smallest of the
    ``n`` held (the fixed ``max_eigen_ratio`` with none yet, or k = 0)."""

    def __init__(self, o: PcaFlowOptions):
        self.o = o
        self.last = collections.deque(maxlen=o.eigen_ratio_window)

    def quantile_bin(self) -> int:
        rank = max(math.ceil(self.o.eigen_ratio_quantile * len(self.last)), 1)
        return sorted(self.last)[rank - 1]

    def limit(self) -> float:
        if not self.o.eigen_ratio_factor > 0 or not self.last:
            return self.o.max_eigen_ratio
        b = self.quantile_bin()
        return max(self.o.max_eigen_ratio, self.o.eigen_ratio_factor * 10.0 ** ((b + 0.5) / 16 - 6))

    def record(self, ratio: float) -> None:
        if not math.isnan(ratio):
            b = math.floor((math.log10(ratio) + 6) * 16) if ratio > 0 else 0
            self.last.append(min(max(b, 0), 95))


def naive_plane_flow(surface, width, height, x, y, p, t, n, o: PcaFlowOptions, exact_t=False,
                     planarity=None, limit=None):
    """(reason, vx, vy, lifetime, t_ref) of the event at (x, y, p, t) from ``surface`` (dict
    (p, x, y) -> latest accepted time, the event itself included), neighbourhood n x n.
    ``t_ref``: mean timestamp (µs) of the points of the final fit, rounded to the nearest µs
    (``exact_t``: the unrounded Fraction); ``t`` unless the reason is OK. ``planarity``: a
    one-element list that receives the ratio the planarity test saw (NaN if none). ``limit``:
    a :class:`NaivePlanarityLimit` that gives the planarity limit and records the ratio."""
    nan = math.nan
    box = [nan]
    out = _plane_flow(surface, width, height, x, y, p, t, n, o, exact_t, box,
                      o.max_eigen_ratio if limit is None else limit.limit())
    if limit is not None:
        limit.record(box[0])
    if planarity is not None:
        planarity[0] = box[0]
    return out


def _plane_flow(surface, width, height, x, y, p, t, n, o, exact_t, planarity, max_ratio):
    nan = math.nan
    fail = (nan, nan, nan, t)
    if planarity is not None:
        planarity[0] = nan
    r = n // 2
    adaptive = o.horizon_lifetimes > 0
    reach = max(o.max_age_us, o.max_horizon_us) if adaptive else o.max_age_us
    near = []                                  # every point the horizon may reach
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            q = (p, x + dx, y + dy)
            if 0 <= x + dx < width and 0 <= y + dy < height and q in surface:
                if t - surface[q] <= reach:
                    near.append((dx, dy, (surface[q] - t) * 1e-6, surface[q]))

    def within(h):                             # ages are integer µs
        return [q for q in near if t - q[3] <= h]

    eps = o.outlier_ratio
    need = (1 - eps) * n * n / 2
    horizon = o.max_age_us
    pts = within(horizon)
    grown = False
    while (len(pts) < 3 or len(pts) < need) and adaptive and horizon < o.max_horizon_us:
        horizon = min(2 * horizon, o.max_horizon_us)   # a slow edge: look twice as far back
        pts = within(horizon)
        grown = True

    def fit(pts):
        """(code, a, b, c, speed, planarity l_min / l_mid) of the PCA plane of ``pts``."""
        if len(pts) < 3 or len(pts) < need:
            return int(Reason.TOO_FEW_NEIGHBOURS), 0, 0, 0, 0, 1
        P = np.array([q[:3] for q in pts], dtype=np.float64)
        N = P - P.mean(axis=0)                               # eq. (6)
        if not np.sum(N[:, 2] ** 2) > 0:
            return int(Reason.DEGENERATE), 0, 0, 0, 0, 1
        s = o.time_scale_px_s
        if s == 0:
            s = math.sqrt((np.sum(N[:, 0] ** 2) + np.sum(N[:, 1] ** 2)) / (2 * np.sum(N[:, 2] ** 2)))
        Ns = N * np.array([1.0, 1.0, s])
        w, V = np.linalg.eigh(Ns.T @ Ns)                     # eq. (7)
        if not w[1] - w[0] > 1e-9 * abs(w[2]):
            return int(Reason.DEGENERATE), 0, 0, 0, 0, 1
        a, b, c = V[0, 0], V[1, 0], V[2, 0] * s             # eq. (8), in (px, px, s) units
        if a * a + b * b == 0:
            return int(Reason.DEGENERATE), 0, 0, 0, 0, 1
        speed = abs(c) / math.hypot(a, b)
        if not o.min_speed_px_s <= speed <= o.max_speed_px_s:
            return int(Reason.DEGENERATE), 0, 0, 0, 0, 1
        return OK, a, b, c, speed, max(w[0], 0.0) / w[1]

    code, a, b, c, speed, ratio = fit(pts)
    if code != OK:
        return code, *fail
    if adaptive:                                             # speed-relative time horizon
        h = min(max(o.horizon_lifetimes * 1e6 / speed, o.min_horizon_us), o.max_horizon_us)
        if h != horizon:
            pts = within(h)
            code, a, b, c, speed, ratio = fit(pts)
            if code != OK:
                return code, *fail
    m = len(pts)
    if planarity is not None:
        planarity[0] = ratio
    if ratio > max_ratio or (grown and ratio > 0.05):   # not planar (corner, step)
        return int(Reason.PLANE_REJECTED), *fail
    lifetime = 1.0 / speed
    d = -(a * 0 + b * 0 + c * 0)                              # eq. (9): through the event
    delta = max(o.inlier_px * lifetime, o.inlier_min_us * 1e-6)
    inliers = [q for q in pts if abs(-(a * q[0] + b * q[1] + d) / c - q[2]) <= delta]   # eq. (10)
    if len(inliers) < (1 - (min(eps, 0.1) if grown else eps)) * max(m, n * n / 2):
        return int(Reason.PLANE_REJECTED), *fail
    support = pts
    if o.refit_inliers:
        code, a, b, c, speed, _ = fit(inliers)
        if code != OK:
            return int(Reason.DEGENERATE), *fail
        support = inliers
    k = -c / (a * a + b * b)                                  # eq. (11)
    mean_t = Fraction(sum(q[3] for q in support), len(support))   # mu_t of eqs. (6)-(7)
    return OK, k * a, k * b, 1.0 / speed, (mean_t if exact_t else nearest_us(mean_t))


def _spread(per_call, visited):
    """Per-event values: ``per_call[k]`` for the k-th event that reached the plane fit
    (``visited``: their indices), NaN for the others."""
    out = [math.nan] * visited[0]
    for k, i in enumerate(visited[1]):
        out[i] = per_call[k]
    return out


def _run(events, per_event, refractory, activity, refresh_us=0, visited=None):
    """``refresh_us``: ``PcaFlowOptions.surface_refresh_us``; an accepted event less than that
    after its pixel's previous accepted event (same polarity) continues that passage: the
    surface keeps the passage's first event and the event gets no flow.
    ``visited``: a list that receives the indices of the events that reached ``per_event``
    (then a sixth item ``(n_events, visited)`` is returned)."""
    filt = NaiveFilter(events.width, events.height, refractory, activity)
    surface = {}
    fired = {}                       # (p, x, y) -> time of the previous accepted event
    n = len(events)
    out = (np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, np.uint8),
           events.t.copy())
    for i, (t, x, y, p) in enumerate(zip(events.t.tolist(), events.x.tolist(),
                                         events.y.tolist(), events.p.tolist())):
        code = filt(x, y, p, t)
        if code == OK:
            prev = fired.get((p, x, y))
            fired[(p, x, y)] = t
            if refresh_us > 0 and prev is not None and t - prev < refresh_us:
                code = int(Reason.FILTERED_REFRACTORY)      # the passage goes on: keep its first
        if code == OK:
            surface[(p, x, y)] = t
            if visited is not None:
                visited.append(i)
            code, vx, vy, life, t_ref = per_event(surface, x, y, p, t)
            out[0][i], out[1][i], out[2][i], out[4][i] = vx, vy, life, t_ref
        out[3][i] = code
    if visited is not None:
        return (*out, (n, visited))
    return out


def naive_pca(events, pca=PcaFlowOptions(), refractory=RefractoryOptions(),
              activity=ActivityOptions(), planarity=None):
    """(vx, vy, lifetime, reason, t_ref_us) of every event: filters + PCA flow (Algorithm 1).
    ``planarity``: a list that receives, per event, the ratio its planarity test saw (NaN if
    none)."""
    W, H = events.width, events.height
    seen = {}
    limit = NaivePlanarityLimit(pca)

    def per_event(s, x, y, p, t):
        box = [math.nan]
        out = naive_plane_flow(s, W, H, x, y, p, t, pca.neighbourhood, pca, planarity=box,
                               limit=limit)
        seen[len(seen)] = box[0]
        return out

    out = _run(events, per_event, refractory, activity, pca.surface_refresh_us,
               visited=None if planarity is None else [])
    if planarity is not None:
        planarity.extend(_spread(seen, out[5]))
    return out[:5]


def _regularized(vx, vy, o, t, t_ref):
    speed = math.hypot(vx, vy)
    if not o.min_speed_px_s <= speed <= o.max_speed_px_s:
        return int(Reason.DEGENERATE), math.nan, math.nan, math.nan, t
    return OK, vx, vy, 1.0 / speed, nearest_us(t_ref)


def naive_weighted(events, pca=PcaFlowOptions(), weighted=WeightedOptions(),
                   refractory=RefractoryOptions(), activity=ActivityOptions()):
    """Filters + PCA + inverse-time weighted active flow (eq. (13), Algorithm 2)."""
    W, H = events.width, events.height
    active = {}   # (p, x, y) -> (vx, vy, t, t_ref) of the latest accepted raw PCA flow
    limit = NaivePlanarityLimit(pca)

    def per_event(surface, x, y, p, t):
        code, vx, vy, life, t_ref = naive_plane_flow(surface, W, H, x, y, p, t,
                                                     pca.neighbourhood, pca, limit=limit)
        if code == OK:
            active[(p, x, y)] = (vx, vy, t, t_ref)
        elif not weighted.fill_invalid:
            return code, vx, vy, life, t
        r = weighted.neighbourhood // 2
        num = np.zeros(2)
        den = 0.0
        t_num = Fraction(0)          # the flow's weights on the stored reference times
        t_den = Fraction(0)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                f = active.get((p, x + dx, y + dy))
                if f is not None and t - f[2] <= weighted.max_age_us:
                    theta = 1.0 / max(t - f[2], weighted.min_dt_us)
                    if code == OK and weighted.orientation_power > 0:     # orientation agreement
                        cos = (vx * f[0] + vy * f[1]) / (math.hypot(vx, vy) * math.hypot(*f[:2]))
                        theta *= max(cos, 0.0) ** weighted.orientation_power
                    num += theta * np.array(f[:2])
                    den += theta
                    t_num += Fraction(theta) * f[3]
                    t_den += Fraction(theta)
        if den == 0:
            return int(Reason.NO_REGULARIZATION_SUPPORT), math.nan, math.nan, math.nan, t
        return _regularized(num[0] / den, num[1] / den, pca, t, t_num / t_den)

    return _run(events, per_event, refractory, activity, pca.surface_refresh_us)


def naive_levels(events, pca=PcaFlowOptions(), levels=LevelsOptions(),
                 refractory=RefractoryOptions(), activity=ActivityOptions()):
    """Filters + PCA at several neighbourhood sizes, mean of the accepted levels (Algorithm 2)."""
    W, H = events.width, events.height
    sizes = sorted(levels.sizes)
    limits = [NaivePlanarityLimit(pca) for _ in sizes]

    def per_event(surface, x, y, p, t):
        results = [naive_plane_flow(surface, W, H, x, y, p, t, n, pca, exact_t=True, limit=lim)
                   for n, lim in zip(sizes, limits)]
        good = [(vx, vy, t_ref) for code, vx, vy, _, t_ref in results if code == OK]
        need = len(sizes) // 2 + 1 if levels.min_valid_levels is None else levels.min_valid_levels
        if len(good) >= need:
            return _regularized(sum(g[0] for g in good) / len(good),
                                sum(g[1] for g in good) / len(good), pca, t,
                                sum(g[2] for g in good) / len(good))
        base = results[len(sizes) // 2][0]
        first_bad = next(code for code, *_ in results if code != OK)
        return (base if base != OK else first_bad), math.nan, math.nan, math.nan, t

    return _run(events, per_event, refractory, activity, pca.surface_refresh_us)


# ------------------------------------------------------------------------------- streams
def _events(t_s, x, y, p, width, height, rng, jitter_us, t0_us):
    t = np.round(np.asarray(t_s) * 1e6 + rng.normal(0.0, jitter_us, len(t_s)) + t0_us)
    order = np.argsort(t, kind="stable")
    return EventArray.from_arrays(t[order].astype(np.int64), np.asarray(x)[order],
                                  np.asarray(y)[order], np.asarray(p)[order], width, height), order


def moving_edges(width, height, angle_deg, speed_px_s, *, spacing_px=16.0, duration_s=0.5,
                 jitter_us=0.0, seed=0, t0_us=1_000_000):
    """Straight parallel edges, ``spacing_px`` apart, moving at ``speed_px_s`` along the normal
    direction ``angle_deg`` (0 = +x, 90 = +y); polarity alternates from edge to edge. Every pixel
    fires once when an edge passes its centre (plus Gaussian timestamp jitter).

    Returns ``(events, vx_true, vy_true)`` with the true normal flow (px/s) per event.
    """
    rng = np.random.default_rng(seed)
    n = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    X, Y = np.meshgrid(np.arange(width), np.arange(height))
    d = (X * n[0] + Y * n[1]).ravel()
    d = d - d.max()
    ts, xs, ys, ps = [], [], [], []
    k_max = int((duration_s * speed_px_s - d.min()) / spacing_px) + 1
    for k in range(k_max):
        t = (d + k * spacing_px) / speed_px_s
        keep = (t >= 0) & (t < duration_s)
        ts.append(t[keep])
        xs.append(X.ravel()[keep])
        ys.append(Y.ravel()[keep])
        ps.append(np.full(keep.sum(), 1 if k % 2 == 0 else -1))
    ev, _ = _events(np.concatenate(ts), np.concatenate(xs), np.concatenate(ys),
                    np.concatenate(ps), width, height, rng, jitter_us, t0_us)
    v = speed_px_s * n
    return ev, np.full(len(ev), v[0]), np.full(len(ev), v[1])


def rotating_bar(width, height, omega_rad_s, *, duration_s=0.5, jitter_us=0.0, min_radius=6.0,
                 seed=0, t0_us=1_000_000):
    """A line through the sensor centre rotating at ``omega_rad_s``: each pixel farther than
    ``min_radius`` from the centre fires (p = +1) when the line sweeps it. True normal flow:
    tangential, ``omega * radius`` px/s."""
    rng = np.random.default_rng(seed)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    X, Y = np.meshgrid(np.arange(width), np.arange(height))
    X, Y = X.ravel(), Y.ravel()
    rx, ry = X - cx, Y - cy
    rad = np.hypot(rx, ry)
    keep = rad > min_radius
    X, Y, rx, ry, rad = X[keep], Y[keep], rx[keep], ry[keep], rad[keep]
    phi = np.mod(np.arctan2(ry, rx), math.pi)          # the line sweeps phi and phi + pi together
    period = math.pi / abs(omega_rad_s)
    ts, idx = [], []
    for k in range(int(duration_s / period) + 1):
        t = (phi if omega_rad_s > 0 else math.pi - phi) / abs(omega_rad_s) + k * period
        m = t < duration_s
        ts.append(t[m])
        idx.append(np.flatnonzero(m))
    idx = np.concatenate(idx)
    ev, order = _events(np.concatenate(ts), X[idx], Y[idx], np.ones(len(idx)), width, height,
                        rng, jitter_us, t0_us)
    vx = (-omega_rad_s * ry[idx])[order]
    vy = (omega_rad_s * rx[idx])[order]
    return ev, vx, vy


def uniform_noise(width, height, rate_hz, duration_s, *, seed=0, t0_us=1_000_000):
    """Uniform background noise: Poisson events at ``rate_hz`` over the sensor, random pixels
    and polarities."""
    rng = np.random.default_rng(seed)
    n = rng.poisson(rate_hz * duration_s)
    t = np.sort(rng.uniform(0, duration_s * 1e6, n)).astype(np.int64) + t0_us
    return EventArray.from_arrays(t, rng.integers(0, width, n), rng.integers(0, height, n),
                                  rng.choice([-1, 1], n), width, height)


def merge(*streams):
    """Merge event streams of one sensor by time (stable); returns the events and, per event,
    the index of the stream it came from."""
    ev = EventArray.concatenate(list(streams))
    src = np.concatenate([np.full(len(s), i) for i, s in enumerate(streams)])
    order = np.argsort(ev.t, kind="stable")
    return ev[order], src[order]
