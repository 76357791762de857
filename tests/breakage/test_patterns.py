"""Tests of the Voronoi breakage-pattern library (jaxbreak.patterns).

Geometry is checked against independent references computed here from the raw vertices:
half-space tests use scipy ConvexHull equations, volumes / centroids / inertia use an
own tetrahedral decomposition (not trimesh, which the shapes module uses).  Tolerances:
the cells are exact intersections of half-spaces, so everything agrees to float64
round-off (~1e-15 relative); 1e-9 leaves a wide margin without hiding a real error (a
missing or misplaced fragment changes the sums by >= 1e-3).
"""
import argparse
import math
import os

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from jaxbreak.breakage import library as L
from jaxbreak.breakage import library_file as LF
from jaxbreak.breakage import voronoi as V
from jaxbreak.cli import patterns as CP
from jaxbreak.core import quaternion as quat
from jaxbreak.core import size_classes as SC
from jaxbreak.io import plots
from jaxbreak.world.shapes import box, random_convex, sphere, uv_sphere

SINTER_CLASSES = ["25-40", "16-25", "10-16", "6-10", "0-6"]
RHO = 1455.0  # sinter [kg/m^3]


# --------------------------------------------------------------------------- references


def mass_moments(vertices):
    """Volume, centroid and second moment  ∫ x x^T dV  of the convex hull of ``vertices``.

    Tetrahedra from an interior apex to each hull triangle; for a tetrahedron with
    vertices p0..p3:  ∫ x x^T dV = V/20 (Σ p_i p_i^T + (Σ p_i)(Σ p_i)^T).
    """
    v = np.asarray(vertices, np.float64)
    hull = ConvexHull(v)
    apex = v[hull.vertices].mean(axis=0)
    tri = v[hull.simplices]  # (T, 3, 3)
    p = np.concatenate([np.broadcast_to(apex, (len(tri), 1, 3)), tri], axis=1)  # (T, 4, 3)
    vol = np.abs(np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))) / 6.0
    total = vol.sum()
    centroid = (vol[:, None] * p.mean(axis=1)).sum(axis=0) / total
    s = p.sum(axis=1)
    second = (vol[:, None, None] / 20.0 * (np.einsum("tki,tkj->tij", p, p) + np.einsum("ti,tj->tij", s, s))).sum(axis=0)
    return total, centroid, second


def inertia_from_second(second):
    return np.trace(second) * np.eye(3) - second


def quat_to_matrix(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def expected_seeds(parent_volume, label):
    """Eq. (1) with the corrected orientation s = round(m0 / m_fraction), from scratch."""
    lo, hi = (float(t) for t in label.split("-"))
    d_mm = hi if lo == 0 else 0.5 * (lo + hi)
    m0 = RHO * parent_volume
    m_fraction = RHO * math.pi / 6.0 * (d_mm * 1e-3) ** 3
    return int(math.floor(m0 / m_fraction + 0.5))


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sinter():
    """The paper's Fig. 2 case: 40 mm UV sphere (res 18) of sinter, default classes, L = 1."""
    return L.build_library(uv_sphere(0.04, 18), density=RHO, size_classes=SINTER_CLASSES)


@pytest.fixture(scope="module")
def lib50():
    """A 50 mm particle with three classes and two breakage levels (paper Fig. 6, shortened)."""
    return L.build_library(uv_sphere(0.05, 18, name="P"), density=RHO,
                           size_classes=["40-50", "25-40", "16-25"], levels=2, seed=3)


@pytest.fixture(scope="module")
def lib50_l3():
    return L.build_library(uv_sphere(0.05, 12, name="P"), density=RHO,
                           size_classes=["40-50", "25-40", "16-25", "10-16"], levels=3, seed=5)


def check_tiling(lib, pattern, parent_template, *, n_points=1500, seed=0):
    """All invariants of a pattern without explosion offset tiling its parent."""
    size = 2.0 * parent_template.radius
    planes = ConvexHull(parent_template.vertices).equations
    pv, pc, psecond = mass_moments(parent_template.vertices)
    assert np.allclose(pc, 0.0, atol=1e-12 * size)  # the body frame is centred
    frag_verts = lib.fragment_vertices(pattern)
    vol_sum, first_sum, second_sum = 0.0, np.zeros(3), np.zeros((3, 3))
    frag_planes = []
    for f, t, r, v in zip(pattern.fragments, pattern.translations, pattern.rotations, frag_verts):
        tmpl = lib.shapes[int(f)].template
        # convex: the vertex set is its own hull and the template's volume is the hull's
        hull = ConvexHull(v)
        assert len(hull.vertices) == len(v)
        fv, fc, fsecond = mass_moments(v)
        assert fv == pytest.approx(tmpl.volume, rel=1e-9)
        # inside the parent
        assert np.max(v @ planes[:, :3].T + planes[:, 3]) <= 1e-9 * size
        # the pose moves the fragment's principal inertia onto the independent one
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
        moved = r @ np.diag(tmpl.inertia_per_density) @ r.T + tmpl.volume * (t @ t * np.eye(3) - np.outer(t, t))
        scale = np.abs(inertia_from_second(fsecond)).max()
        assert np.allclose(moved, inertia_from_second(fsecond), rtol=0, atol=1e-9 * scale)
        assert np.allclose(fc, t, atol=1e-12 * size)  # no offset: the pose is the centroid
        vol_sum += fv
        first_sum += fv * fc
        second_sum += fsecond
        frag_planes.append(hull.equations)
    assert vol_sum == pytest.approx(pv, rel=1e-9)
    assert np.allclose(first_sum / vol_sum, 0.0, atol=1e-9 * size)
    assert np.allclose(inertia_from_second(second_sum), np.diag(parent_template.inertia_per_density),
                       rtol=0, atol=1e-9 * parent_template.inertia_per_density.max())
    # random points of the parent lie in exactly one fragment
    rng = np.random.default_rng(seed)
    lo, hi = parent_template.vertices.min(0), parent_template.vertices.max(0)
    x = rng.uniform(lo, hi, size=(4 * n_points, 3))
    x = x[np.all(x @ planes[:, :3].T + planes[:, 3] < 0, axis=1)][:n_points]
    eps = 1e-12 * size
    loose = np.zeros(len(x), int)
    strict = np.zeros(len(x), int)
    for eq in frag_planes:
        d = (x @ eq[:, :3].T + eq[:, 3]).max(axis=1)
        loose += d <= eps
        strict += d < -eps
    assert np.all(loose >= 1), "a point of the parent is in no fragment"
    assert np.all(strict <= 1), "a point of the parent is in two fragments"


# --------------------------------------------------------------------------- size classes, Eq. 1, Eq. 3


def test_size_class_parsing_and_mean_mass():
    assert SC.parse_size_class("25-40") == pytest.approx((0.025, 0.040))
    assert SC.parse_size_class("0-6") == pytest.approx((0.0, 0.006))
    assert SC.parse_size_class("<6") == pytest.approx((0.0, 0.006))
    assert SC.class_mean_diameter("16-25") == pytest.approx(0.0205)
    assert SC.class_mean_diameter("0-6") == pytest.approx(0.006)  # fines as 6 mm fragments
    assert SC.class_mean_mass("10-16", 2000.0) == pytest.approx(2000.0 * math.pi / 6 * 0.013**3)
    for bad in ["25", "40-25", "6-6", "a-b", "-3-4", "", 25]:
        with pytest.raises(ValueError, match="size class"):
            SC.parse_size_class(bad)
    with pytest.raises(ValueError, match="density"):
        SC.class_mean_mass("10-16", 0.0)


def test_eq1_seed_counts_default_sinter(sinter):
    parent = sinter.shapes[0].template
    volume = ConvexHull(uv_sphere(0.04, 18).vertices).volume
    assert parent.volume == pytest.approx(volume, rel=1e-12)
    assert RHO * volume == pytest.approx(0.0481, abs=5e-4)  # the paper's "47 g" particle
    counts = {}
    for label in SINTER_CLASSES[1:]:
        p = sinter.pattern(0, label)
        assert p.kind == "voronoi"
        assert p.n_fragments == p.n_seeds == expected_seeds(volume, label)
        counts[label] = p.n_fragments
    assert counts == {"16-25": 7, "10-16": 29, "6-10": 123, "0-6": 292}
    # a shape that is not breakable, and a class not finer than the parent, has no pattern
    assert not sinter.has_pattern(0, "25-40")
    assert sinter.n_breakable == 1 == V.force_velocity_correlations(7, 1)


def test_eq3_force_velocity_correlations():
    assert V.force_velocity_correlations(2, 1) == 1
    assert V.force_velocity_correlations(2, 2) == 3
    assert V.force_velocity_correlations(2, 3) == 7  # Fig. 6: 1 + 2 + 4
    assert V.force_velocity_correlations(5, 4) == 5 + 25 + 125 + 1
    for s, lv in [(0, 2), (2, 0), (2.5, 2), (True, 2)]:
        with pytest.raises(ValueError):
            V.force_velocity_correlations(s, lv)


# --------------------------------------------------------------------------- tessellation


def test_default_sinter_patterns_tile_the_parent(sinter):
    parent = sinter.shapes[0].template
    for label in SINTER_CLASSES[1:]:
        p = sinter.pattern(0, label)
        check_tiling(sinter, p, parent, n_points=800)
        for f in p.fragments:
            s = sinter.shapes[int(f)]
            assert s.size_class == label and s.level == 2 and s.parent == 0 and not s.breakable


@pytest.mark.parametrize("parent", [box([0.03, 0.02, 0.015], name="brick"),
                                    random_convex(40, 0.04, seed=7, name="rock")], ids=["box", "random"])
def test_tessellate_other_convex_parents(parent):
    seeds = V.sample_seeds(parent, 17, np.random.default_rng(1))
    frags = V.tessellate(parent, seeds, size_class="x")
    lib = L.PatternLibrary([L.LibraryShape(parent, 1, -1, 0)] + [L.LibraryShape(f.template, 2, 0, 1) for f in frags],
                           [L.Pattern(0, 1, "voronoi", 17, 17.0, np.arange(1, 18),
                                      np.stack([f.translation for f in frags]), np.stack([f.rotation for f in frags]))],
                           ("a", "b"), "a", 1.0, 1, 0, 0.0)
    check_tiling(lib, lib.patterns[0], parent)
    assert [f.template.name for f in frags] == [f"{parent.name}_voronoi_{x}" for x in range(17)]
    # each fragment's cell contains its own seed (it is the seed's Voronoi cell)
    for s, v in zip(seeds, lib.fragment_vertices(lib.patterns[0])):
        eq = ConvexHull(v).equations
        assert np.max(eq[:, :3] @ s + eq[:, 3]) < 0


def test_seed_sampling_is_strictly_inside_and_distinct():
    parent = box([0.02, 0.02, 0.02])
    seeds = V.sample_seeds(parent, 500, np.random.default_rng(0))
    assert seeds.shape == (500, 3)
    assert np.all(np.abs(seeds) < 0.01 - V.SEED_TOLERANCE * 2 * parent.radius)
    d = np.linalg.norm(seeds[:, None] - seeds[None], axis=-1) + np.eye(500)
    assert d.min() > V.SEED_TOLERANCE * 2 * parent.radius
    # roughly uniform: each octant gets 1/8 of the seeds (binomial sd ~ 7.4)
    octant = (seeds > 0) @ np.array([1, 2, 4])
    assert np.all(np.abs(np.bincount(octant, minlength=8) - 62.5) < 30)


def test_degenerate_seeds_are_refused_clearly():
    parent = box([0.02, 0.02, 0.02])
    with pytest.raises(ValueError, match=r"seeds\[0\] and seeds\[2\] coincide"):
        V.voronoi_cells(parent, [[0, 0, 0], [0.003, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match=r"seeds\[1\] is not strictly inside"):
        V.voronoi_cells(parent, [[0, 0, 0], [0.01, 0.0, 0.0]])  # on a face
    with pytest.raises(ValueError, match=r"seeds\[1\] is not strictly inside"):
        V.voronoi_cells(parent, [[0, 0, 0], [0.01, 0.01, 0.01]])  # a vertex
    with pytest.raises(ValueError, match=r"seeds\[0\] is not strictly inside"):
        V.voronoi_cells(parent, [[0.02, 0, 0], [0, 0, 0]])  # outside
    with pytest.raises(ValueError, match="seeds must be an"):
        V.voronoi_cells(parent, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        V.voronoi_cells(parent, [[np.nan, 0, 0]])
    with pytest.raises(ValueError, match="exact sphere"):
        V.voronoi_cells(sphere(0.02), [[0, 0, 0]])


def test_nearly_degenerate_seeds_still_tile_exactly():
    """Legal but extreme seeds: 1e-5 x size apart, and 2e-6 x size under a face."""
    parent = box([0.02, 0.02, 0.02])
    size = 2 * parent.radius
    seeds = np.array([[0.0, 0.0, 0.0], [1e-5 * size, 0, 0], [0.003, 0.004, 0.01 - 2e-6 * size],
                      [-0.005, 0.002, 0.001], [0.002, -0.006, -0.004]])
    frags = V.tessellate(parent, seeds)
    total = sum(mass_moments(f.translation + f.template.vertices @ f.rotation.T)[0] for f in frags)
    assert total == pytest.approx(0.02**3, rel=1e-9)


def test_single_seed_and_s_equal_one_give_a_copy():
    parent = uv_sphere(0.05, 12, name="P")
    one = V.tessellate(parent, [[0.001, 0.0, 0.0]], size_class="c", explosion_offset=0.003)
    assert len(one) == 1
    assert np.array_equal(one[0].template.vertices, parent.vertices)
    assert np.array_equal(one[0].translation, np.zeros(3)) and np.array_equal(one[0].rotation, np.eye(3))
    # 50 mm into "40-50": m0 / m_fraction = 1.35 -> s = 1 -> a relabelled copy (documented)
    lib = L.build_library(parent, density=RHO, size_classes=["50-63", "40-50", "25-40"], levels=2)
    copy = lib.pattern(0, "40-50")
    assert copy.kind == "copy" and copy.n_fragments == 1 and copy.n_seeds == 1
    assert copy.seed_ratio == pytest.approx(parent.volume / (math.pi / 6 * 0.045**3))
    frag = lib.shapes[int(copy.fragments[0])]
    assert frag.name == "40-50_P_voronoi_0" and frag.size_class == "40-50" and frag.level == 2 and frag.breakable
    assert np.array_equal(frag.template.vertices, parent.vertices)
    assert np.array_equal(copy.translations[0], np.zeros(3)) and np.array_equal(copy.rotations[0], np.eye(3))
    # the copy breaks on at level 2, and the root's compound pattern is exactly the copy's
    inner, outer = lib.pattern(frag.name, "25-40"), lib.pattern(0, "25-40")
    assert inner.kind == "voronoi" and outer.kind == "compound"
    assert np.array_equal(inner.fragments, outer.fragments)
    assert np.allclose(inner.translations, outer.translations, rtol=0, atol=1e-15)


# --------------------------------------------------------------------------- explosion offset


def test_explosion_offset_moves_fragments_along_the_centroid_direction():
    parent = uv_sphere(0.04, 12)
    kw = dict(density=RHO, size_classes=["25-40", "16-25", "10-16"], seed=11)
    plain = L.build_library(parent, **kw)
    for d in (0.002, -0.001):
        off = L.build_library(parent, explosion_offset=d, **kw)
        assert off.explosion_offset == d
        for pa, pb in zip(plain.patterns, off.patterns):
            assert np.array_equal(pa.fragments, pb.fragments)
            for f in pa.fragments:  # the fragment shapes themselves are not changed
                assert np.array_equal(plain.shapes[f].template.vertices, off.shapes[f].template.vertices)
            c = pa.translations
            unit = c / np.linalg.norm(c, axis=1, keepdims=True)
            assert np.allclose(pb.translations, c + d * unit, rtol=0, atol=1e-15)
            assert np.allclose(np.linalg.norm(pb.translations - c, axis=1), abs(d), rtol=1e-12)
            assert np.array_equal(pa.rotations, pb.rotations)
    # positive offset: every fragment centroid moves away from the parent centre
    assert np.all(np.linalg.norm(off.patterns[0].translations, axis=1) < np.linalg.norm(plain.patterns[0].translations, axis=1))


# --------------------------------------------------------------------------- multiple breakage


def _two_step(lib, k, j_mid, j_end):
    """Fragments reached from shape k via j_mid then j_end: {shape index: vertices in k's frame}."""
    out = {}
    step = lib.pattern(k, j_mid)
    for c, t1, r1 in zip(step.fragments, step.translations, step.rotations):
        sub = lib.pattern(int(c), j_end)
        for g, t2, r2 in zip(sub.fragments, sub.translations, sub.rotations):
            v = lib.shapes[int(g)].template.vertices
            out[int(g)] = t1 + (t2 + v @ r2.T) @ r1.T
    return out


def test_compound_pattern_equals_two_step_route(lib50):
    size = 2 * lib50.shapes[0].template.radius
    root_to_mid = lib50.pattern(0, "25-40")
    compound = lib50.pattern(0, "16-25")
    assert root_to_mid.kind == "voronoi" and compound.kind == "compound"
    route = _two_step(lib50, 0, "25-40", "16-25")
    direct = {int(f): v for f, v in zip(compound.fragments, lib50.fragment_vertices(compound))}
    assert sorted(route) == sorted(direct)
    for g in route:
        assert np.allclose(route[g], direct[g], rtol=0, atol=1e-9 * size)
    check_tiling(lib50, compound, lib50.shapes[0].template)
    # the level-2 fragments tile their own parents too
    for c in root_to_mid.fragments:
        check_tiling(lib50, lib50.pattern(int(c), "16-25"), lib50.shapes[int(c)].template, n_points=300)


def test_multiple_breakage_names_levels_and_eq3(lib50):
    s1 = lib50.pattern(0, "25-40").n_seeds
    assert s1 == expected_seeds(lib50.shapes[0].template.volume, "25-40")
    names = lib50.names
    assert len(set(names)) == len(names)
    for x, c in enumerate(lib50.pattern(0, "25-40").fragments):
        mid = lib50.shapes[int(c)]
        assert mid.name == f"25-40_P_voronoi_{x}" and mid.level == 2 and mid.breakable and mid.parent == 0
        sub = lib50.pattern(int(c), "16-25")
        assert sub.kind == ("copy" if sub.n_seeds == 1 else "voronoi")  # small fragments may give s = 1
        # Eq. 1 with the fragment's own mass
        assert sub.n_seeds == expected_seeds(mid.template.volume, "16-25")
        for y, g in enumerate(sub.fragments):
            leaf = lib50.shapes[int(g)]
            assert leaf.name == f"16-25_P_voronoi_{x}_voronoi_{y}"
            assert leaf.level == 3 and not leaf.breakable and leaf.parent == int(c) and leaf.size_class == "16-25"
    # Eq. 3: one correlation per breakable shape; L = 2 -> s + 1
    assert lib50.n_breakable == V.force_velocity_correlations(s1, 2) == s1 + 1


def test_three_levels_compound_of_compound(lib50_l3):
    lib = lib50_l3
    size = 2 * lib.shapes[0].template.radius
    assert [lib.pattern(0, j).kind for j in (1, 2, 3)] == ["voronoi", "compound", "compound"]
    # root -> 10-16 equals the three-step route 25-40 -> 16-25 -> 10-16
    route = {}
    step = lib.pattern(0, 1)
    for c, t1, r1 in zip(step.fragments, step.translations, step.rotations):
        for g, v in _two_step(lib, int(c), 2, 3).items():
            route[g] = t1 + v @ r1.T
    final = lib.pattern(0, 3)
    got = {int(f): v for f, v in zip(final.fragments, lib.fragment_vertices(final))}
    assert sorted(route) == sorted(got)
    assert all(np.allclose(route[g], got[g], rtol=0, atol=1e-9 * size) for g in route)
    check_tiling(lib, final, lib.shapes[0].template, n_points=500)
    # level-2 shapes (class 25-40, l = 2 < L) have a compound pattern to 10-16; level-3
    # shapes (class 16-25, l = L) break directly; level-4 shapes are not breakable
    for s_idx, s in enumerate(lib.shapes):
        assert s.breakable == (s.level <= 3 and s.class_index < 3)
        if s.level == 2:
            assert lib.pattern(s_idx, 3).kind == "compound"
        if s.level == 3:
            assert lib.pattern(s_idx, 3).kind in ("voronoi", "copy")
    # breakable shapes: 1 + s1 + sum of the level-2 shapes' s (Eq. 3 with varying s)
    s1 = lib.pattern(0, 1).n_seeds
    s2 = sum(lib.pattern(int(c), 2).n_seeds for c in lib.pattern(0, 1).fragments)
    assert lib.n_breakable == 1 + s1 + s2
    assert max(s.level for s in lib.shapes) == 4


def test_patterns_are_deterministic_and_do_not_depend_on_levels(lib50):
    again = L.build_library(uv_sphere(0.05, 18, name="P"), density=RHO,
                            size_classes=["40-50", "25-40", "16-25"], levels=2, seed=3)
    for a, b in zip(lib50.patterns, again.patterns):
        assert np.array_equal(a.fragments, b.fragments) and np.array_equal(a.translations, b.translations)
    assert all(np.array_equal(a.template.vertices, b.template.vertices) for a, b in zip(lib50.shapes, again.shapes))
    one_level = L.build_library(uv_sphere(0.05, 18, name="P"), density=RHO,
                                size_classes=["40-50", "25-40", "16-25"], levels=1, seed=3)
    assert np.array_equal(one_level.pattern(0, 1).translations, lib50.pattern(0, 1).translations)
    assert one_level.pattern(0, 2).kind == "voronoi" and one_level.n_breakable == 1
    other = L.build_library(uv_sphere(0.05, 18, name="P"), density=RHO,
                            size_classes=["40-50", "25-40", "16-25"], levels=1, seed=4)
    assert not np.allclose(other.pattern(0, 1).translations[0], one_level.pattern(0, 1).translations[0])


# --------------------------------------------------------------------------- inputs


def test_sphere_parent_is_refused_or_converted():
    with pytest.raises(ValueError, match="exact sphere"):
        L.build_library(sphere(0.04), density=RHO, size_classes=SINTER_CLASSES[:3])
    lib = L.build_library(sphere(0.04, name="ball"), density=RHO, size_classes=SINTER_CLASSES[:2],
                          sphere_resolution=18)
    assert lib.shapes[0].name == "ball"
    assert np.array_equal(lib.shapes[0].template.vertices, uv_sphere(0.04, 18).vertices)


@pytest.mark.parametrize("kwargs, match", [
    (dict(density=0.0), "density"),
    (dict(density=-1.0), "density"),
    (dict(density=float("nan")), "density"),
    (dict(initial_class="50-63"), "initial_class"),
    (dict(initial_class="0-6"), "initial_class"),
    (dict(size_classes=["16-25", "25-40", "0-6"]), "coarse to fine"),
    (dict(size_classes=["25-40", "20-30"]), "coarse to fine"),
    (dict(size_classes=["25-40", "25-40"]), "size_classes"),
    (dict(size_classes=["25-40"]), "size_classes"),
    (dict(size_classes=["25-40", "ten"]), "size_classes"),
    (dict(levels=0), "levels"),
    (dict(levels=1.5), "levels"),
    (dict(seed=-1), "seed"),
    (dict(explosion_offset=float("inf")), "explosion_offset"),
    (dict(size_classes=["25-40", "0-0.5"]), "max_fragments"),
])
def test_bad_inputs_raise_value_error_naming_the_parameter(kwargs, match):
    args = dict(density=RHO, size_classes=SINTER_CLASSES)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        L.build_library(uv_sphere(0.04, 8), **args)


def test_parent_must_be_a_template():
    with pytest.raises(ValueError, match="parent"):
        L.build_library(np.zeros((8, 3)), density=RHO, size_classes=SINTER_CLASSES)


# --------------------------------------------------------------------------- device tables


def test_device_tables(lib50):
    tab = L.to_device_tables(lib50)
    S, J = len(lib50.shapes), 3
    fmax = max(p.n_fragments for p in lib50.patterns)
    assert tab["n_fragments"].shape == (S, J) and tab["n_fragments"].dtype == np.int32
    assert tab["fragment_shape"].shape == (S, J, fmax) and tab["fragment_shape"].dtype == np.int32
    assert tab["fragment_position"].shape == (S, J, fmax, 3)
    assert tab["fragment_orientation"].shape == (S, J, fmax, 4)
    assert tab["shape_class"].dtype == np.int32 and tab["shape_level"].dtype == np.int32
    assert tab["breakable"].dtype == bool
    assert list(tab["n_fragments"][0]) == [0, lib50.pattern(0, 1).n_fragments, lib50.pattern(0, 2).n_fragments]
    for k, s in enumerate(lib50.shapes):
        assert tab["breakable"][k] == s.breakable and tab["shape_level"][k] == s.level
        if not s.breakable:
            assert np.all(tab["n_fragments"][k] == 0) and np.all(tab["fragment_shape"][k] == -1)
    assert list(tab["shape_class"]) == [["40-50", "25-40", "16-25"].index(s.size_class) for s in lib50.shapes]
    for p in lib50.patterns:
        n = p.n_fragments
        assert np.array_equal(tab["fragment_shape"][p.parent, p.class_index, :n], p.fragments)
        assert np.all(tab["fragment_shape"][p.parent, p.class_index, n:] == -1)
        assert np.array_equal(tab["fragment_position"][p.parent, p.class_index, :n], p.translations)
        assert np.all(tab["fragment_position"][p.parent, p.class_index, n:] == 0)
        q = tab["fragment_orientation"][p.parent, p.class_index]
        assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
        assert np.all(q[:n, 0] >= 0) and np.all(q[n:] == [1, 0, 0, 0])
        for qq, r in zip(q[:n], p.rotations):
            assert np.allclose(quat_to_matrix(qq), r, atol=1e-13)


def test_rotation_to_quaternion_all_branches():
    rng = np.random.default_rng(0)
    mats = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for _ in range(50):
        q = rng.normal(size=4)
        mats.append(quat_to_matrix(q / np.linalg.norm(q)))
    for m in mats:
        q = quat.from_matrix_np(m)
        assert np.linalg.norm(q) == pytest.approx(1.0) and q[0] >= 0
        assert np.allclose(quat_to_matrix(q), m, atol=1e-13)
    with pytest.raises(ValueError, match="rotation"):
        quat.from_matrix_np(np.eye(2))


# --------------------------------------------------------------------------- HDF5, picture, CLI


def test_hdf5_round_trip_is_identical(lib50, tmp_path):
    path = tmp_path / "lib.h5"
    path.write_bytes(b"old content")  # replaced atomically
    assert LF.save_library(lib50, path) == os.fspath(path)
    assert os.listdir(tmp_path) == ["lib.h5"]  # no temporary left behind
    back = LF.load_library(path)
    for attr in ("size_classes", "initial_class", "density", "levels", "seed", "explosion_offset"):
        assert getattr(back, attr) == getattr(lib50, attr)
    assert len(back.shapes) == len(lib50.shapes)
    for a, b in zip(lib50.shapes, back.shapes):
        assert (a.name, a.size_class, a.level, a.parent, a.class_index, a.breakable) == \
               (b.name, b.size_class, b.level, b.parent, b.class_index, b.breakable)
        ta, tb = a.template, b.template
        for f in ("vertices", "faces", "inertia_per_density", "frame_origin", "frame_rotation"):
            assert np.array_equal(getattr(ta, f), getattr(tb, f)), f
        assert (ta.volume, ta.radius, ta.is_sphere) == (tb.volume, tb.radius, tb.is_sphere)
    assert len(back.patterns) == len(lib50.patterns)
    for a, b in zip(lib50.patterns, back.patterns):
        assert (a.parent, a.class_index, a.kind, a.n_seeds, a.seed_ratio) == (b.parent, b.class_index, b.kind, b.n_seeds, b.seed_ratio)
        assert np.array_equal(a.fragments, b.fragments)
        assert np.array_equal(a.translations, b.translations) and np.array_equal(a.rotations, b.rotations)
    ta, tb = L.to_device_tables(lib50), L.to_device_tables(back)
    assert all(np.array_equal(ta[k], tb[k]) for k in ta)
    import h5py

    with h5py.File(path, "r") as h5:  # documented extras: masses and quaternions
        assert np.allclose(h5["shapes/mass"][()], RHO * h5["shapes/volume"][()], rtol=1e-15)
        assert h5["patterns/fragment_quaternion"].shape == (sum(p.n_fragments for p in lib50.patterns), 4)
        assert h5.attrs["format_version"] == LF.FORMAT_VERSION


def test_load_library_refuses_other_files(tmp_path):
    import h5py

    with pytest.raises(ValueError, match="not a file"):
        LF.load_library(tmp_path / "missing.h5")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as h5:
        h5.attrs["format"] = "something else"
    with pytest.raises(ValueError, match="not a jaxbreak pattern library"):
        LF.load_library(other)
    with pytest.raises(ValueError, match="folder"):
        LF.save_library(L.build_library(box([0.02] * 3), density=RHO, size_classes=["16-25", "10-16"]),
                       tmp_path / "no" / "such" / "dir.h5")


def test_plot_library_writes_a_png(tmp_path):
    lib = L.build_library(box([0.02] * 3, name="cube"), density=RHO, size_classes=["16-25", "10-16", "6-10"],
                          explosion_offset=0.001)
    path = plots.plot_library(lib, tmp_path / "fig2.png")
    with open(path, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    assert os.listdir(tmp_path) == ["fig2.png"]
    with pytest.raises(ValueError, match="no patterns"):
        plots.plot_library(lib, tmp_path / "x.png", shape=1)


def test_cli_hook(tmp_path):
    parser = argparse.ArgumentParser()
    CP.add_cli_arguments(parser)
    args = parser.parse_args(["--shape", "box", "--diameter", "0.02", "--size-classes", "16-25,10-16,6-10",
                              "--levels", "2", "--seed", "2", "--out", str(tmp_path / "lib.h5"),
                              "--png", str(tmp_path / "lib.png")])
    summary = CP.run_cli(args)
    lib = LF.load_library(summary["out"])
    assert summary["n_shapes"] == len(lib.shapes)
    assert summary["n_breakable"] == lib.n_breakable
    s1 = lib.pattern(0, "10-16").n_seeds
    assert summary["fragments_per_class"] == {"10-16": s1, "6-10": lib.pattern(0, "6-10").n_fragments}
    assert summary["correlations_eq3"] == s1 + 1 == lib.n_breakable
    assert os.path.isfile(summary["png"])
    args = parser.parse_args(["--shape", "sphere", "--diameter", "0.03", "--resolution", "10",
                              "--size-classes", "25-40,16-25"])
    assert CP.run_cli(args)["out"] is None
    with pytest.raises(ValueError, match="--shape"):
        CP.run_cli(parser.parse_args(["--shape", str(tmp_path / "nope.stl")]))
    with pytest.raises(ValueError, match="--diameter"):
        CP.run_cli(parser.parse_args(["--diameter", "-1"]))
