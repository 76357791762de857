"""Run by tests/runner/test_code_memory.py in its own process (the release clears every jax
cache of the process it runs in): a run that frees all compiled programs before each of its
compiles equals a run that keeps them, bit for bit, and the release frees memory mappings."""
import json
import sys

import numpy as np

import jaxbreak.runner as runner
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import box_walls


def run():
    inter = {("p", "p"): mat.Interaction(0.5, 0.5, stiffness=1e5), ("p", "steel"): mat.Interaction(0.5, 0.5, stiffness=1e5)}
    scene = Scene(shapes=[sphere(0.02)], materials=[mat.Material("p", 2000.0, 0.25, 1e7), mat.STEEL],
                  interactions=inter, walls=box_walls([-0.1, -0.1, 0], [0.1, 0.1, 0.2], material=1),
                  effects=Effects(particle_contact=True), stiffness=1e5, dt=2e-5)
    state = scene.make_state(capacity=3, position=[[0, 0, 0.03], [0.01, 0, 0.08], [-0.01, 0.005, 0.13]])
    res = runner.simulate(scene, state, 700, chunk_steps=300)      # chunks of 300 and 100: 2 programs
    return np.asarray(res.state.position), res.timings["compiles"]


def main():
    kept, n_kept = run()
    before = runner.memory_maps()[0]
    released = []
    real = runner.release_code_near_map_limit
    runner.release_code_near_map_limit = lambda **kw: released.append(real(fraction=0.0)) or released[-1]
    runner.clear_compiled()
    freed, n_freed = run()
    after = runner.memory_maps()[0]
    print(json.dumps({"equal": bool(np.array_equal(kept, freed)), "compiles": [n_kept, n_freed],
                      "released": released, "maps_before": before, "maps_after": after}))


if __name__ == "__main__":
    sys.exit(main())
