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
