"""The separation cache of polyhedron pairs (``PairState.gap``, :mod:`jaxbreak.step.pairs`):
a pair whose tests proved the bodies apart is not tested again until they may have moved
that far.

References, independent of the cache: the exact Gauss-map SAT (overlap or not) of every
pair the cache skips, at every step of a colliding cluster; and the same head-on collision
run without the cache (face-to-face, where the face SAT is exact, so the two runs must
agree bitwise).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.broadphase.contact_lists import allocate_pairs, candidate_pairs, pair_capacities_for, pair_entries
from jaxbreak.core import quaternion as quat
from jaxbreak.core.quaternion import random_np
from jaxbreak.physics import narrowphase as nph
from jaxbreak.step import make_step
from jaxbreak.step.forces import particle_geometry
from jaxbreak.step.pairs import remaining_separation
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, convex_polyhedron


def _scene(shapes, dtype, dt):
    p = mat.Material("p", 2000.0, 0.25, 1e7)
    return Scene(shapes=shapes, materials=[p], interactions={("p", "p"): mat.Interaction(0.5, 0.3, stiffness=1e6)},
                 effects=Effects(gravity=False, walls=False, particle_contact=True), stiffness=1e6, dt=dt,
                 dtype=dtype, allow_large_dt=True, exact_polyhedra=False)


def _sized(scene, params, state, pairs):
    cfg = scene.step_config()
    # every class list as long as all its candidates: the cache is what is tested, not sizing
    n = int(np.sum(np.asarray(pairs.nbrs.idx) < state.capacity)) + 8
    B = len(cfg.pair_buckets)
    return dataclasses.replace(cfg, pair_capacity=(n,) * B, sat_capacity=(n,) * B)


def _exact_depth(params, state, i, j):
    feats = {k: v[state.shape_id] for k, v in params.shapes.features.items()}
    world = jax.vmap(nph.transform_features)(feats, quat.to_matrix(state.orientation), state.position)
    side = lambda k: {key: v[k] for key, v in world.items()}
    return jax.vmap(lambda a, b: nph.polyhedron_polyhedron(a, b)[0])(side(i), side(j))


_exact_depth_jit = jax.jit(_exact_depth)


def test_skipped_pairs_never_overlap_in_a_colliding_cluster():
    """A dense cluster of fragment-like hulls converging on its centre (every pair closes at
    up to ~10 m/s, tens of micrometres a step): at each of 80 steps, every pair the cache
    skips is separated by the exact SAT; the cache skips most pairs, pairs collide, and
    pairs it skipped at one step touch at a later one (the gaps run out in time)."""
    rng = np.random.default_rng(3)
    shapes = [convex_polyhedron(rng.normal(size=(nv, 3)) * np.array([1.0, 0.55, 0.3]) * 0.006)
              for nv in (8, 14, 20, 30, 60)]
    scene = _scene(shapes, "float64", 2e-6)
    n = 90
    x = rng.uniform(-0.027, 0.027, (n, 3))
    state = scene.make_state(capacity=n, position=x, shape_id=rng.integers(0, len(shapes), n),
                             orientation=random_np(rng, n), velocity=-120.0 * x + rng.normal(0, 0.5, (n, 3)),
                             angular_velocity=rng.normal(0, 200, (n, 3)), max_initial_overlap=None)
    params = scene.params()
    pairs = allocate_pairs(scene, params, state)
    assert pairs.gap is not None                       # on by default where pairs go by size class
    cfg = _sized(scene, params, state, pairs)
    step = jax.jit(make_step(cfg))

    @jax.jit
    def skipped(state, pairs):
        geo = particle_geometry(cfg, params, state)
        i, j, entry, _ = pair_entries(pairs, state.position, geo.radius, state.alive)
        return i, j, (remaining_separation(pairs, state, geo, i, j, entry, cfg.dt) > 0) & (j < state.capacity)

    skipped_before, skip_counts, touching, late = set(), [], 0, 0
    for _ in range(80):
        i, j, skip = map(np.asarray, skipped(state, pairs))
        if skip.any():   # padded to a power of two (few compiles) with a pair that is apart
            m = int(skip.sum())
            size = 1 << max(8, (m - 1).bit_length())
            pad = lambda x: np.concatenate([x[skip], np.full(size - m, x[skip][0])])
            depth = np.asarray(_exact_depth_jit(params, state, jnp.asarray(pad(i)), jnp.asarray(pad(j))))
            assert np.all(depth <= 1e-12), depth.max()
        skip_counts.append(skip.sum() / max(1, np.sum(j < n)))
        skipped_before |= set(zip(i[skip].tolist(), j[skip].tolist()))
        state, pairs, n_contacts = step(params, state, pairs)
        assert int(state.errors) == 0 and not bool(pairs.nbrs.error)
        touch = np.asarray(pairs.spring).any(axis=-1)       # pairs in contact hold a spring
        ci, cj = map(np.asarray, candidate_pairs(pairs))
        now = set(zip(ci[touch].tolist(), cj[touch].tolist()))
        touching += len(now)
        late += len(now & skipped_before)
    print("skipped share (median)", np.median(skip_counts), "touching pair-steps", touching, "of them skipped before", late)
    assert np.median(skip_counts) > 0.5, np.median(skip_counts)
    assert touching > 100 and late > 10, (touching, late)


def _prism(sides=12, radius=0.012, height=0.01):
    """A regular prism (2 x sides vertices: a larger size class than a cube) and the body
    axis its caps are normal to (its principal frame may put the axis anywhere)."""
    t = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(t), radius * np.sin(t)], 1)
    pts = np.concatenate([np.c_[ring, np.full(sides, -height / 2)], np.c_[ring, np.full(sides, height / 2)]])
    shape = convex_polyhedron(pts)
    axis = [k for k in range(3) if len(np.unique(np.round(shape.vertices[:, k], 9))) == 2]
    assert len(axis) == 1
    return shape, axis[0]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_head_on_collision_equals_the_uncached_run(dtype):
    """A cube and a prism of another size class approach cap to face at 2 m/s from 1 mm
    apart, collide and rebound: with the cache the run equals the uncached one bitwise (face
    to face the face SAT is exact, so a pair the cache skips is one the uncached step finds
    apart too), the cache did skip the pair on the way in and out, and they collided."""
    prism, k = _prism()
    scene = _scene([box((0.01, 0.01, 0.01)), prism], dtype, 1e-6)
    cfg0 = scene.step_config()
    assert cfg0.pair_buckets is not None and len(cfg0.pair_buckets) == 2
    e = np.eye(3)[k]
    state = scene.make_state(capacity=4, position=[0 * e, (0.005 + 0.005 + 0.001) * e], shape_id=[0, 1],
                             velocity=[e, -e], max_initial_overlap=None)   # bounding spheres overlap
    params = scene.params()
    runs = []
    for cache in (True, False):
        pairs = allocate_pairs(scene, params, state, separation_cache=cache)
        cfg = _sized(scene, params, state, pairs)
        step = jax.jit(make_step(cfg))
        s, p, gaps = state, pairs, []
        for _ in range(1500):
            s, p, _ = step(params, s, p)
            gaps.append(0.0 if p.gap is None else float(jnp.max(p.gap)))
        assert int(s.errors) == 0
        runs.append((s, np.array(gaps)))
    (a, gaps), (b, _) = runs
    for name in ("position", "velocity", "orientation", "angular_velocity"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)
    v = np.asarray(a.velocity) @ e
    assert v[1] - v[0] > 0.5, v                               # rebounded: now moving apart
    assert (gaps[:200] > 0).sum() > 100 and (gaps[-200:] > 0).sum() > 100   # skipped before and after


def test_a_new_particle_in_a_slot_forgets_its_gaps_and_sizing_counts_only_tested_pairs():
    """A slot whose key changed (a fragment or a fed particle took it) has no proven gap;
    the capacity measurement counts only the pairs the step will test."""
    rng = np.random.default_rng(4)
    shapes = [convex_polyhedron(rng.normal(size=(nv, 3)) * 0.006) for nv in (8, 30)]
    scene = _scene(shapes, "float64", 1e-6)
    n = 60
    state = scene.make_state(capacity=n, position=rng.uniform(-0.02, 0.02, (n, 3)),
                             shape_id=rng.integers(0, 2, n), orientation=random_np(rng, n), max_initial_overlap=None)
    params = scene.params()
    pairs = allocate_pairs(scene, params, state)
    cfg = _sized(scene, params, state, pairs)
    before = sum(pair_capacities_for(cfg, params, state, pairs, multiplier=1.0)[0])
    state1, pairs1, _ = jax.jit(make_step(cfg))(params, state, pairs)
    after = sum(pair_capacities_for(cfg, params, state1, pairs1, multiplier=1.0)[0])
    assert after < before, (after, before)
    geo = particle_geometry(cfg, params, state1)
    i, j, entry, _ = pair_entries(pairs1, state1.position, geo.radius, state1.alive)
    remaining = np.asarray(remaining_separation(pairs1, state1, geo, i, j, entry, cfg.dt))
    live = np.asarray(j) < n
    assert (remaining[live] > 0).sum() > 10
    k = int(np.asarray(i)[live][np.argmax(remaining[live])])         # a slot with a proven gap
    reborn = state1.replace(key=state1.key.at[k].set(state1.key[k] + 1))
    again = np.asarray(remaining_separation(pairs1, reborn, geo, i, j, entry, cfg.dt))
    mine = live & ((np.asarray(i) == k) | (np.asarray(j) == k))
    assert np.all(again[mine] <= 0) and np.array_equal(again[live & ~mine], remaining[live & ~mine])
