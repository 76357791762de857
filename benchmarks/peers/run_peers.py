"""Run the peer codes (LIGGGHTS, Yade) on the jaxbreak peer-benchmark scene and record throughput.

    python benchmarks/peers/run_peers.py             # full set (~5-10 min on 2 cores)
    python benchmarks/peers/run_peers.py --quick     # tiny smoke run, not written unless --out
    python benchmarks/peers/run_peers.py --only yade --repeats 1

Each case runs ``--repeats`` times (default 2) and keeps the best (highest
particle-steps/s), because other jobs may share the CPU.  Codes that are not installed are
recorded as skipped.  Prints the JSON and writes it atomically (temp file + os.replace) to
``benchmarks/peers/results.json`` (or ``--out``).  Not part of any test or CI.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import liggghts_bench  # noqa: E402

RESULTS = os.path.join(HERE, "results.json")

# (code, shape, N, steps, warmup, parallel) ; parallel = MPI ranks (LIGGGHTS) / OpenMP threads (Yade)
FULL = [
    ("liggghts", "sphere", 1000, 2000, 200, 1),
    ("liggghts", "sphere", 8000, 2000, 200, 1),
    ("liggghts", "sphere", 1000, 2000, 200, 2),
    ("liggghts", "sphere", 8000, 2000, 200, 2),
    ("yade", "sphere", 1000, 2000, 200, 1),
    ("yade", "sphere", 8000, 2000, 200, 1),
    ("yade", "sphere", 1000, 2000, 200, 2),
    ("yade", "sphere", 8000, 2000, 200, 2),
    ("yade", "poly24", 1000, 500, 50, 1),
    ("yade", "poly24", 1000, 500, 50, 2),
    ("yade", "uv578", 125, 100, 10, 1),
]
QUICK = [
    ("liggghts", "sphere", 1000, 200, 20, 1),
    ("yade", "sphere", 1000, 200, 20, 1),
    ("yade", "poly24", 125, 20, 5, 1),
    ("yade", "uv578", 8, 5, 1, 1),
]


def _cmd_out(cmd, timeout=20) -> str:
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        return (p.stdout + p.stderr).strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _dpkg_version(pkg: str) -> str | None:
    out = _cmd_out(["dpkg-query", "-W", "-f=${Version}", pkg])
    return out or None


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    fam_model, flags = None, []
    try:
        with open("/proc/cpuinfo") as fh:
            info = {}
            for ln in fh:
                if ":" in ln:
                    k, v = ln.split(":", 1)
                    info.setdefault(k.strip(), v.strip())
        cpu = info.get("model name", cpu)
        fam_model = f"family {info.get('cpu family')} model {info.get('model')} stepping {info.get('stepping')}"
        flags = [f for f in ("avx2", "avx512f", "fma", "amx_tile") if f in info.get("flags", "").split()]
    except OSError:
        pass
    os_name = ""
    try:
        with open("/etc/os-release") as fh:
            kv = dict(ln.rstrip("\n").split("=", 1) for ln in fh if "=" in ln)
        os_name = kv.get("PRETTY_NAME", "").strip('"')
    except OSError:
        pass
    mem = None
    try:
        with open("/proc/meminfo") as fh:
            mem = round(int(fh.readline().split()[1]) / 1024**2, 1)
    except (OSError, ValueError, IndexError):
        pass
    return {"cpu_model": cpu, "cpu_id": fam_model, "cpu_flags_of_note": flags, "logical_cores": os.cpu_count(),
            "affinity_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "memory_GiB": mem, "os": os_name, "kernel": platform.release(),
            "hypervisor": "KVM" if "KVM" in _cmd_out(["lscpu"]) else None}


def versions() -> dict:
    mpi = _cmd_out(["mpirun", "--version"]).splitlines()
    return {
        "liggghts": _dpkg_version("liggghts"), "yade": _dpkg_version("yade"),
        "openmpi": mpi[0] if mpi else None, "python": platform.python_version(),
        "yade_python": _cmd_out(["/usr/bin/python3", "--version"]) or None,
    }


def run_liggghts(n, steps, warmup, ranks) -> dict:
    return liggghts_bench.run(n, steps=steps, warmup=warmup, ranks=ranks)


def run_yade(shape, n, steps, warmup, threads, timeout=1800) -> dict:
    yade = shutil.which("yade")
    script = os.path.join(HERE, "yade_bench.py")
    cmd = [yade, "-n", f"-j{threads}", "-x", script, "--shape", shape, "--n", str(n),
           "--steps", str(steps), "--warmup", str(warmup)]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                       stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    for line in p.stdout.splitlines():
        if line.startswith("YADE_BENCH_JSON "):
            res = json.loads(line.split(" ", 1)[1])
            res["process_wall_s"] = wall
            res["threads_requested"] = threads
            return res
    raise RuntimeError(f"yade gave no result (rc {p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--only", choices=["liggghts", "yade"], default=None)
    ap.add_argument("--out", default=None, help=f"output JSON (default {RESULTS}; --quick writes nothing unless given)")
    args = ap.parse_args(argv)
    cases = QUICK if args.quick else FULL
    if args.only:
        cases = [c for c in cases if c[0] == args.only]
    have = {"liggghts": liggghts_bench.find_binary() is not None, "yade": shutil.which("yade") is not None}
    mpirun = shutil.which("mpirun") is not None
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    load_start = os.getloadavg()
    t_all = time.perf_counter()
    results = []
    for code, shape, n, steps, warmup, par in cases:
        entry = {"code": code, "shape": shape, "n": n, "steps": steps, "warmup_steps": warmup,
                 ("mpi_ranks" if code == "liggghts" else "threads"): par}
        if not have[code]:
            entry["skipped"] = f"{code} not installed"
            results.append(entry)
            continue
        if code == "liggghts" and par > 1 and not mpirun:
            entry["skipped"] = "mpirun not available"
            results.append(entry)
            continue
        runs, errors = [], []
        for _ in range(args.repeats):
            try:
                r = run_liggghts(n, steps, warmup, par) if code == "liggghts" else run_yade(shape, n, steps, warmup, par)
                runs.append(r)
            except Exception as exc:  # record and go on with the other cases
                errors.append(str(exc)[-1500:])
        if runs:
            best = max(runs, key=lambda r: r["particle_steps_per_s"])
            entry.update({"particle_steps_per_s": best["particle_steps_per_s"],
                          "all_runs_particle_steps_per_s": [r["particle_steps_per_s"] for r in runs],
                          "best_run": best})
        if errors:
            entry["errors"] = errors
        results.append(entry)
        print(f"{code:8s} {shape:6s} N={n:5d} x{par}: "
              + (f"{entry['particle_steps_per_s']:.4g} particle-steps/s (runs: "
                 + ", ".join(f"{v:.4g}" for v in entry["all_runs_particle_steps_per_s"]) + ")"
                 if "particle_steps_per_s" in entry else f"failed: {errors[-1][:200] if errors else ''}"),
              file=sys.stderr, flush=True)
    doc = {
        "what": "throughput of peer DEM codes on the jaxbreak peer-benchmark scene (benchmarks/peers/README.md)",
        "started_utc": started, "total_wall_s": round(time.perf_counter() - t_all, 1),
        "protocol": (f"each case run {args.repeats}x, best kept (CPU shared with other jobs); "
                     "particle_steps_per_s = N * steps / wall time of the timed run after the warm-up "
                     "(LIGGGHTS: its 'Loop time of'; Yade: perf_counter around O.run(steps, True))"),
        "machine": machine_info(), "load_average_start": load_start, "load_average_end": os.getloadavg(),
        "versions": versions(),
        "scene": {"diameter_m": liggghts_bench.DIAMETER, "density_kg_m3": liggghts_bench.DENSITY,
                  "lattice_spacing_m": liggghts_bench.SPACING, "jitter_m": liggghts_bench.JITTER,
                  "kn_N_m": liggghts_bench.KN, "kt_N_m": liggghts_bench.KT,
                  "restitution_wall": liggghts_bench.E_WALL, "restitution_particle": liggghts_bench.E_PART,
                  "friction": liggghts_bench.MU, "dt_s": liggghts_bench.DT, "gravity_m_s2": liggghts_bench.GRAVITY,
                  "seed": liggghts_bench.SEED},
        "results": results,
    }
    text = json.dumps(doc, indent=2)
    print(text)
    out = args.out or (None if args.quick else RESULTS)
    if out:
        tmp = out + ".tmp"
        with open(tmp, "w") as fh:
            fh.write(text + "\n")
        os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
