"""Tests of the simulator's sensor non-idealities: each one visible in the statistics of the
output (rates, hot-pixel counts, threshold spread, refractory gaps, timestamps), deterministic
by seed, and the DAVIS240C preset."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from naive_simulator import events_between_samples
from pcaflow.datasets.sim import events as sim_events
from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.datasets.sim import simulator
from pcaflow.datasets.sim.simulator import SimulatorOptions, preset_options, simulate
from pcaflow.errors import ConfigError

QUIET = dict(noise_rate_hz=0.0, contrast_sigma=0.0, refractory_us=0)


def stripes(**kw) -> SimulatorOptions:
    return SimulatorOptions(**{**dict(scene="stripes", width=60, height=8, duration_s=0.5), **kw})


def static_plane(**kw) -> SimulatorOptions:
    """A plane scene whose camera practically does not move (no signal events)."""
    return SimulatorOptions(**{**dict(scene="natural", motion="6dof", motion_speed_scale=1e-6,
                                      width=32, height=24, duration_s=1.0), **kw})


def _within_poisson(count, expected, k=5.0):
    return abs(count - expected) < k * math.sqrt(expected)


def test_defaults_are_off():
    opt = SimulatorOptions()
    assert (opt.hot_pixel_fraction, opt.leak_rate_hz, opt.timestamp_jitter_us) == (0.0, 0.0, 0.0)
    assert (opt.timestamp_tick_us, opt.noise_on_fraction, opt.distortion, opt.preset) == (1, 0.5, "none", "")
    for bad in (dict(hot_pixel_fraction=1.5), dict(noise_on_fraction=-0.1), dict(leak_rate_hz=-1.0),
                dict(timestamp_tick_us=0), dict(timestamp_jitter_us=float("inf")), dict(preset="dvs9")):
        with pytest.raises(ConfigError):
            SimulatorOptions(**bad)
    with pytest.raises(ConfigError, match="unknown sensor preset 'dvs9'"):
        preset_options("dvs9")


def test_background_activity_rates_on_and_off():
    res = simulate(static_plane(**{**QUIET, "noise_rate_hz": 4.0, "noise_on_fraction": 0.8}))
    opt, ev = res.options, res.events
    bg = res.source == simulator.EVENT_SOURCES.index("background")
    assert np.array_equal(bg, res.is_noise) and (res.source == 0).sum() == 0
    n_pix = opt.width * opt.height
    on, off = int(np.sum(bg & (ev.p > 0))), int(np.sum(bg & (ev.p < 0)))
    assert _within_poisson(on, 0.8 * 4.0 * n_pix * opt.duration_s)
    assert _within_poisson(off, 0.2 * 4.0 * n_pix * opt.duration_s)
    # Poisson in time: inter-event gaps of the whole sensor are exponential (CV ~ 1)
    gaps = np.diff(ev.t[bg]).astype(float)
    assert 0.9 < gaps.std() / gaps.mean() < 1.1
    info = res.sensor_info
    assert info["background_on_rate_hz"] == pytest.approx(3.2)
    assert info["background_off_rate_hz"] == pytest.approx(0.8)
    assert info["events_background"] == int(bg.sum())


def test_hot_pixels_stand_out_of_the_event_counts():
    opt = stripes(noise_rate_hz=0.5, hot_pixel_fraction=0.02, hot_pixel_rate_hz=400.0)
    res = simulate(opt)
    ev = res.events
    n_hot = round(0.02 * opt.width * opt.height)
    assert len(res.hot_pixels) == n_hot == res.sensor_info["hot_pixel_count"]
    counts = np.zeros(opt.width * opt.height, np.int64)
    np.add.at(counts, ev.y.astype(np.int64) * opt.width + ev.x, 1)
    # the n_hot busiest pixels of the stream are the hot pixels, far above the others
    busiest = np.sort(np.argsort(counts)[-n_hot:])
    np.testing.assert_array_equal(busiest, res.hot_pixels)
    others = np.delete(counts, res.hot_pixels)
    assert counts[res.hot_pixels].min() > 3 * np.median(others)
    hot = res.source == simulator.EVENT_SOURCES.index("hot_pixel")
    assert np.all(ev.p[hot] == 1)
    assert _within_poisson(int(hot.sum()), n_hot * 400.0 * opt.duration_s)
    assert sorted(zip(res.sensor_info["hot_pixel_y"], res.sensor_info["hot_pixel_x"])) == \
        sorted(zip((res.hot_pixels // opt.width).tolist(), (res.hot_pixels % opt.width).tolist()))


def _stripes_log_intensity(res, x, y, t_us):
    """The stripes scene's log intensity at pixels and event times, from its definition."""
    scene = sim_scene.stripes_scene(res.options.height)
    speed, offset = scene.band_of_rows(res.options.height)
    t = (np.asarray(t_us) - res.options.t0_us) * 1e-6
    u = x - speed[y] * t - offset[y]
    s = 0.5 + 0.5 * np.tanh(scene.k * np.sin(2 * np.pi * u / scene.period_px))
    lo, hi = sim_scene.INTENSITY_LO, sim_scene.INTENSITY_HI
    return np.log(lo + (hi - lo) * s)


def _thresholds_from_events(res):
    """Per-pixel C+ seen in the output: the log-intensity step between consecutive ON events."""
    ev = res.events
    L = _stripes_log_intensity(res, ev.x.astype(float), ev.y.astype(np.int64), ev.t)
    pix = ev.y.astype(np.int64) * res.options.width + ev.x
    order = np.lexsort((np.arange(len(ev)), pix))
    same = (pix[order][1:] == pix[order][:-1]) & (ev.p[order][1:] > 0) & (ev.p[order][:-1] > 0)
    step = (L[order][1:] - L[order][:-1])[same]
    owner = pix[order][1:][same]
    est = np.full(res.options.width * res.options.height, np.nan)
    for p in np.unique(owner):
        est[p] = np.median(step[owner == p])
    return est


@pytest.mark.parametrize("sigma", [0.0, 0.05])
def test_threshold_mismatch_is_visible_in_the_event_steps(sigma):
    res = simulate(stripes(**{**QUIET, "contrast_sigma": sigma}, duration_s=0.8))
    est = _thresholds_from_events(res)
    ok = np.isfinite(est)
    assert ok.mean() > 0.95
    truth = res.contrast_pos.ravel()[ok]
    # timestamps are rounded to 1 us on ~170 px/s edges: steps agree to a few 1e-3
    np.testing.assert_allclose(est[ok], truth, atol=5e-3)
    if sigma == 0:
        assert est[ok].std() < 2e-3
    else:
        assert est[ok].std() == pytest.approx(sigma, rel=0.15)
        assert np.corrcoef(est[ok], truth)[0, 1] > 0.98
    assert res.sensor_info["contrast_pos_std"] == pytest.approx(res.contrast_pos.std())


def test_refractory_period_shows_as_a_gap_per_pixel():
    fast = simulate(stripes(**QUIET))
    slow = simulate(stripes(**{**QUIET, "refractory_us": 3000}))
    for res, gap in ((fast, 0), (slow, 3000)):
        ev = res.events
        pix = ev.y.astype(np.int64) * res.options.width + ev.x
        order = np.lexsort((ev.t, pix))
        same = pix[order][1:] == pix[order][:-1]
        d = np.diff(ev.t[order])[same]
        assert d.min() >= gap
    assert len(slow.events) < 0.8 * len(fast.events)
    assert len(fast.events) > 1000


def test_leak_events_on_a_static_scene():
    opt = static_plane(**{**QUIET, "leak_rate_hz": 5.0})
    res = simulate(opt)
    ev = res.events
    assert np.all(res.source == 0) and np.all(ev.p == 1)
    n_pix = opt.width * opt.height
    rate = len(ev) / (n_pix * opt.duration_s)
    assert rate == pytest.approx(5.0, abs=0.3)   # +-1 event per pixel of phase
    # random phases: pixels do not leak in step
    first = np.full(n_pix, np.nan)
    pix = ev.y.astype(np.int64) * opt.width + ev.x
    for p in range(n_pix):
        at = np.flatnonzero(pix == p)
        if len(at):
            first[p] = (ev.t[at[0]] - opt.t0_us) * 1e-6
    assert np.nanstd(first) > 0.04   # uniform over one 0.2 s period: std 0.058 s
    assert simulate(static_plane(**QUIET)).events.t.size == 0


def test_leak_kernel_matches_reference():
    rng = np.random.default_rng(8)
    H, W, n = 3, 4, 25
    walk = np.cumsum(rng.normal(0.0, 0.05, (n, H, W)), axis=0)
    times = np.cumsum(rng.uniform(1e-3, 5e-3, n)) - 1e-3
    c_pos, c_neg = sim_events.pixel_thresholds(rng, H, W, 0.2, 0.03, 0.01)
    drift = np.full((H, W), 3.0)
    ref = walk[0] - sim_events.leak_reference_offsets(rng, c_pos)
    ref0 = ref.copy()
    last = np.full((H, W), sim_events.NEVER_US, np.int64)
    out = [np.empty(4096, np.int64), np.empty(4096, np.uint16), np.empty(4096, np.uint16),
           np.empty(4096, np.int8)]
    count = 0
    for k in range(1, n):
        count = sim_events._events_kernel(walk[k - 1], walk[k], drift, times[k - 1], times[k], ref,
                                          c_pos, c_neg, last, 0, 7, *out, count)
    got = sorted(zip(*(a[:count].tolist() for a in out)))
    want = sorted(events_between_samples(list(walk), times, c_pos, c_neg, 0, 7, drift=drift, ref0=ref0))
    assert len(want) > 20 and got == want


def test_timestamp_jitter_and_readout_ticks():
    base = stripes(noise_rate_hz=1.0)
    ideal = simulate(base)
    jit = simulate(stripes(noise_rate_hz=1.0, timestamp_jitter_us=50.0))
    tick = simulate(stripes(noise_rate_hz=1.0, timestamp_tick_us=1000))
    for res in (jit, tick):   # the same events, at other times
        assert len(res.events) == len(ideal.events)
        assert sorted(zip(res.events.x.tolist(), res.events.y.tolist(), res.events.p.tolist())) == \
            sorted(zip(ideal.events.x.tolist(), ideal.events.y.tolist(), ideal.events.p.tolist()))
        assert np.all(np.diff(res.events.t) >= 0)
    assert not np.array_equal(jit.events.t, ideal.events.t)
    assert (jit.events.t.astype(float) - ideal.events.t).mean() == pytest.approx(0.0, abs=5.0)
    assert np.all((tick.events.t - base.t0_us) % 1000 == 0)
    # events share timestamps: at most one distinct time per tick, ~10 events each
    assert len(np.unique(tick.events.t)) <= base.duration_s * 1e3 + 1
    assert len(np.unique(ideal.events.t)) > 5 * len(np.unique(tick.events.t))
    # jitter spread, directly: the readout of fixed times
    t = np.full(20000, 5_000_000, np.int64)
    out = sim_events.readout_times(np.random.default_rng(1), t, 50.0, 1, 0, 10**7)
    assert out.std() == pytest.approx(50.0, rel=0.03) and np.all(t == 5_000_000)  # input kept
    assert np.array_equal(sim_events.readout_times(np.random.default_rng(1), t, 0.0, 1, 0, 10**7), t)


def test_non_idealities_are_deterministic_by_seed():
    kw = dict(noise_rate_hz=1.0, hot_pixel_fraction=0.02, hot_pixel_rate_hz=100.0,
              leak_rate_hz=2.0, timestamp_jitter_us=10.0, contrast_sigma=0.04)
    a, b = simulate(stripes(**kw, seed=4)), simulate(stripes(**kw, seed=4))
    assert a.events.equals(b.events)
    np.testing.assert_array_equal(a.source, b.source)
    np.testing.assert_array_equal(a.hot_pixels, b.hot_pixels)
    c = simulate(stripes(**kw, seed=5))
    assert not np.array_equal(a.hot_pixels, c.hot_pixels)
    assert not np.array_equal(a.contrast_pos, c.contrast_pos)


def test_davis240c_preset(tmp_path):
    opt = preset_options("davis240c", duration_s=0.02, refractory_us=50)
    assert (opt.width, opt.height, opt.distortion, opt.preset) == (240, 180, "radtan", "davis240c")
    assert opt.refractory_us == 50   # an explicit option replaces the preset's value
    ecd = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ecd_windows"
    calib = sorted(ecd.glob("*/calib.txt"))
    if calib:  # the preset's lens is the ECD calib.txt
        from pcaflow.calib import load_ecd_calib
        assert load_ecd_calib(calib[0]) == opt.camera()


@pytest.mark.slow
def test_cli_writes_a_davis240c_sequence_info_can_report(tmp_path):
    out = tmp_path / "seq"
    proc = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(out), "--preset",
                           "davis240c", "--duration", "0.03", "--hot-pixels", "0.001",
                           "--seed", "2"], capture_output=True, text=True,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"}, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "hot pixels" in proc.stderr and "lens radtan" in proc.stderr
    opt = simulator.load_options(out / "simulation.toml")
    assert opt.preset == "davis240c" and opt.hot_pixel_fraction == 0.001
    sensor = simulator.load_sensor_info(out / "simulation.toml")
    assert sensor["hot_pixel_count"] == round(0.001 * 240 * 180) == len(sensor["hot_pixel_x"])
    assert sensor["background_on_rate_hz"] == 0.05 and sensor["leak_rate_hz"] == 0.1
    from pcaflow.datasets import open_sequence
    assert open_sequence(out).camera == opt.camera()
    bad = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "simulate", str(tmp_path / "x"),
                          "--distortion", "radtan", "--dist-coeffs", "0.1,0.2"],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "dist_coeffs" in bad.stderr and "Traceback" not in bad.stderr
