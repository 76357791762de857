"""The multi-level breakage-pattern library (host side, paper §3.1 and §4).

Every breakable shape is tessellated *before* the simulation into one pattern per finer
size class (Fig. 2); with several levels the fragments are themselves breakable shapes
with patterns of their own (compound patterns, Eq. 3).  At a breakage event the compiled
step only swaps the particle for the fragments of the drawn pattern, from the padded
tables of :func:`to_device_tables`.

SI units: lengths [m], masses [kg], densities [kg/m^3]; size-class labels in mm, coarse
to fine (index 0 the coarsest).  The file format is :mod:`jaxbreak.breakage.library_file`.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from jaxbreak.breakage.voronoi import Fragment, _check_polyhedron, number_of_seeds, sample_seeds, tessellate
from jaxbreak.core import quaternion as quat
from jaxbreak.core.size_classes import check_size_classes
from jaxbreak.core.validation import finite_number as _finite
from jaxbreak.core.validation import positive_int as _positive_int
from jaxbreak.core.validation import positive_number as _positive
from jaxbreak.world.shapes import ShapeTemplate, uv_sphere

__all__ = ["LibraryShape", "Pattern", "PatternLibrary", "build_library", "merge_libraries", "initial_shapes", "to_device_tables"]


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
        return np.stack([quat.from_matrix_np(r) for r in self.rotations]) if len(self.rotations) else np.zeros((0, 4))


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


#: bound of |explosion_offset| as a fraction of the initial particle's radius (paper Fig. 2:
#: +2 mm on a 40 mm particle is 0.1); beyond it fragments start far from where they broke
MAX_OFFSET_FRACTION = 0.5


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
    labels = check_size_classes(size_classes, min_classes=2)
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
    if abs(offset) > MAX_OFFSET_FRACTION * parent.radius:
        raise ValueError(
            f"explosion_offset must be at most {MAX_OFFSET_FRACTION:g} x the particle radius "
            f"({MAX_OFFSET_FRACTION * parent.radius:.4g} m for {parent.name!r}) in magnitude, got {offset!r} m")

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


def merge_libraries(libraries: Sequence[PatternLibrary]) -> PatternLibrary:
    """One library of several initial particles (a particle mix): the shapes of
    ``libraries[0]``, then those of ``libraries[1]``, ... (shape and fragment indices of
    library k offset by the shapes before it), the patterns likewise.  The libraries must
    share size classes, density and levels; each keeps its own initial class (the merged
    ``initial_class`` is the first library's, the coarsest).  The initial particle of
    library k is shape ``sum(len(l.shapes) for l in libraries[:k])``
    (:func:`initial_shapes`).  Shape names must be unique (give the parents distinct names).
    """
    libraries = list(libraries)
    if not libraries:
        raise ValueError("libraries must hold at least one PatternLibrary")
    if len(libraries) == 1:
        return libraries[0]
    first = libraries[0]
    for k, lib in enumerate(libraries[1:], 1):
        if tuple(lib.size_classes) != tuple(first.size_classes):
            raise ValueError(f"libraries[{k}] has size classes {list(lib.size_classes)}, libraries[0] "
                             f"{list(first.size_classes)}: a mix needs one set of classes")
        if lib.density != first.density or lib.levels != first.levels:
            raise ValueError(f"libraries[{k}] differs from libraries[0] in density or levels")
    shapes, patterns, base = [], [], 0
    for lib in libraries:
        for s in lib.shapes:
            shapes.append(dataclasses.replace(s, parent=s.parent + base if s.parent >= 0 else -1))
        for p in lib.patterns:
            patterns.append(dataclasses.replace(p, parent=p.parent + base, fragments=np.asarray(p.fragments) + base))
        base += len(lib.shapes)
    names = [s.name for s in shapes]
    if len(set(names)) != len(names):
        raise ValueError("libraries: shape names repeat across the libraries (name the initial particles apart)")
    return PatternLibrary(shapes, patterns, tuple(first.size_classes), first.initial_class, first.density,
                          first.levels, first.seed, first.explosion_offset)


def initial_shapes(library: PatternLibrary) -> list[int]:
    """Indices of the initial particles (parent -1) of a (merged) library."""
    return [k for k, s in enumerate(library.shapes) if s.parent < 0]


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


