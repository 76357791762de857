"""Voronoi tessellation of a convex polyhedron into fragments (host side, paper §3.1, Fig. 2).

Cells are exact: the parent clipped by the bisector half-spaces of its seed (qhull
half-space intersection), so fragments tile the parent exactly (volume, mass, centroid and
inertia are conserved to round-off).  A fragment *pose* ``(t, R)`` maps the fragment body
frame into the parent body frame: ``x_parent = t + R @ x_fragment``; the explosion offset
(§3.3) is included in ``t``.  Numbers of seeds follow Eq. 1 (with the paper's misprint
corrected, see :func:`number_of_seeds`) and the number of force-velocity correlations Eq. 3.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from jaxbreak.core.size_classes import class_mean_mass
from jaxbreak.core.validation import finite_number as _finite
from jaxbreak.core.validation import positive_int as _positive_int
from jaxbreak.core.validation import positive_number as _positive
from jaxbreak.world.shapes import ShapeTemplate, convex_polyhedron

__all__ = ["SEED_TOLERANCE", "number_of_seeds", "force_velocity_correlations", "face_planes", "sample_seeds",
           "voronoi_cells", "tessellate", "Fragment"]

#: Seeds must lie at least this fraction of the parent's circumscribed diameter inside
#: every face, and at least this far from each other (relative).  Random draws violate
#: this with probability ~1e-6 per seed and are redrawn; explicit seeds are refused.
SEED_TOLERANCE = 1e-6

#: Above this number of seeds the bisector half-spaces are restricted to the Delaunay
#: neighbours of each seed (exact for the cells, and O(s) memory instead of O(s^2)).
_ALL_BISECTORS_UP_TO = 24

#: Relative tolerance of the tessellation self-check (sum of cell volumes = parent).
_SELF_CHECK_RTOL = 1e-10


# --------------------------------------------------------------------------- Eq. 1 and Eq. 3

def number_of_seeds(parent_mass: float, label: str, density: float) -> tuple[int, float]:
    """Number of Voronoi seeds ``s`` for breaking a particle of ``parent_mass`` into a class.

    Paper Eq. (1) is printed as ``[s] = m_fraction / m0``, which is inverted: the number
    of fragments must grow as the target class gets finer, so the physics is
    ``s = round(m0 / m_fraction)`` -- the parent mass over the mean particle mass of the
    target size fraction (:func:`class_mean_mass`).  Returns ``(s, m0 / m_fraction)``;
    ``s`` is at least 1 (``s = 1``: the particle is already as small as the class mean,
    see :func:`build_library` for how that is handled).
    """
    parent_mass = _positive(parent_mass, "parent_mass")
    ratio = parent_mass / class_mean_mass(label, density)
    return max(1, int(np.floor(ratio + 0.5))), ratio  # round half up, never 0


def force_velocity_correlations(s: int, levels: int) -> int:
    """Number of force-velocity correlations ``c(s, L)``, paper Eq. (3).

    ``c = 1`` for ``L = 1`` and ``c = sum_{i=1}^{L-1} s^i + 1`` for ``L > 1``: one
    correlation (Eq. 2) per breakable shape when every breakage makes ``s`` fragments.
    """
    s = _positive_int(s, "s")
    levels = _positive_int(levels, "levels")
    if levels == 1:
        return 1
    return sum(s**i for i in range(1, levels)) + 1


# --------------------------------------------------------------------------- tessellation


def face_planes(template: ShapeTemplate) -> np.ndarray:
    """Unique face planes of a convex polyhedron in its body frame, (P, 4).

    Rows ``[n, d]`` with outward unit normal ``n`` and ``n . x + d <= 0`` inside [m].
    Coplanar hull triangles give one plane (the first one found is kept unrounded).
    """
    from scipy.spatial import ConvexHull

    _check_polyhedron(template, "template")
    eq = ConvexHull(template.vertices).equations
    scale = max(float(template.radius), 1e-300)
    key = np.round(np.column_stack([eq[:, :3], eq[:, 3] / scale]), 12)
    _, first = np.unique(key, axis=0, return_index=True)
    return eq[np.sort(first)]


def _size(template: ShapeTemplate) -> float:
    return 2.0 * float(template.radius)


def sample_seeds(template: ShapeTemplate, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` seeds drawn uniformly inside a convex polyhedron, (n, 3) body frame [m].

    Rejection sampling: uniform points in the axis-aligned bounding box of the vertices
    are kept when they lie strictly inside every face plane, by a margin of
    ``SEED_TOLERANCE`` times the circumscribed diameter; a draw closer than that to an
    earlier seed (a coincident seed) is discarded and redrawn.  The rejected volume
    fraction is ~1e-6, so the distribution is uniform to that accuracy.  Deterministic
    for a given generator state.
    """
    from scipy.spatial import cKDTree

    n = _positive_int(n, "n")
    planes = face_planes(template)
    tol = SEED_TOLERANCE * _size(template)
    lo, hi = template.vertices.min(axis=0), template.vertices.max(axis=0)
    accept = template.volume / float(np.prod(hi - lo))
    seeds = np.zeros((0, 3))
    for _ in range(10_000):
        need = n - len(seeds)
        if need == 0:
            return seeds
        batch = rng.uniform(lo, hi, size=(int(need / accept * 1.2) + 16, 3))
        inside = np.all(batch @ planes[:, :3].T + planes[:, 3] < -tol, axis=1)
        batch = batch[inside][:need]
        cand = np.concatenate([seeds, batch])
        bad = set()
        for i, j in cKDTree(cand).query_pairs(tol):
            bad.add(max(i, j))  # drop the later draw of a coincident pair
        keep = np.array([k not in bad for k in range(len(cand))], bool)
        seeds = cand[keep]
    raise RuntimeError(f"could not draw {n} seeds inside {template.name!r}")  # pragma: no cover


def _check_seeds(template: ShapeTemplate, seeds, planes: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    pts = np.asarray(seeds, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
        raise ValueError(f"seeds must be an (s, 3) array with s >= 1, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("seeds must be finite")
    tol = SEED_TOLERANCE * _size(template)
    depth = -(pts @ planes[:, :3].T + planes[:, 3]).max(axis=1)  # distance inside [m]
    outside = np.flatnonzero(depth <= tol)
    if len(outside):
        k = int(outside[0])
        raise ValueError(
            f"seeds[{k}] is not strictly inside {template.name!r}: {depth[k]:.3g} m inside its "
            f"nearest face, need > {tol:.3g} m ({SEED_TOLERANCE:g} x diameter); "
            f"{len(outside)} seed(s) on or outside the surface")
    pairs = sorted(cKDTree(pts).query_pairs(tol))
    if pairs:
        i, j = pairs[0]
        raise ValueError(
            f"seeds[{i}] and seeds[{j}] coincide (distance {np.linalg.norm(pts[i] - pts[j]):.3g} m "
            f"<= {tol:.3g} m); {len(pairs)} coincident pair(s)")
    return pts


def _neighbour_lists(pts: np.ndarray) -> list[np.ndarray]:
    """For each seed, the seeds whose bisectors can bound its Voronoi cell."""
    s = len(pts)
    everyone = [np.delete(np.arange(s), i) for i in range(s)]
    if s <= _ALL_BISECTORS_UP_TO:
        return everyone
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(pts)
    except QhullError:
        return everyone
    if len(getattr(tri, "coplanar", ())):
        return everyone
    indptr, indices = tri.vertex_neighbor_vertices
    return [np.asarray(indices[indptr[i]:indptr[i + 1]]) for i in range(s)]


def _cells(planes: np.ndarray, pts: np.ndarray, neighbours) -> list[np.ndarray]:
    from scipy.spatial import HalfspaceIntersection, QhullError

    out = []
    sq = np.einsum("ij,ij->i", pts, pts)
    for i, nb in enumerate(neighbours):
        # bisector of seeds i, j: (p_j - p_i) . x <= (|p_j|^2 - |p_i|^2) / 2
        normal = pts[nb] - pts[i]
        offset = -0.5 * (sq[nb] - sq[i])
        bis = np.column_stack([normal, offset])
        bis /= np.linalg.norm(normal, axis=1)[:, None]
        hs = np.concatenate([planes, bis])
        try:
            verts = HalfspaceIntersection(hs, pts[i]).intersections
        except QhullError as err:  # pragma: no cover - validated seeds keep this well posed
            raise RuntimeError(f"Voronoi cell of seed {i} could not be computed: {err}") from None
        out.append(np.asarray(verts, np.float64))
    return out


def voronoi_cells(template: ShapeTemplate, seeds) -> list[np.ndarray]:
    """Exact Voronoi cells of ``seeds`` clipped to a convex polyhedron (body frame).

    Cell ``i`` is the parent intersected with the half-spaces ``|x - p_i| <= |x - p_j|``
    for all other seeds ``j`` (paper §3.1: "the volume is divided in the middle of two
    neighboring seeds").  Returns a list of (K_i, 3) vertex arrays [m] in the parent
    body frame, in seed order.

    Raises ValueError for seeds that are not strictly inside (``SEED_TOLERANCE``) or that
    coincide, and RuntimeError if the cells fail the volume self-check.
    """
    _check_polyhedron(template, "template")
    planes = face_planes(template)
    pts = _check_seeds(template, seeds, planes)
    if len(pts) == 1:
        return [np.array(template.vertices, np.float64)]
    return _cells(planes, pts, _neighbour_lists(pts))


@dataclasses.dataclass(frozen=True, eq=False)
class Fragment:
    """One fragment of a tessellation: its shape and its pose in the parent body frame.

    ``x_parent = translation + rotation @ x_fragment_body`` (explosion offset included).
    """

    template: ShapeTemplate
    translation: np.ndarray  # (3,) [m]
    rotation: np.ndarray  # (3, 3)


def tessellate(template: ShapeTemplate, seeds, *, names: Sequence[str] | None = None,
               size_class: str | None = None, breakable: bool = False,
               explosion_offset: float = 0.0) -> list[Fragment]:
    """Voronoi-tessellate a convex polyhedron into fragments (paper §3.1, §3.3).

    Args:
      template: convex polyhedral parent (exact spheres are refused: convert them with
        :func:`jaxbreak.shapes.uv_sphere` first).
      seeds: (s, 3) seeds in the parent body frame [m], strictly inside and distinct.
      names: s fragment names (default ``<parent>_voronoi_<x>``, x from 0; §3.4).
      size_class, breakable: copied onto every fragment template.
      explosion_offset: [m]; every fragment is shifted by this distance along the unit
        vector from the parent centroid (body-frame origin) to the fragment centroid:
        > 0 apart (a gap), < 0 towards the centre (overlaps), §3.3.  A fragment whose
        centroid is the parent centroid (a single-seed "tessellation") is not shifted.

    Returns the fragments in seed order; with ``s = 1`` the single fragment is the
    parent's geometry with an identity pose.  Raises RuntimeError if the fragment
    volumes do not add up to the parent's (``_SELF_CHECK_RTOL``).
    """
    offset = _finite(explosion_offset, "explosion_offset")
    cells = voronoi_cells(template, seeds)
    if names is None:
        names = [f"{template.name}_voronoi_{x}" for x in range(len(cells))]
    names = list(names)
    if len(names) != len(cells):
        raise ValueError(f"names must have one entry per seed ({len(cells)}), got {len(names)}")
    frags = []
    for name, verts in zip(names, cells):
        if len(cells) == 1:
            shape = template.replace(name=name, size_class=size_class, breakable=bool(breakable),
                                     frame_origin=np.zeros(3), frame_rotation=np.eye(3))
        else:
            shape = convex_polyhedron(verts, name=name, size_class=size_class, breakable=bool(breakable))
        centre = np.array(shape.frame_origin, np.float64)
        dist = float(np.linalg.norm(centre))
        t = centre.copy()
        if offset != 0.0 and dist > 1e-12 * _size(template):
            t = centre + offset * centre / dist
        frags.append(Fragment(shape, t, np.array(shape.frame_rotation, np.float64)))
    total = sum(f.template.volume for f in frags)
    if abs(total - template.volume) > _SELF_CHECK_RTOL * template.volume:
        raise RuntimeError(
            f"tessellation of {template.name!r} lost volume: fragments {total:.17g} m^3 vs "
            f"parent {template.volume:.17g} m^3")
    return frags


def _check_polyhedron(template, name: str) -> None:
    if not isinstance(template, ShapeTemplate):
        raise ValueError(f"{name} must be a ShapeTemplate, got {type(template).__name__}")
    if template.is_sphere or len(template.vertices) < 4:
        raise ValueError(
            f"{name} {template.name!r} is an exact sphere (or has no vertices): Voronoi tessellation needs a "
            "convex polyhedron; use jaxbreak.shapes.uv_sphere(diameter, resolution=18)")
