"""Per-contact output (issue 11): ``contact_record(particles=...)`` with ``simulate`` /
``run_steps`` sees each contact of the chosen particles; the recorded forces are checked
against the contact laws evaluated by hand on the recorded overlap and velocity, against
Newton's second law on the particles' own velocity change (what moved them), and pair
contacts against Newton's third law."""
import math

import jax
import numpy as np
import pytest
import trimesh

from jaxbreak import SimulationError, contact_record
from jaxbreak.broadphase.contact_lists import allocate_pairs
from jaxbreak.runner import run_steps, simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import mesh_walls, plane

D, RHO, K = 0.02, 2000.0, 2e5
P = mat.Material("particle", RHO, 0.25, 1e8)
MASS = RHO * math.pi / 6 * D**3


def _zeta(e):
    """Textbook damping ratio of a linear spring-dashpot with restitution e."""
    return -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2)


def _floor_scene(law, e, friction, walls):
    inter = {("particle", "steel"): mat.Interaction(e, friction, stiffness=K),
             ("particle", "particle"): mat.Interaction(e, friction, stiffness=K)}
    return Scene(shapes=[sphere(D)], materials=[P, mat.STEEL], interactions=inter, walls=walls, law=law,
                 effects=Effects(gravity=False, friction=friction > 0, rotation=True), dt=1e-6, dtype="float64")


def _square(z=0.0, half=0.1):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def _newton(rec, v0, mass, dt, k=0):
    """Σ recorded contact forces on particle k vs m Δv/Δt of the same steps (no gravity)."""
    v = np.concatenate([np.asarray(v0)[None], rec["velocity"][:, k]])
    return mass * np.diff(v, axis=0) / dt


def _velocity(state, n_contacts, params=None):
    return {"velocity": state.velocity}


vel_record = contact_record((0,), also=_velocity)


def test_record_is_only_a_record_function_of_the_runner():
    with pytest.raises(ValueError, match="^particles"):
        contact_record([])
    with pytest.raises(ValueError, match="^max_pairs"):
        contact_record([0], max_pairs=0)
    assert contact_record([0, 2]) == contact_record((0, 2))     # hashable: part of the compile cache key


@pytest.mark.parametrize("law", ["hooke", "hertz"])
def test_sphere_on_plate_force_is_the_law_of_the_recorded_overlap(law):
    """A sphere hits a plane (wall 0) while a mesh floor 1 mm lower (wall 1) stays clear;
    obliquely, with friction, sliding throughout (v_t = 4 v_n, μ = 0.2)."""
    walls = [plane([0, 0, 0], [0, 0, 1], material=1)] + mesh_walls(_square(-1e-3), material=1)
    e, mu = 0.6, 0.2
    scene = _floor_scene(law, e, mu, walls)
    v0 = [0.4, 0.0, -0.1]
    st = scene.make_state(capacity=1, position=[[0.0, 0.0, D / 2 + 5e-8]], velocity=[v0])
    cfg = scene.step_config()
    _, _, rec = run_steps(cfg, scene.params(), st, 1500 if law == "hooke" else 1200, record=vel_record)
    rec = jax.tree_util.tree_map(np.asarray, rec)
    w = rec["wall"]
    assert w["overlap"].shape[1:] == (1, 2) and w["force"].shape[1:] == (1, 2, 3)
    on = w["touching"][:, 0, 0]
    assert on.sum() > 100 and not w["touching"][:, 0, 1].any()     # the mesh patch never touched
    assert w["overlap"][on, 0, 0].min() > 0 and (w["overlap"][~on, 0, 0] == 0).all()
    d = w["overlap"][on, 0, 0]
    vn = -np.sum(w["relative_velocity"][on, 0, 0] * w["normal"][on, 0, 0], -1)      # approach speed
    if law == "hooke":
        expected = K * d + 2 * _zeta(e) * math.sqrt(K * MASS) * vn
    else:
        e_star = mat.effective_youngs_modulus(P, mat.STEEL)
        expected = 4 / 3 * e_star * math.sqrt(D / 2) * d**1.5       # + the Tsuji dashpot:
        from jaxbreak.physics.laws import hertz_damping_coefficient
        sn = 2 * e_star * np.sqrt(D / 2 * d)
        expected = np.maximum(expected + 2 * math.sqrt(5 / 6) * hertz_damping_coefficient(e)
                              * np.sqrt(sn * MASS) * vn, 0)
    fn = w["normal_force"][on, 0, 0]
    assert fn == pytest.approx(expected, rel=1e-9, abs=1e-9 * np.abs(expected).max())
    np.testing.assert_allclose(w["normal"][on, 0, 0], np.tile([0, 0, 1.0], (on.sum(), 1)), atol=1e-15)
    # Coulomb in gross sliding: |F_t| = μ max(F_n, 0), against the contact point's slip
    ft = w["tangential_force"][on, 0, 0]
    slip = w["relative_velocity"][on, 0, 0] - vn[:, None] * 0       # tangential part below
    slip = slip - np.sum(slip * w["normal"][on, 0, 0], -1)[:, None] * w["normal"][on, 0, 0]
    np.testing.assert_allclose(np.linalg.norm(ft, axis=1), mu * np.maximum(fn, 0), rtol=1e-9, atol=1e-12)
    assert (np.sum(ft * slip, -1) <= 1e-12).all()
    # the recorded total force is what changed the particle's velocity (Newton's 2nd law)
    total = w["force"][:, 0].sum(1)
    np.testing.assert_allclose(total, _newton(rec, v0, MASS, cfg.dt), rtol=1e-7, atol=1e-9 * np.abs(total).max())
    # the contact point: R - s δ from the centre, s the sphere's compliance share of δ (on the
    # surface of a rigid plate; this steel one takes (1 - s) = 1.1e-3 of the overlap)
    c = [(1 - m.poisson_ratio**2) / m.youngs_modulus for m in (mat.STEEL, P)]
    s = c[1] / (c[0] + c[1])
    assert 1e-4 < 1 - s < 1e-2
    np.testing.assert_allclose(w["point"][on, 0, 0, 2], -(1 - s) * d, rtol=1e-9, atol=1e-18)
    assert (rec["n_contacts"][:, 0] == on).all()


def test_pair_forces_equal_and_opposite_through_simulate():
    """Three spheres: 0 and 1 collide obliquely (with spin), 2 is far away; 0 also lies
    against the floor.  Recording (0, 1): their common contact is seen from both sides with
    opposite force, normal and relative velocity, the partner named, and the particles'
    velocity change equals the recorded total force on each."""
    scene = Scene(shapes=[sphere(D)], materials=[P, mat.STEEL],
                  interactions={("particle", "particle"): mat.Interaction(0.7, 0.3, stiffness=K),
                                ("particle", "steel"): mat.Interaction(0.7, 0.3, stiffness=K)},
                  walls=[plane([0, 0, 0], [0, 0, 1], material=1)], law="hooke",
                  effects=Effects(gravity=False, particle_contact=True, rotation=True), dt=1e-6, dtype="float64")
    x = D / 2 + 2e-8
    v0 = np.array([[0.05, 0.0, -0.02], [-0.3, 0.1, 0.0], [0.0, 0.0, 0.0]])
    n = np.array([1.0, 0.15, 0.1]) / np.linalg.norm([1.0, 0.15, 0.1])
    st = scene.make_state(capacity=3, position=[[0, 0, x], np.array([0, 0, x]) + (D + 1e-7) * n, [0.2, 0.2, 0.05]],
                          velocity=v0, angular_velocity=[[0, 0, 0], [0, 0, 30.0], [0, 0, 0]])
    res = simulate(scene, st, 800, chunk_steps=400, record=contact_record([0, 1], max_pairs=2, also=_velocity))
    r = res.records
    pr, wl = r["pair"], r["wall"]
    assert pr["overlap"].shape[1:] == (2, 2) and wl["overlap"].shape[1:] == (2, 1)
    on = pr["touching"][:, 0, 0]
    assert on.sum() > 50 and wl["touching"][:, 0, 0].sum() > 50            # both contacts happened
    assert (pr["partner"][on, 0, 0] == 1).all() and (pr["partner"][on, 1, 0] == 0).all()
    assert (pr["touching"][:, 1, 0] == on).all() and not pr["touching"][:, :, 1].any()
    assert (pr["partner"][~on, 0, 0] == 3).all()                           # none = C
    for key in ("force", "normal", "relative_velocity", "tangential_force"):
        np.testing.assert_allclose(pr[key][on, 0, 0], -pr[key][on, 1, 0], rtol=0, atol=1e-15)
    for key in ("overlap", "normal_force", "point"):
        np.testing.assert_allclose(pr[key][on, 0, 0], pr[key][on, 1, 0], rtol=0, atol=1e-15)
    fn = pr["normal_force"][on, 0, 0]
    d = pr["overlap"][on, 0, 0]
    vn = -np.sum(pr["relative_velocity"][on, 0, 0] * pr["normal"][on, 0, 0], -1)
    expected = K * d + 2 * _zeta(0.7) * math.sqrt(K * MASS / 2) * vn              # m* = m/2
    np.testing.assert_allclose(fn, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    assert np.abs(pr["tangential_force"][on, 0, 0]).max() > 0.01 * np.abs(fn).max()   # friction acted
    for k in (0, 1):      # all the force on each particle is in its record (wall + pairs)
        total = pr["force"][:, k].sum(1) + wl["force"][:, k].sum(1)
        np.testing.assert_allclose(total, _newton(r, v0[k], MASS, scene.dt, k), rtol=1e-7,
                                   atol=1e-9 * np.abs(total).max())


def test_more_pair_contacts_than_max_pairs_fails_the_run():
    scene = Scene(shapes=[sphere(D)], materials=[P], interactions={("particle", "particle"):
                                                                   mat.Interaction(0.7, 0.0, stiffness=K)},
                  law="hooke", effects=Effects(gravity=False, particle_contact=True, friction=False),
                  dt=1e-6, dtype="float64")
    st = scene.make_state(capacity=3, position=[[0, 0, 0], [D - 1e-6, 0, 0], [-D + 1e-6, 0, 0]])
    with pytest.raises(SimulationError, match="max_pairs"):
        simulate(scene, st, 5, chunk_steps=5, record=contact_record([0], max_pairs=1))
    params = scene.params()
    final, _, rec = run_steps(scene.step_config(), params, st, 2, pairs=allocate_pairs(scene, params, st),
                              record=contact_record([0, 1], max_pairs=2))
    assert int(final.errors) == 0
    partner = np.asarray(rec["pair"]["partner"])
    assert np.asarray(rec["pair"]["touching"][:, 0]).all() and sorted(partner[0, 0]) == [1, 2]
    assert (partner[:, 1, 0] == 0).all() and (partner[:, 1, 1] == 3).all()
