"""Slow, obviously-correct references for the flow baselines (kernels in ``pcaflow.flow``).

Plain Python loops over events, dictionaries for the surface of active events / per-pixel event
lists, and ``np.linalg`` for every solve. They implement the same equations as
``pcaflow.flow.plane_fit`` and ``pcaflow.flow.lucas_kanade`` (see their docstrings), written
independently of the kernels.
"""

from __future__ import annotations

import math

import numpy as np

from pcaflow.datasets.events import EventArray
from pcaflow.flow.result import Reason


def _outputs(n, reason_in):
    """Result columns; events whose ``reason_in`` is not OK (filtered) keep that reason."""
    return dict(vx=np.full(n, np.nan), vy=np.full(n, np.nan), lifetime_s=np.full(n, np.nan),
                valid=np.zeros(n, bool), reason=np.array(reason_in, np.uint8).copy())


def _set_flow(out, i, gx_s, gy_s, min_speed, max_speed):
    """Normal flow from a time-surface gradient in s/px."""
    g = math.hypot(gx_s, gy_s)
    if not g > 0 or not min_speed <= 1.0 / g <= max_speed:
        out["reason"][i] = Reason.DEGENERATE
        return
    out["vx"][i] = gx_s / g ** 2
    out["vy"][i] = gy_s / g ** 2
    out["lifetime_s"][i] = g
    out["valid"][i] = True
    out["reason"][i] = Reason.OK


def _neighbours(sae, key_p, x, y, t, radius, max_age_us, width, height):
    pts = []
    for yy in range(y - radius, y + radius + 1):
        for xx in range(x - radius, x + radius + 1):
            if 0 <= xx < width and 0 <= yy < height and (key_p, xx, yy) in sae:
                tn = sae[(key_p, xx, yy)]
                if t - tn <= max_age_us:
                    pts.append((xx - x, yy - y, tn - t))
    return np.array(pts, dtype=float).reshape(-1, 3)


def plane_fit_reference(ev: EventArray, reason_in, o):
    """Benosman et al. 2013 Algorithm 1 with :class:`PlaneFitOptions` ``o``."""
    out = _outputs(len(ev), reason_in)
    sae = {}
    r = o.neighbourhood // 2
    for i in range(len(ev)):
        if reason_in[i] != Reason.OK:
            continue
        x, y, t, pol = int(ev.x[i]), int(ev.y[i]), int(ev.t[i]), int(ev.p[i])
        sae[(pol, x, y)] = t
        pts = _neighbours(sae, pol, x, y, t, r, o.max_age_us, ev.width, ev.height)
        if len(pts) < o.min_neighbours:
            out["reason"][i] = Reason.TOO_FEW_NEIGHBOURS
            continue

        def fit(q):
            a = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
            if np.linalg.matrix_rank(a) < 3:
                return None
            return np.linalg.lstsq(a, q[:, 2], rcond=None)[0]    # µs/px, µs/px, µs

        plane = fit(pts)
        if plane is None:
            out["reason"][i] = Reason.DEGENERATE
            continue
        code = Reason.OK
        while True:
            g = math.hypot(plane[0], plane[1])
            if g == 0:
                code = Reason.DEGENERATE
                break
            dist_px = np.abs(pts[:, 0] * plane[0] + pts[:, 1] * plane[1] + plane[2]
                             - pts[:, 2]) / g
            inliers = dist_px <= o.outlier_px
            if inliers.all():
                break
            pts = pts[inliers]
            if len(pts) < o.min_neighbours:
                code = Reason.PLANE_REJECTED
                break
            new = fit(pts)
            if new is None:
                code = Reason.DEGENERATE
                break
            change_s = 1e-6 * np.linalg.norm(new - plane)
            plane = new
            if change_s <= o.convergence:
                break
        if code != Reason.OK:
            out["reason"][i] = code
            continue
        _set_flow(out, i, plane[0] * 1e-6, plane[1] * 1e-6, o.min_speed_px_s, o.max_speed_px_s)
    return out


def plane_sg_reference(ev: EventArray, reason_in, o):
    """Savitzky-Golay local polynomial fit with :class:`SavitzkyGolayOptions` ``o``."""
    out = _outputs(len(ev), reason_in)
    sae = {}
    r = o.neighbourhood // 2
    for i in range(len(ev)):
        if reason_in[i] != Reason.OK:
            continue
        x, y, t, pol = int(ev.x[i]), int(ev.y[i]), int(ev.t[i]), int(ev.p[i])
        sae[(pol, x, y)] = t
        pts = _neighbours(sae, pol, x, y, t, r, o.max_age_us, ev.width, ev.height)
        if len(pts) < o.min_neighbours:
            out["reason"][i] = Reason.TOO_FEW_NEIGHBOURS
            continue
        dx, dy = pts[:, 0], pts[:, 1]
        cols = [np.ones(len(pts)), dx, dy]
        if o.order == 2:
            cols += [dx * dx, dx * dy, dy * dy]
        a = np.column_stack(cols)
        if np.linalg.matrix_rank(a) < a.shape[1]:
            out["reason"][i] = Reason.DEGENERATE
            continue
        coef = np.linalg.lstsq(a, pts[:, 2], rcond=None)[0]
        _set_flow(out, i, coef[1] * 1e-6, coef[2] * 1e-6, o.min_speed_px_s, o.max_speed_px_s)
    return out


def lucas_kanade_reference(ev: EventArray, reason_in, o):
    """Benosman et al. 2012 event-based Lucas-Kanade with :class:`LucasKanadeOptions` ``o``.

    Also returns ``lam2``, the smaller eigenvalue of the normal matrix per event (NaN if not
    computed). An eigenvalue within 1e-9 of ``o.min_eigenvalue`` counts as equal to it: the
    matrix entries are quarter-integers (central) or ``m g g^T`` with ``g`` from integer sums
    (SG), so such an eigenvalue is ``min_eigenvalue`` in exact arithmetic, which the kernel
    decides without rounding, while ``eigh`` may return it 1e-16 below.
    """
    out = _outputs(len(ev), reason_in)
    out["lam2"] = np.full(len(ev), np.nan)
    times = {}                                   # (p, x, y) -> list of kept event times
    r = o.neighbourhood // 2
    w, h = ev.width, ev.height
    dt_s = o.window_us * 1e-6
    for i in range(len(ev)):
        if reason_in[i] != Reason.OK:
            continue
        x, y, t, pol = int(ev.x[i]), int(ev.y[i]), int(ev.t[i]), int(ev.p[i])
        times.setdefault((pol, x, y), []).append(t)

        def count(xx, yy):
            if not (0 <= xx < w and 0 <= yy < h):
                return 0
            n = sum(1 for tq in times.get((pol, xx, yy), []) if tq > t - o.window_us)
            return min(n, o.history)

        rows, rhs = [], []
        if o.gradient == "central":
            for yy in range(y - r, y + r + 1):
                for xx in range(x - r, x + r + 1):
                    if 1 <= xx <= w - 2 and 1 <= yy <= h - 2:
                        rows.append(((count(xx + 1, yy) - count(xx - 1, yy)) / 2,
                                     (count(xx, yy + 1) - count(xx, yy - 1)) / 2))
                        rhs.append(count(xx, yy) / dt_s)
        else:
            pix = [(xx, yy) for yy in range(y - r, y + r + 1) for xx in range(x - r, x + r + 1)
                   if 0 <= xx < w and 0 <= yy < h]
            design = np.array([(1.0, xx - x, yy - y) for xx, yy in pix])
            counts = np.array([count(xx, yy) for xx, yy in pix], dtype=float)
            if np.linalg.matrix_rank(design) < 3:
                out["reason"][i] = Reason.DEGENERATE
                continue
            g = np.linalg.lstsq(design, counts, rcond=None)[0][1:]
            rows = [tuple(g)] * len(pix)
            rhs = list(counts / dt_s)
        a = np.array(rows, dtype=float).reshape(-1, 2)
        b = np.array(rhs, dtype=float)
        m = a.T @ a
        lam, vec = np.linalg.eigh(m)              # ascending
        lam = np.where(np.abs(lam - o.min_eigenvalue) < 1e-9, o.min_eigenvalue, lam)
        out["lam2"][i] = lam[0]
        if not lam[1] >= o.min_eigenvalue:
            out["reason"][i] = Reason.DEGENERATE
            continue
        if lam[0] >= o.min_eigenvalue:
            v = np.linalg.solve(m, -(a.T @ b))
        else:
            e1 = vec[:, 1]
            v = -(e1 @ (a.T @ b)) / lam[1] * e1
        speed = float(np.hypot(*v))
        if not o.min_speed_px_s <= speed <= o.max_speed_px_s:
            out["reason"][i] = Reason.DEGENERATE
            continue
        out["vx"][i], out["vy"][i] = v
        out["lifetime_s"][i] = 1.0 / speed
        out["valid"][i] = True
        out["reason"][i] = Reason.OK
    return out
