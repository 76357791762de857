"""Throughput on the benchmark scene (see jaxbreak/scenes/bench.py), side by side with the
peer codes measured by benchmarks/peers/run_peers.py on the same scene, plus a profile of
the step (cost of each stage, measured by switching effects off).

    python benchmarks/bench_throughput.py [--quick]
"""
import argparse
import dataclasses
import json
import os
import time

from _common import machine, write_section

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def profile(n=8000, steps=200):
    from jaxbreak.pairs import allocate_pairs
    from jaxbreak.scenes.bench import BenchOptions, bench_scene
    from jaxbreak.simulate import run_steps

    scene, state = bench_scene(BenchOptions(n=n))
    rows = []
    E = scene.effects
    variants = [("full step", E), ("without particle pairs", dataclasses.replace(E, particle_contact=False)),
                ("without walls", dataclasses.replace(E, walls=False)),
                ("without friction", dataclasses.replace(E, friction=False)),
                ("gravity + integration only", dataclasses.replace(E, particle_contact=False, walls=False))]
    for label, eff in variants:
        sc = dataclasses.replace(scene, effects=eff)
        params, cfg = sc.params(), sc.step_config()
        nbrs = allocate_pairs(sc, params, state) if eff.particle_contact else None
        jax.block_until_ready(run_steps(cfg, params, state, steps, nbrs=nbrs)[0].position)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run_steps(cfg, params, state, steps, nbrs=nbrs)[0].position)
            ts.append(time.perf_counter() - t0)
        rows.append((label, float(np.median(ts)) / steps))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small sizes, no doc update")
    args = ap.parse_args()
    from jaxbreak.scenes.bench import BenchOptions, run_bench

    cases = [("sphere", 1000, 1000), ("sphere", 8000, 1000), ("fragment", 1000, 100), ("uvsphere", 125, 20)]
    if args.quick:
        cases = [("sphere", 1000, 100), ("fragment", 125, 20)]
    ours = []
    for shape, n, steps in cases:
        r = run_bench(BenchOptions(n=n, steps=steps, shape=shape, repeats=3))
        print(json.dumps(r))
        ours.append(r)
    peers = {}
    path = os.path.join(HERE, "peers", "results.json")
    if os.path.exists(path):
        data = json.load(open(path))
        for r in data.get("results", data if isinstance(data, list) else []):
            ranks = r.get("mpi_ranks") or 1
            threads = r.get("threads") or r.get("best_run", {}).get("threads_per_rank") or 1
            if isinstance(r, dict) and ranks * threads == 1:
                key = (r.get("code"), r.get("shape"), r.get("n"))
                peers[key] = max(peers.get(key, 0), r.get("particle_steps_per_s", 0))
    prof = [] if args.quick else profile()
    if args.quick:
        return
    lines = ["| shape | N | jaxbreak particle-steps/s | LIGGGHTS (1 thread) | Yade (1 thread) | jaxbreak / LIGGGHTS | jaxbreak / Yade |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    peer_shape = {"sphere": "sphere", "fragment": "poly24", "uvsphere": "uv578"}
    for r in ours:
        lig = peers.get(("liggghts", peer_shape[r["shape"]], r["n"]))
        yad = peers.get(("yade", peer_shape[r["shape"]], r["n"]))
        f = lambda x: f"{x:.3g}" if x else "—"
        ratio = lambda x: f"{r['particle_steps_per_s'] / x:.2f}" if x else "—"
        lines.append(f"| {r['shape']} | {r['n']} | {r['particle_steps_per_s']:.3g} | {f(lig)} | {f(yad)} | {ratio(lig)} | {ratio(yad)} |")
    prof_lines = ["| step variant (spheres, N = 8000) | ms per step |", "| --- | --- |"]
    prof_lines += [f"| {label} | {t * 1e3:.2f} |" for label, t in prof]
    write_section("throughput", f"""
## Throughput on the benchmark scene, side by side with LIGGGHTS and Yade

`python benchmarks/bench_throughput.py` (jaxbreak; medians of 3 timed runs, compile excluded) and
`python benchmarks/peers/run_peers.py` (peers; see `benchmarks/peers/README.md` for how each was set up and
where it deviates).  Same scene: 40 mm particles on a jittered lattice falling into a box, Hooke
k_n = 1e7 N/m, dt = 5e-6 s.  jaxbreak machine: {machine()}.  Peer figures were measured on the same
machine type earlier in the session (`benchmarks/peers/results.json`), single rank / thread; the
2-core machine was shared with other jobs during both, so ratios carry a ~1.5x uncertainty.
Polyhedra: jaxbreak uses its fast face-normal separating-axis contact (`Scene(exact_polyhedra=False)`);
Yade's polyhedra use its volume-based law without damping.

{chr(10).join(lines)}

### Where the time goes (profile by switching effects off)

{chr(10).join(prof_lines)}

Targets of the issue: spheres >= 5e6 particle-steps/s at N = 8000, polyhedra >= 2e5.  What limits
jaxbreak on this CPU: XLA's CPU backend executes the step as a sequence of fused element-wise
kernels over all C x K candidate pairs and all C x W particle-wall pairs, with scatter-adds for the
half neighbour list; each kernel streams its arrays through memory, so the step is memory-bound at
roughly 50-100 ns per contact candidate, whereas LIGGGHTS' hand-written loop touches each pair once.
Polyhedron pairs cost (F_a + F_b)(V_a + V_b) dot products each with the face-normal SAT (about 10 us per
pair on this machine), and 0.5 ms with the exact Gauss-map SAT plus the intersection point.
""")


if __name__ == "__main__":
    main()
