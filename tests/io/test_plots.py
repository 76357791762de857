"""The 3-D snapshot (jaxbreak.io.plots.snapshot3d_png): what it draws, checked as data
against the geometry (closed, outward surfaces inside each particle's circumscribed sphere,
the plate clipped to the drawn box), and the picture written atomically."""
import os

import numpy as np

from jaxbreak.io.geometry import SceneGeometry, ShapeGeometry, WallGeometry
from jaxbreak.io.plots import (impact_spectra_png, snapshot3d_png, snapshot3d_polygons, wall_map_png,
                               wall_values_by_triangle)
from jaxbreak.world.shapes import uv_sphere


def _geometry():
    uv = uv_sphere(0.04, 8)
    shapes = (ShapeGeometry("ball", True, 0.01, 4 / 3 * np.pi * 1e-6, np.zeros((0, 3)), np.zeros((0, 3), int),
                            size_class="0-16"),
              ShapeGeometry("uv", False, float(uv.radius), float(uv.volume), np.asarray(uv.vertices, float),
                            np.asarray(uv.faces, int), size_class="25-40"))
    inf = np.array([np.inf, np.inf])
    plate = WallGeometry("plate", "plane", 1, np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                         np.array([0, 1.0, 0]), inf, np.zeros(3), np.zeros((0, 3, 3)))
    belt = WallGeometry("belt", "plane", 1, np.array([0.0, 0, -0.5]), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                        np.array([0, 1.0, 0]), np.array([0.3, 0.1]), np.zeros(3), np.zeros((0, 3, 3)))
    side = WallGeometry("x+", "plane", 1, np.array([5.0, 0, 0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]),
                        np.array([0, 0, 1.0]), inf, np.zeros(3), np.zeros((0, 3, 3)))
    return SceneGeometry(shapes=shapes, walls=(plate, belt, side), class_names=("25-40", "0-16"))


def _area(t):
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def test_particles_are_their_polyhedra_coloured_by_class_with_the_walls(tmp_path):
    geo = _geometry()
    rng = np.random.default_rng(0)
    pos = np.array([[0.0, 0, 0.05], [0.1, 0, 0.05], [0.2, 0.05, 0.1], [5.0, 5, 5]])
    q = rng.normal(size=(4, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    sid = np.array([0, 1, 1, 1])
    alive = np.array([True, True, True, False])      # the dead slot far away is not drawn
    d = snapshot3d_polygons(geo, pos, q, sid, alive)
    n_uv = len(geo.shapes[1].faces)
    assert sorted(np.bincount(d["owner"]).tolist()) == sorted([100, n_uv, n_uv])
    assert d["labels"] == ["25-40", "0-16"]
    assert np.array_equal(d["group"][d["owner"] == 0], np.ones(100)) and np.all(d["group"][d["owner"] > 0] == 0)
    for i in range(3):
        t = d["triangles"][d["owner"] == i]
        r = geo.shapes[sid[i]].radius
        # every vertex inside the circumscribed sphere, on it for these inscribed meshes
        dist = np.linalg.norm(t - pos[i], axis=-1)
        assert np.all(dist <= r * (1 + 1e-9)) and np.all(dist >= r * (1 - 1e-9))
        # outward: each face normal points away from the centre; closed: the normals sum to zero
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        assert np.all(np.einsum("ij,ij->i", n, t.mean(1) - pos[i]) > 0)
        assert np.linalg.norm(n.sum(0)) < 1e-9 * np.abs(n).sum()
        # a fine polyhedron's area is below the sphere's, and not far below
        assert 0.7 * 4 * np.pi * r**2 < _area(t).sum() < 4 * np.pi * r**2
    lo, hi = d["box"]
    assert np.all(lo <= pos[:3].min(0)) and np.all(hi >= pos[:3].max(0)) and hi[2] < 4
    # the unbounded plate is the box's x-y rectangle at z = 0; the bounded belt is drawn whole
    # (the box grows to hold it)
    plate, belt = d["walls"][d["wall_owner"] == 0], d["walls"][d["wall_owner"] == 1]
    assert np.allclose(plate[..., 2], 0) and np.isclose(_area(plate).sum(), np.prod(hi[:2] - lo[:2]))
    assert np.allclose(belt[..., 2], -0.5) and np.isclose(_area(belt).sum(), 0.6 * 0.2) and lo[2] <= -0.5
    assert not np.any(d["wall_owner"] == 2)      # the side wall misses the drawn region
    out = snapshot3d_png(str(tmp_path / "snap.png"), geo, pos, q, sid, alive, title="t")
    assert open(out, "rb").read(8) == b"\x89PNG\r\n\x1a\n" and os.listdir(tmp_path) == ["snap.png"]


def test_shapes_without_a_class_are_coloured_by_shape(tmp_path):
    geo = _geometry()
    geo = SceneGeometry(shapes=tuple(ShapeGeometry(s.name, s.is_sphere, s.radius, s.volume, s.vertices, s.faces)
                                     for s in geo.shapes), walls=geo.walls)
    d = snapshot3d_polygons(geo, [[0, 0, 0.1], [0.1, 0, 0.1]], [[1, 0, 0, 0]] * 2, [1, 0], [True, True])
    assert d["labels"] == ["ball", "uv"]
    assert set(d["group"][d["owner"] == 0]) == {1} and set(d["group"][d["owner"] == 1]) == {0}
    snapshot3d_png(str(tmp_path / "s.png"), geo, [[0, 0, 0.1]], [[1, 0, 0, 0]], [0], [False])   # nothing alive
    assert (tmp_path / "s.png").stat().st_size > 0


def test_walls_coloured_by_their_impacts_follow_the_wall_tables_order(tmp_path):
    """The impact statistics' wall axis is planes first, then mesh patches; the drawn walls
    are in the scene's order.  A mesh patch listed between two planes gets its own value:
    each drawn triangle carries the value of the wall it belongs to."""
    from jaxbreak.io.geometry import wall_surfaces

    g = _geometry()
    tri = np.array([[[0, 0, -0.2], [0.1, 0, -0.2], [0, 0.1, -0.2]]], float)
    patch = WallGeometry("patch", "mesh", 1, np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                         np.array([0, 1.0, 0]), np.array([np.inf, np.inf]), np.zeros(3), tri)
    g = SceneGeometry(shapes=g.shapes, walls=(g.walls[1], patch, g.walls[0]), class_names=g.class_names)
    values = np.array([10.0, 20.0, 30.0])            # table order: belt, plate (planes), patch
    box = np.array([[-1.0, -1, -1], [1, 1, 1]])
    _, t, owner = wall_surfaces(g.walls, box)
    v = wall_values_by_triangle(g, values, owner)
    expected = {0: 10.0, 1: 30.0, 2: 20.0}           # scene index -> its table value
    np.testing.assert_array_equal(v, [expected[int(k)] for k in owner])
    assert set(owner.tolist()) == {0, 1, 2}
    path = wall_map_png(str(tmp_path / "walls.png"), g, {"impacts": values, "breakage events": 0 * values},
                        box=box)
    assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_impact_spectra_are_drawn_from_the_summary(tmp_path):
    edges = list(np.logspace(-3, 0, 4))
    h = {"edges_J": edges, "counts": [1, 4, 2], "below_first_edge": 1, "above_last_edge": 0}
    hs = {"edges_J_per_kg": edges, "counts": [0, 3, 3], "below_first_edge": 2, "above_last_edge": 0}
    summary = {"baffle": {"n_impacts": 8, "n_breakage_events": 1, "normal_energy_J_histogram": h,
                          "tangential_energy_J_histogram": h, "normal_specific_energy_J_per_kg_histogram": hs},
               "none": {"n_breakage_events": 0}}
    path = impact_spectra_png(str(tmp_path / "s.png"), summary, title="t")
    assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(path) > 10000
