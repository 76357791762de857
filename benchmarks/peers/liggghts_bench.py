"""LIGGGHTS throughput on the jaxbreak peer-benchmark scene (see README.md in this folder).

Writes a LIGGGHTS input script + data file for N spheres, runs ``liggghts`` (Debian package
``liggghts``, binary ``/usr/bin/liggghts``) on 1 MPI rank (or ``--ranks R`` via mpirun) and
parses the ``Loop time of T on P procs for S steps with N atoms`` line of the timed run.

    python benchmarks/peers/liggghts_bench.py --n 8000 --steps 2000 --warmup 200 [--ranks 1]

Prints one JSON object (``particle_steps_per_s = N * steps / loop time`` of the timed run).

This module also holds :func:`make_scene`, the one generator of the scene's initial state;
``yade_bench.py`` imports it so both codes start from bit-identical positions/velocities.
Needs only the standard library and numpy (Yade's Python, /usr/bin/python3, has numpy).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

# ---------------------------------------------------------------- the scene (all codes)
DIAMETER = 0.040          # m
RADIUS = DIAMETER / 2
DENSITY = 1455.0          # kg/m^3
SPACING = 1.1 * DIAMETER  # 44 mm lattice spacing
JITTER = 0.0015           # +-1.5 mm uniform per coordinate
FLOOR_GAP = 0.001         # first layer centre 1 mm higher than 0.5*spacing
GRAVITY = 9.81
KN = 1.0e7                # N/m
KT = 2.0 / 7.0 * KN
E_WALL = 0.43
E_PART = 0.75
MU = 0.62
DT = 5.0e-6
SEED = 20240607

MASS = DENSITY * 4.0 / 3.0 * math.pi * RADIUS**3


def damping_ratio(e: float) -> float:
    """zeta = -ln e / sqrt(ln^2 e + pi^2) (linear spring-dashpot, dashpot may pull)."""
    le = math.log(e)
    return -le / math.sqrt(le * le + math.pi**2)


def make_scene(n: int, seed: int = SEED) -> dict:
    """Initial state of the scene for ``n`` particles (n must be a perfect cube).

    Lattice index order: C order over (ix, iy, iz) (iz fastest).  Centre of (ix, iy, iz):
    ((ix+.5) s, (iy+.5) s, (iz+.5) s + 1 mm) + jitter; jitter ~ U(-1.5, 1.5) mm per
    coordinate, then velocity ~ U(-1, 1) m/s per component, vz -= 1 m/s, both drawn from
    ``numpy.random.default_rng(seed)`` in that order.  Walls x, y in {0, L}, floor z = 0,
    L = n_side * s.
    """
    n_side = round(n ** (1.0 / 3.0))
    if n_side**3 != n:
        raise ValueError(f"N must be a cube (n_side^3), got {n}")
    idx = np.indices((n_side,) * 3).reshape(3, -1).T.astype(np.float64)  # (N, 3), iz fastest
    rng = np.random.default_rng(seed)
    pos = (idx + 0.5) * SPACING + rng.uniform(-JITTER, JITTER, size=(n, 3))
    pos[:, 2] += FLOOR_GAP
    vel = rng.uniform(-1.0, 1.0, size=(n, 3))
    vel[:, 2] -= 1.0
    side = n_side * SPACING
    return {"n": n, "n_side": n_side, "L": side, "pos": pos, "vel": vel,
            "z_top": float(pos[:, 2].max() + RADIUS)}


# ---------------------------------------------------------------- LIGGGHTS input
def liggghts_coefficients() -> dict:
    """Per-type-pair (1 = particle, 2 = wall) coefficients of ``model hooke/stiffness``.

    hooke/stiffness (absolute_damping off): F_n = kn d - m_eff gamman v_n,
    F_t = -kt xi - m_eff gammat v_t.  For restitution e with dashpot c = 2 zeta sqrt(k m_eff):
    gamma = 2 zeta sqrt(k / m_eff); m_eff = m/2 particle-particle, m (wall) particle-wall.
    """
    zp, zw = damping_ratio(E_PART), damping_ratio(E_WALL)
    m_pp, m_pw = MASS / 2.0, MASS
    return {
        "kn": KN, "kt": KT, "mu": MU,
        "gamman_pp": 2 * zp * math.sqrt(KN / m_pp), "gammat_pp": 2 * zp * math.sqrt(KT / m_pp),
        "gamman_pw": 2 * zw * math.sqrt(KN / m_pw), "gammat_pw": 2 * zw * math.sqrt(KT / m_pw),
    }


def write_inputs(workdir: str, n: int, steps: int, warmup: int, skin: float, seed: int = SEED) -> str:
    sc = make_scene(n, seed)
    side, ztop = float(sc["L"]), float(sc["z_top"]) + 0.05
    data = os.path.join(workdir, "scene.data")
    with open(data, "w") as fh:
        fh.write("LIGGGHTS data file: jaxbreak peer benchmark scene\n\n")
        fh.write(f"{n} atoms\n\n2 atom types\n\n")
        fh.write(f"0.0 {side!r} xlo xhi\n0.0 {side!r} ylo yhi\n0.0 {ztop!r} zlo zhi\n\nAtoms\n\n")
        for i, (x, y, z) in enumerate(sc["pos"].tolist(), start=1):
            fh.write(f"{i} 1 {DIAMETER!r} {DENSITY!r} {x!r} {y!r} {z!r}\n")
        fh.write("\nVelocities\n\n")
        for i, (vx, vy, vz) in enumerate(sc["vel"].tolist(), start=1):
            fh.write(f"{i} {vx!r} {vy!r} {vz!r} 0 0 0\n")
    c = liggghts_coefficients()

    def pair(pp, pw):  # 2x2 peratomtypepair matrix, row-major; wall-wall entry unused
        return f"{pp!r} {pw!r} {pw!r} {pp!r}"

    model = "model hooke/stiffness tangential history"
    script = f"""# jaxbreak peer benchmark scene, N = {n}, written by benchmarks/peers/liggghts_bench.py
atom_style      granular
atom_modify     map array
boundary        f f f
newton          off
communicate     single vel yes
units           si
read_data       scene.data
neighbor        {skin!r} bin
neigh_modify    delay 0

fix m1 all property/global kn peratomtypepair 2 {pair(c['kn'], c['kn'])}
fix m2 all property/global kt peratomtypepair 2 {pair(c['kt'], c['kt'])}
fix m3 all property/global gamman peratomtypepair 2 {pair(c['gamman_pp'], c['gamman_pw'])}
fix m4 all property/global gammat peratomtypepair 2 {pair(c['gammat_pp'], c['gammat_pw'])}
fix m5 all property/global coefficientFriction peratomtypepair 2 {pair(c['mu'], c['mu'])}

pair_style      gran {model}
pair_coeff      * *
timestep        {DT!r}

fix gravi all gravity {GRAVITY!r} vector 0.0 0.0 -1.0
fix floor all wall/gran {model} primitive type 2 zplane 0.0
fix wx0   all wall/gran {model} primitive type 2 xplane 0.0
fix wx1   all wall/gran {model} primitive type 2 xplane {side!r}
fix wy0   all wall/gran {model} primitive type 2 yplane 0.0
fix wy1   all wall/gran {model} primitive type 2 yplane {side!r}
fix integr all nve/sphere

compute rke all erotate/sphere
thermo_style    custom step atoms ke c_rke
thermo          {max(steps, 1)}
thermo_modify   lost warn norm no

run             {warmup}
run             {steps}
"""
    path = os.path.join(workdir, "in.bench")
    with open(path, "w") as fh:
        fh.write(script)
    return path


# ---------------------------------------------------------------- running
LOOP_RE = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")
NEIGH_RE = re.compile(r"Total # of neighbors = (\d+)")


def find_binary() -> str | None:
    for name in ("liggghts", "lmp_auto", "lmp"):
        p = shutil.which(name)
        if p:
            return p
    return None


def liggghts_version(binary: str) -> str:
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "liggghts"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        out = ""
    return f"LIGGGHTS-PUBLIC (Debian package liggghts {out})" if out else "LIGGGHTS (unknown version)"


def parse_log(text: str) -> dict:
    loops = [(float(t), int(p), int(s), int(a)) for t, p, s, a in LOOP_RE.findall(text)]
    if not loops:
        raise RuntimeError("no 'Loop time of' line in LIGGGHTS output:\n" + text[-3000:])
    t, procs, steps, atoms = loops[-1]
    neigh = NEIGH_RE.findall(text)
    thermo = []  # numeric thermo rows (step atoms ke rke) of the whole log
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 4:
            try:
                thermo.append([float(x) for x in parts])
            except ValueError:
                pass
    version = re.search(r"LIGGGHTS \(([^)]*)\)", text)
    return {"loop_time_s": t, "procs": procs, "steps": steps, "atoms_end": atoms,
            "neighbors_end": int(neigh[-1]) if neigh else None,
            "banner": version.group(1) if version else None,
            "kinetic_energy_end_J": thermo[-1][2] + thermo[-1][3] if thermo else None}


def run(n: int, steps: int = 2000, warmup: int = 200, ranks: int = 1, skin: float = 0.004,
        binary: str | None = None, keep: str | None = None) -> dict:
    binary = binary or find_binary()
    if binary is None:
        raise FileNotFoundError("no liggghts binary on PATH (apt-get install liggghts)")
    workdir = keep or tempfile.mkdtemp(prefix="liggghts_bench_")
    os.makedirs(workdir, exist_ok=True)
    try:
        write_inputs(workdir, n, steps, warmup, skin)
        cmd = [binary, "-in", "in.bench", "-log", "log.liggghts", "-echo", "none", "-screen", "none"]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        if ranks > 1:
            env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
            cmd = ["mpirun", "--oversubscribe", "-np", str(ranks)] + cmd
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True, timeout=3600)
        wall = time.perf_counter() - t0
        log_path = os.path.join(workdir, "log.liggghts")
        log = open(log_path).read() if os.path.exists(log_path) else ""
        if proc.returncode != 0:
            raise RuntimeError(f"liggghts failed (rc {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}\n{log[-2000:]}")
        info = parse_log(log)
        if info["steps"] != steps:
            raise RuntimeError(f"timed run has {info['steps']} steps, expected {steps}")
        return {
            "code": "liggghts", "shape": "sphere", "n": n, "steps": steps, "warmup_steps": warmup,
            "mpi_ranks": ranks, "threads_per_rank": 1, "neighbor_skin_m": skin,
            "loop_time_s": info["loop_time_s"],
            "particle_steps_per_s": n * steps / info["loop_time_s"],
            "atoms_end": info["atoms_end"], "neighbors_end": info["neighbors_end"],
            "kinetic_energy_end_J": info["kinetic_energy_end_J"],
            "process_wall_s": wall, "version": liggghts_version(binary), "banner": info["banner"],
            "binary": binary,
        }
    finally:
        if keep is None:
            shutil.rmtree(workdir, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=8000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--ranks", type=int, default=1)
    ap.add_argument("--skin", type=float, default=0.004, help="neighbor skin [m]")
    ap.add_argument("--keep", default=None, help="keep input/log in this folder")
    args = ap.parse_args(argv)
    res = run(args.n, args.steps, args.warmup, args.ranks, args.skin, keep=args.keep)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
