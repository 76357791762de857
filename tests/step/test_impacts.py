"""Wall-impact statistics (jaxbreak.step.impacts) against a brute-force count.

Spheres bounce on a floor (a plane, or a mesh patch of two triangles) several times.  The
reference recomputes, from the recorded state before every step (positions x_n and
velocities v_{n-1/2}, which the wall stage sees), the contact depth r - height of every
sphere, counts each step where a contact starts (not touching before, touching now) once
per particle and wall, with the energy ½ m v_n² of the approach velocity (for a sphere on
a flat wall the spin adds no normal velocity), and bins it with the same edges.
"""
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxbreak.runner import run_steps
from jaxbreak.world import materials as mat
from jaxbreak.world.flow import ImpactSpec
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import mesh_walls, plane

N = 6
STEPS = 3000
DT = 1e-4
EDGES = tuple(np.logspace(-4, 0, 9))


def _record(state, n_contacts, params):
    return {"position": state.position, "velocity": state.velocity}


def _scene(kind):
    if kind == "plane":
        walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="floor")]
    else:
        quad = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
        walls = mesh_walls(quad, material=1, name="floor")
    return Scene(shapes=[sphere(0.04, name="40mm")], materials=[mat.SINTER_CONVEYING, mat.STEEL_CONVEYING],
                 interactions=mat.CONVEYING_INTERACTIONS, walls=walls,
                 effects=Effects(gravity=True, walls=True, friction=True, impacts=True), stiffness=1e4, dt=DT,
                 impacts=ImpactSpec(EDGES))


@pytest.mark.parametrize("kind", ["plane", "mesh"])
def test_impacts_equal_brute_force_count(kind):
    scene = _scene(kind)
    r = scene.shapes[0].radius
    rng = np.random.default_rng(5)
    pos = np.column_stack([np.arange(N) * 0.1 - 0.25, np.zeros(N), r + rng.uniform(0.01, 0.2, N)])
    vel = np.column_stack([rng.uniform(-0.3, 0.3, N), np.zeros(N), rng.uniform(-3, 0, N)])
    state = scene.make_state(capacity=N, position=pos, velocity=vel, angular_velocity=rng.normal(0, 5, (N, 3)))
    final, _, rec = run_steps(scene.step_config(), scene.params(), state, STEPS, record=_record)
    # the state each step starts from: the initial one, then the recorded ones
    p = np.concatenate([pos[None], np.asarray(rec["position"], np.float64)[:-1]])      # (T, N, 3)
    v = np.concatenate([vel[None], np.asarray(rec["velocity"], np.float64)[:-1]])
    touching = (r - p[..., 2]) > 0                                                     # (T, N)
    start = touching & ~np.concatenate([np.zeros((1, N), bool), touching[:-1]])
    m = float(np.asarray(state.mass)[0])
    energy = 0.5 * m * np.maximum(-v[..., 2], 0) ** 2
    e = energy[start]
    assert len(e) >= 2 * N                                 # every sphere bounced more than once
    hist = np.bincount(np.searchsorted(EDGES, e, side="right"), minlength=len(EDGES) + 1)
    imp = final.impacts
    assert int(imp.n_impacts.sum()) == len(e)
    np.testing.assert_array_equal(np.asarray(imp.histogram).sum(0), hist)
    # float32 state, float64 reference: relative 1e-5 on a sum of ~20 positive terms
    np.testing.assert_allclose(float(jnp.sum(imp.energy_sum)), e.sum(), rtol=1e-5)
    assert np.all(np.asarray(imp.last_wall) >= 0)
