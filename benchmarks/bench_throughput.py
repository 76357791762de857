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
    from jaxbreak.runner import run_steps, simulate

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
        st = state if eff.walls else state.replace(wall_spring=state.wall_spring[:, :0])
        dense = "no compaction" in label
        cap = None if dense else "auto"
        sized = simulate(sc, st, steps, chunk_steps=steps, record=step_count_record, params=params,
                         wall_capacity=cap, active_capacity=cap, progress=False)
        cfg, nbrs = sized.config, sized.nbrs
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run_steps(cfg, params, st, steps, nbrs=nbrs, record=step_count_record)[0].position)
            ts.append(time.perf_counter() - t0)
        rows.append((label, float(np.median(ts)) / steps))
    return rows


def long_run(n=8000, steps=40_000, chunk=5_000, shape="sphere", timed_steps=2000):
    """The benchmark scene run through the runner (re-allocation on overflow), then
    ``timed_steps`` more steps timed from its final, contact-rich state."""
    from jaxbreak.broadphase.neighbors import did_overflow
    from jaxbreak.scenes.bench import BenchOptions, bench_scene, step_count_record
    from jaxbreak.observables import kinetic_energy
    from jaxbreak.runner import run_steps, simulate

    scene, state = bench_scene(BenchOptions(n=n, shape=shape))
    t0 = time.perf_counter()
    res = simulate(scene, state, steps, chunk_steps=chunk, record=step_count_record, progress=False, throw=False)
    wall = time.perf_counter() - t0
    pos = np.asarray(res.state.position)
    # dense throughput: the same capacities, from the settled state (compiled once, untimed)
    params = scene.params()
    go = lambda: run_steps(res.config, params, res.state, timed_steps, nbrs=res.nbrs, record=step_count_record)
    out = go()
    jax.block_until_ready(out[0].position)
    ts = []
    for _ in range(3):
        t1 = time.perf_counter()
        out = go()
        jax.block_until_ready(out[0].position)
        ts.append(time.perf_counter() - t1)
    dense_ok = int(out[0].errors) == 0 and not bool(did_overflow(out[1].nbrs))
    return {"shape": shape, "n": n, "steps": steps, "wall_s": wall,
            "particle_steps_per_s_incl_compiles": n * steps / wall,
            "dense_particle_steps_per_s": n * timed_steps / float(np.median(ts)) if dense_ok else None,
            "dense_timed_steps": timed_steps,
            "reallocations": res.reallocations, "errors": int(res.state.errors),
            "neighbor_overflow_left": bool(did_overflow(res.nbrs.nbrs)), "alive": int(np.sum(np.asarray(res.state.alive))),
            "finite": bool(np.all(np.isfinite(pos))), "min_z_m": float(pos[:, 2].min()),
            "ke_start_J": float(kinetic_energy(state)), "ke_end_J": float(kinetic_energy(res.state)),
            "contacts_per_particle_end": float(res.records[-1] / n),
            "max_neighbors": int(res.nbrs.nbrs.idx.shape[1]), "active_pair_capacity": int(res.nbrs.active_slots.shape[0]),
            "wall_list_capacity": int(res.nbrs.wall_slots.shape[0])}


RESULTS = os.path.join(HERE, "throughput_results.json")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small sizes, no doc update")
    ap.add_argument("--with-peers", action="store_true",
                    help="first run benchmarks/peers/run_peers.py (LIGGGHTS, Yade) in this same run")
    ap.add_argument("--render-only", action="store_true",
                    help=f"rewrite docs/benchmarks.md from {os.path.basename(RESULTS)} without measuring")
    args = ap.parse_args()
    if args.render_only:
        render(json.load(open(RESULTS)))
        return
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
    prof = profile()
    print(json.dumps(prof))
    lr = long_run()
    print(json.dumps(lr))
    lr_poly = long_run(n=1000, steps=20_000, shape="fragment", timed_steps=500)
    print(json.dumps(lr_poly))
    results = {"machine": machine(), "ours": ours, "profile": prof, "long_runs": [lr, lr_poly]}
    tmp = RESULTS + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(tmp, RESULTS)
    render(results)


def _peers():
    """Best single-thread and best overall (1 or 2 ranks/threads) figure per (code, shape, N)."""
    one, best, info = {}, {}, {}
    path = os.path.join(HERE, "peers", "results.json")
    if os.path.exists(path):
        data = json.load(open(path))
        info = {"started_utc": data.get("started_utc"), "load": data.get("load_average_start")}
        for r in data.get("results", []):
            key = (r.get("code"), r.get("shape"), r.get("n"))
            par = (r.get("mpi_ranks") or 1) * (r.get("threads") or 1)
            v = r.get("particle_steps_per_s") or 0
            if par == 1:
                one[key] = max(one.get(key, 0), v)
            if v > best.get(key, (0, 0))[0]:
                best[key] = (v, par)
    return one, best, info


def render(results):
    ours, prof, (lr, lr_poly) = results["ours"], results["profile"], results["long_runs"]
    peers, best, peer_info = _peers()
    lines = ["| shape | N | steps | jaxbreak (2 cores) | LIGGGHTS 1 thread | Yade 1 thread | jaxbreak / LIGGGHTS "
             "| jaxbreak / Yade | best peer on 2 cores (ranks or threads) | jaxbreak / best peer "
             "| contacts per particle (end) | active-pair capacity / most active | target |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    peer_shape = {"sphere": "sphere", "fragment": "poly24", "uvsphere": "uv578"}
    target = {("sphere", 8000): "5e6", ("fragment", 1000): "2e5"}
    for r in ours:
        lig = peers.get(("liggghts", peer_shape[r["shape"]], r["n"]))
        yad = peers.get(("yade", peer_shape[r["shape"]], r["n"]))
        f = lambda x: f"{x:.3g}" if x else "—"
        ratio = lambda x: f"{r['particle_steps_per_s'] / x:.2f}" if x else "—"
        cands = [(best[(c, peer_shape[r["shape"]], r["n"])], c) for c in ("liggghts", "yade")
                 if (c, peer_shape[r["shape"]], r["n"]) in best]
        (bv, bpar), bcode = max(cands) if cands else ((0, 0), "")
        best_txt = f"{bcode} x{bpar}: {bv:.3g}" if bv else "—"
        lines.append(f"| {r['shape']} | {r['n']} | {r['steps']} | **{r['particle_steps_per_s']:.3g}** | {f(lig)} | {f(yad)} "
                     f"| {ratio(lig)} | {ratio(yad)} | {best_txt} | {ratio(bv)} | {r['coordination_final']:.2f} "
                     f"| {r['active_pair_capacity']} / {r['max_active_pairs']} | {target.get((r['shape'], r['n']), '—')} |")
    long_rows = "\n".join(
        f"| {r['shape']} | {r['n']} | {r['steps']} ({r['steps'] * 5e-6:.2f}) | {r['wall_s']:.1f} | {r['reallocations']} | {r['errors']} "
        f"| {r['alive']} / {r['n']} | {r['finite']} | {r['min_z_m']:.4f} | {r['ke_start_J']:.1f} -> {r['ke_end_J']:.1f} "
        f"| {r['contacts_per_particle_end']:.2f} | {r['max_neighbors']} / {r['active_pair_capacity']} / {r['wall_list_capacity']} "
        f"| {r['dense_particle_steps_per_s']:.3g} |" for r in (lr, lr_poly))
    prof_lines = ["| step variant (spheres, N = 8000, 200 steps) | ms per step |", "| --- | --- |"]
    prof_lines += [f"| {label} | {t * 1e3:.2f} |" for label, t in prof]
    write_section("throughput", f"""
## Throughput on the benchmark scene, side by side with LIGGGHTS and Yade

`python benchmarks/bench_throughput.py --with-peers` runs, one after the other in one invocation,
`benchmarks/peers/run_peers.py` (LIGGGHTS 3.8.0 and Yade 2023.02a from Debian; see
`benchmarks/peers/README.md` for their set-up and deviations; peers started {peer_info.get('started_utc')})
and jaxbreak's `python -m jaxbreak bench` cases (median of 3 timed runs after an untimed run that sizes the
capacities and compiles).  Same scene: 40 mm particles on a jittered lattice falling into a box, Hooke
k_n = 1e7 N/m, dt = 5e-6 s, the peers' step counts.  Machine: {results['machine']}; the peers
single-threaded (the issue's reference) and at their best of 1 or 2 MPI ranks (LIGGGHTS) / OpenMP threads
(Yade); jaxbreak with XLA's default threading over the 2 cores.
The VM is shared, so ratios carry roughly +-15 %.  Polyhedra: jaxbreak uses its fast face-normal
separating-axis contact (`Scene(exact_polyhedra=False)`); Yade's polyhedra use its volume-based law.
No GPU was lent to this task, so there are no GPU figures yet (the same command runs there).

{chr(10).join(lines)}

"contacts per particle" counts wall contacts once and pair contacts for both partners.  The scene starts
as a dilute lattice, so during these first 500-2000 steps few pairs touch; the narrow phase runs only on
the compacted list of candidate pairs whose bounding spheres overlap (capacity = the larger of C/4 and
1.5x the count, grown on overflow) and on the particle-plane entries within reach, re-selected at each
neighbour-list build.  The long run below shows the cost once the bed has formed.

### Long runs through the runner (re-allocation on overflow), then timed from their final state

| shape | N | steps (simulated s) | wall s (incl. compiles and re-runs) | re-allocations | errors | alive | finite | min z [m] | KE start -> end [J] | contacts per particle at the end | final K / active capacity / wall-list capacity | particle-steps/s from the final state |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
{long_rows}

"from the final state": {lr['dense_timed_steps']} (spheres) and {lr_poly['dense_timed_steps']} (polyhedra) further steps
from the long run's final state with its grown capacities, median of 3, compile excluded.  The spheres
have collapsed into a bed (about two contacts per particle, wall contacts included): this is the cost
once contacts are dense, which the peers' short runs do not measure.  The polyhedra are still mostly
falling after 0.1 s, but their capacities have grown with the many overlapping bounding spheres
(circumscribed spheres of elongated fragments overlap long before the bodies touch), which is what
that row's lower figure shows.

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
