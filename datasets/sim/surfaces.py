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
class SurfaceScene:
    """Rectangles (surface id = index; 0 is the background plane), the textures they use and
    the boxes the faces came from (empty for a plane scene)."""

    rectangles: tuple[Rectangle, ...]
    textures: tuple[sim_scene.PlaneTexture, ...]
    boxes: tuple[Box, ...] = ()
    kind: str = "plane"

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The arrays the render kernels take (:mod:`pcaflow.datasets.sim.render`):
        ``frame`` (K, 4, 3) rows ``o, e_a, e_b, n``; ``bounds`` (K, 4); ``texture_index`` (K,);
        ``texture_offset`` (K, 2) m; ``textures`` (T, rows, cols) float32 (padded to the
        largest); ``texture_shape`` (T, 2) rows, cols; ``inv_texel`` (T,) 1/m; groups of
        rectangles a ray can skip together: ``group_range`` (G, 2) rectangle index ranges
        ``[start, stop)``, ``group_sphere`` (G, 4) bounding-sphere centre (m) and radius (m,
        inf for the background)."""
        rects = self.rectangles
        rows = max(t.log_intensity.shape[0] for t in self.textures)
        cols = max(t.log_intensity.shape[1] for t in self.textures)
        stack = np.zeros((len(self.textures), rows, cols), np.float32)
        for i, t in enumerate(self.textures):
            r, c = t.log_intensity.shape
            stack[i, :r, :c] = t.log_intensity
        return dict(
            frame=np.array([[r.origin_m, r.axis_a, r.axis_b, r.normal] for r in rects], np.float64),
            bounds=np.array([r.bounds_m for r in rects], np.float64),
            texture_index=np.array([r.texture for r in rects], np.int64),
            texture_offset=np.array([r.texture_offset_m for r in rects], np.float64),
            textures=stack,
            texture_shape=np.array([t.log_intensity.shape for t in self.textures], np.int64),
            inv_texel=np.array([1.0 / float(t.texel_m) for t in self.textures], np.float64),
            **self._groups())

    def _groups(self) -> dict[str, np.ndarray]:
        """The background alone, then each box's five faces inside its bounding sphere."""
        ranges, spheres = [(0, 1)], [(0.0, 0.0, 0.0, math.inf)]
        n_faces = len(BOX_FACES)
        for k, b in enumerate(self.boxes):
            ranges.append((1 + n_faces * k, 1 + n_faces * (k + 1)))
            spheres.append((b.centre_m[0], b.centre_m[1], -b.height_m / 2.0,
                            1.001 * math.hypot(b.radius_m, b.height_m / 2.0)))
        if ranges[-1][1] != len(self.rectangles):
            raise ValueError("rectangles are not the background followed by box faces")
        return dict(group_range=np.array(ranges, np.int64),
                    group_sphere=np.array(spheres, np.float64))

    def max_height_m(self) -> float:
        """Height of the tallest box above the plane (0 without boxes), m."""
        return max((b.height_m for b in self.boxes), default=0.0)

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


def check_clearance(scene: SurfaceScene, motion) -> None:
    """ConfigError unless the camera of ``motion`` stays at least
    :data:`MIN_CLEARANCE_FRACTION` x its plane depth in front of every box top.

    The camera's height above the plane is bounded by the motion's sinusoid amplitudes
    (``plane_depth_m - sum |pos_amp_z|``), whatever the phases.
    """
    if not scene.boxes:
        return
    depth = float(motion.plane_depth_m)
    closest = depth - float(np.sum(np.abs(motion.pos_amp[2])))
    top = scene.max_height_m()
    need = MIN_CLEARANCE_FRACTION * depth
    if closest - top < need:
        raise ConfigError(
            f"the tallest box ({top:.3f} m) comes within {closest - top:.3f} m of the camera, "
            f"which gets as close as {closest:.3f} m to the plane on this motion; the camera "
            f"must stay at least {need:.3f} m ({MIN_CLEARANCE_FRACTION} x plane_depth_m) in "
            f"front of every face: lower box_height_fraction")
