"""The gyroscope against the visual rotation (:func:`pcaflow.vo.imu_check.check_imu_axes`),
on synthetic window records: the mapping that explains the visual rotation is found, a
contradicted mapping only where the rotation is seen well above the visual errors."""

import numpy as np
import pytest

from pcaflow.datasets.imu import ImuSamples
from pcaflow.vo.frontend import WindowRecord
from pcaflow.vo.imu_check import MIN_WINDOWS, check_imu_axes


def _case(rng, P, n=30, speed=0.6, visual_noise=0.02, bias=(0.05, -0.03, 0.01), window_us=20_000):
    """``n`` windows of smooth visual rotation and a 1 kHz gyro reading ``P^T (omega - bias)``
    plus noise (so that camera = ``P`` @ imu + bias)."""
    t = np.arange(n * window_us + 1, step=1000, dtype=np.int64)
    omega_t = speed * np.stack([np.sin(2 * np.pi * f * t * 1e-6 + k)
                                for k, f in enumerate((1.3, 2.1, 3.4))], axis=1)
    gyro = (omega_t - np.asarray(bias)) @ P + rng.normal(0, 0.005, (len(t), 3))
    imu = ImuSamples(t, gyro, np.zeros((len(t), 3)))
    records = []
    for k in range(n):
        a, b = k * window_us, (k + 1) * window_us
        om = omega_t[(t >= a) & (t < b)].mean(axis=0) + rng.normal(0, visual_noise, 3)
        records.append(WindowRecord(k, a, b, 500, True, "OK", tuple(om), (0.0, 0.0, 0.0), 400,
                                    "planar"))
    return records, imu


def test_the_mapping_as_given_passes():
    rng = np.random.default_rng(0)
    c = check_imu_axes(*_case(rng, np.eye(3)))
    assert not c.contradicted and np.array_equal(c.best, np.eye(3))
    assert c.identity_rad_s == c.best_rad_s < 0.05
    np.testing.assert_allclose(c.bias_rad_s, (0.05, -0.03, 0.01), atol=0.02)


@pytest.mark.parametrize("P, name", [
    (np.diag([-1.0, 1.0, -1.0]), "(-x, +y, -z)"),
    (np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), "(+y, -x, +z)"),
    (-np.eye(3), "(-x, -y, -z)"),        # a left-handed gyro
])
def test_other_axes_are_found_and_named(P, name):
    rng = np.random.default_rng(1)
    c = check_imu_axes(*_case(rng, P))
    assert c.contradicted and np.array_equal(c.best, P) and c.mapping() == name
    assert c.identity_rad_s > 10 * c.best_rad_s
    assert name in c.describe() and f"over {c.windows} windows" in c.describe()


def test_too_little_rotation_or_too_few_windows_is_no_verdict():
    rng = np.random.default_rng(2)
    P = np.diag([-1.0, 1.0, -1.0])
    # turning at 0.05 rad/s with visual errors of that size: every mapping scores alike
    c = check_imu_axes(*_case(rng, P, speed=0.05, visual_noise=0.05))
    assert not c.contradicted
    assert check_imu_axes(*_case(rng, P, n=MIN_WINDOWS - 1)) is None
    records, imu = _case(rng, P)
    unmeasured = [r.__class__(**{**r.__dict__, "model": "constant-velocity", "valid": False})
                  for r in records]
    assert check_imu_axes(unmeasured, imu) is None
