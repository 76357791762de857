"""Strong (and weak) scaling of impact25 replicates over forced host devices (jaxbreak.core.devices).

    python benchmarks/bench_devices.py [--devices 1,2] [--replicates 8] [--particles 4] [--weak] [--write]

``--weak``: R replicates *per device* instead (D R in all, work growing with D); every D's
first R replicates must equal D = 1's bit for bit (members are independent).

One process with ``XLA_FLAGS=--xla_force_host_platform_device_count=<max of --devices>``
(set here, before jax is imported); for each device count D the same batch of R replicates
(fixed total work) is run once to compile, then ``--repeats`` times: the median of the
runner's ``run_s`` (compile excluded; the chunk re-run after slot growth included).  Every
D must give the same PSD per replicate as D = 1 bit for bit (checked).  ``--write``
replaces the ``devices-scaling`` section of docs/benchmarks.md.

On a CPU the forced devices share the host's cores (and XLA's intra-op threads), so the
speed-up is bounded by the cores: on 2 cores only D = 1, 2 make sense.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", default="1,2", help="device counts to time (comma-separated)")
    ap.add_argument("--replicates", type=int, default=8)
    ap.add_argument("--particles", type=int, default=4)
    ap.add_argument("--resolution", type=int, default=6)
    ap.add_argument("--velocity", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--weak", action="store_true", help="--replicates per device (weak scaling)")
    ap.add_argument("--write", action="store_true", help="write the section of docs/benchmarks.md")
    args = ap.parse_args()
    counts = [int(x) for x in args.devices.split(",")]
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={max(counts)}").strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import machine, write_section

    from jaxbreak import runner
    from jaxbreak.scenes.impact25 import ImpactOptions, run_impact

    rows, reference = [], None
    for d in counts:
        total = args.replicates * d if args.weak else args.replicates
        opts = ImpactOptions(replicates=total, n_particles=args.particles, resolution=args.resolution,
                             velocity=args.velocity, devices=d)
        runner.clear_compiled()
        first = run_impact(opts, chunk_steps=10**6)
        runs = [run_impact(opts, chunk_steps=10**6)["run_s"] for _ in range(args.repeats)]
        psd = {c: v[:args.replicates] for c, v in first["psd_per_replicate"].items()}
        if reference is None:
            reference = psd
        same = psd == reference
        rows.append({"devices": first["devices"], "compile_s": first["compile_s"], "run_s": statistics.median(runs),
                     "steps": first["steps"], "capacity": first["capacity"], "same": same,
                     "events": sum(first["n_breakage_events_per_replicate"])})
        print(rows[-1], flush=True)
    base = rows[0]["run_s"]
    kind = "weak" if args.weak else "strong"
    lines = [f"`python benchmarks/bench_devices.py --devices {args.devices} --replicates {args.replicates} "
             f"--particles {args.particles} --resolution {args.resolution}{' --weak' if args.weak else ''}` — impact25 at "
             f"{args.velocity:g} m/s, {args.replicates} replicates{' per device' if args.weak else ''} of "
             f"{args.particles} particles "
             f"({rows[0]['steps']} steps, final capacity {rows[0]['capacity']} slots, "
             f"{rows[0]['events']} breakage events in all), one vmapped batch sharded over D forced host devices "
             f"(`XLA_FLAGS=--xla_force_host_platform_device_count={max(counts)}`, one process); run time = median "
             f"of {args.repeats} runs after a compiling one (compile excluded).  Machine: {machine()}; "
             f"load average at the end {os.getloadavg()[0]:.1f} (other work on the machine slows every row).",
             "", "| devices D | replicates per device | run s | speed-up | efficiency | compile s | PSD = D 1 bit for bit |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        per = args.replicates if args.weak else -(-args.replicates // r["devices"])
        # weak: efficiency = the one-device time over D's (1.00: the D-fold work in the same time)
        s = base / r["run_s"] * (r["devices"] if args.weak else 1)
        lines.append(f"| {r['devices']} | {per} | {r['run_s']:.3f} | {s:.2f} | {s / r['devices']:.0%} | "
                     f"{r['compile_s']:.1f} | {'yes' if r['same'] else 'NO'} |")
    lines += ["", "The forced host devices share the machine's cores with XLA's own intra-op threads (and, "
              "here, with other work on the machine), so this measures the sharding's overhead and the "
              "parallelism left over, not a cluster's scaling."]
    text = f"## Replicates across devices ({kind} scaling)\n\n" + "\n".join(lines)
    print(text)
    if args.write:
        write_section("devices-scaling" if kind == "strong" else "devices-weak-scaling", text)
    if not all(r["same"] for r in rows):
        raise SystemExit("results differ between device counts")


if __name__ == "__main__":
    main()
