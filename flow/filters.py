"""Event conditioning (paper §4.1): refractory filter and adaptive activity filter.

Positive and negative events are processed separately. Streaming state (bounded by the sensor
size, not the stream):

``last_t``  int64 ``(2, height + 2, width + 2)``: per polarity plane (0: p = +1, 1: p = -1) and
            pixel (padded by one pixel of "never" so that the 8-neighbourhood needs no bounds
            checks), the time (µs) of the latest event that *passed the refractory filter*.
            Both filters read this one buffer; it is written whether or not the event then
            passes the activity filter (a buffer of fully accepted events only could never accept
            a first event: no neighbour would ever be active).
``rate``    float64 ``(3,)``: exponentially smoothed event rate over the sensor, events per µs,
            and its samples in the current and the previous bin of ``rate_sample_us``.
``clock``   int64 ``(2,)``: time (µs) of the previous input event, for the rate update, and the
            end of the bin of the current sample (µs, a multiple of ``rate_sample_us``).

Refractory filter: an event is dropped (``FILTERED_REFRACTORY``) if the same pixel has, in
``last_t``, an event of the same polarity less than ``same_polarity_us`` earlier, or one of the
opposite polarity less than ``opposite_polarity_us`` earlier. (Algorithm 1 of the paper writes
the test as the condition to *keep* an event, which would keep only events that follow another
one closely: we follow the text.)

Activity filter, eqs. (3)-(4): ``f_e`` = smoothed event rate (every input event counts,
whatever the filters decide) in events/s, expressed for a 240 x 180 reference sensor
(``f_e = rate * 43200 / (width * height)``, so that the defaults carry over to other
resolutions), ``T_f`` from :class:`~pcaflow.flow.options.ActivityOptions`, of a sample of
the rate: the rate just before the first event of each bin of ``rate_sample_us`` (1 ms), the
lower of the current bin's sample and the previous one's, so that a burst does not shorten
``T_f`` for its own later members; the event is kept if at least ``min_neighbours`` of its 8
same-polarity neighbours have ``0 <= t - last_t <= T_f``; otherwise ``FILTERED_ACTIVITY``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pcaflow._jit import njit
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError, EventFileError
from pcaflow.flow.options import ActivityOptions, RefractoryOptions
from pcaflow.flow.result import Reason

#: "No event yet" timestamp (µs): far in the past, yet ``t - NEVER`` cannot overflow int64.
NEVER = -(2 ** 62)

_OK = int(Reason.OK)
_REFRACTORY = int(Reason.FILTERED_REFRACTORY)
_ACTIVITY = int(Reason.FILTERED_ACTIVITY)


#: Pixel count of the reference sensor (240 x 180) in which f_e of eq. (3) is expressed.
REFERENCE_PIXELS = 240 * 180


class SupportTime(NamedTuple):
    """The adaptive support time of the activity filter, as the kernels take it (µs and
    ``1 / ln(rate)`` of the rates at which it reaches its bounds; see ActivityOptions)."""

    t_min: float
    t_max: float
    t_slow: float
    inv_ln_lo: float
    inv_ln_hi: float
    inv_ln_slow: float


class FilterParams(NamedTuple):
    """The filters' options as :func:`filter_event` takes them (validated): refractory period
    on, its same- and opposite-polarity dead times (µs); activity filter on, the neighbours it
    needs, its support time (:class:`SupportTime`), the time constant of the rate estimate
    (µs), ``area`` = REFERENCE_PIXELS / pixels, the rate's decay table
    (:func:`_decay_table`) and the bins of its samples (µs)."""

    refractory_on: bool
    same_polarity_us: np.int64
    opposite_polarity_us: np.int64
    activity_on: bool
    min_neighbours: np.int64
    support: SupportTime
    rate_tau_us: float
    area: float
    decay: np.ndarray
    rate_sample_us: np.int64


#: Gaps between consecutive events (µs) whose rate decay ``exp(-dt / tau)`` the filter reads
#: from a table (:func:`_decay_table`) instead of calling ``exp``: at the rates of an event
#: camera consecutive events are a few µs apart.
DECAY_TABLE_US = 256


@njit
def _decay_table(tau, n):
    """``exp(-dt / tau)`` for ``dt = 0 .. n - 1`` µs, the very expression of
    :func:`filter_event` (so that a lookup equals the call bit for bit)."""
    out = np.empty(n)
    for dt in range(n):
        out[dt] = math.exp(-np.int64(dt) / tau)
    return out


def filter_params(refractory: RefractoryOptions, activity: ActivityOptions, width: int,
                  height: int) -> FilterParams:
    """:class:`FilterParams` of validated options for a ``width x height`` sensor."""
    refractory.validate()
    a = activity.validate()
    support = SupportTime(float(a.t_min_us), float(a.t_max_us), float(a.t_slow_us),
                          1.0 / math.log(a.rate_low_hz), 1.0 / math.log(a.rate_high_hz),
                          1.0 / math.log(a.rate_slow_hz))
    return FilterParams(bool(refractory.enabled), np.int64(refractory.same_polarity_us),
                        np.int64(refractory.opposite_polarity_us), bool(a.enabled),
                        np.int64(a.min_neighbours), support, float(a.rate_tau_us),
                        REFERENCE_PIXELS / float(width * height),
                        _decay_table(float(a.rate_tau_us), DECAY_TABLE_US),
                        np.int64(a.rate_sample_us))


@njit(inline="always")
def _support_time_us(rate_per_us, support, area):
    """Adaptive support time T_f (µs), eqs. (3)-(4) with k cancelled (see ActivityOptions), from
    the sensor's event rate (events/µs) scaled to the reference sensor by ``area``: linear in
    ``1 / ln f_e`` from ``t_min`` (at ``rate_high``) to ``t_max`` (at ``rate_low``), then on to
    ``t_slow`` (at ``rate_slow``), constant beyond."""
    f_e = rate_per_us * 1e6 * area
    inv_ln = support.inv_ln_slow
    if f_e > 1.0:
        inv_ln = min(max(1.0 / math.log(f_e), support.inv_ln_hi), support.inv_ln_slow)
    if inv_ln <= support.inv_ln_lo:
        return support.t_min + (support.t_max - support.t_min) * (
            (inv_ln - support.inv_ln_hi) / (support.inv_ln_lo - support.inv_ln_hi))
    return support.t_max + (support.t_slow - support.t_max) * (
        (inv_ln - support.inv_ln_lo) / (support.inv_ln_slow - support.inv_ln_lo))


@njit(inline="always")
def filter_event(last_t, rates, clock, fp, x, y, pi, t):
    """Filter one event; returns ``(Reason code, rates)``, ``last_t`` updated in place.

    ``last_t``, ``rates``, ``clock``: the filter state (:attr:`EventFilter.state`): ``rates``
    = (rate in events/µs, its sample in the current bin, in the previous bin, the end of the
    current bin in µs), and the previous input event's time (µs), as scalars: a chunk kernel
    keeps them in local variables and stores them back once (through the state arrays each
    event's rate update waited on a store and a load: the filter ran 1.8x slower); the caller
    sets its ``clock`` to ``t`` after the call. ``fp``: :class:`FilterParams`; ``x``, ``y``: pixel;
    ``pi``: polarity plane (0 for +1, 1 for -1); ``t``: µs.

    The support time comes from the lower of the two samples (module docstring).
    """
    rate, sample, previous, bin_end = rates
    dt_clock = t - clock
    if dt_clock > 0:
        if dt_clock < DECAY_TABLE_US:
            rate = rate * fp.decay[dt_clock]
        else:
            rate = rate * math.exp(-dt_clock / fp.rate_tau_us)
    if t >= bin_end:            # the first event of a bin: the rate just before it
        previous = sample
        sample = rate
        # a division once per bin, not per event (events are sorted)
        bin_end = (t // fp.rate_sample_us + 1) * fp.rate_sample_us
    rate += 1.0 / fp.rate_tau_us
    xp = x + 1
    yp = y + 1
    if fp.refractory_on:
        if (t - last_t[pi, yp, xp] < fp.same_polarity_us
                or t - last_t[1 - pi, yp, xp] < fp.opposite_polarity_us):
            return _REFRACTORY, (rate, sample, previous, bin_end)
    last_t[pi, yp, xp] = t
    if not fp.activity_on:
        return _OK, (rate, sample, previous, bin_end)
    t_f = _support_time_us(min(sample, previous), fp.support, fp.area)
    count = 0
    for dy in range(-1, 2):
        row = yp + dy
        for dx in range(-1, 2):
            if dx == 0 and dy == 0:
                continue
            if float(t - last_t[pi, row, xp + dx]) <= t_f:
                count += 1
    if count >= fp.min_neighbours:
        return _OK, (rate, sample, previous, bin_end)
    return _ACTIVITY, (rate, sample, previous, bin_end)


@njit
def _filter_kernel(t, x, y, p, state, fp, out):
    """Filter a chunk: ``out[i]`` = Reason of event i; state arrays updated in place."""
    last_t, rate_a, clock_a = state
    rates = (rate_a[0], rate_a[1], rate_a[2], clock_a[1])
    clock = clock_a[0]
    for i in range(t.shape[0]):
        pi = 0 if p[i] > 0 else 1
        out[i], rates = filter_event(last_t, rates, clock, fp, np.int64(x[i]), np.int64(y[i]),
                                     pi, t[i])
        clock = t[i]
    rate_a[0], rate_a[1], rate_a[2], clock_a[1] = rates
    clock_a[0] = clock


#: Largest |timestamp| (µs, ~73,000 years) the kernels accept: keeps ``t - NEVER`` in int64.
T_LIMIT = 2 ** 61


#: Events per block of :func:`_first_bad_event`'s branch-free scan.
_CHECK_BLOCK = 4096


@njit
def _first_bad_in(t, x, y, p, width, height, last, start, stop):
    """:func:`_first_bad_event` of events ``start .. stop - 1``, event by event, the previous
    event's time being ``last``."""
    for i in range(start, stop):
        if t[i] > T_LIMIT or t[i] < -T_LIMIT:
            return i, 4
        if t[i] < last:
            return i, 1
        last = t[i]
        if x[i] >= width or y[i] >= height:
            return i, 2
        if p[i] != 1 and p[i] != -1:
            return i, 3
    return -1, 0


@njit
def _first_bad_event(t, x, y, p, width, height, t_prev):
    """Index and kind (1: time goes back, 2: off sensor, 3: bad polarity, 4: |t| > T_LIMIT) of
    the first bad event of a chunk, or (-1, 0).

    Each block of events is first tested without branches (minima, maxima and flags of the
    whole block, loops the compiler can vectorize: 4.0 -> 2.2 ns per event), and only a block
    with a bad event is searched event by event (:func:`_first_bad_in`), so the answer is the
    plain scan's."""
    n = t.shape[0]
    last = t_prev
    for start in range(0, n, _CHECK_BLOCK):
        stop = min(n, start + _CHECK_BLOCK)
        back = t[start] < last
        t_lo = t[start]
        t_hi = t[start]
        x_hi = x[start]
        y_hi = y[start]
        p_bad = 0
        for i in range(start + 1, stop):
            back |= t[i] < t[i - 1]
        for i in range(start, stop):
            t_lo = min(t_lo, t[i])
            t_hi = max(t_hi, t[i])
        for i in range(start, stop):
            x_hi = max(x_hi, x[i])
        for i in range(start, stop):
            y_hi = max(y_hi, y[i])
        for i in range(start, stop):
            p_bad |= np.int64(p[i] * p[i] != 1)
        if (back or t_hi > T_LIMIT or t_lo < -T_LIMIT or x_hi >= width or y_hi >= height
                or p_bad):
            return _first_bad_in(t, x, y, p, width, height, last, start, stop)
        last = t[stop - 1]
    return -1, 0


def check_events(events: EventArray, width: int, height: int, t_prev: int, offset: int) -> None:
    """Raise if ``events`` cannot be processed by a streaming estimator of a ``width x height``
    sensor whose previous event was at ``t_prev`` µs; ``offset``: stream index of ``events[0]``.

    :raises ConfigError: sensor size differs. :raises EventFileError: naming ``event #i`` (stream
    index) for timestamps that decrease (also across chunks) or exceed 2^61 µs in magnitude,
    coordinates off the sensor, or a polarity other than +1 / -1.
    """
    if not isinstance(events, EventArray):
        raise ConfigError(f"expected an EventArray, got {type(events).__name__}")
    if (events.width, events.height) != (width, height):
        raise ConfigError(f"events of a {events.width}x{events.height} sensor given to an "
                          f"estimator of a {width}x{height} sensor")
    i, kind = _first_bad_event(events.t, events.x, events.y, events.p, width, height,
                               np.int64(t_prev))
    if i < 0:
        return
    pos = f"event #{offset + i}"
    if kind == 1:
        prev = int(events.t[i - 1]) if i > 0 else int(t_prev)
        raise EventFileError(None, f"timestamp {int(events.t[i])} us is earlier than the previous "
                             f"event's {prev} us (flow needs events in time order)", position=pos)
    if kind == 2:
        raise EventFileError(None, f"event at x={int(events.x[i])}, y={int(events.y[i])} is "
                             f"outside the {width}x{height} sensor", position=pos)
    if kind == 4:
        raise EventFileError(None, f"timestamp {int(events.t[i])} us is out of range "
                             f"(|t| <= 2^61 us)", position=pos)
    raise EventFileError(None, f"polarity {int(events.p[i])} is not +1 or -1", position=pos)


class EventFilter:
    """Streaming refractory + adaptive activity filter (§4.1); state carried between calls, so
    any chunking of a stream gives the same result."""

    def __init__(self, width: int, height: int, refractory: RefractoryOptions | None = None,
                 activity: ActivityOptions | None = None):
        if not (0 < int(width) <= 65535 and 0 < int(height) <= 65535):
            raise ConfigError(f"sensor size {width}x{height} is invalid")
        self.width, self.height = int(width), int(height)
        self.refractory = refractory if refractory is not None else RefractoryOptions()
        self.activity = activity if activity is not None else ActivityOptions()
        for name, value, cls in (("refractory", self.refractory, RefractoryOptions),
                                 ("activity", self.activity, ActivityOptions)):
            if not isinstance(value, cls):
                raise ConfigError(f"option {name} must be a {cls.__name__}, "
                                  f"got {type(value).__name__}")
        #: :class:`FilterParams` for :func:`filter_event` (validated options)
        self.params = filter_params(self.refractory, self.activity, self.width, self.height)
        self.reset()

    def reset(self) -> None:
        """Forget the stream: every pixel "never fired", rate 0."""
        self.last_t = np.full((2, self.height + 2, self.width + 2), NEVER, dtype=np.int64)
        self.rate = np.zeros(3, dtype=np.float64)     # the rate and its two samples
        self.clock = np.full(2, NEVER, dtype=np.int64)  # the last event's time, the bin's end
        self.n_seen = 0

    @property
    def state(self) -> tuple:
        """The state arrays as :func:`filter_event` takes them: ``(last_t, rate, clock)``."""
        return self.last_t, self.rate, self.clock

    @property
    def t_last(self) -> int:
        """Time (µs) of the latest event seen (``NEVER`` before the first)."""
        return int(self.clock[0])

    @property
    def rate_hz(self) -> float:
        """Current smoothed event rate f_e over the sensor, events/s."""
        return float(self.rate[0]) * 1e6

    def support_time_us(self) -> float:
        """Current adaptive support time T_f (µs), eqs. (3)-(4)."""
        return float(_support_time_us(self.rate[0], self.params.support, self.params.area))

    def apply(self, events: EventArray) -> np.ndarray:
        """uint8 :class:`Reason` per event (``OK``, ``FILTERED_REFRACTORY``,
        ``FILTERED_ACTIVITY``), in input order; updates the state."""
        check_events(events, self.width, self.height, self.t_last, self.n_seen)
        out = np.empty(len(events), dtype=np.uint8)
        _filter_kernel(events.t, events.x, events.y, events.p, self.state, self.params, out)
        self.n_seen += len(events)
        return out
