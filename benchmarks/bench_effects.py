"""What simulating only the declared effects saves: the single-particle drop step (gravity,
one plate, friction) against the same particle stepped by a full-featured step (neighbour
list + particle pairs, rolling friction, rotation, breakage with a pattern library).

    python benchmarks/bench_effects.py
"""
import dataclasses
import json

from _common import machine, median_time, write_section

import numpy as np


def main(steps=2000):
    from jaxbreak.breakage.setup import BreakageSetup
    from jaxbreak.world.scene import Effects
    from jaxbreak.scenes.drop import DropOptions, drop_scene
    from jaxbreak.broadphase.contact_lists import allocate_pairs
    from jaxbreak.runner import run_steps

    import jaxbreak.breakage.model as bm
    from jaxbreak.breakage.library import build_library
    from jaxbreak.scenes.impact25 import scene_force_law
    from jaxbreak.world.shapes import uv_sphere

    classes = ("25-40", "16-25", "10-16")
    lib = build_library(uv_sphere(0.04, 8, name="25-40"), density=1455.0, size_classes=list(classes))
    A, b = scene_force_law(1e6, 0.43)
    model3 = bm.BreakageModel(size_classes=classes, initial_class="25-40",
                              knots_J_per_kg=np.array([4.0, 112.5]), probabilities=np.array([[1, 0, 0], [0.5, 0.3, 0.2]]),
                              min_energy_J_per_kg=4.0, force_law_A=A, force_law_b=b)
    setup = BreakageSetup(lib, model3)
    base = drop_scene(DropOptions(shape="uvsphere", resolution=8, dt=2e-6), lib.templates[0].replace(size_class=None))
    from jaxbreak.world.materials import Interaction

    pp = {("particle", "particle"): Interaction(0.75, 0.62, 0.5, stiffness=1e6)}
    full = dataclasses.replace(base, shapes=lib.templates, breakage=setup, class_names=lib.size_classes,
                               interactions={**base.interactions, **pp}, exact_polyhedra=False,
                               effects=Effects(gravity=True, walls=True, particle_contact=True, friction=True,
                                               rolling_friction=True, rotation=True, breakage=True))
    out = {}
    for name, sc in (("drop step (declared effects only)", base), ("full-featured step", full)):
        st = sc.make_state(capacity=2 if name.startswith("full") else 1, position=[[0, 0, 0.5]])
        cfg, params = sc.step_config(), sc.params()
        nbrs = allocate_pairs(sc, params, st) if sc.effects.particle_contact else None
        first, med = median_time(lambda: run_steps(cfg, params, st, steps, nbrs=nbrs)[0].position)
        out[name] = {"us_per_step": med / steps * 1e6, "compile_s": first - med}
    names = list(out)
    ratio = out[names[1]]["us_per_step"] / out[names[0]]["us_per_step"]
    print(json.dumps(out, indent=2), "ratio", ratio)
    write_section("effects", f"""
## Simulate only what a scene asks for

`python benchmarks/bench_effects.py` — one 40 mm UV-sphere particle (resolution 8) stepped {steps} times.
Machine: {machine()}.

| step | median µs per step | compile s |
| --- | --- | --- |
| {names[0]} | {out[names[0]]['us_per_step']:.1f} | {out[names[0]]['compile_s']:.1f} |
| {names[1]} | {out[names[1]]['us_per_step']:.1f} | {out[names[1]]['compile_s']:.1f} |

The full-featured step (polyhedron pairs with the fast face-normal SAT; the exact SAT with the
intersection point costs ~16 ms per pair of these 98-vertex shapes) costs **{ratio:.1f}x** the drop step for the same particle; the drop step's trace
contains no neighbour list, pair contact or breakage code at all (tested in `tests/test_dynamics.py`).
""")


if __name__ == "__main__":
    main()
