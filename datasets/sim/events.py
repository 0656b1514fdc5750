"""Event generation of the simulator (ESIM-style, Rebecq et al. CoRL 2018), and noise events.

Each pixel keeps a reference log intensity ``ref`` (the level of its last threshold crossing;
initially the log intensity of the first sample) and its own thresholds ``C+``, ``C-`` (drawn
once around the nominal contrast threshold ``C``). Between two consecutive samples
``(t0, L0)``, ``(t1, L1)`` of a pixel, the log intensity is taken to vary linearly; every level
``ref + k C+`` (``k = 1, 2, ...``) that ``L1`` reaches, or ``ref - k C-`` below, is a crossing at
``t = t0 + (level - L0) / (L1 - L0) (t1 - t0)``; the reference moves to that level. A crossing
becomes an event with polarity ``+1`` (up) / ``-1`` (down) unless it falls within the refractory
period after the pixel's last emitted event (``t - t_last < refractory``, both in integer us); a
suppressed crossing still moves the reference, so the pixel does not fire late.

Leak events (Nozaki & Delbruck 2017; v2e, Hu et al. 2021): junction leakage slowly lowers
the reference, which is the same as a per-pixel log-intensity drift ``+ leak_rate_hz C`` per
second added to the rendered ``L`` (``drift``): a static pixel fires ON events at
``leak_rate_hz``; a moving edge resets it like any event. Their initial phase is random
(:func:`leak_reference_offsets`), so static pixels do not leak in step.

Within a sample interval events are written pixel by pixel (row-major), so the caller
stable-sorts them by time. Background activity (:func:`noise_events`) and hot pixels
(:func:`hot_pixel_events`) are independent Poisson processes; :func:`readout_times` adds
timestamp jitter and the readout clock's quantization to every event.
"""

from __future__ import annotations

import math

import numpy as np

from pcaflow._jit import njit

#: "No event yet" value of the per-pixel last-event time, us.
NEVER_US = np.iinfo(np.int64).min // 2


@njit
def _crossings_upper_bound(L_new, drift, t_new_s, ref, c_pos, c_neg):
    """More than the number of crossings :func:`_events_kernel` can produce for ``L_new``."""
    H, W = L_new.shape
    total = 0
    for y in range(H):
        for x in range(W):
            total += crossing_count_bound(L_new[y, x] + drift[y, x] * t_new_s, ref[y, x],
                                          c_pos[y, x], c_neg[y, x])
    return total


@njit
def _events_kernel(L_prev, L_new, drift, t_prev_s, t_new_s, ref, c_pos, c_neg, last_us,
                   refractory_us, t0_us, out_t, out_x, out_y, out_p, start):
    """Threshold crossings of every pixel between two samples; updates ``ref`` and ``last_us``.

    ``L_prev``, ``L_new`` (H, W) log intensities at ``t_prev_s`` < ``t_new_s`` (s since the
    start); ``drift`` (H, W) leak drift of the log intensity, 1/s (zero: no leak); ``ref``,
    ``c_pos``, ``c_neg`` (H, W) float64; ``last_us`` (H, W) int64 time of the last emitted event.
    Events are written from index ``start`` with ``t = t0_us + round(t_s 1e6)``. Returns the
    new number of events, or -1 (nothing changed) if the buffers are too small.
    """
    H, W = L_new.shape
    if start + _crossings_upper_bound(L_new, drift, t_new_s, ref, c_pos, c_neg) > out_t.shape[0]:
        return -1
    n = start
    span = t_new_s - t_prev_s
    for y in range(H):
        for x in range(W):
            l0 = L_prev[y, x] + drift[y, x] * t_prev_s
            l1 = L_new[y, x] + drift[y, x] * t_new_s
            n, ref[y, x], last_us[y, x] = pixel_crossings(
                l0, l1, ref[y, x], c_pos[y, x], c_neg[y, x], last_us[y, x], t_prev_s, span,
                refractory_us, t0_us, x, y, out_t, out_x, out_y, out_p, n)
    return n


@njit
def crossing_count_bound(l1, r, cp, cn):
    """More than the number of crossings :func:`pixel_crossings` can produce at ``l1``."""
    d = l1 - r
    if d >= cp:
        return int(d / cp) + 1
    if -d >= cn:
        return int(-d / cn) + 1
    return 0


@njit
def pixel_crossings(l0, l1, r, cp, cn, last, t_prev_s, span, refractory_us, t0_us, x, y,
                    out_t, out_x, out_y, out_p, n):
    """The threshold crossings of one pixel between two samples (log intensities ``l0``,
    ``l1`` with the drift added, ``span`` = ``t_new_s - t_prev_s``): events written from index
    ``n``. Returns ``(n, ref, last_us)`` after them."""
    if l1 - r >= cp:
        step = cp
        pol = 1
    elif r - l1 >= cn:
        step = -cn
        pol = -1
    else:
        return n, r, last
    dl = l1 - l0
    while (l1 - r) * pol >= step * pol:
        r += step
        t_s = t_prev_s + (r - l0) / dl * span
        t_us = t0_us + int(math.floor(t_s * 1e6 + 0.5))
        if t_us - last >= refractory_us:
            out_t[n] = t_us
            out_x[n] = x
            out_y[n] = y
            out_p[n] = pol
            last = t_us
            n += 1
    return n, r, last


def threshold_crossings(L_prev, L_new, drift, t_prev_s, t_new_s, ref, c_pos, c_neg, last_us,
                        refractory_us, t0_us, buf) -> None:
    """Append the threshold crossings of every pixel between two samples to ``buf``.

    Arguments as :func:`_events_kernel`'s (``ref`` and ``last_us`` are updated in place: they are
    the simulator's per-pixel state); ``buf`` has event arrays ``t``, ``x``, ``y``, ``p``, the
    fill count ``n`` and ``grow()``, called until the new events fit.
    """
    while True:
        n = _events_kernel(L_prev, L_new, drift, t_prev_s, t_new_s, ref, c_pos, c_neg, last_us,
                           refractory_us, t0_us, buf.t, buf.x, buf.y, buf.p, buf.n)
        if n >= 0:
            break
        buf.grow()
    buf.n = n


def pixel_thresholds(rng: np.random.Generator, height: int, width: int, contrast: float,
                     sigma: float, minimum: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``(C+, C-)`` (H, W) float64: Normal(contrast, sigma), clipped below at ``minimum``."""
    c = rng.normal(contrast, sigma, size=(2, height, width)) if sigma > 0 else np.full(
        (2, height, width), float(contrast))
    c = np.maximum(c, minimum)
    return c[0], c[1]


def leak_reference_offsets(rng: np.random.Generator, c_pos: np.ndarray) -> np.ndarray:
    """Initial reference offsets (H, W): uniform in ``[0, C+)`` below the first sample, so
    that each pixel's first leak event comes at a random fraction of its leak period."""
    return rng.random(c_pos.shape) * c_pos


def noise_events(rng: np.random.Generator, height: int, width: int, rate_hz: float,
                 duration_s: float, t0_us: int, on_fraction: float = 0.5):
    """Background activity: a Poisson process of ``rate_hz`` events per pixel per second.

    Returns ``(t_us, x, y, p)`` sorted by time, with times uniform in ``[t0_us, t0_us +
    duration_s 1e6]``, pixels uniform and polarity +1 with probability ``on_fraction``
    (ON rate ``on_fraction rate_hz``, OFF rate ``(1 - on_fraction) rate_hz``), else -1.
    """
    span_us = int(round(duration_s * 1e6))
    n = int(rng.poisson(rate_hz * width * height * duration_s)) if rate_hz > 0 else 0
    t = t0_us + rng.integers(0, span_us + 1, size=n, dtype=np.int64)
    pix = rng.integers(0, width * height, size=n)
    p = np.where(rng.random(n) < on_fraction, 1, -1).astype(np.int8)
    order = np.argsort(t, kind="stable")
    return (t[order], (pix[order] % width).astype(np.uint16),
            (pix[order] // width).astype(np.uint16), p[order])


def hot_pixels(rng: np.random.Generator, height: int, width: int, fraction: float) -> np.ndarray:
    """Row-major indices (sorted, int64) of ``round(fraction H W)`` distinct hot pixels."""
    count = int(round(fraction * width * height))
    if count == 0:
        return np.zeros(0, np.int64)
    return np.sort(rng.choice(width * height, size=count, replace=False)).astype(np.int64)


def hot_pixel_events(rng: np.random.Generator, pixels: np.ndarray, width: int, rate_hz: float,
                     duration_s: float, t0_us: int):
    """Hot pixels: each of ``pixels`` (row-major indices) fires ON events as a Poisson process
    of ``rate_hz`` (a pixel with a large junction leakage; its leak events dominate).

    Returns ``(t_us, x, y, p)`` sorted by time (times uniform in ``[t0_us, t0_us + duration_s
    1e6]``).
    """
    span_us = int(round(duration_s * 1e6))
    counts = rng.poisson(rate_hz * duration_s, size=len(pixels)) if rate_hz > 0 else \
        np.zeros(len(pixels), np.int64)
    pix = np.repeat(pixels, counts)
    t = t0_us + rng.integers(0, span_us + 1, size=len(pix), dtype=np.int64)
    order = np.argsort(t, kind="stable")
    return (t[order], (pix[order] % width).astype(np.uint16),
            (pix[order] // width).astype(np.uint16), np.ones(len(pix), np.int8))


def readout_times(rng: np.random.Generator, t_us: np.ndarray, jitter_us: float, tick_us: int,
                  t0_us: int, t_end_us: int) -> np.ndarray:
    """Timestamps as the readout reports them (a new int64 array).

    Each time gets Gaussian jitter of std ``jitter_us`` (rounded to us), then is quantized down
    to the readout clock ``t0_us + k tick_us`` (events in one tick share a timestamp, as in
    bursts), and is clipped to ``[t0_us, t_end_us]``. ``jitter_us = 0`` and ``tick_us = 1``
    return the times unchanged.
    """
    t = np.array(t_us, dtype=np.int64, copy=True)
    if jitter_us > 0:
        t += np.round(rng.normal(0.0, jitter_us, size=len(t))).astype(np.int64)
    if tick_us > 1:
        t = t0_us + ((t - t0_us) // tick_us) * tick_us
    return np.clip(t, t0_us, t_end_us)
