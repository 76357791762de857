"""A contact law added from outside the library runs through every contact stage.

The toy law is an undamped linear spring F_n = k δ registered from this file.  For a
sphere of mass m hitting a rigid obstacle at speed v, an undamped linear spring has the
closed-form peak force v √(k m*) and restitution 1 (independent reference); the plane,
mesh and particle-pair stages must all reproduce it, with no library file touched.
"""
import math

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from tolerances import tol

from jaxbreak.physics.laws import LawSpec, get_law, register_law
from jaxbreak.runner import run_steps
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import mesh_walls, plane

K = 2e5          # N/m
REL = tol("float64", "integration")["rtol"]   # O(dt^2) of leapfrog at ~60 steps per contact
V = 1.5          # m/s
D = 0.03         # m


def _toy_normal(p, delta, approach_speed, m_eff, r_eff, tension):
    kn = p.stiffness
    return kn * delta, 0.0 * kn, 0.0 * kn          # no damping, no tangential spring


def _toy_critical(limits):
    return 2.0 / math.sqrt(limits.stiffness / limits.mass)


if "toy_linear" not in [*__import__("jaxbreak.physics.laws", fromlist=["law_names"]).law_names()]:
    register_law(LawSpec(name="toy_linear", title="toy linear", normal_force=_toy_normal,
                         pair_damping=lambda e, tension: 0.0, critical_time_step=_toy_critical,
                         dt_fraction=0.2, needs_stiffness=True))


def rec(state, n_contacts, params=None):
    return {"vz": state.velocity[:, 2], "cf": state.compressive_force, "c": n_contacts}


def _scene(walls, particle_contact=False):
    p = mat.Material("particle", 2000.0, 0.25, 1e7)
    inter = {("particle", "steel"): mat.Interaction(1.0, 0.0, stiffness=K),
             ("particle", "particle"): mat.Interaction(1.0, 0.0, stiffness=K)}
    materials = [p, mat.STEEL] if walls else [p]
    return Scene(shapes=[sphere(D)], materials=materials, interactions=inter, walls=walls, law="toy_linear",
                 effects=Effects(gravity=False, friction=False, particle_contact=particle_contact),
                 dt=2e-6, dtype="float64")


def _square_mesh(half=0.2):
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0.0]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def _mass():
    return 2000.0 * math.pi / 6 * D**3


def test_unknown_law_is_a_clear_error():
    with pytest.raises(ValueError, match="contact law must be one of .*'toy_linear'"):
        get_law("no_such_law")


@pytest.mark.parametrize("wall", ["plane", "mesh"])
def test_toy_law_on_walls_matches_linear_spring(wall):
    walls = [plane([0, 0, 0], [0, 0, 1], material=1)] if wall == "plane" else mesh_walls(_square_mesh(), material=1)
    scene = _scene(walls)
    st = scene.make_state(capacity=1, position=[[0.01, 0.02, D / 2 + 1e-5]], velocity=[[0, 0, -V]])
    _, _, r = run_steps(scene.step_config(), scene.params(), st, 3000, record=rec)
    peak = float(np.max(r["cf"]))
    assert peak == pytest.approx(V * math.sqrt(K * _mass()), rel=REL)
    assert float(r["vz"][-1, 0]) == pytest.approx(V, rel=REL)       # e = 1: no damping
    assert int(np.max(r["c"])) == 1


def test_toy_law_between_particles_matches_linear_spring():
    scene = _scene([], particle_contact=True)
    x = D / 2 + 1e-5
    st = scene.make_state(capacity=2, position=[[0, 0, -x], [0, 0, x]], velocity=[[0, 0, V / 2], [0, 0, -V / 2]])
    from jaxbreak.broadphase.contact_lists import allocate_pairs

    params = scene.params()
    pairs = allocate_pairs(scene, params, st)
    final, _, r = run_steps(scene.step_config(), params, st, 3000, pairs=pairs, record=rec)
    m_eff = _mass() / 2
    assert float(np.max(r["cf"][:, 0])) == pytest.approx(V * math.sqrt(K * m_eff), rel=REL)
    v = np.asarray(final.velocity[:, 2])
    assert v[0] == pytest.approx(-V / 2, rel=REL) and v[1] == pytest.approx(V / 2, rel=REL)
    assert float(jnp.sum(final.velocity[:, 2])) == pytest.approx(0.0, abs=1e-12)   # momentum
