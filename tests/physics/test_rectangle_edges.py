"""Edges of bounded walls (issue 11): a rectangle gives edge and corner contacts at the
closest point of its face, free rims only (seams of a tiled floor give none: the neighbour
has the face contact), for spheres and polyhedra.  References: the closest-point geometry
by hand, the sphere-on-plane impact along the edge normal, force balance of a sphere
resting on the rim of a hole."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxbreak.physics.planes import plane_contacts
from jaxbreak.runner import run_steps
from jaxbreak.step.contacts import contact_record
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere
from jaxbreak.world.walls import build_wall_table, mesh_walls, open_edges, plane, rectangle

R = 0.01


def _contacts(walls, pos, radius=R, is_sphere=True, vertices=None):
    table = build_wall_table(walls, dtype="float64")
    pos = np.atleast_2d(np.asarray(pos, np.float64))
    E, P = len(pos), len(walls)
    plane_idx = jnp.tile(jnp.arange(P), E)
    rep = lambda x: jnp.repeat(jnp.asarray(x), P, axis=0)
    verts = None if vertices is None else rep(vertices)
    d, n, p = plane_contacts(table, plane_idx, rep(pos), rep(np.full(E, radius)), rep(np.full(E, is_sphere)), verts)
    return np.asarray(d).reshape(E, P), np.asarray(n).reshape(E, P, 3), np.asarray(p).reshape(E, P, 3)


def test_sphere_past_edge_and_corner_touches_the_rim():
    rect = rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (0.05, 0.03), material=0)
    s, h = 0.004, 0.006                                       # past the +u edge, above the plane
    d, n, p = _contacts([rect], [[0.05 + s, 0.01, h], [0.05 + s, 0.03 + s, h], [0.02, 0.01, h],
                                 [0.05 + s, 0.01, -0.001], [0.05 + 0.012, 0.0, h]])
    assert d[0, 0] == pytest.approx(R - math.hypot(s, h), rel=1e-12)           # edge
    np.testing.assert_allclose(n[0, 0], np.array([s, 0, h]) / math.hypot(s, h), atol=1e-14)
    np.testing.assert_allclose(p[0, 0], [0.05, 0.01, 0.0], atol=1e-14)
    dc = math.sqrt(2 * s * s + h * h)                                            # corner
    assert d[1, 0] == pytest.approx(R - dc, rel=1e-12)
    np.testing.assert_allclose(n[1, 0], np.array([s, s, h]) / dc, atol=1e-14)
    np.testing.assert_allclose(p[1, 0], [0.05, 0.03, 0.0], atol=1e-14)
    assert d[2, 0] == pytest.approx(R - h, rel=1e-12)                          # face: as before
    np.testing.assert_allclose(n[2, 0], [0, 0, 1], atol=0)
    assert d[3, 0] < 0 and d[4, 0] < 0            # behind the plate; past the edge, clear of it


def test_seams_of_a_tiled_floor_give_one_contact():
    """Two tiles sharing the edge x = 0: a sphere anywhere over the seam feels the one face
    contact of an infinite plane (depth R - h), never an extra edge contact."""
    tiles = [rectangle([-0.05, 0, 0], [0, 0, 1], [1, 0, 0], (0.05, 0.05)),
             rectangle([0.05, 0, 0], [0, 0, 1], [1, 0, 0], (0.05, 0.05))]
    assert open_edges(tiles).tolist() == [[False, True, True, True], [True, False, True, True]]
    h = 0.008
    xs = np.linspace(-0.008, 0.008, 33)
    d, n, _ = _contacts(tiles, np.column_stack([xs, 0 * xs, 0 * xs + h]))
    touching = d > 0
    assert (touching.sum(1) == 1).all()
    np.testing.assert_allclose(np.where(touching, d, 0).sum(1), R - h, rtol=1e-12)
    np.testing.assert_allclose(n[touching], np.tile([0, 0, 1.0], (len(xs), 1)), atol=0)
    # a tile only partly continued (a shorter neighbour) keeps that edge open
    assert open_edges([tiles[0], rectangle([0.05, 0, 0], [0, 0, 1], [1, 0, 0], (0.05, 0.02))])[0, 0]
    # infinite planes are unchanged: a half-space
    d, _, _ = _contacts([plane([0, 0, 0], [0, 0, 1])], [[5.0, 3.0, 0.004], [1.0, 0.0, -0.02]])
    np.testing.assert_allclose(d[:, 0], [R - 0.004, R + 0.02], rtol=1e-12)


def test_polyhedron_held_by_its_vertices_over_the_plate():
    """A cube of side 2a half over the +u rim, sunk by δ: before, its weighted contact point
    fell past the rim and there was no contact when the centre passed the edge; now the
    vertices over the face hold it (depth δ, point among them); past a seam, the neighbour."""
    a, delta = 0.005, 1e-4
    cube = box([2 * a] * 3)
    rect = rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (0.05, 0.05))
    out = []
    for x in (0.05 + 0.4 * a, 0.05 - 0.4 * a, 0.05 + 2 * a):
        centre = np.array([x, 0.0, a - delta])
        verts = centre + np.asarray(cube.vertices)
        d, n, p = _contacts([rect], [centre], radius=cube.radius, is_sphere=False, vertices=verts[None])
        out.append((d[0, 0], p[0, 0]))
    for d, p in out[:2]:
        assert d == pytest.approx(delta, rel=1e-9)
        assert abs(p[0]) <= 0.05 and p[2] == pytest.approx(0.0, abs=1e-15)
    assert out[0][1][0] == pytest.approx(0.05 - 0.6 * a, rel=1e-9)    # the vertices over the face
    assert out[2][0] < 0                                              # wholly past the rim


def _scene(walls, e=0.8, gravity=False, dt=2e-6):
    p = mat.Material("particle", 2000.0, 0.25, 1e8)
    inter = {("particle", "steel"): mat.Interaction(e, 0.0, stiffness=1e5)}
    return Scene(shapes=[sphere(2 * R)], materials=[p, mat.STEEL], interactions=inter, walls=walls, law="hooke",
                 effects=Effects(gravity=gravity, friction=False, rotation=False), dt=dt, dtype="float64")


def _vel(state, n_contacts, params=None):
    return {"v": state.velocity[0], "x": state.position[0]}


def test_sphere_hitting_a_plate_edge_rebounds_along_the_edge_normal():
    """Along n = (cos 40°, 0, sin 40°) at the edge x = 0.05 of a plate: the rebound is
    along n with the speed of a normal impact on a plane (the same 1-D contact); a mesh
    patch of the same square gives the same (its triangle contact is closest-point)."""
    nrm = np.array([math.cos(math.radians(40)), 0, math.sin(math.radians(40))])
    edge = np.array([0.05, 0.0, 0.0])
    v = 0.5
    runs = []
    sq = trimesh.Trimesh(np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0.0]]),
                         [[0, 1, 2], [0, 2, 3]], process=False)
    for walls, start, vel in ((rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (0.05, 0.05), material=1),
                               edge + (R + 1e-7) * nrm, -v * nrm),
                              (mesh_walls(sq, material=1), edge + (R + 1e-7) * nrm, -v * nrm),
                              (plane([0, 0, 0], [0, 0, 1], material=1), [0, 0, R + 1e-7], [0, 0, -v])):
        scene = _scene(walls if isinstance(walls, list) else [walls])
        st = scene.make_state(capacity=1, position=[start], velocity=[vel])
        _, _, r = run_steps(scene.step_config(), scene.params(), st, 800, record=_vel)
        runs.append(np.asarray(r["v"][-1]))
    ref = runs[2][2]
    assert 0.7 * v < ref < 0.9 * v                                  # it rebounded (e = 0.8)
    for out in runs[:2]:
        np.testing.assert_allclose(out, ref * nrm, rtol=1e-9, atol=1e-12)


def test_sphere_on_the_rim_of_a_hole_stays_there():
    """A floor of four rectangles around a square hole of width 1.2 R: a sphere over the hole
    rests on the four rims (before, it fell through).  At rest the four edge forces carry
    its weight; each normal points from the rim to the centre."""
    w, big = 1.2 * R, 0.1
    tiles = [rectangle([-(w / 2 + big / 2), 0, 0], [0, 0, 1], [1, 0, 0], (big / 2, big / 2 + w / 2), material=1),
             rectangle([w / 2 + big / 2, 0, 0], [0, 0, 1], [1, 0, 0], (big / 2, big / 2 + w / 2), material=1),
             rectangle([0, -(w / 2 + big / 4), 0], [0, 0, 1], [1, 0, 0], (w / 2, big / 4), material=1),
             rectangle([0, w / 2 + big / 4, 0], [0, 0, 1], [1, 0, 0], (w / 2, big / 4), material=1)]
    scene = _scene(tiles, e=0.3, gravity=True, dt=5e-6)
    z_touch = math.sqrt(R * R - w * w / 4)
    st = scene.make_state(capacity=1, position=[[0.0, 0.0, z_touch + 1e-5]])
    _, _, r = run_steps(scene.step_config(), scene.params(), st, 4000, record=contact_record([0], also=_vel))
    r = jax.tree_util.tree_map(np.asarray, r)
    wall = r["wall"]
    assert r["x"][:, 2].min() > 0.5 * z_touch and r["x"][-1, 2] > z_touch - 1e-3 * R     # held
    assert wall["touching"][-1, 0].tolist() == [True] * 4 and r["n_contacts"][-1, 0] == 4
    m = 2000.0 * math.pi / 6 * (2 * R) ** 3
    assert wall["force"][-1, 0, :, 2].sum() == pytest.approx(m * 9.81, rel=1e-3)        # static
    assert np.abs(r["v"][-1]).max() < 1e-3
    x = r["x"][-2]
    for k in range(4):
        arm = x - wall["point"][-1, 0, k]
        np.testing.assert_allclose(wall["normal"][-1, 0, k], arm / np.linalg.norm(arm), atol=1e-12)
