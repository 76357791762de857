"""Breakage scenes at the cost of their live particles (capacity on demand, dead slots,
vertex buckets, caches): per-step costs and end-to-end times of the scene commands.

    python benchmarks/bench_capacity.py [--skip-e2e] [--shatter-timeout 900]

(a) cost per step of the same live particles with 1x and 20x spare slots: the growing
    runner's window (capacity "auto" or a fixed capacity) against computing every slot
    (capacity=None, the behaviour before);
(b) cost per step of a state full of fragments with the plane stage per vertex bucket
    against one table padded to the parent's vertex count;
(c) end-to-end wall times of ``python -m jaxbreak impact25`` (defaults; ``--replicates 40``)
    and ``shatter`` (defaults), cold (empty pattern and compilation caches) and warm,
    with the ``patterns_s`` / ``compile_s`` / ``run_s`` split each command reports.
Writes the section ``capacity`` of docs/benchmarks.md and benchmarks/capacity_results.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import machine, median_time, write_section  # noqa: E402

import numpy as np  # noqa: E402

from jaxbreak.observables import default_record  # noqa: E402
from jaxbreak.runner import run_steps, simulate  # noqa: E402
from jaxbreak.scenes.impact25 import ImpactOptions, impact_scene  # noqa: E402
from jaxbreak.world.shapes import build_shape_table  # noqa: E402
from jaxbreak.world.state import random_orientations, resize_state  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def _impact_state(scene, n, capacity, velocity=10.0, seed=0):
    r = scene.shapes[0].radius
    side = math.ceil(math.sqrt(n))
    ij = np.array([(i, j) for i in range(side) for j in range(side)][:n], float) * 0.07
    pos = np.column_stack([ij, np.full(n, r + 1e-3)])
    return scene.make_state(capacity=capacity, position=pos, velocity=[0, 0, -velocity],
                            orientation=random_orientations(n, seed), seed=seed)


def per_step(cfg, params, state, steps=50, pairs=None):
    fn = lambda: run_steps(cfg, params, state, steps, record=default_record, pairs=pairs)
    first, med = median_time(fn, repeats=3)
    return med / steps


def part_a(resolution=8, n=25):
    scene, _, _ = impact_scene(ImpactOptions(resolution=resolution, n_particles=n))
    params = scene.params()
    tight = _impact_state(scene, n, 32)
    spare = resize_state(tight, 20 * 32)
    rows = []
    for label, state, cap in (("window, 1x (32 slots)", tight, "auto"), ("window, 20x spare (640 slots, fixed)",
                                                                          spare, 640),
                              ("every slot, 20x spare (capacity=None)", spare, None)):
        # the runner decides the window and the wall lists; time the step it runs
        res = simulate(scene, state, 2, capacity=cap, initial_capacity=32, chunk_steps=2)
        cfg = res.config
        window = resize_state(state, 32) if cap is not None else state
        rows.append((label, per_step(cfg, params, window)))
    return rows


def part_b(resolution=18, n=25):
    scene, _, _ = impact_scene(ImpactOptions(resolution=resolution, n_particles=n))
    state = _impact_state(scene, n, n, velocity=14.0)
    res = simulate(scene, state, 1000, chunk_steps=250)      # breaks: a plate covered with fragments
    frag = res.state
    cfg, params = res.config, scene.params()
    padded_cfg = dataclasses.replace(cfg, vertex_buckets=None, wall_capacity=max(cfg.wall_capacity)
                                     * len(cfg.wall_capacity))
    padded_params = dataclasses.replace(params, shapes=build_shape_table(scene.shapes, dtype=scene.dtype,
                                                                         class_names=scene.class_names))
    bucketed = per_step(cfg, params, frag)
    padded = per_step(padded_cfg, padded_params, frag)
    return {"alive": int(frag.alive.sum()), "capacity": frag.capacity, "buckets": list(cfg.vertex_buckets),
            "bucketed_ms": bucketed * 1e3, "padded_ms": padded * 1e3}


def part_d(n=40, steps=2000):
    """A breaking charge (the shatter test with ``n`` particles, ``steps`` steps from the start,
    just before the first impact): the pair stage by size class against one padded evaluation, and the
    cost of each stage of its step."""
    import jax

    from jaxbreak.broadphase.contact_lists import allocate_pairs, broad_phase
    from jaxbreak.scenes.shatter import ShatterOptions, charge_state, shatter_scene
    from jaxbreak.step.forces import Forces, particle_geometry
    from jaxbreak.step.pairs import pair_stage
    from jaxbreak.step.walls import wall_stage

    opts = ShatterOptions(n_particles=n)
    scene, _ = shatter_scene(opts)
    state, initial = charge_state(opts, scene)
    res = simulate(scene, state, steps, chunk_steps=200, initial_capacity=initial)
    st, pairs, cfg, params = res.state, res.pairs, res.config, scene.params()
    padded = dataclasses.replace(cfg, pair_buckets=None, pair_capacity=None)

    def timed(fn, *args):
        jf = jax.jit(fn)
        return median_time(lambda: jax.block_until_ready(jf(*args)), repeats=7)[1] * 1e3

    def pairs_only(c):
        return lambda p, s, pr: pair_stage(c, p, s, particle_geometry(c, p, s), pr, Forces.zeros(s))[0].force

    def rebuild(p, s, pr):   # a forced neighbour-list rebuild (as after every breakage event)
        stale = dataclasses.replace(pr, nbrs=dataclasses.replace(pr.nbrs, ref_alive=~pr.nbrs.ref_alive))
        return broad_phase(cfg, p, s, particle_geometry(cfg, p, s), stale).spring

    # the same list on half-reach cells (5 x 5 x 5), sized for this state (the run's list grew
    # from the unbroken charge)
    span = 2 * max(s.radius for s in scene.all_shapes) + pairs.nbrs.config.skin
    coarse = allocate_pairs(scene, params, st, cell_size=span / 2, active_capacity=pairs.active_slots.shape[0],
                            wall_capacity=pairs.wall_slots.shape[0], candidate_capacity=pairs.candidates.shape[0])
    # the same amount of history to move (the rebuild's cost depends on it, not on its values)
    coarse = dataclasses.replace(coarse, spring=pairs.spring, gap=pairs.gap, active_slots=pairs.active_slots)

    stages = {
        "broad phase, no rebuild": timed(lambda p, s, pr: broad_phase(cfg, p, s, particle_geometry(cfg, p, s), pr).spring,
                                         params, st, pairs),
        "broad phase, rebuild": timed(rebuild, params, st, pairs),
        "broad phase, rebuild, half-reach cells sized for the state": timed(rebuild, params, st, coarse),
        "walls": timed(lambda p, s, pr: wall_stage(cfg, p, s, particle_geometry(cfg, p, s), pr,
                                                   Forces.zeros(s))[0].force, params, st, pairs),
        "pairs by size class": timed(pairs_only(cfg), params, st, pairs),
        "pairs by size class, no separation cache": timed(pairs_only(cfg), params, st,
                                                          dataclasses.replace(pairs, gap=None, seen_key=None)),
        "pairs by size class, no facing-face test": timed(pairs_only(dataclasses.replace(cfg, sat_capacity=None)),
                                                          params, st, pairs),
        "pairs, one padded table": timed(pairs_only(padded), params, st, pairs),
        "whole step (run_steps, 20 steps)": per_step(cfg, params, st, steps=20, pairs=pairs) * 1e3,
    }
    rebuilds = int(st.step) and float(pairs.nbrs.build_count) / float(st.step)
    return {"n": n, "steps": steps, "alive": int(st.alive.sum()), "capacity": st.capacity,
            "events": int(st.breakage_events), "compiles": res.timings.get("compiles"),
            "neighbors_K": int(pairs.nbrs.idx.shape[1]), "cell_reach": pairs.nbrs.config.reach,
            "candidates_per_row": pairs.nbrs.config.cell_capacity,
            "candidates_per_row_half_reach": coarse.nbrs.config.cell_capacity, "active_pairs": int(pairs.max_active),
            "pair_buckets": [list(b) for b in cfg.pair_buckets], "pair_capacity": list(cfg.pair_capacity),
            "sat_capacity": None if cfg.sat_capacity is None else list(cfg.sat_capacity),
            "rebuilds_per_step": rebuilds, "stages_ms": stages, "timings": res.timings,
            "reallocations": res.reallocations}


def _command(args, env, timeout, cwd=None):
    t0 = time.perf_counter()
    try:
        out = subprocess.run([sys.executable, "-m", "jaxbreak", *args, "--json"], capture_output=True, text=True,
                             env=env, timeout=timeout, cwd=cwd)
    except subprocess.TimeoutExpired:
        return {"wall_s": time.perf_counter() - t0, "timeout": True}
    wall = time.perf_counter() - t0
    if out.returncode:
        return {"wall_s": wall, "error": out.stderr.strip().splitlines()[-1:]}
    text = out.stdout
    summary = json.loads(text[text.index("{"):])
    keep = ("patterns_s", "compile_s", "run_s", "capacity", "initial_capacity", "capacity_reallocations",
            "n_breakage_events", "fines_mass_fraction_mean", "mass_relative_change_max", "n_final", "psd",
            "mass_initial_kg", "mass_final_kg")
    return {"wall_s": wall, **{k: summary[k] for k in keep if k in summary}}


def part_c(shatter_timeout, only=None):
    """End-to-end rows keyed (command, cold|warm); ``only``: the command names to run."""
    rows = {}
    cache = tempfile.mkdtemp(prefix="jaxbreak-bench-cache-")
    env = dict(os.environ, JAXBREAK_CACHE_DIR=os.path.join(cache, "p"), JAXBREAK_COMPILE_CACHE_DIR=os.path.join(cache, "x"))
    out = tempfile.mkdtemp(prefix="jaxbreak-bench-out-")
    for name, args, timeout in (("impact25", ["impact25"], 600), ("impact25 --replicates 40", ["impact25", "--replicates",
                                                                                                 "40"], 900),
                                ("shatter", ["shatter", "--out", os.path.join(out, "s.h5"), "--png",
                                             os.path.join(out, "s.png")], shatter_timeout)):
        if only is not None and name not in only:
            continue
        for temp in ("cold", "warm"):
            cold = rows.get(("shatter", "cold"), {})
            if name == "shatter" and temp == "warm" and (cold.get("timeout") or cold.get("wall_s", 0) > 1200):
                continue   # stopped, or so long that the compile a warm cache saves is a small part
            if temp == "cold" and name != "impact25 --replicates 40":
                import shutil
                shutil.rmtree(cache, ignore_errors=True)
            rows[(name, temp)] = _command(args, env, timeout, cwd=out)   # impact25 writes its picture there
            print(name, temp, rows[(name, temp)], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--shatter-timeout", type=float, default=900)
    ap.add_argument("--parts", default="a,b,c,d,e",
                    help="parts to run (others are kept from benchmarks/capacity_results.json); c may be "
                         "limited to commands: c:shatter")
    args = ap.parse_args()
    parts = args.parts.split(",")
    path = os.path.join(HERE, "capacity_results.json")
    prev = json.load(open(path)) if os.path.exists(path) else {}
    kept = []

    def run(name, fn):
        if name in parts:
            out = fn()
            print(name, out, flush=True)
            return out
        kept.append(name)
        return prev.get(name)

    a = run("a", part_a)
    b = run("b", part_b)
    d = run("d", part_d)
    e = run("e", lambda: part_d(n=160, steps=1500))   # the default charge, 5 000 fragments alive
    only = [p.split(":", 1)[1] for p in parts if p.startswith("c:")]
    c_prev = {tuple(k.rsplit(" (", 1)[0:1]) + (k.rsplit(" (", 1)[1].rstrip(")"),): v
              for k, v in (prev.get("c") or {}).items()}
    if args.skip_e2e or not any(p == "c" or p.startswith("c:") for p in parts):
        c = c_prev
        kept.append("c")
    else:
        c = dict(c_prev) if only else {}
        c.update(part_c(args.shatter_timeout, only or None))
    with open(path, "w") as fh:
        json.dump({"machine": machine(), "a": a, "b": b, "d": d, "e": e, "c": {f"{k[0]} ({k[1]})": v for k, v in c.items()}}, fh,
                  indent=1, default=str)
    base = a[0][1]
    lines = [
        "## Breakage scenes at the cost of their live particles",
        "",
        f"`python benchmarks/bench_capacity.py` — one run, machine: {machine()}"
        + (f" (parts {', '.join(kept)} kept from the previous run of the same script)." if kept else "."),
        "",
        "**(a) Cost per step against spare capacity** (25 resolution-8 parents before the impact, walls + breakage):",
        "",
        "| run | ms per step | vs 1x window |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {label} | {t * 1e3:.3f} | {t / base:.2f}x |" for label, t in a]
    lines += [
        "",
        f"**(b) Vertex buckets** — a plate covered with fragments ({b['alive']} alive particles, {b['capacity']} slots, "
        f"buckets {b['buckets']} vertices): plane stage per bucket **{b['bucketed_ms']:.2f} ms** per step, one table "
        f"padded to the parent **{b['padded_ms']:.2f} ms** ({b['padded_ms'] / b['bucketed_ms']:.1f}x).",
        "",
    ]
    for label, x in (("d", d), ("e", e)):
        if x is None:
            continue
        lines += [
            f"**({label}) A breaking charge** — the shatter test with {x.get('n', 40)} particles, "
            f"{x.get('steps', 2000)} steps from the start, the lowest particle 2 mm above the plate ({x['alive']} alive, {x['events']} breakage events, "
            f"{x['capacity']} slots, neighbour-list width {x['neighbors_K']}, {x['active_pairs']} pairs with overlapping "
            f"bounding spheres; pair size classes (V, F) {x['pair_buckets']} with capacities {x['pair_capacity']}"
            f"{', full-SAT lists ' + str(x['sat_capacity']) if x.get('sat_capacity') else ''}; "
            f"getting there: compile {x['timings']['compile_s']:.0f} s in {x.get('compiles', '?')} compiles, run "
            f"{x['timings']['run_s']:.0f} s with {x['reallocations']} re-runs). Cost of each stage (ms, median):",
            "",
            "| stage | ms |",
            "| --- | --- |",
        ]
        lines += [f"| {k} | {v:.2f} |" for k, v in x["stages_ms"].items()]
        lines += ["", f"Pairs by size class against one padded table: "
                  f"{x['stages_ms']['pairs, one padded table'] / x['stages_ms']['pairs by size class']:.1f}x faster"
                  + (f"; the facing-face test before the full SAT: "
                     f"{x['stages_ms']['pairs by size class, no facing-face test'] / x['stages_ms']['pairs by size class']:.1f}x"
                     if 'pairs by size class, no facing-face test' in x['stages_ms'] else "")
                  + (f"; the separation cache: "
                     f"{x['stages_ms']['pairs by size class, no separation cache'] / x['stages_ms']['pairs by size class']:.1f}x"
                     if 'pairs by size class, no separation cache' in x['stages_ms'] else "")
                  + (f"; a list rebuild on half-reach cells (5 x 5 x 5) sized for the state "
                     f"({x['candidates_per_row_half_reach']} candidates per row) takes "
                     f"{x['stages_ms']['broad phase, rebuild, half-reach cells sized for the state'] / x['stages_ms']['broad phase, rebuild']:.2f}x "
                     f"the time of one on the run's full-reach cells ({x['candidates_per_row']})"
                     if 'broad phase, rebuild, half-reach cells sized for the state' in x['stages_ms'] else "")
                  + ".", ""]
    if e is not None:
        step_s = e["stages_ms"]["whole step (run_steps, 20 steps)"] / 1e3
        lines += [f"At (e)'s cost per step the default shatter run (29 563 steps) would take about "
                  f"{29563 * step_s / 60:.0f} minutes"
                  + (" (with the code of the run that measured (e), kept above; row (c) times the command "
                     "with the code of its own run)" if "e" in kept else "")
                  + ", and more as fragments multiply: the pairs whose bounding "
                  "spheres overlap (of which a few per cent touch) and the neighbour-list rebuilds after breakage "
                  "events are what costs (docs/status.md, Known limits, says what would close it).", ""]
    if c:
        lines += ["**(c) End to end** (wall seconds of the command, cold = empty pattern and XLA caches):", "",
                  "| command | cache | wall s | patterns s | compile s | run s | slots (first → final) | events |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for (name, temp), r in c.items():
            if r.get("timeout"):
                lines.append(f"| `{name}` | {temp} | > {r['wall_s']:.0f} (stopped) | | | | | |")
                continue
            if r.get("error"):
                lines.append(f"| `{name}` | {temp} | {r['wall_s']:.1f} (error: {r['error']}) | | | | | |")
                continue
            f = lambda k: f"{r[k]:.1f}" if isinstance(r.get(k), (int, float)) else ""
            lines.append(f"| `{name}` | {temp} | {r['wall_s']:.1f} | {f('patterns_s')} | {f('compile_s')} | "
                         f"{f('run_s')} | {r.get('initial_capacity', '')} → {r.get('capacity', '')} | "
                         f"{r.get('n_breakage_events', '')} |")
    write_section("capacity", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
