"""Refractory + adaptive activity filter (paper §4.1): semantics, kernel vs reference, chunking,
noise rejection, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from naive_flow import merge, moving_edges, naive_filter, uniform_noise
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError, EventFileError
from pcaflow.flow.filters import EventFilter
from pcaflow.flow.options import ActivityOptions, RefractoryOptions
from pcaflow.flow.result import Reason

OFF = ActivityOptions(enabled=False)


def events(rows, width=16, height=16):
    """EventArray from rows (t_us, x, y, p)."""
    t, x, y, p = np.array(rows, dtype=np.int64).T
    return EventArray.from_arrays(t, x, y, p, width, height)


# ------------------------------------------------------------------------------- refractory
def test_refractory_same_and_opposite_polarity():
    ev = events([(1_000_000, 5, 5, 1),      # kept
                 (1_019_999, 5, 5, 1),      # same polarity 19.999 ms later: dropped
                 (1_020_000, 5, 5, 1),      # 20 ms after the last *kept* one: kept
                 (1_020_999, 5, 5, -1),     # opposite polarity 0.999 ms later: dropped
                 (1_021_000, 5, 5, -1),     # 1 ms later: kept
                 (1_021_000, 6, 5, 1)])     # other pixel: kept
    r = EventFilter(16, 16, RefractoryOptions(), OFF).apply(ev)
    R, K = Reason.FILTERED_REFRACTORY, Reason.OK
    assert r.tolist() == [K, R, K, R, K, K]


def test_dropped_events_do_not_extend_the_refractory_period():
    ev = events([(0, 1, 1, 1), (15_000, 1, 1, 1), (25_000, 1, 1, 1), (39_000, 1, 1, 1)])
    r = EventFilter(16, 16, RefractoryOptions(), OFF).apply(ev)
    assert r.tolist() == [Reason.OK, Reason.FILTERED_REFRACTORY, Reason.OK,
                          Reason.FILTERED_REFRACTORY]


def test_refractory_disabled_keeps_everything():
    ev = events([(0, 1, 1, 1), (1, 1, 1, 1), (2, 1, 1, -1)])
    r = EventFilter(16, 16, RefractoryOptions(enabled=False), OFF).apply(ev)
    assert (r == Reason.OK).all()


# ------------------------------------------------------------------------------- activity
def test_activity_needs_three_same_polarity_neighbours_within_support_time():
    act = ActivityOptions(t_min_us=5_000, t_max_us=5_000, t_slow_us=5_000)   # T_f = 5 ms always
    base = [(1_000_000, 4, 5, 1), (1_000_100, 4, 4, 1), (1_000_200, 6, 6, -1)]
    # two same-polarity neighbours (+ one of the other polarity): not enough
    r = EventFilter(16, 16, RefractoryOptions(), act).apply(events(base + [(1_001_000, 5, 5, 1)]))
    assert r[-1] == Reason.FILTERED_ACTIVITY
    # a third same-polarity neighbour 5 ms before: enough (T_f is inclusive)
    rows = [(996_000, 6, 5, 1)] + base + [(1_001_000, 5, 5, 1)]
    assert EventFilter(16, 16, RefractoryOptions(), act).apply(events(rows))[-1] == Reason.OK
    # ... but 5.001 ms before it is too old
    rows = [(995_999, 6, 5, 1)] + base + [(1_001_000, 5, 5, 1)]
    assert EventFilter(16, 16, RefractoryOptions(), act).apply(events(rows))[-1] == \
        Reason.FILTERED_ACTIVITY


def test_activity_counts_refractory_passed_events_even_if_they_failed_activity():
    # the three neighbours are each rejected by the activity filter (no support of their own),
    # yet they support the fourth event: the buffer holds every refractory-passed event
    act = ActivityOptions(t_min_us=5_000, t_max_us=5_000, t_slow_us=5_000)
    ev = events([(1_000_000, 4, 4, 1), (1_000_010, 10, 10, 1), (1_000_020, 6, 6, 1),
                 (1_000_030, 4, 6, 1), (1_000_040, 5, 5, 1)])
    r = EventFilter(16, 16, RefractoryOptions(), act).apply(ev)
    assert r.tolist() == [Reason.FILTERED_ACTIVITY] * 4 + [Reason.OK]


def test_support_time_follows_eqs_3_4():
    act = ActivityOptions(t_min_us=10_000, t_max_us=80_000, rate_low_hz=3e4, rate_high_hz=1e7,
                          t_slow_us=1_000_000, rate_slow_hz=1e3)
    f = EventFilter(240, 180, RefractoryOptions(), act)      # the reference sensor size
    k = 2.7   # any k: it cancels in eq. (4) with alpha_min/max = k / ln(rate_high/low)
    a_min, a_max, a_slow = k / math.log(1e7), k / math.log(3e4), k / math.log(1e3)
    for rate in (3e4, 1e5, 1e6, 1e7, 1e9):                   # eq. (4) between the paper's bounds
        f.rate[0] = rate * 1e-6
        alpha = min(max(k / math.log(rate), a_min), a_max)
        expected = (80_000 - 10_000) / (a_max - a_min) * (alpha - a_min) + 10_000
        assert f.support_time_us() == pytest.approx(expected, rel=1e-12)
    for rate in (5e2, 1e3, 3.6e3, 2e4):                      # below rate_low: on to t_slow
        f.rate[0] = rate * 1e-6
        alpha = min(k / math.log(rate), a_slow)
        expected = 80_000 + (1_000_000 - 80_000) * (alpha - a_max) / (a_slow - a_max)
        assert f.support_time_us() == pytest.approx(expected, rel=1e-12)
    f.rate[0] = 3.6e3 * 1e-6
    assert 500_000 < f.support_time_us() < 600_000          # an edge at 5 px/s: T_f ~ 560 ms
    f.rate[0] = 0.0
    assert f.support_time_us() == 1_000_000
    # f_e is expressed for a 240 x 180 sensor: a quarter of the sensor at a quarter of the rate
    small = EventFilter(120, 90, RefractoryOptions(), act)
    f.rate[0] = 4e5 * 1e-6
    small.rate[0] = 1e5 * 1e-6
    assert small.support_time_us() == pytest.approx(f.support_time_us(), rel=1e-12)
    assert 10_000 < f.support_time_us() < 80_000


def test_event_rate_estimate_matches_a_poisson_stream():
    rate_hz = 2e5
    ev = uniform_noise(64, 64, rate_hz, 0.2, seed=3)
    f = EventFilter(64, 64, RefractoryOptions(), ActivityOptions(rate_tau_us=10_000))
    f.apply(ev)
    # ~2000 events per time constant: the estimate's std is ~2 %
    assert f.rate_hz == pytest.approx(rate_hz, rel=0.08)


@pytest.mark.parametrize("spread_us", [0, 600])
def test_a_burst_gets_the_support_time_of_the_rate_sampled_before_it(spread_us):
    """A slow edge parallel to the pixel grid: a column fires at once (one timestamp, or within
    600 µs of latency jitter), 150 ms after the column behind it. The burst's own events raise
    the rate estimate (180 events in 10 ms: 18 k/s on this sensor, T_f ~ 180 ms, then 36 k/s,
    ~70 ms for a second such column), but the support time comes from the rate sampled at the
    first event of the 1 ms bin (or the bin before), so the whole column sees the column
    behind it, not only its first events."""
    f = EventFilter(240, 180, RefractoryOptions(), ActivityOptions())
    ys = np.arange(180)
    rng = np.random.default_rng(5)
    cols = []
    for k, x in enumerate((10, 11, 12)):        # two columns in step
        t = np.sort(1_000_000 + 150_000 * k + rng.integers(0, spread_us + 1, 360))
        cols.append(EventArray.from_arrays(t, np.r_[np.full(180, x), np.full(180, x + 100)],
                                           np.r_[ys, ys], np.ones(360), 240, 180))
    f.apply(cols[0])
    for ev in cols[1:]:
        before = f.rate[0] * math.exp(-(int(ev.t[0]) - f.t_last) / f.activity.rate_tau_us)
        got = f.apply(ev)
        assert min(f.rate[1], f.rate[2]) <= before * (1 + 1e-12)
        # 3 neighbours behind (2 at the sensor's top and bottom rows), 150 ms old
        assert np.mean(got == Reason.OK) > 0.98
        # the estimate itself counts every event of the burst
        assert f.rate[0] > 0.9 * 360 / f.activity.rate_tau_us


# ------------------------------------------------------------------------------- reference
def _test_stream(seed=0):
    edges, _, _ = moving_edges(40, 30, 25, 300, spacing_px=12, duration_s=0.25, jitter_us=200,
                               seed=seed)
    bursts = edges[::7]                            # second events of some pixels (refractory)
    bursts = EventArray(bursts.t + 300, bursts.x, bursts.y, bursts.p, 40, 30)
    noise = uniform_noise(40, 30, 2e4, 0.25, seed=seed + 1)
    ev, _ = merge(edges, bursts, noise)
    return ev


@pytest.mark.parametrize("refractory, activity", [
    (RefractoryOptions(), ActivityOptions()),
    (RefractoryOptions(enabled=False), ActivityOptions()),
    (RefractoryOptions(), ActivityOptions(enabled=False)),
    (RefractoryOptions(same_polarity_us=5_000, opposite_polarity_us=0),
     ActivityOptions(min_neighbours=2, t_min_us=1_000, t_max_us=30_000, rate_low_hz=1e3,
                     rate_high_hz=1e5, rate_tau_us=2_000, rate_slow_hz=100.0, t_slow_us=60_000)),
    (RefractoryOptions(), ActivityOptions(t_max_us=20_000, t_slow_us=400_000, rate_low_hz=1e6,
                                          rate_slow_hz=1e4)),
])
def test_kernel_matches_reference(refractory, activity):
    ev = _test_stream()
    got = EventFilter(40, 30, refractory, activity).apply(ev)
    want = naive_filter(ev, refractory, activity)
    assert np.array_equal(got, want)
    assert len(set(got.tolist())) >= 2       # the stream exercises the filter


def test_rate_estimate_matches_reference_across_the_decay_table():
    # consecutive gaps below, at and beyond the table of exp(-dt / tau) (DECAY_TABLE_US) and
    # equal timestamps: the kernel's smoothed rate is the reference's
    from naive_flow import NaiveFilter
    from pcaflow.flow.filters import DECAY_TABLE_US
    gaps = np.array([0, 1, 2, 3, 7, DECAY_TABLE_US - 1, DECAY_TABLE_US, DECAY_TABLE_US + 1,
                     5_000, 0, 40_000, 12] * 30)
    t = 1_000 + np.cumsum(gaps)
    rng = np.random.default_rng(4)
    ev = EventArray.from_arrays(t, rng.integers(0, 16, len(t)), rng.integers(0, 16, len(t)),
                                rng.choice([-1, 1], len(t)), 16, 16)
    for tau in (10_000, 700):
        act = ActivityOptions(rate_tau_us=tau)
        f = EventFilter(16, 16, RefractoryOptions(), act)
        naive = NaiveFilter(16, 16, RefractoryOptions(), act)
        for k in range(len(ev)):
            f.apply(ev[k:k + 1])
            naive(int(ev.x[k]), int(ev.y[k]), int(ev.p[k]), int(ev.t[k]))
            assert f.rate[0] == pytest.approx(naive.rate, rel=1e-12, abs=0)
        table = f.params.decay
        assert len(table) == DECAY_TABLE_US
        assert np.allclose(table, [math.exp(-k / tau) for k in range(DECAY_TABLE_US)],
                           rtol=1e-15, atol=0)


def test_chunking_does_not_change_the_result():
    ev = _test_stream(seed=5)
    whole = EventFilter(40, 30).apply(ev)
    rng = np.random.default_rng(0)
    for _ in range(3):
        cuts = np.sort(rng.choice(np.arange(1, len(ev)), size=20, replace=False))
        f = EventFilter(40, 30)
        parts = [f.apply(ev[a:b]) for a, b in zip([0, *cuts], [*cuts, len(ev)])]
        assert np.array_equal(np.concatenate(parts), whole)
    f = EventFilter(40, 30)
    f.apply(ev[:100])
    f.reset()
    assert np.array_equal(f.apply(ev), whole)


# ------------------------------------------------------------------------------- noise
def test_noise_rejection_on_moving_edges_with_uniform_noise():
    edges, _, _ = moving_edges(64, 48, 30, 200, spacing_px=16, duration_s=0.5, seed=1)
    noise = uniform_noise(64, 48, 5e3, 0.5, seed=2)    # 1.6 events/pixel/s
    ev, src = merge(edges, noise)
    r = EventFilter(64, 48).apply(ev)
    kept = r == Reason.OK
    signal_kept = kept[src == 0].mean()
    noise_rejected = 1 - kept[src == 1].mean()
    # measured: 94.1 % of the edge events kept (the rest: edges entering the sensor, events
    # after a noise event on the same pixel), 86.4 % of the noise rejected
    assert signal_kept > 0.93
    assert noise_rejected > 0.85


def test_noise_rejection_on_the_simulator():
    sim = pytest.importorskip("pcaflow.datasets.sim.simulator")
    res = sim.simulate(sim.SimulatorOptions(scene="shapes", motion="6dof", duration_s=0.4,
                                            noise_rate_hz=1.0, width=120, height=90, seed=1))
    r = EventFilter(120, 90).apply(res.events)
    kept = r == Reason.OK
    passed_ref = r != Reason.FILTERED_REFRACTORY
    noise = res.is_noise
    # measured: 90.9 % of the noise rejected, 78.8 % of the refractory-passed signal kept
    assert 1 - kept[noise].mean() > 0.9
    assert kept[passed_ref & ~noise].mean() > 0.77


# ------------------------------------------------------------------------------- errors
def test_bad_events_raise_our_errors_with_the_stream_position():
    f = EventFilter(16, 16)
    f.apply(events([(10, 1, 1, 1), (20, 2, 2, 1)]))
    with pytest.raises(EventFileError, match=r"event #3.*earlier"):
        f.apply(events([(30, 1, 1, 1), (25, 1, 1, 1)]))
    f.reset()
    with pytest.raises(EventFileError, match="event #1.*earlier"):
        f.apply(events([(30, 1, 1, 1)]))
        f.apply(events([(29, 1, 1, 1)]))
    with pytest.raises(EventFileError, match=r"event #1.*outside the 16x16 sensor"):
        EventFilter(16, 16).apply(events([(0, 1, 1, 1), (1, 16, 1, 1)]))
    with pytest.raises(ConfigError, match="32x16 sensor"):
        EventFilter(16, 16).apply(events([(0, 1, 1, 1)], width=32))
    bad_p = EventArray(np.array([0, 1]), np.array([1, 1], np.uint16), np.array([1, 1], np.uint16),
                       np.array([1, 0], np.int8), 16, 16)
    with pytest.raises(EventFileError, match=r"event #1.*polarity 0"):
        EventFilter(16, 16).apply(bad_p)
    with pytest.raises(EventFileError, match=r"event #1.*out of range"):
        EventFilter(16, 16).apply(events([(0, 1, 1, 1), (2 ** 62, 1, 1, 1)]))


def test_block_scan_finds_the_first_bad_event_of_the_plain_scan():
    # corruptions of every kind at random positions, also at and beside the scan's block
    # boundaries: the blocked scan gives the event-by-event scan's index and kind
    from pcaflow.flow.filters import _CHECK_BLOCK, _first_bad_event, _first_bad_in
    rng = np.random.default_rng(7)
    n = 3 * _CHECK_BLOCK + 17
    base_t = np.sort(rng.integers(0, 10**6, n)).astype(np.int64)
    positions = [0, 1, _CHECK_BLOCK - 1, _CHECK_BLOCK, _CHECK_BLOCK + 1, n - 1,
                 *rng.integers(0, n, 20)]
    for pos in positions:
        for kind in ("back", "x", "y", "p0", "p2", "t_big", "two"):
            t, x, y = base_t.copy(), rng.integers(0, 40, n).astype(np.uint16), \
                rng.integers(0, 30, n).astype(np.uint16)
            p = rng.choice(np.array([-1, 1], np.int8), n)
            if kind == "back":
                t[pos] = t[pos - 1] - 1 if pos > 0 else -5
            elif kind == "x":
                x[pos] = 40
            elif kind == "y":
                y[pos] = 65535
            elif kind in ("p0", "p2"):
                p[pos] = 0 if kind == "p0" else 2
            elif kind == "t_big":
                t[pos:] = 2 ** 61 + 1
            else:   # two bad events: the first one counts
                x[pos] = 41
                p[min(n - 1, pos + 3)] = 0
            want = _first_bad_in(t, x, y, p, 40, 30, np.int64(-1), 0, n)
            assert want[0] >= 0
            assert _first_bad_event(t, x, y, p, 40, 30, np.int64(-1)) == want, (pos, kind)
    ok = (base_t, np.zeros(n, np.uint16), np.zeros(n, np.uint16), np.ones(n, np.int8))
    assert _first_bad_event(*ok, 40, 30, np.int64(-1)) == (-1, 0)
    assert _first_bad_event(*ok, 40, 30, np.int64(base_t[0] + 1))[1] == 1   # behind the previous chunk


@pytest.mark.parametrize("refractory, activity", [
    (RefractoryOptions(same_polarity_us=-1), None),
    (RefractoryOptions(opposite_polarity_us=1.5), None),
    (None, ActivityOptions(min_neighbours=9)),
    (None, ActivityOptions(t_min_us=10, t_max_us=5)),
    (None, ActivityOptions(rate_low_hz=1e6, rate_high_hz=1e5)),
    (None, ActivityOptions(rate_tau_us=0)),
    (None, ActivityOptions(rate_sample_us=0)),
])
def test_bad_options_raise_config_error(refractory, activity):
    with pytest.raises(ConfigError, match="option"):
        EventFilter(16, 16, refractory, activity)
