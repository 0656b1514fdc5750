"""Association of an estimated trajectory with ground truth, and their alignment.

Association pairs estimated poses with ground-truth poses by time; alignment finds the transform
of the estimate's world frame into the ground truth's world frame: Umeyama (1991) in SE(3) or
Sim(3), or position-and-yaw (4 degrees of freedom, for visual-inertial runs whose world z is
already the gravity axis). Both return new trajectories and never modify their inputs.

Conventions (as :mod:`pcaflow.datasets.trajectory`): poses ``T_w_b``, positions in metres,
quaternions Hamilton ``x y z w``, times int64 microseconds in each trajectory's own time base.
An alignment maps an estimated pose to ``T' = S T`` with ``S = [[s R, t], [0, 1]]``: position
``p' = s R p + t``, rotation ``R' = R R_w_b`` (evo's ``align(correct_scale=True)``: scale first,
then the rigid transform).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import ConfigError, TrajectoryError

#: Default association tolerance: 10 ms, as evo's ``max_diff=0.01`` s.
DEFAULT_MAX_DIFF_US = 10_000
ASSOCIATION_METHODS = ("nearest", "interpolate")
ALIGN_METHODS = ("sim3", "se3", "posyaw", "none")


# -- association ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Association:
    """Estimated and ground-truth poses paired one to one, in the estimate's time order.

    ``est``, ``gt``: trajectories of equal length K, ``est[k]`` paired with ``gt[k]``; each keeps
    its own time base (``gt.t_us[k] ~ est.t_us[k] + offset_us``). ``est_index``, ``gt_index``:
    int64 (K,) indices into the input trajectories (for ``"interpolate"``, ``gt_index`` is the
    ground-truth sample nearest in time to the interpolated pose). ``dt_us``: int64 (K,)
    ``gt time - (est time + offset_us)``; zero for interpolated poses. ``method``,
    ``max_diff_us``, ``offset_us``: the settings used.
    """

    est: Trajectory
    gt: Trajectory
    est_index: np.ndarray
    gt_index: np.ndarray
    dt_us: np.ndarray
    method: str
    max_diff_us: int
    offset_us: int

    def __len__(self) -> int:
        return len(self.est_index)


def _checked(traj: Trajectory, role: str) -> None:
    if not isinstance(traj, Trajectory):
        raise TypeError(f"{role} must be a pcaflow Trajectory, got {type(traj).__name__}")
    if len(traj) == 0:
        raise TrajectoryError(traj.info.get("path"), f"{role} trajectory is empty")
    traj.check()


def _whole_us(value, name: str, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or int(value) != value:
        raise ConfigError(f"{name} must be whole microseconds, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name} must be >= {minimum}, got {value}")
    return value


def nearest_matches(short_us: np.ndarray, long_us: np.ndarray,
                    max_diff_us: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique nearest-neighbour matches of sorted times ``short_us`` into sorted ``long_us``.

    Each time in ``short_us`` takes the nearest time in ``long_us`` (on a tie the earlier one,
    as evo's ``matching_time_indices``) when it is at most ``max_diff_us`` away. A ``long_us``
    sample claimed by several ``short_us`` times is kept only for the closest of them (on a
    tie the earliest), so the matching is one to one -- evo keeps such duplicates; the two
    agree whenever the short series is sparser than the tolerance. Returns int64 index arrays
    ``(i_short, i_long)``, both increasing.
    """
    short_us = np.asarray(short_us, np.int64)
    long_us = np.asarray(long_us, np.int64)
    n = len(long_us)
    if len(short_us) == 0 or n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    hi = np.clip(np.searchsorted(long_us, short_us, side="right"), 0, n - 1)
    lo = np.maximum(hi - 1, 0)
    d_hi = np.abs(long_us[hi] - short_us)
    d_lo = np.abs(short_us - long_us[lo])
    take_hi = d_hi < d_lo
    j = np.where(take_hi, hi, lo)
    d = np.where(take_hi, d_hi, d_lo)
    ok = d <= max_diff_us
    i = np.flatnonzero(ok).astype(np.int64)
    j, d = j[ok].astype(np.int64), d[ok]
    if len(j) > 1:
        # j is non-decreasing in i: among equal j keep the smallest d, then the smallest i
        order = np.lexsort((i, d, j))
        first = np.ones(len(order), bool)
        first[1:] = j[order][1:] != j[order][:-1]
        keep = np.sort(order[first])
        i, j = i[keep], j[keep]
    return i, j


def associate(est: Trajectory, gt: Trajectory, *, max_diff_us: int = DEFAULT_MAX_DIFF_US,
              offset_us: int = 0, method: str = "nearest") -> Association:
    """Pair the poses of ``est`` with those of ``gt`` by time.

    ``offset_us`` (int microseconds) is added to the estimate's times before matching: an
    estimated pose stamped ``t`` is compared with ground truth at ``t + offset_us``.

    ``method="nearest"`` (evo's ``associate_trajectories`` with ``SyncMethod.nearest_time``):
    the trajectory with fewer poses (the estimate when both have as many) is matched into the
    other by :func:`nearest_matches` with tolerance ``max_diff_us``; pairs are unique.

    ``method="interpolate"``: ground truth is interpolated at every estimated time
    ``t + offset_us`` whose two bracketing ground-truth samples are both within
    ``max_diff_us`` of it (a sample exactly at that time is used as it is): linear in position,
    slerp in rotation (:meth:`Trajectory.interpolate`). For dense ground truth (mocap at 100 Hz
    and more); where the gap exceeds ``2 * max_diff_us`` the estimated pose is left out.

    Raises TrajectoryError when a trajectory is malformed or no pose could be paired.
    """
    if method not in ASSOCIATION_METHODS:
        raise ConfigError(f"association method {method!r}; expected one of {ASSOCIATION_METHODS}")
    max_diff_us = _whole_us(max_diff_us, "max_diff_us", minimum=0)
    offset_us = _whole_us(offset_us, "offset_us")
    _checked(est, "estimated")
    _checked(gt, "ground-truth")
    t_est = est.t_us + np.int64(offset_us)
    if method == "nearest":
        if len(est) > len(gt):
            i_gt, i_est = nearest_matches(gt.t_us, t_est, max_diff_us)
        else:
            i_est, i_gt = nearest_matches(t_est, gt.t_us, max_diff_us)
        gt_out = gt[i_gt]
        dt = gt.t_us[i_gt] - t_est[i_est]
    else:
        n = len(gt)
        k = np.searchsorted(gt.t_us, t_est, side="left")
        exact = (k < n) & (gt.t_us[np.minimum(k, n - 1)] == t_est)
        inner = (k > 0) & (k < n)
        kc = np.clip(k, 1, n - 1)
        close = (t_est - gt.t_us[kc - 1] <= max_diff_us) & (gt.t_us[kc] - t_est <= max_diff_us)
        ok = exact | (inner & close)
        i_est = np.flatnonzero(ok).astype(np.int64)
        kk, tq = kc[ok], t_est[ok]
        nearer_hi = exact[ok] | (gt.t_us[kk] - tq < tq - gt.t_us[kk - 1])
        i_gt = np.where(exact[ok], np.minimum(k[ok], n - 1),
                        np.where(nearer_hi, kk, kk - 1)).astype(np.int64)
        gt_out = gt.interpolate(tq) if len(tq) else gt[i_gt]
        dt = np.zeros(len(i_est), np.int64)
    if len(i_est) == 0:
        raise TrajectoryError(est.info.get("path") or gt.info.get("path"),
                              f"no estimated pose has ground truth within {max_diff_us} us "
                              f"(offset {offset_us} us, method {method!r}): estimate spans "
                              f"[{int(t_est[0])}, {int(t_est[-1])}] us, ground truth "
                              f"[{int(gt.t_us[0])}, {int(gt.t_us[-1])}] us")
    return Association(est[i_est], gt_out, i_est, i_gt, dt, method, max_diff_us, offset_us)


# -- alignment --------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Alignment:
    """The similarity ``S = [[scale R_gt_est, t_gt_est_m], [0, 1]]`` from the estimate's world
    frame to the ground truth's: ``p_gt ~ scale R_gt_est p_est + t_gt_est_m``.

    ``method``: "sim3", "se3", "posyaw" or "none"; ``n_used``: poses the fit used (the first
    ``n_used`` of the associated ones).
    """

    method: str
    R_gt_est: np.ndarray
    t_gt_est_m: np.ndarray
    scale: float
    n_used: int

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) ``S``."""
        S = np.eye(4)
        S[:3, :3] = self.scale * self.R_gt_est
        S[:3, 3] = self.t_gt_est_m
        return S

    def apply(self, traj: Trajectory) -> Trajectory:
        """``traj`` mapped by ``S``: ``p' = s R p + t``, ``R' = R R_w_b`` (a new Trajectory)."""
        p = self.scale * traj.p_w_b @ self.R_gt_est.T + self.t_gt_est_m
        q = (Rotation.from_matrix(self.R_gt_est) * traj.rotations()).as_quat() if len(traj) \
            else np.zeros((0, 4))
        return Trajectory(traj.t_us.copy(), p, q.reshape(-1, 4), repairs=traj.repairs,
                          info={**traj.info, "aligned": self.method})


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool,
            path: str | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` minimising ``sum_i |dst_i - (s R src_i + t)|^2``.

    Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE PAMI 13(4), 1991: means (eqs. 34-35), variance of ``src`` (eq. 36),
    covariance ``Sigma = (1/n) sum (dst_i - mu_d)(src_i - mu_s)^T`` (eq. 38), its SVD
    ``U D V^T``, ``S = diag(1, 1, det(U) det(V) < 0 ? -1 : 1)`` (eq. 43, a proper rotation
    even for mirrored data), ``R = U S V^T`` (eq. 40), ``s = tr(D S) / sigma_s^2`` (eq. 42) or 1,
    ``t = mu_d - s R mu_s`` (eq. 41). ``src``, ``dst``: (n, 3) metres. Raises TrajectoryError
    when the points are collinear or coincide (the rotation is then not determined).
    """
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"point sets differ in shape: {src.shape} vs {dst.shape}")
    n = len(src)
    if n < 3:
        raise TrajectoryError(path, f"Umeyama alignment needs at least 3 positions, got {n}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(np.sum(xs * xs)) / n
    cov = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(cov)
    if not D[0] > 0 or D[1] <= 1e-12 * D[0]:
        raise TrajectoryError(path, f"the {n} positions used for alignment are collinear or "
                              "coincide: the rotation is not determined (use more poses, "
                              "a trajectory that turns, or align='none')")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def best_yaw(M: np.ndarray) -> float:
    """The angle (rad) of the rotation about z closest to the 3x3 matrix ``M``:
    ``argmax_theta tr(Rz(theta)^T M) = atan2(M10 - M01, M00 + M11)``."""
    return float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))


def yaw_alignment(src: np.ndarray, dst: np.ndarray,
                  path: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation about z and translation, ``dst_i ~ Rz(theta) src_i + t``.

    With centred points and ``C = sum (dst_i - mu_d)(src_i - mu_s)^T``, ``theta =`` :func:`best_yaw`
    of ``C`` (only the x-y block of C depends on theta), ``t = mu_d - Rz mu_s``. The 4-DoF
    alignment of rpg_trajectory_evaluation (``posyaw``; Zhang & Scaramuzza, IROS 2018).
    Raises TrajectoryError when all points have the same x-y position.
    """
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(src) < 2:
        raise TrajectoryError(path, f"position-yaw alignment needs at least 2 positions, "
                              f"got {len(src)} (or use n_align=1 to align the first pose)")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    C = (dst - mu_d).T @ (src - mu_s)
    if np.hypot(C[1, 0] - C[0, 1], C[0, 0] + C[1, 1]) <= 1e-12 * max(np.abs(C).max(), 1e-300):
        raise TrajectoryError(path, "the positions used for alignment do not move in x-y: "
                              "the yaw is not determined")
    R = _rot_z(best_yaw(C))
    return R, mu_d - R @ mu_s


def align_trajectory(est: Trajectory, gt: Trajectory, method: str = "sim3",
                     n_align: int | None = None) -> tuple[Alignment, Trajectory]:
    """Align associated ``est`` to ``gt`` (equal lengths, pose k with pose k).

    ``method``: ``"sim3"`` (Umeyama with scale), ``"se3"`` (Umeyama, scale 1), ``"posyaw"``
    (rotation about the world z axis plus translation, :func:`yaw_alignment`), ``"none"``.
    ``n_align``: fit on the first n poses only (None: all). With ``n_align=1`` "se3" takes the
    first pose's full transform ``T_gt0 T_est0^-1`` and "posyaw" its position and the yaw of
    ``R_gt0 R_est0^-1`` (as rpg_trajectory_evaluation); "sim3" needs at least 3 poses.
    Returns the :class:`Alignment` and the aligned estimate.
    """
    if method not in ALIGN_METHODS:
        raise ConfigError(f"alignment method {method!r}; expected one of {ALIGN_METHODS}")
    if len(est) != len(gt):
        raise ValueError(f"associated trajectories differ in length: {len(est)} vs {len(gt)}; "
                         "associate() them first")
    path = est.info.get("path")
    n = len(est)
    if n_align is not None:
        if isinstance(n_align, bool) or int(n_align) != n_align or n_align < 1:
            raise ConfigError(f"n_align must be a positive integer or None, got {n_align!r}")
        n_align = min(int(n_align), n)
    m = n if n_align is None else n_align
    if method == "none":
        a = Alignment("none", np.eye(3), np.zeros(3), 1.0, 0)
    elif m == 1 and method in ("se3", "posyaw"):
        R_rel = (gt.rotations()[0] * est.rotations()[0].inv()).as_matrix()
        R = R_rel if method == "se3" else _rot_z(best_yaw(R_rel))
        a = Alignment(method, R, gt.p_w_b[0] - R @ est.p_w_b[0], 1.0, 1)
    elif method == "posyaw":
        R, t = yaw_alignment(est.p_w_b[:m], gt.p_w_b[:m], path)
        a = Alignment(method, R, t, 1.0, m)
    else:
        if m < 3:
            raise ConfigError(f"{method} alignment needs n_align >= 3 (got {m})")
        R, t, s = umeyama(est.p_w_b[:m], gt.p_w_b[:m], with_scale=method == "sim3", path=path)
        a = Alignment(method, R, t, s, m)
    return a, a.apply(est)


# -- is the alignment determined? -------------------------------------------------------------
#: Largest 1-sigma uncertainty (degrees) of an alignment's rotation about its least determined
#: axis for which the alignment counts as determined. The alignment's rotation error goes into
#: every pose's rotation error; a well-excited run gives tenths of a degree (0.19 deg on the
#: simulator's 1.5 s 6-DoF run), a 1.5 s real ECD clip that only rotates 22 deg.
MAX_ALIGN_ROT_SIGMA_DEG = 2.0
#: What :func:`align_checked` does with a degenerate alignment: "origin" aligns the first pose
#: instead (evo's ``--align_origin``: ``T_gt0 T_est0^-1``; for "posyaw" its position and yaw;
#: for "sim3" its rotation, with scale and translation fitted to the positions), "keep" keeps
#: the requested one (the check still says it is degenerate), "error" raises.
ON_DEGENERATE = ("origin", "keep", "error")
#: Parameters of each fitted alignment (rotation, translation, scale).
_ALIGN_DOF = {"sim3": 7, "se3": 6, "posyaw": 4}


@dataclasses.dataclass(frozen=True, eq=False)
class AlignmentCheck:
    """How well the positions used determine an alignment (:func:`check_alignment`).

    ``requested``: the method asked for; ``n_used``: poses the fit used; ``path_length_m``,
    ``spread_m``: ground-truth path over those poses and the RMS distance of their positions
    from their centroid (m); ``singular_values_m2``: (3,) of Umeyama's centred cross-covariance
    of the positions used (eq. 38, m^2; a small second one: collinear, a small first one: they
    coincide); ``residual_m``: per-coordinate RMS residual of the fit, over its ``3 n - dof``
    degrees of freedom (m); ``rot_sigma_deg``: linearised 1-sigma of the fitted rotation about
    its least determined axis (deg; see :func:`check_alignment`); ``limit_deg``: the limit it
    was held to; ``degenerate``, ``reason`` (why, "" when determined); ``action``: what was
    done instead ("" when nothing was); ``used``: the method of the alignment applied.
    """

    requested: str
    n_used: int
    path_length_m: float
    spread_m: float
    singular_values_m2: np.ndarray
    residual_m: float
    rot_sigma_deg: float
    limit_deg: float
    degenerate: bool
    reason: str = ""
    action: str = ""
    used: str = ""

    @property
    def message(self) -> str:
        """One line for the user: "" when the alignment is determined."""
        if not self.degenerate:
            return ""
        return f"{self.requested} alignment is degenerate: {self.reason}" + \
            (f"; {self.action}" if self.action else "")


def _length(x_m: float) -> str:
    return f"{x_m:.3g} m" if abs(x_m) >= 1 else f"{x_m * 1000:.3g} mm"


def check_alignment(est: Trajectory, gt: Trajectory, alignment: Alignment, *,
                    limit_deg: float = MAX_ALIGN_ROT_SIGMA_DEG) -> AlignmentCheck:
    """Whether the first ``alignment.n_used`` positions of associated ``est`` and ``gt``
    determine ``alignment`` (fitted by :func:`align_trajectory`).

    A position fit determines a rotation only as far as the points spread across each axis:
    with residual ``sigma`` per coordinate (``|gt - S est|^2`` summed over the ``n`` poses,
    over ``3 n - dof`` degrees of freedom, dof 7 / 6 / 4), the rotation's information about
    an axis is ``n (tr C - u^T C u) / sigma^2`` for the covariance ``C`` of the aligned
    positions, least about the principal axis: ``sigma_theta = sigma / sqrt(n (l2 + l3))``
    (eigenvalues l1 >= l2 >= l3 of C); for "posyaw" ``sigma / sqrt(n (Cxx + Cyy))``. A Sim(3)
    scale's relative 1-sigma, ``sigma / sqrt(n tr C)``, is never larger than ``sigma_theta``
    in radians, so the rotation decides. Degenerate when ``sigma_theta > limit_deg``, or when
    there are no residual degrees of freedom to tell. "none" and one-pose alignments are
    always determined.
    """
    m = alignment.n_used
    pe, pg = est.p_w_b[:m], gt.p_w_b[:m]
    length = float(np.linalg.norm(np.diff(pg, axis=0), axis=1).sum()) if m > 1 else 0.0
    spread = float(np.sqrt(np.mean(np.sum((pg - pg.mean(axis=0)) ** 2, axis=1)))) if m else 0.0
    sv = (np.linalg.svd((pg - pg.mean(axis=0)).T @ (pe - pe.mean(axis=0)) / m, compute_uv=False)
          if m else np.zeros(3))
    base = dict(requested=alignment.method, n_used=m, path_length_m=length, spread_m=spread,
                singular_values_m2=sv, limit_deg=float(limit_deg), used=alignment.method)
    dof = _ALIGN_DOF.get(alignment.method)
    if dof is None or m <= 1:
        return AlignmentCheck(**base, residual_m=float("nan"), rot_sigma_deg=0.0, degenerate=False)
    model = alignment.scale * pe @ alignment.R_gt_est.T + alignment.t_gt_est_m
    free = 3 * m - dof
    if free < 1:
        return AlignmentCheck(**base, residual_m=float("nan"), rot_sigma_deg=float("inf"),
                              degenerate=True, reason=f"{m} poses leave no residual to tell "
                              f"whether its {dof} parameters are determined")
    sigma = float(np.sqrt(np.sum((pg - model) ** 2) / free))
    xa = model - model.mean(axis=0)
    C = xa.T @ xa / m
    if alignment.method == "posyaw":
        info = m * (C[0, 0] + C[1, 1])
        across = "in x-y"
    else:
        lam = np.sort(np.linalg.eigvalsh(C))
        info = m * max(lam[0] + lam[1], 0.0)
        across = "across their main axis"
    rot_sigma = float(np.degrees(sigma / np.sqrt(info))) if info > 0 else float("inf")
    if sigma == 0.0:
        rot_sigma = 0.0
    bad = not rot_sigma <= limit_deg
    reason = ""
    if bad:
        reason = (f"the {m} poses used move {_length(length)} (ground truth) and spread "
                  f"{_length(float(np.sqrt(info / m)))} {across}: they determine its rotation "
                  f"only to ±{rot_sigma:.3g} deg (1 sigma; limit {limit_deg:g} deg) at a "
                  f"residual of {_length(sigma)}")
    return AlignmentCheck(**base, residual_m=sigma, rot_sigma_deg=rot_sigma, degenerate=bad,
                          reason=reason)


def align_checked(est: Trajectory, gt: Trajectory, method: str = "sim3",
                  n_align: int | None = None, *, limit_deg: float = MAX_ALIGN_ROT_SIGMA_DEG,
                  on_degenerate: str = "origin") -> tuple[Alignment, Trajectory, AlignmentCheck]:
    """:func:`align_trajectory`, then :func:`check_alignment`; a degenerate alignment (also
    one the fit cannot make: fewer than 3 poses, collinear or coinciding positions) is handled
    as ``on_degenerate`` says (:data:`ON_DEGENERATE`): "origin" aligns the first pose instead
    (SE(3) ``T_gt0 T_est0^-1``, scale 1; for "posyaw" the first position and yaw; for "sim3"
    the first pose's rotation ``R_gt0 R_est0^-1`` with the least-squares scale and translation
    of the positions given it, so that an estimate of unknown scale still gets one), "keep"
    keeps it (raising the fit's own error when there is none), "error" raises
    TrajectoryError. Returns the alignment applied, the aligned estimate and the check (its
    ``action`` and ``used`` say what was done)."""
    if on_degenerate not in ON_DEGENERATE:
        raise ConfigError(f"on_degenerate {on_degenerate!r}; expected one of {ON_DEGENERATE}")
    if not (np.isfinite(limit_deg) and limit_deg > 0):
        raise ConfigError(f"the alignment's rotation limit must be positive degrees, got "
                          f"{limit_deg!r}")
    if n_align is not None and (isinstance(n_align, bool) or int(n_align) != n_align
                                or n_align < 1):
        raise ConfigError(f"n_align must be a positive integer or None, got {n_align!r}")
    m = len(est) if n_align is None else min(int(n_align), len(est))
    try:
        if method in ("sim3", "se3") and 1 < m < 3:
            raise TrajectoryError(est.info.get("path"), f"{m} poses to align: a {method} fit "
                                  "needs at least 3")
        a, est_al = align_trajectory(est, gt, method, n_align)
        check = check_alignment(est, gt, a, limit_deg=limit_deg)
        failed = None
    except (TrajectoryError, ConfigError) as exc:
        if method not in ALIGN_METHODS or on_degenerate == "keep":
            raise
        a = est_al = None
        failed = exc
        check = AlignmentCheck(method, m, float("nan"), float("nan"), np.full(3, np.nan),
                               float("nan"), float("inf"), float(limit_deg), True,
                               reason=str(getattr(exc, "detail", exc)))
    if not check.degenerate or on_degenerate == "keep":
        return a, est_al, check
    if on_degenerate == "error":
        raise TrajectoryError(est.info.get("path"), check.message + " (align on more poses, "
                              "choose another alignment, or accept the first pose's)") from failed
    first = "posyaw" if method == "posyaw" else "se3"
    a, est_al = align_trajectory(est, gt, first, n_align=1)
    what = ("its position and yaw" if first == "posyaw"
            else "SE(3), scale 1, as evo's --align_origin")
    if method == "sim3" and m >= 2:
        # an estimate of unknown scale still needs one: the positions fix a scale (and
        # translation) far better than a rotation, given the first pose's rotation
        src = est.p_w_b[:m] @ a.R_gt_est.T
        dst = gt.p_w_b[:m]
        xs, xd = src - src.mean(axis=0), dst - dst.mean(axis=0)
        ss = float(np.sum(xs * xs))
        scale = float(np.sum(xs * xd) / ss) if ss > 0 else 0.0
        if scale > 0:
            a = Alignment("sim3", a.R_gt_est, dst.mean(axis=0) - scale * src.mean(axis=0),
                          scale, 1)
            est_al = a.apply(est)
            first = "sim3"
            what = (f"its rotation, with scale {scale:.4g} and translation fitted to the "
                    f"{m} positions")
    check = dataclasses.replace(check, used=first, action=f"aligned the first pose instead "
                                f"({what})")
    return a, est_al, check
