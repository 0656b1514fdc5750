"""Options of the PCA flow pipeline (paper §4), one frozen dataclass per component.

Every default is documented with its unit and, where the paper gives no value, the measurement
that chose it (see ``docs/algorithms.md``). Each class has :meth:`validate`, called by the
components that use it, which raises :class:`~pcaflow.errors.ConfigError` for values out of range.
"""

from __future__ import annotations

import dataclasses
import math

from pcaflow.errors import ConfigError


def _require(ok: bool, name: str, value, expected: str) -> None:
    if not ok:
        raise ConfigError(f"option {name}={value!r} is invalid: expected {expected}")


@dataclasses.dataclass(frozen=True)
class RefractoryOptions:
    """Refractory filter (§4.1), applied to each pixel and polarity.

    An event is dropped if the same pixel already emitted an event that passed this filter less
    than ``same_polarity_us`` earlier with the same polarity, or less than
    ``opposite_polarity_us`` earlier with the opposite polarity. Defaults: the paper's 20 ms / 1 ms.
    """

    enabled: bool = True
    same_polarity_us: int = 20_000      #: µs (paper: 20 ms)
    opposite_polarity_us: int = 1_000   #: µs (paper: 1 ms)

    def validate(self) -> "RefractoryOptions":
        for name in ("same_polarity_us", "opposite_polarity_us"):
            v = getattr(self, name)
            _require(isinstance(v, int) and 0 <= v <= 10**12, f"refractory.{name}", v,
                     "an integer number of microseconds >= 0")
        return self


@dataclasses.dataclass(frozen=True)
class ActivityOptions:
    """Adaptive activity filter (§4.1, eqs. (3)-(4)), same polarity only.

    An event is kept if at least ``min_neighbours`` of its 8 neighbours emitted an event (that
    passed the refractory filter) within the adaptive support time ``T_f`` before it.

    ``f_e`` is the event rate over the whole sensor (both polarities, all input events),
    smoothed exponentially in event time with time constant ``rate_tau_us``:
    ``r <- r * exp(-dt / tau) + 1 / tau`` at each event (``dt``: time since the previous event),
    in events/s, and expressed for a 240 x 180 reference sensor: ``f_e = r * 43200 / (width *
    height)`` (the rate bounds below are for that sensor size).
    Eq. (3) ``alpha = k / ln f_e`` and eq. (4) map ``alpha`` linearly onto ``[T_min, T_max]``.
    The paper gives ``alpha_min``, ``alpha_max`` only as symbols; we express them through the rates
    at which ``T_f`` reaches its bounds, ``alpha_min = k / ln(rate_high_hz)`` and
    ``alpha_max = k / ln(rate_low_hz)``, so that ``f_e >= rate_high_hz`` gives ``T_min`` and
    ``f_e = rate_low_hz`` gives ``T_max``. With that parametrization ``k`` cancels from eq. (4)
    exactly, so it is not an option.

    Below ``rate_low_hz`` the same linear map in ``alpha`` goes on from ``T_max`` to
    ``t_slow_us`` at ``rate_slow_hz`` (constant below): a slow scene fires few events, and its
    neighbours fire a lifetime apart, longer than 80 ms below ~20 px/s (an edge at 5 px/s with
    one event per pixel per passage, 3.6 k events/s: T_f = 560 ms, 90 % of its events get
    flow, 0 % with T_f capped at 80 ms). At the rates of the real recordings (30 k to several M
    events/s) nothing changes. A pixel's background activity of 0.1 / 0.5 Hz leaves a noise
    event with 3 of 8 neighbours in 560 ms with probability 0.8 % / 32 %.

    ``T_f`` comes from a sample of the rate, not from the rate each event leaves behind: the
    rate just before the first event of each ``rate_sample_us`` of time (bins aligned to t =
    0), the lower of the current bin's sample and the previous one's. A burst shorter than
    that (events sharing a coarse clock's tick, a readout burst, the column of an edge parallel
    to the pixel grid firing within its pixels' latency jitter) would otherwise raise the rate
    within itself and shorten ``T_f`` for its own later members, in whatever order the camera
    sent them (docs/algorithms.md).
    """

    enabled: bool = True
    min_neighbours: int = 3           #: of the 8 neighbours (paper: 3)
    t_min_us: int = 10_000            #: µs, support time at high event rates
    t_max_us: int = 80_000            #: µs, support time at low event rates
    rate_low_hz: float = 3.0e4        #: f_e (events/s, 240x180 sensor) at which T_f = t_max_us
    rate_high_hz: float = 1.0e7       #: f_e (events/s, 240x180 sensor) at which T_f = t_min_us
    rate_tau_us: int = 10_000         #: µs, time constant of the event-rate smoothing
    t_slow_us: int = 1_000_000        #: µs, support time at very low event rates
    rate_slow_hz: float = 1.0e3       #: f_e (events/s, 240x180 sensor) at which T_f = t_slow_us
    rate_sample_us: int = 1_000       #: µs, bins of time at whose first event the rate is sampled

    def longest_support_us(self) -> int:
        """The longest support time T_f (µs) the filter may use (at the lowest rates)."""
        return self.t_slow_us

    def validate(self) -> "ActivityOptions":
        _require(isinstance(self.min_neighbours, int) and 0 <= self.min_neighbours <= 8,
                 "activity.min_neighbours", self.min_neighbours, "an integer in 0..8")
        _require(isinstance(self.t_min_us, int) and self.t_min_us >= 0, "activity.t_min_us",
                 self.t_min_us, "an integer number of microseconds >= 0")
        _require(isinstance(self.t_max_us, int) and self.t_max_us >= self.t_min_us,
                 "activity.t_max_us", self.t_max_us, f"an integer >= t_min_us={self.t_min_us}")
        _require(math.isfinite(self.rate_low_hz) and self.rate_low_hz > 1.0,
                 "activity.rate_low_hz", self.rate_low_hz, "a rate > 1 event/s")
        _require(math.isfinite(self.rate_high_hz) and self.rate_high_hz > self.rate_low_hz,
                 "activity.rate_high_hz", self.rate_high_hz,
                 f"a rate > rate_low_hz={self.rate_low_hz}")
        _require(isinstance(self.rate_tau_us, int) and self.rate_tau_us > 0,
                 "activity.rate_tau_us", self.rate_tau_us, "an integer number of microseconds > 0")
        _require(isinstance(self.t_slow_us, int) and self.t_slow_us >= self.t_max_us,
                 "activity.t_slow_us", self.t_slow_us, f"an integer >= t_max_us={self.t_max_us}")
        _require(isinstance(self.rate_sample_us, int) and self.rate_sample_us >= 1,
                 "activity.rate_sample_us", self.rate_sample_us,
                 "an integer number of microseconds >= 1")
        _require(math.isfinite(self.rate_slow_hz) and 1.0 < self.rate_slow_hz < self.rate_low_hz,
                 "activity.rate_slow_hz", self.rate_slow_hz,
                 f"a rate in (1, rate_low_hz={self.rate_low_hz}) events/s")
        return self


@dataclasses.dataclass(frozen=True)
class PcaFlowOptions:
    """PCA plane fit on the surface of active events (§4.2, Algorithm 1, eqs. (5)-(12)).

    The neighbourhood is ``neighbourhood x neighbourhood`` pixels centred on the event, of the
    event's polarity; a pixel takes part if its latest accepted event is at most ``max_age_us``
    older than the event. Time differences are multiplied by ``time_scale_px_s`` (pixels per
    second) before the PCA, so that the fit treats ``time_scale_px_s * dt`` like a pixel
    coordinate; ``0`` selects an adaptive scale per neighbourhood,
    ``sqrt((s_xx + s_yy) / (2 s_tt))`` from the centred sums, which gives time the spread of the
    pixel coordinates and makes the result independent of the time unit.

    Consensus (eqs. (8)-(10)): with the plane through the event under test and the PCA normal, a
    neighbour is an outlier when ``|t_est - t|`` exceeds ``delta = max(inlier_px * lifetime,
    inlier_min_us)``, i.e. when it is more than ``inlier_px`` pixels off the plane along the flow
    direction (or ``inlier_min_us`` in time, to tolerate timestamp jitter at high speed). The
    plane is rejected if the inliers are fewer than ``(1 - outlier_ratio) * max(m, n^2 / 2)``,
    where ``m`` is the number of active events in the neighbourhood and ``n^2 / 2`` the number a
    straight edge through the centre provides.

    Additions to the paper (measured on the simulator, checkerboard and shapes, translation and
    rotation, seeds 0 and 1, 1 s, against the normal flow; see ``docs/algorithms.md``):

    * planarity test (on by default): the plane is rejected (``PLANE_REJECTED``) when
      ``l_min / l_mid``, the ratio of the two smallest eigenvalues of the scaled scatter matrix,
      exceeds the limit ``max(max_eigen_ratio, k q)``: corners and X-junctions, where two edges
      of different orientation share the window, give a thick cloud that the consensus of eq.
      (10) with ``delta = 1 px`` still accepts. ``q`` is the lower quartile
      (``eigen_ratio_quantile``) of the ratios of the last ``eigen_ratio_window`` fits and
      ``k = eigen_ratio_factor`` (3): a recording whose edges are all thickened by timestamp
      noise and repeated firing (the real IMU_translBoxes: median ratio 0.31) raises the limit
      to its own noise, where a fixed limit would reject every plane; on the simulator and the
      sharp ECD scenes ``k q`` stays below the floor ``max_eigen_ratio`` (0.02) nearly always.
      With the refresh and the refit below, on sequences not used to choose them (1 s, pca,
      mean AAE against the normal flow, the paper's Algorithm 1 -> the defaults):
      checkerboard rotation seed 11 5.41 -> 1.06 deg, shapes 6-DoF seed 12 4.61 -> 2.42,
      DAVIS240C-preset cards translation seed 13 9.48 -> 1.67, DAVIS240C-preset boxes 6-DoF
      seed 14 7.44 -> 1.75; the real ECD shapes_rotation window against the mocap's motion
      field, median relative speed error 0.104 -> 0.073 at coverage 0.177 -> 0.125
      (docs/algorithms.md). ``max_eigen_ratio = 1`` turns the test off,
      ``eigen_ratio_factor = 0`` fixes the limit.
    * ``refit_inliers`` (on by default): the flow is that of a second PCA on the consensus
      inliers only (the paper uses the first fit). With the refresh-free surface it keeps the
      real speeds unbiased: median speed ratio against the mocap on the ECD window 0.979, 1.106
      without the refit.
    * ``surface_refresh_us`` (40 ms by default): an event that passed both filters less than
      this after its pixel's previous accepted event (same polarity) continues that edge
      passage (the contrast crossing of a slow, blurred edge spans several thresholds, and the
      pixel fires again once the 20 ms refractory period is over): the surface keeps the
      passage's first event (the edge's arrival) and the event gets no flow
      (``FILTERED_REFRACTORY``). A passage lasts as long as the pixel keeps firing with gaps
      below this, however slow the edge; must exceed the refractory period to have any effect.
      Without it the surface holds a burst's latest event and the planarity test rejects those
      planes: the 12 ms stripe of the real ``stripes.mat`` keeps 16 266 instead of 28 702
      estimates in its 10-14.5 ms band, the simulated one 936 of 56 387 (1 s, seed 0). A slow
      checkerboard translation (``--speed-scale 0.2``, median normal speed 16 px/s, seed 0):
      median speed ratio 1.00 (no refresh: 1.81). What it moves: the fullest 0.1 ms bin of the
      real 12 ms stripe, 11.45 -> 11.35 ms (docs/algorithms.md).
    * ``horizon_lifetimes`` k, ``min_horizon_us``, ``max_horizon_us``: the horizon follows the
      local speed. The final fit uses the events at most ``h = clamp(k / |v|, min_horizon_us,
      max_horizon_us)`` old, ``v`` from the first fit over ``max_age_us`` (or over 2, 4, ...
      times that, at most ``max_horizon_us``, where ``max_age_us`` holds too few events: an
      edge slower than the window can cross in ``max_age_us``). With k = 4 and the 50 ms floor, edges faster than
      80 px/s keep the fixed 50 ms horizon (so the stripes' 6 / 12 ms lifetimes, 167 / 83 px/s,
      are unchanged) and slower ones get 4 lifetimes, up to 1 s. Measured with the defaults on
      jAER-benchmark-like scenes (one event per pixel per passage): an edge at 20 px/s on a
      50 ms clock 0 % -> 94 % of events with flow (median relative error 0.000), an edge at
      5 px/s 0 % -> 90 % (with the activity filter's slow support time), a bar rotating at
      <= 10 px/s on a 100 ms clock 0 % -> 89 % (0.063); a slow checkerboard translation
      (16 px/s median) coverage 0.074 -> 0.362, median speed ratio 1.81 -> 1.25; the 6-DoF
      checkerboard (seed 0) coverage 0.179 -> 0.183, AAE 5.83 -> 6.09 deg (the new estimates
      are the slow edges'). k = 2.5 / 3 / 6: the slow translation's speed ratio 1.38 / 1.33 /
      1.20, the 6-DoF AAE 5.96 / 6.02 / 6.08 deg. 0 turns it off (the fixed ``max_age_us``).
    """

    neighbourhood: int = 7            #: n, odd, 3..15 (paper: 7)
    max_age_us: int = 50_000          #: µs, time horizon of the neighbourhood
    time_scale_px_s: float = 0.0      #: px/s; 0 = adaptive per neighbourhood
    inlier_px: float = 1.0            #: δ in pixels along the flow direction
    inlier_min_us: int = 500          #: µs, lower bound of δ
    outlier_ratio: float = 0.5        #: ε, accepted ratio of outliers
    max_speed_px_s: float = 1.0e5     #: px/s, faster planes are DEGENERATE (t nearly constant)
    min_speed_px_s: float = 1.0       #: px/s, slower planes are DEGENERATE (infinite lifetime)
    horizon_lifetimes: float = 4.0    #: k: final fit over age <= k lifetimes (0 = off)
    min_horizon_us: int = 50_000      #: µs, lower bound of that horizon
    max_horizon_us: int = 1_000_000   #: µs, upper bound of that horizon
    max_eigen_ratio: float = 0.02     #: planarity: the floor of the limit on l_min / l_mid (1 = off)
    eigen_ratio_factor: float = 3.0   #: k: reject above max(max_eigen_ratio, k q); 0 = fixed
    eigen_ratio_quantile: float = 0.25  #: q is this quantile of the recent fits' ratios
    eigen_ratio_window: int = 1000    #: number of recent fits whose ratios q is taken over
    refit_inliers: bool = True        #: refit the plane on the consensus inliers
    surface_refresh_us: int = 40_000  #: µs, keep a burst's first event on the surface (0 = off)

    def longest_age_us(self) -> int:
        """The oldest surface time (µs before an event) a fit may read."""
        if self.horizon_lifetimes > 0:
            return max(self.max_age_us, self.max_horizon_us)
        return self.max_age_us

    def validate(self) -> "PcaFlowOptions":
        n = self.neighbourhood
        _require(isinstance(n, int) and n % 2 == 1 and 3 <= n <= 15, "pca.neighbourhood", n,
                 "an odd integer in 3..15")
        _require(isinstance(self.max_age_us, int) and 0 < self.max_age_us <= 10_000_000,
                 "pca.max_age_us", self.max_age_us, "an integer number of microseconds in 1..1e7")
        _require(math.isfinite(self.time_scale_px_s) and self.time_scale_px_s >= 0,
                 "pca.time_scale_px_s", self.time_scale_px_s, "a scale >= 0 px/s (0 = adaptive)")
        _require(math.isfinite(self.inlier_px) and self.inlier_px > 0, "pca.inlier_px",
                 self.inlier_px, "a distance > 0 px")
        _require(isinstance(self.inlier_min_us, int) and self.inlier_min_us >= 0,
                 "pca.inlier_min_us", self.inlier_min_us, "an integer number of microseconds >= 0")
        _require(0.0 <= self.outlier_ratio < 1.0, "pca.outlier_ratio", self.outlier_ratio,
                 "a ratio in [0, 1)")
        _require(0 < self.min_speed_px_s < self.max_speed_px_s < math.inf, "pca.min/max_speed_px_s",
                 (self.min_speed_px_s, self.max_speed_px_s), "0 < min_speed < max_speed < inf")
        _require(math.isfinite(self.horizon_lifetimes) and self.horizon_lifetimes >= 0,
                 "pca.horizon_lifetimes", self.horizon_lifetimes, "a number of lifetimes >= 0")
        _require(isinstance(self.min_horizon_us, int) and self.min_horizon_us >= 0,
                 "pca.min_horizon_us", self.min_horizon_us, "an integer number of microseconds >= 0")
        _require(isinstance(self.max_horizon_us, int) and self.min_horizon_us <= self.max_horizon_us
                 <= 100_000_000, "pca.max_horizon_us", self.max_horizon_us,
                 f"an integer number of microseconds in min_horizon_us={self.min_horizon_us}..1e8")
        _require(0.0 < self.max_eigen_ratio <= 1.0, "pca.max_eigen_ratio", self.max_eigen_ratio,
                 "a ratio in (0, 1]")
        _require(math.isfinite(self.eigen_ratio_factor) and 0.0 <= self.eigen_ratio_factor <= 100.0,
                 "pca.eigen_ratio_factor", self.eigen_ratio_factor, "a factor in 0..100 (0 = off)")
        _require(math.isfinite(self.eigen_ratio_quantile) and 0.0 < self.eigen_ratio_quantile
                 <= 1.0, "pca.eigen_ratio_quantile", self.eigen_ratio_quantile,
                 "a quantile in (0, 1]")
        _require(isinstance(self.eigen_ratio_window, int) and 1 <= self.eigen_ratio_window
                 <= 1_000_000, "pca.eigen_ratio_window", self.eigen_ratio_window,
                 "an integer number of fits in 1..1e6")
        _require(isinstance(self.refit_inliers, bool), "pca.refit_inliers", self.refit_inliers,
                 "a bool")
        _require(isinstance(self.surface_refresh_us, int) and 0 <= self.surface_refresh_us
                 <= 10_000_000, "pca.surface_refresh_us", self.surface_refresh_us,
                 "an integer number of microseconds in 0..1e7 (0 = off)")
        return self


#: The paper's Algorithm 1 as printed: no planarity test, the flow of the first fit, the latest
#: event of every pixel on the surface (the ``-paper`` rows of ``pcaflow flow-eval``).
PAPER_PCA = {"pca": {"max_eigen_ratio": 1.0, "refit_inliers": False, "surface_refresh_us": 0}}


@dataclasses.dataclass(frozen=True)
class WeightedOptions:
    """Weighted regularization, "active flow" (§4.3, eq. (13), Algorithm 2).

    The regularized flow of an event is ``sum_i w_i v_i / sum_i w_i`` over the stored flows ``v_i``
    of the ``neighbourhood x neighbourhood`` pixels (same polarity, the event's own new estimate
    included) that are at most ``max_age_us`` old, with ``w_i = 1 / max(t - t_i, min_dt_us)``:
    the inverse time difference, bounded for ``t - t_i = 0`` (the own estimate and neighbours on
    the same wavefront). The buffer stores raw PCA flows (not regularized ones).
    ``fill_invalid``: give events whose own PCA failed the weighted flow of their neighbours
    (``NO_REGULARIZATION_SUPPORT`` if there is none) instead of no flow.
    """

    neighbourhood: int = 5            #: paper: 5x5 for a 7x7 PCA neighbourhood
    min_dt_us: int = 1_000            #: µs, lower bound of the time difference in the weights
    max_age_us: int = 50_000          #: µs, older stored flows are ignored
    fill_invalid: bool = False
    #: The orientation weight ``max(cos, 0)^k`` (the angle between a stored flow and the event's
    #: own PCA flow) multiplies the time weight; 0 = off, the paper. Measured (checkerboard, 1 s,
    #: seed 0, against normal flow), translation / rotation AAE: k = 0: 6.71 / 6.32 deg; 16:
    #: 5.84 / -; 32: 5.70 / 5.50; 64: 5.65 / 5.43; 128: 5.67 / 5.42 (pca: 5.87 / 5.52); stripes
    #: lifetimes unchanged. Off by default to keep the paper's eq. (13); flow-eval reports k = 64.
    orientation_power: float = 0.0    #: k of an orientation weight max(cos, 0)^k (0 = off, paper)

    def validate(self) -> "WeightedOptions":
        n = self.neighbourhood
        _require(isinstance(n, int) and n % 2 == 1 and 1 <= n <= 15, "weighted.neighbourhood", n,
                 "an odd integer in 1..15")
        _require(isinstance(self.min_dt_us, int) and self.min_dt_us > 0, "weighted.min_dt_us",
                 self.min_dt_us, "an integer number of microseconds > 0")
        _require(isinstance(self.max_age_us, int) and self.max_age_us > 0, "weighted.max_age_us",
                 self.max_age_us, "an integer number of microseconds > 0")
        _require(math.isfinite(self.orientation_power) and self.orientation_power >= 0,
                 "weighted.orientation_power", self.orientation_power, "an exponent >= 0")
        return self


@dataclasses.dataclass(frozen=True)
class LevelsOptions:
    """Multi-level regularization (§4.3, Algorithm 2): PCA flow from several neighbourhood
    sizes, averaged over the levels whose plane was accepted; the event is valid if at least
    ``min_valid_levels`` levels are (``None``: a majority, 2 of 3). The other PCA options (age,
    consensus, scale) are shared; ``pca.neighbourhood`` is not used.
    """

    sizes: tuple[int, ...] = (5, 7, 9)   #: paper: three levels 5x5, 7x7, 9x9
    min_valid_levels: int | None = None

    def __post_init__(self):
        if isinstance(self.sizes, list):          # e.g. read from TOML
            object.__setattr__(self, "sizes", tuple(self.sizes))

    def required_levels(self) -> int:
        """Levels that must be accepted for a valid event."""
        if self.min_valid_levels is None:
            return len(self.sizes) // 2 + 1
        return self.min_valid_levels

    def validate(self) -> "LevelsOptions":
        _require(isinstance(self.sizes, tuple) and 1 <= len(self.sizes) <= 8 and all(
            isinstance(n, int) and n % 2 == 1 and 3 <= n <= 15 for n in self.sizes),
            "levels.sizes", self.sizes, "a tuple of 1..8 odd integers in 3..15")
        _require(self.min_valid_levels is None or (isinstance(self.min_valid_levels, int) and
                 1 <= self.min_valid_levels <= len(self.sizes)), "levels.min_valid_levels",
                 self.min_valid_levels, f"None or an integer in 1..{len(self.sizes)}")
        return self
