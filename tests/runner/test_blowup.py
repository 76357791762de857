"""A blow-up fails at once: non-finite state is fatal before any re-allocation.

Before, a non-finite position set the neighbour list's invalid-input bit, which the runner
took for an overflow: it doubled the list and re-ran the chunk forever.  Now the run raises
after the first chunk, with no list growth.
"""
import time

import numpy as np
import pytest

from jaxbreak.core.errors import FATAL, NONFINITE, RETRYABLE, ErrorCode
from jaxbreak.runner import SimulationError, simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import box_walls


def test_blow_up_with_particle_contacts_raises_within_one_chunk():
    inter = {("p", "p"): mat.Interaction(0.5, 0.5, stiffness=1e7), ("p", "steel"): mat.Interaction(0.5, 0.5,
                                                                                                   stiffness=1e7)}
    scene = Scene(shapes=[sphere(0.02)], materials=[mat.Material("p", 2000.0, 0.25, 1e7), mat.STEEL],
                  interactions=inter, walls=box_walls([-0.02, -0.02, 0], [0.06, 0.06, 0.08], material=1, top=True),
                  effects=Effects(particle_contact=True), stiffness=1e7, dt=2e-3, allow_large_dt=True)
    g = np.stack(np.meshgrid(*[np.arange(3) * 0.0195] * 3, indexing="ij"), -1).reshape(-1, 3)
    state = scene.make_state(capacity=27, position=g + [0, 0, 0.0099])          # 0.5 mm overlaps, dt 1000x
    t0 = time.perf_counter()
    with pytest.raises(SimulationError, match="non-finite") as err:
        simulate(scene, state, 400, chunk_steps=100)
    assert time.perf_counter() - t0 < 120
    assert "step 100" in str(err.value) or "step 1" in str(err.value)


def test_error_classes_partition_the_bits():
    for bit in ErrorCode:
        classes = [bool(bit & FATAL), bool(bit & RETRYABLE), bit == ErrorCode.OUTSIDE_GRID]
        assert sum(classes) == 1, bit
    assert NONFINITE & FATAL == NONFINITE


def _drop_scene():
    inter = {("p", "steel"): mat.Interaction(0.5, 0.5, stiffness=1e5)}
    scene = Scene(shapes=[sphere(0.02)], materials=[mat.Material("p", 2000.0, 0.25, 1e7), mat.STEEL],
                  interactions=inter, walls=box_walls([-0.1, -0.1, 0], [0.1, 0.1, 0.2], material=1),
                  effects=Effects(particle_contact=False), stiffness=1e5, dt=2e-5)
    state = scene.make_state(capacity=2, position=[[0, 0, 0.015], [0.05, 0, 0.015]])
    return scene, state


def _injecting(monkeypatch, times):
    """Wrap the runner's compiled chunk: its first ``times`` runs report a wall-list overflow
    together with a non-finite state (what a contact the full list dropped can cause)."""
    import jaxbreak.runner as runner

    real, calls = runner._executable, []

    def executable(cfg, n, record, batched, args, timings):
        exe = real(cfg, n, record, batched, args, timings)

        def run(*a):
            state, pairs, rec = exe(*a)
            calls.append(cfg.wall_capacity)
            if len(calls) <= times:
                state = state.replace(errors=state.errors | int(ErrorCode.NAN | ErrorCode.WALL_OVERFLOW))
            return state, pairs, rec
        return run

    monkeypatch.setattr(runner, "_executable", executable)
    return calls


def test_non_finite_with_a_capacity_overflow_is_grown_and_re_run_once(monkeypatch):
    """A chunk that overflowed the wall list and went non-finite is re-run with a grown list
    (the dropped contact may be the cause); the re-run is clean, so the run completes."""
    scene, state = _drop_scene()
    calls = _injecting(monkeypatch, times=1)
    res = simulate(scene, state, 40, chunk_steps=20, wall_capacity=1)
    assert int(res.state.errors) == 0 and res.reallocations == 1
    assert len(calls) == 3 and calls[1] != calls[0]          # the re-run had the grown list


def test_non_finite_again_after_the_re_run_is_a_blow_up(monkeypatch):
    """A state that blows up again with room is reported after one re-run (no growth loop)."""
    scene, state = _drop_scene()
    calls = _injecting(monkeypatch, times=10)
    with pytest.raises(SimulationError, match="non-finite"):
        simulate(scene, state, 40, chunk_steps=20, wall_capacity=1)
    assert len(calls) == 2
