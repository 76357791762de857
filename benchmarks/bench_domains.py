"""A big scene across devices: strong and weak scaling of the spatial domain decomposition
(jaxbreak.domains) on forced host devices, against the one-device runner.

    python benchmarks/bench_domains.py                      # D = 1, 2, 4; ~10 min on 2 cores
    python benchmarks/bench_domains.py --devices 1,2 --strong 1000 --weak 500 --steps 200

The scene: the throughput benchmark's bed (jaxbreak.scenes.bench: 40 mm spheres on a lattice
of spacing 1.1 d, random velocities, walls and floor, Hooke, dt = 5e-6 s), settling, float32.
Strong scaling: one bed of ``--strong`` particles on D = 1, 2, 4 devices; weak scaling:
``--weak`` particles per device.  Each D runs in its own process
(``XLA_FLAGS=--xla_force_host_platform_device_count=D`` acts only before jax starts); the
sub-domains are slabs (along the axis of the largest extent).  Run time: the compiled chunks of a second call (compile
excluded; the host's re-distribution between chunks is ``host s``); the one-device runner
(``jaxbreak.simulate``) on the same bed is the baseline.  Forced host devices share the
machine's cores, so on 2 cores this measures the decomposition's overhead (ghosts, the
all_to_all per step, the host round trip per chunk), not a cluster's scaling.

Writes the section "domains-scaling" of docs/benchmarks.md and prints the figures.
"""
import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def child(devices: int, n: int, steps: int, chunk: int) -> dict:
    import time

    import numpy as np

    from jaxbreak.domains import simulate_domains
    from jaxbreak.runner import simulate
    from jaxbreak.scenes.bench import BenchOptions, bench_scene

    scene, state = bench_scene(BenchOptions(n=n, shape="sphere"))
    out = {"devices": devices, "n": int(state.capacity), "steps": steps}
    simulate_domains(scene, state, steps, chunk_steps=chunk, devices=devices)   # compiles
    t0 = time.perf_counter()
    run = simulate_domains(scene, state, steps, chunk_steps=chunk, devices=devices)
    out.update(wall_s=time.perf_counter() - t0, run_s=run.timings["run_s"], host_s=run.timings["host_s"],
               compiles=run.timings["compiles"], ghosts_per_owned=float(run.ghosts.sum() / run.owned.sum()),
               capacity=run.capacity, migrations=run.migrations)
    if devices == 1:
        simulate(scene, state, steps, chunk_steps=chunk, progress=False)
        t0 = time.perf_counter()
        one = simulate(scene, state, steps, chunk_steps=chunk, progress=False)
        out.update(runner_wall_s=time.perf_counter() - t0, runner_run_s=one.timings["run_s"],
                   same_as_runner=float(np.abs(np.asarray(one.state.position) -
                                               np.asarray(run.state.position)).max()))
    return out


def spawn(devices: int, n: int, steps: int, chunk: int) -> dict:
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    # the platform the caller chose (cpu by default; cuda in benchmarks/gpu_benchmarks.sh)
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"),
               XLA_FLAGS=" ".join(flags + [f"--xla_force_host_platform_device_count={devices}"]))
    res = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", str(devices), str(n), str(steps),
                          str(chunk)], env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(res.stderr[-3000:])
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--devices", default="1,2,4")
    ap.add_argument("--strong", type=int, default=4096, help="particles of the strong-scaling bed")
    ap.add_argument("--weak", type=int, default=1000, help="particles per device (weak scaling)")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--chunk", type=int, default=200)
    ap.add_argument("--child", nargs=4, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(*args.child)))
        return 0
    from _common import machine, write_section

    devices = [int(d) for d in args.devices.split(",")]
    rows = {"strong": [], "weak": []}
    for d in devices:
        rows["strong"].append(spawn(d, args.strong, args.steps, args.chunk))
        print(json.dumps(rows["strong"][-1]), flush=True)
        rows["weak"].append(spawn(d, args.weak * d, args.steps, args.chunk))
        print(json.dumps(rows["weak"][-1]), flush=True)

    def table(kind):
        base = rows[kind][0]
        lines = ["| devices D | particles | run s | host s | per step ms | vs D 1 | ghosts / owned | local slots | "
                 "migrations |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in rows[kind]:
            # weak: run time per particle-per-device over D 1's (the lattice rounds D x --weak to a cube)
            ratio = (base["run_s"] / r["run_s"]) if kind == "strong" else \
                (r["run_s"] / (r["n"] / r["devices"])) / (base["run_s"] / base["n"])
            lines.append(f"| {r['devices']} | {r['n']} | {r['run_s']:.2f} | {r['host_s']:.2f} | "
                         f"{1e3 * r['run_s'] / r['steps']:.2f} | {ratio:.2f}{' speed-up' if kind == 'strong' else ' x time'} | "
                         f"{r['ghosts_per_owned']:.2f} | {r['capacity']} | {r['migrations']} |")
        return "\n".join(lines)

    one = rows["strong"][0]
    body = f"""## A big scene across devices (domain decomposition)

`python benchmarks/bench_domains.py --devices {args.devices} --strong {args.strong} --weak {args.weak} --steps {args.steps} --chunk {args.chunk}` —
the throughput bed (40 mm spheres, float32, settling), decomposed into D slabs on D forced host
devices (one process per D; the axis of the largest extent at the start), {args.steps} steps in chunks of {args.chunk}; run s = the compiled chunks of a
second call (compile excluded), host s = the re-distribution between chunks (gather, cut, ghosts, list
sizing).  Machine: {machine()}.

Strong scaling ({args.strong} particles):

{table("strong")}

Weak scaling (about {args.weak} particles per device, the lattice rounded to a cube; "x time" = the run time
per particle-per-device over D 1's, 1.00 is perfect):

{table("weak")}

Baseline: the one-device runner (`jaxbreak.simulate`) on the {args.strong}-particle bed ran the same steps in
{one['runner_run_s']:.2f} s; the decomposition on one device in {one['run_s']:.2f} s (its final positions differ from
the runner's by {one['same_as_runner']:.1e} m).  Forced host devices share the machine's 2 cores, so these
figures show the decomposition's overhead (ghosts, one all_to_all per step and dtype, a host round trip
per chunk), not what D real devices would gain.  The prepared GPU run (`benchmarks/gpu_benchmarks.sh`) was
not run: no GPU was lent.
"""
    write_section("domains-scaling", body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
