"""Particle-particle contacts (issue: bulk flow)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.world import materials as mat
from jaxbreak.core import quaternion as quat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import random_convex, sphere
from jaxbreak.observables import kinetic_energy
from jaxbreak.runner import simulate


def rec(state, n_contacts, params=None):
    rot = quat.to_matrix(state.orientation)
    w_body = jnp.einsum("cji,cj->ci", rot, state.angular_velocity)
    spin = jnp.einsum("cij,cj->ci", rot, state.inertia * w_body)
    orbit = jnp.cross(state.position, state.mass[:, None] * state.velocity)
    return {"p": jnp.sum(state.mass[:, None] * state.velocity, 0), "L": jnp.sum(spin + orbit, 0),
            "ke": kinetic_energy(state), "c": jnp.sum(n_contacts), "v": state.velocity}


def pair_scene(shapes, e=0.75, friction=0.5, dt=1e-6):
    s = mat.Material("sinter", 1455.0, 0.25, 10e6)
    inter = {("sinter", "sinter"): mat.Interaction(e, friction, 0.0, stiffness=1e6)}
    return Scene(shapes=shapes, materials=[s], interactions=inter, walls=[],
                 effects=Effects(gravity=False, walls=False, particle_contact=True, friction=friction > 0),
                 stiffness=1e6, dt=dt, dtype="float64")


@pytest.mark.parametrize("e", [0.5, 0.9])
def test_head_on_spheres_restitution_and_momentum(e):
    scene = pair_scene([sphere(0.04)], e=e, friction=0.0)
    st = scene.make_state(capacity=4, position=[[0, 0, 0], [0.0401, 0, 0]], velocity=[[1.0, 0, 0], [-1.0, 0, 0]])
    res = simulate(scene, st, 2000, chunk_steps=1000, record=rec)
    v = np.asarray(res.state.velocity)
    assert res.records["c"].max() == 2      # one contact, counted once for each particle
    assert (v[1, 0] - v[0, 0]) / 2.0 == pytest.approx(e, rel=0.01)
    p = res.records["p"]
    np.testing.assert_allclose(p, np.zeros_like(p), atol=1e-12)


def test_polyhedra_collision_conserves_momentum():
    """Off-centre collision of two random polyhedra with friction: p and L conserved."""
    a, b = random_convex(20, 0.03, seed=1), random_convex(24, 0.035, seed=2)
    scene = pair_scene([a, b], e=0.6, friction=0.6, dt=1e-5)
    q = quat.random_np(np.random.default_rng(4), 2)
    st = scene.make_state(capacity=3, position=[[0, 0, 0], [a.radius + b.radius + 0.001, 0.006, 0.003]],
                          shape_id=[0, 1], velocity=[[0.5, 0, 0], [-0.5, 0.1, 0]], orientation=q,
                          angular_velocity=[[0, 0, 3.0], [1.0, 0, 0]])
    res = simulate(scene, st, 1200, chunk_steps=1200, record=rec)
    assert res.records["c"].max() >= 1
    p, L, ke = res.records["p"], res.records["L"], res.records["ke"]
    np.testing.assert_allclose(p, np.broadcast_to(p[0], p.shape), atol=1e-6 * float(np.abs(p[0]).max()))
    np.testing.assert_allclose(L, np.broadcast_to(L[0], L.shape), atol=1e-6 * float(np.abs(L[0]).max()))
    assert ke.max() <= ke[0] * (1 + 1e-6)     # dissipative contact: no energy gain
    assert ke[-1] < ke[0]


def test_swapping_a_and_b_gives_the_same_motion():
    """Slot order must not matter: the same pair stored as (0,1) or (1,0)."""
    a, b = random_convex(16, 0.03, seed=5), random_convex(18, 0.03, seed=6)
    scene = pair_scene([a, b], e=0.7, friction=0.4, dt=1e-5)
    pos = [[0, 0, 0], [a.radius + b.radius, 0.004, -0.002]]
    vel = [[1.0, 0, 0], [-1.0, 0, 0.1]]
    q = quat.random_np(np.random.default_rng(9), 2)
    s1 = scene.make_state(capacity=2, position=pos, shape_id=[0, 1], velocity=vel, orientation=q)
    s2 = scene.make_state(capacity=2, position=pos[::-1], shape_id=[1, 0], velocity=vel[::-1], orientation=q[::-1])
    r1 = simulate(scene, s1, 1000, chunk_steps=1000, record=rec)
    r2 = simulate(scene, s2, 1000, chunk_steps=1000, record=rec)
    assert r1.records["c"].max() >= 2
    np.testing.assert_allclose(np.asarray(r1.state.velocity), np.asarray(r2.state.velocity)[::-1], atol=1e-10)
    np.testing.assert_allclose(np.asarray(r1.state.angular_velocity),
                               np.asarray(r2.state.angular_velocity)[::-1], atol=1e-8)


@pytest.mark.slow
def test_runner_recovers_from_neighbour_overflow_and_matches_its_twin():
    """27 spheres converge into a cluster: a list sized for the dilute start overflows; the
    runner re-allocates and re-runs the chunk (the neighbour list and the compacted list of
    overlapping pairs both overflow), and the result equals a run whose list was large
    enough from the start and whose narrow phase evaluates every candidate (no compaction)."""
    scene = pair_scene([sphere(0.02)], e=0.5, friction=0.3, dt=1.5e-5)
    g = np.arange(3) * 0.06 - 0.06
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    st = scene.make_state(capacity=27, position=pos, velocity=-pos * 30.0)
    small = simulate(scene, st, 2000, chunk_steps=500, max_neighbors=1)
    big = simulate(scene, st, 2000, chunk_steps=500, max_neighbors=26, active_capacity=None)
    assert small.reallocations >= 1 and big.reallocations == 0
    np.testing.assert_allclose(np.asarray(small.state.position), np.asarray(big.state.position), atol=1e-12)
    np.testing.assert_allclose(np.asarray(small.state.velocity), np.asarray(big.state.velocity), atol=1e-9)


def test_reallocation_doubles_only_the_size_that_overflowed():
    """A full cell segment truncates the row counts too, so after a cell overflow the width K
    is re-measured (on the chunk's end state), not doubled with it; a K overflow doubles K
    and keeps the cell capacity."""
    import dataclasses

    from jaxbreak.broadphase import neighbors as nb
    from jaxbreak.broadphase.contact_lists import allocate_pairs, reallocate_pairs

    scene = pair_scene([sphere(0.02)], dt=1.5e-5)
    g = np.arange(4) * 0.021       # within reach of their lattice neighbours (2 r + skin = 0.022)
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    st = scene.make_state(capacity=300, position=pos)     # > 256 slots: the cell method
    params = scene.params()
    pairs = allocate_pairs(scene, params, st)
    K, L = pairs.nbrs.config.max_neighbors, pairs.nbrs.config.cell_capacity
    assert pairs.nbrs.config.method == "cell" and K > 1
    flagged = lambda bit: dataclasses.replace(pairs, nbrs=dataclasses.replace(pairs.nbrs, error=jnp.asarray(bit, jnp.int32)))
    cells = reallocate_pairs(scene, params, st, flagged(nb.CELL_OVERFLOW), end_state=st).nbrs.config
    assert (cells.cell_capacity, cells.max_neighbors) == (2 * L, K)
    width = reallocate_pairs(scene, params, st, flagged(nb.NEIGHBOR_OVERFLOW), end_state=st).nbrs.config
    assert (width.cell_capacity, width.max_neighbors) == (L, 2 * K)


def test_lists_shrink_once_after_a_burst_and_the_motion_is_unchanged():
    """27 spheres converge, collide and fly apart: the lists sized for the collision are cut
    once the pairs have gone (``contact_lists.shrink_if_slack``), which drops padding only,
    so the motion equals the run that evaluates every candidate (no compaction, no cut)."""
    scene = pair_scene([sphere(0.02)], e=0.5, friction=0.3, dt=1.5e-5)
    g = np.arange(3) * 0.06 - 0.06
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    st = scene.make_state(capacity=27, position=pos, velocity=-pos * 30.0)
    cut = simulate(scene, st, 6000, chunk_steps=500)   # cut with runner._CUT_PAYBACK_CHUNKS chunks left
    ref = simulate(scene, st, 6000, chunk_steps=500, active_capacity=None)
    p = cut.pairs
    assert ref.pairs.active_slots is None
    # fewer slots than the run's most active pairs: only a cut can do that; the result
    # reports the run's maxima, not the last chunk's
    assert p.active_slots.shape[0] < int(p.max_active), (p.active_slots.shape, int(p.max_active))
    assert p.candidates.shape[0] >= int(np.sum(np.asarray(p.nbrs.idx) < 27))
    np.testing.assert_allclose(np.asarray(cut.state.position), np.asarray(ref.state.position), atol=1e-12)
    np.testing.assert_allclose(np.asarray(cut.state.velocity), np.asarray(ref.state.velocity), atol=1e-9)


def test_a_dense_list_grown_into_a_cell_list_is_sized_for_the_chunks_end():
    """A breaking charge's first list is dense (few slots); when its slots grow past the dense
    threshold, the re-allocated cell list is measured on the chunk's start (parents only) and
    raised to what its end needs (the fragments' fine cells), so the re-run of that chunk
    does not overflow its cells once more."""
    import dataclasses

    from jaxbreak.broadphase import neighbors as nb
    from jaxbreak.broadphase.contact_lists import allocate_pairs, reallocate_pairs, resize_pairs

    # a split grid (the small at most half the large) over a domain holding both states
    scene = dataclasses.replace(pair_scene([sphere(0.02), sphere(0.005)], dt=1e-6), domain=((-0.1,) * 3, (0.5,) * 3))
    params = scene.params()
    big = np.stack(np.meshgrid(*[np.arange(2) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = np.arange(6) * 0.0051   # fragments nearly touching: their fine stencils hold up to 27
    small = 0.3 + np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)[:200]

    def state(capacity, n_big, n_small):
        pos = np.concatenate([big, small])[:capacity]
        sid = np.r_[np.zeros(8, int), np.ones(len(pos) - 8, int)]
        alive = np.zeros(capacity, bool)
        alive[:n_big], alive[8:8 + n_small] = True, True
        st = scene.make_state(capacity=capacity, position=pos, shape_id=sid)
        return st.replace(alive=jnp.asarray(alive))

    old = allocate_pairs(scene, params, state(200, 8, 0))
    assert old.nbrs.config.method == "dense"
    old = resize_pairs(old, 300, 0)
    old = dataclasses.replace(old, nbrs=dataclasses.replace(old.nbrs, error=jnp.asarray(nb.NEIGHBOR_OVERFLOW, jnp.int32)))
    start, end = state(300, 8, 0), state(300, 4, 200)
    new = reallocate_pairs(scene, params, start, old, end_state=end).nbrs
    assert new.config.method == "cell" and new.config.split_radius is not None
    on_end = lambda nbrs: int(nb.update(nbrs, end.position, params.shapes.radius[end.shape_id], end.alive).error)
    assert not on_end(new) & nb.CELL_OVERFLOW, new.config.cell_capacities
    # what the start alone gives would overflow there (the case this sizing is for)
    assert on_end(allocate_pairs(scene, params, start).nbrs) & nb.CELL_OVERFLOW
