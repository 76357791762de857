"""Capacity on demand: a breakage run that starts with too few slots grows them (re-running
the chunk) and ends bit for bit where a run with enough slots from the start ends.

Independent reference: the same scene with a large fixed capacity and no growth
(``capacity=None``).  Equality is exact (not to a tolerance) because every stage masks dead
slots and breakage fills the lowest free slots first, so the slots that exist in both runs
see the same operations in the same order.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.core.errors import ErrorCode
from jaxbreak.observables import psd_record
from jaxbreak.runner import SimulationError, simulate
from jaxbreak.scenes.impact25 import ImpactOptions, impact_scene
from jaxbreak.world.state import capacity_bucket, random_orientations, resize_state

N = 4
FIELDS = ("position", "velocity", "orientation", "angular_velocity", "mass", "shape_id", "alive", "level", "key")


def _setup(dtype, velocity=15.0, replicates=None):
    opts = ImpactOptions(velocity=velocity, n_particles=N, resolution=6, dtype=dtype, delay=20)
    scene, _, _ = impact_scene(opts)
    r = scene.shapes[0].radius
    pos = np.column_stack([np.arange(N) * 0.07, np.zeros(N), np.full(N, r + 2e-4)])
    t = math.pi * math.sqrt(scene.shapes[0].mass(opts.density) / opts.stiffness)
    steps = int((2e-4 / velocity + 1.5 * t) / scene.dt) + 2 * opts.delay + 40
    steps = 4 * math.ceil(steps / 4)     # four equal chunks (steps // 4): one compiled chunk length per window

    def state(capacity, seed):
        return scene.make_state(capacity=capacity, position=pos, velocity=[0, 0, -velocity],
                                orientation=random_orientations(N, 11 + seed), seed=seed)

    if replicates is None:
        return scene, state, steps
    return scene, lambda c: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[state(c, s) for s in range(replicates)]), steps


def _same(a, b):
    """Bitwise equality of two (possibly batched) states on the slots both have."""
    c = min(a.capacity, b.capacity)
    batch = a.position.ndim - 2
    for name in FIELDS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        sl = (slice(None),) * batch + (slice(0, c),)
        if name == "key":     # a dead slot's key is never used (fragments derive theirs from the parent)
            alive = np.asarray(a.alive)[sl]
            x, y, sl = x[sl][alive], y[sl][alive], slice(None)
        np.testing.assert_array_equal(x[sl], y[sl], err_msg=name)
        for z in (x, y):      # whatever lies beyond is dead
            if name == "alive":
                assert not z[(slice(None),) * batch + (slice(c, None),)].any()
    np.testing.assert_array_equal(np.asarray(a.breakage_events), np.asarray(b.breakage_events))


_RUNS = {}


def _runs(dtype):
    """(big, grown) runs of one dtype, shared by the tests (each costs a compile)."""
    if dtype not in _RUNS:
        scene, state, steps = _setup(dtype)
        big = simulate(scene, state(1024, 3), steps, chunk_steps=steps // 4, capacity=None, record=psd_record)
        grown = simulate(scene, state(N, 3), steps, chunk_steps=steps // 4, initial_capacity=N, record=psd_record)
        _RUNS[dtype] = (big, grown)
    return _RUNS[dtype]


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_growth_equals_a_run_with_enough_slots(dtype):
    big, grown = _runs(dtype)
    assert int(big.state.breakage_events) >= 2 and int(big.state.alive.sum()) > 3 * N   # it did break
    assert grown.reallocations >= 2                      # grew several times
    assert grown.state.capacity < 1024 and grown.state.capacity == capacity_bucket(grown.state.capacity)
    _same(grown.state, big.state)
    np.testing.assert_array_equal(grown.records["class_mass"], big.records["class_mass"])   # PSD at every step
    np.testing.assert_array_equal(grown.frames["alive"][:, :grown.state.capacity],
                                  big.frames["alive"][:, :grown.state.capacity])


@pytest.mark.slow
def test_growth_under_vmap_equals_big_fixed_capacity():
    scene, batch, steps = _setup("float32", replicates=2)
    big = simulate(scene, batch(1024), steps, chunk_steps=steps // 4, capacity=None, record=psd_record)
    grown = simulate(scene, batch(N), steps, chunk_steps=steps // 4, initial_capacity=N, record=psd_record)
    assert grown.reallocations >= 1 and grown.state.position.shape[0] == 2
    _same(grown.state, big.state)
    np.testing.assert_array_equal(grown.records["class_mass"], big.records["class_mass"])


def test_spare_capacity_gives_identical_results():
    """Dead slots change nothing: a state with 20x spare slots run with that fixed
    capacity computes on a window of live slots, equals the growing run, keeps its size."""
    scene, state, steps = _setup("float32")
    _, grown = _runs("float32")
    spare = simulate(scene, state(20 * 64, 3), steps, chunk_steps=steps // 4, capacity=20 * 64, record=psd_record)
    assert spare.state.capacity == 20 * 64
    _same(grown.state, spare.state)


@pytest.mark.slow
def test_fixed_capacity_overflow_names_the_capacity_needed():
    scene, state, steps = _setup("float32")
    big, _ = _runs("float32")
    with pytest.raises(SimulationError, match=r"fixed capacity \(6\): at least (\d+)"):
        simulate(scene, state(N, 3), steps, chunk_steps=steps // 4, capacity=6, record=psd_record)
    with pytest.raises(SimulationError, match="more fragments than free slots"):
        simulate(scene, resize_state(state(N, 3), 6), steps, chunk_steps=steps // 4, capacity=None,
                 record=psd_record)
    assert int(big.state.alive.sum()) > 6


def test_bad_capacity_options_are_named():
    scene, state, steps = _setup("float32")
    for bad in ("big", 0, -3):
        with pytest.raises(ValueError, match="capacity must be"):
            simulate(scene, state(N, 0), 1, capacity=bad)
    with pytest.raises(ValueError, match="capacity \\(2\\) is below"):
        simulate(scene, state(N, 0), 1, capacity=2)
    assert int(ErrorCode.SLOT_OVERFLOW) == 2
    n_buckets = len(scene.step_config().vertex_buckets)
    for bad in ((64,) * (n_buckets + 1), (0,) * n_buckets, (1.5,) * n_buckets):
        with pytest.raises(ValueError, match="wall_capacity as a tuple must hold one positive integer per vertex"):
            simulate(scene, state(N, 0), 1, wall_capacity=bad)


def test_expected_fragment_shapes_split_the_expected_fragments_by_shape():
    """The scenes' per-bucket wall lists are sized from ``expected_fragment_shapes``: its
    split sums to ``expected_fragments`` at every energy, puts weight only on the parent
    and its patterns' fragments, and below the model's minimum energy leaves the parent."""
    scene, _, _ = _setup("float32")
    setup = scene.breakage
    tables = setup.tables("float32")
    made = set(np.asarray(tables.fragment_shape)[0].ravel().tolist()) - {-1}
    for energy in (0.0, 5.0, 50.0, 112.5, 400.0):
        split = setup.expected_fragment_shapes(energy)
        assert split.sum() == pytest.approx(setup.expected_fragments(energy), rel=1e-12)
        assert np.all(split >= 0) and set(np.flatnonzero(split).tolist()) <= made | {0}
    low = setup.expected_fragment_shapes(0.0)
    assert low[0] == 1.0 and low.sum() == 1.0


@pytest.mark.slow
def test_growth_past_the_memory_limit_fails_naming_slots_and_memory(monkeypatch):
    """Growth is capped by the memory estimate: with JAXBREAK_MAX_MEMORY between what the
    first window and the grown one need, the run fails with one message naming the slots and
    the memory instead of allocating (the windows are the ones of the shared float32 run)."""
    scene, state, steps = _setup("float32")
    start = state(N, 3)
    per_slot = sum(x.nbytes for x in jax.tree_util.tree_leaves(start)) / start.capacity
    monkeypatch.setenv("JAXBREAK_MAX_MEMORY", str(int(per_slot * 12)))     # 12 slots' worth
    with pytest.raises(SimulationError, match=r"breakage needs \d+ particle slots, about .* of memory.*JAXBREAK_MAX_MEMORY"):
        simulate(scene, start, steps, chunk_steps=steps // 4, initial_capacity=N, record=psd_record)
