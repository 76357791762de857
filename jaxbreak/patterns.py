"""Breakage patterns: Voronoi tessellation and the multi-level pattern library (host side).

This is the pre-processing half of the breakage model of Denzel, Prenner & Sifferlinger:
every breakable particle shape is tessellated *before* the simulation into one breakage
pattern per finer size class (paper §3.1, Fig. 2); at a breakage event the compiled step
only swaps the particle for the fragments of the drawn pattern.

Everything here is numpy / scipy / trimesh / h5py / matplotlib; nothing is traced.

Conventions
-----------
* SI units: lengths [m], masses [kg], densities [kg/m^3].  Size-class labels are the
  paper's screen fractions in millimetres, ``"a-b"`` (``"0-6"`` or ``"<6"`` for fines).
* Size classes are given coarse to fine; class index 0 is the coarsest.
* A shape's *body frame* is the one of :class:`jaxbreak.shapes.ShapeTemplate` (centroid,
  principal axes).  A fragment *pose* ``(t, R)`` maps the fragment body frame into the
  parent body frame: ``x_parent = t + R @ x_fragment``.  The explosion offset (§3.3) is
  included in ``t``.
* Voronoi cells are exact: the parent clipped by the bisector half-spaces of its seed
  (qhull half-space intersection), so fragments tile the parent exactly (volume, mass,
  centroid and inertia are conserved to round-off).

Main entry points: :func:`build_library`, :func:`to_device_tables`, :func:`save_library`,
:func:`load_library`, :func:`plot_library`, and the CLI hook :func:`add_cli_arguments` /
:func:`run_cli`.  The HDF5 schema is documented in ``docs/patterns.md``.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import tempfile
import time
from typing import Sequence

import numpy as np

from .shapes import ShapeTemplate, box, convex_polyhedron, from_mesh, sphere, uv_sphere

__all__ = [
    "FORMAT_VERSION",
    "parse_size_class",
    "class_mean_diameter",
    "class_mean_mass",
    "number_of_seeds",
    "force_velocity_correlations",
    "face_planes",
    "sample_seeds",
    "voronoi_cells",
    "tessellate",
    "Fragment",
    "LibraryShape",
    "Pattern",
    "PatternLibrary",
    "build_library",
    "to_device_tables",
    "rotation_to_quaternion",
    "save_library",
    "load_library",
    "plot_library",
    "add_cli_arguments",
    "run_cli",
]

FORMAT_VERSION = 1
_FORMAT_NAME = "jaxbreak.pattern_library"

#: Seeds must lie at least this fraction of the parent's circumscribed diameter inside
#: every face, and at least this far from each other (relative).  Random draws violate
#: this with probability ~1e-6 per seed and are redrawn; explicit seeds are refused.
SEED_TOLERANCE = 1e-6

#: Above this number of seeds the bisector half-spaces are restricted to the Delaunay
#: neighbours of each seed (exact for the cells, and O(s) memory instead of O(s^2)).
_ALL_BISECTORS_UP_TO = 24

#: Relative tolerance of the tessellation self-check (sum of cell volumes = parent).
_SELF_CHECK_RTOL = 1e-10


# --------------------------------------------------------------------------- size classes

_LABEL_RE = re.compile(r"^\s*(?:(?P<a>\d+(?:\.\d*)?|\.\d+)\s*-\s*(?P<b>\d+(?:\.\d*)?|\.\d+)|<\s*(?P<c>\d+(?:\.\d*)?|\.\d+))\s*(?:mm)?\s*$")


def parse_size_class(label: str) -> tuple[float, float]:
    """Bounds of a screen size class label, ``"a-b"`` in mm -> ``(lower_m, upper_m)`` [m].

    ``"<b"`` is accepted as ``"0-b"`` (the paper writes the fines as "<6 mm").
    Raises ValueError for anything else, or for ``a >= b``.
    """
    if not isinstance(label, str):
        raise ValueError(f"size class label must be a string like '25-40' (mm), got {label!r}")
    match = _LABEL_RE.match(label)
    if match is None:
        raise ValueError(f"size class label {label!r} is not of the form 'a-b' or '<b' (mm), e.g. '25-40'")
    if match.group("c") is not None:
        lower, upper = 0.0, float(match.group("c"))
    else:
        lower, upper = float(match.group("a")), float(match.group("b"))
    if not (math.isfinite(upper) and upper > lower >= 0.0):
        raise ValueError(f"size class label {label!r} must have 0 <= lower < upper")
    return lower * 1e-3, upper * 1e-3


def class_mean_diameter(label: str) -> float:
    """Representative diameter [m] of a size class: the mean of its bounds, ``(a+b)/2``.

    A class with lower bound 0 (the fines, ``"0-6"``) is represented by its upper bound:
    the paper represents fines larger and summarises them as 6 mm fragments (§3.1).
    """
    lower, upper = parse_size_class(label)
    return upper if lower == 0.0 else 0.5 * (lower + upper)


def class_mean_mass(label: str, density: float) -> float:
    """Mean particle mass [kg] of a size class: a sphere of :func:`class_mean_diameter`.

    ``m_fraction = density * pi/6 * d^3`` with ``density`` in kg/m^3.
    """
    density = _positive(density, "density")
    d = class_mean_diameter(label)
    return density * math.pi / 6.0 * d**3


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


def _check_size_classes(size_classes) -> tuple[str, ...]:
    if isinstance(size_classes, str):
        size_classes = [c for c in size_classes.split(",") if c.strip()]
    try:
        labels = tuple(size_classes)
    except TypeError:
        raise ValueError(f"size_classes must be a sequence of labels like '25-40', got {size_classes!r}") from None
    if len(labels) < 2:
        raise ValueError(f"size_classes must have at least 2 classes (coarse to fine), got {list(labels)}")
    labels = tuple(str(c).strip() if isinstance(c, str) else c for c in labels)
    if len(set(labels)) != len(labels):
        raise ValueError(f"size_classes must not repeat a class, got {list(labels)}")
    bounds = []
    for c in labels:
        try:
            bounds.append(parse_size_class(c))
        except ValueError as err:
            raise ValueError(f"size_classes: {err}") from None
    for k in range(1, len(labels)):
        (lo_prev, up_prev), (lo, up) = bounds[k - 1], bounds[k]
        if not (up <= lo_prev * (1 + 1e-12) and lo < lo_prev):
            raise ValueError(
                f"size_classes must be ordered coarse to fine without overlap: {labels[k]!r} "
                f"(upper bound {up * 1e3:g} mm) follows {labels[k - 1]!r} (lower bound {lo_prev * 1e3:g} mm)")
    return labels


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


# --------------------------------------------------------------------------- library


@dataclasses.dataclass(frozen=True, eq=False)
class LibraryShape:
    """A shape of the library: its template plus its place in the breakage tree.

    Attributes:
      template: the ShapeTemplate (its ``name``, ``size_class`` and ``breakable`` are set).
      level: breakage level ``l`` (1 for the initial particle; a fragment of a level-l
        shape has level l+1).  A shape is breakable iff ``level <= L`` and its class is
        not the finest (paper §4).
      parent: index of the shape it was tessellated from (-1 for the initial particle).
      class_index: index of ``template.size_class`` in the library's size classes.
    """

    template: ShapeTemplate
    level: int
    parent: int
    class_index: int

    @property
    def name(self) -> str:
        return self.template.name

    @property
    def size_class(self) -> str:
        return self.template.size_class

    @property
    def breakable(self) -> bool:
        return bool(self.template.breakable)


@dataclasses.dataclass(frozen=True, eq=False)
class Pattern:
    """The breakage pattern of one breakable shape for one finer size class.

    Attributes:
      parent: index of the breaking shape in ``PatternLibrary.shapes``.
      class_index: index of the target size class (> the parent's class index).
      kind: ``"voronoi"`` (direct tessellation with s seeds, Eq. 1), ``"compound"`` (the
        two-step route via the next class, §4 / Fig. 6) or ``"copy"`` (s = 1: the parent's
        geometry relabelled into the class, one fragment).
      n_seeds: s of Eq. (1) for a direct pattern; the number of fragments otherwise.
      seed_ratio: unrounded ``m0 / m_fraction`` of Eq. (1) for this parent and class.
      fragments: (F,) int indices into ``PatternLibrary.shapes``.
      translations: (F, 3) [m] and rotations: (F, 3, 3): fragment body frame -> parent
        body frame, ``x_parent = t + R @ x_fragment``, explosion offset included.
    """

    parent: int
    class_index: int
    kind: str
    n_seeds: int
    seed_ratio: float
    fragments: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray

    @property
    def n_fragments(self) -> int:
        return int(len(self.fragments))

    @property
    def quaternions(self) -> np.ndarray:
        """(F, 4) unit quaternions (w, x, y, z), fragment -> parent body frame."""
        return np.stack([rotation_to_quaternion(r) for r in self.rotations]) if len(self.rotations) else np.zeros((0, 4))


@dataclasses.dataclass(frozen=True, eq=False)
class PatternLibrary:
    """All shapes and breakage patterns of one initial particle (paper §3.1, §4).

    Attributes:
      shapes: list of :class:`LibraryShape`; index 0 is the initial particle.
      patterns: list of :class:`Pattern`, one per (breakable shape, finer class), sorted
        by (parent, class_index).
      size_classes: class labels, coarse to fine.
      initial_class: class of the initial particle.
      density: [kg/m^3] (fragment masses are ``density * volume``).
      levels: maximum breakage level L.
      seed: base seed of the generator.
      explosion_offset: [m], included in the poses.
    """

    shapes: list
    patterns: list
    size_classes: tuple
    initial_class: str
    density: float
    levels: int
    seed: int
    explosion_offset: float

    def __post_init__(self):
        object.__setattr__(self, "_index", {(p.parent, p.class_index): k for k, p in enumerate(self.patterns)})

    @property
    def templates(self) -> list[ShapeTemplate]:
        """The ShapeTemplates in library order (for ``build_shape_table``)."""
        return [s.template for s in self.shapes]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.shapes]

    @property
    def n_breakable(self) -> int:
        """Number of distinct breakable shapes (each needs an Eq. 2 correlation, Eq. 3)."""
        return sum(s.breakable for s in self.shapes)

    def class_index(self, size_class) -> int:
        if isinstance(size_class, (int, np.integer)) and not isinstance(size_class, bool):
            if not 0 <= size_class < len(self.size_classes):
                raise ValueError(f"size_class index {size_class} out of range 0..{len(self.size_classes) - 1}")
            return int(size_class)
        if size_class not in self.size_classes:
            raise ValueError(f"size_class {size_class!r} is not one of {list(self.size_classes)}")
        return self.size_classes.index(size_class)

    def shape_index(self, shape) -> int:
        if isinstance(shape, (int, np.integer)) and not isinstance(shape, bool):
            if not 0 <= shape < len(self.shapes):
                raise ValueError(f"shape index {shape} out of range 0..{len(self.shapes) - 1}")
            return int(shape)
        names = self.names
        if shape not in names:
            raise ValueError(f"shape {shape!r} is not in the library")
        return names.index(shape)

    def pattern(self, shape, size_class) -> Pattern:
        """The pattern of ``shape`` (index or name) for ``size_class`` (index or label)."""
        k, j = self.shape_index(shape), self.class_index(size_class)
        if (k, j) not in self._index:
            raise ValueError(f"shape {self.shapes[k].name!r} has no pattern for class {self.size_classes[j]!r}")
        return self.patterns[self._index[(k, j)]]

    def has_pattern(self, shape, size_class) -> bool:
        return (self.shape_index(shape), self.class_index(size_class)) in self._index

    def fragment_vertices(self, pattern: Pattern) -> list[np.ndarray]:
        """Vertices of each fragment of ``pattern`` in the parent body frame, (V_f, 3) [m]."""
        return [t + self.shapes[f].template.vertices @ r.T
                for f, t, r in zip(pattern.fragments, pattern.translations, pattern.rotations)]


def build_library(parent: ShapeTemplate, *, density: float, size_classes: Sequence[str],
                  initial_class: str | None = None, levels: int = 1, seed: int = 0,
                  explosion_offset: float = 0.0, sphere_resolution: int | None = None,
                  max_fragments: int = 20_000) -> PatternLibrary:
    """Build the breakage-pattern library of one initial particle (paper §3.1, §4, Fig. 6).

    The initial particle (level 1, class ``initial_class`` = i) gets one pattern for
    every finer class j > i.  For a breakable shape at level l in class i:

    * j = i+1, or l = L: a direct Voronoi tessellation with ``s = round(m0/m_fraction)``
      seeds (Eq. 1, see :func:`number_of_seeds`), seeds uniform inside the shape;
    * j > i+1 and l < L: the *compound* of the two-step route: the pattern to i+1, each of
      whose fragments is replaced by that fragment's own pattern to j (recursively), so
      that direct and stepwise breakage give the same fragments (§4).

    Fragments are breakable (and get patterns of their own) iff their level l+1 <= L and
    their class is not the finest.  ``s = 1`` (``m0 / m_fraction < 1.5``, e.g. a 50 mm
    particle into "40-50") gives a ``"copy"`` pattern: one fragment with the parent's
    geometry, identity pose, relabelled into the class.

    Names (§3.4): the initial particle keeps ``parent.name``; a fragment is named
    ``<class>_<lineage>_voronoi_<x>`` where ``<lineage>`` is its parent's name without
    the parent's class prefix and x counts from 0 within the pattern: e.g.
    ``"25-40_sphere_voronoi_1"`` and its fragment ``"16-25_sphere_voronoi_1_voronoi_0"``.
    The class prefix makes names unique (one parent has a pattern per class) and puts the
    size "in the first characters" as the paper asks.

    Determinism: the seeds of the pattern of the shape reached by fragment path
    ``(x1, x2, ...)`` for class j come from ``SeedSequence(seed, spawn_key=(j, depth,
    x1, x2, ...))``, so a pattern does not depend on ``levels`` or on build order.

    Args:
      parent: convex polyhedral ShapeTemplate (body frame).  An exact sphere is refused
        unless ``sphere_resolution`` is given, in which case it is replaced by
        ``uv_sphere(diameter, sphere_resolution)`` (1.35 % less volume at 18), which
        becomes ``shapes[0]``.
      density: [kg/m^3] > 0.
      size_classes: labels coarse to fine, a sequence or a comma-separated string
        (e.g. "25-40,16-25,10-16,6-10,0-6"); consecutive classes must not overlap.
      initial_class: class of the parent (default the first); must not be the finest.
      levels: maximum breakage level L >= 1.
      seed: int >= 0.
      explosion_offset: [m] (§3.3), applied at every tessellation step.
      max_fragments: refuse patterns that would need more seeds than this.
    """
    density = _positive(density, "density")
    labels = _check_size_classes(size_classes)
    if initial_class is None:
        initial_class = labels[0]
    if initial_class not in labels:
        raise ValueError(f"initial_class {initial_class!r} is not one of size_classes {list(labels)}")
    i0 = labels.index(initial_class)
    if i0 == len(labels) - 1:
        raise ValueError(f"initial_class {initial_class!r} is the finest class: there is nothing to break into")
    levels = _positive_int(levels, "levels")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    seed = int(seed)
    offset = _finite(explosion_offset, "explosion_offset")
    max_fragments = _positive_int(max_fragments, "max_fragments")
    if not isinstance(parent, ShapeTemplate):
        raise ValueError(f"parent must be a ShapeTemplate, got {type(parent).__name__}")
    if parent.is_sphere:
        if sphere_resolution is None:
            raise ValueError(
                f"parent {parent.name!r} is an exact sphere, which cannot be tessellated: pass "
                "uv_sphere(diameter, resolution=18) (the paper's initial particle) or sphere_resolution=18")
        parent = uv_sphere(2.0 * parent.radius, sphere_resolution, name=parent.name)
    _check_polyhedron(parent, "parent")

    n_classes = len(labels)
    root = parent.replace(size_class=labels[i0], breakable=True)
    shapes: list[LibraryShape] = [LibraryShape(root, 1, -1, i0)]
    lineage: list[str] = [parent.name]
    paths: list[tuple] = [()]
    patterns: dict[tuple[int, int], Pattern] = {}

    def direct(k: int, j: int) -> Pattern:
        sh = shapes[k]
        mass = density * sh.template.volume
        s, ratio = number_of_seeds(mass, labels[j], density)
        if s > max_fragments:
            raise ValueError(
                f"size_classes: breaking {sh.name!r} ({mass:.3g} kg) into {labels[j]!r} needs s = {s} "
                f"fragments (Eq. 1), more than max_fragments = {max_fragments}")
        frag_level = sh.level + 1
        frag_breakable = frag_level <= levels and j < n_classes - 1
        names = [f"{labels[j]}_{lineage[k]}_voronoi_{x}" for x in range(s)]
        if s == 1:
            copy = sh.template.replace(name=names[0], size_class=labels[j], breakable=frag_breakable,
                                       frame_origin=np.zeros(3), frame_rotation=np.eye(3))
            frags = [Fragment(copy, np.zeros(3), np.eye(3))]
            kind = "copy"
        else:
            path = paths[k]
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(j, len(path), *path)))
            seeds = sample_seeds(sh.template, s, rng)
            frags = tessellate(sh.template, seeds, names=names, size_class=labels[j],
                               breakable=frag_breakable, explosion_offset=offset)
            kind = "voronoi"
        idx = []
        for x, f in enumerate(frags):
            idx.append(len(shapes))
            shapes.append(LibraryShape(f.template, frag_level, k, j))
            lineage.append(f"{lineage[k]}_voronoi_{x}")
            paths.append(paths[k] + (x,))
        pat = Pattern(k, j, kind, s, ratio, np.asarray(idx, np.int64),
                      np.stack([f.translation for f in frags]), np.stack([f.rotation for f in frags]))
        patterns[(k, j)] = pat
        return pat

    def compound(k: int, j: int, step: Pattern) -> Pattern:
        frag, trans, rot = [], [], []
        for c, t1, r1 in zip(step.fragments, step.translations, step.rotations):
            sub = patterns[(int(c), j)]
            frag.extend(sub.fragments)
            trans.extend(t1 + sub.translations @ r1.T)
            rot.extend(r1 @ sub.rotations)
        _, ratio = number_of_seeds(density * shapes[k].template.volume, labels[j], density)
        pat = Pattern(k, j, "compound", len(frag), ratio, np.asarray(frag, np.int64),
                      np.stack(trans), np.stack(rot))
        patterns[(k, j)] = pat
        return pat

    def expand(k: int) -> None:
        sh = shapes[k]
        if not sh.breakable:
            return
        i = sh.class_index
        step = direct(k, i + 1)
        for c in step.fragments:
            expand(int(c))
        for j in range(i + 2, n_classes):
            if sh.level >= levels:
                direct(k, j)
            else:
                compound(k, j, step)

    expand(0)
    names = [s.name for s in shapes]
    if len(set(names)) != len(names):  # pragma: no cover - guaranteed by the naming scheme
        raise RuntimeError("fragment names are not unique")
    ordered = [patterns[key] for key in sorted(patterns)]
    return PatternLibrary(shapes, ordered, labels, initial_class, density, levels, seed, offset)


# --------------------------------------------------------------------------- device tables


def rotation_to_quaternion(rotation) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (host side).

    Same convention as :mod:`jaxbreak.quaternion`: ``to_matrix(q) == rotation``.
    """
    m = np.asarray(rotation, np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"rotation must be a (3, 3) matrix, got shape {m.shape}")
    # Shepperd: pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 for a stable square root
    t = np.array([1 + m[0, 0] + m[1, 1] + m[2, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2],
                  1 - m[0, 0] + m[1, 1] - m[2, 2], 1 - m[0, 0] - m[1, 1] + m[2, 2]])
    k = int(np.argmax(t))
    r = 0.5 * np.sqrt(max(t[k], 0.0))
    if k == 0:
        q = [r, (m[2, 1] - m[1, 2]) / (4 * r), (m[0, 2] - m[2, 0]) / (4 * r), (m[1, 0] - m[0, 1]) / (4 * r)]
    elif k == 1:
        q = [(m[2, 1] - m[1, 2]) / (4 * r), r, (m[0, 1] + m[1, 0]) / (4 * r), (m[0, 2] + m[2, 0]) / (4 * r)]
    elif k == 2:
        q = [(m[0, 2] - m[2, 0]) / (4 * r), (m[0, 1] + m[1, 0]) / (4 * r), r, (m[1, 2] + m[2, 1]) / (4 * r)]
    else:
        q = [(m[1, 0] - m[0, 1]) / (4 * r), (m[0, 2] + m[2, 0]) / (4 * r), (m[1, 2] + m[2, 1]) / (4 * r), r]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def to_device_tables(library: PatternLibrary) -> dict[str, np.ndarray]:
    """Padded numpy tables of the patterns for the compiled breakage stage.

    With S shapes (library order, the same order as ``library.templates`` for
    ``build_shape_table``), J size classes and Fmax the largest pattern:

    * ``n_fragments`` (S, J) int32: fragments of shape s's pattern for class j; 0 where
      there is no pattern (j <= class of s, or s not breakable).
    * ``fragment_shape`` (S, J, Fmax) int32: shape index of each fragment, -1 padded.
    * ``fragment_position`` (S, J, Fmax, 3) float64 [m]: fragment centroid in the parent
      body frame (explosion offset included), 0 padded.
    * ``fragment_orientation`` (S, J, Fmax, 4) float64: quaternion (w, x, y, z) rotating
      fragment body frame -> parent body frame; padded with the identity (1, 0, 0, 0) so
      that masked lanes never normalise a zero quaternion.
    * ``shape_class`` (S,) int32 class index, ``shape_level`` (S,) int32, ``breakable`` (S,)
      bool.

    A fragment of a particle at world pose (X, Q) is placed at ``X + R(Q) @ position``
    with orientation ``Q ⊗ orientation``.
    """
    n_shapes, n_classes = len(library.shapes), len(library.size_classes)
    fmax = max([p.n_fragments for p in library.patterns] + [1])
    n_frag = np.zeros((n_shapes, n_classes), np.int32)
    shape = -np.ones((n_shapes, n_classes, fmax), np.int32)
    pos = np.zeros((n_shapes, n_classes, fmax, 3))
    quat = np.zeros((n_shapes, n_classes, fmax, 4))
    quat[..., 0] = 1.0
    for p in library.patterns:
        f = p.n_fragments
        n_frag[p.parent, p.class_index] = f
        shape[p.parent, p.class_index, :f] = p.fragments
        pos[p.parent, p.class_index, :f] = p.translations
        quat[p.parent, p.class_index, :f] = p.quaternions
    return {
        "n_fragments": n_frag,
        "fragment_shape": shape,
        "fragment_position": pos,
        "fragment_orientation": quat,
        "shape_class": np.asarray([s.class_index for s in library.shapes], np.int32),
        "shape_level": np.asarray([s.level for s in library.shapes], np.int32),
        "breakable": np.asarray([s.breakable for s in library.shapes], bool),
    }


# --------------------------------------------------------------------------- HDF5 I/O


def _atomic_target(path) -> tuple[str, str]:
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"path {path!r}: folder {folder!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    os.close(fd)
    return path, tmp


def save_library(library: PatternLibrary, path) -> str:
    """Write ``library`` to an HDF5 file atomically (temp file + ``os.replace``).

    Schema (format version 1) in ``docs/patterns.md``.  Returns the path.
    """
    import h5py

    if not isinstance(library, PatternLibrary):
        raise ValueError(f"library must be a PatternLibrary, got {type(library).__name__}")
    path, tmp = _atomic_target(path)
    sh = library.shapes
    strs = h5py.string_dtype()
    try:
        with h5py.File(tmp, "w") as h5:
            a = h5.attrs
            a["format"] = _FORMAT_NAME
            a["format_version"] = FORMAT_VERSION
            a["units"] = "SI: m, kg, kg/m^3; size class labels in mm"
            a["density"] = float(library.density)
            a["size_classes"] = np.array(library.size_classes, dtype=object).astype(strs)
            a["initial_class"] = library.initial_class
            a["levels"] = int(library.levels)
            a["seed"] = int(library.seed)
            a["explosion_offset"] = float(library.explosion_offset)
            a["parent_name"] = sh[0].name
            g = h5.create_group("shapes")
            g.create_dataset("name", data=np.array([s.name for s in sh], dtype=object), dtype=strs)
            g.create_dataset("size_class", data=np.array([s.size_class for s in sh], dtype=object), dtype=strs)
            g.create_dataset("class_index", data=np.array([s.class_index for s in sh], np.int32))
            g.create_dataset("level", data=np.array([s.level for s in sh], np.int32))
            g.create_dataset("parent", data=np.array([s.parent for s in sh], np.int32))
            g.create_dataset("breakable", data=np.array([s.breakable for s in sh], bool))
            g.create_dataset("is_sphere", data=np.array([s.template.is_sphere for s in sh], bool))
            g.create_dataset("radius", data=np.array([s.template.radius for s in sh], np.float64))
            g.create_dataset("volume", data=np.array([s.template.volume for s in sh], np.float64))
            g.create_dataset("mass", data=np.array([library.density * s.template.volume for s in sh], np.float64))
            g.create_dataset("inertia_per_density", data=np.stack([s.template.inertia_per_density for s in sh]))
            g.create_dataset("frame_origin", data=np.stack([s.template.frame_origin for s in sh]))
            g.create_dataset("frame_rotation", data=np.stack([s.template.frame_rotation for s in sh]))
            nv = [len(s.template.vertices) for s in sh]
            nt = [len(s.template.faces) for s in sh]
            g.create_dataset("vertex_offset", data=np.concatenate([[0], np.cumsum(nv)]).astype(np.int64))
            g.create_dataset("vertices", data=np.concatenate([s.template.vertices for s in sh]).reshape(-1, 3))
            g.create_dataset("face_offset", data=np.concatenate([[0], np.cumsum(nt)]).astype(np.int64))
            g.create_dataset("faces", data=np.concatenate([s.template.faces for s in sh]).reshape(-1, 3).astype(np.int64))
            p = h5.create_group("patterns")
            pats = library.patterns
            p.create_dataset("parent", data=np.array([q.parent for q in pats], np.int32))
            p.create_dataset("class_index", data=np.array([q.class_index for q in pats], np.int32))
            p.create_dataset("size_class", data=np.array([library.size_classes[q.class_index] for q in pats], dtype=object), dtype=strs)
            p.create_dataset("kind", data=np.array([q.kind for q in pats], dtype=object), dtype=strs)
            p.create_dataset("n_seeds", data=np.array([q.n_seeds for q in pats], np.int64))
            p.create_dataset("seed_ratio", data=np.array([q.seed_ratio for q in pats], np.float64))
            nf = [q.n_fragments for q in pats]
            p.create_dataset("fragment_offset", data=np.concatenate([[0], np.cumsum(nf)]).astype(np.int64))
            p.create_dataset("fragment_shape", data=np.concatenate([q.fragments for q in pats] + [np.zeros(0, np.int64)]).astype(np.int64))
            p.create_dataset("fragment_position", data=np.concatenate([q.translations for q in pats] + [np.zeros((0, 3))]))
            p.create_dataset("fragment_rotation", data=np.concatenate([q.rotations for q in pats] + [np.zeros((0, 3, 3))]))
            p.create_dataset("fragment_quaternion", data=np.concatenate([q.quaternions for q in pats] + [np.zeros((0, 4))]))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def load_library(path) -> PatternLibrary:
    """Read a library written by :func:`save_library` (bit-identical arrays)."""
    import h5py

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path {path!r} is not a file")
    with h5py.File(path, "r") as h5:
        a = h5.attrs
        if a.get("format") != _FORMAT_NAME:
            raise ValueError(f"{path!r} is not a jaxbreak pattern library (format attribute {a.get('format')!r})")
        if int(a["format_version"]) != FORMAT_VERSION:
            raise ValueError(f"{path!r} has format_version {int(a['format_version'])}, this code reads {FORMAT_VERSION}")
        classes = tuple(str(c.decode() if isinstance(c, bytes) else c) for c in a["size_classes"])
        g = h5["shapes"]
        names = list(g["name"].asstr()[()])
        sclass = list(g["size_class"].asstr()[()])
        cidx, level, parent = g["class_index"][()], g["level"][()], g["parent"][()]
        breakable, is_sphere = g["breakable"][()], g["is_sphere"][()]
        radius, volume = g["radius"][()], g["volume"][()]
        inertia, origin, rot = g["inertia_per_density"][()], g["frame_origin"][()], g["frame_rotation"][()]
        voff, verts = g["vertex_offset"][()], g["vertices"][()]
        foff, faces = g["face_offset"][()], g["faces"][()]
        shapes = []
        for k in range(len(names)):
            t = ShapeTemplate(
                name=names[k], is_sphere=bool(is_sphere[k]), radius=float(radius[k]), volume=float(volume[k]),
                inertia_per_density=np.array(inertia[k]), vertices=np.array(verts[voff[k]:voff[k + 1]]),
                faces=np.array(faces[foff[k]:foff[k + 1]]), frame_origin=np.array(origin[k]),
                frame_rotation=np.array(rot[k]), size_class=sclass[k], breakable=bool(breakable[k]))
            shapes.append(LibraryShape(t, int(level[k]), int(parent[k]), int(cidx[k])))
        p = h5["patterns"]
        kinds = list(p["kind"].asstr()[()])
        off = p["fragment_offset"][()]
        fshape, fpos, frot = p["fragment_shape"][()], p["fragment_position"][()], p["fragment_rotation"][()]
        pats = [Pattern(int(p["parent"][q]), int(p["class_index"][q]), kinds[q], int(p["n_seeds"][q]),
                        float(p["seed_ratio"][q]), np.array(fshape[off[q]:off[q + 1]]),
                        np.array(fpos[off[q]:off[q + 1]]), np.array(frot[off[q]:off[q + 1]]))
                for q in range(len(kinds))]
        return PatternLibrary(shapes, pats, classes, str(a["initial_class"]), float(a["density"]),
                              int(a["levels"]), int(a["seed"]), float(a["explosion_offset"]))


# --------------------------------------------------------------------------- picture


def plot_library(library: PatternLibrary, path, *, shape=0, explode: float | None = None,
                 dpi: int = 110, panel_size: float = 3.2) -> str:
    """PNG like the paper's Fig. 2: a shape and its pattern for every finer class.

    One 3-D panel for the shape (default the initial particle) and one per pattern, each
    fragment in its own colour, drawn at its pose plus ``explode`` [m] more along the
    centroid direction (default 10 % of the shape radius, as Fig. 2's +2 mm on 40 mm;
    display only, the library is not changed).  Written atomically.  Returns the path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    k = library.shape_index(shape)
    root = library.shapes[k]
    extra = 0.1 * root.template.radius if explode is None else _finite(explode, "explode")
    pats = [p for p in library.patterns if p.parent == k]
    if not pats:
        raise ValueError(f"shape {root.name!r} has no patterns to plot")
    fig = plt.figure(figsize=(panel_size * (1 + len(pats)), panel_size + 0.4))
    cmap = plt.get_cmap("tab20")
    light = np.array([0.4, -0.5, 0.77])
    light /= np.linalg.norm(light)
    elev, azim = np.radians(20.0), np.radians(-60.0)
    eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    lim = 1.02 * (root.template.radius + max(extra, 0.0) + abs(library.explosion_offset) * library.levels)

    def draw(ax, solids, title):
        polys, colours = [], []
        for n, (verts, faces) in enumerate(solids):
            tri = verts[faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
            front = normal @ eye > 0.0  # convex solids: back faces are hidden anyway
            shade = 0.45 + 0.55 * np.clip(normal[front] @ light, 0.0, 1.0)
            base = np.array(cmap(n % 20)[:3])
            polys.extend(tri[front])
            colours.extend(np.clip(base[None] * shade[:, None], 0, 1))
        # edges in the face colour hide the anti-aliasing seams between triangles
        ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=colours, linewidths=0.3))
        ax.set_xlim(-lim, lim), ax.set_ylim(-lim, lim), ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1), zoom=1.3)
        ax.view_init(elev=20.0, azim=-60.0)
        ax.set_axis_off()
        ax.set_title(title, fontsize=9)

    ax = fig.add_subplot(1, 1 + len(pats), 1, projection="3d")
    mass_g = 1e3 * library.density * root.template.volume
    draw(ax, [(root.template.vertices, root.template.faces)], f"{root.name}\n{root.size_class} mm, {mass_g:.1f} g")
    for n, p in enumerate(pats):
        solids = []
        for f, t, r in zip(p.fragments, p.translations, p.rotations):
            tmpl = library.shapes[int(f)].template
            dist = np.linalg.norm(t)
            shift = extra * t / dist if dist > 0 else np.zeros(3)
            solids.append((t + shift + tmpl.vertices @ r.T, tmpl.faces))
        ax = fig.add_subplot(1, 1 + len(pats), 2 + n, projection="3d")
        draw(ax, solids, f"{library.size_classes[p.class_index]} mm\n{p.n_fragments} fragments ({p.kind})")
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.86, wspace=0.0)
    path, tmp = _atomic_target(path)
    try:
        fig.savefig(tmp, format="png", dpi=dpi)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    finally:
        plt.close(fig)
    return path


# --------------------------------------------------------------------------- CLI hook

DEFAULT_SIZE_CLASSES = "25-40,16-25,10-16,6-10,0-6"


def add_cli_arguments(parser) -> None:
    """Add the ``patterns`` sub-command options to an argparse parser."""
    parser.add_argument("--shape", default="uvsphere",
                        help="uvsphere | sphere (exact sphere, converted to a UV sphere of --resolution) "
                             "| box (cube of edge --diameter) | a convex mesh FILE (default uvsphere)")
    parser.add_argument("--diameter", type=float, default=0.04, help="particle diameter [m] (default 0.04)")
    parser.add_argument("--resolution", type=int, default=18, help="UV sphere resolution (default 18, paper §3.1)")
    parser.add_argument("--name", default=None, help="name of the initial particle (default from the shape)")
    parser.add_argument("--density", type=float, default=1455.0, help="density [kg/m^3] (default 1455, sinter)")
    parser.add_argument("--size-classes", default=DEFAULT_SIZE_CLASSES,
                        help=f"comma-separated size classes in mm, coarse to fine (default {DEFAULT_SIZE_CLASSES})")
    parser.add_argument("--initial-class", default=None, help="class of the initial particle (default the first)")
    parser.add_argument("--levels", type=int, default=1, help="maximum breakage level L (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--offset", type=float, default=0.0, help="explosion offset [m] (default 0)")
    parser.add_argument("--out", default=None, help="write the library to this HDF5 file")
    parser.add_argument("--png", default=None, help="write a Fig. 2-like picture to this PNG file")


def _cli_shape(args) -> tuple[ShapeTemplate, int | None]:
    d = _positive(args.diameter, "--diameter")
    extra = {} if args.name is None else {"name": args.name}
    if args.shape == "uvsphere":
        return uv_sphere(d, args.resolution, **extra), None
    if args.shape == "sphere":
        return sphere(d, **extra), args.resolution
    if args.shape == "box":
        return box([d, d, d], **extra), None
    if not os.path.isfile(args.shape):
        raise ValueError(f"--shape must be uvsphere, sphere, box or an existing mesh file, got {args.shape!r}")
    return from_mesh(args.shape, **extra), None


def run_cli(args) -> dict:
    """Run the ``patterns`` sub-command; returns a JSON-friendly summary dict."""
    start = time.perf_counter()
    parent, sphere_resolution = _cli_shape(args)
    lib = build_library(parent, density=args.density, size_classes=args.size_classes,
                        initial_class=args.initial_class, levels=args.levels, seed=args.seed,
                        explosion_offset=args.offset, sphere_resolution=sphere_resolution)
    built = time.perf_counter() - start
    root_pats = [p for p in lib.patterns if p.parent == 0]
    first = root_pats[0]
    summary = {
        "parent": lib.shapes[0].name,
        "parent_mass_kg": lib.density * lib.shapes[0].template.volume,
        "size_classes": list(lib.size_classes),
        "levels": lib.levels,
        "n_shapes": len(lib.shapes),
        "n_breakable": lib.n_breakable,
        "fragments_per_class": {lib.size_classes[p.class_index]: p.n_fragments for p in root_pats},
        "seeds_eq1": {lib.size_classes[p.class_index]: p.seed_ratio for p in root_pats},
        "correlations_eq3": force_velocity_correlations(first.n_seeds, lib.levels),
        "build_s": built,
        "out": None,
        "png": None,
    }
    if args.out:
        summary["out"] = save_library(lib, args.out)
    if args.png:
        summary["png"] = plot_library(lib, args.png)
    return summary


# --------------------------------------------------------------------------- validation


def _positive(value, name: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def _finite(value, name: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return value


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_polyhedron(template, name: str) -> None:
    if not isinstance(template, ShapeTemplate):
        raise ValueError(f"{name} must be a ShapeTemplate, got {type(template).__name__}")
    if template.is_sphere or len(template.vertices) < 4:
        raise ValueError(
            f"{name} {template.name!r} is an exact sphere (or has no vertices): Voronoi tessellation needs a "
            "convex polyhedron; use jaxbreak.shapes.uv_sphere(diameter, resolution=18)")
