"""Particle shapes: exact spheres and convex polyhedra (host side), frozen into a padded table.

Host side (numpy/scipy/trimesh) a :class:`ShapeTemplate` describes one shape in its
*body frame*: origin at the centroid, axes along the principal axes of inertia.  Mass
properties are stored per unit density (volume in m^3, principal moments in m^5) so that
one shape can be used with several materials: ``mass = density * volume``,
``inertia = density * inertia_per_density``.

:func:`build_shape_table` pads a list of templates into a :class:`ShapeTable` of JAX
arrays for the compiled step.  Padding repeats a real vertex (and a real face / edge), so
that support-function maxima and minima need no masks.

Every constructor rejects what is not a valid convex solid with a ``ValueError`` naming
the parameter.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.core.validation import positive_number as _positive

__all__ = [
    "ShapeTemplate",
    "ShapeTable",
    "sphere",
    "uv_sphere",
    "box",
    "convex_polyhedron",
    "from_mesh",
    "random_convex",
    "build_shape_table",
]

_REL_TOL = 1e-9


@dataclasses.dataclass(frozen=True, eq=False)
class ShapeTemplate:
    """One particle shape in its principal body frame (host side, SI units).

    Attributes:
      name: shape name; fragments are named ``<parent>_voronoi_<x>`` (paper §3.4).
      is_sphere: exact sphere (analytic contacts) or convex polyhedron.
      radius: sphere radius, or circumscribed radius about the centroid [m].
      volume: [m^3].
      inertia_per_density: principal moments of inertia per unit density, (3,) [m^5].
      vertices: (V, 3) body-frame vertices [m] (empty (0, 3) for spheres).
      faces: (T, 3) triangle indices into ``vertices`` (outward winding).
      frame_origin: (3,) centroid in the frame the shape was given in [m].
      frame_rotation: (3, 3) columns are the principal axes in the input frame, so that
        ``x_input = frame_origin + frame_rotation @ x_body`` (det = +1).
      size_class: label of the size class the shape counts in (PSD sensors), or None.
      breakable: whether the breakage model may replace this shape.
    """

    name: str
    is_sphere: bool
    radius: float
    volume: float
    inertia_per_density: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    frame_origin: np.ndarray
    frame_rotation: np.ndarray
    size_class: str | None = None
    breakable: bool = False

    def mass(self, density: float) -> float:
        """Mass [kg] for a material density [kg/m^3]."""
        return float(density) * self.volume

    def replace(self, **changes) -> "ShapeTemplate":
        return dataclasses.replace(self, **changes)

    def to_trimesh(self):
        """A trimesh of the shape in its body frame (spheres: an icosphere, for display)."""
        import trimesh

        if self.is_sphere:
            return trimesh.creation.icosphere(subdivisions=2, radius=self.radius)
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def sphere(diameter: float, *, name: str = "sphere", size_class: str | None = None,
           breakable: bool = False) -> ShapeTemplate:
    """An exact sphere of the given diameter [m]."""
    r = 0.5 * _positive(diameter, "diameter")
    volume = 4.0 / 3.0 * np.pi * r**3
    return ShapeTemplate(
        name=name, is_sphere=True, radius=r, volume=volume,
        inertia_per_density=np.full(3, 0.4 * volume * r * r),
        vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64),
        frame_origin=np.zeros(3), frame_rotation=np.eye(3),
        size_class=size_class, breakable=breakable)


def convex_polyhedron(vertices, *, name: str = "polyhedron", size_class: str | None = None,
                      breakable: bool = False) -> ShapeTemplate:
    """The convex hull of ``vertices`` (N, 3) [m], moved to its principal body frame.

    Raises ValueError for fewer than 4 points, non-finite values or a flat hull.
    """
    import trimesh
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(vertices, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
        raise ValueError(f"vertices must be an (N, 3) array with N >= 4, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("vertices must be finite")
    try:
        hull = ConvexHull(pts)
    except QhullError as err:
        raise ValueError(f"vertices do not span a 3-D convex polyhedron ({err.args[0].splitlines()[0]})") from None
    scale = np.ptp(pts, axis=0).max()
    if hull.volume <= _REL_TOL * scale**3:
        raise ValueError("vertices span a flat (zero-volume) polyhedron")
    mesh = trimesh.Trimesh(pts[hull.vertices], _hull_faces(pts, hull), process=True)
    return _template_from_mesh(mesh, name=name, size_class=size_class, breakable=breakable)


def _triangle_areas(tris) -> np.ndarray:
    """Areas of (T, 3, 3) triangles."""
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


def _hull_faces(pts, hull):
    """Hull triangles re-indexed to ``hull.vertices`` order, wound outwards (qhull's
    ``equations`` hold the outward normals; its simplices have arbitrary winding)."""
    tri = hull.simplices.copy()
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), hull.equations[:, :3]) < 0
    tri[inward] = tri[inward][:, ::-1]
    remap = -np.ones(len(pts), np.int64)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    return remap[tri]


def _template_from_mesh(mesh, *, name, size_class, breakable) -> ShapeTemplate:
    props = mesh.mass_properties  # density 1
    volume = float(props["volume"])
    centroid = np.asarray(props["center_mass"], np.float64)
    inertia = np.asarray(props["inertia"], np.float64)
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:  # keep a right-handed body frame
        axes[:, 2] *= -1.0
    body = (np.asarray(mesh.vertices) - centroid) @ axes
    return ShapeTemplate(
        name=name, is_sphere=False,
        radius=float(np.linalg.norm(body, axis=1).max()),
        volume=volume, inertia_per_density=moments,
        vertices=body, faces=np.asarray(mesh.faces, np.int64),
        frame_origin=centroid, frame_rotation=axes,
        size_class=size_class, breakable=breakable)


def uv_sphere(diameter: float, resolution: int = 18, **kwargs) -> ShapeTemplate:
    """A polyhedral UV sphere (trimesh ``uv_sphere`` with ``count=[resolution]*2``).

    The paper's initial particles are UV spheres of resolution 18 in both rotational axes
    (§3.1): 40 mm, about 47 g of sinter (density 1455 kg/m^3).
    """
    import trimesh

    r = 0.5 * _positive(diameter, "diameter")
    if int(resolution) != resolution or resolution < 3:
        raise ValueError(f"resolution must be an integer >= 3, got {resolution!r}")
    mesh = trimesh.creation.uv_sphere(radius=r, count=[int(resolution), int(resolution)])
    kwargs.setdefault("name", f"uvsphere{int(resolution)}")
    return convex_polyhedron(mesh.vertices, **kwargs)


def box(extents, **kwargs) -> ShapeTemplate:
    """A rectangular box with edge lengths ``extents`` (3,) [m]."""
    ext = np.asarray(extents, np.float64).reshape(-1)
    if ext.shape != (3,):
        raise ValueError(f"extents must have 3 entries, got {ext.shape}")
    for k, e in enumerate(ext):
        _positive(e, f"extents[{k}]")
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    kwargs.setdefault("name", "box")
    return convex_polyhedron(0.5 * corners * ext, **kwargs)


def random_convex(n_vertices: int, diameter: float, *, seed: int = 0, **kwargs) -> ShapeTemplate:
    """A random convex polyhedron: the hull of points drawn on an ellipsoid-like shell.

    Points are uniform on a sphere of the given diameter, scaled by random axis factors in
    [0.7, 1] and jittered radially, so the hull is irregular with sharp edges.
    """
    if int(n_vertices) != n_vertices or n_vertices < 4:
        raise ValueError(f"n_vertices must be an integer >= 4, got {n_vertices!r}")
    r = 0.5 * _positive(diameter, "diameter")
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(int(n_vertices), 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * rng.uniform(0.7, 1.0, size=3) * rng.uniform(0.85, 1.0, size=(len(u), 1)) * r
    kwargs.setdefault("name", f"convex{int(n_vertices)}")
    return convex_polyhedron(pts, **kwargs)


def from_mesh(source, *, name: str | None = None, **kwargs) -> ShapeTemplate:
    """A convex particle from a mesh file (any format trimesh reads) or a trimesh object.

    The mesh must be watertight and convex (its volume equals its hull's to 1e-6):
    non-convex or open meshes are rejected, not silently hulled.
    """
    import os

    import trimesh

    from scipy.spatial import ConvexHull, QhullError

    if isinstance(source, (str, os.PathLike)):
        what = f"mesh file {os.fspath(source)!r}"
        if not os.path.isfile(source):
            raise ValueError(f"{what} does not exist" if not os.path.exists(source) else f"{what} is not a file")
        try:
            mesh = trimesh.load(source, force="mesh")
        except Exception as err:  # trimesh raises many types for unreadable files
            raise ValueError(f"{what} could not be read: {err}") from None
        name = name or os.path.splitext(os.path.basename(source))[0]
    else:
        mesh = source
        name = name or "mesh"
        what = "mesh"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 4:
        raise ValueError(f"{what} must be a triangle mesh with at least 4 faces")
    verts = np.asarray(mesh.vertices, np.float64)
    if not np.all(np.isfinite(verts)):
        raise ValueError(f"{what} has non-finite vertex coordinates")
    areas = _triangle_areas(np.asarray(mesh.triangles, np.float64))
    scale = float(np.ptp(verts, axis=0).max())
    if scale <= 0 or areas.sum() <= _REL_TOL * scale**2:
        raise ValueError(f"{what} has zero area: it is not a solid")
    bad = np.flatnonzero(areas <= _REL_TOL * scale**2)
    if len(bad):
        raise ValueError(f"{what} has {len(bad)} degenerate (zero-area) face(s), e.g. face {int(bad[0])}")
    if not mesh.is_watertight:
        raise ValueError(f"{what} is not watertight (open or non-manifold): a particle must be a closed solid")
    # scipy's hull, not trimesh's: that one repairs windings through networkx (an optional
    # dependency) and fails on a flat mesh instead of saying so
    try:
        hull_volume = float(ConvexHull(verts).volume)
    except QhullError:
        hull_volume = 0.0
    if hull_volume <= _REL_TOL * scale**3:
        raise ValueError(f"{what} has zero volume (flat): a particle must be a solid")
    if abs(abs(mesh.volume) - hull_volume) > 1e-6 * hull_volume:
        raise ValueError(
            f"{what} is not convex (volume {abs(mesh.volume):.6g} m^3 vs convex hull {hull_volume:.6g} m^3)")
    return convex_polyhedron(mesh.vertices, name=name, **kwargs)


# --------------------------------------------------------------------------- device table


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ShapeTable:
    """All shapes of a scene as padded device arrays (S shapes, V vertices max).

    Attributes:
      is_sphere: (S,) bool.
      radius: (S,) sphere or circumscribed radius [m].
      volume: (S,) [m^3].
      inertia_per_density: (S, 3) principal moments per density [m^5].
      vertices: (S, V, 3) body-frame vertices, padded by repeating vertex 0 (spheres: zeros).
      breakable: (S,) bool; the breakage stage skips the rest cheaply (paper §5.3).
      size_class: (S,) int32 index into ``class_names`` (-1: none).
      features: optional narrow-phase features (face normals, edges); None when the scene
        has no polyhedron-polyhedron contact.
      n_vertices: (S,) int32 vertex count of each shape (padding vertices are masked).
      vertex_bucket: (S,) int32 bucket of each shape, and bucket_vertices: one (S, V_b, 3)
        table per bucket (shape s is used only from its own bucket's table) — so that a
        12-vertex fragment is not evaluated at a 578-vertex parent's cost; None when the
        scene uses one padded table.
      pair_bucket: (S,) int32 size class of each shape for polyhedron pairs
        (``StepConfig.pair_buckets``; None: one padded evaluation).
    """

    is_sphere: jax.Array
    radius: jax.Array
    volume: jax.Array
    inertia_per_density: jax.Array
    vertices: jax.Array
    breakable: jax.Array
    size_class: jax.Array
    features: dict | None = None
    n_vertices: jax.Array | None = None
    vertex_bucket: jax.Array | None = None
    bucket_vertices: tuple | None = None
    pair_bucket: jax.Array | None = None

    @property
    def n_shapes(self) -> int:
        return self.radius.shape[0]


def vertex_buckets(templates: Sequence[ShapeTemplate], *, smallest: int = 16) -> tuple[int, ...]:
    """Padded vertex counts of the buckets the shapes fall into: powers of two >= ``smallest``
    (e.g. (16, 32, 64, 1024)); each shape goes to the smallest bucket that holds it."""
    counts = [max(len(t.vertices), 1) for t in templates]
    return tuple(sorted({max(smallest, 1 << (c - 1).bit_length()) for c in counts}))


def bucket_index(n: int, buckets) -> int:
    """The bucket (index into :func:`vertex_buckets`' sizes) of a shape of ``n`` vertices."""
    return next(b for b, size in enumerate(buckets) if n <= size)


def build_shape_table(templates: Sequence[ShapeTemplate], *, dtype="float32",
                      class_names: Sequence[str] = (), buckets: Sequence[int] | None = None) -> ShapeTable:
    """Pad ``templates`` into a :class:`ShapeTable` of the given float dtype (with the
    per-bucket vertex tables of ``buckets``, see :func:`vertex_buckets`, if given)."""
    if len(templates) == 0:
        raise ValueError("templates must contain at least one shape")
    dtype = jnp.dtype(dtype)
    n_vert = max(1, max(len(t.vertices) for t in templates))
    verts = np.zeros((len(templates), n_vert, 3))
    for s, t in enumerate(templates):
        if len(t.vertices):
            verts[s] = np.concatenate([t.vertices, np.repeat(t.vertices[:1], n_vert - len(t.vertices), 0)])
    index = {c: k for k, c in enumerate(class_names)}
    for t in templates:
        if t.size_class is not None and t.size_class not in index:
            raise ValueError(f"shape {t.name!r} has size_class {t.size_class!r}, not in class_names {list(class_names)}")
    n_vertices = np.array([max(len(t.vertices), 1) for t in templates], np.int32)
    bucket_of = bucket_tables = None
    if buckets:
        bucket_of = jnp.asarray([bucket_index(n, buckets) for n in n_vertices], jnp.int32)
        bucket_tables = tuple(jnp.asarray(verts[:, :min(size, n_vert)], dtype) for size in buckets)
    return ShapeTable(
        n_vertices=jnp.asarray(n_vertices), vertex_bucket=bucket_of, bucket_vertices=bucket_tables,
        is_sphere=jnp.asarray([t.is_sphere for t in templates]),
        radius=jnp.asarray([t.radius for t in templates], dtype),
        volume=jnp.asarray([t.volume for t in templates], dtype),
        inertia_per_density=jnp.asarray(np.stack([t.inertia_per_density for t in templates]), dtype),
        vertices=jnp.asarray(verts, dtype),
        breakable=jnp.asarray([t.breakable for t in templates]),
        size_class=jnp.asarray([index.get(t.size_class, -1) for t in templates], jnp.int32),
    )
