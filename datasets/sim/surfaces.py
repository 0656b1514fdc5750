"""3-D scenes of the simulator: textured planar rectangles in the plane frame ``P``.

A :class:`SurfaceScene` is a list of one-sided rectangles, each with an origin ``o``, in-plane
unit axes ``e_a``, ``e_b`` (its texture axes), a unit normal ``n`` pointing to the side it is
seen from, bounds ``[a_min, a_max] x [b_min, b_max]`` (metres along ``e_a``, ``e_b``; infinite
for the background) and a texture (an index into :attr:`SurfaceScene.textures`, with an offset
in metres so faces sharing a texture show different parts of it). A point ``p`` on it has
texture coordinates ``a = e_a . (p - o)``, ``b = e_b . (p - o)``. The renderer
(:mod:`pcaflow.datasets.sim.render`) shows along every ray the nearest rectangle it meets in
front of the camera; the index of that rectangle is the ``surface`` id of the ground truth.

Scenes:
  the plane scenes (``checkerboard``, ``shapes``, ``natural``): one infinite rectangle, the
    plane ``z_P = 0`` seen from ``z_P < 0`` (:func:`plane_scene`);
  ``boxes``: that plane with the checkerboard, and boxes standing on it toward the camera
    (:func:`boxes_scene`), each shown as its top and four sides (surface ids ``1 + 5 k + f``
    for box ``k``, face ``f`` in :data:`BOX_FACES`); the bottom lies on the plane and is never
    seen. Box tops show the ``shapes`` texture, sides a 0.1 m checkerboard, each face at its
    own random offset, so neighbouring faces differ.
  ``cards``: that plane with textured rectangles ("cards") floating in front of it at
    different depths, fronto-parallel or tilted (:func:`cards_scene`); surface id ``1 + k``
    for card ``k``. Cards show the ``natural`` texture, each at its own offset, so they differ
    from each other and from the checkerboard behind them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.errors import ConfigError

#: Faces of a box, in surface-id order: the top, then the sides whose outward normals are
#: ``+u``, ``-u``, ``+v``, ``-v`` (``u``, ``v`` the box's footprint axes, ``u`` at ``yaw_rad``
#: from ``x_P``).
BOX_FACES = ("top", "+u", "-u", "+v", "-v")

#: The camera must stay at least this fraction of ``plane_depth_m`` in front of every box top.
MIN_CLEARANCE_FRACTION = 0.25

#: Most boxes a boxes scene places (they must fit without overlapping near the view centre).
MAX_BOXES = 12

#: Most cards a cards scene places (each in its own depth layer).
MAX_CARDS = 8

#: Largest tilt of a card's normal from the plane's, degrees.
MAX_CARD_TILT_DEG = 25.0

_UP = np.array([0.0, 0.0, -1.0])  # toward the camera, out of the plane


@dataclasses.dataclass(frozen=True, eq=False)
class Rectangle:
    """One textured planar rectangle in the plane frame (see the module doc). Metres."""

    origin_m: np.ndarray
    axis_a: np.ndarray
    axis_b: np.ndarray
    normal: np.ndarray
    bounds_m: tuple[float, float, float, float]
    texture: int
    texture_offset_m: tuple[float, float] = (0.0, 0.0)
    name: str = ""

    def corners_m(self) -> np.ndarray:
        """(4, 3) corners in the plane frame, metres, in order around the rectangle."""
        a0, a1, b0, b1 = self.bounds_m
        return np.array([self.origin_m + a * self.axis_a + b * self.axis_b
                         for a, b in ((a0, b0), (a1, b0), (a1, b1), (a0, b1))])


@dataclasses.dataclass(frozen=True, eq=False)
class Box:
    """A box standing on the plane: footprint centre ``(x, y)`` m in the plane frame, half
    sizes along its axes ``u``, ``v`` (m), ``yaw_rad`` of ``u`` from ``x_P``, ``height_m``
    toward the camera (its top is at ``z_P = -height_m``)."""

    centre_m: tuple[float, float]
    half_size_m: tuple[float, float]
    yaw_rad: float
    height_m: float

    @property
    def radius_m(self) -> float:
        """Radius of the footprint's circumscribed circle, m."""
        return math.hypot(*self.half_size_m)


@dataclasses.dataclass(frozen=True, eq=False)
class Card:
    """A textured rectangle floating in front of the plane: centre ``(x, y, z)`` m in the plane
    frame (``z < 0``: toward the camera; ``height_m = -z`` its distance from the plane), half
    sizes along its texture axes (m), ``yaw_rad`` of its first axis about the plane normal,
    and its normal tilted by ``tilt_rad`` from the plane's about an in-plane axis at
    ``tilt_axis_rad`` from ``x_P``."""

    centre_m: tuple[float, float, float]
    half_size_m: tuple[float, float]
    yaw_rad: float
    tilt_rad: float
    tilt_axis_rad: float

    @property
    def height_m(self) -> float:
        return -self.centre_m[2]

    @property
    def radius_m(self) -> float:
        """Half its diagonal, m."""
        return math.hypot(*self.half_size_m)

    def rectangle(self, texture: int, offset_m: tuple[float, float]) -> Rectangle:
        """The card as a :class:`Rectangle` seen from the camera's side (normal toward -z_P)."""
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        axis = np.array([math.cos(self.tilt_axis_rad), math.sin(self.tilt_axis_rad), 0.0])
        R = _rotation(axis, self.tilt_rad)
        a, b, n = R @ np.array([cy, sy, 0.0]), R @ np.array([-sy, cy, 0.0]), R @ _UP
        hu, hv = self.half_size_m
        origin = np.asarray(self.centre_m, np.float64) - hu * a - hv * b
        return Rectangle(origin, a, b, n, (0.0, 2 * hu, 0.0, 2 * hv), texture,
                         tuple(float(v) for v in offset_m), "card")


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` rad about the unit ``axis`` (Rodrigues)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


@dataclasses.dataclass(frozen=True, eq=False)
class SurfaceScene:
    """Rectangles (surface id = index; 0 is the background plane), the textures they use and
    the boxes the faces came from, then the cards (both empty for a plane scene): the
    rectangles are the background, five per box, one per card, then any others (a scene built
    by hand)."""

    rectangles: tuple[Rectangle, ...]
    textures: tuple[sim_scene.PlaneTexture, ...]
    boxes: tuple[Box, ...] = ()
    kind: str = "plane"
    cards: tuple[Card, ...] = ()

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The arrays the render kernels take (:mod:`pcaflow.datasets.sim.render`):
        ``frame`` (K, 4, 3) rows ``o, e_a, e_b, n``; ``bounds`` (K, 4); ``texture_index`` (K,);
        ``texture_offset`` (K, 2) m; ``textures`` float32, the textures' rows one after the
        other (no padding: a 4096 x 4096 texture beside 200 x 200 ones costs its own 67 MB,
        not three times that); ``texture_shape`` (T, 3) rows, cols and the index of the
        texture's first texel in ``textures``; ``inv_texel`` (T,) 1/m; groups of
        rectangles a ray can skip together: ``group_range`` (G, 2) rectangle index ranges
        ``[start, stop)``, ``group_sphere`` (G, 4) bounding-sphere centre (m) and radius (m,
        inf for the background)."""
        rects = self.rectangles
        sizes = [t.log_intensity.size for t in self.textures]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        flat = np.concatenate([np.ravel(t.log_intensity).astype(np.float32)
                               for t in self.textures])
        shape = np.array([(*t.log_intensity.shape, s) for t, s in zip(self.textures, starts)],
                         np.int64)
        return dict(
            frame=np.array([[r.origin_m, r.axis_a, r.axis_b, r.normal] for r in rects], np.float64),
            bounds=np.array([r.bounds_m for r in rects], np.float64),
            texture_index=np.array([r.texture for r in rects], np.int64),
            texture_offset=np.array([r.texture_offset_m for r in rects], np.float64),
            textures=flat,
            texture_shape=shape,
            inv_texel=np.array([1.0 / float(t.texel_m) for t in self.textures], np.float64),
            **self._groups())

    def _groups(self) -> dict[str, np.ndarray]:
        """The background alone, then each box's five faces inside its bounding sphere, then
        each card inside its own."""
        ranges, spheres = [(0, 1)], [(0.0, 0.0, 0.0, math.inf)]
        n_faces = len(BOX_FACES)
        for k, b in enumerate(self.boxes):
            ranges.append((1 + n_faces * k, 1 + n_faces * (k + 1)))
            spheres.append((b.centre_m[0], b.centre_m[1], -b.height_m / 2.0,
                            1.001 * math.hypot(b.radius_m, b.height_m / 2.0)))
        start = ranges[-1][1]
        for k, card in enumerate(self.cards):
            ranges.append((start + k, start + k + 1))
            spheres.append((*card.centre_m, 1.001 * card.radius_m))
        if ranges[-1][1] > len(self.rectangles):
            raise ValueError("fewer rectangles than the background, box faces and cards")
        if ranges[-1][1] < len(self.rectangles):   # any further rectangles: always tested
            ranges.append((ranges[-1][1], len(self.rectangles)))
            spheres.append((0.0, 0.0, 0.0, math.inf))
        return dict(group_range=np.array(ranges, np.int64),
                    group_sphere=np.array(spheres, np.float64))

    def max_height_m(self) -> float:
        """Height above the plane of the highest box top or card corner (0 without them), m."""
        first = 1 + len(BOX_FACES) * len(self.boxes)
        corners = [-float(np.min(r.corners_m()[:, 2])) for r in self.rectangles[first:]]
        return max([b.height_m for b in self.boxes] + corners, default=0.0)

    def info(self) -> dict[str, Any]:
        """The scene description written as the ``[scene]`` table of ``simulation.toml``:
        one entry per surface id in each ``surface_*`` list (corners in the plane frame, m;
        the background's ``[]``), one per box in each ``box_*`` list, one per texture in each
        ``texture_*`` list."""
        rects = self.rectangles
        finite = [all(math.isfinite(v) for v in r.bounds_m) for r in rects]
        return {
            "kind": self.kind,
            "surface_count": len(rects),
            "surface_name": [r.name for r in rects],
            "surface_texture": [r.texture for r in rects],
            "surface_texture_offset_m": [list(map(float, r.texture_offset_m)) for r in rects],
            "surface_normal": [r.normal.tolist() for r in rects],
            "surface_corners_m": [r.corners_m().tolist() if f else [] for r, f in zip(rects, finite)],
            "texture_name": [t.name for t in self.textures],
            "texture_texel_m": [float(t.texel_m) for t in self.textures],
            "texture_period_m": [list(t.period_m) for t in self.textures],
            "box_centre_m": [list(b.centre_m) for b in self.boxes],
            "box_half_size_m": [list(b.half_size_m) for b in self.boxes],
            "box_yaw_rad": [b.yaw_rad for b in self.boxes],
            "box_height_m": [b.height_m for b in self.boxes],
            "card_centre_m": [list(c.centre_m) for c in self.cards],
            "card_half_size_m": [list(c.half_size_m) for c in self.cards],
            "card_yaw_rad": [c.yaw_rad for c in self.cards],
            "card_tilt_rad": [c.tilt_rad for c in self.cards],
            "card_tilt_axis_rad": [c.tilt_axis_rad for c in self.cards],
        }


def plane_scene(texture: sim_scene.PlaneTexture) -> SurfaceScene:
    """The infinite plane ``z_P = 0``, texture axes ``x_P``, ``y_P``, seen from ``z_P < 0``."""
    inf = math.inf
    plane = Rectangle(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                      _UP.copy(), (-inf, inf, -inf, inf), 0, (0.0, 0.0), "background")
    return SurfaceScene((plane,), (texture,))


def box_faces(box: Box, top_texture: int, side_texture: int,
              offsets_m: np.ndarray) -> list[Rectangle]:
    """The five visible faces of ``box`` (:data:`BOX_FACES` order); ``offsets_m`` (5, 2)."""
    cu, su = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    u = np.array([cu, su, 0.0])
    v = np.array([-su, cu, 0.0])
    hu, hv = box.half_size_m
    h = box.height_m
    centre = np.array([box.centre_m[0], box.centre_m[1], 0.0])
    top = Rectangle(centre - hu * u - hv * v + h * _UP, u, v, _UP.copy(),
                    (0.0, 2 * hu, 0.0, 2 * hv), top_texture, tuple(offsets_m[0]), "top")
    sides = []
    # side faces: e_a along the footprint edge, e_b up from the plane (b = height above it)
    for k, (name, normal, edge, half, across) in enumerate((
            ("+u", u, v, hv, hu), ("-u", -u, v, hv, hu), ("+v", v, u, hu, hv), ("-v", -v, u, hu, hv))):
        origin = centre + across * normal - half * edge
        sides.append(Rectangle(origin, edge, _UP.copy(), normal.copy(), (0.0, 2 * half, 0.0, h),
                               side_texture, tuple(offsets_m[k + 1]), name))
    return [top] + sides


def boxes_scene(rng: np.random.Generator, texture_rng: np.random.Generator,
                plane_depth_m: float = 2.0, count: int = 5,
                height_fraction: float = 0.35) -> SurfaceScene:
    """The ``boxes`` scene: the checkerboard plane and ``count`` boxes on it.

    Footprints 0.24-0.6 m per side (times ``sqrt(5 / count)`` for more than 5), yaw uniform, heights uniform in ``[0.5, 1] x
    height_fraction x plane_depth_m`` (all lengths for a plane at 2 m, scaled by
    ``plane_depth_m / 2`` like the motion presets, so the image does not depend on it);
    centres uniform in a 1.8 x 1.3 m region about the nominal view centre, footprints apart by
    at least 5 cm. ``rng`` draws the layout and face offsets, ``texture_rng`` the shapes texture.
    """
    if not 0 <= count <= MAX_BOXES:
        raise ConfigError(f"box count {count}: expected 0..{MAX_BOXES}")
    scale = plane_depth_m / 2.0
    shrink = min(1.0, math.sqrt(5.0 / max(count, 1)))  # more than 5 boxes: smaller ones
    textures = (sim_scene.checkerboard_texture(), sim_scene.shapes_texture(texture_rng),
                sim_scene.checkerboard_texture(square_m=0.1, edge_m=0.01))
    boxes: list[Box] = []
    for _ in range(1000 * max(count, 1)):
        if len(boxes) == count:
            break
        half = tuple(float(v) for v in rng.uniform(0.12, 0.3, 2) * (scale * shrink))
        centre = tuple(float(v) for v in rng.uniform((-0.9, -0.65), (0.9, 0.65)) * scale)
        box = Box(centre, half, float(rng.uniform(0.0, math.pi / 2)),
                  float(rng.uniform(0.5, 1.0) * height_fraction * plane_depth_m))
        if all(math.dist(box.centre_m, b.centre_m) > box.radius_m + b.radius_m + 0.05 * scale
               for b in boxes):
            boxes.append(box)
    if len(boxes) < count:
        raise ConfigError(f"cannot place {count} boxes without overlap; use fewer")
    rects = [plane_scene(textures[0]).rectangles[0]]
    for box in boxes:
        offsets = rng.uniform(0.0, 1.0, (len(BOX_FACES), 2)) * np.array(
            [textures[1].period_m, *[textures[2].period_m] * 4])
        rects += box_faces(box, 1, 2, offsets)
    return SurfaceScene(tuple(rects), textures, tuple(boxes), "boxes")


def cards_scene(rng: np.random.Generator, texture_rng: np.random.Generator,
                plane_depth_m: float = 2.0, count: int = 4) -> SurfaceScene:
    """The ``cards`` scene: the checkerboard plane and ``count`` cards in front of it.

    Card ``k`` lies in its own depth layer: heights above the plane equally spaced from 0.45
    to 0.1 x ``plane_depth_m`` (0.9 to 0.2 m at 2 m; card 0 the nearest to the camera), so
    no two cards intersect. Sides 0.3-0.8 m (times ``sqrt(4 / count)`` above 4), centres
    uniform in a 1.6 x 1.2 m region about the nominal view centre (cards overlap in the
    image: they occlude each other), yaw uniform, the normal tilted uniformly by up to
    :data:`MAX_CARD_TILT_DEG` about a uniform in-plane axis, but no more than keeps its
    corners within 0.4 of the spacing of the layers (all lengths for a plane at 2 m, scaled
    by ``plane_depth_m / 2``). ``rng`` draws the layout and texture offsets, ``texture_rng``
    the natural texture.
    """
    if not 0 <= count <= MAX_CARDS:
        raise ConfigError(f"card count {count}: expected 0..{MAX_CARDS}")
    scale = plane_depth_m / 2.0
    shrink = min(1.0, math.sqrt(4.0 / max(count, 1)))
    textures = (sim_scene.checkerboard_texture(), sim_scene.natural_texture(texture_rng))
    heights = np.linspace(0.45, 0.1, count) * plane_depth_m if count > 1 else \
        np.full(count, 0.3 * plane_depth_m)
    spacing = (0.35 / max(count - 1, 1)) * plane_depth_m
    cards = []
    for h in heights:
        half = tuple(float(v) for v in rng.uniform(0.15, 0.4, 2) * (scale * shrink))
        centre = rng.uniform((-0.8, -0.6), (0.8, 0.6)) * scale
        # the tilt raises a corner by at most radius x sin(tilt)
        limit = math.asin(min(1.0, 0.4 * spacing / math.hypot(*half)))
        tilt = float(rng.uniform(0.0, min(math.radians(MAX_CARD_TILT_DEG), limit)))
        cards.append(Card((float(centre[0]), float(centre[1]), -float(h)), half,
                          float(rng.uniform(0.0, math.pi)), tilt,
                          float(rng.uniform(0.0, 2 * math.pi))))
    rects = [plane_scene(textures[0]).rectangles[0]]
    for card in cards:
        rects.append(card.rectangle(1, tuple(rng.uniform(0.0, 1.0, 2) * textures[1].period_m)))
    return SurfaceScene(tuple(rects), textures, (), "cards", tuple(cards))


def check_clearance(scene: SurfaceScene, motion) -> None:
    """ConfigError unless the camera of ``motion`` stays at least
    :data:`MIN_CLEARANCE_FRACTION` x its plane depth in front of every box top and card, and
    on the seen side of every card (cards are one-sided).

    The camera's position is bounded by the motion's sinusoid amplitudes, whatever the
    phases: its height above the plane by ``plane_depth_m - sum |pos_amp_z|``, and it stays
    inside the box of half sizes ``sum |pos_amp|`` about its nominal centre, whose corners
    (the side test is linear in the position) must all be on every card's seen side.
    """
    if not scene.boxes and not scene.cards:
        return
    depth = float(motion.plane_depth_m)
    closest = depth - float(np.sum(np.abs(motion.pos_amp[2])))
    top = scene.max_height_m()
    need = MIN_CLEARANCE_FRACTION * depth
    what = "box" if scene.boxes else "card"
    if closest - top < need:
        raise ConfigError(
            f"the highest {what} ({top:.3f} m) comes within {closest - top:.3f} m of the camera, "
            f"which gets as close as {closest:.3f} m to the plane on this motion; the camera "
            f"must stay at least {need:.3f} m ({MIN_CLEARANCE_FRACTION} x plane_depth_m) in "
            f"front of every face: lower " + ("box_height_fraction" if scene.boxes else "the motion"))
    amp = np.sum(np.abs(motion.pos_amp), axis=1)
    corners = np.array([[sx * amp[0], sy * amp[1], -depth + sz * amp[2]]
                        for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    first = 1 + len(BOX_FACES) * len(scene.boxes)
    for k, rect in enumerate(scene.rectangles[first:]):
        side = (corners - rect.origin_m) @ rect.normal      # > 0: the seen side
        if np.min(side) <= 0.0:
            raise ConfigError(f"card {k} (tilt {math.degrees(scene.cards[k].tilt_rad):.1f} deg) "
                              f"would be seen from behind on this motion")
