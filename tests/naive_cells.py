"""Slow, obviously-correct reference of the compiled per-cell statistics and evaluation of
``pcaflow.vo.egomotion_solvers.CellProblem`` (``_cell_sums``, ``_cell_evaluate``), in
whole-array numpy from the definitions in that class's docstring."""

from __future__ import annotations

import numpy as np


def naive_cell_sums(c, b, m, w, cell, n_cells):
    """``sum w c c^T`` (J, 3, 3), ``sum w c b^T`` (J, 3, q), ``sum w m c`` (J, 3) per cell."""
    q = b.shape[1]
    Ccc = np.zeros((n_cells, 3, 3))
    Ccb = np.zeros((n_cells, 3, q))
    Ccm = np.zeros((n_cells, 3))
    for j in range(n_cells):
        sel = cell == j
        wc = w[sel, None] * c[sel]
        Ccc[j] = wc.T @ c[sel]
        Ccb[j] = wc.T @ b[sel]
        Ccm[j] = wc.T @ m[sel]
    return Ccc, Ccb, Ccm


def naive_cell_evaluate(T, Ccc, Ccb, Ccm, Bbb, ridge, Bbm, mm, eps, rounds):
    """Cost, omega, sigma and active cells for each direction of ``T``: with ``sigma``
    eliminated per cell, the omega normal equations over the active cells (``sigma > 0``,
    at most ``rounds`` rounds until the set repeats), then the clamped ``sigma`` and the cost
    ``mm - 2 omega . Bbm + omega^T Bbb omega + sum_j (sigma_j^2 saa_j + 2 sigma_j (g_j . omega
    - s_j))``."""
    K, J, q = len(T), len(Ccc), Ccb.shape[2]
    cost = np.empty(K)
    omegas = np.empty((K, q))
    sigmas = np.zeros((K, J))
    acts = np.zeros((K, J), bool)
    for k, t in enumerate(T):
        saa = np.einsum("a,jab,b->j", t, Ccc, t)
        g = np.einsum("a,jae->je", t, Ccb)
        s = Ccm @ t
        ok = saa > eps
        act = ok.copy()
        for _ in range(rounds):
            N = Bbb + ridge - sum(np.outer(g[j], g[j]) / saa[j] for j in np.flatnonzero(act))
            rhs = Bbm - sum(g[j] * s[j] / saa[j] for j in np.flatnonzero(act))
            omega = np.linalg.solve(N, rhs)
            gw = g @ omega
            sigma = np.where(ok, (s - gw) / np.where(ok, saa, 1.0), 0.0)
            new = ok & (sigma > 0)
            if np.array_equal(new, act):
                break
            act = new
        sigma = np.where(act, np.maximum(sigma, 0.0), 0.0)
        cost[k] = (mm - 2.0 * omega @ Bbm + omega @ Bbb @ omega
                   + np.sum(sigma * sigma * saa + 2.0 * sigma * (gw - s)))
        omegas[k], sigmas[k], acts[k] = omega, sigma, act
    return cost, omegas, sigmas, acts


def naive_refine_direction(sums, Bbb, ridge, Bbm, mm, eps, t, step, levels):
    """Pattern search on the sphere from ``t``: per level the 5x5 grid ``t + step E d``
    (``E`` = ``pcaflow.geometry.tangent_basis(t)``, ``d`` in {-2..2}^2), normalized, and the
    minimum of the quadratic least-squares fit to its costs when that quadratic is convex and
    its minimum within the grid; move to the cheaper; shrink the step by 3 unless the move
    reached the grid's border."""
    from pcaflow.geometry import tangent_basis

    grid = np.arange(-2, 3, dtype=float)
    D = np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1).reshape(-1, 2)
    X = np.stack([np.ones(25), D[:, 0], D[:, 1], D[:, 0] ** 2, D[:, 0] * D[:, 1], D[:, 1] ** 2], 1)

    def cost(P):
        P = P / np.linalg.norm(P, axis=-1, keepdims=True)
        return naive_cell_evaluate(P, *sums, Bbb, ridge, Bbm, mm, eps, 6)[0]

    for _ in range(levels):
        E = tangent_basis(t)
        c = cost(t + step * D @ E.T)
        a = np.linalg.lstsq(X, c, rcond=None)[0]
        Hq = np.array([[2 * a[3], a[4]], [a[4], 2 * a[5]]])
        cands, ccost = [D[int(np.argmin(c))]], [float(c.min())]
        if np.all(np.linalg.eigvalsh(Hq) > 0):
            d = -np.linalg.solve(Hq, a[1:3])
            if np.all(np.abs(d) <= 2.0):
                cands.append(d)
                ccost.append(float(cost((t + step * E @ d)[None])[0]))
        best = cands[int(np.argmin(ccost))]
        t = t + step * E @ best
        t = t / np.linalg.norm(t)
        if np.max(np.abs(best)) < 1.5:
            step /= 3.0
    return t
