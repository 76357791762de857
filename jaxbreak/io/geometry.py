"""A scene's geometry as plain numpy data (host side): what a result file stores and what the
VTK writer draws, so that a result file alone is enough to draw its particles and walls.

:func:`scene_geometry` takes it from a :class:`~jaxbreak.world.scene.Scene`; the result
file keeps it under ``/geometry`` (``docs/results_format.md``).  Surfaces for pictures:
:func:`wall_surfaces` (unbounded planes clipped to a box), :func:`pose_vertices` (a shape's
body-frame vertices moved to a particle's pose).
"""
from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["ShapeGeometry", "WallGeometry", "SceneGeometry", "scene_geometry", "rotation_matrices",
           "pose_vertices", "placed_walls", "wall_surfaces"]


@dataclasses.dataclass(frozen=True, eq=False)
class ShapeGeometry:
    """One particle shape in its body frame: spheres have no vertices (radius only)."""

    name: str
    is_sphere: bool
    radius: float                  # [m] sphere radius / circumscribed radius
    volume: float                  # [m^3]
    vertices: np.ndarray           # (V, 3) [m], body frame ((0, 3) for spheres)
    faces: np.ndarray              # (T, 3) indices into vertices, outward winding
    size_class: str | None = None
    breakable: bool = False


@dataclasses.dataclass(frozen=True, eq=False)
class WallGeometry:
    """One wall: ``kind`` "plane" (point, normal, u/v axes, half extents; inf: unbounded)
    or "mesh" (triangles (T, 3, 3) of one planar patch)."""

    name: str
    kind: str
    material: int
    point: np.ndarray
    normal: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    half_extents: np.ndarray       # (2,) [m], inf = unbounded
    velocity: np.ndarray           # (3,) surface velocity [m/s]
    triangles: np.ndarray          # (T, 3, 3) [m] ((0, 3, 3) for planes)
    translation: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))   # (3,) rigid motion [m/s]
    opens_at: float = np.inf       # [s] a gate: gone from this time on (inf: always there)

    def at(self, time: float) -> "WallGeometry | None":
        """This wall at ``time`` [s]: moved by ``translation`` t, None once a gate has opened
        (the step's :func:`jaxbreak.world.walls.walls_at` and gate test)."""
        if float(time) >= self.opens_at:
            return None
        shift = np.asarray(self.translation, np.float64) * float(time)
        if not np.any(shift):
            return self
        return dataclasses.replace(self, point=self.point + shift, triangles=self.triangles + shift)


@dataclasses.dataclass(frozen=True, eq=False)
class SceneGeometry:
    shapes: tuple                  # ShapeGeometry per shape id
    walls: tuple = ()              # WallGeometry per wall index
    class_names: tuple = ()        # size-class labels (index = size-class id)
    domain: np.ndarray | None = None   # (2, 3) lower, upper corner [m], or None

    @property
    def walls_change(self) -> bool:
        """Whether a wall moves or a gate opens during a run (then pictures and ParaView
        files draw the walls of each frame at its time)."""
        return any(np.any(w.translation != 0) or np.isfinite(w.opens_at) for w in self.walls)

    def size_class_ids(self) -> np.ndarray:
        """(S,) int: size-class index of each shape (-1: no class)."""
        names = list(self.class_names)
        return np.array([names.index(s.size_class) if s.size_class in names else -1 for s in self.shapes], int)


def scene_geometry(scene) -> SceneGeometry:
    """The geometry of a :class:`~jaxbreak.world.scene.Scene` (shapes, walls, classes, domain)."""
    shapes = tuple(ShapeGeometry(name=s.name, is_sphere=bool(s.is_sphere), radius=float(s.radius),
                                 volume=float(s.volume), vertices=np.asarray(s.vertices, np.float64).reshape(-1, 3),
                                 faces=np.asarray(s.faces, np.int64).reshape(-1, 3), size_class=s.size_class,
                                 breakable=bool(s.breakable))
                   for s in scene.all_shapes)
    walls = tuple(WallGeometry(name=w.name, kind=w.kind, material=int(w.material),
                               point=np.asarray(w.point, np.float64), normal=np.asarray(w.normal, np.float64),
                               u_axis=np.asarray(w.u_axis, np.float64), v_axis=np.asarray(w.v_axis, np.float64),
                               half_extents=np.asarray(w.half_extents, np.float64),
                               velocity=np.asarray(w.velocity, np.float64),
                               triangles=(np.zeros((0, 3, 3)) if w.triangles is None
                                          else np.asarray(w.triangles, np.float64)),
                               translation=np.asarray(w.translation, np.float64), opens_at=float(w.opens_at))
                  for w in scene.walls)
    domain = None if scene.domain is None else np.asarray(scene.domain, np.float64).reshape(2, 3)
    return SceneGeometry(shapes=shapes, walls=walls, class_names=tuple(scene.class_names), domain=domain)


def rotation_matrices(q) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z), body -> world, as (..., 3, 3) matrices (numpy)."""
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def pose_vertices(vertices, position, orientation) -> np.ndarray:
    """Body-frame ``vertices`` (V, 3) at the pose (position (3,), quaternion (4,)): (V, 3) [m]."""
    rot = rotation_matrices(orientation)
    return np.asarray(position, np.float64) + np.asarray(vertices, np.float64) @ rot.T


def _clip_plane_to_box(point, normal, lo, hi):
    """The polygon where the plane meets the box [lo, hi] (ordered corners), or None."""
    corners = np.array([[lo[0] if i & 1 == 0 else hi[0], lo[1] if i & 2 == 0 else hi[1],
                         lo[2] if i & 4 == 0 else hi[2]] for i in range(8)])
    d = (corners - point) @ normal
    pts = []
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") != 1:
                continue    # not an edge of the box
            if d[a] == 0:
                pts.append(corners[a])
            if (d[a] < 0 < d[b]) or (d[b] < 0 < d[a]):
                t = d[a] / (d[a] - d[b])
                pts.append(corners[a] + t * (corners[b] - corners[a]))
    if len(pts) < 3:
        return None
    pts = np.unique(np.round(np.array(pts), 12), axis=0)
    if len(pts) < 3:
        return None
    c = pts.mean(0)
    u = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ang = np.arctan2((pts - c) @ v, (pts - c) @ u)
    return pts[np.argsort(ang)]


def placed_walls(walls, time: float | None = None) -> list:
    """``[(wall index, WallGeometry)]`` of the walls there at ``time`` [s] (None: as given,
    t = 0 positions, every gate closed), each at its position then (:meth:`WallGeometry.at`)."""
    if time is None:
        return list(enumerate(walls))
    return [(k, p) for k, p in ((k, w.at(time)) for k, w in enumerate(walls)) if p is not None]


def wall_surfaces(walls, box, time: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangles of every wall for drawing: (points (P, 3), triangles (T, 3), wall index (T,)).

    Bounded rectangles are drawn as they are, mesh patches as their triangles; an unbounded
    plane (or an unbounded direction of one) is clipped to ``box`` ((2, 3): lower, upper
    corner [m]), a plane that misses the box is drawn as a square of the box's size about
    its point.  Faces are wound so that their normal is the wall's normal.  ``time`` [s]:
    moving walls where they are then, opened gates left out (:func:`placed_walls`)."""
    box = np.asarray(box, np.float64).reshape(2, 3)
    points, tris, owner = [], [], []

    def add_polygon(poly, k, normal):
        base = sum(len(p) for p in points)
        fan = [[base, base + i, base + i + 1] for i in range(1, len(poly) - 1)]
        a, b, c = poly[0], poly[1], poly[2]
        if np.dot(np.cross(b - a, c - a), normal) < 0:
            fan = [[f[0], f[2], f[1]] for f in fan]
        points.append(np.asarray(poly, np.float64))
        tris.extend(fan)
        owner.extend([k] * len(fan))

    size = float(np.max(box[1] - box[0]))
    for k, w in placed_walls(walls, time):
        if w.kind == "mesh":
            t = np.asarray(w.triangles, np.float64).reshape(-1, 3, 3)
            base = sum(len(p) for p in points)
            points.append(t.reshape(-1, 3))
            tris.extend((base + np.arange(3 * len(t)).reshape(-1, 3)).tolist())
            owner.extend([k] * len(t))
            continue
        hu, hv = (float(h) for h in w.half_extents)
        if np.isfinite(hu) and np.isfinite(hv):
            p, u, v = w.point, w.u_axis, w.v_axis
            add_polygon(np.array([p - hu * u - hv * v, p + hu * u - hv * v, p + hu * u + hv * v,
                                  p - hu * u + hv * v]), k, w.normal)
            continue
        poly = _clip_plane_to_box(w.point, w.normal, box[0], box[1])
        if poly is None:
            hu = hu if np.isfinite(hu) else size / 2
            hv = hv if np.isfinite(hv) else size / 2
            p, u, v = w.point, w.u_axis, w.v_axis
            poly = np.array([p - hu * u - hv * v, p + hu * u - hv * v, p + hu * u + hv * v, p - hu * u + hv * v])
        add_polygon(poly, k, w.normal)
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    return np.concatenate(points), np.asarray(tris, np.int64).reshape(-1, 3), np.asarray(owner, np.int64)
