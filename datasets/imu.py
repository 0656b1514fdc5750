"""IMU samples: the one IMU type every reader returns (the files: :mod:`pcaflow.datasets.formats.imu_io`)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from pcaflow.errors import TrajectoryError

#: Largest plausible angular velocity, rad/s per axis (about 5,700 deg/s, beyond the widest
#: MEMS gyroscope ranges of +-4,000 deg/s); larger values are a corrupt file, not a motion.
GYRO_LIMIT_RAD_S = 100.0
#: Largest plausible specific force, m/s^2 per axis (about 200 g, beyond MEMS ranges of 16-200 g).
ACCEL_LIMIT_M_S2 = 2000.0


@dataclasses.dataclass(frozen=True, eq=False)
class ImuSamples:
    """IMU measurements in the IMU frame.

    ``t_us``: int64 microseconds (N,), non-decreasing; ``gyro_rad_s``: float64 (N, 3) angular
    velocity, rad/s; ``accel_m_s2``: float64 (N, 3) specific force (includes gravity), m/s^2.

    ``repairs``: counted changes a reader made ({"sorted_out_of_order": n}); ``info``: where the
    samples came from ("path", "format"). Neither takes part in any computation.
    """

    t_us: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    repairs: dict[str, int] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        t = np.ascontiguousarray(self.t_us, dtype=np.int64).reshape(-1)
        g = np.ascontiguousarray(self.gyro_rad_s, dtype=np.float64).reshape(-1, 3)
        a = np.ascontiguousarray(self.accel_m_s2, dtype=np.float64).reshape(-1, 3)
        if not (len(t) == len(g) == len(a)):
            raise ValueError(f"IMU arrays differ in length: t {len(t)}, gyro {len(g)}, accel {len(a)}")
        object.__setattr__(self, "t_us", t)
        object.__setattr__(self, "gyro_rad_s", g)
        object.__setattr__(self, "accel_m_s2", a)
        object.__setattr__(self, "repairs", dict(self.repairs))
        object.__setattr__(self, "info", dict(self.info))

    def __len__(self) -> int:
        return len(self.t_us)

    def _new(self, t_us, gyro, accel) -> "ImuSamples":
        return ImuSamples(t_us, gyro, accel, repairs=self.repairs, info=self.info)

    def __getitem__(self, index) -> "ImuSamples":
        """Samples by slice, index array or boolean mask, as copies (an integer gives one
        sample)."""
        if isinstance(index, (int, np.integer)):
            index = slice(index, index + 1 if index != -1 else None)
        return self._new(self.t_us[index].copy(), self.gyro_rad_s[index].copy(),
                         self.accel_m_s2[index].copy())

    def slice_time(self, t0_us: int | None = None, t1_us: int | None = None) -> "ImuSamples":
        """Samples with ``t0_us <= t < t1_us`` (half-open, so consecutive windows share no
        sample; None: unbounded). The samples must be in time order (see :meth:`check`)."""
        self.check()
        i0 = 0 if t0_us is None else int(np.searchsorted(self.t_us, t0_us, side="left"))
        i1 = len(self) if t1_us is None else int(np.searchsorted(self.t_us, t1_us, side="left"))
        return self[i0:max(i0, i1)]

    def with_time_offset(self, dt_us: int) -> "ImuSamples":
        """The same samples with every timestamp shifted by ``dt_us`` (int microseconds)."""
        if int(dt_us) != dt_us:
            raise ValueError(f"dt_us must be whole microseconds, got {dt_us!r}")
        return self._new(self.t_us + np.int64(dt_us), self.gyro_rad_s.copy(), self.accel_m_s2.copy())

    def check(self, positions=None) -> None:
        """Raise TrajectoryError unless timestamps never decrease and every value is finite and
        within :data:`GYRO_LIMIT_RAD_S` / :data:`ACCEL_LIMIT_M_S2`.

        ``positions``: optional callable ``sample index -> position text`` (``line 12``) for
        the message; the default names the sample.
        """
        path = self.info.get("path")
        where = positions or (lambda i: f"sample {i}")
        bad = np.flatnonzero(self.t_us[1:] < self.t_us[:-1])
        if bad.size:
            i = int(bad[0]) + 1
            raise TrajectoryError(path, f"IMU timestamp {self.t_us[i]} us is earlier than the "
                                  f"previous sample's {self.t_us[i - 1]} us", position=where(i))
        problem = imu_value_problem(self.gyro_rad_s, self.accel_m_s2)
        if problem is not None:
            raise TrajectoryError(path, problem[1], position=where(problem[0]))

    @classmethod
    def concatenate(cls, parts: list["ImuSamples"]) -> "ImuSamples":
        """Samples of several parts, in the given order (repairs and info of the first)."""
        if not parts:
            return cls(np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 3)))
        return cls(np.concatenate([p.t_us for p in parts]),
                   np.concatenate([p.gyro_rad_s for p in parts]),
                   np.concatenate([p.accel_m_s2 for p in parts]),
                   repairs=parts[0].repairs, info=parts[0].info)


def imu_value_problem(gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> tuple[int, str] | None:
    """(first bad sample, what is wrong) if a value is not finite or beyond the stated limits."""
    for name, values, limit, unit in (("angular velocity", gyro_rad_s, GYRO_LIMIT_RAD_S, "rad/s"),
                                      ("acceleration", accel_m_s2, ACCEL_LIMIT_M_S2, "m/s^2")):
        ok = np.all(np.abs(values) <= limit, axis=1)  # False for NaN too
        if not ok.all():
            i = int(np.argmin(ok))
            return i, (f"IMU {name} {values[i].tolist()} {unit} is not finite or beyond "
                       f"+-{limit:g} {unit} per axis")
    return None
