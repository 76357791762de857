"""Rigid-body dynamics, conservation laws, hard cases, transformations (issue: core engine)."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.world import materials as mat
from jaxbreak.core import quaternion as quat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.scenes.drop import DropOptions, drop_scene
from jaxbreak.world.shapes import box, convex_polyhedron, sphere, uv_sphere
from jaxbreak.observables import kinetic_energy
from jaxbreak.step import make_step
from jaxbreak.runner import run_steps, simulate


def record_z(state, n_contacts, params=None):
    return {"z": state.position[0, 2], "vz": state.velocity[0, 2], "ke": kinetic_energy(state),
            "c": n_contacts[0], "L": angular_momentum(state), "w": state.angular_velocity[0]}


def angular_momentum(state):
    rot = quat.to_matrix(state.orientation)
    w_body = jnp.einsum("cji,cj->ci", rot, state.angular_velocity)
    return jnp.einsum("cij,cj->ci", rot, state.inertia * w_body)[0]


def test_elastic_bounces_conserve_energy():
    """e = 1, no friction: apex heights of 10 bounces equal the drop height within 0.1 %."""
    opts = DropOptions(restitution=1.0, friction=0.0, stiffness=1e5, dtype="float64", dt=4e-5)
    scene = drop_scene(opts)
    h0 = 0.1
    state = scene.make_state(capacity=1, position=[[0, 0, 0.02 + h0]])
    n = int(10.3 * 2 * math.sqrt(2 * h0 / 9.81) / scene.dt)
    _, _, rec = run_steps(scene.step_config(), scene.params(), state, n, record=record_z)
    z = np.asarray(rec["z"]) - 0.02
    vz = np.asarray(rec["vz"])
    apex = np.nonzero((vz[:-1] > 0) & (vz[1:] <= 0))[0]
    assert len(apex) >= 10
    np.testing.assert_allclose(z[apex[:10]], h0, rtol=1e-3)


def free_body_scene(shape, dtype="float64", dt=1e-4):
    m = mat.Material("m", 1000.0, 0.25, 1e7)
    return Scene(shapes=[shape], materials=[m], interactions={}, walls=[],
                 effects=Effects(gravity=False, walls=False, friction=False), dt=dt, dtype=dtype)


def test_torque_free_asymmetric_body_conserves_momentum_and_energy():
    scene = free_body_scene(box([0.01, 0.02, 0.03]))
    # spin close to the unstable intermediate axis: the orientation tumbles, L must not drift
    state = scene.make_state(capacity=1, position=[[0, 0, 0]], angular_velocity=[[0.3, 20.0, 0.2]])
    _, _, rec = run_steps(scene.step_config(), scene.params(), state, 100_000, record=record_z)
    L = np.asarray(rec["L"])
    ke = np.asarray(rec["ke"])
    assert np.max(np.linalg.norm(L - L[0], axis=1)) / np.linalg.norm(L[0]) < 1e-3
    assert np.max(np.abs(ke - ke[0])) / ke[0] < 1e-3
    # it really tumbles (the spin axis moves far from L), so the test is not trivial
    w = np.asarray(rec["w"])
    cos = (w @ L[0]) / np.linalg.norm(w, axis=1) / np.linalg.norm(L[0])
    assert cos.min() < 0.95


def test_uv_sphere_volume_and_mass():
    import trimesh

    s = uv_sphere(0.040, 18)
    ref = trimesh.creation.uv_sphere(radius=0.020, count=[18, 18])
    assert s.volume == pytest.approx(ref.volume, rel=1e-12)
    assert s.mass(1455.0) == pytest.approx(1455.0 * ref.volume, rel=1e-12)
    # the paper's initial particle: 40 mm, about 47 g of sinter
    assert s.mass(1455.0) == pytest.approx(0.047, rel=0.03)


# Vertex- and edge-first landings and 30 m/s impacts of polyhedra are cases of the hard-case
# suite (jaxbreak.scenes.hard_cases, tests/step/test_hard_cases.py).


def test_polyhedron_resting_on_plate_for_one_second(dtype):
    """A box resting on the plate: no energy gain, jitter decays (does not grow)."""
    shape = box([0.03, 0.02, 0.015])
    opts = DropOptions(shape="box", stiffness=1e6, restitution=0.43, friction=0.839, dtype=dtype, dt=2e-5)
    scene = drop_scene(opts, shape)
    q = quat.from_axis_angle(np.array([1.0, 0, 0]), np.array(0.05))   # slightly tilted: it settles
    z0 = float(-(shape.vertices @ np.asarray(quat.to_matrix(q)).T)[:, 2].min()) + 1e-4
    state = scene.make_state(capacity=1, position=[[0, 0, z0]], orientation=np.asarray(q)[None])
    n = int(1.0 / scene.dt)
    final, _, rec = run_steps(scene.step_config(), scene.params(), state, n, record=record_z)
    m = shape.mass(opts.density)
    energy = np.asarray(rec["ke"]) + m * 9.81 * np.asarray(rec["z"])
    e0 = m * 9.81 * z0
    assert np.all(np.isfinite(energy)) and int(final.errors) == 0
    assert energy.max() <= e0 * (1 + 1e-4) + 1e-9
    ke = np.asarray(rec["ke"])
    early, late = ke[n // 2 - n // 10:n // 2].max(), ke[-n // 10:].max()
    assert late <= max(early, 1e-12) * 1.01
    assert late < 1e-6 * e0 / 1e-3            # at rest: kinetic energy negligible
    assert np.asarray(final.position)[0, 2] > 0.005   # stays on (not through) the plate


def _drop_setup(dtype="float64"):
    opts = DropOptions(restitution=0.6, friction=0.0, gravity=False, dtype=dtype, dt=2e-6)
    scene = drop_scene(opts)
    state = scene.make_state(capacity=1, position=[[0, 0, 0.0201]], velocity=[[0, 0, -2.0]])
    return scene, state


@pytest.mark.slow
def test_jit_vmap_eager_agree():
    scene, state = _drop_setup()
    cfg, params = scene.step_config(), scene.params()
    n = 60   # the particle is in contact from the first step on
    jitted = run_steps(cfg, params, state, n)[0]
    step = make_step(cfg)
    with jax.disable_jit():
        eager = state
        for _ in range(n):
            eager, _, _ = step(params, eager, None)
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), state)
    vm = jax.vmap(lambda s: run_steps(cfg, params, s, n)[0])(batch)
    for a, b in ((jitted.position, eager.position), (jitted.velocity, eager.velocity),
                 (jitted.position, vm.position[1]), (jitted.velocity, vm.velocity[0])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)


def test_grad_of_rebound_height_matches_finite_differences():
    scene, state = _drop_setup()
    cfg, params = scene.step_config(), scene.params()
    n = 700  # the contact lasts ~ 220 µs = 110 steps; this ends well after separation

    def rebound_height(e, k):
        pairs = dataclasses.replace(params.pairs, restitution=params.pairs.restitution.at[0, 1].set(e),
                                    stiffness=params.pairs.stiffness.at[0, 1].set(k))
        final = run_steps(cfg, dataclasses.replace(params, pairs=pairs), state, n)[0]
        return final.velocity[0, 2] ** 2 / (2 * 9.81)

    e0, k0 = 0.6, 1e7
    ge, gk = jax.grad(rebound_height, argnums=(0, 1))(e0, k0)
    fd_e = (rebound_height(e0 + 1e-5, k0) - rebound_height(e0 - 1e-5, k0)) / 2e-5
    fd_k = (rebound_height(e0, k0 * (1 + 1e-5)) - rebound_height(e0, k0 * (1 - 1e-5))) / (2e-5 * k0)
    assert float(ge) == pytest.approx(float(fd_e), rel=1e-4)
    assert float(gk) == pytest.approx(float(fd_k), rel=1e-3, abs=1e-12)


def test_hdf5_output_is_complete_and_atomic(tmp_path):
    from jaxbreak.io.results import read_result

    scene, state = _drop_setup()
    path = tmp_path / "drop.h5"
    res = simulate(scene, state, 500, chunk_steps=100, sample_every=100, output=str(path),
                   summary={"what": "drop"})
    data = read_result(str(path))
    assert data["summary"]["what"] == "drop"
    assert data["frames"]["position"].shape == (6, 1, 3)
    assert data["records"]["kinetic_energy"].shape == (500,)
    np.testing.assert_allclose(data["frames"]["position"][-1], np.asarray(res.state.position))
    assert [p.name for p in tmp_path.iterdir()] == ["drop.h5"]   # no temporary left behind


def test_effects_drop_step_traces_no_pair_or_breakage_code(monkeypatch):
    """The drop step must not even import the particle-pair or breakage stages."""
    import sys
    import types

    for name in ("jaxbreak.pairs", "jaxbreak.breakage", "jaxbreak.neighbors", "jaxbreak.narrowphase"):
        poison = types.ModuleType(name)
        poison.__getattr__ = lambda attr, _n=name: (_ for _ in ()).throw(AssertionError(f"{_n}.{attr} traced"))
        monkeypatch.setitem(sys.modules, name, poison)
    scene, state = _drop_setup()
    jaxpr = jax.make_jaxpr(lambda p, s: make_step(scene.step_config())(p, s, None)[0])(scene.params(), state)
    import re

    assert not re.search(r"\bsort\[", str(jaxpr))   # no neighbour-list sorting in a single-particle step


@pytest.mark.parametrize("make, word", [
    (lambda: box([0.01, 0.0, 0.01]), "extents"),
    (lambda: sphere(-1.0), "diameter"),
    (lambda: convex_polyhedron(np.zeros((3, 3))), "vertices"),
    (lambda: mat.Material("x", 0.0, 0.25, 1e6), "density"),
    (lambda: mat.Interaction(1.2, 0.5), "restitution"),
    (lambda: mat.Interaction(0.5, -0.5), "friction"),
])
def test_bad_input_raises_value_error_naming_parameter(make, word):
    with pytest.raises(ValueError, match=word):
        make()


def test_mesh_validation(tmp_path):
    import trimesh

    from jaxbreak.world.shapes import from_mesh

    # non-convex: an L-shaped union of two boxes
    a = trimesh.creation.box([0.02, 0.01, 0.01])
    b = trimesh.creation.box([0.01, 0.02, 0.01])
    b.apply_translation([-0.005, 0.005, 0])
    lshape = trimesh.util.concatenate([a, b])
    lshape = trimesh.boolean.union([a, b]) if trimesh.boolean.engines_available else lshape
    p = tmp_path / "l.stl"
    lshape.export(p)
    with pytest.raises(ValueError, match="convex|watertight"):
        from_mesh(str(p))
    open_mesh = trimesh.creation.box([0.01, 0.01, 0.01])
    open_mesh.update_faces(np.arange(len(open_mesh.faces) - 2))
    with pytest.raises(ValueError, match="watertight"):
        from_mesh(open_mesh)
    good = trimesh.creation.icosphere(subdivisions=1, radius=0.01)
    p2 = tmp_path / "ico.stl"
    good.export(p2)
    assert from_mesh(str(p2)).volume == pytest.approx(good.volume, rel=1e-9)


def test_capacity_and_state_validation():
    scene, _ = _drop_setup()
    with pytest.raises(ValueError, match="capacity"):
        scene.make_state(capacity=1, position=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        scene.make_state(capacity=2, position=[[0, 0, np.nan]])
    with pytest.raises(ValueError, match="shape_id"):
        scene.make_state(capacity=2, position=[[0, 0, 1.0]], shape_id=3)
    with pytest.raises(ValueError, match="material_id"):
        scene.make_state(capacity=2, position=[[0, 0, 1.0]], material_id=7)


def test_time_step_above_critical_is_refused():
    with pytest.raises(ValueError, match="dt"):
        drop_scene(DropOptions(dt=1e-4))
    scene = drop_scene(DropOptions(dt=1e-6))
    crit = scene.critical_time_step()
    with pytest.raises(ValueError, match="critical"):
        dataclasses.replace(scene, dt=crit * 1.5)
    dataclasses.replace(scene, dt=crit * 1.5, allow_large_dt=True)   # explicit override works
