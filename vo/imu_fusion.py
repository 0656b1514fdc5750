"""Visual-inertial fusion: preintegrated IMU factors plus scaled visual relative poses (GTSAM).

State per keyframe k (the IMU frame b is the body; the camera is ``T_imu_cam`` from it):
pose ``X(k) = T_g_b`` in a gravity-aligned world g (gravity ``(0, 0, -G)``), velocity ``V(k)``
(m/s, world) and IMU bias ``B(k)`` (accelerometer m/s^2, gyroscope rad/s). Factors:

* ``CombinedImuFactor`` between consecutive keyframes on the IMU samples preintegrated
  on-manifold (Forster et al., TRO 2017, eqs. 26-28 and 44-45; bias random walk inside the
  factor, Carlone et al., ICRA 2014);
* ``BetweenFactorPose3`` per visual measurement, on body poses: ``T_bi_bj = T_b_c M(s) T_c_b``
  with ``M(s) = (R_i_j, s t_i_j)``, noise ``Robust(k, Gaussian(Ad D Sigma D Ad^T))`` where
  ``Ad`` is the adjoint of ``T_b_c`` and ``D = diag(1, 1, 1, s0, s0, s0)`` converts the
  translation covariance to metres at the initial scale ``s0`` (kept fixed while ``s`` is
  estimated: with ``s`` inside the covariance the cost would need a log-determinant term);
* priors: ``X(0)`` with tight position and yaw but loose roll/pitch (the gauge of visual-
  inertial odometry is position and yaw: gravity makes roll and pitch observable), ``B(0)``
  around the initial bias.

Scale ``s`` (metres per visual translation unit): ``u = log s`` is a variable of the graph
(key :data:`SCALE_KEY`); each visual factor is a ``CustomFactor`` with analytic Jacobians
(:func:`_scaled_between`), and one Levenberg-Marquardt solve estimates poses, velocities,
biases and ``u`` together (its iterations driven from Python, where the callbacks see the
caller's ``Values`` instead of a copy per call: :func:`pcaflow.vo.fusion.levenberg_marquardt`). Its minimiser is that of the profile ``min over the rest`` of the
fixed-``s`` graph (:meth:`_ScaledGraph.graph`, also used for a known scale; the tests check
that the joint optimum is the profile's minimum and its marginal the profile's curvature).
Before, a Brent search solved the fixed-``s`` graph about 11 times: on the 6-DoF simulation the
fusion took 0.74 s per 2 s, and the joint solve gives the same scale to 1e-5 in about half the
time.

Initialisation (closed form, after the visual-only pose graph): the gyroscope bias by Gauss-
Newton on the rotation residuals ``Log(R_j^T R_i dR_ij(b_g))``; then velocities, gravity
``g`` and ``s0`` by linear least squares on ``p_j = p_i + v_i dt + g dt^2 / 2 + R_i dP_ij``
and ``v_j = v_i + g dt + R_i dV_ij`` with ``p = s c + R_w_c t_c_b``, and ``|g| = G`` enforced
by re-solving with ``g`` in the tangent plane of its direction (VINS-Mono's gravity
refinement; Qin et al., TRO 2018, Sec. V-B). Pure math: no file I/O, no printing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from pcaflow.datasets.imu import ImuSamples
from pcaflow.errors import ConfigError, TrajectoryError
from pcaflow.geometry import tangent_basis
from pcaflow.vo.fusion import (FusionResult, PoseGraph, RelativePoseMeasurement,
                               levenberg_marquardt, pose3, robust_noise)


@dataclasses.dataclass(frozen=True)
class ImuFusionOptions:
    """IMU noise model and solver settings of :func:`fuse_with_imu`.

    Noise densities are continuous-time (GTSAM's convention: the discrete standard deviation
    of one sample at rate f is ``density * sqrt(f)``). Defaults are the EuRoC / ADIS16448
    Kalibr values, a conservative choice for the MEMS IMUs of event cameras:

    ``gravity_m_s2`` 9.81; ``accel_noise_density`` 2.0e-3 m/s^2/sqrt(Hz);
    ``gyro_noise_density`` 1.6968e-4 rad/s/sqrt(Hz); ``accel_bias_random_walk`` 3.0e-3
    m/s^3/sqrt(Hz); ``gyro_bias_random_walk`` 1.9393e-5 rad/s^2/sqrt(Hz);
    ``integration_sigma`` 1e-4 (GTSAM's integration covariance is its square, per axis).
    Priors: ``accel_bias_prior_sigma`` 0.1 m/s^2 and ``gyro_bias_prior_sigma`` 0.01 rad/s on
    the first bias (around the initial estimate); ``roll_pitch_prior_sigma_rad`` 1.0 (loose)
    and ``gauge_sigma_yaw_rad`` / ``gauge_sigma_pos_m`` 1e-6 on the first pose.
    Scale: ``u = log s`` is a variable of the graph (one Levenberg-Marquardt solve, from the
    closed-form ``s0``; ``scale_std`` from its marginal). Levenberg-Marquardt:
    ``max_iterations`` 100, ``relative_error_tol`` 1e-6, ``absolute_error_tol`` 1e-12 (1e-6
    instead of 1e-10: 8-11 instead of 14-19 iterations on six 6-DoF simulations, the same
    scale to 1e-5 and the same trajectory errors to 0.01).
    ``init_interval_s`` 0.25: the closed-form initialisation uses keyframes about this far
    apart (at least 4), so that visual displacement noise does not bias the scale to zero.
    Observability (see :func:`_check_observable`; independent of the scale's marginal, which
    stays small when the scale is not observable): ``min_translation_snr`` 1.0, the largest
    visual displacement from keyframe 0 over the random-walk standard deviation of the k -> k+1
    translations; ``max_half_scale_ratio`` 1.5, largest ratio of the closed-form scales of the
    first and second half of the keyframes (measured on the simulator: 1.09-1.22 and SNR
    2.1-6.0 on 6-DoF and translation, 1.8-2.3 and SNR 0.22-0.37 on the rotation preset).
    """

    gravity_m_s2: float = 9.81
    accel_noise_density: float = 2.0e-3
    gyro_noise_density: float = 1.6968e-4
    accel_bias_random_walk: float = 3.0e-3
    gyro_bias_random_walk: float = 1.9393e-5
    integration_sigma: float = 1e-4
    accel_bias_prior_sigma: float = 0.1
    gyro_bias_prior_sigma: float = 0.01
    roll_pitch_prior_sigma_rad: float = 1.0
    gauge_sigma_yaw_rad: float = 1e-6
    gauge_sigma_pos_m: float = 1e-6
    max_iterations: int = 100
    init_interval_s: float = 0.25
    relative_error_tol: float = 1e-6
    absolute_error_tol: float = 1e-12
    min_translation_snr: float = 1.0
    max_half_scale_ratio: float = 1.5

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"ImuFusionOptions.{f.name} must be a finite number > 0, "
                                  f"got {value!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class ImuFusionResult:
    """Visual-inertial estimate at the keyframes.

    ``t_us`` int64 (K,) keyframe times as given; ``T_w_c`` (K, 4, 4) camera poses in metres,
    in the world frame fixed by ``T_w_c[0] = prior_pose`` (the frame of ``visual``);
    ``velocity_w_m_s`` (K, 3) IMU velocity in that world frame; ``accel_bias_m_s2`` and
    ``gyro_bias_rad_s`` (K, 3) IMU biases (subtracted from the raw measurements);
    ``scale``: metres per visual translation unit (metric = ``scale`` x visual);
    ``scale_std``: its standard deviation, ``s`` times that of ``u = log s`` from the joint
    marginal (nan when the scale was given); ``initial_scale``: the closed-form ``s0``;
    ``gravity_w`` (3,) unit direction of gravity in the world frame; ``T_g_w`` (4, 4) maps
    world coordinates into the gravity-aligned frame of the solver (z up, gravity ``-z``);
    ``covariances`` (K, 6, 6) marginal covariance of each camera pose in its local tangent
    (rotation rad, translation m) or None; ``iterations``: Levenberg-Marquardt iterations;
    ``final_error``: the
    total graph error at the estimate; ``visual``: the visual-only pose graph it started from.
    """

    t_us: np.ndarray
    T_w_c: np.ndarray
    velocity_w_m_s: np.ndarray
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    scale: float
    scale_std: float
    initial_scale: float
    gravity_w: np.ndarray
    T_g_w: np.ndarray
    covariances: np.ndarray | None
    iterations: int
    final_error: float
    visual: FusionResult


# -- preintegration ---------------------------------------------------------------------------
def preintegration_params(o: ImuFusionOptions) -> gtsam.PreintegrationCombinedParams:
    """GTSAM preintegration parameters: gravity ``(0, 0, -G)`` ("U": z up), the options'
    noise densities squared as continuous-time covariances (isotropic)."""
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(o.gravity_m_s2)
    eye = np.eye(3)
    params.setAccelerometerCovariance(o.accel_noise_density ** 2 * eye)
    params.setGyroscopeCovariance(o.gyro_noise_density ** 2 * eye)
    params.setIntegrationCovariance(o.integration_sigma ** 2 * eye)
    params.setBiasAccCovariance(o.accel_bias_random_walk ** 2 * eye)
    params.setBiasOmegaCovariance(o.gyro_bias_random_walk ** 2 * eye)
    return params


def _checked_imu(imu: ImuSamples, t_us: np.ndarray) -> None:
    if not isinstance(imu, ImuSamples):
        raise TypeError(f"imu must be pcaflow ImuSamples, got {type(imu).__name__}")
    imu.check()
    path = imu.info.get("path")
    if len(imu) < 2:
        raise TrajectoryError(path, f"need at least 2 IMU samples, got {len(imu)}",
                              position=f"sample {len(imu)}")
    if imu.t_us[0] > t_us[0]:
        raise TrajectoryError(path, f"IMU starts at {imu.t_us[0]} us, after the first keyframe "
                              f"({t_us[0]} us)", position="sample 0")
    if imu.t_us[-1] < t_us[-1]:
        raise TrajectoryError(path, f"IMU ends at {imu.t_us[-1]} us, before the last keyframe "
                              f"({t_us[-1]} us)", position=f"sample {len(imu) - 1}")


def preintegrate(imu: ImuSamples, t_us: np.ndarray, params, bias: gtsam.imuBias.ConstantBias
                 ) -> list[gtsam.PreintegratedCombinedMeasurements]:
    """One preintegration per keyframe interval ``[t_k, t_k+1]``.

    The interval is cut at every IMU sample time; on each piece the measurement is the
    linear interpolation of the samples at the piece's midpoint (trapezoidal between samples,
    exact pieces at keyframe times that fall between samples)."""
    t0 = t_us[0]
    inside = imu.t_us[(imu.t_us > t_us[0]) & (imu.t_us < t_us[-1])]
    cuts = np.unique(np.concatenate([t_us, inside]))
    mid = 0.5 * ((cuts[:-1] - t0) + (cuts[1:] - t0)).astype(np.float64)
    dt_s = np.diff(cuts).astype(np.float64) * 1e-6
    ts = (imu.t_us - t0).astype(np.float64)
    acc = np.stack([np.interp(mid, ts, imu.accel_m_s2[:, a]) for a in range(3)], axis=1)
    gyr = np.stack([np.interp(mid, ts, imu.gyro_rad_s[:, a]) for a in range(3)], axis=1)
    owner = np.searchsorted(t_us, cuts[:-1], side="right") - 1
    pims = [gtsam.PreintegratedCombinedMeasurements(params, bias) for _ in range(len(t_us) - 1)]
    for k, a, w, dt in zip(owner, acc, gyr, dt_s):
        pims[k].integrateMeasurement(a, w, dt)
    return pims


# -- closed-form initialisation ---------------------------------------------------------------
def _least_squares(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin |A x - b|`` by the normal equations, columns scaled to unit norm first (a
    few hundred well-conditioned rows; LAPACK's lstsq is needlessly slow on small systems
    under a loaded multi-threaded BLAS)."""
    norms = np.linalg.norm(A, axis=0)
    norms[norms == 0] = 1.0
    As = A / norms
    return np.linalg.solve(As.T @ As, As.T @ b) / norms


def _gyro_bias(pims, R_w_b: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Gyroscope bias (rad/s) minimising ``sum |Log(R_j^T R_i dR_ij(b))|^2`` (Gauss-Newton)."""
    bg = np.zeros(3)
    H1, H2 = np.zeros((9, 9), order="F"), np.zeros((9, 6), order="F")
    for _ in range(iterations):
        A, r = [], []
        bias = gtsam.imuBias.ConstantBias(np.zeros(3), bg)
        for k, pim in enumerate(pims):
            state = gtsam.NavState(gtsam.Rot3(R_w_b[k]), np.zeros(3), np.zeros(3))
            pred = pim.predict(state, bias, H1, H2)
            r.append(gtsam.Rot3.Logmap(gtsam.Rot3(R_w_b[k + 1]).between(pred.attitude())))
            A.append(H2[0:3, 3:6].copy())
        bg = bg + _least_squares(np.concatenate(A), -np.concatenate(r))
    return bg


def _tangent_basis(u: np.ndarray) -> np.ndarray:
    """3x2 basis of the plane orthogonal to the unit gravity direction ``u`` (crossed with x,
    or with y where ``u`` is near x)."""
    return tangent_basis(u, axis=0 if abs(u[0]) < 0.9 else 1)


def _linear_init(pims, R_w_b, c, d, G: float, scale: float | None, path):
    """Velocities (K, 3), gravity (3,) with |g| = G, and scale, in the visual world frame."""
    K = len(c)
    dts = np.array([p.deltaTij() for p in pims])

    def solve(g_fixed, basis):
        # unknowns: v (3K), then gravity (3 free, or 2 tangent coordinates), then scale
        ng = 3 if basis is None else 2
        ns = 0 if scale is not None else 1
        n = 3 * K + ng + ns
        rows, rhs = [], []
        for k, (pim, dt) in enumerate(zip(pims, dts)):
            Ra, Rb = R_w_b[k] @ pim.deltaPij(), R_w_b[k] @ pim.deltaVij()
            dc, dd = c[k + 1] - c[k], d[k + 1] - d[k]
            A = np.zeros((3, n))
            A[:, 3 * k:3 * k + 3] = -dt * np.eye(3)
            gcoef = -0.5 * dt ** 2 * np.eye(3)
            b = Ra - dd
            A[:, 3 * K:3 * K + ng] = gcoef if basis is None else gcoef @ basis
            if basis is not None:
                b = b - gcoef @ g_fixed
            if scale is None:
                A[:, -1] = dc
            else:
                b = b - scale * dc
            rows.append(A / dt), rhs.append(b / dt)
            A = np.zeros((3, n))
            A[:, 3 * k:3 * k + 3] = -np.eye(3)
            A[:, 3 * k + 3:3 * k + 6] = np.eye(3)
            gcoef = -dt * np.eye(3)
            b = Rb.copy()
            A[:, 3 * K:3 * K + ng] = gcoef if basis is None else gcoef @ basis
            if basis is not None:
                b = b - gcoef @ g_fixed
            rows.append(A), rhs.append(b)
        try:
            x = _least_squares(np.concatenate(rows), np.concatenate(rhs))
        except np.linalg.LinAlgError as exc:
            # a singular system: no visual translation at all (rotation-only or failed windows)
            raise TrajectoryError(path, "the visual scale is not observable: the visual-inertial "
                                  "initialisation is singular (no visual translation to scale)"
                                  ) from exc
        g = x[3 * K:3 * K + ng] if basis is None else g_fixed + basis @ x[3 * K:3 * K + ng]
        return x[:3 * K].reshape(K, 3), g, (scale if scale is not None else float(x[-1]))

    v, g, s = solve(None, None)
    if not np.linalg.norm(g) > 0:
        raise TrajectoryError(path, "visual-inertial initialisation found no gravity")
    for _ in range(4):
        g0 = G * g / np.linalg.norm(g)
        v, g, s = solve(g0, _tangent_basis(g0 / G))
    g = G * g / np.linalg.norm(g)
    if not s > 0:
        raise TrajectoryError(path, f"the visual scale is not observable: the visual-inertial "
                              f"initialisation gave a non-positive scale ({s:.3g}): too little "
                              f"translation or acceleration, or inconsistent IMU and "
                              f"visual data (time offset? extrinsic?)")
    return v, g, s


def _check_observable(imu, t_us, sub, params, bias0, R_w_b, c, d, measurements,
                      o: ImuFusionOptions, path) -> None:
    """Raise "the visual scale is not observable" unless (a) the visual translation stands out
    of its noise: ``max_k |c_k - c_0| / sqrt(sum_k tr Cov(t_k,k+1)) >= min_translation_snr``
    (visual units; the k -> k+1 measurements' translation covariances add as a random walk), and
    (b) the closed-form scales of the first and the second half of the initialisation keyframes
    ``sub`` (indices into ``t_us``) agree within ``max_half_scale_ratio`` (skipped with fewer
    than 4 keyframes per half)."""
    disp = float(np.max(np.linalg.norm(c - c[0], axis=1)))
    var = sum(float(np.trace(m.covariance[3:, 3:])) for m in measurements if m.j == m.i + 1)
    snr = disp / np.sqrt(var) if var > 0 else np.inf
    if not snr >= o.min_translation_snr:
        raise TrajectoryError(path, f"the visual scale is not observable: the visual translation "
                              f"(at most {disp:.3g} units from keyframe 0) is {snr:.2f} times its "
                              f"noise ({np.sqrt(var):.3g} units), below {o.min_translation_snr:g}")
    mid = len(sub) // 2
    halves = [sub[:mid + 1], sub[mid:]]
    if min(len(h) for h in halves) < 4:
        return
    scales = []
    for h in halves:
        try:
            scales.append(_linear_init(preintegrate(imu, t_us[h], params, bias0), R_w_b[h], c[h],
                                       d[h], o.gravity_m_s2, None, path)[2])
        except TrajectoryError:
            scales.append(np.nan)
    ratio = max(scales) / min(scales) if all(np.isfinite(scales)) else np.inf
    if not ratio <= o.max_half_scale_ratio:
        raise TrajectoryError(path, f"the visual scale is not observable: the first and second "
                              f"half of the keyframes give scales {scales[0]:.3g} and "
                              f"{scales[1]:.3g} (ratio {ratio:.2f} > {o.max_half_scale_ratio:g})")


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(a @ b)
    if sin < 1e-12:
        if cos > 0:
            return np.eye(3)
        return gtsam.Rot3.Expmap(np.pi * _tangent_basis(a)[:, 0]).matrix()
    return gtsam.Rot3.Expmap(axis / sin * np.arctan2(sin, cos)).matrix()


# -- the graph --------------------------------------------------------------------------------
#: Key of the log scale ``u = log s`` in the joint graph.
SCALE_KEY = gtsam.symbol("s", 0)


def _scaled_between(m: RelativePoseMeasurement, T_b_c: np.ndarray, noise) -> gtsam.CustomFactor:
    """``BetweenFactorPose3`` on ``X(i), X(j)`` whose measured body pose ``Z(u) = T_b_c (R_i_j,
    e^u t_i_j) T_c_b = (R_z, e^u a + c)`` depends on the log scale ``u``: error
    ``Z.localCoordinates(X_i^-1 X_j)`` with analytic Jacobians; ``dZ/du`` in Z's tangent is
    ``(0, R_z^T a e^u)``."""
    R_bc, t_bc = T_b_c[:3, :3], T_b_c[:3, 3]
    R_z = R_bc @ m.R_i_j @ R_bc.T
    a = R_bc @ m.t_i_j
    c = t_bc - R_z @ t_bc
    rot = gtsam.Rot3(R_z)
    dz = np.zeros(6)
    i, j = X(m.i), X(m.j)

    def error(this, values, H):
        s = float(np.exp(values.atVector(SCALE_KEY)[0]))
        Z = gtsam.Pose3(rot, s * a + c)
        Xi, Xj = values.atPose3(i), values.atPose3(j)
        if H is None:
            return Z.localCoordinates(Xi.between(Xj))
        Hi, Hj = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        P = Xi.between(Xj, Hi, Hj)
        Hz, Hp = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        e = Z.localCoordinates(P, Hz, Hp)
        dz[3:] = R_z.T @ a * s
        H[0] = Hp @ Hi
        H[1] = Hp @ Hj
        H[2] = (Hz @ dz).reshape(6, 1)
        return e

    return gtsam.CustomFactor(noise, [i, j, SCALE_KEY], error)
class _ScaledGraph:
    """The IMU factors and priors (fixed), plus the visual factors: for a given scale
    (:meth:`graph`, a known scale and the tests' profile) or with the log scale as a variable
    (:meth:`joint_graph`, the estimate)."""

    def __init__(self, pims, measurements, T_b_c, s0, X0, bias0, robust, robust_k, o):
        self.measurements, self.T_b_c, self.T_c_b = measurements, T_b_c, np.linalg.inv(T_b_c)
        self.robust, self.robust_k = robust, robust_k
        Ad = gtsam.Pose3(self.T_b_c).AdjointMap()
        D = np.diag([1.0, 1.0, 1.0, s0, s0, s0])
        self.noises = [robust_noise(Ad @ D @ m.covariance @ D @ Ad.T, robust, robust_k)
                       for m in measurements]
        fixed = gtsam.NonlinearFactorGraph()
        for k, pim in enumerate(pims):
            fixed.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
        R0 = X0.rotation().matrix()
        cov = np.zeros((6, 6))
        cov[:3, :3] = R0.T @ np.diag([o.roll_pitch_prior_sigma_rad ** 2] * 2
                                     + [o.gauge_sigma_yaw_rad ** 2]) @ R0
        cov[3:, 3:] = o.gauge_sigma_pos_m ** 2 * np.eye(3)
        fixed.add(gtsam.PriorFactorPose3(X(0), X0, gtsam.noiseModel.Gaussian.Covariance(cov)))
        fixed.add(gtsam.PriorFactorConstantBias(B(0), bias0, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, o.accel_bias_prior_sigma), np.full(3, o.gyro_bias_prior_sigma)])))
        self.fixed = fixed

    def joint_graph(self) -> gtsam.NonlinearFactorGraph:
        """The graph with ``u = log s`` as a variable (key :data:`SCALE_KEY`, a 1-vector)."""
        g = gtsam.NonlinearFactorGraph(self.fixed)
        for m, noise in zip(self.measurements, self.noises):
            g.add(_scaled_between(m, self.T_b_c, noise))
        return g

    def graph(self, s: float) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph(self.fixed)
        for m, noise in zip(self.measurements, self.noises):
            M = m.T_i_j()
            M[:3, 3] *= s
            g.add(gtsam.BetweenFactorPose3(X(m.i), X(m.j), pose3(self.T_b_c @ M @ self.T_c_b),
                                           noise))
        return g


def fuse_with_imu(times_us, measurements: Iterable[RelativePoseMeasurement], imu: ImuSamples, *,
                  T_imu_cam=None, prior_pose=None, robust: str | None = "huber",
                  robust_k: float | None = None, scale: float | None = None,
                  covariances: bool = False,
                  options: ImuFusionOptions | None = None,
                  visual: FusionResult | None = None) -> ImuFusionResult:
    """Fuse visual relative poses with IMU samples; estimate the metric scale and gravity.

    ``times_us`` int64 (K >= 3,) keyframe times, in the IMU's time base, covered by ``imu``;
    ``measurements`` as :func:`pcaflow.vo.fusion.fuse_relative_poses` (camera frames,
    translation in visual units); ``imu``: specific force and angular velocity in the IMU
    frame; ``T_imu_cam`` (4, 4): camera-to-IMU transform, metres (identity: camera = IMU);
    ``prior_pose``: ``T_w_c`` of keyframe 0 (translation in metres; identity); ``robust``,
    ``robust_k``: kernel of the visual factors; ``scale``: None to estimate the metres per
    visual unit, or a known value (1.0 for metric visual translations); ``covariances``:
    marginal pose covariances too; ``visual``: the batch visual-only solution of these
    measurements (``fuse_relative_poses(..., method="batch")`` with the same ``prior_pose``,
    ``robust`` and ``robust_k``) when the caller has it, else it is solved here.
    TrajectoryError for bad input (measurement, keyframe or IMU sample named) or a degenerate
    initialisation, ConfigError for bad options.
    """
    o = options or ImuFusionOptions()
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise ConfigError(f"scale must be None or a finite number > 0, got {scale!r}")
    measurements = list(measurements)
    vis_graph = PoseGraph(times_us, measurements, prior_pose=prior_pose, robust=robust,
                          robust_k=robust_k)
    t_us = vis_graph.t_us
    if len(t_us) < 3:
        raise TrajectoryError(None, f"visual-inertial fusion needs at least 3 keyframes, got "
                              f"{len(t_us)}", position=f"keyframe {len(t_us)}")
    _checked_imu(imu, t_us)
    T_b_c = np.eye(4) if T_imu_cam is None else np.asarray(T_imu_cam, dtype=np.float64)
    if T_b_c.shape != (4, 4) or not np.isfinite(T_b_c).all() or \
            np.abs(T_b_c[:3, :3].T @ T_b_c[:3, :3] - np.eye(3)).max() > 1e-6:
        raise ConfigError("T_imu_cam must be a finite (4, 4) rigid transform")
    T_c_b = np.linalg.inv(T_b_c)
    if visual is None:
        visual = vis_graph.optimize()
    elif len(visual.t_us) != len(t_us) or not np.array_equal(visual.t_us, t_us):
        raise ConfigError("visual: a solution for other keyframes than times_us")
    path = imu.info.get("path")

    # closed-form initialisation in the visual world frame
    R_w_c, c = visual.T_w_c[:, :3, :3], visual.T_w_c[:, :3, 3]
    R_w_b = R_w_c @ T_c_b[:3, :3]
    d = R_w_c @ T_c_b[:3, 3]
    params = preintegration_params(o)
    pims = preintegrate(imu, t_us, params, gtsam.imuBias.ConstantBias())
    bg = _gyro_bias(pims, R_w_b)
    bias0 = gtsam.imuBias.ConstantBias(np.zeros(3), bg)
    pims = preintegrate(imu, t_us, params, bias0)
    # The closed form regresses IMU displacements on visual ones; the visual displacement of
    # one short keyframe interval is noisy, and noise in a regressor biases the fitted scale
    # towards zero (regression dilution: 0.24 instead of 2 on 20 ms windows). Over intervals
    # of init_interval_s the displacement dominates the noise.
    step = max(1, int(round(o.init_interval_s * 1e6 / float(np.median(np.diff(t_us))))))
    sub = np.arange(0, len(t_us), step)
    if len(sub) < 4:
        sub = np.unique(np.linspace(0, len(t_us) - 1, min(len(t_us), 4)).round().astype(int))
    pims_sub = pims if len(sub) == len(t_us) else preintegrate(imu, t_us[sub], params, bias0)
    v_sub, g_w, s0 = _linear_init(pims_sub, R_w_b[sub], c[sub], d[sub], o.gravity_m_s2, scale,
                                  path)
    if scale is None:
        _check_observable(imu, t_us, sub, params, bias0, R_w_b, c, d,
                          measurements, o, path)
    v_w = np.stack([np.interp(t_us.astype(float), t_us[sub].astype(float), v_sub[:, a])
                    for a in range(3)], axis=1)

    # gravity-aligned solver frame
    R_g_w0 = _rotation_between(g_w / np.linalg.norm(g_w), np.array([0.0, 0.0, -1.0]))
    initial = gtsam.Values()
    for k in range(len(t_us)):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_g_w0 @ R_w_b[k], R_g_w0 @ (s0 * c[k] + d[k])
        initial.insert(X(k), pose3(T))
        initial.insert(V(k), R_g_w0 @ v_w[k])
        initial.insert(B(k), bias0)
    model = _ScaledGraph(pims, measurements, T_b_c, s0, initial.atPose3(X(0)), bias0, robust,
                         robust_k, o)

    if scale is None:
        graph = model.joint_graph()
        initial.insert(SCALE_KEY, np.array([float(np.log(s0))]))
    else:
        graph = model.graph(float(scale))
    values, iterations = levenberg_marquardt(graph, initial, o, python_factors=scale is None)
    error = float(graph.error(values))
    marginals = gtsam.Marginals(graph, values) if (covariances or scale is None) else None
    if scale is None:
        u = float(values.atVector(SCALE_KEY)[0])
        s = float(np.exp(u))
        if not np.isfinite(s):
            raise TrajectoryError(path, f"the visual scale diverged (start {s0:.3g}): too little "
                                  f"translation or acceleration?")
        scale_std = s * float(np.sqrt(marginals.marginalCovariance(SCALE_KEY)[0, 0]))
    else:
        s, scale_std = float(scale), float("nan")

    # back to the world frame of the visual result: camera 0 at prior_pose
    K = len(t_us)
    T_g_b = np.stack([values.atPose3(X(k)).matrix() for k in range(K)])
    T_g_c = T_g_b @ T_b_c
    T_w_0 = np.eye(4) if prior_pose is None else np.asarray(prior_pose, dtype=np.float64)
    T_w_g = T_w_0 @ np.linalg.inv(T_g_c[0])
    R_w_g = T_w_g[:3, :3]
    biases = [values.atConstantBias(B(k)) for k in range(K)]
    cov = None
    if covariances:
        Ad = gtsam.Pose3(T_c_b).AdjointMap()
        cov = np.stack([Ad @ marginals.marginalCovariance(X(k)) @ Ad.T for k in range(K)])
    return ImuFusionResult(
        t_us=t_us.copy(), T_w_c=T_w_g @ T_g_c,
        velocity_w_m_s=np.stack([R_w_g @ values.atVector(V(k)) for k in range(K)]),
        accel_bias_m_s2=np.stack([b.accelerometer() for b in biases]),
        gyro_bias_rad_s=np.stack([b.gyroscope() for b in biases]),
        scale=s, scale_std=scale_std, initial_scale=float(s0),
        gravity_w=R_w_g @ np.array([0.0, 0.0, -1.0]), T_g_w=np.linalg.inv(T_w_g),
        covariances=cov, iterations=iterations,
        final_error=error, visual=visual)
