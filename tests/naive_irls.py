"""Slow, obviously-correct reference of the compiled IRLS loop of
``pcaflow.vo.egomotion_solvers.robust_linear`` (``_irls_kernel``), written with whole-array
numpy operations straight from the definitions in that module's docstring."""

from __future__ import annotations

import numpy as np

from pcaflow.vo.egomotion_solvers import robust_weights


def _scale(r, floor):
    return max(1.4826 * float(np.median(np.abs(r))), floor)


def naive_irls(J, m, Jt, sigma_dir, theta, loss, k, floor, iterations, tol):
    """IRLS for ``J theta = m`` from ``theta``; heteroscedastic scales ``q`` when ``Jt`` is given."""
    theta = np.array(theta, dtype=float)
    for _ in range(iterations):
        r = J @ theta - m
        if Jt is not None:
            ut = Jt @ theta
            s0 = _scale(r, floor)
            for _ in range(3):          # fixed point of the normalised residuals' scale
                q = np.sqrt(1.0 + (sigma_dir * ut / s0) ** 2)
                s0 = _scale(r / q, floor)
            q = np.sqrt(1.0 + (sigma_dir * ut / s0) ** 2)
        else:
            q = np.ones(len(m))
            s0 = _scale(r, floor)
        w = robust_weights(r / (s0 * q), loss, k)[0] / q ** 2
        new = np.linalg.solve(J.T @ (w[:, None] * J), J.T @ (w * m))
        step = np.linalg.norm(new - theta)
        theta = new
        if step <= tol * (np.linalg.norm(theta) + floor):
            break
    return theta
