"""Spatio-temporal regularizations of PCA flow (paper §4.3, Algorithm 2).

Weighted ("active flow", eq. (13)): streaming buffers ``flow_vx``, ``flow_vy`` float64 (px/s) and
``flow_t`` int64 (µs), each ``(2, height + 2 PAD, width + 2 PAD)``, hold per polarity and pixel
the latest *raw* PCA flow and its time. An event whose PCA plane is accepted writes its flow
there first; its regularized flow is then

    v = sum_i w_i v_i / sum_i w_i,   w_i = 1 / max(t - t_i, min_dt)

over the stored flows of its ``k x k`` neighbourhood (its own new estimate included, with
``t - t_i = 0``) that are at most ``max_age_us`` old. The weights are normalized to sum to 1
(Algorithm 2 writes ``W / norm(W)``; with an L2 norm the result would not be a weighted mean and
would shrink or grow the flow with the number of neighbours).

Multi-level: PCA planes of several neighbourhood sizes (default 5, 7, 9) from one gather of the
largest; the flow is the mean of the flows of the levels whose plane was accepted (rejected
levels are left out), valid if at least ``min_valid_levels`` are.

For both, the lifetime is that of the regularized flow, ``1 / |v|``, and a regularized speed
outside ``[min_speed_px_s, max_speed_px_s]`` is ``DEGENERATE``.

Reference time ``t_ref`` (int64 µs, the time the flow describes; the event's time unless OK):
weighted, the same weights ``w_i`` applied to the stored reference times of the neighbours
(buffer ``flow_tref`` int64 µs beside ``flow_t``: the centroid time of each raw PCA fit);
multi-level, the mean of the accepted levels' centroid times (as their flows are averaged).
Both are computed as a mean age relative to the event in float64 and rounded to the nearest µs,
ties toward the earlier time (:func:`pcaflow.flow.pca.ref_time`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pcaflow._jit import njit
from pcaflow.flow.filters import filter_event
from pcaflow.flow.pca import (PAD, add_sums, band_sums, fit_plane, planarity_limit,
                              record_planarity, ref_time, write_surface)
from pcaflow.flow.result import Reason

_OK = int(Reason.OK)
_DEGENERATE = int(Reason.DEGENERATE)
_NO_SUPPORT = int(Reason.NO_REGULARIZATION_SUPPORT)
_REFRACTORY = int(Reason.FILTERED_REFRACTORY)


class WeightedParams(NamedTuple):
    """:class:`~pcaflow.flow.options.WeightedOptions` as :func:`weighted_flow_kernel` takes
    them: neighbourhood radius, ``min_dt_us``, ``max_age_us``, ``fill_invalid``,
    ``orientation_power``."""

    radius: np.int64
    min_dt_us: np.int64
    max_age_us: np.int64
    fill_invalid: bool
    orientation_power: float


def weighted_params(options) -> WeightedParams:
    """The :class:`WeightedParams` of a ``WeightedOptions``."""
    return WeightedParams(np.int64(options.neighbourhood // 2), np.int64(options.min_dt_us),
                          np.int64(options.max_age_us), bool(options.fill_invalid),
                          float(options.orientation_power))


@njit
def _finish(code, sx, sy, prm):
    """(reason, vx, vy, lifetime) of a regularized flow ``(sx, sy)`` px/s."""
    nan = math.nan
    if code != _OK:
        return code, nan, nan, nan
    speed = math.sqrt(sx * sx + sy * sy)
    if not (speed >= prm.min_speed_px_s and speed <= prm.max_speed_px_s):
        return _DEGENERATE, nan, nan, nan
    return _OK, sx, sy, 1.0 / speed


@njit
def weighted_flow_kernel(t, x, y, p, state, fp, surface, fire, r, prm, window, store, wprm,
                         vx, vy, life, reason, t_ref):
    """Filters + PCA + weighted regularization (eq. (13)) for a chunk; state updated in place
    (``state``, ``fp``, ``prm``, ``window`` as for ``pcaflow.flow.pca.pca_flow_kernel``;
    ``store``: the buffers ``(flow_vx, flow_vy, flow_t, flow_tref)``; ``wprm``:
    :class:`WeightedParams`). ``t_ref`` int64 µs: the flow's weights applied to the
    neighbours' stored ``flow_tref``."""
    flow_vx, flow_vy, flow_t, flow_tref = store
    rw = wprm.radius
    min_dt_us = wprm.min_dt_us
    max_age_w_us = wprm.max_age_us
    fill = wprm.fill_invalid
    orient_pow = wprm.orientation_power
    nan = math.nan
    hp = surface.shape[1]
    wp = surface.shape[2]
    flat = surface.reshape(surface.size)
    fire_flat = fire.reshape(fire.size)
    fvx = flow_vx.reshape(flow_vx.size)
    fvy = flow_vy.reshape(flow_vy.size)
    ft = flow_t.reshape(flow_t.size)
    ftr = flow_tref.reshape(flow_tref.size)
    max_age = np.int64(prm.max_age_us)
    refresh = np.int64(prm.surface_refresh_us)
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
            continue
        centre = (pi * hp + yi + PAD) * wp + xi + PAD
        if not write_surface(flat, fire_flat, centre, ti, refresh):
            reason[i] = _REFRACTORY
            vx[i] = nan
            vy[i] = nan
            life[i] = nan
            t_ref[i] = ti
            continue
        sums = band_sums(flat, centre, wp, ti, -1, r, max_age)
        code, fx, fy, lt, nf, age_sum, ratio = fit_plane(sums, flat, centre, wp, ti, r, max_age,
                                                         prm, planarity_limit(prm, window, 0))
        record_planarity(ratio, window, 0, prm)
        if code == _OK:
            fvx[centre] = fx
            fvy[centre] = fy
            ft[centre] = ti
            ftr[centre] = ref_time(ti, age_sum / nf)
        elif not fill:
            reason[i] = code
            vx[i] = nan
            vy[i] = nan
            life[i] = nan
            t_ref[i] = ti
            continue
        own = code == _OK and orient_pow > 0.0
        inv_own = 1.0 / math.sqrt(fx * fx + fy * fy) if own else 0.0
        sw = 0.0
        sx = 0.0
        sy = 0.0
        slag = 0.0
        for dy in range(-rw, rw + 1):
            base = centre + dy * wp
            for dx in range(-rw, rw + 1):
                age = ti - ft[base + dx]
                if age > max_age_w_us:
                    continue
                w = 1.0 / float(max(age, min_dt_us))
                if own:
                    ux = fvx[base + dx]
                    uy = fvy[base + dx]
                    cosang = (fx * ux + fy * uy) * inv_own / math.sqrt(ux * ux + uy * uy)
                    w *= max(cosang, 0.0) ** orient_pow
                sw += w
                sx += w * fvx[base + dx]
                sy += w * fvy[base + dx]
                slag += w * float(ti - ftr[base + dx])
        if sw > 0.0:
            code = _OK
            sx /= sw
            sy /= sw
            slag /= sw
        else:
            code = _NO_SUPPORT
        code, fx, fy, lt = _finish(code, sx, sy, prm)
        reason[i] = code
        vx[i] = fx
        vy[i] = fy
        life[i] = lt
        t_ref[i] = ref_time(ti, slag) if code == _OK else ti
    rate_a[0], rate_a[1], rate_a[2], clock_a[1] = rates
    clock_a[0] = clock



@njit
def levels_flow_kernel(t, x, y, p, state, fp, surface, fire, sizes, base, min_valid, prm,
                       window, vx, vy, life, reason, t_ref):
    """Filters + PCA at the neighbourhood ``sizes`` (ascending, odd) averaged over accepted
    levels, for a chunk; ``base``: index of the level whose reason is reported on failure;
    ``window``: the planarity window of each level (row ``lv``); ``state``, ``fp``, ``prm`` as
    for ``pcaflow.flow.pca.pca_flow_kernel``.
    ``t_ref`` int64 µs: the mean of the accepted levels' centroid times.
    The moment sums of a level are those of the previous level plus the band of rings between."""
    nan = math.nan
    hp = surface.shape[1]
    wp = surface.shape[2]
    flat = surface.reshape(surface.size)
    fire_flat = fire.reshape(fire.size)
    max_age = np.int64(prm.max_age_us)
    refresh = np.int64(prm.surface_refresh_us)
    n_levels = sizes.shape[0]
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
            continue
        centre = (pi * hp + yi + PAD) * wp + xi + PAD
        if not write_surface(flat, fire_flat, centre, ti, refresh):
            reason[i] = _REFRACTORY
            vx[i] = nan
            vy[i] = nan
            life[i] = nan
            t_ref[i] = ti
            continue
        sx = 0.0
        sy = 0.0
        slag = 0.0
        n_ok = 0
        first_bad = _OK
        base_code = _OK
        r_prev = -1
        sums = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        for lv in range(n_levels):
            rl = sizes[lv] // 2
            sums = add_sums(sums, band_sums(flat, centre, wp, ti, r_prev, rl, max_age))
            r_prev = rl
            c, fx, fy, lt, nf, age_sum, ratio = fit_plane(sums, flat, centre, wp, ti, rl, max_age,
                                                          prm, planarity_limit(prm, window, lv))
            record_planarity(ratio, window, lv, prm)
            if c == _OK:
                sx += fx
                sy += fy
                slag += age_sum / nf
                n_ok += 1
            elif first_bad == _OK:
                first_bad = c
            if lv == base:
                base_code = c
        if n_ok >= min_valid:
            code, fx, fy, lt = _finish(_OK, sx / n_ok, sy / n_ok, prm)
        else:
            code = base_code if base_code != _OK else first_bad
            fx = nan
            fy = nan
            lt = nan
        reason[i] = code
        vx[i] = fx
        vy[i] = fy
        life[i] = lt
        t_ref[i] = ref_time(ti, slag / n_ok) if code == _OK else ti
    rate_a[0], rate_a[1], rate_a[2], clock_a[1] = rates
    clock_a[0] = clock
