"""What accuracy costs in time on a breaking charge: the PSD of a small shatter test (issue 14)
against the settings a bulk scene's presets change, paired at the same seeds.

    python benchmarks/bench_accuracy_shatter.py                 # 5 seeds x 4 rows, ~1.5-2.5 h on 2 cores
    python benchmarks/bench_accuracy_shatter.py --seeds 2 --rows 2   # a smoke run
    python benchmarks/bench_accuracy_shatter.py --from-runs     # redraw from the runs file (no runs)

The charge: ``ShatterOptions(n_particles=8, duration=0.01)`` — the 2 x 2 x 2 charge landing at
8.6 m/s (g H = 37 J/kg), polyhedron pairs on, breakage on; seed s sets the jitter, the
orientations, the patterns' seed and the breakage draws in every row.  Unlike impact25, the
particles of a charge touch one another, so a setting that changes one contact's last bits
changes the whole charge's later history (a chaotic system): the paired difference of a row is
its systematic effect *plus* a statistical part that pairing cannot remove.  The 95 % upper
bound (|mean| + t SE over the S seeds, t Student's 0.975 quantile with S - 1 degrees of
freedom) covers both; "systematic" when the interval excludes 0.

The reference is the ``fine`` preset of the bulk scenes (dt/2, UV sphere 12, float64, the
face-normal SAT).  The exact polyhedron SAT is not a row: at ~0.5 ms a pair it costs hours
for one breaking charge (docs/status.md).

Seed-major: every seed runs every row before the next seed starts, so a run stopped early
still has paired rows.  Each finished run is appended to the runs file (``--runs``, JSON;
default ``docs/accuracy_shatter_runs.json``, committed with the results it gave),
and a re-started study skips the runs it holds (same rows, same charge).  Each run is its own
process (``--one ROW SEED``): one process that compiled ~18 breaking-charge steps crashed in
XLA's CPU JIT ("LLVM compilation error: Cannot allocate memory", then a segfault); the
persistent XLA cache still lets the runs share their compiled programs.

Writes docs/accuracy_shatter.json, docs/accuracy_shatter_error_time.png and the section
"accuracy-shatter" of docs/benchmarks.md.
"""
import argparse
import json
import os
import sys

import numpy as np

from _common import load_runs, machine, run_missing, save_runs, write_section
from bench_accuracy_study import DOCS, _row_table, paired, plot

PARTICLES, DURATION = 8, 0.01

# (label, what it changes, ShatterOptions overrides); the first row is the reference
ROWS = [
    ("fine (reference)", "dt/2, res 12, float64", {"accuracy": "fine"}),
    ("balanced", "automatic dt, res 8, float32", {"accuracy": "balanced"}),
    ("draft", "automatic dt, res 6, float32", {"accuracy": "draft"}),
    ("balanced, skin x2", "balanced, neighbour skin 2 x the default", {"accuracy": "balanced", "skin_scale": 2.0}),
]


def _options(kw, seed):
    from jaxbreak.broadphase.contact_lists import neighbor_skin
    from jaxbreak.scenes.shatter import ShatterOptions, shatter_scene

    kw = dict(kw)
    scale = kw.pop("skin_scale", None)
    opts = ShatterOptions(n_particles=PARTICLES, duration=DURATION, seed=seed, **kw)
    if scale is not None:
        import dataclasses

        scene, _ = shatter_scene(opts)
        opts = dataclasses.replace(opts, neighbor_skin=scale * neighbor_skin(scene))
    return opts


def run_one(label, kw, seed):
    from jaxbreak.scenes.shatter import run_shatter

    out = run_shatter(_options(kw, seed))
    out.pop("_result")
    keys = ("dt_s", "steps", "run_s", "compile_s", "host_s", "compiles", "n_breakage_events", "n_final",
            "neighbor_skin_m", "resolution", "dtype", "exact_polyhedra", "mass_initial_kg", "mass_final_kg")
    return {"label": label, "seed": seed, **{k: out[k] for k in keys}, "psd": out["psd"]}


def summarise(runs, rows):
    """One row per setting over the seeds every chosen row finished (paired)."""
    labels = [r[0] for r in rows]
    by = {(r["label"], r["seed"]): r for r in runs}
    seeds = sorted({s for (_, s) in by if all((lab, s) in by for lab in labels)})
    if len(seeds) < 2:
        raise SystemExit(f"need at least 2 seeds finished by every row, have {len(seeds)}")
    classes = list(by[(labels[0], seeds[0])]["psd"])
    out = []
    for label, what, _ in rows:
        rs = [by[(label, s)] for s in seeds]
        out.append({"label": label, "changes": what, "dt_s": rs[0]["dt_s"], "steps": rs[0]["steps"],
                    "run_s": float(sum(r["run_s"] for r in rs)), "compile_s": float(sum(r["compile_s"] for r in rs)),
                    "host_s": float(sum(r["host_s"] for r in rs)), "compiles": int(sum(r["compiles"] for r in rs)),
                    "events_mean": float(np.mean([r["n_breakage_events"] for r in rs])),
                    "n_final_mean": float(np.mean([r["n_final"] for r in rs])),
                    "mass_relative_change_max": float(max(abs(r["mass_final_kg"] / r["mass_initial_kg"] - 1) for r in rs)),
                    "classes": classes, "psd": [[r["psd"][c] for c in classes] for r in rs]})
    ref = out[0]
    from scipy import stats

    z = float(stats.t.ppf(0.975, len(seeds) - 1))     # a few seeds: Student's t, not 1.96
    for r, (label, _, _) in zip(out, rows):
        r.update(paired(r, ref, z=z))
        # per seed against the reference of the same seed (run close in time: this machine's
        # speed drifts by 2-3x over an hour), the median over the seeds
        r["relative_cost"] = float(np.median([by[(label, s)]["run_s"] / by[(labels[0], s)]["run_s"] for s in seeds]))
    return {"machine": machine(), "particles": PARTICLES, "duration_s": DURATION, "seeds": seeds, "t_quantile": z,
            "rows": out}


def write_outputs(result):
    from jaxbreak.io.results import write_json

    write_json(os.path.join(DOCS, "accuracy_shatter.json"), result)
    rows = result["rows"]
    plot(rows, os.path.join(DOCS, "accuracy_shatter_error_time.png"),
         title=f"shatter, {result['particles']} particles, {result['duration_s']:g} s: PSD error against wall "
               f"time, {len(result['seeds'])} seeds")
    ref = rows[0]
    lines = []
    for r in rows[1:]:
        lines.append(f"{r['label']}: {r['relative_cost']:.2f} of the reference's run time, PSD error {r['psd_error']:.3f} "
                     f"(95 % upper {r['psd_error_upper95']:.3f}{', systematic' if r['systematic'] else ''}), "
                     f"{r['events_mean']:.1f} events per charge (reference {ref['events_mean']:.1f}).")
    n_mass = result["particles"]
    write_section("accuracy-shatter", f"""
### The small shatter test (`bench_accuracy_shatter.py`)

The 8-particle charge of `ShatterOptions(n_particles={n_mass}, duration={result['duration_s']:g})` (2 x 2 x 2,
landing at 8.6 m/s, particle contacts and breakage on), seeds {result['seeds'][0]}-{result['seeds'][-1]} in every
row (paired), the same error measure as the impact25 table but with Student's t ({result['t_quantile']:.2f} for
{len(result['seeds'])} seeds) in place of 1.96.  The reference is the bulk `fine` preset with the
face-normal SAT (the exact SAT costs hours for a breaking charge).  Run s: the compiled runs summed over the seeds
(compile excluded); cost vs fine: the median over the seeds of the run time over the reference's at the same
seed (the rows of a seed run one after the other; this machine's speed drifts over an hour); compile s summed
likewise (the command line's persistent XLA cache on: a list size compiles once, so compile s depends on what
the cache already held; a re-run seed compiles little).  The runs, one record each: `docs/accuracy_shatter_runs.json`.  One
particle of the {n_mass} is 1/{n_mass} = {1 / n_mass:.3f} of the mass: the PSD of one charge moves in steps of
whole fragments, and the charge is chaotic (its particles touch), so pairing removes less of the statistical
part than in impact25.  dt and steps: the first seed's (the automatic step follows the lightest fragment of the
seed's patterns).  Machine: {result['machine']}.
Picture: `docs/accuracy_shatter_error_time.png`; numbers: `docs/accuracy_shatter.json`.

{_row_table(rows)}

| setting | compiles | compile s | host s | events per charge | particles at the end | largest mass change |
| --- | --- | --- | --- | --- | --- | --- |
""" + "\n".join(f"| {r['label']} | {r['compiles']} | {r['compile_s']:.0f} | {r['host_s']:.0f} | {r['events_mean']:.2f} | "
                f"{r['n_final_mean']:.0f} | {r['mass_relative_change_max']:.1e} |" for r in rows) + "\n\n" + "\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1 (default 5)")
    ap.add_argument("--rows", type=int, default=len(ROWS), help="the first N rows of the study (default: all)")
    ap.add_argument("--runs", default=os.path.join(DOCS, "accuracy_shatter_runs.json"),
                    help="the runs file (appended to, resumable; default docs/accuracy_shatter_runs.json, kept "
                         "in the repository so that a later session can add seeds or rows)")
    ap.add_argument("--from-runs", action="store_true", help="only summarise the runs file")
    ap.add_argument("--one", nargs=2, type=int, metavar=("ROW", "SEED"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    rows = ROWS[: max(1, args.rows)]
    if args.one is not None:                        # a child: one run, appended to the runs file
        import jax
        jax.config.update("jax_enable_x64", True)
        from jaxbreak.cli.compile_cache import enable_compilation_cache

        enable_compilation_cache()      # as the command line does: the runs share their programs
        label, _, kw = ROWS[args.one[0]]
        run = run_one(label, kw, args.one[1])
        save_runs(args.runs, load_runs(args.runs) + [run])
        print(json.dumps({k: run[k] for k in ("label", "seed", "run_s", "compile_s", "compiles",
                                              "n_breakage_events")}), flush=True)
        return 0
    if not args.from_runs:
        run_missing(__file__, args.runs, [r[0] for r in rows], range(args.seeds))
    write_outputs(summarise(load_runs(args.runs), rows))


if __name__ == "__main__":
    sys.exit(main())
