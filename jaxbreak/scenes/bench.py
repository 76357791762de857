"""The throughput benchmark scene (identical to the one run with LIGGGHTS and Yade in
``benchmarks/peers``): N particles of 40 mm, density 1455 kg/m³, on a cubic lattice of
spacing 1.1 d with ±1.5 mm jitter and random velocities in [−1, 1] m/s (−1 m/s more
downwards), inside walls x, y ∈ [0, L] over a floor z = 0, under gravity; Hooke with
k_n = 1e7 N/m, k_t = 2/7 k_n, e = 0.43 to the walls and 0.75 between particles, friction
0.62, dt = 5e-6 s.  Shapes: exact spheres, a Voronoi-fragment-sized convex polyhedron
(24 vertices) or the resolution-18 UV sphere.
"""
from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from jaxbreak.core.validation import check_memory

from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import random_convex, sphere, uv_sphere
from jaxbreak.runner import run_steps, simulate
from jaxbreak.world.walls import plane

__all__ = ["BenchOptions", "bench_scene", "run_bench"]


@dataclasses.dataclass(frozen=True)
class BenchOptions:
    n: int = 8000
    steps: int = 1000
    shape: str = "sphere"       # sphere | fragment | uvsphere
    dtype: str = "float32"
    seed: int = 0
    repeats: int = 3

    def __post_init__(self):
        if self.shape not in ("sphere", "fragment", "uvsphere"):
            raise ValueError(f"shape must be sphere, fragment or uvsphere, got {self.shape!r}")
        for name in ("n", "steps", "repeats"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        check_memory(f"n = {self.n}", self.n)


D = 0.040


def _shape(name):
    if name == "sphere":
        return sphere(D)
    if name == "fragment":
        return random_convex(24, D, seed=0, name="fragment24")
    return uv_sphere(D, 18)


def bench_scene(opts: BenchOptions):
    n_side = max(1, round(opts.n ** (1 / 3)))
    spacing = 1.1 * D
    L = n_side * spacing
    s = mat.Material("particle", 1455.0, 0.25, 10e6)
    inter = {("particle", "wall"): mat.Interaction(0.43, 0.62, 0.0, stiffness=1e7),
             ("particle", "particle"): mat.Interaction(0.75, 0.62, 0.0, stiffness=1e7)}
    wall = mat.Material("wall", 7850.0, 0.25, 80e9)
    walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="floor"),
             plane([0, 0, 0], [1, 0, 0], material=1, name="x-"), plane([L, L, 0], [-1, 0, 0], material=1, name="x+"),
             plane([0, 0, 0], [0, 1, 0], material=1, name="y-"), plane([L, L, 0], [0, -1, 0], material=1, name="y+")]
    scene = Scene(shapes=[_shape(opts.shape)], materials=[s, wall], interactions=inter, walls=walls,
                  effects=Effects(gravity=True, walls=True, particle_contact=True, friction=True),
                  law="hooke", stiffness=1e7, dt=5e-6, dtype=opts.dtype,
                  domain=((-0.1, -0.1, -0.1), (L + 0.1, L + 0.1, n_side * spacing + 2.0)), neighbor_skin=0.004,
                  exact_polyhedra=False)
    rng = np.random.default_rng(opts.seed)
    g = (np.arange(n_side) + 0.5) * spacing
    pos = np.stack(np.meshgrid(g, g, g + 0.001, indexing="ij"), -1).reshape(-1, 3)
    pos = pos + rng.uniform(-0.0015, 0.0015, pos.shape)
    vel = rng.uniform(-1, 1, pos.shape)
    vel[:, 2] -= 1.0
    state = scene.make_state(capacity=len(pos), position=pos, velocity=vel, seed=opts.seed)
    return scene, state


def step_count_record(state, n_contacts, params=None):
    """Per-step record of the benchmark: the contact count only (the peers' thermo output
    is off between prints as well); energies are computed once at the end."""
    return jax.numpy.sum(n_contacts)


def run_bench(opts: BenchOptions) -> dict:
    """Time ``opts.steps`` steps of the benchmark scene (median of ``opts.repeats`` runs).

    An untimed first run through :func:`~jaxbreak.simulate.simulate` sizes every capacity
    (neighbour list, active pairs, wall entries; re-allocating on overflow) and compiles;
    the timed runs repeat the same steps from the same initial state with those sizes.
    """
    from jaxbreak.broadphase.neighbors import describe_error, did_overflow
    from jaxbreak.observables import kinetic_energy

    scene, state = bench_scene(opts)
    params = scene.params()
    t0 = time.perf_counter()
    sized = simulate(scene, state, opts.steps, chunk_steps=opts.steps, record=step_count_record, params=params,
                     progress=False)
    first = time.perf_counter() - t0
    cfg, nbrs = sized.config, sized.nbrs
    times = []
    for _ in range(opts.repeats):
        t0 = time.perf_counter()
        out = run_steps(cfg, params, state, opts.steps, nbrs=nbrs, record=step_count_record)
        jax.block_until_ready(out[0].position)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    final, nb_final, contacts = out
    contacts = np.asarray(contacts)
    return {"scene": "bench", "shape": opts.shape, "n": int(state.capacity), "steps": opts.steps,
            "dtype": opts.dtype, "device": str(jax.devices()[0]), "particle_steps_per_s": state.capacity * opts.steps / med,
            "median_s": med, "compile_s": max(first - med * (1 + sized.reallocations), 0.0), "repeats": opts.repeats,
            "neighbor_overflow": bool(did_overflow(nb_final.nbrs)), "neighbor_errors": describe_error(nb_final.nbrs),
            "errors": int(final.errors), "reallocations": sized.reallocations,
            "max_neighbors": int(nbrs.nbrs.idx.shape[1]),
            "active_pair_capacity": None if nbrs.active_slots is None else int(nbrs.active_slots.shape[0]),
            "max_active_pairs": int(nb_final.max_active),
            # particle-plane entries: the list re-selected at each neighbour-list build
            "wall_list_capacity": None if nbrs.wall_slots is None else int(nbrs.wall_slots.shape[0]),
            # contacts per particle (pairs count for both partners, walls once)
            "coordination_mean": float(contacts.mean() / state.capacity),
            "coordination_final": float(contacts[-1] / state.capacity),
            "alive": int(np.sum(np.asarray(final.alive))),
            "kinetic_energy_J": float(kinetic_energy(final))}
