"""The cases of ``test_domains.py``, run in one subprocess with 4 forced host devices
(``XLA_FLAGS`` must be set before jax is imported, so they cannot run in the pytest process).

Usage: ``python domains_cases.py OUT_DIR``; writes ``OUT_DIR/arrays.npz`` (each case's
one-device reference and decomposed final states) and ``OUT_DIR/info.json`` (what each
decomposed run did: chunks, re-runs, migrations, owned and ghost counts).
"""
import json
import os
import sys
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

FIELDS = ("position", "velocity", "orientation", "angular_velocity", "wall_spring", "alive", "mass")


def bed(shape: str, sides: tuple, dtype: str, seed: int = 0):
    """A bed of the throughput benchmark's material (``jaxbreak.scenes.bench``), packed closer
    (lattice spacing 1.02 d for spheres, 35 mm for its 24-vertex polyhedra, whose largest
    extent is 34 mm) so that particles meet within a few hundred steps, with random
    velocities (|v_i| <= 1 m/s, 1 m/s more downwards) and orientations: particles collide,
    settle towards the floor and cross the sub-domain borders."""
    from jaxbreak.scenes.bench import D, BenchOptions, bench_scene
    from jaxbreak.world.state import random_orientations

    scene, _ = bench_scene(BenchOptions(n=max(sides) ** 3, shape=shape, dtype=dtype))
    rng = np.random.default_rng(seed)
    spacing = 1.02 * D if shape == "sphere" else 0.035
    # odd sides across the cuts: the quantile cuts fall on a lattice plane, whose particles
    # then cross them (an even side puts the cut half a spacing from every particle)
    g = [(np.arange(n) + 0.5) * spacing + 0.01 for n in sides]
    pos = np.stack(np.meshgrid(g[0], g[1], g[2] + 0.002, indexing="ij"), -1).reshape(-1, 3)
    pos = pos + rng.uniform(-0.0004, 0.0004, pos.shape)
    vel = rng.uniform(-1, 1, pos.shape)
    vel[:, 2] -= 1.0
    q = random_orientations(len(pos), seed)
    state = scene.make_state(capacity=len(pos) + 3, position=pos, velocity=vel, orientation=q, seed=seed)
    return scene, state


def main(out):
    from jaxbreak.domains import simulate_domains
    from jaxbreak.runner import simulate

    arrays, info = {}, {"visible": len(jax.devices())}
    cases = {
        # name: (shape, lattice sides, dtype, steps, decomposed-run options)
        "spheres_x4": ("sphere", (5, 5, 5), "float64", 600, {"split": (4,)}),
        "polyhedra_2x2": ("fragment", (5, 5, 2), "float64", 600, {"split": (2, 2), "axes": (0, 1)}),
        "spheres_halo_rerun": ("sphere", (5, 5, 5), "float64", 600, {"split": (4,), "halo_margin": 2e-5}),
        "spheres_float32": ("sphere", (5, 5, 5), "float32", 600, {"split": (2, 2)}),
    }
    refs = {}
    for name, (shape, sides, dtype, steps, kw) in cases.items():
        t0 = time.perf_counter()
        scene, state = bed(shape, sides, dtype)
        key = (shape, sides, dtype, steps)
        if key not in refs:
            refs[key] = simulate(scene, state, steps, chunk_steps=100, progress=False)
        ref = refs[key]
        got = simulate_domains(scene, state, steps, chunk_steps=100, **kw)
        for f in FIELDS:
            arrays[f"{name}/ref/{f}"] = np.asarray(getattr(ref.state, f))
            arrays[f"{name}/dd/{f}"] = np.asarray(getattr(got.state, f))
        info[name] = {"dtype": dtype, "steps": got.n_steps, "devices": got.devices, "split": list(got.split),
                      "chunks": got.chunks, "halo_reruns": got.halo_reruns, "list_reruns": got.list_reruns,
                      "migrations": got.migrations, "owned": got.owned.tolist(), "ghosts": got.ghosts.tolist(),
                      "capacity": got.capacity, "errors": int(got.state.errors), "ref_errors": int(ref.state.errors),
                      "step": int(got.state.step), "ref_step": int(ref.state.step),
                      "max_ref_kinetic_energy_drop": float(ref.records["kinetic_energy"][0] -
                                                           ref.records["kinetic_energy"][-1]),
                      "seconds": round(time.perf_counter() - t0, 1), "timings": got.timings}
    # breakage: the 8-particle shatter charge (2 x 2 x 2, landing at 8.6 m/s, pattern resolution
    # 6, float64) on a 2 x 2 split in x-y: every parent is a ghost of its neighbours, so its
    # breakage ends the chunk on every device; 600 steps = the first event (step 542 at seed 0)
    # and 58 steps of its fragments.  A breaking charge is chaotic (a rounding difference grows
    # by ~10x every ~100 steps after the burst), so the run stops this soon after it.
    from jaxbreak.scenes.shatter import ShatterOptions, charge_state, shatter_scene

    t0 = time.perf_counter()
    opts = ShatterOptions(n_particles=8, accuracy="draft", dtype="float64", seed=0)
    scene, _ = shatter_scene(opts)
    state, initial = charge_state(opts, scene)
    ref = simulate(scene, state, 600, chunk_steps=300, progress=False, initial_capacity=initial)
    got = simulate_domains(scene, state, 600, chunk_steps=300, split=(2, 2), axes=(0, 1))
    for tag, s in (("ref", ref.state), ("dd", got.state)):
        alive = np.asarray(s.alive)
        key = np.asarray(s.key)[alive]
        order = np.lexsort((key[:, 1], key[:, 0]))   # fragments sit in other slots: matched by key
        for f in ("position", "velocity", "angular_velocity", "orientation", "mass", "key", "shape_id"):
            arrays[f"breakage/{tag}/{f}"] = np.asarray(getattr(s, f))[alive][order]
    info["breakage"] = {"events": int(got.state.breakage_events), "ref_events": int(ref.state.breakage_events),
                        "chunks": got.chunks, "steps": got.n_steps, "step": int(got.state.step),
                        "errors": int(got.state.errors), "halo_reruns": got.halo_reruns,
                        "list_reruns": got.list_reruns, "owned": got.owned.tolist(), "ghosts": got.ghosts.tolist(),
                        "seconds": round(time.perf_counter() - t0, 1), "timings": got.timings}
    np.savez(os.path.join(out, "arrays.npz"), **arrays)
    with open(os.path.join(out, "info.json"), "w") as fh:
        json.dump(info, fh, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
