"""Wall-impact statistics (jaxbreak.step.impacts) against a brute-force count.

Spheres bounce on a floor (a plane, or a mesh patch of two triangles) several times.  The
reference recomputes, from the recorded state before every step (positions x_n and
velocities v_{n-1/2}, ω_{n-1/2}, which the wall stage sees), the contact depth r - height of
every sphere, counts each step where a contact starts (not touching before, touching now)
once per particle and wall, with the energy ½ m v_n² of the approach velocity (for a sphere
on a flat wall the spin adds no normal velocity), the tangential energy ½ m |v_t|² of the
contact point's sliding velocity (v_t = v + ω × (−a ẑ) in the plane, a = r − share·δ the
lever arm the wall stage uses) and the specific energy v_n²/2, and bins them with the same
edges.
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
SPECIFIC_EDGES = tuple(np.logspace(-2, 1, 7))


def _record(state, n_contacts, params):
    return {"position": state.position, "velocity": state.velocity, "omega": state.angular_velocity}


def _scene(kind):
    if kind == "plane":
        walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="floor")]
    else:
        quad = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
        walls = mesh_walls(quad, material=1, name="floor")
    return Scene(shapes=[sphere(0.04, name="40mm")], materials=[mat.SINTER_CONVEYING, mat.STEEL_CONVEYING],
                 interactions=mat.CONVEYING_INTERACTIONS, walls=walls,
                 effects=Effects(gravity=True, walls=True, friction=True, impacts=True), stiffness=1e4, dt=DT,
                 impacts=ImpactSpec(EDGES, SPECIFIC_EDGES))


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
    w = np.concatenate([np.asarray(state.angular_velocity, np.float64)[None],
                        np.asarray(rec["omega"], np.float64)[:-1]])
    depth = r - p[..., 2]
    touching = depth > 0                                                               # (T, N)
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
    # tangential: the contact point's sliding velocity
    share = float(np.asarray(scene.params().pairs.overlap_share)[1, 0])
    arm = r - share * np.maximum(depth, 0)
    vt = np.stack([v[..., 0] - arm * w[..., 1], v[..., 1] + arm * w[..., 0]], -1)
    e_t = 0.5 * m * np.sum(vt ** 2, -1)[start]
    assert np.ptp(np.searchsorted(EDGES, e_t, side="right")) >= 2                   # spread over bins
    hist_t = np.bincount(np.searchsorted(EDGES, e_t, side="right"), minlength=len(EDGES) + 1)
    np.testing.assert_array_equal(np.asarray(imp.histogram_tangential).sum(0), hist_t)
    spec = 0.5 * np.maximum(-v[..., 2], 0)[start] ** 2
    hist_s = np.bincount(np.searchsorted(SPECIFIC_EDGES, spec, side="right"), minlength=len(SPECIFIC_EDGES) + 1)
    np.testing.assert_array_equal(np.asarray(imp.histogram_specific).sum(0), hist_s)
