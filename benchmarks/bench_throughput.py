"""Throughput on the benchmark scene (see jaxbreak/scenes/bench.py), side by side with the
peer codes measured by benchmarks/peers/run_peers.py on the same scene, plus a profile of
the step (cost of each stage, measured by switching effects off).

    python benchmarks/bench_throughput.py [--quick] [--with-peers]
"""
import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

from _common import machine, write_section

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def profile(n=8000, steps=200):
    """ms per step of the benchmark scene with stages switched off (capacities as sized by
    the runner for the full step)."""
    from jaxbreak.scenes.bench import BenchOptions, bench_scene, step_count_record
    from jaxbreak.simulate import run_steps, simulate

    scene, state = bench_scene(BenchOptions(n=n))
    rows = []
    E = scene.effects
    variants = [("full step", E), ("without particle pairs", dataclasses.replace(E, particle_contact=False)),
                ("without walls", dataclasses.replace(E, walls=False)),
                ("without friction", dataclasses.replace(E, friction=False)),
                ("gravity + integration only", dataclasses.replace(E, particle_contact=False, walls=False)),
                ("full step, no compaction (every candidate and wall entry)", E)]
    for label, eff in variants:
        sc = dataclasses.replace(scene, effects=eff)
        params = sc.params()
        dense = "no compaction" in label
        cap = None if dense else "auto"
        sized = simulate(sc, state, steps, chunk_steps=steps, record=step_count_record, params=params,
                         wall_capacity=cap, active_capacity=cap, progress=False)
        cfg, nbrs = sized.config, sized.nbrs
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run_steps(cfg, params, state, steps, nbrs=nbrs, record=step_count_record)[0].position)
            ts.append(time.perf_counter() - t0)
        rows.append((label, float(np.median(ts)) / steps))
    return rows


def long_run(n=8000, steps=40_000, chunk=5_000):
    """The benchmark scene run for 0.2 s through the runner (re-allocation on overflow)."""
    from jaxbreak.neighbors import did_overflow
    from jaxbreak.scenes.bench import BenchOptions, bench_scene, step_count_record
    from jaxbreak.simulate import kinetic_energy, simulate

    scene, state = bench_scene(BenchOptions(n=n))
    t0 = time.perf_counter()
    res = simulate(scene, state, steps, chunk_steps=chunk, record=step_count_record, progress=False, throw=False)
    wall = time.perf_counter() - t0
    pos = np.asarray(res.state.position)
    return {"n": n, "steps": steps, "wall_s": wall, "particle_steps_per_s_incl_compiles": n * steps / wall,
            "reallocations": res.reallocations, "errors": int(res.state.errors),
            "neighbor_overflow_left": bool(did_overflow(res.nbrs.nbrs)), "alive": int(np.sum(np.asarray(res.state.alive))),
            "finite": bool(np.all(np.isfinite(pos))), "min_z_m": float(pos[:, 2].min()),
            "ke_start_J": float(kinetic_energy(state)), "ke_end_J": float(kinetic_energy(res.state)),
            "contacts_per_particle_end": float(res.records[-1] / n),
            "max_neighbors": int(res.nbrs.nbrs.idx.shape[1]), "active_pair_capacity": int(res.nbrs.active_slots.shape[0]),
            "wall_list_capacity": int(res.nbrs.wall_slots.shape[0])}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small sizes, no doc update")
    ap.add_argument("--with-peers", action="store_true",
                    help="first run benchmarks/peers/run_peers.py (LIGGGHTS, Yade) in this same run")
    args = ap.parse_args()
    from jaxbreak.scenes.bench import BenchOptions, run_bench

    if args.with_peers and not args.quick:
        subprocess.run([sys.executable, os.path.join(HERE, "peers", "run_peers.py")], check=True)
    # step counts as in the peers' runs (benchmarks/peers/run_peers.py)
    cases = [("sphere", 1000, 2000), ("sphere", 8000, 2000), ("fragment", 1000, 500), ("uvsphere", 125, 100)]
    if args.quick:
        cases = [("sphere", 1000, 100), ("fragment", 125, 20)]
    ours = []
    for shape, n, steps in cases:
        r = run_bench(BenchOptions(n=n, steps=steps, shape=shape, repeats=3))
        print(json.dumps(r))
        ours.append(r)
    if args.quick:
        return
    peers, peer_info = {}, {}
    path = os.path.join(HERE, "peers", "results.json")
    if os.path.exists(path):
        data = json.load(open(path))
        peer_info = {"started_utc": data.get("started_utc"), "load": data.get("load_average_start")}
        for r in data.get("results", data if isinstance(data, list) else []):
            ranks = r.get("mpi_ranks") or 1
            threads = r.get("threads") or r.get("best_run", {}).get("threads_per_rank") or 1
            if isinstance(r, dict) and ranks * threads == 1:
                key = (r.get("code"), r.get("shape"), r.get("n"))
                peers[key] = max(peers.get(key, 0), r.get("particle_steps_per_s", 0))
    prof = profile()
    print(json.dumps(prof))
    lr = long_run()
    print(json.dumps(lr))
    lines = ["| shape | N | steps | jaxbreak particle-steps/s | LIGGGHTS (1 thread) | Yade (1 thread) | jaxbreak / LIGGGHTS "
             "| jaxbreak / Yade | contacts per particle (end) | active-pair capacity / most active | target |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    peer_shape = {"sphere": "sphere", "fragment": "poly24", "uvsphere": "uv578"}
    target = {("sphere", 8000): "5e6", ("fragment", 1000): "2e5"}
    for r in ours:
        lig = peers.get(("liggghts", peer_shape[r["shape"]], r["n"]))
        yad = peers.get(("yade", peer_shape[r["shape"]], r["n"]))
        f = lambda x: f"{x:.3g}" if x else "—"
        ratio = lambda x: f"{r['particle_steps_per_s'] / x:.2f}" if x else "—"
        lines.append(f"| {r['shape']} | {r['n']} | {r['steps']} | **{r['particle_steps_per_s']:.3g}** | {f(lig)} | {f(yad)} "
                     f"| {ratio(lig)} | {ratio(yad)} | {r['coordination_final']:.2f} "
                     f"| {r['active_pair_capacity']} / {r['max_active_pairs']} | {target.get((r['shape'], r['n']), '—')} |")
    prof_lines = ["| step variant (spheres, N = 8000, 200 steps) | ms per step |", "| --- | --- |"]
    prof_lines += [f"| {label} | {t * 1e3:.2f} |" for label, t in prof]
    write_section("throughput", f"""
## Throughput on the benchmark scene, side by side with LIGGGHTS and Yade

`python benchmarks/bench_throughput.py --with-peers` runs, one after the other in one invocation,
`benchmarks/peers/run_peers.py` (LIGGGHTS 3.8.0 and Yade 2023.02a from Debian; see
`benchmarks/peers/README.md` for their set-up and deviations; peers started {peer_info.get('started_utc')})
and jaxbreak's `python -m jaxbreak bench` cases (median of 3 timed runs after an untimed run that sizes the
capacities and compiles).  Same scene: 40 mm particles on a jittered lattice falling into a box, Hooke
k_n = 1e7 N/m, dt = 5e-6 s, the peers' step counts.  Machine: {machine()}; single thread for the peers
(their 2-rank/2-thread runs were slower on this 2-core VM), XLA's default threading for jaxbreak.
The VM is shared, so ratios carry roughly +-15 %.  Polyhedra: jaxbreak uses its fast face-normal
separating-axis contact (`Scene(exact_polyhedra=False)`); Yade's polyhedra use its volume-based law.
No GPU was lent to this task, so there are no GPU figures yet (the same command runs there).

{chr(10).join(lines)}

"contacts per particle" counts wall contacts once and pair contacts for both partners.  The scene starts
as a dilute lattice, so during these first 500-2000 steps few pairs touch; the narrow phase runs only on
the compacted list of candidate pairs whose bounding spheres overlap (capacity = the larger of C/4 and
1.5x the count, grown on overflow) and on the particle-plane entries within reach, re-selected at each
neighbour-list build.  The long run below shows the cost once the bed has formed.

### Long run: 0.2 s of the benchmark scene (N = 8000 spheres, 40 000 steps, runner with re-allocation)

| wall s (incl. compiles and re-runs) | particle-steps/s (incl. compiles) | re-allocations | errors | alive | finite | min z [m] | KE start -> end [J] | contacts per particle at the end | final K / active capacity / wall-list capacity |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
| {lr['wall_s']:.1f} | {lr['particle_steps_per_s_incl_compiles']:.3g} | {lr['reallocations']} | {lr['errors']} | {lr['alive']} / {lr['n']} | {lr['finite']} | {lr['min_z_m']:.4f} | {lr['ke_start_J']:.1f} -> {lr['ke_end_J']:.1f} | {lr['contacts_per_particle_end']:.2f} | {lr['max_neighbors']} / {lr['active_pair_capacity']} / {lr['wall_list_capacity']} |

### Where the time goes (profile by switching effects off)

{chr(10).join(prof_lines)}

What limits jaxbreak on this CPU: XLA's CPU backend runs the step as a sequence of fused kernels
(roughly 100-150 per step) with a fixed cost of ~5-20 us each plus scatter-adds; the 8000-sphere
step is now dominated by the per-step selection of overlapping pairs (a prefix sum and a scatter over
the C x K candidates), the contact kernels over the compacted entries and the neighbour-list check.
Lessons kept in `docs/status.md`: tiny batched matmuls and cumsum are slow on XLA CPU, element-wise
rewrites can be slower than reductions (XLA duplicates producers into every consumer), and the cost
follows the static capacities, not the number of contacts.
""")


if __name__ == "__main__":
    main()
