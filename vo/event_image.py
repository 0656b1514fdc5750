"""Event images at a query time: lifetime-sharpened (Mueggler et al. 2015) or fixed-window.

An event image at query time ``T`` (µs) is a float32 ``(height, width)`` array to which each
selected event adds a weight: 1 (``variant="count"``) or its polarity +1 / -1
(``variant="polarity"``, a signed sum). Which events are selected (``mode``):

* ``"lifetime"``: event ``i`` is drawn while ``0 <= T - t_i <= tau_i``, where ``tau_i`` is its
  lifetime (the time its edge needs to move one pixel, ``1 / |v_i|``; Mueggler, Forster, Baumli,
  Gallego, Scaramuzza, "Lifetime estimation of events from dynamic vision sensors", ICRA 2015,
  §III), clipped to ``max_lifetime_s``. Events without a valid flow / lifetime are not drawn and
  are counted (:attr:`EventImage.n_no_flow`).
* ``"window"``: event ``i`` is drawn if ``T - window_us <= t_i <= T`` (plain accumulation).

With ``warp=True`` each drawn event is moved along its flow to ``T``:
``x_i' = x_i + vx_i (T - t_i)``, ``y_i' = y_i + vy_i (T - t_i)`` (px/s times s), then splatted
to the nearest pixel (``floor(x' + 0.5)``) or bilinearly to the four pixels around it (weights
``(1 - fx)(1 - fy)``, ``fx (1 - fy)``, ``(1 - fx) fy``, ``fx fy`` with ``fx = x' - floor(x')``).
Pixel centres are at integer coordinates, so an event whose warped position is outside
``[-0.5, width - 0.5) x [-0.5, height - 0.5)`` is not drawn (counted in
:attr:`EventImage.n_outside`); a bilinear splat near the border loses the taps off the sensor.
Without warping the position is the event's pixel, for both splats. Warping needs flow: in
window mode events without valid flow are then skipped and counted, like in lifetime mode.

:func:`event_image` / :func:`event_images` draw from an in-memory stream;
:class:`LifetimeImageBuilder` draws many query times over a long stream chunk by chunk, in
bounded memory, with results that do not depend on the chunking. Pure numpy / numba: no I/O.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pcaflow._jit import njit
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError, EventFileError
from pcaflow.flow.filters import check_events

MODES = ("lifetime", "window")
VARIANTS = ("count", "polarity")
SPLATS = ("nearest", "bilinear")

# indices of the kernel's counter array
C_DRAWN, C_NO_FLOW, C_OUTSIDE = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class EventImageOptions:
    """How an event image is drawn (module docstring has the definitions).

    ``mode``: ``"lifetime"`` (default; each event drawn for its own lifetime) or ``"window"``
      (fixed window of ``window_us``).
    ``window_us``: µs, length of the fixed window (default 10 ms, a common accumulation time;
      window mode only).
    ``warp``: move each event along its flow to the query time (default False).
    ``variant``: ``"count"`` (default; each event adds 1) or ``"polarity"`` (adds +1 / -1).
    ``max_lifetime_s``: s, lifetimes longer than this are clipped to it (default 0.1 s, i.e.
      edges slower than 10 px/s are drawn for 0.1 s). It bounds the memory of
      :class:`LifetimeImageBuilder`: on seven Event Camera Dataset windows, PCA-flow lifetimes
      above 50 ms were at most 0.3 % of the valid events (outliers up to 0.5 s).
    ``splat``: ``"bilinear"`` (default) or ``"nearest"``; matters only with ``warp``.
    ``require_flow``: window mode without warping: draw only events with valid flow (default
      False: all events). Lifetime mode and warping always need valid flow.
    """

    mode: str = "lifetime"
    window_us: int = 10_000
    warp: bool = False
    variant: str = "count"
    max_lifetime_s: float = 0.1
    splat: str = "bilinear"
    require_flow: bool = False

    def validate(self) -> "EventImageOptions":
        """``self`` if every value is in range. :raises ConfigError: otherwise."""
        def require(ok, name, expected):
            if not ok:
                raise ConfigError(f"option event_image.{name}={getattr(self, name)!r} is "
                                  f"invalid: expected {expected}")
        require(self.mode in MODES, "mode", " or ".join(map(repr, MODES)))
        require(self.variant in VARIANTS, "variant", " or ".join(map(repr, VARIANTS)))
        require(self.splat in SPLATS, "splat", " or ".join(map(repr, SPLATS)))
        window, life = self.window_us, self.max_lifetime_s
        require(isinstance(window, (int, np.integer)) and not isinstance(window, bool)
                and 0 <= window <= 10**12, "window_us", "an integer number of microseconds >= 0")
        require(isinstance(life, (int, float)) and not isinstance(life, bool)
                and math.isfinite(life) and 0 < life <= 1e6, "max_lifetime_s",
                "a finite number of seconds > 0")
        require(isinstance(self.warp, bool), "warp", "True or False")
        require(isinstance(self.require_flow, bool), "require_flow", "True or False")
        return self

    @property
    def needs_flow(self) -> bool:
        """Whether events without valid flow are skipped."""
        return self.mode == "lifetime" or self.warp or self.require_flow

    @property
    def span_us(self) -> float:
        """µs, the longest ``T - t_i`` at which an event can still be drawn."""
        return self.max_lifetime_s * 1e6 if self.mode == "lifetime" else float(self.window_us)


@dataclasses.dataclass(frozen=True, eq=False)
class EventImage:
    """An event image at ``t_us`` (µs, the stream's time base).

    ``image``: float32 ``(height, width)``; ``n_drawn``: events drawn (inside the sensor);
    ``n_no_flow``: events in the time span (``0 <= T - t_i <=`` ``max_lifetime_s`` or
    ``window_us``) skipped because they have no valid flow where it was needed; ``n_outside``:
    events selected but warped off the sensor.
    """

    image: np.ndarray
    t_us: int
    n_drawn: int
    n_no_flow: int
    n_outside: int


# -- kernel -------------------------------------------------------------------------------------
@njit
def _splat_kernel(t, x, y, p, vx, vy, life_us, flow_ok, t_query, lifetime_mode, span_us,
                  need_flow, warp, polarity, bilinear, image, counts):
    """Add the selected events of one stream slice to ``image`` (float64, (h, w)).

    ``t`` int64 µs; ``x``, ``y`` uint16; ``p`` int8; ``vx``, ``vy`` float64 px/s; ``life_us``
    float64 µs (already clipped); ``flow_ok`` bool; ``t_query`` int64 µs; ``span_us`` float64:
    ``max_lifetime`` (lifetime mode) or the window (µs). ``counts`` int64[3]: drawn, no flow,
    outside (incremented).
    """
    h, w = image.shape
    for i in range(t.shape[0]):
        dt_us = t_query - t[i]
        if dt_us < 0 or float(dt_us) > span_us:
            continue
        if need_flow and not flow_ok[i]:
            counts[C_NO_FLOW] += 1
            continue
        if lifetime_mode and float(dt_us) > life_us[i]:
            continue
        weight = float(p[i]) if polarity else 1.0
        if not warp:
            image[y[i], x[i]] += weight
            counts[C_DRAWN] += 1
            continue
        dt_s = dt_us * 1e-6
        xw = x[i] + vx[i] * dt_s
        yw = y[i] + vy[i] * dt_s
        if not (xw >= -0.5 and xw < w - 0.5 and yw >= -0.5 and yw < h - 0.5):
            counts[C_OUTSIDE] += 1
            continue
        counts[C_DRAWN] += 1
        if not bilinear:
            image[int(math.floor(yw + 0.5)), int(math.floor(xw + 0.5))] += weight
            continue
        x0 = math.floor(xw)
        y0 = math.floor(yw)
        fx = xw - x0
        fy = yw - y0
        ix = int(x0)
        iy = int(y0)
        for oy in range(2):
            wy = fy if oy else 1.0 - fy
            yy = iy + oy
            if yy < 0 or yy >= h or wy == 0.0:
                continue
            for ox in range(2):
                wx = fx if ox else 1.0 - fx
                xx = ix + ox
                if xx < 0 or xx >= w or wx == 0.0:
                    continue
                image[yy, xx] += weight * (wy * wx)


# -- input checks -------------------------------------------------------------------------------
def _flow_arrays(events: EventArray, vx, vy, lifetime_s, valid, opts: EventImageOptions):
    """float64 vx, vy, clipped lifetime in µs, and the bool "flow usable" mask (new arrays)."""
    n = len(events)
    given = [a is not None for a in (vx, vy, lifetime_s, valid)]
    if not any(given):
        if opts.needs_flow:
            raise ConfigError(f"event images in mode {opts.mode!r} with warp={opts.warp}, "
                              f"require_flow={opts.require_flow} need vx, vy, lifetime_s, valid")
        zero = np.zeros(n, np.float64)
        return zero, zero, zero, np.zeros(n, np.bool_)
    if not all(given):
        raise ConfigError("give all of vx, vy, lifetime_s, valid or none of them")
    out = []
    for name, a in (("vx", vx), ("vy", vy), ("lifetime_s", lifetime_s), ("valid", valid)):
        a = np.asarray(a)
        if a.ndim != 1 or len(a) != n:
            raise ConfigError(f"{name} has shape {a.shape}, expected ({n},) like the events")
        out.append(a)
    fvx, fvy, life = (np.asarray(a, np.float64) for a in out[:3])
    ok = (out[3].astype(np.bool_) & np.isfinite(fvx) & np.isfinite(fvy) & np.isfinite(life)
          & (life > 0))
    if opts.mode == "lifetime":
        life_us = np.where(ok, np.minimum(life, opts.max_lifetime_s) * 1e6, 0.0)
    else:
        life_us = np.zeros(n, np.float64)
    return (np.where(ok, fvx, 0.0), np.where(ok, fvy, 0.0), life_us, ok)


def _query_time(t_us) -> int:
    if (isinstance(t_us, (bool, np.bool_)) or not isinstance(t_us, (int, np.integer))
            or not -2**62 < int(t_us) < 2**62):
        raise ConfigError(f"query time must be an integer number of microseconds (|T| < 2^62), "
                          f"got {t_us!r}")
    return int(t_us)


def _draw(opts: EventImageOptions, width: int, height: int, t, x, y, p, vx, vy, life_us, ok,
          t_query: int) -> EventImage:
    image = np.zeros((height, width), np.float64)
    counts = np.zeros(3, np.int64)
    if len(t):
        _splat_kernel(t, x, y, p, vx, vy, life_us, ok, np.int64(t_query),
                      opts.mode == "lifetime", float(opts.span_us), opts.needs_flow, opts.warp,
                      opts.variant == "polarity", opts.splat == "bilinear", image, counts)
    return EventImage(image.astype(np.float32), t_query, int(counts[C_DRAWN]),
                      int(counts[C_NO_FLOW]), int(counts[C_OUTSIDE]))


# -- public, in memory --------------------------------------------------------------------------
def event_images(events: EventArray, vx, vy, lifetime_s, valid, query_times_us,
                 options: EventImageOptions | None = None) -> list[EventImage]:
    """Event images of ``events`` (a time-ordered stream) at each query time (µs).

    ``vx``, ``vy``: px/s, ``lifetime_s``: s, ``valid``: bool, one per event (a
    :class:`pcaflow.flow.result.FlowResult`'s columns); all four may be ``None`` in window mode
    without warping or ``require_flow``. Events with ``valid`` False, or non-finite or
    non-positive flow / lifetime, have no usable flow.

    :raises ConfigError: bad options, array lengths or query times. :raises EventFileError:
      ``event #i`` out of time order or off the sensor.
    """
    opts = (options if options is not None else EventImageOptions()).validate()
    check_events(events, events.width, events.height, np.iinfo(np.int64).min, 0)
    fvx, fvy, life_us, ok = _flow_arrays(events, vx, vy, lifetime_s, valid, opts)
    span = int(math.ceil(opts.span_us)) + 1
    out = []
    for tq in query_times_us:
        tq = _query_time(tq)
        lo = int(np.searchsorted(events.t, tq - span, side="left"))
        hi = int(np.searchsorted(events.t, tq, side="right"))
        s = slice(lo, hi)
        out.append(_draw(opts, events.width, events.height, events.t[s], events.x[s],
                         events.y[s], events.p[s], fvx[s], fvy[s], life_us[s], ok[s], tq))
    return out


def event_image(events: EventArray, vx, vy, lifetime_s, valid, t_us: int,
                options: EventImageOptions | None = None) -> EventImage:
    """The event image of ``events`` at ``t_us`` (µs): :func:`event_images` at one time."""
    return event_images(events, vx, vy, lifetime_s, valid, [t_us], options)[0]


def last_events_image(events: EventArray, vx, vy, lifetime_s, valid, t_us: int, n_events: int,
                      options: EventImageOptions | None = None) -> EventImage:
    """The image of the ``n_events`` most recent events with ``t_i <= t_us`` that have valid
    flow (all of them if fewer), drawn as a window of unlimited length with ``options``'s
    ``warp``, ``variant`` and ``splat``: a fixed-*count* window, for comparing images at equal
    event counts."""
    opts = (options if options is not None else EventImageOptions()).validate()
    opts = dataclasses.replace(opts, mode="window", require_flow=True, window_us=10**12)
    check_events(events, events.width, events.height, np.iinfo(np.int64).min, 0)
    if isinstance(n_events, bool) or not isinstance(n_events, (int, np.integer)) or n_events < 0:
        raise ConfigError(f"n_events must be an integer >= 0, got {n_events!r}")
    tq = _query_time(t_us)
    fvx, fvy, life_us, ok = _flow_arrays(events, vx, vy, lifetime_s, valid, opts)
    hi = int(np.searchsorted(events.t, tq, side="right"))
    idx = np.flatnonzero(ok[:hi])[max(0, int(np.count_nonzero(ok[:hi])) - int(n_events)):]
    return _draw(opts, events.width, events.height, events.t[idx], events.x[idx], events.y[idx],
                 events.p[idx], fvx[idx], fvy[idx], life_us[idx], ok[idx], tq)


# -- public, streaming --------------------------------------------------------------------------
class LifetimeImageBuilder:
    """Event images at many query times over a long stream, chunk by chunk, in bounded memory.

    Call :meth:`add` with consecutive chunks of the stream (events in time order, with their
    flow) and :meth:`image_at` with non-decreasing query times. ``image_at(T)`` draws from the
    events added so far with ``t_i <= T``; it equals :func:`event_image` on the whole stream
    provided every event with ``t_i <= T`` was added before it (adding an event at or before an
    earlier query time raises). After ``image_at(T)`` the builder keeps only the events that can
    still be drawn at a later query time: valid ones with ``T - t_i <= tau_i`` (lifetime mode) or
    all with ``T - t_i <= window_us`` (window mode), plus, for the ``n_no_flow`` count, events
    without flow with ``T - t_i <= max_lifetime_s``. Memory is thus the events added since the
    last query plus at most ``max_lifetime_s`` (or ``window_us``) of stream before it.
    """

    def __init__(self, width: int, height: int, options: EventImageOptions | None = None):
        if not (0 < int(width) <= 65535 and 0 < int(height) <= 65535):
            raise ConfigError(f"sensor size {width}x{height} is invalid")
        self.width, self.height = int(width), int(height)
        self.options = (options if options is not None else EventImageOptions()).validate()
        self.reset()

    def reset(self) -> None:
        """Forget the stream."""
        self._buf = self._empty()
        self._t_last = np.iinfo(np.int64).min
        self._t_query: int | None = None
        #: events added so far, and of those the ones without usable flow (where flow is needed)
        self.n_added = 0
        self.n_no_flow_added = 0

    @property
    def n_buffered(self) -> int:
        """Events currently held."""
        return len(self._buf[0])

    def add(self, events: EventArray, vx=None, vy=None, lifetime_s=None, valid=None) -> None:
        """Append the next chunk of the stream with its per-event flow (px/s), lifetime (s) and
        validity (see :func:`event_images`).

        :raises ConfigError: sensor size or array lengths differ. :raises EventFileError:
          ``event #i`` (stream index) out of time order, off the sensor, or at or before a query
          time already answered.
        """
        check_events(events, self.width, self.height, self._t_last, self.n_added)
        opts = self.options
        fvx, fvy, life_us, ok = _flow_arrays(events, vx, vy, lifetime_s, valid, opts)
        if len(events) and self._t_query is not None and events.t[0] <= self._t_query:
            raise EventFileError(None, f"event at {int(events.t[0])} us added after "
                                 f"image_at({self._t_query}): add every event with t <= T before "
                                 f"asking for the image at T", position=f"event #{self.n_added}")
        if len(events):
            self._t_last = int(events.t[-1])
        self.n_added += len(events)
        if opts.needs_flow:
            self.n_no_flow_added += int(np.count_nonzero(~ok))
        new = (events.t, events.x, events.y, events.p, fvx, fvy, life_us, ok)
        self._buf = tuple(np.concatenate([a, b]) for a, b in zip(self._buf, new))
        if self._t_query is not None:
            self._prune(self._t_query)

    def image_at(self, t_us: int) -> EventImage:
        """The event image at ``t_us`` (µs); query times must not decrease.

        :raises ConfigError: ``t_us`` is earlier than the previous query time.
        """
        tq = _query_time(t_us)
        if self._t_query is not None and tq < self._t_query:
            raise ConfigError(f"query time {tq} us is earlier than the previous one "
                              f"{self._t_query} us: query times must not decrease")
        self._t_query = tq
        self._prune(tq)
        return _draw(self.options, self.width, self.height, *self._buf, tq)

    def _empty(self):
        return (np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.uint16),
                np.empty(0, np.int8), np.empty(0, np.float64), np.empty(0, np.float64),
                np.empty(0, np.float64), np.empty(0, np.bool_))

    def _prune(self, horizon_us: int) -> None:
        """Drop events that cannot be drawn or counted at any query time >= ``horizon_us``."""
        t, life_us, ok = self._buf[0], self._buf[6], self._buf[7]
        if not len(t):
            return
        age = (horizon_us - t).astype(np.float64)
        opts = self.options
        keep = age <= opts.span_us
        if opts.mode == "lifetime":
            keep &= ~ok | (age <= life_us)
        if not keep.all():
            self._buf = tuple(a[keep] for a in self._buf)


class KeyframeSnapshots:
    """Lifetime-sharpened event images at a few keyframes spread over a VO run of unknown
    length, in bounded memory: the images of a report's per-window view.

    Feed it the flow chunks (:meth:`add`, stream order) and the windows as the front-end solves
    them (:meth:`window`, ``k`` increasing, ``t_end_us`` the window's exclusive end). It keeps the
    image at the end of every ``stride``-th window, the stride doubling whenever more than
    ``max_images`` are held, so the kept windows are evenly spaced (every ``stride``-th from
    window 0) and at most ``max_images`` (more than ``max_images / 2`` once ``stride > 1``).
    Only the chunks that can still be drawn (events within ``options.span_us`` before the last
    window's end) are held, and an image is drawn only when it is kept, so the cost is a few images per run.
    Each image equals :func:`event_image` of the whole stream at ``t_end_us - 1``.
    """

    def __init__(self, max_images: int = 6, options: EventImageOptions | None = None):
        if isinstance(max_images, bool) or not isinstance(max_images, int) or max_images < 1:
            raise ConfigError(f"max_images must be an integer >= 1, got {max_images!r}")
        self.max_images = max_images
        self.options = (options if options is not None else EventImageOptions()).validate()
        self.stride = 1
        self._chunks: list = []
        self._t_seen = np.iinfo(np.int64).min // 2
        #: kept images by window index: k -> EventImage
        self.images: dict[int, EventImage] = {}

    def add(self, chunk) -> None:
        """The next :class:`~pcaflow.flow.chunk.FlowChunk` of the stream."""
        if len(chunk):
            self._chunks.append(chunk)
            self._prune()

    def _prune(self) -> None:
        # later windows end after the last one seen: events older than its end minus the
        # image span can no longer be drawn
        while self._chunks and int(self._chunks[0].events.t[-1]) < self._t_seen - self.options.span_us - 1:
            self._chunks.pop(0)

    def window(self, k: int, t_end_us: int) -> None:
        """Window ``k`` ends at ``t_end_us`` (exclusive): draw it if its index is kept. Every
        event before ``t_end_us`` must have been added."""
        self._t_seen = max(self._t_seen, int(t_end_us) - 1)
        if k % self.stride == 0 and self._chunks:
            # only the events an image at t_q can draw (those event_images selects: t_q - span
            # <= t <= t_q), not whole held chunks: concatenating and checking them cost a
            # fifth of a VO run (2 s of simulated 6-DoF, 19 images)
            t_q = int(t_end_us) - 1
            span = int(math.ceil(self.options.span_us)) + 1
            ev, vx, vy, life, valid = [], [], [], [], []
            for c in self._chunks:
                lo = int(np.searchsorted(c.events.t, t_q - span, side="left"))
                hi = int(np.searchsorted(c.events.t, t_q, side="right"))
                if hi > lo or not ev:
                    f = c.flow
                    ev.append(c.events[lo:hi])
                    vx.append(f.vx[lo:hi])
                    vy.append(f.vy[lo:hi])
                    life.append(f.lifetime_s[lo:hi])
                    valid.append(f.valid[lo:hi])
            self.images[k] = event_image(EventArray.concatenate(ev), np.concatenate(vx),
                                         np.concatenate(vy), np.concatenate(life),
                                         np.concatenate(valid), t_q, self.options)
            while len(self.images) > self.max_images:
                self.stride *= 2
                self.images = {j: im for j, im in self.images.items() if j % self.stride == 0}
        self._prune()
