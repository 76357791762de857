"""Vertex buckets: the plane stage evaluates each shape with its own bucket's vertices.

Reference: the same contacts evaluated with one table padded to the largest shape (the
padding masked).  Forces, torques and compressive forces must agree to round-off, for a
mix of exact spheres, small fragment-like polyhedra and a large parent on one plate.
"""
import dataclasses

import numpy as np
import pytest
from tolerances import assert_same_forces, tol

from jaxbreak.core.quaternion import random_np
from jaxbreak.physics.planes import plane_reach
from jaxbreak.step.forces import Forces, particle_geometry
from jaxbreak.step.walls import wall_stage
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import build_shape_table, random_convex, sphere, uv_sphere
from jaxbreak.world.walls import plane


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_bucketed_planes_equal_single_padded_table(dtype):
    shapes = [uv_sphere(0.04, 18), random_convex(12, 0.01, seed=1), random_convex(40, 0.02, seed=2), sphere(0.01)]
    inter = {("p", "steel"): mat.Interaction(0.5, 0.5, stiffness=1e6)}
    scene = Scene(shapes=shapes, materials=[mat.Material("p", 2000.0, 0.25, 1e7), mat.STEEL], interactions=inter,
                  walls=[plane([0, 0, 0], [0, 0, 1], material=1)], effects=Effects(gravity=False), stiffness=1e6,
                  dt=1e-6, dtype=dtype, allow_large_dt=True)
    cfg = scene.step_config()
    assert cfg.vertex_buckets is not None and len(cfg.vertex_buckets) >= 3
    rng = np.random.default_rng(0)
    n = 24
    sid = np.arange(n) % len(shapes)
    radius = np.array([shapes[s].radius for s in sid])
    pos = np.column_stack([rng.uniform(-0.3, 0.3, (n, 2)), radius * rng.uniform(0.6, 1.1, n)])   # many touch
    state = scene.make_state(capacity=32, position=pos, shape_id=sid, orientation=random_np(rng, n),
                             velocity=rng.normal(0, 0.3, (n, 3)), angular_velocity=rng.normal(0, 5, (n, 3)),
                             max_initial_overlap=None)   # deep plate overlaps on purpose; particles may overlap
    params = scene.params()
    touching = int(np.sum(plane_reach(params.walls, state.position, params.shapes.radius[state.shape_id],
                                      state.alive)))
    caps = tuple(32 for _ in cfg.vertex_buckets)
    bucketed = dataclasses.replace(cfg, wall_capacity=caps)
    padded = dataclasses.replace(cfg, vertex_buckets=None, wall_capacity=None)
    padded_params = dataclasses.replace(params, shapes=build_shape_table(shapes, dtype=dtype))
    out = []
    for c, p in ((bucketed, params), (padded, padded_params)):
        forces, st, _ = wall_stage(c, p, state, particle_geometry(c, p, state), None, Forces.zeros(state))
        out.append((forces, st))
    (fb, sb), (fp, sp) = out
    assert touching > 10 and int(np.sum(np.asarray(fb.n_contacts))) > 10
    assert_same_forces(fb, fp, dtype)
    t = tol(dtype, "geometry")
    np.testing.assert_allclose(np.asarray(sb.wall_spring), np.asarray(sp.wall_spring), rtol=t["rtol"], atol=1e-12)


def _rot(q):
    from jaxbreak.core.quaternion import to_matrix

    return np.asarray(to_matrix(np.asarray(q, np.float64)))


def test_padding_vertices_do_not_weigh_in_the_contact_point():
    """A 12-vertex shape padded to 1024 vertices (repeats of vertex 0) gives the contact of
    the unpadded shape: padding is masked, not counted."""
    small = random_convex(12, 0.01, seed=3)
    big = uv_sphere(0.04, 24)
    inter = {("p", "steel"): mat.Interaction(0.5, 0.0, stiffness=1e6)}
    kw = dict(materials=[mat.Material("p", 2000.0, 0.25, 1e7), mat.STEEL], interactions=inter,
              walls=[plane([0, 0, 0], [0, 0, 1], material=1)], effects=Effects(gravity=False, friction=False),
              stiffness=1e6, dt=1e-6, dtype="float64", allow_large_dt=True)
    results = []
    for shapes in ([small], [small, big]):
        scene = Scene(shapes=shapes, **kw)
        cfg = dataclasses.replace(scene.step_config(), vertex_buckets=None, wall_capacity=None)
        params = dataclasses.replace(scene.params(), shapes=build_shape_table(shapes, dtype="float64"))
        # an orientation with vertex 0 (the one padding repeats) among the penetrating ones
        qs = random_np(np.random.default_rng(4), 64)
        low = [np.argsort((_rot(q) @ small.vertices.T)[2])[:3] for q in qs]
        q = qs[[k for k, lo in enumerate(low) if 0 in lo[1:]][0]][None]
        st = scene.make_state(capacity=1, position=[[0, 0, 0.3 * small.radius]], orientation=q)
        forces, _, _ = wall_stage(cfg, params, st, particle_geometry(cfg, params, st), None, Forces.zeros(st))
        results.append((np.asarray(forces.force), np.asarray(forces.torque)))
    np.testing.assert_allclose(results[1][0], results[0][0], rtol=1e-12)
    np.testing.assert_allclose(results[1][1], results[0][1], rtol=1e-12, atol=1e-15)
    assert np.abs(results[0][1]).max() > 0     # an off-centre contact: the point matters
