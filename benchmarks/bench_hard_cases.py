"""The hard-case suite, full sizes (jaxbreak.scenes.hard_cases): each case's outcome —
finite, particles lost, mass drift, energy gained, largest penetration — against its bounds,
in float32 and float64.

    python benchmarks/bench_hard_cases.py      # a few minutes on 2 cores
"""
import json
import sys

from _common import machine, write_section


def main():
    import jax
    jax.config.update("jax_enable_x64", True)
    from jaxbreak.scenes.hard_cases import CASES, run_case

    rows = []
    for name in CASES:
        for dtype in (("float32",) if name == "float32 long run" else ("float32", "float64")):
            out = run_case(name, size="full", dtype=dtype)
            drift_ok = out["mass_drift"] <= (1e-6 if dtype == "float32" else 1e-12)
            out["ok"] = bool(out["finite"] and out["particles_lost"] == 0 and drift_ok
                             and max(out["energy_gained"], out["breakage_energy_jump"]) <= out["energy_bound"]
                             and 0 < out["checked_penetration_m"] <= out["penetration_bound_m"])
            rows.append(out)
            print(json.dumps(out), flush=True)
    table = ["| case | dtype | steps | dt [s] | finite | lost | mass drift | energy gained / at breakage (bound) | "
             "penetration [m] (bound) | breakage events | wall s | ok |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        table.append(f"| {r['case']} | {r['dtype']} | {r['steps']} | {r['dt_s']:.2e} | {'yes' if r['finite'] else 'NO'} | "
                     f"{r['particles_lost']} | {r['mass_drift']:.1e} | {r['energy_gained']:.1e} / {r['breakage_energy_jump']:.1e} ({r['energy_bound']:g}) | "
                     f"{r['checked_penetration_m']:.2e}{' at rest' if r['checked_penetration_m'] != r['max_penetration_m'] else ''} ({r['penetration_bound_m']:.2e}) | {r['breakage_events']} | "
                     f"{r['wall_s']:.1f} | {'yes' if r['ok'] else 'NO'} |")
    bounds = sorted({(r["case"], r["energy_bound_why"], r["penetration_reference"]) for r in rows})
    why = "\n".join(f"* {c}: energy — {e}; penetration bound — {p}." for c, e, p in bounds)
    write_section("hard-cases", f"""
## Hard-case suite

`python benchmarks/bench_hard_cases.py` — the full sizes of `jaxbreak.scenes.hard_cases` (the tests run
the small sizes of the same cases, `tests/step/test_hard_cases.py`).  Mass drift: largest |M(t) - M(0)| / M(0)
(bound 1e-6 float32, 1e-12 float64); energy gained: largest rise of kinetic + m g z above the start,
relative (the springs' energy is not counted), and its rise in the 200 steps after a breakage event
(overlapping fragments release their springs' energy there); penetration: the deepest point below the plate over the
run (for the resting cases: at the end, the landing's peak beside it in the JSON).  Machine: {machine()}.

{chr(10).join(table)}

What each bound is:

{why}
""")
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
