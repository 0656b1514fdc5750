"""The gyro prior of the general solver (``vo.gyro_prior_sigma_rad_s``): the gyroscope's mean
rate over a window against a slow reference, its options, and what it does to a VO run on the
simulator's boxes scene."""

import dataclasses

import numpy as np
import pytest

from pcaflow.datasets.imu import ImuSamples
from pcaflow.errors import ConfigError
from pcaflow.vo.frontend import GyroPrior, VoOptions, _gyro_at


def _imu(rng, n=500, step_us=1000, t0_us=10_000):
    t = t0_us + np.arange(n, dtype=np.int64) * step_us + rng.integers(0, 300, n)
    t.sort()
    return ImuSamples(t, rng.normal(0, 1, (n, 3)), np.zeros((n, 3)))


def _reference_rate(imu, t0, t1, bias):
    """Slow and plain: the mean of the samples in [t0, t1], else the linear interpolation of
    each axis at the middle between the samples around it; None outside the samples."""
    if t1 < imu.t_us[0] or t0 > imu.t_us[-1]:
        return None
    inside = [g for t, g in zip(imu.t_us, imu.gyro_rad_s) if t0 <= t <= t1]
    if inside:
        return np.mean(inside, axis=0) - bias
    tm = 0.5 * (t0 + t1)
    k = max(i for i, t in enumerate(imu.t_us) if t <= tm)
    ta, tb = imu.t_us[k], imu.t_us[k + 1]
    s = (tm - ta) / (tb - ta)
    return (1 - s) * imu.gyro_rad_s[k] + s * imu.gyro_rad_s[k + 1] - bias


def test_rate_is_the_mean_of_the_samples_in_the_span():
    rng = np.random.default_rng(0)
    imu = _imu(rng)
    bias = np.array([0.01, -0.02, 0.03])
    gyro = GyroPrior(imu, 0.01, tuple(bias))
    spans = [(int(a), int(a + w)) for a, w in zip(rng.integers(0, 520_000, 300),
                                                  rng.integers(0, 30_000, 300))]
    spans += [(imu.t_us[5] + 1, imu.t_us[6] - 1),          # between two samples
              (imu.t_us[0], imu.t_us[0]), (imu.t_us[-1], imu.t_us[-1] + 50_000),
              (0, imu.t_us[0] - 1), (imu.t_us[-1] + 1, imu.t_us[-1] + 10)]   # outside: None
    for a, b in spans:
        got, want = gyro.rate(a, b), _reference_rate(imu, a, b, bias)
        if want is None:
            assert got is None, (a, b)
        else:
            assert np.allclose(got, want, rtol=1e-10, atol=1e-12), (a, b)


def test_prior_of_a_window_and_its_absence():
    rng = np.random.default_rng(1)
    imu = _imu(rng)
    gyro = GyroPrior(imu, 0.02)
    t = np.array([60_000, 50_000, 75_000], np.int64)
    p = _gyro_at(gyro, t)
    assert p.omega_sigma_rad_s == 0.02
    assert np.allclose(p.omega_rad_s, _reference_rate(imu, 50_000, 75_000, np.zeros(3)))
    assert _gyro_at(gyro, np.zeros(0, np.int64)) is None
    assert _gyro_at(None, t) is None
    assert _gyro_at(gyro, np.array([10 ** 9], np.int64)) is None


@pytest.mark.parametrize("field,value", [("gyro_prior_sigma_rad_s", -0.1),
                                         ("gyro_prior_sigma_rad_s", float("inf")),
                                         ("gyro_bias_rad_s", (0.0, 0.0)),
                                         ("gyro_bias_rad_s", (0.0, float("nan"), 0.0))])
def test_bad_gyro_options_are_refused(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(VoOptions(), **{field: value}).validate()


@pytest.mark.slow
def test_gyro_prior_on_the_boxes_scene(tmp_path):
    """The general solver on 0.6 s of the boxes scene with and without the prior: the windows'
    angular velocity follows the gyro; without an IMU the option changes nothing."""
    from pcaflow.datasets import open_sequence
    from pcaflow.datasets.sim.simulator import run_simulation
    from pcaflow.vo.pipeline import default_vo_options, run_vo

    run_simulation(tmp_path / "s", scene="boxes", motion="6dof", duration_s=0.6, seed=0)
    seq = open_sequence(tmp_path / "s")

    def omega_error(gyro_sigma, seq=seq):
        cfg = default_vo_options()
        cfg["vo"] = dataclasses.replace(cfg["vo"], solver="general", use_imu=False,
                                        gyro_prior_sigma_rad_s=gyro_sigma)
        res = run_vo(seq, cfg)
        t_mid = np.array([(w.t_start_us + w.t_end_us) // 2 for w in res.windows])
        true = seq.groundtruth.velocities(t_mid, outside="clip")[0]
        om = np.array([w.omega_rad_s for w in res.windows])
        ok = np.array([w.valid for w in res.windows])
        return float(np.median(np.linalg.norm(om - true, axis=1)[ok]
                               / np.linalg.norm(true, axis=1)[ok]))

    free, held = omega_error(0.0), omega_error(0.01)
    # measured: median 0.224 without the prior, 0.037 with it
    assert held < 0.5 * free and held < 0.08, (free, held)
    no_imu = dataclasses.replace(seq, imu=None)
    assert omega_error(0.01, no_imu) == omega_error(0.0, no_imu)
