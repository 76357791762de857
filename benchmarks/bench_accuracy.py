"""What accuracy costs in time: the drop test (Hooke, e = 0.43, sphere on a plate) against its
analytic solution for a range of time steps, float32 and float64.

    python benchmarks/bench_accuracy.py
"""
import json

from _common import machine, write_section


def main():
    import jax
    jax.config.update("jax_enable_x64", True)
    from jaxbreak.scenes.drop import DropOptions, analytic_hooke, run_drop

    rows = []
    for dtype in ("float32", "float64"):
        for spc in (20, 50, 100, 200, 500, 1000, 2000):
            opts = DropOptions(restitution=0.43, friction=0.0, gravity=False, dtype=dtype, steps_per_contact=spc,
                               orientations=64)
            run_drop(opts)                       # compile
            out = run_drop(opts)
            wall = out["compute_s"]
            ref = analytic_hooke(stiffness=opts.stiffness, mass=out["mass_kg"], restitution=0.43, velocity=opts.velocity)
            rows.append({"dtype": dtype, "steps_per_contact": spc, "dt_s": out["dt_s"],
                         "restitution_error": out["restitution"] / 0.43 - 1,
                         "peak_force_error": out["max_compressive_force_N"] / ref["max_compressive_force_N"] - 1,
                         "contact_time_error": out["contact_time_s"] / ref["contact_time_s"] - 1,
                         "wall_s_per_64_drops": wall})
            print(json.dumps(rows[-1]))
    table = ["| dtype | steps per contact | dt [s] | restitution error | peak-force error | contact-time error | compute s (64 drops, vmapped) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    table += [f"| {r['dtype']} | {r['steps_per_contact']} | {r['dt_s']:.2e} | {r['restitution_error']:+.2e} | "
              f"{r['peak_force_error']:+.2e} | {r['contact_time_error']:+.2e} | {r['wall_s_per_64_drops']:.2e} |" for r in rows]
    write_section("accuracy", f"""
## What accuracy costs in time

`python benchmarks/bench_accuracy.py` — 40 mm sinter sphere, 5 m/s onto steel, Hooke k_n = 1e6 N/m,
e = 0.43, no gravity; errors against the exact damped oscillator; 64 drops as one vmapped batch per row.
Machine: {machine()}.

{chr(10).join(table)}

Read: from about 100-200 steps per contact all three errors are below 1 %; the drop test's
default (1000 steps per contact) is at the 1e-4 to 5e-4 level (peak sampling and one-step
contact-time resolution).  The wall time is that of the compiled, vmapped batch (compile
excluded).  The scene time-step check (0.2 of the critical step, ~10 steps per contact) is about
stability; accuracy is this table, and float32 costs nothing in accuracy here.
""")


if __name__ == "__main__":
    main()
