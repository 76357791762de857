"""What the polyhedron contact costs and saves on a breakage outcome: particle-on-particle
impacts, the fast face-normal SAT against the exact SAT (issue 14's one setting impact25
cannot measure: its particles meet only the plate, whose contact is exact for every shape).

The main part (minutes): per velocity, ``ORIENTATIONS`` head-on collisions of two free sinter
parents (UV sphere 8, the `balanced` preset), each orientation pair run with both contacts
(paired), one vmapped batch each, compile excluded.  What the breakage model makes of an
impact is its peak compressive force maxCF: the script reports maxCF's paired difference, the
force law a = median maxCF / v (Eq. 2) a calibration would fit, and the expected PSD of an
impacted particle (the model's probabilities at E = (maxCF / a)^2 / 2, Eq. 2 and 6; one
level), with the run times.

``--breakage-seeds N`` also runs the breakage scene (``pair_scene``/``pair_state``: ``PAIRS``
targets resting on the steel plate, a projectile falling onto each at ``VELOCITY``, breakage
on, fragments touching each other and the plate) with both contacts at seeds 0..N-1 (the
same orientations and breakage draws at a seed): the sampled PSD at the end.  The exact SAT
evaluates every neighbour entry of every fragment: tens of minutes a seed on 2 cores.

    python benchmarks/bench_accuracy_pairs.py                     # about 15 minutes on 2 cores
    python benchmarks/bench_accuracy_pairs.py --orientations 8    # a smoke run

Writes docs/accuracy_pairs.json and the section "accuracy-pairs" of docs/benchmarks.md.
"""
import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

from _common import load_runs, machine, run_missing, save_runs, write_section

HERE = os.path.dirname(os.path.abspath(__file__))
DOCS = os.path.join(HERE, "..", "docs")

PAIRS = 4
VELOCITY = 10.0
VELOCITIES = (5.0, 10.0, 25.0)
ORIENTATIONS = 32
ROWS = [("exact SAT (reference)", "balanced, exact separating-axis depth", True),
        ("face-normal SAT", "balanced (the preset's)", False)]


def pair_scene(exact: bool, velocity: float = VELOCITY):
    """(scene, options) of the pair impacts (see the module docstring)."""
    from jaxbreak.scenes.impact25 import ImpactOptions, impact_scene

    opts = ImpactOptions(velocity=velocity, accuracy="balanced", resolution=8)
    scene, _, _ = impact_scene(opts, particle_contact=True)
    return dataclasses.replace(scene, exact_polyhedra=exact), opts


def pair_state(scene, opts, seed: int, n_pairs: int = PAIRS):
    """Targets resting on the plate (1e-4 m above it), projectiles 1e-3 m above their targets'
    bounding spheres, falling at ``opts.velocity``; random orientations from ``seed``."""
    from jaxbreak.scenes.impact25 import grid_xy
    from jaxbreak.world.state import random_orientations

    r = scene.shapes[0].radius
    xy = grid_xy(n_pairs, 3.0 * opts.diameter)
    z_target = r + 1e-4
    pos = np.concatenate([np.column_stack([xy, np.full(n_pairs, z_target)]),
                          np.column_stack([xy, np.full(n_pairs, z_target + 2 * r + 1e-3)])])
    vel = np.concatenate([np.zeros((n_pairs, 3)), np.tile([0.0, 0.0, -opts.velocity], (n_pairs, 1))])
    return scene.make_state(capacity=2 * n_pairs, position=pos, velocity=vel,
                            orientation=random_orientations(2 * n_pairs, 7919 * (seed + 1)), seed=seed)


def run_one(label, exact, seed, n_pairs=PAIRS):
    from jaxbreak.observables import psd_fractions, psd_record
    from jaxbreak.runner import simulate

    scene, opts = pair_scene(exact)
    state = pair_state(scene, opts, seed, n_pairs)
    m = scene.shapes[0].mass(opts.density)
    t_contact = math.pi * math.sqrt(0.5 * m / opts.stiffness)     # the pair's reduced mass m/2
    # the fall through the gap, the pair's contact, the target's rebound on the plate, the delay
    n_steps = int(math.ceil((1e-3 / opts.velocity + 4 * t_contact) / scene.dt)) + 2 * opts.delay + 100
    chunk = math.ceil(n_steps / 4)
    res = simulate(scene, state, 4 * chunk, chunk_steps=chunk, record=psd_record, capacity="auto")
    rec = res.records
    psd = psd_fractions(np.asarray(rec["class_mass"])[-1][None])[0]
    mass = np.asarray(rec["mass"])
    return {"label": label, "seed": seed, "exact_polyhedra": exact, "dt_s": scene.dt, "steps": 4 * chunk,
            "run_s": res.timings["run_s"], "compile_s": res.timings["compile_s"], "host_s": res.timings["host_s"],
            "compiles": res.timings["compiles"], "n_breakage_events": int(np.asarray(res.state.breakage_events)),
            "n_final": int(np.asarray(res.state.alive).sum()),
            "mass_relative_change": float(abs(mass[-1] / mass[0] - 1)),
            "psd": dict(zip(scene.class_names, [float(x) for x in psd]))}


def _cf_record(state, n_contacts, params=None):
    return state.compressive_force[0]


def force_batch(exact: bool, velocity: float, n_orientations: int = ORIENTATIONS, *, seed: int = 0,
                repeats: int = 1):
    """Head-on collisions of two free parents (no gravity, no walls, no breakage), one
    vmapped batch of ``n_orientations`` orientation pairs: the projectile at ``velocity``
    [m/s] onto the target at rest, centres on one vertical line.  Returns the peak
    compressive force of each (N,) [N] and the batch's run time [s] (median of ``repeats``
    calls of the program compiled ahead)."""
    import statistics
    import time

    import jax
    import jax.numpy as jnp

    from jaxbreak.broadphase.contact_lists import allocate_pairs
    from jaxbreak.runner import run_steps
    from jaxbreak.scenes.impact25 import ImpactOptions
    from jaxbreak.world import materials as mat
    from jaxbreak.world.scene import Effects, Scene
    from jaxbreak.world.shapes import uv_sphere
    from jaxbreak.world.state import random_orientations

    opts = ImpactOptions(velocity=velocity, accuracy="balanced", resolution=8)
    parent = uv_sphere(opts.diameter, opts.resolution, name=opts.size_classes[0])
    kwargs = dict(shapes=[parent], materials=[dataclasses.replace(mat.SINTER, density=opts.density)],
                  interactions=mat.SHATTER_INTERACTIONS,
                  effects=Effects(gravity=False, walls=False, particle_contact=True, friction=True, rotation=True),
                  law="hooke", stiffness=opts.stiffness, dtype=opts.dtype, exact_polyhedra=exact)
    # the time step of the breakage scene (its fragments are lighter than the parent)
    scene = Scene(dt=pair_scene(exact, velocity)[0].dt, **kwargs)
    m, r, gap = parent.mass(opts.density), parent.radius, 1e-4
    t_contact = math.pi * math.sqrt(0.5 * m / opts.stiffness)         # the reduced mass m/2
    n_steps = int(math.ceil((gap / velocity + 2.0 * t_contact) / scene.dt))
    q = random_orientations(2 * n_orientations, 104729 + seed)
    cfg, params = scene.step_config(), scene.params()
    states = [scene.make_state(capacity=2, position=[[0, 0, 0], [0, 0, 2 * r + gap]],
                               velocity=[[0, 0, 0], [0, 0, -velocity]], orientation=q[2 * i: 2 * i + 2])
              for i in range(n_orientations)]
    pairs = [allocate_pairs(scene, params, s, max_neighbors=1, active_capacity=None, wall_capacity=None)
             for s in states]
    stack = lambda xs: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *xs)             # noqa: E731
    states, pairs = stack(states), stack(pairs)
    fn = jax.jit(jax.vmap(lambda st, pr: run_steps(cfg, params, st, n_steps, pairs=pr, record=_cf_record)[2]))
    t0 = time.perf_counter()
    fn = fn.lower(states, pairs).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        cf = np.asarray(jax.block_until_ready(fn(states, pairs)))               # (N, steps)
        times.append(time.perf_counter() - t0)
    return {"max_cf": cf.max(axis=1), "run_s": statistics.median(times), "compile_s": compile_s,
            "dt_s": scene.dt, "steps": n_steps, "mass_kg": m, "touched": bool(np.all(cf.max(axis=1) > 0))}


def expected_psd(max_cf, mass):
    """(N, J) the model's replacement probabilities (Fig. 3) at each peak force: the
    expected PSD of a particle one impact breaks (one level: a pattern of class j leaves
    its mass in class j), with Eq. 2 (v = maxCF / a, a = A m^b, the embedded model's Hooke
    force law of impact25) and Eq. 6 (E = v^2/2), gated at the table's minimum energy."""
    from jaxbreak.breakage.model import default_model, probabilities_at
    from jaxbreak.scenes.impact25 import ImpactOptions, scene_force_law
    from jaxbreak.world import materials as mat

    A, b = scene_force_law(ImpactOptions().stiffness, mat.SHATTER_INTERACTIONS[("sinter", "steel")].restitution)
    model = dataclasses.replace(default_model(), force_law_A=A, force_law_b=b)
    v = np.asarray(max_cf, np.float64) / (A * mass**b)
    return probabilities_at(model, 0.5 * v * v, gate_min_energy=True), list(model.size_classes)


def force_rows(velocities=VELOCITIES, n_orientations=ORIENTATIONS):
    """Per velocity: the exact and the fast SAT on the same orientation pairs; the paired
    differences of the peak force, of the force law a = median maxCF / v (Eq. 2) and of the
    expected PSD; the run-time ratio."""
    out = []
    for v in velocities:
        ex, fa = force_batch(True, v, n_orientations), force_batch(False, v, n_orientations)
        p_ex, classes = expected_psd(ex["max_cf"], ex["mass_kg"])
        p_fa, _ = expected_psd(fa["max_cf"], fa["mass_kg"])
        d = p_fa - p_ex                                                          # (N, J)
        mean, se = d.mean(0), d.std(0, ddof=1) / math.sqrt(len(d))
        rel = fa["max_cf"] / ex["max_cf"] - 1.0
        row = {"velocity_m_s": v, "orientations": n_orientations, "dt_s": ex["dt_s"], "steps": ex["steps"],
               "exact_run_s": ex["run_s"], "fast_run_s": fa["run_s"], "relative_cost": fa["run_s"] / ex["run_s"],
               "exact_compile_s": ex["compile_s"], "fast_compile_s": fa["compile_s"],
               "all_touched": ex["touched"] and fa["touched"],
               "max_cf_rel_diff_median": float(np.median(rel)), "max_cf_rel_diff_p05": float(np.percentile(rel, 5)),
               "max_cf_rel_diff_p95": float(np.percentile(rel, 95)),
               "max_cf_rel_diff_max_abs": float(np.max(np.abs(rel))),
               "force_law_a_exact": float(np.median(ex["max_cf"]) / v), "force_law_a_fast": float(np.median(fa["max_cf"]) / v),
               "classes": classes, "expected_psd_exact": p_ex.mean(0).tolist(), "expected_psd_fast": p_fa.mean(0).tolist(),
               "psd_error": float(np.max(np.abs(mean))), "psd_error_upper95": float(np.max(np.abs(mean) + 1.96 * se)),
               "systematic": bool(np.any(np.abs(mean) > 1.96 * se + 1e-12)),
               "fines_diff": float(mean[-1]), "fines_diff_se": float(se[-1])}
        print(json.dumps({k: row[k] for k in ("velocity_m_s", "exact_run_s", "fast_run_s", "relative_cost",
                                               "max_cf_rel_diff_median", "psd_error", "psd_error_upper95")}), flush=True)
        out.append(row)
    return out


def write_outputs(result):
    from jaxbreak.io.results import write_json

    write_json(os.path.join(DOCS, "accuracy_pairs.json"), result)
    rows = result["force"]
    classes = rows[0]["classes"]
    fmt = lambda xs: " / ".join(f"{x:.3f}" for x in xs)                      # noqa: E731
    table = "\n".join(
        f"| {r['velocity_m_s']:g} | {r['exact_run_s']:.2f} | {r['fast_run_s']:.3f} | {r['relative_cost']:.4f} | "
        f"{100 * r['max_cf_rel_diff_median']:+.2f} % ({100 * r['max_cf_rel_diff_p05']:+.2f} to "
        f"{100 * r['max_cf_rel_diff_p95']:+.2f} %) | {r['force_law_a_exact']:.1f} / {r['force_law_a_fast']:.1f} | "
        f"{fmt(r['expected_psd_exact'])} | {fmt(r['expected_psd_fast'])} | {r['psd_error']:.4f} | "
        f"{r['psd_error_upper95']:.4f}{' (systematic)' if r['systematic'] else ''} |" for r in rows)
    runs = result.get("breakage_runs") or []
    run_lines = "\n".join(
        f"| {r['label']} | {r['seed']} | {r['run_s']:.1f} | {r['compile_s']:.0f} | {r['compiles']} | "
        f"{r['n_breakage_events']} | {r['n_final']} | {fmt(r['psd'].values())} | {r['mass_relative_change']:.1e} |"
        for r in runs)
    breakage = "" if not runs else f"""
**With breakage on** (`--breakage-seeds N`): {PAIRS} such impacts a run, each target resting on the
steel plate, fragments touching each other and the plate (`pair_scene`, `pair_state`), the PSD at the
end (sampled: the same breakage draws in both rows at a seed).  {result.get('breakage_note', '')}

| contact | seed | run s | compile s | compiles | events | particles at the end | PSD ({' / '.join(classes)}) | mass change |
| --- | --- | --- | --- | --- | --- | --- | --- | --- |
{run_lines}
"""
    write_section("accuracy-pairs", f"""
### The polyhedron contact on a breakage outcome (`bench_accuracy_pairs.py`)

Particle-on-particle impacts, the setting impact25 cannot measure (its particles meet only the
plate, whose contact is exact for every shape).  Per velocity, {rows[0]['orientations']} head-on collisions of two free
sinter parents (UV sphere 8, 40 mm, the `balanced` preset: float32, Hooke k = 1e6 N/m, the breakage
scene's time step), each pair of orientations run with the exact SAT and with the face-normal SAT
(paired: the same orientations), one vmapped batch each, compile excluded.  The outcome is what the
breakage model makes of each impact: the peak compressive force maxCF, the force law a = median maxCF / v
(Eq. 2) a calibration would fit, and the expected PSD of the impacted particle (the model's
replacement probabilities at E = (maxCF / a)^2 / 2, Eq. 2 and 6, with the embedded model's a; one level:
a pattern of class j leaves its mass in class j).  PSD error: the largest |mean paired difference| of
a class's expected mass fraction, 95 % upper with 1.96 SE over the orientations.
Machine: {result['machine']}.  Numbers: `docs/accuracy_pairs.json`.

| v m/s | exact run s | fast run s | cost vs exact | maxCF fast/exact - 1: median (5-95 %) | a exact / fast | expected PSD exact ({' / '.join(classes)}) | expected PSD fast | PSD error | 95 % upper |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
{table}

The two contacts differ in the depth of an edge-edge contact (the face-normal SAT's is slightly deeper,
`Scene.exact_polyhedra`) and in the contact point (the exact SAT's is the intersection's centroid), so in
the torques and the force history that follows; a PSD error of 0: both contacts' energies lie beyond the
table's last knot (clamped rows, Fig. 3).
{breakage}""")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--orientations", type=int, default=ORIENTATIONS,
                    help=f"orientation pairs per velocity (default {ORIENTATIONS})")
    ap.add_argument("--breakage-seeds", type=int, default=0,
                    help="also run the breakage scene at seeds 0 .. N-1, both contacts (the exact SAT: "
                         "tens of minutes a seed)")
    ap.add_argument("--runs", default=os.path.join(DOCS, "accuracy_pairs_runs.json"),
                    help="the breakage runs file (appended to, resumable)")
    ap.add_argument("--one", nargs=2, type=int, metavar=("ROW", "SEED"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:                        # a child: one breakage run, appended to the runs file
        from jaxbreak.cli.compile_cache import enable_compilation_cache

        enable_compilation_cache()
        label, _, exact = ROWS[args.one[0]]
        run = run_one(label, exact, args.one[1])
        save_runs(args.runs, load_runs(args.runs) + [run])
        print(json.dumps({k: run[k] for k in ("label", "seed", "run_s", "compile_s", "compiles",
                                              "n_breakage_events", "n_final")}), flush=True)
        return 0
    result = {"machine": machine(), "force": force_rows(n_orientations=args.orientations)}
    if args.breakage_seeds:
        run_missing(__file__, args.runs, [r[0] for r in ROWS], range(args.breakage_seeds))
    result["breakage_runs"] = load_runs(args.runs)
    write_outputs(result)


if __name__ == "__main__":
    sys.exit(main())
