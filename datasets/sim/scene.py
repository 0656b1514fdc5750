"""Scenes of the simulator: periodic textures on the plane, and the two-stripes 2-D scene.

A plane texture is a periodic raster of **log intensity** (natural log of an intensity in
(0, 1]), sampled at ``(a, b) = (i * texel_m, j * texel_m)`` for column ``i``, row ``j`` of
:attr:`PlaneTexture.log_intensity`, where ``a``, ``b`` are metres along the plane-frame axes
``x_P`` (right in the first image) and ``y_P`` (down in the first image). The renderer
interpolates it bilinearly (:mod:`pcaflow.datasets.sim.render`) and wraps around, so the plane
is infinite and always fills the view. Every texture is band-limited to about a pixel at the
nominal 2 m depth (edges ~1 px wide, finest noise ~2 px) so point sampling at pixel centres does
not alias and the log-intensity gradient is well defined where events happen.

Scenes:
  ``checkerboard``: black/white squares of 0.25 m (25 px at 2 m) with tanh-smoothed edges,
    as in the paper's set-up.
  ``shapes``: random anti-aliased circles, rectangles and triangles of random grey levels.
  ``natural``: smoothed multi-scale noise with a 1/f amplitude spectrum (like natural images).
  ``boxes``: not one plane but the checkerboard plane with textured boxes standing on it
    (:mod:`pcaflow.datasets.sim.surfaces`, which uses these textures).
  ``cards``: the checkerboard plane with textured rectangles floating in front of it at
    different depths (:func:`pcaflow.datasets.sim.surfaces.cards_scene`).
  ``stripes``: not a plane texture but a 2-D image-plane scene (:class:`StripesScene`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pcaflow.errors import ConfigError

PLANE_SCENES = ("checkerboard", "shapes", "natural")
#: Every scene: the plane textures, boxes on the checkerboard plane
#: (:func:`pcaflow.datasets.sim.surfaces.boxes_scene`), cards in front of it
#: (:func:`pcaflow.datasets.sim.surfaces.cards_scene`) and the 2-D stripes.
SCENES = PLANE_SCENES + ("boxes", "cards", "stripes")

#: Darkest and brightest intensity of every texture (relative units): the log-intensity range
#: ln(0.25 / 0.75) keeps ~5 events per edge at C = 0.2 and realistic event rates.
INTENSITY_LO, INTENSITY_HI = 0.25, 0.75


@dataclasses.dataclass(frozen=True, eq=False)
class PlaneTexture:
    """A periodic log-intensity raster on the plane.

    ``log_intensity``: float32 (rows, cols), natural log of intensity, row ``j`` at
    ``b = j * texel_m``, column ``i`` at ``a = i * texel_m``; ``texel_m``: spacing, metres.
    The texture repeats with period ``cols * texel_m`` along ``a`` and ``rows * texel_m`` along b.
    """

    log_intensity: np.ndarray
    texel_m: float
    name: str = ""

    @property
    def period_m(self) -> tuple[float, float]:
        """``(period along a, period along b)``, metres."""
        rows, cols = self.log_intensity.shape
        return cols * self.texel_m, rows * self.texel_m


def make_texture(scene: str, rng: np.random.Generator) -> PlaneTexture:
    """The texture of plane scene ``scene`` (one of :data:`PLANE_SCENES`), drawn from ``rng``."""
    if scene == "checkerboard":
        return checkerboard_texture()
    if scene == "shapes":
        return shapes_texture(rng)
    if scene == "natural":
        return natural_texture(rng)
    raise ConfigError(f"unknown plane scene {scene!r}; expected one of {PLANE_SCENES}")


def _log_of_unit(s: np.ndarray) -> np.ndarray:
    """Log intensity of ``s`` in [0, 1] mapped linearly onto [INTENSITY_LO, INTENSITY_HI]."""
    return np.log(INTENSITY_LO + (INTENSITY_HI - INTENSITY_LO) * s).astype(np.float32)


def checkerboard_texture(square_m: float = 0.25, edge_m: float = 0.005,
                         texel_m: float = 0.0025) -> PlaneTexture:
    """Checkerboard of ``square_m`` squares; edges smoothed over ~``edge_m`` (metres).

    Intensity ``s = 1/2 + 1/2 tanh(k sin(pi a / L)) tanh(k sin(pi b / L))`` with ``L =
    square_m`` and ``k = L / (pi edge_m)``, so that near an edge the profile is
    ``tanh(distance / edge_m)``. One period (two squares) is stored.
    """
    n = int(round(2 * square_m / texel_m))
    if n < 8 or abs(n * texel_m - 2 * square_m) > 1e-9:
        raise ConfigError(f"checkerboard square {square_m} m is not a multiple of the texel "
                          f"{texel_m} m")
    k = square_m / (math.pi * edge_m)
    u = np.tanh(k * np.sin(math.pi * np.arange(n) * texel_m / square_m))
    s = 0.5 + 0.5 * u[:, None] * u[None, :]
    return PlaneTexture(_log_of_unit(s), texel_m, "checkerboard")


def natural_texture(rng: np.random.Generator, size: int = 1024, texel_m: float = 0.004,
                    finest_m: float = 0.03, coarsest_m: float = 1.0,
                    slope: float = 1.1) -> PlaneTexture:
    """Smoothed multi-scale noise: white noise filtered to a 1/f amplitude spectrum.

    Wavelengths between ``finest_m`` (Gaussian roll-off below) and ``coarsest_m`` (no DC, the
    coarsest scales damped) metres; filtered in the Fourier domain, so the texture is exactly
    periodic. The result is normalized to zero mean, unit variance and squashed by the logistic
    curve ``1 / (1 + exp(-slope z))`` into [INTENSITY_LO, INTENSITY_HI].
    """
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size, d=texel_m)  # cycles per metre
    fr = np.hypot(f[:, None], f[None, :])
    with np.errstate(divide="ignore"):
        amp = np.where(fr > 0, 1.0 / fr, 0.0)
    amp *= np.exp(-0.5 * (fr * finest_m) ** 2)          # band limit at the finest scale
    amp *= 1.0 - np.exp(-0.5 * (fr * coarsest_m) ** 2)  # roll off the coarsest scales
    z = np.real(np.fft.ifft2(np.fft.fft2(white) * amp))
    z = (z - z.mean()) / z.std()
    s = 1.0 / (1.0 + np.exp(-slope * z))
    return PlaneTexture(_log_of_unit(s), texel_m, "natural")


def shapes_texture(rng: np.random.Generator, size: int = 4096, texel_m: float = 0.001,
                   n_shapes: int = 200, edge_m: float = 0.005) -> PlaneTexture:
    """Random circles, rectangles and triangles (painter's order) on a light background.

    Sizes (circumscribed diameters) 0.12-0.5 m, grey levels uniform in [0, 1] of the intensity
    range, edges anti-aliased with a ``tanh(signed distance / edge_m)`` profile. Shapes wrap
    around the period (4.096 m).

    The texel is a fifth of the edge width, so that the bilinear interpolant's gradient, the
    ground truth's normal direction, follows an edge at any angle. With 4 mm texels (an edge
    1.25 texels wide, 0.4 px at 2 m through fx = 200) the interpolant's steps turned the true
    normal by 3.0 deg on average between an event and its 3 x 3 neighbours (1.8 deg at 2 mm,
    1.2 deg at 1 mm, what the shapes' own curvature leaves; the checkerboard's axis-aligned
    edges 0.04 deg), a variation below the pixel scale that no sensor samples.
    """
    period = size * texel_m
    s = np.full((size, size), 0.85)
    for _ in range(n_shapes):
        kind = rng.integers(3)
        centre = rng.uniform(0.0, period, 2)
        radius = rng.uniform(0.06, 0.25)
        grey = rng.uniform(0.0, 1.0)
        # Box of texels around the shape, wrapped periodically.
        half = radius + 4 * edge_m
        ia = np.arange(int(math.floor((centre[0] - half) / texel_m)),
                       int(math.ceil((centre[0] + half) / texel_m)) + 1)
        jb = np.arange(int(math.floor((centre[1] - half) / texel_m)),
                       int(math.ceil((centre[1] + half) / texel_m)) + 1)
        da = ia * texel_m - centre[0]
        db = jb * texel_m - centre[1]
        A, B = np.meshgrid(da, db)
        if kind == 0:
            dist = np.hypot(A, B) - radius
        else:
            n_sides = 4 if kind == 1 else 3
            angle0 = rng.uniform(0, 2 * math.pi)
            angles = angle0 + 2 * math.pi * np.arange(n_sides) / n_sides
            # Signed distance to a convex regular polygon: max over its edges' half-planes.
            apothem = radius * math.cos(math.pi / n_sides)
            dist = np.max([np.cos(t) * A + np.sin(t) * B - apothem for t in angles], axis=0)
        cover = 0.5 - 0.5 * np.tanh(dist / edge_m)
        rows = jb % size
        cols = ia % size
        block = s[np.ix_(rows, cols)]
        s[np.ix_(rows, cols)] = block + cover * (grey - block)
    return PlaneTexture(_log_of_unit(s), texel_m, "shapes")


# -- the two-stripes scene ---------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StripesBand:
    """One horizontal band of the stripes scene: rows ``[row_start, row_stop)``.

    Its vertical stripes move right at ``speed_px_s`` (px/s), so every edge's true lifetime
    (time to move one pixel along its normal, the x axis) is ``1 / speed_px_s`` seconds.
    """

    name: str
    row_start: int
    row_stop: int
    speed_px_s: float
    offset_px: float

    @property
    def lifetime_s(self) -> float:
        return 1.0 / abs(self.speed_px_s)


@dataclasses.dataclass(frozen=True)
class StripesScene:
    """Two bands of vertical stripes, each moving at its own constant speed in the image.

    The log intensity at pixel ``(x, y)`` in band ``b`` at time ``t`` (s since the start) is
    ``ln(lo + (hi - lo) s(u))``, ``u = x - speed_b t - offset_b``,
    ``s(u) = 1/2 + 1/2 tanh(k sin(2 pi u / period_px))`` with ``k = period_px / (2 pi edge_px)``:
    stripes ``period_px / 2`` wide with ~``edge_px``-wide smoothed edges. The camera is static;
    the stripes are the moving objects.

    Names follow the paper's lifetime experiment, whose naming is the opposite of the speeds:
    ``slow_stripes`` are the faster ones (166.7 px/s, lifetime 6 ms) and ``fast_stripes`` the
    slower ones (83.3 px/s, lifetime 12 ms). We keep the paper's names so results compare.
    """

    bands: tuple[StripesBand, ...]
    period_px: float = 60.0
    edge_px: float = 1.0

    @property
    def k(self) -> float:
        return self.period_px / (2 * math.pi * self.edge_px)

    def band_of_rows(self, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-row ``(speed_px_s, offset_px)`` float64 arrays of length ``height``."""
        speed = np.zeros(height)
        offset = np.zeros(height)
        for b in self.bands:
            speed[b.row_start:b.row_stop] = b.speed_px_s
            offset[b.row_start:b.row_stop] = b.offset_px
        return speed, offset

    def band_index(self, y: np.ndarray) -> np.ndarray:
        """Index into :attr:`bands` of every row in ``y`` (int64)."""
        out = np.full(np.shape(y), -1, np.int64)
        for i, b in enumerate(self.bands):
            out[(y >= b.row_start) & (y < b.row_stop)] = i
        return out


#: True lifetimes of the paper's stripes experiment, seconds.
SLOW_STRIPES_LIFETIME_S = 0.006
FAST_STRIPES_LIFETIME_S = 0.012


def stripes_scene(height: int) -> StripesScene:
    """The paper's lifetime scene: ``slow_stripes`` (6 ms) on top, ``fast_stripes`` (12 ms) below."""
    if height < 2:
        raise ConfigError(f"the stripes scene needs at least 2 rows, got {height}")
    mid = height // 2
    return StripesScene(bands=(
        StripesBand("slow_stripes", 0, mid, 1.0 / SLOW_STRIPES_LIFETIME_S, 0.0),
        StripesBand("fast_stripes", mid, height, 1.0 / FAST_STRIPES_LIFETIME_S, 15.0),
    ))
