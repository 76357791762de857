"""Timings of the neighbour-list rebuild (jaxbreak.broadphase.neighbors.update).

Default case: C = 8000 spheres of radius 40 mm on a 20^3 simple cubic lattice of spacing
44 mm (4 mm gaps), skin 4 mm, for the cell and the dense method.  Also a polydisperse
case (50 mm parents among 5-6 mm fragments) unless --no-poly.  Compile time is excluded
(one warm-up call); the median of --runs calls is printed.

    .venv/bin/python benchmarks/bench_neighbors.py [--runs 7] [--dtype float32] [--half]
    .venv/bin/python benchmarks/bench_neighbors.py --heap [--runs 9]

``--heap``: the build on a broken charge's heap (the shatter test's pattern library: 60
intact 40 mm parents and 6 226 fragments of its templates, 8 192 slots, half list, the
runner's skin), one grid against the two-level grid (``split_radius``, the runner's
choice), each with the row chunks of before (2^22 candidate entries a chunk) and now
(2^18 on CPU); the runs interleaved, medians; written to docs/benchmarks.md
("neighbour-build").
"""
import argparse
import os
import statistics
import sys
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


def shatter_heap(seed=0, n_parents=60, n_fragments=6226, capacity=8192):
    """(positions, bounding radii, alive, skin, split radius): a heap as the shatter test's
    charge leaves it (its library's shapes: intact parents and fragments of its templates,
    at the charge's volume fraction), in ``capacity`` slots."""
    from jaxbreak.broadphase.contact_lists import split_radius_for
    from jaxbreak.scenes.shatter import ShatterOptions, shatter_scene

    scene, _ = shatter_scene(ShatterOptions())
    rad = np.array([s.radius for s in scene.all_shapes])
    vol = np.array([s.volume for s in scene.all_shapes])
    rng = np.random.default_rng(seed)
    ids = np.concatenate([np.zeros(n_parents, int), rng.integers(1, len(rad), n_fragments)])
    side = (vol[ids].sum() / 0.35) ** (1 / 3)       # bounding spheres overlap as in a heap
    pos = np.zeros((capacity, 3))
    pos[:len(ids)] = rng.uniform(0, side, (len(ids), 3)) * [1, 1, 0.6]
    r = np.zeros(capacity)
    r[:len(ids)] = rad[ids]
    alive = np.zeros(capacity, bool)
    alive[:len(ids)] = True
    return pos, r, alive, 0.2 * rad.max(), split_radius_for(rad)


def heap_main(runs):
    """One grid vs two-level grid on the shatter heap, old vs new row chunks: a table."""
    import dataclasses

    from _common import machine, write_section
    from jaxbreak.broadphase import neighbors as nb

    pos, rad, alive, skin, split = shatter_heap()
    pos, rad = pos.astype("float32"), rad.astype("float32")
    one = nb.allocate(pos, rad, alive, skin=skin, half=True, method="cell")
    two = nb.allocate(pos, rad, alive, skin=skin, half=True, method="cell", split_radius=split)

    def old_chunks(n):
        cfg = n.config
        per_row = lambda L: max(1, min(cfg.capacity, (1 << 22) // max(L, 1)))
        return dataclasses.replace(n, config=dataclasses.replace(
            cfg, row_chunk=per_row(cfg.cell_capacity),
            fine_row_chunk=per_row(cfg.fine_cell_capacity + cfg.large_cell_capacity)))

    variants = {"one grid, 2^22 a chunk (before)": old_chunks(one), "one grid, 2^18 a chunk": one,
                "two-level grid, 2^22 a chunk": old_chunks(two), "two-level grid, 2^18 a chunk (now)": two}
    args = [jnp.asarray(v) for v in (pos, rad, alive)]
    upd = jax.jit(nb.update)
    ref = None
    for n in variants.values():   # compile each, and check they are the same list
        out = jax.block_until_ready(upd(n, *args))
        rows = np.sort(np.asarray(out.idx), axis=1)
        assert int(out.error) == 0
        ref = rows if ref is None else ref
        assert np.array_equal(rows, ref), "the variants disagree"
    times = {k: [] for k in variants}
    for _ in range(runs):             # interleaved: the machine's drift hits every variant
        for k, n in variants.items():
            t = time.perf_counter()
            jax.block_until_ready(upd(n, *args).idx)
            times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    base = med["one grid, 2^22 a chunk (before)"]
    n_alive, n_pairs = int(alive.sum()), int(np.sum(ref < len(pos)))
    cfg1, cfg2 = one.config, two.config
    lines = [f"`python benchmarks/bench_neighbors.py --heap --runs {runs}` — {machine()}.", "",
             f"A broken charge's heap from the shatter test's library: {n_alive} alive of {len(pos)} slots "
             f"(60 intact parents, bounding radius {rad.max() * 1e3:.0f} mm, and fragments of 3-10 mm), "
             f"half list, skin {skin * 1e3:.0f} mm, {n_pairs} pairs (the same list in every variant, checked). "
             f"One grid: cell {cfg1.cell_size * 1e3:.1f} mm, stencil capacity {cfg1.cell_capacity}. Two-level: "
             f"split radius {split * 1e3:.2f} mm, fine cell {cfg2.fine_cell_size * 1e3:.1f} mm, a fragment reads "
             f"{cfg2.fine_cell_capacity} fragments + {cfg2.large_cell_capacity} parents, a parent "
             f"{cfg2.cell_capacity}. Median of {runs} interleaved builds:", "",
             "| build | ms | vs before |", "| --- | --- | --- |"]
    lines += [f"| {k} | {v:.1f} | {base / v:.2f}x |" for k, v in med.items()]
    text = "\n".join(lines)
    print(text)
    write_section("neighbour-build", "## Neighbour-list build on a fragment heap (two-level grid)\n\n" + text + "\n")


def main():
    if "--heap" in sys.argv:
        runs = int(sys.argv[sys.argv.index("--runs") + 1]) if "--runs" in sys.argv else 9
        return heap_main(runs)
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
