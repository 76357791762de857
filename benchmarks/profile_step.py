"""Where a breaking charge's step spends its time: the cost of each named stage.

    python benchmarks/profile_step.py [--particles 40] [--steps 1000] [--profile-steps 20]

Runs the shatter test's charge (``--particles``, defaults otherwise) for ``--steps`` steps
through the runner (lists grown as needed), then traces ``--profile-steps`` more steps of
the compiled chunk with ``jax.profiler`` and sums the time of every XLA kernel by the
named scope of the step it belongs to (``jaxbreak.step.make_step`` names each stage:
``geometry``, ``broad_phase``, ``walls``, ``pairs`` with ``entries``, ``separation_cache``, ``geometry``,
``pair_class<b>``, ``respond``; ``integrate``, ``breakage``, ``checks``).  The kernel ->
scope map comes from the compiled module's HLO text (each op's ``op_name`` metadata).
Prints milliseconds per step; kernels of a neighbour-list rebuild are counted in
``broad_phase`` (the number of rebuilds in the traced steps is printed with them).
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time

import jax

from jaxbreak.observables import default_record
from jaxbreak.runner import _compiled_chunk, simulate
from jaxbreak.scenes.shatter import ShatterOptions, charge_state, shatter_scene

#: the named scopes of the step and of the pair stage (jaxbreak.step, jaxbreak.step.pairs)
STAGES = ("geometry", "broad_phase", "walls", "pairs", "integrate", "breakage", "feed", "checks")
PAIR_PARTS = ("entries", "separation_cache", "geometry", "respond")


def scope_of(op_name: str) -> str:
    """``stage`` or ``stage/part`` (pairs: ``pairs/geometry/pair_class1``) of an HLO op name."""
    parts = op_name.split("/")
    for k, p in enumerate(parts):
        if p in STAGES:
            rest = [q for q in parts[k + 1:] if q in PAIR_PARTS or q.startswith("pair_class")]
            return "/".join([p] + rest[:2])
    return "(outside the stages: scan, records)"


def kernel_scopes(hlo_text: str) -> dict:
    scopes = {}
    for m in re.finditer(r'^\s*(?:ROOT )?%([\w.\-]+) = [^\n]*?op_name="([^"]*)"', hlo_text, re.M):
        scopes.setdefault(m.group(1), scope_of(m.group(2)))
    return scopes


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=40)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--profile-steps", type=int, default=20)
    args = ap.parse_args()
    opts = ShatterOptions(n_particles=args.particles)
    scene, _ = shatter_scene(opts)
    state, initial = charge_state(opts, scene)
    res = simulate(scene, state, args.steps, chunk_steps=250, initial_capacity=initial)
    st, pairs, cfg, params = res.state, res.pairs, res.config, scene.params()
    n = args.profile_steps
    chunk = _compiled_chunk(cfg, n, default_record).lower(params, st, pairs).compile()
    scopes = kernel_scopes(chunk.as_text())
    jax.block_until_ready(chunk(params, st, pairs))
    t0 = time.perf_counter()
    out = jax.block_until_ready(chunk(params, st, pairs))
    wall = (time.perf_counter() - t0) / n
    rebuilds = int(out[1].nbrs.build_count) - int(pairs.nbrs.build_count)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(chunk(params, st, pairs))
        events = json.load(gzip.open(glob.glob(d + "/**/*perfetto_trace.json.gz", recursive=True)[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total = collections.Counter()
    for e in events:
        op = (e.get("args") or {}).get("hlo_op")
        if e.get("ph") == "X" and op is not None:
            total[scopes.get(op, "(outside the stages: scan, records)")] += e["dur"] * 1e-3 / n
    print(f"state: {int(st.alive.sum())} alive in {st.capacity} slots, {int(st.breakage_events)} breakage events; "
          f"{n} steps traced, {rebuilds} neighbour-list rebuilds among them; wall {wall * 1e3:.1f} ms per step "
          f"(kernel times below are summed over threads)")
    for k, ms in total.most_common():
        print(f"{ms:9.2f} ms/step  {k}")


if __name__ == "__main__":
    main()
