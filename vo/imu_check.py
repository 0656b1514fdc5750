"""Do the IMU's axes agree with the camera's? The gyroscope against the visual rotation.

The VO fuses an IMU whose samples are taken to be in the camera frame (every reader maps its
format's axes to it: docs/formats.md). A reader's convention that does not hold for a camera,
or an IMU mounted turned, would make the fusion follow a rotation the images contradict.
:func:`check_imu_axes` compares, over the windows with a measured angular velocity, the
visual ``omega`` with the gyroscope's mean rate over the same window mapped by each of the 48
signed axis permutations ``P`` (the identity is the mapping as given), a constant bias
removed (the median difference): the residual of a mapping is the median norm of
``omega - P g - b``. The axes are called contradicted when another mapping explains the
visual rotation :data:`AXES_RATIO` times better than the identity while its own residual is a
small share (:data:`MAX_EXPLAINED_SHARE`) of the visual rotation, so that the rotation is seen
well above the visual errors; otherwise (the identity best, a rotation too small to tell,
fewer than :data:`MIN_WINDOWS` windows) the IMU is fused as before.

Measured (docs/algorithms.md): on simulated runs (IMU in the camera frame) the identity is
the best mapping with residuals 0.015-0.023 rad/s (boxes 0.061), the next best 0.04-0.28; with
the gyro's x and z negated the identity's residual is 0.36-0.98 rad/s and the negation's
0.015-0.019; on the real IMU_translBoxes (|omega| about 0.1 rad/s, visual errors as large)
every mapping scores 0.17-0.18 rad/s: too little rotation to tell, fused as given.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

#: Window models that measured the window's rotation from its own events.
MEASURED_MODELS = ("planar", "general", "rotation")
#: Windows with a measured rotation and gyro samples needed for a verdict.
MIN_WINDOWS = 8
#: How many times better than the identity another mapping must explain the visual rotation.
AXES_RATIO = 3.0
#: The better mapping's residual must be at most this share of the median visual |omega|.
MAX_EXPLAINED_SHARE = 0.5


@dataclasses.dataclass(frozen=True)
class ImuAxesCheck:
    """What :func:`check_imu_axes` found: ``windows`` compared, the residuals (rad/s) of the
    mapping as given (``identity_rad_s``) and of the best one (``best_rad_s``, ``best``: the
    3x3 signed permutation, camera = ``best`` @ imu), the gyro bias that mapping implies
    (rad/s, camera frame), the median visual |omega| and ``contradicted``."""

    windows: int
    identity_rad_s: float
    best: np.ndarray
    best_rad_s: float
    bias_rad_s: np.ndarray
    visual_rad_s: float
    contradicted: bool

    def mapping(self) -> str:
        """The best mapping as the IMU axes each camera axis is, e.g. ``(-x, +y, -z)``."""
        names = "xyz"
        return "(" + ", ".join(f"{'+' if row[j] > 0 else '-'}{names[j]}"
                               for row in self.best for j in np.flatnonzero(row)) + ")"

    def describe(self) -> str:
        return (f"the gyro matches the visual rotation {self.identity_rad_s / self.best_rad_s:.0f}x "
                f"better with the camera axes taken as the IMU's {self.mapping()} than as given "
                f"(median residual {self.best_rad_s:.3f} against {self.identity_rad_s:.3f} rad/s "
                f"over {self.windows} windows, visual |omega| {self.visual_rad_s:.3f} rad/s): the "
                f"IMU's axes are not the camera's (the reader's axis convention does not hold "
                f"for this camera, or the IMU is mounted turned)")


def _signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            P[np.arange(3), perm] = signs
            out.append(P)
    return out


def check_imu_axes(records, imu) -> ImuAxesCheck | None:
    """Compare the windows' visual angular velocity with ``imu``'s gyroscope (module doc).

    ``records``: :class:`~pcaflow.vo.frontend.WindowRecord` (those whose model measured the
    window from its own events, ``planar``, ``general`` or ``rotation``, are used); ``imu``:
    :class:`~pcaflow.datasets.imu.ImuSamples`. None when fewer than :data:`MIN_WINDOWS`
    windows have a measured rotation and gyro samples."""
    om, gyro = [], []
    for r in records:
        if not (r.valid and r.model in MEASURED_MODELS):
            continue
        a, b = np.searchsorted(imu.t_us, [r.t_start_us, r.t_end_us])
        if b > a and np.all(np.isfinite(r.omega_rad_s)):
            om.append(r.omega_rad_s)
            gyro.append(imu.gyro_rad_s[a:b].mean(axis=0))
    if len(om) < MIN_WINDOWS:
        return None
    om, gyro = np.array(om, float), np.array(gyro, float)
    scored = []
    for P in _signed_permutations():
        d = om - gyro @ P.T
        bias = np.median(d, axis=0)
        scored.append((float(np.median(np.linalg.norm(d - bias, axis=1))), P, bias))
    identity = next(s for s in scored if np.array_equal(s[1], np.eye(3)))
    best = min(scored, key=lambda s: s[0])
    visual = float(np.median(np.linalg.norm(om, axis=1)))
    contradicted = bool(best[1] is not identity[1] and identity[0] > AXES_RATIO * best[0]
                        and best[0] <= MAX_EXPLAINED_SHARE * visual)
    return ImuAxesCheck(len(om), identity[0], best[1], best[0], best[2], visual, contradicted)
