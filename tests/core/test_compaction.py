"""Compacted contact lists: the narrow phase runs only on the particle-plane entries and
particle pairs whose bounding spheres reach each other (issue: bulk flow, throughput).

References: numpy's flatnonzero / cumsum for the compaction itself, and for the physics
the same scene evaluated on every entry (no compaction), which must give the same motion.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.world import materials as mat
from jaxbreak.broadphase import neighbors as nb
from jaxbreak.core import compaction
from jaxbreak.broadphase.contact_lists import allocate_pairs
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere
from jaxbreak.runner import SimulationError, run_steps, simulate
from jaxbreak.broadphase.contact_lists import wall_capacity_for
from jaxbreak.core.errors import ErrorCode
from jaxbreak.world.walls import box_walls, rectangle

_compact = jax.jit(compaction.compact_mask, static_argnums=1)


@pytest.mark.parametrize("shape", [(1, 1), (7, 3), (2000, 5), (300, 40)])
def test_compact_mask_matches_flatnonzero(shape):
    rng = np.random.default_rng(sum(shape))
    mask = rng.uniform(size=shape) < 0.3
    ref = np.flatnonzero(mask.reshape(-1))
    for cap in (1, max(1, len(ref) // 2), len(ref) + 7):
        slots, count = _compact(jnp.asarray(mask), cap)
        expect = np.full(cap, mask.size)
        expect[:min(cap, len(ref))] = ref[:cap]
        assert int(count) == len(ref)          # count > cap is how callers detect overflow
        np.testing.assert_array_equal(np.asarray(slots), expect)


def test_prefix_sum_is_exact():
    counts = np.random.default_rng(3).integers(0, 60, 100_003).astype(np.int32)
    got = jax.jit(compaction.inclusive_prefix_sum, static_argnums=1)(jnp.asarray(counts), 60 * counts.size)
    np.testing.assert_array_equal(np.asarray(got), np.cumsum(counts))


@pytest.mark.parametrize("shape", [(1, 1), (5, 127), (33, 4950)])
def test_row_prefix_sum_is_exact(shape):
    # rows as long as a neighbour-list build's candidates (25 segments x 198), and short ones
    counts = np.random.default_rng(shape[1]).integers(0, 3, shape).astype(np.int32)
    got = jax.jit(compaction.row_prefix_sum)(jnp.asarray(counts))
    np.testing.assert_array_equal(np.asarray(got), np.cumsum(counts, axis=1))


def _mixed_scene(particle_contact=True):
    """Spheres and boxes falling into a box with a one-sided shelf (rectangle) inside."""
    p = mat.Material("particle", 1455.0, 0.25, 1e7)
    inter = {("particle", "steel"): mat.Interaction(0.5, 0.5, 0.0, stiffness=1e6),
             ("particle", "particle"): mat.Interaction(0.6, 0.4, 0.0, stiffness=1e6)}
    walls = box_walls([0, 0, 0], [0.2, 0.2, 0.6], material=1)
    walls.append(rectangle([0.1, 0.05, 0.08], [0, 0, 1], [1, 0, 0], [0.1, 0.05], material=1, name="shelf"))
    scene = Scene(shapes=[sphere(0.02), box([0.03, 0.025, 0.02])], materials=[p, mat.STEEL], interactions=inter,
                  walls=walls, effects=Effects(particle_contact=particle_contact), stiffness=1e6, dt=1.5e-5, dtype="float64",
                  exact_polyhedra=False, domain=((-0.05, -0.05, -0.05), (0.25, 0.25, 0.7)))
    rng = np.random.default_rng(0)
    g = np.arange(3) * 0.06 + 0.04
    pos = np.stack(np.meshgrid(g, g, [0.035, 0.11], indexing="ij"), -1).reshape(-1, 3) + rng.uniform(-3e-3, 3e-3, (18, 3))
    vel = rng.uniform(-0.4, 0.4, pos.shape) - [0, 0, 0.5]
    # two dead slots at the end
    state = scene.make_state(capacity=20, position=pos, velocity=vel, shape_id=np.array([0, 1] * 9))
    return scene, state


def _assert_same_motion(run, ref):
    assert int(run.state.errors) == 0
    np.testing.assert_allclose(np.asarray(run.state.position), np.asarray(ref.state.position), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(run.state.velocity), np.asarray(ref.state.velocity), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(run.state.wall_spring != 0), np.asarray(ref.state.wall_spring != 0))


@pytest.mark.slow
def test_compacted_walls_and_pairs_equal_all_entries_and_recover_from_overflow():
    """With particle contacts the wall list is re-selected and the list's pairs compacted
    into candidates at each neighbour-list build, and the candidates whose bounding spheres
    overlap are compacted every step."""
    scene, state = _mixed_scene()
    ref = simulate(scene, state, 6000, chunk_steps=2000, wall_capacity=None, active_capacity=None)
    assert ref.nbrs.wall_slots is None and ref.nbrs.active_slots is None
    touching = np.asarray(ref.state.position)[:18, 2] < 0.05      # many rest on the floor or shelf
    assert touching.sum() >= 3
    # capacities of one entry: the lists overflow, the runner grows them and re-runs chunks
    small = simulate(scene, state, 6000, chunk_steps=2000, wall_capacity=1, active_capacity=1, candidate_capacity=1)
    assert small.reallocations >= 2
    assert small.nbrs.wall_slots.shape[0] > 1 and small.nbrs.active_slots.shape[0] > 1
    assert small.nbrs.candidates.shape[0] >= int(np.sum(np.asarray(small.nbrs.nbrs.idx) < 20))
    for run in (small, simulate(scene, state, 6000, chunk_steps=2000)):
        _assert_same_motion(run, ref)


@pytest.mark.slow
def test_walls_only_scene_selects_entries_every_step():
    """Without a neighbour list the wall stage compacts the entries in reach every step."""
    scene, state = _mixed_scene(particle_contact=False)
    ref = simulate(scene, state, 6000, chunk_steps=2000, wall_capacity=None)
    assert ref.config.wall_capacity is None
    small = simulate(scene, state, 6000, chunk_steps=2000, wall_capacity=1)
    assert small.reallocations >= 1 and small.config.wall_capacity > 1   # grown (to the need at once)
    for run in (small, simulate(scene, state, 6000, chunk_steps=2000)):
        _assert_same_motion(run, ref)


def test_wall_overflow_is_never_silent():
    scene, state = _mixed_scene(particle_contact=False)
    cfg, params = scene.step_config(), scene.params()
    assert wall_capacity_for(cfg, params, state) >= 1
    final, _, _ = run_steps(dataclasses.replace(cfg, wall_capacity=1), params, state, 2000)
    assert int(final.errors) & ErrorCode.WALL_OVERFLOW
    with pytest.raises(SimulationError, match="wall-contact capacity"):
        # the runner re-runs an overflowing chunk, unless the input already carries the bit
        simulate(scene, final, 10)
    # with particle contacts: the list selected at each build raises its own sticky bit
    scene, state = _mixed_scene()
    cfg, params = scene.step_config(), scene.params()
    _, nbrs, _ = run_steps(cfg, params, state, 2000, nbrs=allocate_pairs(scene, params, state, wall_capacity=1))
    assert int(nbrs.nbrs.error) & nb.WALL_LIST_OVERFLOW and bool(nb.did_overflow(nbrs.nbrs))


@pytest.mark.parametrize("option", ["wall_capacity", "active_capacity"])
@pytest.mark.parametrize("value", [0, -3, 2.5, "big", True])
def test_bad_capacity_options_name_the_parameter(option, value):
    scene, state = _mixed_scene()
    with pytest.raises(ValueError, match=option):
        simulate(scene, state, 1, **{option: value})
    no_planes = dataclasses.replace(scene, effects=dataclasses.replace(scene.effects, walls=False))
    # an option the scene does not use is still checked
    with pytest.raises(ValueError, match=option):
        simulate(no_planes, no_planes.make_state(capacity=2, position=[[0, 0, 0.1], [0.1, 0, 0.1]]), 1,
                 **{option: value})
    walls_only, st = _mixed_scene(particle_contact=False)
    if option == "wall_capacity":
        with pytest.raises(ValueError, match=option):
            simulate(walls_only, st, 1, **{option: value})


def test_map_filled_evaluates_only_the_chunks_that_hold_entries():
    """The result equals ``fn`` on every chunk that holds one of the first ``count`` entries,
    and the last entry's output (a list's padding) everywhere past them: the chunks past the
    count are not evaluated (counts 0, within the first chunk, across chunks, full, beyond)."""
    from jaxbreak.core.compaction import map_filled

    M, chunk = 37, 8
    calls = []

    def fn(e):
        calls.append(e.shape)
        return {"twice": 2 * e, "sq": (e * e).astype(jnp.float32)}

    run = jax.jit(lambda e, n: map_filled(fn, e, n, chunk))
    entries = np.arange(M, dtype=np.int32) * 3
    for n in (0, 5, 17, 37, 50):
        got = run(jnp.asarray(entries), jnp.asarray(n, jnp.int32))
        done = min(M, -(-min(n, M) // chunk) * chunk)
        expected = np.where(np.arange(M) < done, entries, entries[-1])
        np.testing.assert_array_equal(np.asarray(got["twice"]), 2 * expected)
        np.testing.assert_array_equal(np.asarray(got["sq"]), (expected * expected).astype(np.float32))
    assert sorted(set(calls)) == [(1,), (chunk,)]        # traced on chunks, never on all M
