"""Timings of the neighbour-list rebuild (jaxbreak.broadphase.neighbors.update).

Default case: C = 8000 spheres of radius 40 mm on a 20^3 simple cubic lattice of spacing
44 mm (4 mm gaps), skin 4 mm, for the cell and the dense method.  Also a polydisperse
case (50 mm parents among 5-6 mm fragments) unless --no-poly.  Compile time is excluded
(one warm-up call); the median of --runs calls is printed.

    .venv/bin/python benchmarks/bench_neighbors.py [--runs 7] [--dtype float32] [--half]
"""
import argparse
import os
import statistics
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def lattice(n=20, spacing=0.044, radius=0.040):
    g = np.arange(n) * spacing
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return pos, np.full(len(pos), radius), np.ones(len(pos), bool)


def polydisperse(c=8000, seed=0):
    """~80 parents of 50 mm radius, each surrounded by its (unbroken-volume) fragments."""
    rng = np.random.default_rng(seed)
    n_par = c // 100
    g = np.arange(5) * 0.11
    centres = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)[:n_par]
    pos = np.empty((c, 3))
    rad = np.empty(c)
    pos[:n_par] = centres
    rad[:n_par] = 0.05
    k = np.arange(n_par, c)
    host = k % n_par
    # fragments fill a ball of radius 5 cm around a (different) parent centre
    u = rng.normal(size=(len(k), 3))
    u *= (0.05 * rng.random(len(k)) ** (1 / 3) / np.linalg.norm(u, axis=1))[:, None]
    pos[n_par:] = centres[(host + 1) % n_par] + u
    rad[n_par:] = rng.uniform(0.005, 0.006, len(k))
    alive = rng.random(c) < 0.9
    alive[:n_par] = True
    return pos, rad, alive


def time_update(nb, nbrs, pos, rad, alive, runs):
    pos, rad, alive = (jnp.asarray(v) for v in (pos, rad, alive))
    jax.block_until_ready(nb.update(nbrs, pos, rad, alive))  # compile (cached) + warm-up
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        jax.block_until_ready(nb.update(nbrs, pos, rad, alive).idx)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--skin", type=float, default=0.004)
    ap.add_argument("--half", action="store_true")
    ap.add_argument("--no-poly", action="store_true")
    args = ap.parse_args()
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from jaxbreak.broadphase import neighbors as nb

    print(f"jax {jax.__version__}, device {jax.devices()[0]}, dtype {args.dtype}, "
          f"skin {args.skin} m, half={args.half}, median of {args.runs}")
    cases = [("lattice C=8000 r=40mm a=44mm", lattice())]
    if not args.no_poly:
        cases.append(("polydisperse C=8000 (r 50mm / 5-6mm)", polydisperse()))
    for name, (pos, rad, alive) in cases:
        pos = pos.astype(args.dtype)
        rad = rad.astype(args.dtype)
        for method in ("cell", "dense"):
            t = time.perf_counter()
            nbrs = nb.allocate(pos, rad, alive, skin=args.skin, method=method, half=args.half)
            t_alloc = time.perf_counter() - t
            t_upd = time_update(nb, nbrs, pos, rad, alive, args.runs)
            cfg = nbrs.config
            extra = ""
            if method == "cell":
                extra = (f" grid={cfg.grid_shape} cell={cfg.cell_size * 1e3:.1f}mm "
                         f"R={cfg.reach} candidates/particle (stencil capacity) L={cfg.cell_capacity}")
            pairs = int(np.sum(np.asarray(nb.pair_mask(nbrs))))
            print(f"{name:38s} {method:5s} update {t_upd * 1e3:9.2f} ms   "
                  f"(allocate incl. compile {t_alloc:5.1f} s)  K={cfg.max_neighbors} "
                  f"entries={pairs} overflow={bool(nb.did_overflow(nbrs))}{extra}")
        pos_j, rad_j, alive_j = (jnp.asarray(v) for v in (pos, rad, alive))
        nbrs = nb.allocate(pos, rad, alive, skin=args.skin, half=args.half)
        jax.block_until_ready(nb.maybe_update(nbrs, pos_j, rad_j, alive_j))
        ts = []
        for _ in range(args.runs):
            t = time.perf_counter()
            jax.block_until_ready(nb.maybe_update(nbrs, pos_j, rad_j, alive_j).idx)
            ts.append(time.perf_counter() - t)
        print(f"{name:38s} maybe_update without rebuild {statistics.median(ts) * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
