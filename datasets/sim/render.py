"""Rendering kernels of the simulator: log intensity at pixel centres, and its gradient.

Surface scenes (:mod:`pcaflow.datasets.sim.surfaces`: the plane scenes are one infinite
rectangle, ``boxes`` adds the boxes' faces): the ray of pixel ``(x, y)`` (integer = pixel
centre), ``d = R_P_c (xn, yn, 1)`` with ``(xn, yn)`` the pixel centre's undistorted normalized
coordinates (the camera's undistortion table, :meth:`pcaflow.calib.CameraModel.undistortion_lut`;
for a pinhole ``xn = (x - cx) / fx``, ``yn = (y - cy) / fy``), meets the plane of rectangle
``i`` (origin ``o``, axes ``e_a``, ``e_b``, normal ``n``) at ``c + s_i d``,
``s_i = n . (o - c) / (n . d)``; the pixel sees the nearest rectangle hit from its seen side
(``n . (o - c) < 0``, ``n . d < 0``) within its bounds, and ``s`` is the depth ``Z`` of the
point in the camera (the ray has ``z = 1`` in camera coordinates). Its texture coordinates
``a = e_a . (p - o)``, ``b = e_b . (p - o)`` (metres) are looked up bilinearly in that
rectangle's periodic log-intensity texture (:mod:`pcaflow.datasets.sim.scene`). For the plane
(``o = 0``, ``n = -e_z``) this is ``s = -c_z / d_z``, ``(a, b) = (c_x + s d_x, c_y + s d_y)``,
computed with the same floating-point operations. Through a lens the image is thus rendered in
distorted pixels: every sensor pixel sees the scene along its own ray. The faces of a box are
tested only for rays through the box's bounding sphere.

Samples and skips (:class:`SceneRenderer`, :func:`_fire_kernel`). The displacement between
two samples is measured on a grid (:func:`displacement_grid`: every border pixel and every
16th pixel inside): the scene points seen there at the first are projected into the second.
The largest displacement is at the border on a plane through a pinhole; through a lens it
can be inside, but the grid's maximum stays close to the maximum over every pixel (6-DoF
checkerboard, 12 sample pairs: within 0.07 % through the DAVIS240C lens, 0.001 % through the
IMX636 preset's). The same grid gives the scale, texels per pixel. A pixel is rendered at a sample only if
it may fire there: on a scene of one plane (the only surface a pixel can see), a pixel whose
texture point moves at most ``m`` texels per sample cannot cross a threshold for ``k``
samples if the texture over the square of half-side ``k m`` around its point stays between
its thresholds; the bilinear texture stays within the range of its texels, so a pyramid of
texel ranges over blocks of 2, 4, 8, ... texels (:func:`texture_range_pyramid`) bounds it
with four lookups per level (:func:`_skip_horizon`). The pixel then sleeps until the last of
those samples, where it is rendered again: a crossing after it is interpolated between the
same two rendered values as with every sample rendered, so the events are identical. ``m`` is
the grid's largest scale times its largest displacement over the batch of samples a skip can
span, with 21 % margin for the pixels between the grid's; at the end of each skip the kernel
checks that the texture point moved less than the skip allowed and counts it if not (never,
in the tests; the run then warns). Skips pay where the texture is fine per pixel and flat
between edges (the HD checkerboard: ~15 % of the pixel-samples rendered); on the 240x180
checkerboard most pixels stay rendered, so :func:`~pcaflow.datasets.sim.simulator.
_fire_scene` renders densely where a batch rendered more than 35 %.

Occlusion boundaries (:meth:`SceneRenderer.edge_distance_px`): from an event's pixel, rays at
offsets along 12 directions are cast; a change of the surface seen is located by bisection and
is a boundary when the depth jumps across it (a crease between two faces of a box in view is
not, a face seen edge-on is).

The gradient of the rendered log intensity is analytic: the bilinear interpolant's derivative
in texture coordinates times the Jacobian of the normalized -> surface map: the hit point moves
by ``dp/dxn = s (R[:, 0] - d (n . R[:, 0]) / (n . d))``, ``da/dxn = e_a . dp/dxn`` (likewise
for yn, b), then through the lens: ``grad_px = (dn/dpx)^T grad_n``. The motion field is
computed in normalized coordinates (Longuet-Higgins & Prazdny) at the depth of the surface
seen (so it is discontinuous at occlusion boundaries) and mapped to pixels by the lens Jacobian
``dpx/dn`` (:meth:`~pcaflow.calib.CameraModel.pixel_jacobian`). A pinhole keeps the plain
``fx``, ``fy`` arithmetic, so its output does not depend on the table.

Stripes scene: ``L(x, y, t) = ln(lo + (hi - lo) (1/2 + 1/2 tanh(k sin(2 pi u / P))))`` with
``u = x - speed(y) t - offset(y)``, gradient ``(dL/du, 0)``.

All kernels are private and take arrays and scalars only; :mod:`pcaflow.datasets.sim.simulator`
validates and allocates.
"""

from __future__ import annotations

import math

import numpy as np

from pcaflow._jit import njit
from pcaflow.datasets.sim.events import crossing_count_bound, pixel_crossings
from pcaflow.datasets.sim.surfaces import plane_scene


@njit(inline="always")
def _bilinear_stack(textures, start, rows, cols, ua, vb):
    """Value and derivatives (per texel) of the periodic bilinear interpolant at texel coords
    of the texture that the flat array ``textures`` holds row by row from index ``start``
    (``rows`` x ``cols``)."""
    fa = math.floor(ua)
    fb = math.floor(vb)
    wa = ua - fa
    wb = vb - fb
    i0 = int(fa) % cols
    j0 = int(fb) % rows
    i1 = i0 + 1 if i0 + 1 < cols else 0
    j1 = j0 + 1 if j0 + 1 < rows else 0
    r0 = start + j0 * cols
    r1 = start + j1 * cols
    v00 = np.float64(textures[r0 + i0])
    v01 = np.float64(textures[r0 + i1])
    v10 = np.float64(textures[r1 + i0])
    v11 = np.float64(textures[r1 + i1])
    top = v00 + wa * (v01 - v00)
    bot = v10 + wa * (v11 - v10)
    value = top + wb * (bot - top)
    d_ua = (v01 - v00) + wb * ((v11 - v10) - (v01 - v00))
    d_vb = bot - top
    return value, d_ua, d_vb


@njit
def _bilinear_periodic(tex, ua, vb):
    """:func:`_bilinear_stack` of one C-contiguous texture (rows, cols)."""
    rows, cols = tex.shape
    return _bilinear_stack(tex.reshape(rows * cols), 0, rows, cols, ua, vb)


#: Lens models of the kernels: ``lens`` argument values.
LENS_IDS = {"none": 0, "radtan": 1, "equidistant": 2}


def lens_coefficients(camera) -> tuple[int, np.ndarray]:
    """``(lens id, coefficients (8,) float64)`` of a CameraModel for :func:`_distort`.

    radtan: ``k1 k2 p1 p2 k3 k4 k5 k6`` (missing ones zero); equidistant: ``k1 k2 k3 k4``.
    """
    k = np.zeros(8)
    k[:len(camera.dist_coeffs)] = camera.dist_coeffs
    return LENS_IDS[camera.distortion], k


@njit
def _distort(xn, yn, lens, k):
    """Distorted normalized coordinates of undistorted ``(xn, yn)`` (as calib.distortion)."""
    if lens == 1:
        r2 = xn * xn + yn * yn
        num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
        den = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
        a = num / den
        return (a * xn + 2.0 * k[2] * xn * yn + k[3] * (r2 + 2.0 * xn * xn),
                a * yn + k[2] * (r2 + 2.0 * yn * yn) + 2.0 * k[3] * xn * yn)
    if lens == 2:
        r = math.sqrt(xn * xn + yn * yn)
        if r < 1e-8:
            return xn, yn
        th = math.atan(r)
        t2 = th * th
        s = th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) / r
        return s * xn, s * yn
    return xn, yn


@njit
def _surface_constants(frame, group_sphere, c0, c1, c2, out, group_out):
    """Per rectangle of ``frame`` (K, 4, 3) for a camera at ``(c0, c1, c2)``: ``out`` (K, 3)
    = ``n . (o - c)`` (negative iff the camera is on the seen side), ``e_a . (c - o)``,
    ``e_b . (c - o)``; per group of ``group_sphere`` (G, 4) (bounding-sphere centre, radius):
    ``group_out`` (G, 4) = centre - c, its squared norm."""
    for k in range(frame.shape[0]):
        ox, oy, oz = frame[k, 0, 0], frame[k, 0, 1], frame[k, 0, 2]
        out[k, 0] = (frame[k, 3, 0] * (ox - c0) + frame[k, 3, 1] * (oy - c1)
                     + frame[k, 3, 2] * (oz - c2))
        out[k, 1] = (frame[k, 1, 0] * (c0 - ox) + frame[k, 1, 1] * (c1 - oy)
                     + frame[k, 1, 2] * (c2 - oz))
        out[k, 2] = (frame[k, 2, 0] * (c0 - ox) + frame[k, 2, 1] * (c1 - oy)
                     + frame[k, 2, 2] * (c2 - oz))
    for g in range(group_sphere.shape[0]):
        qx = group_sphere[g, 0] - c0
        qy = group_sphere[g, 1] - c1
        qz = group_sphere[g, 2] - c2
        group_out[g, 0] = qx
        group_out[g, 1] = qy
        group_out[g, 2] = qz
        group_out[g, 3] = qx * qx + qy * qy + qz * qz


@njit(inline="always")
def _nearest_hit(frame, bounds, group_sphere, group_range, consts, group_consts, dx, dy, dz):
    """``(k, s, a, b)``: the nearest rectangle the ray ``c + s d`` (``s > 0``) meets from its
    seen side, the ray parameter (= depth for ``d = R (xn, yn, 1)``) and the texture
    coordinates (m) of the hit; ``k = -1`` if it meets none. ``consts``, ``group_consts``
    from :func:`_surface_constants`. Rectangles ``group_range[g, 0] <= k < group_range[g, 1]``
    are tested only if the ray passes through group ``g``'s bounding sphere (radius inf: always).
    Ties keep the lower index."""
    best = -1
    best_s = math.inf
    best_a = 0.0
    best_b = 0.0
    dd = dx * dx + dy * dy + dz * dz
    for g in range(group_range.shape[0]):
        r = group_sphere[g, 3]
        if r < math.inf:
            t = group_consts[g, 0] * dx + group_consts[g, 1] * dy + group_consts[g, 2] * dz
            # squared distance of the sphere's centre from the ray line, times |d|^2
            if group_consts[g, 3] * dd - t * t > r * r * dd:
                continue
        for k in range(group_range[g, 0], group_range[g, 1]):
            num = consts[k, 0]
            if not num < 0.0:
                continue
            den = frame[k, 3, 0] * dx + frame[k, 3, 1] * dy + frame[k, 3, 2] * dz
            if not den < 0.0:
                continue
            s = num / den
            if not s < best_s:
                continue
            a = consts[k, 1] + s * (frame[k, 1, 0] * dx + frame[k, 1, 1] * dy + frame[k, 1, 2] * dz)
            if not (bounds[k, 0] <= a <= bounds[k, 1]):
                continue
            b = consts[k, 2] + s * (frame[k, 2, 0] * dx + frame[k, 2, 1] * dy + frame[k, 2, 2] * dz)
            if not (bounds[k, 2] <= b <= bounds[k, 3]):
                continue
            best, best_s, best_a, best_b = k, s, a, b
    return best, best_s, best_a, best_b


@njit(inline="always")
def _hit_along(R, xn, yn, frame, bounds, group_sphere, group_range, consts, group_consts):
    """:func:`_nearest_hit` of the ray ``R (xn, yn, 1)`` (normalized pixel ray ``xn, yn``
    turned by the camera's rotation ``R``)."""
    dx = R[0, 0] * xn + R[0, 1] * yn + R[0, 2]
    dy = R[1, 0] * xn + R[1, 1] * yn + R[1, 2]
    dz = R[2, 0] * xn + R[2, 1] * yn + R[2, 2]
    return _nearest_hit(frame, bounds, group_sphere, group_range, consts, group_consts,
                        dx, dy, dz)


@njit(inline="always")
def _texture_at(textures, texture_shape, inv_texel, texture_index, texture_offset, k, a, b):
    """Value and derivatives (per metre along ``e_a``, ``e_b``) of rectangle ``k``'s texture
    at its texture coordinates ``(a, b)``, m."""
    t = texture_index[k]
    inv = inv_texel[t]
    value, d_ua, d_vb = _bilinear_stack(
        textures, texture_shape[t, 2], texture_shape[t, 0], texture_shape[t, 1],
        (a + texture_offset[k, 0]) * inv, (b + texture_offset[k, 1]) * inv)
    return value, d_ua * inv, d_vb * inv


@njit
def _render_all_kernel(R, c, rays, frame, bounds, group_sphere, group_range, texture_index,
                       texture_offset, textures, texture_shape, inv_texel, L_out):
    """Log intensity ``L_out`` (H, W) of every pixel from the camera ``R`` = ``R_P_c``, ``c`` =
    its centre in the plane frame, for the rectangles ``frame``, ``bounds``, ...
    (:meth:`SurfaceScene.kernel_arrays`); ``rays`` (H, W, 2): undistorted normalized
    coordinates of every pixel centre. Returns False if a ray meets no surface in front of the
    camera."""
    H, W = L_out.shape
    consts = np.empty((frame.shape[0], 3))
    group_consts = np.empty((group_sphere.shape[0], 4))
    _surface_constants(frame, group_sphere, c[0], c[1], c[2], consts, group_consts)
    for y in range(H):
        for x in range(W):
            hit, s, a, b = _hit_along(R, rays[y, x, 0], rays[y, x, 1], frame, bounds,
                                      group_sphere, group_range, consts, group_consts)
            if hit < 0:
                return False
            value, _, _ = _texture_at(textures, texture_shape, inv_texel, texture_index,
                                      texture_offset, hit, a, b)
            L_out[y, x] = value
    return True


@njit
def _grid_kernel(R, c, gx, gy, rays, lens, k, fx, fy, cx, cy, frame, bounds, group_sphere,
                 group_range, texture_index, texture_offset, inv_texel, prev_points, check_prev,
                 points_out):
    """At the grid pixels ``(gx, gy)`` (M,): the scene points seen from the camera ``R``, ``c``
    into ``points_out`` (M, 3) (plane frame, m), and ``(displacement, scale)``.

    displacement: if ``check_prev``, the largest image displacement (px) of the points
    ``prev_points`` (seen at the previous sample) projected into this pose through the lens
    (``lens``, ``k``, see :func:`_distort`), else 0. scale: the largest texture step (texels)
    per pixel step, the largest singular value of the Jacobian of the pixel -> texel map by
    differences with the next pixel in x and y (the previous one on the last column / row)
    where both see the same surface. Returns ``(-1, 0)`` if a ray meets no surface in front
    of the camera.
    """
    H, W = rays.shape[0], rays.shape[1]
    c0, c1, c2 = c[0], c[1], c[2]
    consts = np.empty((frame.shape[0], 3))
    group_consts = np.empty((group_sphere.shape[0], 4))
    _surface_constants(frame, group_sphere, c0, c1, c2, consts, group_consts)
    max_disp = 0.0
    max_scale = 0.0
    uv = np.empty(6)
    for m in range(gx.shape[0]):
        x, y = gx[m], gy[m]
        hit, a, b = -1, 0.0, 0.0
        for j in range(3):
            xj = x if j != 1 else (x + 1 if x + 1 < W else x - 1)
            yj = y if j != 2 else (y + 1 if y + 1 < H else y - 1)
            if xj < 0 or yj < 0:
                uv[2 * j] = uv[2 * j + 1] = np.nan
                continue
            hj, _, aj, bj = _hit_along(R, rays[yj, xj, 0], rays[yj, xj, 1], frame, bounds,
                                       group_sphere, group_range, consts, group_consts)
            if j == 0:
                if hj < 0:
                    return -1.0, 0.0
                hit, a, b = hj, aj, bj
            if hj != hit:
                uv[2 * j] = uv[2 * j + 1] = np.nan
                continue
            inv = inv_texel[texture_index[hj]]
            uv[2 * j] = aj * inv
            uv[2 * j + 1] = bj * inv
        j11, j21 = abs(uv[2] - uv[0]), abs(uv[3] - uv[1])
        j12, j22 = abs(uv[4] - uv[0]), abs(uv[5] - uv[1])
        if math.isfinite(j11 + j21 + j12 + j22):
            # largest eigenvalue of J^T J, J = [[j11, j12], [j21, j22]]
            p = j11 * j11 + j21 * j21
            q = j12 * j12 + j22 * j22
            r = j11 * j12 + j21 * j22
            lam = 0.5 * (p + q) + math.sqrt(0.25 * (p - q) * (p - q) + r * r)
            sc = math.sqrt(lam)
            if sc > max_scale:
                max_scale = sc
        # on the rectangle exactly (z_P = 0 on the plane), not c + s d
        points_out[m, 0] = frame[hit, 0, 0] + a * frame[hit, 1, 0] + b * frame[hit, 2, 0]
        points_out[m, 1] = frame[hit, 0, 1] + a * frame[hit, 1, 1] + b * frame[hit, 2, 1]
        points_out[m, 2] = frame[hit, 0, 2] + a * frame[hit, 1, 2] + b * frame[hit, 2, 2]
        if check_prev:
            px = prev_points[m, 0] - c0
            py = prev_points[m, 1] - c1
            pz = prev_points[m, 2] - c2
            # camera coordinates R^T (X_P - c)
            xc = R[0, 0] * px + R[1, 0] * py + R[2, 0] * pz
            yc = R[0, 1] * px + R[1, 1] * py + R[2, 1] * pz
            zc = R[0, 2] * px + R[1, 2] * py + R[2, 2] * pz
            if not zc > 0.0:
                return -1.0, 0.0
            if lens == 0:
                ex = fx * xc / zc + cx - x
                ey = fy * yc / zc + cy - y
            else:
                ux, uy = _distort(xc / zc, yc / zc, lens, k)
                ex = fx * ux + cx - x
                ey = fy * uy + cy - y
            disp = math.sqrt(ex * ex + ey * ey)
            if disp > max_disp:
                max_disp = disp
    return max_disp, max_scale


def displacement_grid(width: int, height: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` int64 pixels where the displacement between samples is measured: every
    pixel of the border and every ``step``-th pixel in x and y inside (``step = 1``: all)."""
    gx = np.unique(np.r_[np.arange(0, width, step), width - 1])
    gy = np.unique(np.r_[np.arange(0, height, step), height - 1])
    X, Y = np.meshgrid(gx, gy)
    border = np.zeros((height, width), bool)
    border[[0, -1], :] = border[:, [0, -1]] = True
    border[Y, X] = True
    y, x = np.nonzero(border)
    return x.astype(np.int64), y.astype(np.int64)


#: Spacing (px) of the displacement grid inside the border (:func:`displacement_grid`).
DISPLACEMENT_GRID_STEP = 16


# -- sparse rendering: each pixel rendered only when it can cross a threshold -----------------
#: Pixels per block of a row whose earliest due sample is kept (:func:`_fire_kernel`).
FIRE_BLOCK_PX = 16
#: :func:`_fire_kernel` sweeps the image in tiles of this many rows by blocks (32 x 128 px),
#: each tile through all the samples of a call before the next: the state of a tile's pixels
#: (~0.4 MB) stays in the cache from sample to sample.
FIRE_TILE_ROWS = 32
FIRE_TILE_BLOCKS = 8
#: Samples after a failed skip test before a pixel is tested again (:func:`_fire_kernel`).
SKIP_RETRY_SAMPLES = 4
#: Margin (log intensity) by which a skipped pixel must stay inside its thresholds.
_SKIP_MARGIN = 1e-9


def texture_range_pyramid(texture: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ranges of a periodic texture (rows, cols) over blocks of ``B = 2, 4, ...`` texels
    (``B <= min(rows, cols)``), for :func:`_skip_horizon`: ``(lo, hi, index)``.

    Block ``(J, I)`` of a level covers texels ``(J B + s) mod rows``, ``(I B + t) mod cols`` for
    ``s, t = 0 .. B`` (inclusive: the bilinear interpolant on ``[I B, (I + 1) B]`` uses them);
    ``I = -1 .. ceil(cols / B)``, stored at ``I + 1``. ``lo``, ``hi`` (flat float32): the
    smallest and largest texel of each block; ``index`` (levels, 4) int64: offset into them,
    stored rows, stored columns, ``B``.
    """
    tex = np.ascontiguousarray(texture, np.float32)
    rows, cols = tex.shape
    index, los, his, offset = [], [], [], 0
    B = 2
    while B <= min(rows, cols):
        nr, nc = -(-rows // B) + 2, -(-cols // B) + 2
        lo, hi = np.empty((nr, nc), np.float32), np.empty((nr, nc), np.float32)
        _range_level(tex, B, lo, hi)
        index.append((offset, nr, nc, B))
        los.append(lo.ravel())
        his.append(hi.ravel())
        offset += nr * nc
        B *= 2
    if not index:
        return _NO_SKIPS
    return np.concatenate(los), np.concatenate(his), np.array(index, np.int64)


#: The pyramid of no level: no skips.
_NO_SKIPS = (np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 4), np.int64))


@njit
def _range_level(tex, B, lo_out, hi_out):
    """One level of :func:`texture_range_pyramid`: block minima / maxima into ``lo_out``,
    ``hi_out`` (blocks of rows + 2, blocks of columns + 2)."""
    rows, cols = tex.shape
    nr, nc = lo_out.shape
    col_lo = np.empty((rows, nc), np.float32)
    col_hi = np.empty((rows, nc), np.float32)
    for j in range(rows):
        for i in range(nc):
            lo = np.float32(np.inf)
            hi = np.float32(-np.inf)
            for t in range(B + 1):
                v = tex[j, ((i - 1) * B + t) % cols]
                lo = min(lo, v)
                hi = max(hi, v)
            col_lo[j, i] = lo
            col_hi[j, i] = hi
    for jb in range(nr):
        for i in range(nc):
            lo = np.float32(np.inf)
            hi = np.float32(-np.inf)
            for s in range(B + 1):
                r = ((jb - 1) * B + s) % rows
                lo = min(lo, col_lo[r, i])
                hi = max(hi, col_hi[r, i])
            lo_out[jb, i] = lo
            hi_out[jb, i] = hi


@njit
def _skip_horizon(u, v, rows, cols, r, cp, cn, drift, t_s, dt_max, pyr_lo, pyr_hi, pyr_index,
                  level_k, start):
    """``(k, reach, level)``: a pixel seeing texture coordinates ``(u, v)`` (texels) with
    reference ``r``, thresholds ``cp``, ``cn`` and leak drift ``drift`` at ``t_s`` cannot
    cross a threshold in the next ``k`` samples if its texture point moves less than
    ``reach`` texels (in u and in v) meanwhile: the texture over the ``reach`` square stays
    inside ``(r - cn, r + cp)`` (the bilinear interpolant stays within its texels' range),
    with the drift of ``k`` samples of at most ``dt_max`` s. Level ``l`` of the pyramid
    (blocks of ``B`` texels) gives ``reach = B / 2`` and ``k = level_k[l]`` (``B / 2`` over a
    bound of the texture point's motion per sample; levels of ``k < 2`` are not used). The
    search starts at level ``start`` (the pixel's last), climbs while the levels hold and
    descends while they fail; ``k = 0``, ``level = start``: no skip."""
    up = u - math.floor(u / cols) * cols
    vp = v - math.floor(v / rows) * rows
    top = pyr_index.shape[0] - 1
    bottom = 0
    while bottom <= top and level_k[bottom] < 2:
        bottom += 1
    lev = min(max(start, bottom), top)
    best = -1
    step = 0
    while bottom <= lev <= top:
        k = level_k[lev]
        off, nr, nc, B = pyr_index[lev, 0], pyr_index[lev, 1], pyr_index[lev, 2], pyr_index[lev, 3]
        # the blocks (stored at index + 1) covering [up - B / 2, up + B / 2]: always two (the
        # second one of the last block is its extra column), as for v; B is a power of 2, so
        # the scaling is exact
        inv_b = 1.0 / B
        i0 = min(int(math.floor(up * inv_b - 0.5)) + 1, nc - 2)
        j0 = min(int(math.floor(vp * inv_b - 0.5)) + 1, nr - 2)
        q = off + j0 * nc + i0
        lo = min(min(pyr_lo[q], pyr_lo[q + 1]), min(pyr_lo[q + nc], pyr_lo[q + nc + 1]))
        hi = max(max(pyr_hi[q], pyr_hi[q + 1]), max(pyr_hi[q + nc], pyr_hi[q + nc + 1]))
        if (np.float64(hi) + drift * (t_s + k * dt_max) - r < cp - _SKIP_MARGIN
                and r - (np.float64(lo) + drift * t_s) < cn - _SKIP_MARGIN):
            best = lev
            if step < 0:
                break
            step = 1
        else:
            if step > 0:
                break
            step = -1
        lev += step
    if best < 0:
        return 0, 0.0, start
    return level_k[best], 0.5 * pyr_index[best, 3], best


@njit
def _fire_kernel(Rs, cs, ts, base, m_end, due_cap, rays, frame, bounds, group_sphere,
                 group_range, texture_index, texture_offset, textures, texture_shape, inv_texel,
                 pyr_lo, pyr_hi, pyr_index, level_k, dt_max, L_last, due, block_due, anchor,
                 reach, retry, level, ref, c_pos, c_neg, drift, last_us, refractory_us, t0_us,
                 out_t, out_x, out_y, out_p, out_m, resume):
    """Render and fire the samples ``resume[0] .. m_end - 1`` (global indices), pixel by pixel
    as :func:`~pcaflow.datasets.sim.events._events_kernel` would (the same events in the same
    order), but each pixel only at the samples where it is due.

    Sample ``m`` has the camera ``Rs[m - base]``, ``cs[m - base]`` and time ``ts[m - base + 1]``
    (``ts[0]``: the sample before ``base``). A pixel rendered at ``m`` is due again at ``m + 1``,
    or, where :func:`_skip_horizon` (texture range pyramid ``pyr_*``, one plane: rectangle 0;
    none: no new skips) shows it cannot cross a threshold for ``k >= 2`` samples, at
    ``min(m + k, due_cap)`` (a skip: ``reach > 0``): a skipped sample has no crossing, and the
    pixel's value at the last sample of the skip is rendered, so the crossings after it are
    interpolated between the same values as with every sample rendered. At the end of a skip
    its texture point must be within ``reach`` of its ``anchor`` (the skip's premise); else
    ``resume[4]`` counts it. A pixel whose test fails is tested again
    :data:`SKIP_RETRY_SAMPLES` samples later (``retry``: the sample; near an edge the tests
    fail sample after sample). ``resume[5]`` counts the pixels rendered.

    Per-pixel state (H, W): ``L_last`` its last rendered value, ``due``; ``block_due`` (H,
    blocks of :data:`FIRE_BLOCK_PX`) the earliest due sample of each block; ``anchor`` (H, W,
    2), ``reach`` (0: no skip), ``retry``, ``level`` (int8: the pyramid level of its last
    skip); ``ref``, ``c_pos``, ``c_neg``, ``last_us`` as for
    :func:`~pcaflow.datasets.sim.events._events_kernel`; ``drift``: the leak drift of every
    pixel, 1/s. ``resume`` int64 (8,): the sample, row and column to start at, the number of
    events in ``out_*``, the skips whose premise failed, the pixels rendered, the tile to start
    at and the call's first sample (``resume[0]`` with tile 0 for a new call); updated on
    return. Returns 0 when done, 1 when ``out_*`` are full (resume from ``resume`` after
    growing them), -1 if a ray meets no surface in front of the camera.

    The image is swept in tiles (:data:`FIRE_TILE_ROWS` rows by :data:`FIRE_TILE_BLOCKS`
    blocks), each through all the call's samples before the next tile: a pixel depends only on
    its own state and the samples, so this renders the same values, but the events come out
    tile by tile; ``out_m`` gets each event's sample, by which the caller puts them back in the
    order of a sweep sample by sample (:func:`~pcaflow.datasets.sim.simulator._fire_scene`).
    """
    H, W = L_last.shape
    nb = block_due.shape[1]
    m0, y0, x0, n, fails, renders, tile0, m_begin = (resume[0], resume[1], resume[2], resume[3],
                                                     resume[4], resume[5], resume[6], resume[7])
    cap = out_t.shape[0]
    n_calls = m_end - m_begin
    consts_all = np.empty((max(n_calls, 0), frame.shape[0], 3))
    group_all = np.empty((max(n_calls, 0), group_sphere.shape[0], 4))
    for m in range(m_begin, m_end):
        i = m - base
        _surface_constants(frame, group_sphere, cs[i, 0], cs[i, 1], cs[i, 2],
                           consts_all[m - m_begin], group_all[m - m_begin])
    skipping = pyr_index.shape[0] > 0
    t_id = texture_index[0]
    inv = inv_texel[t_id]
    rows, cols = texture_shape[t_id, 0], texture_shape[t_id, 1]
    off_a, off_b = texture_offset[0, 0], texture_offset[0, 1]
    tiles_x = -(-nb // FIRE_TILE_BLOCKS)
    n_tiles = -(-H // FIRE_TILE_ROWS) * tiles_x
    for tile in range(tile0, n_tiles):
        ty = (tile // tiles_x) * FIRE_TILE_ROWS
        tb = (tile % tiles_x) * FIRE_TILE_BLOCKS
        for m in range(m0 if tile == tile0 else m_begin, m_end):
            i = m - base
            R = Rs[i]
            t_prev = ts[i]
            t_new = ts[i + 1]
            span = t_new - t_prev
            drift_prev = drift * t_prev
            drift_new = drift * t_new
            consts = consts_all[m - m_begin]
            group_consts = group_all[m - m_begin]
            here = tile == tile0 and m == m0
            for y in range(y0 if here else ty, min(H, ty + FIRE_TILE_ROWS)):
                xs = x0 if (here and y == y0) else tb * FIRE_BLOCK_PX
                for blk in range(xs // FIRE_BLOCK_PX, min(nb, tb + FIRE_TILE_BLOCKS)):
                    if block_due[y, blk] > m:
                        continue
                    xb = blk * FIRE_BLOCK_PX
                    xe = min(W, xb + FIRE_BLOCK_PX)
                    for x in range(max(xb, xs), xe):
                        if due[y, x] > m:
                            continue
                        hit, _, a, b = _hit_along(R, rays[y, x, 0], rays[y, x, 1], frame,
                                                  bounds, group_sphere, group_range, consts,
                                                  group_consts)
                        if hit < 0:
                            resume[0], resume[1], resume[2], resume[3], resume[4], resume[5] = \
                                m, y, x, n, fails, renders
                            resume[6] = tile
                            return -1
                        value, _, _ = _texture_at(textures, texture_shape, inv_texel,
                                                  texture_index, texture_offset, hit, a, b)
                        r = ref[y, x]
                        rch = reach[y, x]
                        if rch == 0.0:
                            # rendered at the previous sample too: its crossings since then
                            l1 = value + drift_new
                            cp = c_pos[y, x]
                            cn = c_neg[y, x]
                            if l1 - r >= cp or r - l1 >= cn:
                                if n + crossing_count_bound(l1, r, cp, cn) > cap:
                                    resume[0], resume[1], resume[2], resume[3], resume[4], \
                                        resume[5] = m, y, x, n, fails, renders
                                    resume[6] = tile
                                    return 1
                                n_before = n
                                n, r, last_us[y, x] = pixel_crossings(
                                    L_last[y, x] + drift_prev, l1, r, cp, cn, last_us[y, x],
                                    t_prev, span, refractory_us, t0_us, x, y, out_t, out_x, out_y,
                                    out_p, n)
                                out_m[n_before:n] = m
                                ref[y, x] = r
                        L_last[y, x] = value
                        nxt = m + 1
                        test = skipping and m >= retry[y, x]
                        if rch > 0.0 or test:
                            u = (a + off_a) * inv
                            v = (b + off_b) * inv
                            if rch > 0.0:
                                if (abs(u - anchor[y, x, 0]) > rch
                                        or abs(v - anchor[y, x, 1]) > rch):
                                    fails += 1
                                reach[y, x] = 0.0
                            if test:
                                k, half, level[y, x] = _skip_horizon(
                                    u, v, rows, cols, r, c_pos[y, x], c_neg[y, x], drift, t_new,
                                    dt_max, pyr_lo, pyr_hi, pyr_index, level_k, level[y, x])
                                if k >= 2:
                                    reach[y, x] = half
                                    anchor[y, x, 0] = u
                                    anchor[y, x, 1] = v
                                    nxt = max(m + 1, min(m + k, due_cap))
                                else:
                                    retry[y, x] = m + SKIP_RETRY_SAMPLES
                        due[y, x] = nxt
                        renders += 1
                    lo = due[y, xb]
                    for x in range(xb + 1, xe):
                        lo = min(lo, due[y, x])
                    block_due[y, blk] = lo
    resume[0], resume[1], resume[2], resume[3], resume[4], resume[5] = \
        m_end, 0, 0, n, fails, renders
    resume[6], resume[7] = 0, m_end
    return 0


@njit
def _depth_kernel(R, c, xn, yn, frame, bounds, group_sphere, group_range, depth_out,
                  surface_out):
    """Depth (m; NaN if the ray meets no surface) and surface id (-1 then) along rays
    ``(xn, yn)`` (M,) from one camera pose ``R``, ``c``."""
    consts = np.empty((frame.shape[0], 3))
    group_consts = np.empty((group_sphere.shape[0], 4))
    _surface_constants(frame, group_sphere, c[0], c[1], c[2], consts, group_consts)
    for m in range(xn.shape[0]):
        hit, s, _, _ = _hit_along(R, xn[m], yn[m], frame, bounds, group_sphere, group_range,
                                  consts, group_consts)
        depth_out[m] = s if hit >= 0 else np.nan
        surface_out[m] = hit


@njit(inline="always")
def _motion_field(xn, yn, s, v, w, n):
    """Motion field (1/s, normalized coordinates; Longuet-Higgins & Prazdny) at ``(xn, yn)``
    of a point at depth ``s``, for the twist ``v[n]`` (m/s), ``w[n]`` (rad/s), camera frame."""
    ux = (-v[n, 0] + xn * v[n, 2]) / s + xn * yn * w[n, 0] - (1.0 + xn * xn) * w[n, 1] + yn * w[n, 2]
    uy = (-v[n, 1] + yn * v[n, 2]) / s + (1.0 + yn * yn) * w[n, 0] - xn * yn * w[n, 1] - xn * w[n, 2]
    return ux, uy


@njit(inline="always")
def _through_lens(J, Ji, ux, uy, gxn, gyn, flow_out, grad_out, n):
    """Row ``n`` of ``flow_out`` (px/s) and ``grad_out`` (1/px) from a motion field ``(ux,
    uy)`` and a gradient ``(gxn, gyn)`` in normalized coordinates: the flow by ``J`` =
    d(pixel)/d(normalized), the gradient (a covector) by ``Ji^T``, ``Ji`` its inverse."""
    flow_out[n, 0] = J[0, 0] * ux + J[0, 1] * uy
    flow_out[n, 1] = J[1, 0] * ux + J[1, 1] * uy
    grad_out[n, 0] = gxn * Ji[0, 0] + gyn * Ji[1, 0]
    grad_out[n, 1] = gxn * Ji[0, 1] + gyn * Ji[1, 1]


@njit
def _groundtruth_kernel(x, y, rays, jac, jac_inv, pinhole, R, c, v, w, fx, fy, frame, bounds,
                        group_sphere, group_range, texture_index, texture_offset, textures,
                        texture_shape, inv_texel, flow_out, grad_out, flow_n_out, grad_n_out,
                        depth_out, surface_out):
    """Per-event motion field and log-intensity gradient of the surface each event's pixel sees.

    ``x``, ``y`` (N,) integer pixels; ``rays`` (H, W, 2) their undistorted normalized
    coordinates, ``jac`` (H, W, 2, 2) ``d(pixel)/d(normalized)`` and ``jac_inv`` its inverse
    (unused if ``pinhole``, where ``fx``, ``fy`` give both); ``R`` (N, 3, 3) ``R_P_c``, ``c``
    (N, 3) camera centre in the plane frame, ``v`` (N, 3) m/s and ``w`` (N, 3) rad/s the camera
    twist in the camera frame, each at the event's time; the scene as for
    :func:`_render_all_kernel`. Writes the motion field in pixels (px/s) and normalized coordinates
    (1/s), the gradient per pixel (1/px) and per normalized unit, the depth (m) and the surface
    id. Returns 0, or -1 if a ray meets no surface.
    """
    consts = np.empty((frame.shape[0], 3))
    group_consts = np.empty((group_sphere.shape[0], 4))
    for n in range(x.shape[0]):
        xi = x[n]
        yi = y[n]
        xn = rays[yi, xi, 0]
        yn = rays[yi, xi, 1]
        dx = R[n, 0, 0] * xn + R[n, 0, 1] * yn + R[n, 0, 2]
        dy = R[n, 1, 0] * xn + R[n, 1, 1] * yn + R[n, 1, 2]
        dz = R[n, 2, 0] * xn + R[n, 2, 1] * yn + R[n, 2, 2]
        _surface_constants(frame, group_sphere, c[n, 0], c[n, 1], c[n, 2], consts, group_consts)
        hit, s, a, b = _nearest_hit(frame, bounds, group_sphere, group_range, consts,
                                    group_consts, dx, dy, dz)
        if hit < 0:
            return -1
        depth_out[n] = s
        surface_out[n] = hit
        # motion field (Longuet-Higgins & Prazdny), depth Z = s
        ux, uy = _motion_field(xn, yn, s, v, w, n)
        flow_n_out[n, 0] = ux
        flow_n_out[n, 1] = uy
        _, La, Lb = _texture_at(textures, texture_shape, inv_texel, texture_index,
                                texture_offset, hit, a, b)
        nx, ny, nz = frame[hit, 3, 0], frame[hit, 3, 1], frame[hit, 3, 2]
        den = nx * dx + ny * dy + nz * dz
        # d(a, b)/d(xn, yn): the hit point p = c + s d moves by dp/dxn = s (R[:, 0] - d (n . R[:, 0]) / (n . d))
        a_xn, b_xn = _hit_derivative(frame, hit, s, dx, dy, dz, den, R[n, 0, 0], R[n, 1, 0], R[n, 2, 0])
        a_yn, b_yn = _hit_derivative(frame, hit, s, dx, dy, dz, den, R[n, 0, 1], R[n, 1, 1], R[n, 2, 1])
        gxn = La * a_xn + Lb * b_xn
        gyn = La * a_yn + Lb * b_yn
        grad_n_out[n, 0] = gxn
        grad_n_out[n, 1] = gyn
        if pinhole:
            flow_out[n, 0] = fx * ux
            flow_out[n, 1] = fy * uy
            # the same derivative per pixel, in the arithmetic of the pinhole simulator
            a_x, b_x = _hit_derivative(frame, hit, s, dx, dy, dz, den, R[n, 0, 0] / fx,
                                       R[n, 1, 0] / fx, R[n, 2, 0] / fx)
            a_y, b_y = _hit_derivative(frame, hit, s, dx, dy, dz, den, R[n, 0, 1] / fy,
                                       R[n, 1, 1] / fy, R[n, 2, 1] / fy)
            grad_out[n, 0] = La * a_x + Lb * b_x
            grad_out[n, 1] = La * a_y + Lb * b_y
        else:
            _through_lens(jac[yi, xi], jac_inv[yi, xi], ux, uy, gxn, gyn, flow_out, grad_out, n)
    return 0


@njit
def _edge_distance_kernel(x, y, rays, jac_inv, pinhole, fx, fy, R, c, frame, bounds,
                          group_sphere, group_range, search_px, step_px, n_dirs, span_px, jump,
                          out):
    """Per-event distance (px) to the nearest occlusion boundary within ``search_px``
    (``inf`` if none), at each event's pose ``R`` (N, 3, 3), ``c`` (N, 3).

    Along ``n_dirs`` directions from the event's pixel ``(x, y)``, offsets of ``step_px``,
    ``2 step_px``, ... up to ``search_px`` (sensor pixels, mapped to normalized coordinates by
    the lens Jacobian ``jac_inv`` = d(normalized)/d(pixel) at the pixel; ``1 / fx``, ``1 / fy``
    if ``pinhole``) are cast; where the surface seen changes, the change is located by
    bisection (to ``step_px / 2**10``) and is a boundary if the depths ``span_px`` before and
    after it differ by more than ``jump`` (relative) or one side sees no surface: a depth
    discontinuity, or a face seen so nearly edge-on that it is one at the pixel scale.
    Otherwise it is a crease (two faces in view meeting at an edge: depth continuous and, at
    that scale, nearly constant) and the march goes on. The distance is the nearest boundary
    over the directions."""
    consts = np.empty((frame.shape[0], 3))
    group_consts = np.empty((group_sphere.shape[0], 4))
    for n in range(x.shape[0]):
        xi = x[n]
        yi = y[n]
        xn0 = rays[yi, xi, 0]
        yn0 = rays[yi, xi, 1]
        if pinhole:
            a00, a01, a10, a11 = 1.0 / fx, 0.0, 0.0, 1.0 / fy
        else:
            a00, a01 = jac_inv[yi, xi, 0, 0], jac_inv[yi, xi, 0, 1]
            a10, a11 = jac_inv[yi, xi, 1, 0], jac_inv[yi, xi, 1, 1]
        _surface_constants(frame, group_sphere, c[n, 0], c[n, 1], c[n, 2], consts, group_consts)
        k0, _ = _hit_at(R, n, frame, bounds, group_sphere, group_range, consts, group_consts,
                        xn0, yn0)
        best = math.inf
        for d in range(n_dirs):
            ang = 2.0 * math.pi * d / n_dirs
            ux = math.cos(ang)
            uy = math.sin(ang)
            dnx = a00 * ux + a01 * uy
            dny = a10 * ux + a11 * uy
            prev_k = k0
            prev_r = 0.0
            m = 1
            while m * step_px <= search_px * (1.0 + 1e-12) and prev_r < best:
                r = m * step_px
                k, _ = _hit_at(R, n, frame, bounds, group_sphere, group_range, consts,
                               group_consts, xn0 + r * dnx, yn0 + r * dny)
                if k != prev_k:
                    lo = prev_r
                    hi = r
                    for _it in range(10):
                        mid = 0.5 * (lo + hi)
                        km, _ = _hit_at(R, n, frame, bounds, group_sphere, group_range, consts,
                                        group_consts, xn0 + mid * dnx, yn0 + mid * dny)
                        if km == prev_k:
                            lo = mid
                        else:
                            hi = mid
                    r0 = 0.5 * (lo + hi)
                    klo, slo = _hit_at(R, n, frame, bounds, group_sphere, group_range, consts,
                                       group_consts, xn0 + (r0 - span_px) * dnx,
                                       yn0 + (r0 - span_px) * dny)
                    khi, shi = _hit_at(R, n, frame, bounds, group_sphere, group_range, consts,
                                       group_consts, xn0 + (r0 + span_px) * dnx,
                                       yn0 + (r0 + span_px) * dny)
                    if klo < 0 or khi < 0 or abs(shi - slo) > jump * min(slo, shi):
                        best = min(best, r0)
                        break
                    prev_k = k
                prev_r = r
                m += 1
        out[n] = best


@njit
def _surface_id_kernel(x, y, rays, R, c, frame, bounds, group_sphere, group_range, out):
    """Surface id (-1: none) that pixel ``(x[n], y[n])`` sees from pose ``R[n]``, ``c[n]``."""
    consts = np.empty((frame.shape[0], 3))
    group_consts = np.empty((group_sphere.shape[0], 4))
    for n in range(x.shape[0]):
        xn = rays[y[n], x[n], 0]
        yn = rays[y[n], x[n], 1]
        dx = R[n, 0, 0] * xn + R[n, 0, 1] * yn + R[n, 0, 2]
        dy = R[n, 1, 0] * xn + R[n, 1, 1] * yn + R[n, 1, 2]
        dz = R[n, 2, 0] * xn + R[n, 2, 1] * yn + R[n, 2, 2]
        _surface_constants(frame, group_sphere, c[n, 0], c[n, 1], c[n, 2], consts, group_consts)
        out[n], _, _, _ = _nearest_hit(frame, bounds, group_sphere, group_range, consts,
                                       group_consts, dx, dy, dz)


@njit(inline="always")
def _segment_distance(px, py, ax, ay, bx, by):
    """``(distance, u)``: from ``(px, py)`` to the segment from ``(ax, ay)`` to ``(bx, by)``,
    and the parameter in [0, 1] of the segment's point nearest it."""
    ex = bx - ax
    ey = by - ay
    ee = ex * ex + ey * ey
    u = 0.0 if ee == 0.0 else min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / ee))
    qx = ax + u * ex - px
    qy = ay + u * ey - py
    return math.sqrt(qx * qx + qy * qy), u


@njit
def _boundary_kernel(x, y, rays, jac, jac_inv, pinhole, R, c, v, w, fx, fy, frame, bounds,
                     s0, s1, flow_out, grad_out, flow_n_out, grad_n_out, owner_out):
    """Ground truth of events made by an edge between two surfaces crossing their pixel (the
    pixel sees surface ``s0[n]`` before the event and ``s1[n]`` after it: an occlusion
    boundary or a crease).

    The edge is the one of the two rectangles' finite edges nearest the pixel's ray in the
    image (a 3-D segment projects to a segment in undistorted normalized coordinates), of the
    rectangle it belongs to, the owner. Writes the motion (Longuet-Higgins & Prazdny) of the
    edge's point nearest the pixel in the image (at most one sample's motion away) as the flow,
    and the edge's unit normal (normalized coordinates) as the gradient, so that the normal
    flow is the edge's motion across itself; per pixel through the lens at the pixel as in
    :func:`_groundtruth_kernel` (the flow by ``jac``, the normal as a gradient by
    ``jac_inv^T``). The point's own motion, not that of the owner's plane along the pixel's
    ray: at a face seen nearly edge-on that plane meets the ray far from the edge.
    ``owner_out[n]``: the owner, or -1 where neither rectangle has a finite edge in front of
    the camera (the outputs of that event are left unchanged). Poses and twists per event as
    for :func:`_groundtruth_kernel`."""
    # one rectangle's corners, projected: image x, y, depth, in front of the camera
    ux = np.empty(4)
    uy = np.empty(4)
    uz = np.empty(4)
    front = np.empty(4, np.bool_)
    for n in range(x.shape[0]):
        xi = x[n]
        yi = y[n]
        xn = rays[yi, xi, 0]
        yn = rays[yi, xi, 1]
        best = math.inf
        owner = -1
        tx = 0.0
        ty = 0.0
        ex = 0.0
        ey = 0.0
        ez = 0.0
        for side in range(2):
            k = s0[n] if side == 0 else s1[n]
            if k < 0 or (side == 1 and k == s0[n]):
                continue
            a0, a1, b0, b1 = bounds[k, 0], bounds[k, 1], bounds[k, 2], bounds[k, 3]
            if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(b0)
                    and math.isfinite(b1)):
                continue
            # the corners in order around the rectangle, projected
            for m in range(4):
                a = a0 if m == 0 or m == 3 else a1
                b = b0 if m < 2 else b1
                qx = frame[k, 0, 0] + a * frame[k, 1, 0] + b * frame[k, 2, 0] - c[n, 0]
                qy = frame[k, 0, 1] + a * frame[k, 1, 1] + b * frame[k, 2, 1] - c[n, 1]
                qz = frame[k, 0, 2] + a * frame[k, 1, 2] + b * frame[k, 2, 2] - c[n, 2]
                X = R[n, 0, 0] * qx + R[n, 1, 0] * qy + R[n, 2, 0] * qz
                Y = R[n, 0, 1] * qx + R[n, 1, 1] * qy + R[n, 2, 1] * qz
                Z = R[n, 0, 2] * qx + R[n, 1, 2] * qy + R[n, 2, 2] * qz
                front[m] = Z > 1e-9
                ux[m] = X / Z if front[m] else 0.0
                uy[m] = Y / Z if front[m] else 0.0
                uz[m] = Z
            for m in range(4):
                j = (m + 1) % 4
                if not (front[m] and front[j]):
                    continue
                dist, u = _segment_distance(xn, yn, ux[m], uy[m], ux[j], uy[j])
                if dist < best:
                    best, owner = dist, k
                    tx, ty = ux[j] - ux[m], uy[j] - uy[m]
                    # the edge point seen at parameter u of the image segment (perspective:
                    # 3-D parameter u Z_m / ((1 - u) Z_j + u Z_m))
                    lam = u * uz[m] / ((1.0 - u) * uz[j] + u * uz[m])
                    ez = (1.0 - lam) * uz[m] + lam * uz[j]
                    ex = ux[m] + u * (ux[j] - ux[m])
                    ey = uy[m] + u * (uy[j] - uy[m])
        owner_out[n] = -1
        tnorm = math.sqrt(tx * tx + ty * ty)
        if owner < 0 or tnorm == 0.0:
            continue
        owner_out[n] = owner
        # the motion of the edge point (image ex, ey; depth ez) nearest the pixel's ray
        fux, fuy = _motion_field(ex, ey, ez, v, w, n)
        gxn = -ty / tnorm
        gyn = tx / tnorm
        flow_n_out[n, 0] = fux
        flow_n_out[n, 1] = fuy
        grad_n_out[n, 0] = gxn
        grad_n_out[n, 1] = gyn
        if pinhole:
            flow_out[n, 0] = fx * fux
            flow_out[n, 1] = fy * fuy
            grad_out[n, 0] = gxn / fx
            grad_out[n, 1] = gyn / fy
        else:
            _through_lens(jac[yi, xi], jac_inv[yi, xi], fux, fuy, gxn, gyn, flow_out, grad_out, n)


@njit(inline="always")
def _hit_at(R, n, frame, bounds, group_sphere, group_range, consts, group_consts, xn, yn):
    """``(surface id, depth)`` along normalized ray ``(xn, yn)`` from pose ``n`` of ``R``."""
    dx = R[n, 0, 0] * xn + R[n, 0, 1] * yn + R[n, 0, 2]
    dy = R[n, 1, 0] * xn + R[n, 1, 1] * yn + R[n, 1, 2]
    dz = R[n, 2, 0] * xn + R[n, 2, 1] * yn + R[n, 2, 2]
    hit, s, _, _ = _nearest_hit(frame, bounds, group_sphere, group_range, consts, group_consts,
                                dx, dy, dz)
    return hit, s


@njit(inline="always")
def _hit_derivative(frame, k, s, dx, dy, dz, den, rx, ry, rz):
    """``(da, db)``: change of rectangle ``k``'s texture coordinates (m) at the hit ``s`` of
    ray ``d`` (``den = n . d``) when the ray changes by ``r`` = d(d)/d(coordinate):
    ``dp = s (r - d (n . r) / (n . d))``, ``da = e_a . dp``, ``db = e_b . dp``."""
    nr = frame[k, 3, 0] * rx + frame[k, 3, 1] * ry + frame[k, 3, 2] * rz
    px = s * (rx - dx * nr / den)
    py = s * (ry - dy * nr / den)
    pz = s * (rz - dz * nr / den)
    return (frame[k, 1, 0] * px + frame[k, 1, 1] * py + frame[k, 1, 2] * pz,
            frame[k, 2, 0] * px + frame[k, 2, 1] * py + frame[k, 2, 2] * pz)


@njit
def _stripes_value(u, period, k, log_lo, log_hi):
    """Log intensity and dL/du of the smoothed square wave at phase ``u`` (px)."""
    lo = math.exp(log_lo)
    hi = math.exp(log_hi)
    arg = 2.0 * math.pi * u / period
    th = math.tanh(k * math.sin(arg))
    s = 0.5 + 0.5 * th
    intensity = lo + (hi - lo) * s
    ds_du = 0.5 * (1.0 - th * th) * k * math.cos(arg) * 2.0 * math.pi / period
    return math.log(intensity), (hi - lo) * ds_du / intensity


@njit
def _render_stripes_kernel(t, speed, offset, period, k, log_lo, log_hi, L_out):
    """Render the stripes scene at time ``t`` (s) into ``L_out`` (H, W); per-row ``speed``, ``offset``."""
    H, W = L_out.shape
    for y in range(H):
        if y > 0 and speed[y] == speed[y - 1] and offset[y] == offset[y - 1]:
            for x in range(W):  # rows of one band are identical
                L_out[y, x] = L_out[y - 1, x]
            continue
        shift = speed[y] * t + offset[y]
        for x in range(W):
            value, _ = _stripes_value(x - shift, period, k, log_lo, log_hi)
            L_out[y, x] = value


@njit
def _stripes_gradient_kernel(x, y, t, speed, offset, period, k, log_lo, log_hi, grad_out):
    """Per-event log-intensity gradient (1/px) of the stripes scene at times ``t`` (s)."""
    for n in range(x.shape[0]):
        row = y[n]
        _, d_u = _stripes_value(x[n] - speed[row] * t[n] - offset[row], period, k, log_lo, log_hi)
        grad_out[n, 0] = d_u
        grad_out[n, 1] = 0.0


# -- wrappers used by the simulator --------------------------------------------------------------
_GT_CHUNK = 1 << 18

#: Occlusion-boundary search of :meth:`SceneRenderer.edge_distance_px`: radius and step (sensor
#: px), directions, and the relative depth change within ``EDGE_SPAN_PX`` on either side of a
#: change of surface that makes it a boundary. A crease between faces in view changes depth by
#: ~0.2 % over those 0.2 px (a face slanted 60 deg at fx = 200 px); the occlusions of the boxes
#: and cards scenes by 10-35 %; a side face seen within a few degrees of edge-on, by more than
#: 5 %: it is a boundary at the pixel scale, as it is for the motion field.
EDGE_SEARCH_PX = 3.0
EDGE_STEP_PX = 0.75
EDGE_DIRECTIONS = 12
EDGE_SPAN_PX = 0.1
EDGE_DEPTH_JUMP = 0.05


class SceneRenderer:
    """Renders a :class:`~pcaflow.datasets.sim.surfaces.SurfaceScene` along a camera motion.

    ``camera``: a :class:`~pcaflow.calib.CameraModel` (pinhole or with a lens). :meth:`render`
    draws the image at a time and measures (:meth:`measure`) the largest displacement of the
    grid pixels' scene points since the last :meth:`commit`-ted pose; :meth:`commit` accepts
    it. ``grid_step``: :func:`displacement_grid`'s (1: every pixel). :meth:`fire` renders and
    fires the pixels due at a run of samples, skipping where :attr:`can_skip` (one plane).
    """

    def __init__(self, motion, scene, camera, grid_step: int = DISPLACEMENT_GRID_STEP):
        self.motion = motion
        self.scene = scene
        self.camera = camera
        self.arrays = scene.kernel_arrays()
        self.fx, self.fy, self.cx, self.cy = camera.fx, camera.fy, camera.cx, camera.cy
        self.width, self.height = camera.width, camera.height
        self.pinhole = camera.distortion == "none"
        self.lens, self.lens_k = lens_coefficients(camera)
        self.rays = np.ascontiguousarray(camera.undistortion_lut())
        if self.pinhole:  # unused by the kernels (fx, fy give them)
            self.jac = self.jac_inv = np.zeros((1, 1, 2, 2))
        else:
            self.jac = np.ascontiguousarray(camera.pixel_jacobian(
                self.rays.reshape(-1, 2)).reshape(self.height, self.width, 2, 2))
            self.jac_inv = np.ascontiguousarray(camera.flow_jacobian_lut())
        self.grid_x, self.grid_y = displacement_grid(self.width, self.height, grid_step)
        self._grid_points = np.zeros((len(self.grid_x), 3))
        self._grid_points_new = np.zeros_like(self._grid_points)
        self._have_prev = False
        gx = np.linspace(0.0, self.width - 1.0, 9)
        gy = np.linspace(0.0, self.height - 1.0, 7)
        X, Y = np.meshgrid(gx, gy)
        if self.pinhole:
            self._grid_n = ((X.ravel() - self.cx) / self.fx, (Y.ravel() - self.cy) / self.fy)
            self._grid_jac = None
        else:
            n = camera.normalized_from_pixel(np.stack([X.ravel(), Y.ravel()], axis=1))
            self._grid_n = (n[:, 0], n[:, 1])
            self._grid_jac = camera.pixel_jacobian(n)
        a = self.arrays
        # skipping needs one surface the pixels cannot leave: one unbounded rectangle
        self.can_skip = a["frame"].shape[0] == 1 and bool(np.all(np.isinf(a["bounds"])))
        self.skip_arrays = _NO_SKIPS
        if self.can_skip:
            rows, cols, start = a["texture_shape"][a["texture_index"][0]]
            tex = a["textures"][start:start + rows * cols].reshape(rows, cols)
            self.skip_arrays = texture_range_pyramid(tex)

    def pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(R_P_c (3, 3), c_P (3,))`` at ``t_s`` (s since start)."""
        R, c = self.motion.pose_P(np.array([t_s]))
        return R[0], c[0]

    def measure(self, R: np.ndarray, c: np.ndarray) -> tuple[float, float]:
        """``(displacement px, scale texels per px)`` of the camera pose ``R``, ``c`` on the
        displacement grid (:func:`_grid_kernel`; the displacement since the last
        :meth:`commit`-ted pose, 0 before the first). Displacement -1: a grid pixel's ray meets
        no surface in front of the camera."""
        a = self.arrays
        disp, scale = _grid_kernel(
            R, c, self.grid_x, self.grid_y, self.rays, self.lens, self.lens_k, self.fx,
            self.fy, self.cx, self.cy, a["frame"], a["bounds"], a["group_sphere"],
            a["group_range"], a["texture_index"], a["texture_offset"], a["inv_texel"],
            self._grid_points, self._have_prev, self._grid_points_new)
        return float(disp), float(scale)

    def render_values(self, R: np.ndarray, c: np.ndarray, L_out: np.ndarray) -> bool:
        """Log intensity of every pixel from the camera pose ``R``, ``c`` into ``L_out``; False
        if some ray meets no surface in front of the camera."""
        a = self.arrays
        return bool(_render_all_kernel(
            R, c, self.rays, a["frame"], a["bounds"], a["group_sphere"], a["group_range"],
            a["texture_index"], a["texture_offset"], a["textures"], a["texture_shape"],
            a["inv_texel"], L_out))

    def render(self, t_s: float, L_out: np.ndarray) -> float:
        """Log intensity at ``t_s`` (s since start) into ``L_out``; returns the displacement
        on the grid since the last :meth:`commit` (px, :meth:`measure`), or -1 if some ray
        meets no surface in front of the camera."""
        R, c = self.pose(t_s)
        if not self.render_values(R, c, L_out):
            return -1.0
        return self.measure(R, c)[0]

    def commit(self) -> None:
        """Accept the last measured pose: later displacements are measured from it."""
        self._grid_points, self._grid_points_new = self._grid_points_new, self._grid_points
        self._have_prev = True

    def fire(self, Rs, cs, ts, base, m_end, due_cap, texels_per_sample, dt_max, state, events,
             refractory_us, t0_us, resume, skip: bool = True) -> int:
        """:func:`_fire_kernel` of this scene for the samples ``resume[0] .. m_end - 1``;
        ``texels_per_sample``: the bound of a pixel's texture motion per sample that skips
        assume. ``state`` has the per-pixel arrays (``L_last``, ``due``, ``block_due``,
        ``anchor``, ``reach``, ``retry``, ``level``, ``ref``, ``c_pos``, ``c_neg``,
        ``last_us``, ``rays``: the pixels' normalized rays, :attr:`rays` or a copy) and the leak
        ``drift`` (1/s), ``events`` the output arrays ``t``, ``x``,
        ``y``, ``p``. ``skip``: start skips where the scene allows them (:attr:`can_skip`); skips
        already under way are kept either way."""
        a = self.arrays
        lo, hi, index = self.skip_arrays if skip else _NO_SKIPS
        level_k = np.array([int(0.5 * B / texels_per_sample) for B in index[:, 3]], np.int64)
        return int(_fire_kernel(
            Rs, cs, ts, base, m_end, due_cap, state["rays"], a["frame"], a["bounds"],
            a["group_sphere"], a["group_range"], a["texture_index"], a["texture_offset"],
            a["textures"], a["texture_shape"], a["inv_texel"], lo, hi, index, level_k, dt_max,
            state["L_last"], state["due"], state["block_due"], state["anchor"],
            state["reach"], state["retry"], state["level"], state["ref"], state["c_pos"],
            state["c_neg"], float(state["drift"]), state["last_us"], refractory_us,
            t0_us, events.t, events.x, events.y, events.p, events.m, resume))

    def depth_along_rays(self, t_s: float, xn: np.ndarray, yn: np.ndarray):
        """``(depth (M,) m, surface id (M,))`` of the scene along normalized rays ``(xn, yn)``
        at ``t_s`` (NaN and -1 where a ray meets no surface in front of the camera)."""
        R, c, _, _ = self.motion.state(np.array([t_s]))
        xn = np.ascontiguousarray(xn, np.float64).reshape(-1)
        yn = np.ascontiguousarray(yn, np.float64).reshape(-1)
        depth, surface = np.empty(len(xn)), np.empty(len(xn), np.int64)
        a = self.arrays
        _depth_kernel(R[0], c[0], xn, yn, a["frame"], a["bounds"], a["group_sphere"],
                      a["group_range"], depth, surface)
        return depth, surface

    def speed_bound_px_s(self, t_s: float) -> float:
        """Largest motion-field speed (px/s) over a 9x7 grid of the image at ``t_s``."""
        from pcaflow.datasets.sim.motion import motion_field_px_s

        _, _, v, w = self.motion.state(np.array([t_s]))
        xn, yn = self._grid_n
        z, _ = self.depth_along_rays(t_s, xn, yn)
        if self._grid_jac is None:
            u = motion_field_px_s(xn, yn, z, v[0], w[0], self.fx, self.fy)
        else:
            u = np.einsum("nij,nj->ni", self._grid_jac,
                          motion_field_px_s(xn, yn, z, v[0], w[0], 1.0, 1.0))
        speed = np.hypot(u[:, 0], u[:, 1])
        return float(np.max(speed)) if np.all(np.isfinite(speed)) else math.inf

    def _event_chunks(self, t_s: np.ndarray):
        """``(slice, (R, c, v, w))`` per chunk of at most ``_GT_CHUNK`` events: the camera's
        pose and twist at each event's time ``t_s`` (s), computed once per distinct time of
        a time-sorted chunk (tens of events share each microsecond of an HD sensor)."""
        n = len(t_s)
        for i in range(0, n, _GT_CHUNK):
            sl = slice(i, min(n, i + _GT_CHUNK))
            t = t_s[sl]
            if len(t) > 1 and np.all(t[1:] >= t[:-1]):
                first = np.r_[True, t[1:] != t[:-1]]
                which = np.cumsum(first) - 1
                yield sl, tuple(a[which] for a in self.motion.state(t[first]))
            else:
                yield sl, self.motion.state(t)

    def groundtruth(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        """Per-event ground truth at integer pixels ``x``, ``y`` and times ``t_s`` (s), a dict:
        ``flow_px_s``, ``grad_px`` (N, 2) in distorted pixels; ``flow_normalized_s``,
        ``grad_normalized`` (N, 2) in normalized coordinates; ``depth_m`` (N,); ``surface``
        (N,) int16, the id of the surface the pixel sees (its motion field and gradient).

        Returns None if some ray meets no surface (cannot happen for renderable poses).
        """
        n = len(x)
        out = {k: np.empty((n, 2)) for k in ("flow_px_s", "grad_px", "flow_normalized_s",
                                             "grad_normalized")}
        out["depth_m"] = np.empty(n)
        surface = np.empty(n, np.int64)
        xi = np.asarray(x, np.intp)
        yi = np.asarray(y, np.intp)
        a = self.arrays
        for sl, (R, c, v, w) in self._event_chunks(t_s):
            status = _groundtruth_kernel(
                xi[sl], yi[sl], self.rays, self.jac, self.jac_inv, self.pinhole, R, c, v, w,
                self.fx, self.fy, a["frame"], a["bounds"], a["group_sphere"], a["group_range"],
                a["texture_index"],
                a["texture_offset"], a["textures"], a["texture_shape"], a["inv_texel"],
                out["flow_px_s"][sl], out["grad_px"][sl], out["flow_normalized_s"][sl],
                out["grad_normalized"][sl], out["depth_m"][sl], surface[sl])
            if status != 0:
                return None
        out["surface"] = surface.astype(np.int16)
        return out

    def edge_distance_px(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray,
                         search_px: float = EDGE_SEARCH_PX, step_px: float = EDGE_STEP_PX,
                         directions: int = EDGE_DIRECTIONS) -> np.ndarray:
        """Per-event distance (N,) float32, sensor px, from each event's pixel to the nearest
        occlusion boundary in the image at the event's time (:func:`_edge_distance_kernel`);
        ``inf`` where none is within ``search_px``. A scene of one plane has none: all inf.
        Found along ``directions`` rays from the pixel (so up to ``1 / cos(pi /
        directions)`` too far, 3.5 % for 12) in steps of ``step_px`` (slivers narrower than a
        step can be missed), through the lens linearized at the pixel."""
        n = len(x)
        out = np.full(n, np.inf)
        if len(self.scene.rectangles) == 1 or n == 0:
            return out.astype(np.float32)
        xi = np.asarray(x, np.intp)
        yi = np.asarray(y, np.intp)
        a = self.arrays
        for sl, (R, c, _, _) in self._event_chunks(t_s):
            _edge_distance_kernel(xi[sl], yi[sl], self.rays, self.jac_inv, self.pinhole,
                                  self.fx, self.fy, R, c, a["frame"], a["bounds"],
                                  a["group_sphere"], a["group_range"], float(search_px),
                                  float(step_px), int(directions), EDGE_SPAN_PX, EDGE_DEPTH_JUMP,
                                  out[sl])
        return out.astype(np.float32)

    def surface_ids(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """Surface id (N,) int64 that each pixel ``(x, y)`` sees at its time ``t_s`` (s)."""
        n = len(x)
        out = np.empty(n, np.int64)
        xi = np.asarray(x, np.intp)
        yi = np.asarray(y, np.intp)
        a = self.arrays
        for sl, (R, c, _, _) in self._event_chunks(t_s):
            _surface_id_kernel(xi[sl], yi[sl], self.rays, R, c, a["frame"], a["bounds"],
                               a["group_sphere"], a["group_range"], out[sl])
        return out

    def boundary_groundtruth(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray,
                             before_s: np.ndarray, after_s: np.ndarray, gt: dict) -> np.ndarray:
        """Replace, in ``gt`` (:meth:`groundtruth` of the same events), the flow and gradient
        of the events made by an edge crossing their pixel, and return their mask (N,) bool.

        An event at ``t_s`` rendered between the samples at ``before_s`` and ``after_s`` whose
        pixel sees another surface at each is made by the edge between those surfaces
        sweeping across the pixel centre (within one sample's motion, at most
        ``max_px_per_sample``), not by the texture of the surface it sees at ``t_s``: its
        normal flow is that edge's motion across itself (:func:`_boundary_kernel`). The depth
        and surface id stay those of the surface seen at ``t_s``."""
        n = len(x)
        mask = np.zeros(n, bool)
        if len(self.scene.rectangles) == 1 or n == 0:
            return mask
        s0 = self.surface_ids(x, y, before_s)
        s1 = self.surface_ids(x, y, after_s)
        idx = np.flatnonzero(s0 != s1)
        if idx.size == 0:
            return mask
        xi = np.asarray(x, np.intp)[idx]
        yi = np.asarray(y, np.intp)[idx]
        cols = ("flow_px_s", "grad_px", "flow_normalized_s", "grad_normalized")
        sub = {k: np.ascontiguousarray(gt[k][idx]) for k in cols}
        owner = np.empty(len(idx), np.int64)
        a = self.arrays
        for sl, (R, c, v, w) in self._event_chunks(np.asarray(t_s)[idx]):
            _boundary_kernel(xi[sl], yi[sl], self.rays, self.jac, self.jac_inv, self.pinhole,
                             R, c, v, w, self.fx, self.fy, a["frame"], a["bounds"],
                             s0[idx[sl]], s1[idx[sl]], sub["flow_px_s"][sl], sub["grad_px"][sl],
                             sub["flow_normalized_s"][sl], sub["grad_normalized"][sl], owner[sl])
        for k in cols:
            gt[k][idx] = sub[k]
        mask[idx[owner >= 0]] = True
        return mask

    def flow_and_gradient(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        """Motion field (N, 2) px/s and log-intensity gradient (N, 2) 1/px at events."""
        gt = self.groundtruth(x, y, t_s)
        return None if gt is None else (gt["flow_px_s"], gt["grad_px"])


class PlaneRenderer(SceneRenderer):
    """A :class:`SceneRenderer` of one textured plane
    (:func:`~pcaflow.datasets.sim.surfaces.plane_scene` of a
    :class:`~pcaflow.datasets.sim.scene.PlaneTexture`)."""

    def __init__(self, motion, texture, camera, grid_step: int = DISPLACEMENT_GRID_STEP):
        super().__init__(motion, plane_scene(texture), camera, grid_step)
        self.texture = texture


class StripesRenderer:
    """Renders the :class:`~pcaflow.datasets.sim.scene.StripesScene` (static camera).

    The scene is a 2-D image: no lens; ``fx``, ``fy`` (px) only convert its ground truth to
    normalized coordinates of a pinhole camera.
    """

    def __init__(self, scene, width, height, fx=1.0, fy=1.0):
        from pcaflow.datasets.sim.scene import INTENSITY_HI, INTENSITY_LO

        self.scene = scene
        self.width, self.height = int(width), int(height)
        self.fx, self.fy = float(fx), float(fy)
        self.speed, self.offset = scene.band_of_rows(self.height)
        self.args = (float(scene.period_px), float(scene.k), math.log(INTENSITY_LO),
                     math.log(INTENSITY_HI))
        self._t_prev = None
        self._t_new = None

    def render(self, t_s: float, L_out: np.ndarray) -> float:
        _render_stripes_kernel(float(t_s), self.speed, self.offset, *self.args, L_out)
        self._t_new = float(t_s)
        if self._t_prev is None:
            return 0.0
        return float(np.max(np.abs(self.speed))) * abs(self._t_new - self._t_prev)

    def commit(self) -> None:
        self._t_prev = self._t_new

    def speed_bound_px_s(self, t_s: float) -> float:
        return float(np.max(np.abs(self.speed)))

    def flow_and_gradient(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        yi = np.asarray(y, np.int64)
        flow = np.stack([self.speed[yi], np.zeros(len(yi))], axis=1)
        grad = np.empty((len(yi), 2))
        _stripes_gradient_kernel(np.asarray(x, np.float64), yi, np.asarray(t_s, np.float64),
                                 self.speed, self.offset, *self.args, grad)
        return flow, grad

    def groundtruth(self, x: np.ndarray, y: np.ndarray, t_s: np.ndarray):
        """As :meth:`SceneRenderer.groundtruth`; the depth is NaN (a 2-D scene), the surface 0."""
        flow, grad = self.flow_and_gradient(x, y, t_s)
        f = np.array([self.fx, self.fy])
        return {"flow_px_s": flow, "grad_px": grad, "flow_normalized_s": flow / f,
                "grad_normalized": grad * f, "depth_m": np.full(len(flow), np.nan),
                "surface": np.zeros(len(flow), np.int16)}
