"""Camera / body trajectories: SE(3) poses over time, and the math on them.

Conventions: ``T_w_b`` maps body coordinates to world coordinates, ``p_w = R_w_b p_b + p_w_b``;
quaternions are Hamilton ``x y z w`` (scipy's order); ``q`` and ``-q`` are the same rotation and
every method here treats them so (rotations are compared through relative rotation vectors,
whose angle scipy returns in [0, pi]). Twists are in the body frame: ``dT_w_b/dt = T_w_b xi^``
with ``xi = (v_b, omega_b)``; the world-frame linear velocity is ``dp_w_b/dt = R_w_b v_b``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from pcaflow.errors import TrajectoryError
from pcaflow.geometry import se3_log

if TYPE_CHECKING:                       # scipy is imported by the methods that use it
    from scipy.spatial.transform import Rotation

#: ``outside=`` choices of :meth:`Trajectory.interpolate` and the velocity methods.
OUTSIDE_CHOICES = ("error", "clip", "nan")


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses ``T_w_b`` of a body (camera or mocap marker body) in a world frame.

    ``t_us``: int64 microseconds (N,), strictly increasing, in the recording's own time base;
    ``p_w_b``: float64 (N, 3) position of the body in the world frame, metres;
    ``quat_xyzw``: float64 (N, 4) unit quaternion of the rotation world <- body (Hamilton, x y z w).

    ``repairs``: counted changes a reader made ({"dropped_missing": n, ...}, see
    :mod:`pcaflow.datasets.formats.trajectory_io`); ``info``: where the poses came from ("path",
    "format", "body", ...). Neither takes part in the math. All methods return new objects.
    """

    t_us: np.ndarray
    p_w_b: np.ndarray
    quat_xyzw: np.ndarray
    repairs: dict[str, int] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        t = np.ascontiguousarray(self.t_us, dtype=np.int64).reshape(-1)
        p = np.ascontiguousarray(self.p_w_b, dtype=np.float64).reshape(-1, 3)
        q = np.ascontiguousarray(self.quat_xyzw, dtype=np.float64).reshape(-1, 4)
        if not (len(t) == len(p) == len(q)):
            raise ValueError(f"trajectory arrays differ in length: t {len(t)}, p {len(p)}, q {len(q)}")
        object.__setattr__(self, "t_us", t)
        object.__setattr__(self, "p_w_b", p)
        object.__setattr__(self, "quat_xyzw", q)
        object.__setattr__(self, "repairs", dict(self.repairs))
        object.__setattr__(self, "info", dict(self.info))

    def __len__(self) -> int:
        return len(self.t_us)

    # -- construction, selection ------------------------------------------------------------
    def _new(self, t_us, p_w_b, quat_xyzw) -> "Trajectory":
        return Trajectory(t_us, p_w_b, quat_xyzw, repairs=self.repairs, info=self.info)

    def __getitem__(self, index) -> "Trajectory":
        """Samples by slice, index array or boolean mask, as copies (an integer gives one
        sample)."""
        if isinstance(index, (int, np.integer)):
            index = slice(index, index + 1 if index != -1 else None)
        return self._new(self.t_us[index].copy(), self.p_w_b[index].copy(),
                         self.quat_xyzw[index].copy())

    def slice_time(self, t0_us: int | None = None, t1_us: int | None = None) -> "Trajectory":
        """Samples with ``t0_us <= t < t1_us`` (half-open; None: unbounded)."""
        i0 = 0 if t0_us is None else int(np.searchsorted(self.t_us, t0_us, side="left"))
        i1 = len(self) if t1_us is None else int(np.searchsorted(self.t_us, t1_us, side="left"))
        return self[i0:max(i0, i1)]

    def with_time_offset(self, dt_us: int) -> "Trajectory":
        """The same poses with every timestamp shifted by ``dt_us`` (int microseconds)."""
        if int(dt_us) != dt_us:
            raise ValueError(f"dt_us must be whole microseconds, got {dt_us!r}")
        return self._new(self.t_us + np.int64(dt_us), self.p_w_b.copy(), self.quat_xyzw.copy())

    def with_continuous_quaternions(self) -> "Trajectory":
        """The same rotations with each quaternion's sign chosen so ``q_i . q_(i-1) >= 0``."""
        q = self.quat_xyzw.copy()
        if len(q) > 1:
            flip = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
            sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
            q *= sign[:, None]
        return self._new(self.t_us.copy(), self.p_w_b.copy(), q)

    def check(self) -> None:
        """Raise TrajectoryError unless timestamps strictly increase and quaternions are unit
        (to 1e-6) and all values are finite."""
        path = self.info.get("path")
        bad = np.flatnonzero(self.t_us[1:] <= self.t_us[:-1])
        if bad.size:
            i = int(bad[0]) + 1
            raise TrajectoryError(path, f"timestamp {self.t_us[i]} us is not later than the "
                                  f"previous sample's {self.t_us[i - 1]} us", position=f"sample {i}")
        finite = np.isfinite(self.p_w_b).all(axis=1) & np.isfinite(self.quat_xyzw).all(axis=1)
        if not finite.all():
            raise TrajectoryError(path, "pose is not finite", position=f"sample {int(np.argmin(finite))}")
        dev = np.abs(np.linalg.norm(self.quat_xyzw, axis=1) - 1.0)
        if np.any(dev > 1e-6):
            i = int(np.argmax(dev))
            raise TrajectoryError(path, f"quaternion norm differs from 1 by {dev[i]:.3g}",
                                  position=f"sample {i}")

    # -- poses as matrices ------------------------------------------------------------------
    def rotations(self) -> Rotation:
        """The rotations world <- body as one scipy Rotation (N)."""
        from scipy.spatial.transform import Rotation
        return Rotation.from_quat(self.quat_xyzw)

    def as_matrices(self) -> np.ndarray:
        """(N, 4, 4) homogeneous ``T_w_b``."""
        T = np.zeros((len(self), 4, 4))
        if len(self):
            T[:, :3, :3] = self.rotations().as_matrix().reshape(-1, 3, 3)
        T[:, :3, 3] = self.p_w_b
        T[:, 3, 3] = 1.0
        return T

    @classmethod
    def from_matrices(cls, t_us, T_w_b, *, atol: float = 1e-6, **kwargs) -> "Trajectory":
        """Build from (N, 4, 4) homogeneous ``T_w_b`` (rotation blocks orthonormal to ``atol``)."""
        from scipy.spatial.transform import Rotation
        T = np.asarray(T_w_b, dtype=np.float64)
        if T.ndim == 2:
            T = T[None]
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"T_w_b must be (N, 4, 4), got {T.shape}")
        R = T[:, :3, :3]
        err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(T) else []
        if len(T) and (np.max(err) > atol or np.any(np.linalg.det(R) <= 0)):
            i = int(np.argmax(err)) if np.max(err) > atol else int(np.argmax(np.linalg.det(R) <= 0))
            raise ValueError(f"T_w_b[{i}] has no rotation block (R^T R - I up to {err[i]:.3g}, "
                             f"det {np.linalg.det(R[i]):.6g})")
        if len(T) and np.abs(T[:, 3, :] - [0, 0, 0, 1]).max() > atol:
            raise ValueError("T_w_b bottom rows must be [0, 0, 0, 1]")
        q = Rotation.from_matrix(R).as_quat() if len(T) else np.zeros((0, 4))
        return cls(np.asarray(t_us), T[:, :3, 3].copy(), q, **kwargs)

    def relative_pose(self, i: int, j: int) -> np.ndarray:
        """(4, 4) ``T_bi_bj = T_w_bi^-1 T_w_bj``: sample j's pose in the frame of sample i."""
        from scipy.spatial.transform import Rotation
        Ri, Rj = Rotation.from_quat(self.quat_xyzw[i]), Rotation.from_quat(self.quat_xyzw[j])
        T = np.eye(4)
        T[:3, :3] = (Ri.inv() * Rj).as_matrix()
        T[:3, 3] = Ri.inv().apply(self.p_w_b[j] - self.p_w_b[i])
        return T

    # -- interpolation ----------------------------------------------------------------------
    def _query_times(self, t_us, outside: str) -> tuple[np.ndarray, np.ndarray]:
        """(query times int64 (M,), inside mask) after checking the trajectory and ``outside``."""
        if outside not in OUTSIDE_CHOICES:
            raise ValueError(f"outside={outside!r}; expected one of {OUTSIDE_CHOICES}")
        tq = np.asarray(t_us)
        if tq.dtype.kind not in "iu":
            if tq.dtype.kind != "f" or not np.all(np.isfinite(tq)) or np.any(tq != np.round(tq)):
                raise TypeError("query times must be whole microseconds (an integer array)")
        tq = tq.astype(np.int64).reshape(-1)
        path = self.info.get("path")
        if len(self) == 0:
            raise TrajectoryError(path, "trajectory is empty")
        if np.any(self.t_us[1:] <= self.t_us[:-1]):
            self.check()
        inside = (tq >= self.t_us[0]) & (tq <= self.t_us[-1])
        if outside == "error" and not inside.all():
            i = int(np.argmin(inside))
            raise TrajectoryError(path, f"time {int(tq[i])} us is outside the trajectory "
                                  f"[{int(self.t_us[0])}, {int(self.t_us[-1])}] us "
                                  "(outside='clip' holds the end poses, 'nan' marks them)",
                                  position=f"query #{i}")
        return tq, inside

    def interpolate(self, t_us, *, outside: str = "error") -> "Trajectory":
        """Poses at the times ``t_us`` (int microseconds, any order; the result keeps it).

        Between neighbouring samples ``a``, ``b`` with ``s = (t - t_a) / (t_b - t_a)``:
        position ``p_a + s (p_b - p_a)``; rotation ``R_a exp(s log(R_a^-1 R_b))`` (slerp along
        the shorter arc, whatever the signs of the stored quaternions). At a sample time the
        sample itself is returned, bit for bit. ``outside``: ``"error"`` raises
        TrajectoryError for a time outside ``[t_0, t_last]``, ``"clip"`` holds the first /
        last pose, ``"nan"`` gives NaN position and quaternion there.
        """
        from scipy.spatial.transform import Rotation
        tq, inside = self._query_times(t_us, outside)
        n = len(self)
        tc = np.clip(tq, self.t_us[0], self.t_us[-1])
        k = np.searchsorted(self.t_us, tc, side="left")
        exact = self.t_us[np.minimum(k, n - 1)] == tc
        p = np.empty((len(tq), 3))
        q = np.empty((len(tq), 4))
        p[exact] = self.p_w_b[k[exact]]
        q[exact] = self.quat_xyzw[k[exact]]
        m = ~exact
        if m.any():
            i0, i1 = k[m] - 1, k[m]
            s = (tc[m] - self.t_us[i0]) / (self.t_us[i1] - self.t_us[i0]).astype(np.float64)
            p[m] = self.p_w_b[i0] + s[:, None] * (self.p_w_b[i1] - self.p_w_b[i0])
            Ra = Rotation.from_quat(self.quat_xyzw[i0])
            rel = (Ra.inv() * Rotation.from_quat(self.quat_xyzw[i1])).as_rotvec()
            qm = (Ra * Rotation.from_rotvec(s[:, None] * rel)).as_quat()
            flip = np.einsum("ij,ij->i", qm, self.quat_xyzw[i0]) < 0
            qm[flip] *= -1.0
            q[m] = qm
        if outside == "nan":
            p[~inside] = np.nan
            q[~inside] = np.nan
        return self._new(tq, p, q)

    # -- velocities -------------------------------------------------------------------------
    def _relative_logs(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """se(3) logs ``(rho, phi)`` of ``T_w_bi^-1 T_w_bj`` for index arrays i, j."""
        from scipy.spatial.transform import Rotation
        Ri = Rotation.from_quat(self.quat_xyzw[i])
        Rj = Rotation.from_quat(self.quat_xyzw[j])
        phi, rho = se3_log(Ri.inv() * Rj, Ri.inv().apply(self.p_w_b[j] - self.p_w_b[i]))
        return rho, phi

    def _sample_twists(self) -> tuple[np.ndarray, np.ndarray]:
        """Body twists ``(omega_b, v_b)`` at the samples, each (N, 3): see :meth:`velocities`."""
        n = len(self)
        if n < 2:
            raise TrajectoryError(self.info.get("path"), f"velocities need at least 2 poses, "
                                  f"the trajectory has {n}")
        if np.any(self.t_us[1:] <= self.t_us[:-1]):
            self.check()
        t_s = (self.t_us - self.t_us[0]).astype(np.float64) * 1e-6
        idx = np.arange(n)
        if n == 2:
            a = np.array([1, 0])
        else:
            # three samples around each one: its neighbours inside, the next two at the ends
            a = np.concatenate([[1], idx[:-2], [n - 2]])
            b = np.concatenate([[2], idx[2:], [n - 3]])
        ra, pa = self._relative_logs(idx, a)
        ha = (t_s[a] - t_s)[:, None]
        if n == 2:  # two poses: one constant twist
            return pa / ha, ra / ha
        rb, pb = self._relative_logs(idx, b)
        hb = (t_s[b] - t_s)[:, None]
        # derivative at 0 of the quadratic through (0, 0), (ha, r_a), (hb, r_b)
        den = ha * hb * (hb - ha)
        return (pa * hb ** 2 - pb * ha ** 2) / den, (ra * hb ** 2 - rb * ha ** 2) / den

    def velocities(self, t_us=None, *, outside: str = "error") -> tuple[np.ndarray, np.ndarray]:
        """``(omega_b, v_w)``: body-frame angular velocity (rad/s) and world-frame linear
        velocity of the body origin (m/s), each (N, 3) at the samples or (M, 3) at ``t_us``.

        At sample i, with its two neighbours (or, at the ends, the next two samples) at time
        offsets ``a``, ``b`` and relative poses ``r_a = log(T_i^-1 T_a)``, ``r_b`` (SE(3) logs,
        body frame), the body twist ``(v_b, omega_b)`` is the derivative at 0 of the quadratic
        through (0, 0), (a, r_a), (b, r_b): ``xi = (r_a b^2 - r_b a^2) / (a b (b - a))`` --
        the central difference for equal spacing, second order for uneven spacing, exact for
        a constant twist (screw motion). ``v_w = R_w_bi v_b``. Two poses give one constant
        twist. At other times the body twist is interpolated linearly between the samples and
        ``v_w = R_w_b(t) v_b(t)`` with the interpolated rotation (``outside`` as in
        :meth:`interpolate`). Rotations between neighbouring samples must stay below pi.
        """
        from scipy.spatial.transform import Rotation
        omega, v_b = self._sample_twists()
        if t_us is None:
            return omega, self.rotations().apply(v_b).reshape(-1, 3)
        tq, inside = self._query_times(t_us, outside)
        x = (self.t_us - self.t_us[0]).astype(np.float64)
        xq = (np.clip(tq, self.t_us[0], self.t_us[-1]) - self.t_us[0]).astype(np.float64)
        om = np.stack([np.interp(xq, x, omega[:, c]) for c in range(3)], axis=1)
        vb = np.stack([np.interp(xq, x, v_b[:, c]) for c in range(3)], axis=1)
        R = Rotation.from_quat(self.interpolate(np.clip(tq, self.t_us[0], self.t_us[-1])).quat_xyzw)
        vq = R.apply(vb).reshape(-1, 3)
        if outside == "nan":
            om[~inside] = np.nan
            vq[~inside] = np.nan
        return om, vq

    def angular_velocity_body(self, t_us=None, *, outside: str = "error") -> np.ndarray:
        """Angular velocity in the body frame, rad/s, (N, 3) or (M, 3): see :meth:`velocities`."""
        return self.velocities(t_us, outside=outside)[0]

    def linear_velocity_world(self, t_us=None, *, outside: str = "error") -> np.ndarray:
        """Velocity of the body origin in the world frame, m/s: see :meth:`velocities`."""
        return self.velocities(t_us, outside=outside)[1]
