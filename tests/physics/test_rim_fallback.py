"""A free rim of a rectangle cutting into a polyhedron's face with no vertex over the plate
(issue 11): the rim fallback (``rim_candidates`` + ``rim_contacts``, on a compacted list in
the wall stage, grown on ``RIM_OVERFLOW``).  References: the depth and normal of a rim
line inside a tilted cube by hand; the mesh patch of the same two triangles (the mesh
stage's own selection and SAT fallback) over random poses and through a whole run."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxbreak.core import quaternion as quat
from jaxbreak.core.errors import ErrorCode
from jaxbreak.physics import narrowphase as nph
from jaxbreak.physics.meshes import mesh_contacts
from jaxbreak.physics.planes import plane_contacts, rim_candidates, rim_contacts
from jaxbreak.runner import simulate
from jaxbreak.world import materials as mat
from jaxbreak.world import scene as scene_module
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box
from jaxbreak.world.walls import build_wall_table, mesh_walls, rectangle

A = 0.005                      # cube half side [m]
HU, HV = 0.03, 0.02            # plate half extents [m]
CUBE = box([2 * A] * 3)


def _rotation_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _plate_mesh():
    """The plate as a mesh patch of the rectangle's own two triangles (−−, +−, ++ / −−, ++, −+)."""
    v = np.array([[-HU, -HV, 0], [HU, -HV, 0], [HU, HV, 0], [-HU, HV, 0]], float)
    return trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)


def _rectangle_contacts(centres, rotations):
    """(vertex rule depth, with the rim fallback: depth, normal, point) for cube poses on the plate."""
    table = build_wall_table([rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (HU, HV))], dtype="float64")
    E = len(centres)
    verts = jnp.asarray(centres[:, None, :] + np.einsum("eij,vj->evi", rotations, np.asarray(CUBE.vertices)))
    plane = jnp.zeros(E, jnp.int32)
    pos, rb = jnp.asarray(centres), jnp.full(E, CUBE.radius)
    sph = jnp.zeros(E, bool)
    d, n, p = plane_contacts(table, plane, pos, rb, sph, verts)
    cand = rim_candidates(table, plane, pos, rb, sph, d, verts)
    feats = nph.polyhedron_features(np.asarray(CUBE.vertices, np.float64))
    world = jax.vmap(lambda r, t: nph.transform_features(feats, r, t))(jnp.asarray(rotations), pos)
    d_r, n_r, p_r = rim_contacts(table, plane, world)
    use = cand & (d_r > 0)
    return (np.asarray(d), np.asarray(jnp.where(use, d_r, d)), np.asarray(jnp.where(use[:, None], n_r, n)),
            np.asarray(jnp.where(use[:, None], p_r, p)), np.asarray(cand))


def test_rim_cutting_into_a_tilted_cube_face_gives_the_exact_depth_and_normal():
    """A cube rotated 45° about y (an edge down, along y), its centre at x = HU + s: its
    lower edge hangs past the +u rim below the plate, its vertices over the plate are above
    it, and the rim line (x = HU, z = 0) lies a depth δ inside the face of outward normal
    (−1, 0, −1)/√2: the contact is δ along (1, 0, 1)/√2 (from the rim into the cube), at
    the rim.  The vertex rule alone finds nothing."""
    delta, s = 2e-4, 0.3 * A
    z = math.sqrt(2) * (A - delta) - s            # (−1,0,−1)/√2 · (rim − centre) = A − δ
    centres = np.array([[HU + s, 0.0, z]])
    rot = _rotation_y(math.pi / 4)[None]
    vertex_rule, d, n, p, cand = _rectangle_contacts(centres, rot)
    assert vertex_rule[0] <= 0 and cand[0]
    assert d[0] == pytest.approx(delta, rel=1e-9)
    np.testing.assert_allclose(n[0], np.array([1, 0, 1]) / math.sqrt(2), atol=1e-12)
    assert p[0, 0] == pytest.approx(HU, abs=2 * delta) and abs(p[0, 2]) <= 2 * delta and abs(p[0, 1]) <= A


def test_rectangle_with_the_rim_fallback_equals_the_mesh_patch_of_its_triangles():
    """Random cube poses within reach of the plate's rims (centre above the plate, sunk to
    a random depth): the rectangle (vertex rule, else the rim fallback) and the mesh patch
    of the same triangles (its own candidate selection and fallback) give the same contacts,
    and many poses are the fallback's (no vertex over the plate)."""
    rng = np.random.default_rng(3)
    n_poses = 400
    rotations = np.stack([_random_rotation(rng) for _ in range(n_poses)])
    edge = rng.integers(0, 4, n_poses)
    along = rng.uniform(-1.2, 1.2, n_poses)
    out = rng.uniform(-0.6 * A, 1.2 * A, n_poses)
    x = np.where(edge < 2, np.where(edge == 0, HU + out, -HU - out), along * HU)
    y = np.where(edge >= 2, np.where(edge == 2, HV + out, -HV - out), along * HV)
    verts_body = np.einsum("eij,vj->evi", rotations, np.asarray(CUBE.vertices))
    lowest = verts_body[..., 2].min(1)
    z = -lowest - rng.uniform(0, 0.4 * A, n_poses)          # the lowest vertex up to 0.4 A below
    centres = np.column_stack([x, y, z])
    keep = z >= 0
    centres, rotations = centres[keep], rotations[keep]
    vertex_rule, d_rect, n_rect, p_rect, cand = _rectangle_contacts(centres, rotations)

    table = build_wall_table(mesh_walls(_plate_mesh()), dtype="float64")
    feats = nph.stack_features([nph.polyhedron_features(np.asarray(CUBE.vertices, np.float64))])
    E = len(centres)
    args = (table, jnp.asarray(centres), jnp.full(E, CUBE.radius), jnp.zeros(E, bool), jnp.asarray(rotations),
            jnp.zeros(E, jnp.int32), {k: jnp.asarray(v) for k, v in feats.items()})
    d_mesh, n_mesh, p_mesh, overflow, _ = mesh_contacts(*args)             # every candidate's SAT
    d_mesh, n_mesh, p_mesh = (np.asarray(x)[:, 0] for x in (d_mesh, n_mesh, p_mesh))
    assert not bool(overflow)
    touching = (d_rect > 0) | (d_mesh > 0)
    fallback = touching & (vertex_rule <= 0)
    assert fallback.sum() >= 20, fallback.sum()                 # the case exercised, often
    np.testing.assert_allclose(d_rect[touching], d_mesh[touching], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(n_rect[touching], n_mesh[touching], atol=1e-9)
    # points: the same triangle's (a pose as deep into both triangles, at the shared corner
    # or across the diagonal, may take either triangle's point: those are left out)
    tris = np.asarray(build_wall_table(mesh_walls(_plate_mesh()), dtype="float64").tri)
    world = jax.vmap(lambda r, t: nph.transform_features(nph.polyhedron_features(
        np.asarray(CUBE.vertices, np.float64)), r, t))(jnp.asarray(rotations), jnp.asarray(centres))
    per_tri = np.stack([np.asarray(jax.vmap(lambda f: nph.polyhedron_triangle(f, jnp.asarray(t))[0])(world))
                        for t in tris], 1)
    tied = np.abs(per_tri[:, 0] - per_tri[:, 1]) < 1e-12
    assert (fallback & tied).sum() <= fallback.sum() // 4
    same = touching & ~(fallback & tied)
    np.testing.assert_allclose(p_rect[same], p_mesh[same], atol=1e-9)
    # the fallback's intersection point lies in the overlap: within the depth of the plate
    q = np.column_stack([np.clip(p_rect[:, 0], -HU, HU), np.clip(p_rect[:, 1], -HV, HV), 0 * p_rect[:, 0]])
    gap = np.linalg.norm(p_rect - q, axis=1)
    assert np.all(gap[fallback] <= 1.01 * d_rect[fallback] + 1e-12), (gap[fallback] / d_rect[fallback]).max()
    # without the fallback these were missed contacts
    assert np.all(vertex_rule[fallback] <= 0) and np.all(d_rect[fallback] > 0)
    # the mesh stage's compacted SAT list gives the same contacts as every candidate's SAT,
    # and a list too short says so
    d_l, n_l, p_l, _, short = mesh_contacts(*args, sat_capacity=2 * E)           # room for every pair
    assert not bool(short)
    np.testing.assert_array_equal(np.asarray(d_l)[:, 0] > 0, d_mesh > 0)
    np.testing.assert_allclose(np.asarray(d_l)[:, 0][touching], d_mesh[touching], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(p_l)[:, 0][touching], p_mesh[touching], atol=1e-12)
    np.testing.assert_allclose(np.asarray(n_l)[:, 0][touching], n_mesh[touching], atol=1e-12)
    assert bool(mesh_contacts(*args, sat_capacity=int(fallback.sum()) // 2)[4])      # fewer than the fallbacks
    # rows that are not live particles (a list's padding repeats slot 0) take no place in it
    f = int(np.flatnonzero(fallback)[0])
    rows = [np.repeat(np.asarray(a)[f:f + 1], 6, axis=0) for a in args[1:6]]
    dup = (table, *map(jnp.asarray, rows), args[6])
    need_one = int(mesh_contacts(*dup[:1], *(x[:1] for x in dup[1:6]), dup[6], sat_capacity=2)[4])
    assert not need_one                                                       # one row fits
    assert bool(mesh_contacts(*dup, sat_capacity=2)[4])                       # six copies do not
    valid = jnp.asarray([True] + [False] * 5)
    d_v = mesh_contacts(*dup, sat_capacity=2, valid=valid)
    assert not bool(d_v[4]) and float(np.asarray(d_v[0])[0, 0]) == pytest.approx(float(d_mesh[f]), rel=1e-12)


def _tipping_scene(walls):
    p = mat.Material("particle", 2000.0, 0.25, 1e8)
    inter = {("particle", "steel"): mat.Interaction(0.5, 0.5, stiffness=2e4)}
    return Scene(shapes=[CUBE], materials=[p, mat.STEEL], interactions=inter, walls=walls, law="hooke",
                 effects=Effects(gravity=True, friction=True, rotation=True), dt=2e-6, dtype="float64")


def _pose(state, n_contacts, params=None):
    return {"x": state.position, "q": state.orientation}


def _run(walls, centres, steps):
    scene = _tipping_scene(walls)
    state = scene.make_state(capacity=len(centres), position=centres, seed=0)
    return scene, simulate(scene, state, steps, chunk_steps=steps // 2, record=_pose, progress=False)


def _rim_depth(res, rims):
    """(steps, N): how deep each cube's rim point (the rim line's point nearest the centre)
    lies inside the cube: min over its faces of offset − n·r (> 0: inside)."""
    x, q = res.records["x"], res.records["q"]
    rot = np.asarray(jax.vmap(jax.vmap(quat.to_matrix))(jnp.asarray(q)))          # (T, N, 3, 3)
    r = np.where(np.isnan(rims)[None], x, rims[None])                             # rim point per cube
    r[..., 2] = 0.0
    rel = np.einsum("tnji,tnj->tni", rot, r - x)                                  # rim point in the body frame
    return np.min(A - np.abs(rel), axis=-1)                                       # a cube: faces at ±A


def test_cubes_tipping_over_rims_stay_on_them_and_the_list_grows(monkeypatch):
    """Three cubes resting flat with 70 % of their width past three free rims tip over
    them.  The rim, cutting into their bottom faces once their vertices over the plate have
    lifted, holds them: the rim point stays within a few static overlaps (mg/k = 1 µm) of
    the cube's surface while they pivot, although the rim list starts one entry long (it
    overflows, is grown and the chunk re-run); the run equals the run on the mesh patch of
    the plate's triangles (its SAT list also grown from one pair).  Without the fallback
    (the vertex rule alone) the rim passes into the falling cubes (millimetres)."""
    lift = A - 2e-6
    centres = np.array([[HU + 0.4 * A, 0.0, lift], [-HU - 0.4 * A, 0.005, lift], [0.0, HV + 0.4 * A, lift]])
    rims = np.array([[HU, np.nan, 0], [-HU, np.nan, 0], [np.nan, HV, 0]])         # nan: the centre's coordinate
    steps = 15000                                                                  # 30 ms
    monkeypatch.setattr(scene_module, "RIM_CAPACITY", 1)
    monkeypatch.setattr(scene_module, "MESH_SAT_CAPACITY", 1)
    plate = [rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (HU, HV), material=1)]
    scene, on = _run(plate, centres, steps)
    assert scene.step_config().rim_capacity == 1
    assert on.reallocations >= 1                                                   # grown from one entry
    assert not int(np.asarray(on.state.errors)) & int(ErrorCode.RIM_OVERFLOW | ErrorCode.MESH_SAT_OVERFLOW)
    depth_on = _rim_depth(on, rims)
    tilt = np.degrees(np.arccos(np.clip(np.abs(np.asarray(
        jax.vmap(quat.to_matrix)(jnp.asarray(on.records["q"][-1])))[:, 2, 2]), -1, 1)))
    assert np.all(tilt > 10), tilt                                                 # they did tip
    assert depth_on.max() < 10e-6, depth_on.max()
    mesh_scene, mesh = _run(mesh_walls(_plate_mesh(), material=1), centres, steps)
    assert mesh_scene.step_config().mesh_sat_capacity == 1 and mesh.reallocations >= 1
    np.testing.assert_allclose(np.asarray(on.state.position), np.asarray(mesh.state.position), atol=1e-9)
    np.testing.assert_allclose(np.asarray(on.state.orientation), np.asarray(mesh.state.orientation), atol=1e-7)
    monkeypatch.setattr(scene_module, "RIM_CAPACITY", None)
    off_scene, off = _run(plate, centres, steps)
    assert off_scene.step_config().rim_capacity is None
    depth_off = _rim_depth(off, rims)
    assert np.all(depth_off.max(0) > 1e-3), depth_off.max(0)


def test_mesh_patch_is_two_sided_for_polyhedra():
    """A polyhedron meets a mesh plate from either side of its normal alike (as spheres do):
    cubes falling in random orientations onto the plate wound up (+z) and wound down (−z)
    follow the same trajectories (1e-9 m: only the triangles' vertex order differs) and
    bounce on the plate, not pulled through it (the one-sided rule gave every vertex
    of a cube over a plate wound away from it a contact at once: the chute's baffle launched
    fragments at 100 m/s)."""
    rng = np.random.default_rng(3)
    centres = np.array([[-0.012, 0.0, 0.012], [0.0, 0.005, 0.015], [0.012, -0.004, 0.018]])
    quats = np.array([quat_np / np.linalg.norm(quat_np) for quat_np in rng.normal(size=(3, 4))])
    down = _plate_mesh()
    down.faces = down.faces[:, ::-1]
    assert _plate_mesh().face_normals[0, 2] > 0 > down.face_normals[0, 2]
    runs = []
    for mesh in (_plate_mesh(), down):
        scene = _tipping_scene(mesh_walls(mesh, material=1))
        state = scene.make_state(capacity=3, position=centres, orientation=quats, seed=0)
        runs.append(simulate(scene, state, 40000, chunk_steps=20000, record=_pose, progress=False))
    up, dn = runs
    np.testing.assert_allclose(np.asarray(up.records["x"]), np.asarray(dn.records["x"]), atol=1e-9)
    z = np.asarray(dn.records["x"])[:, :, 2]
    speed = np.linalg.norm(np.asarray(dn.state.velocity), axis=1)
    # on the plate (centre at least a half side above it, less the static overlap), bounced
    # down to below the start height, and no faster than the fall from the highest start
    assert z.min() > A * 0.99 and np.all(z[-1] < centres[:, 2]), (z.min(), z[-1])
    assert speed.max() < math.sqrt(2 * 9.81 * centres[:, 2].max()), speed
