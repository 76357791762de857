"""Walls: infinite planes, bounded rectangles and triangle meshes (trimesh), optionally with a
tangential surface velocity (a conveyor belt).

Every wall gives at most ONE contact per particle (depth, normal, point), so the contact
stiffness does not depend on how many vertices of a polyhedron touch it.  A triangle mesh is
split on load into planar patches (trimesh facets: connected coplanar triangles); each patch
is one wall, and within a patch the deepest triangle contact is used.  A wall's ``velocity``
is a surface velocity: it only enters the relative velocity at the contact (belt surfaces);
the wall itself stays where it is unless it has a ``translation``.

A wall made with ``translation=(vx, vy, vz)`` **moves** as a rigid body with that constant
velocity [m/s] from its given position at t = 0 (a piston, a lifting plate, a moving baffle):
the step places it at ``point + translation t`` (:func:`walls_at`) and its contacts see the
translation in the relative velocity (on top of a belt's surface ``velocity``).

A wall made with ``opens_at=T`` is a **gate** (a flap, a silo gate): from the time T [s] on it
is gone (no contact; its contact springs end, every other contact keeps its history).  A
scene without gates traces no gate test (``WallTable.gated`` is static).
"""
from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Wall", "plane", "rectangle", "mesh_walls", "box_walls", "WallTable", "build_wall_table", "open_edges",
           "walls_at"]


@dataclasses.dataclass(frozen=True, eq=False)
class Wall:
    """One wall (host side).

    ``kind`` "plane": ``point`` and outward ``normal`` (into the free space), optional
    bounds ``u_axis``/``v_axis`` with ``half_extents`` (inf = unbounded).
    ``kind`` "mesh": ``triangles`` (T, 3, 3) of one planar patch or a single triangle.
    """

    kind: str
    material: int
    name: str = "wall"
    point: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    normal: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    u_axis: np.ndarray = dataclasses.field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    v_axis: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    half_extents: tuple = (np.inf, np.inf)
    triangles: np.ndarray | None = None
    velocity: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    opens_at: float = np.inf     # [s] a gate: gone from this time on (inf: always there)
    translation: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))   # [m/s] rigid motion


def _translation(value):
    try:
        t = np.asarray(value, np.float64).reshape(3)
    except (TypeError, ValueError):
        raise ValueError(f"translation must be a velocity 3-vector [m/s], got {value!r}") from None
    if not np.all(np.isfinite(t)):
        raise ValueError(f"translation must be finite, got {value!r}")
    return t


def _opens_at(value):
    if value is None:
        return np.inf
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not np.isfinite(value) or value < 0:
        raise ValueError(f"opens_at must be a time >= 0 [s] (or None: never opens), got {value!r}")
    return float(value)


def _unit(v, name):
    v = np.asarray(v, np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {v}")
    return v / np.linalg.norm(v)


def _tangential(velocity, normal, name):
    vel = np.asarray(velocity, np.float64).reshape(3)
    if not np.all(np.isfinite(vel)):
        raise ValueError(f"{name} must be finite")
    if abs(vel @ normal) > 1e-9 * max(1.0, np.linalg.norm(vel)):
        raise ValueError(f"{name} must be tangential to the wall (a surface velocity), got {vel}")
    return vel


def plane(point, normal, *, material: int = 0, velocity=(0, 0, 0), name: str = "plane",
          opens_at: float | None = None, translation=(0, 0, 0)) -> Wall:
    """An infinite plane through ``point`` [m] (at t = 0) with unit ``normal`` pointing into
    the free side (``opens_at``: a gate, gone from that time [s] on; ``translation``: it
    moves with this velocity [m/s])."""
    n = _unit(normal, "normal")
    p = np.asarray(point, np.float64).reshape(3)
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    return Wall("plane", int(material), name, p, n, u, np.cross(n, u), (np.inf, np.inf), None,
                _tangential(velocity, n, "velocity"), _opens_at(opens_at),
                _translation(translation))


def rectangle(center, normal, u_axis, half_extents, *, material: int = 0, velocity=(0, 0, 0),
              name: str = "rectangle", opens_at: float | None = None, translation=(0, 0, 0)) -> Wall:
    """A bounded one-sided rectangle: contacts whose point projects outside, and particles
    whose centroid is behind it, are ignored (a belt seen from below does not push).
    ``opens_at``: a gate, gone from that time [s] on; ``translation``: it moves with this
    velocity [m/s] (``center`` is its place at t = 0)."""
    n = _unit(normal, "normal")
    u = np.asarray(u_axis, np.float64) - (np.asarray(u_axis, np.float64) @ n) * n
    u = _unit(u, "u_axis (must not be parallel to normal)")
    he = tuple(float(h) for h in half_extents)
    if len(he) != 2 or min(he) <= 0:
        raise ValueError(f"half_extents must be two positive lengths, got {half_extents}")
    return Wall("plane", int(material), name, np.asarray(center, np.float64).reshape(3), n, u, np.cross(n, u),
                he, None, _tangential(velocity, n, "velocity"), _opens_at(opens_at),
                _translation(translation))


def box_walls(lower, upper, *, material: int = 0, floor_only: bool = False, top: bool = False) -> list[Wall]:
    """Planes bounding the box [lower, upper] from the inside (floor, 4 sides, optional top)."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    walls = [plane(lo, [0, 0, 1], material=material, name="floor")]
    if not floor_only:
        walls += [plane(lo, [1, 0, 0], material=material, name="x-"), plane(hi, [-1, 0, 0], material=material, name="x+"),
                  plane(lo, [0, 1, 0], material=material, name="y-"), plane(hi, [0, -1, 0], material=material, name="y+")]
    if top:
        walls.append(plane(hi, [0, 0, -1], material=material, name="top"))
    return walls


def mesh_walls(source, *, material: int = 0, velocity=(0, 0, 0), name: str | None = None,
               flip: bool = False, opens_at: float | None = None, translation=(0, 0, 0)) -> list[Wall]:
    """Walls from a triangle mesh (STL/OBJ/... via trimesh, or a trimesh object).

    The mesh is split into planar patches (one wall each).  Triangle normals (their winding)
    give the side particles are on; ``flip`` reverses them (e.g. for the inside of a closed
    box mesh).  ``opens_at``: the whole mesh is a gate, gone from that time [s] on;
    ``translation``: the whole mesh moves with this velocity [m/s] from where it is at t = 0.
    """
    import trimesh

    opens_at, translation = _opens_at(opens_at), _translation(translation)
    if isinstance(source, (str, os.PathLike)):
        what = f"wall mesh file {os.fspath(source)!r}"
        if not os.path.isfile(source):
            raise ValueError(f"{what} does not exist" if not os.path.exists(source) else f"{what} is not a file")
        try:
            mesh = trimesh.load(source, force="mesh")
        except Exception as err:
            raise ValueError(f"{what} could not be read: {err}") from None
        name = name or os.path.splitext(os.path.basename(source))[0]
    else:
        mesh, name = source, name or "mesh"
        what = f"wall mesh {name!r}"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{what} must be a non-empty triangle mesh")
    tris = np.asarray(mesh.triangles, np.float64)
    if not np.all(np.isfinite(tris)):
        raise ValueError(f"{what} has non-finite vertex coordinates")
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    scale = float(np.ptp(tris.reshape(-1, 3), axis=0).max())
    tiny = 1e-12 * scale**2
    if not area.sum() > tiny:
        raise ValueError(f"{what} has zero area: no wall a particle could touch")
    degenerate = int(np.sum(area <= tiny))
    if degenerate:
        warnings.warn(f"{what}: {degenerate} of {len(area)} triangles are degenerate (zero area) "
                      "and are left out", stacklevel=2)
    if flip:
        tris = tris[:, ::-1]
    groups = [list(f) for f in mesh.facets]
    seen = set(i for g in groups for i in g)
    groups += [[i] for i in range(len(tris)) if i not in seen]
    walls = []
    for k, g in enumerate(groups):
        g = [i for i in g if area[i] > tiny]   # degenerate slivers (warned above): no contact
        if not g:
            continue
        t = tris[g]
        n = np.cross(t[0, 1] - t[0, 0], t[0, 2] - t[0, 0])
        n = n / np.linalg.norm(n)
        walls.append(Wall("mesh", int(material), f"{name}_{k}", t[0, 0], n, triangles=t,
                          velocity=_tangential(velocity, n, "velocity") if len(g) > 0 else np.zeros(3),
                          opens_at=opens_at, translation=translation))
    return walls


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WallTable:
    """Device arrays of the scene's walls (W walls; planes first, then mesh patches).

    planes: point (P, 3), normal (P, 3), u (P, 3), v (P, 3), half (P, 2), velocity (P, 3),
    material (P,), open (P, 4) bool: whether the +u, −u, +v, −v edge of a bounded rectangle
    is a free rim that gives edge and corner contacts (False where coplanar rectangles
    continue the face past it: a seam of a tiled floor, handled by the neighbour).  mesh: triangles (T, 3, 3), owner (T,) patch index in [0, Q), normal (Q, 3),
    velocity (Q, 3), material (Q,).  Wall index w < P is a plane, else patch w - P.
    ``plane_opens_at`` (P,), ``patch_opens_at`` (Q,): the time [s] each gate opens (inf:
    not a gate); read only where ``gated``.  ``plane_translation`` (P, 3),
    ``patch_translation`` (Q, 3): each wall's rigid velocity [m/s]; the positions above are
    those at t = 0 (:func:`walls_at` gives the table at time t); read only where ``moving``.
    """

    plane_point: jax.Array
    plane_normal: jax.Array
    plane_u: jax.Array
    plane_v: jax.Array
    plane_half: jax.Array
    plane_velocity: jax.Array
    plane_material: jax.Array
    plane_open: jax.Array
    tri: jax.Array
    tri_owner: jax.Array
    patch_normal: jax.Array
    patch_velocity: jax.Array
    patch_material: jax.Array
    plane_opens_at: jax.Array
    patch_opens_at: jax.Array
    plane_translation: jax.Array
    patch_translation: jax.Array
    #: static: whether any plane is a bounded rectangle (else the plane stage skips the
    #: bounds, edges and seams at trace time)
    bounded: bool = dataclasses.field(default=True, metadata=dict(static=True))
    #: static: whether any wall is a gate (else no gate test is traced)
    gated: bool = dataclasses.field(default=False, metadata=dict(static=True))
    #: static: whether any wall moves (else the walls stay where they are, nothing traced)
    moving: bool = dataclasses.field(default=False, metadata=dict(static=True))

    @property
    def n_planes(self) -> int:
        return self.plane_point.shape[0]

    @property
    def n_patches(self) -> int:
        return self.patch_normal.shape[0]


def open_edges(planes: Sequence[Wall], samples: int = 9) -> np.ndarray:
    """(P, 4) bool: which edges (+u, −u, +v, −v) of each bounded rectangle are free rims.

    An edge is a seam (not open) when coplanar rectangles with the same normal cover the
    strip just past it along its whole length (``samples`` points, ends included, a
    relative 1e-6 of the extent outside the edge): there the neighbour gives the contact,
    so a sphere over a seam of a tiled floor is not pushed twice.  An edge only partly
    covered counts as open."""
    out = np.ones((len(planes), 4), bool)
    half = [np.asarray(w.half_extents, np.float64) for w in planes]
    for k, w in enumerate(planes):
        if not np.all(np.isfinite(half[k])):
            continue
        scale = float(np.max(half[k]))
        eps = 1e-6 * scale
        others = [m for m, o in enumerate(planes) if m != k and np.dot(o.normal, w.normal) > 1 - 1e-9
                  and abs(np.dot(o.point - w.point, w.normal)) <= 1e-9 * max(scale, 1e-300)]
        if not others:
            continue
        t = np.linspace(-1.0, 1.0, samples)
        hu, hv = half[k]
        for e, (a, b) in enumerate([(hu + eps + 0 * t, hv * t), (-hu - eps + 0 * t, hv * t),
                                    (hu * t, hv + eps + 0 * t), (hu * t, -hv - eps + 0 * t)]):
            pts = w.point + a[:, None] * w.u_axis + b[:, None] * w.v_axis
            covered = np.zeros(samples, bool)
            for m in others:
                o, ho = planes[m], half[m]
                rel = pts - o.point
                tol = 2 * eps
                covered |= (np.abs(rel @ o.u_axis) <= ho[0] + tol) & (np.abs(rel @ o.v_axis) <= ho[1] + tol)
            out[k, e] = not covered.all()
    return out


def build_wall_table(walls: Sequence[Wall], *, dtype="float32") -> WallTable:
    f = jnp.dtype(dtype)
    planes = [w for w in walls if w.kind == "plane"]
    patches = [w for w in walls if w.kind == "mesh"]

    def arr(rows, shape, dt=f):
        return jnp.asarray(np.array(rows, np.float64).reshape(shape), dt)

    tris = [w.triangles for w in patches]
    owner = [np.full(len(t), k) for k, t in enumerate(tris)]
    return WallTable(
        plane_point=arr([w.point for w in planes], (-1, 3)),
        plane_normal=arr([w.normal for w in planes], (-1, 3)),
        plane_u=arr([w.u_axis for w in planes], (-1, 3)),
        plane_v=arr([w.v_axis for w in planes], (-1, 3)),
        plane_half=jnp.asarray(np.array([w.half_extents for w in planes], np.float64).reshape(-1, 2), f),
        plane_velocity=arr([w.velocity for w in planes], (-1, 3)),
        plane_material=jnp.asarray(np.array([w.material for w in planes], np.int32).reshape(-1), jnp.int32),
        plane_open=jnp.asarray(open_edges(planes).reshape(-1, 4)),
        bounded=any(np.any(np.isfinite(w.half_extents)) for w in planes),
        tri=jnp.asarray(np.concatenate(tris, 0) if tris else np.zeros((0, 3, 3)), f),
        tri_owner=jnp.asarray(np.concatenate(owner) if owner else np.zeros(0), jnp.int32),
        patch_normal=arr([w.normal for w in patches], (-1, 3)),
        patch_velocity=arr([w.velocity for w in patches], (-1, 3)),
        patch_material=jnp.asarray(np.array([w.material for w in patches], np.int32).reshape(-1), jnp.int32),
        plane_opens_at=arr([w.opens_at for w in planes], (-1,)),
        patch_opens_at=arr([w.opens_at for w in patches], (-1,)),
        gated=any(np.isfinite(w.opens_at) for w in walls),
        plane_translation=arr([w.translation for w in planes], (-1, 3)),
        patch_translation=arr([w.translation for w in patches], (-1, 3)),
        moving=any(np.any(w.translation != 0) for w in walls),
    )


def walls_at(walls: WallTable, time) -> WallTable:
    """The table at time ``time`` [s]: moving walls placed at ``point + translation t``
    (triangles likewise) and their contact velocity the surface velocity plus the
    translation; a table without moving walls is returned as it is."""
    if not walls.moving:
        return walls
    t = jnp.asarray(time, walls.plane_point.dtype)
    shift = walls.patch_translation[walls.tri_owner] * t
    return dataclasses.replace(
        walls, plane_point=walls.plane_point + walls.plane_translation * t,
        plane_velocity=walls.plane_velocity + walls.plane_translation,
        tri=walls.tri + shift[:, None, :], patch_velocity=walls.patch_velocity + walls.patch_translation)
