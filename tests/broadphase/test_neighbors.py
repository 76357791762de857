"""Tests of jaxbreak.neighbors against an O(C^2) numpy brute force."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp
from jax import lax

from jaxbreak.broadphase import neighbors as nb

SKIN = 0.002


# ----------------------------------------------------------------------------- helpers


def polydisperse(seed, c=480, dtype="float64", dead_frac=0.2, box=0.35):
    """Random overlapping polydisperse spheres: 10 % parents of 50 mm, the rest fragments
    of 5-6 mm (radius ratio ~10), dead slots scattered with garbage positions."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, box, (c, 3))
    rad = np.where(rng.random(c) < 0.1, 0.05, rng.uniform(0.005, 0.006, c))
    alive = rng.random(c) >= dead_frac
    # an alive parent near the origin (where the engine parks the dead internally)
    first = np.flatnonzero(alive)[0]
    pos[first], rad[first] = 0.01, 0.05
    # garbage in dead slots: NaN, huge values, and exact copies of alive positions
    dead = np.flatnonzero(~alive)
    pos[dead[0::3]] = np.nan
    pos[dead[1::3]] = 1e9
    pos[dead[2::3]] = pos[np.flatnonzero(alive)[: len(dead[2::3])]]
    rad[dead[0::2]] = np.nan
    return pos.astype(dtype), rad.astype(dtype), alive


def moved_deaths_births(pos, rad, alive, *, seed, jitter, kill_every, dtype):
    """``(pos, rad, alive, born)`` after a random motion of up to ``jitter`` [m], the death of
    every ``kill_every``-th alive particle and the birth of 5.5 mm fragments in every other
    dead slot (``born``), at random places in the 0.35 m box."""
    rng = np.random.default_rng(seed)
    pos2 = (pos + rng.uniform(-jitter, jitter, pos.shape)).astype(dtype)
    alive2 = alive.copy()
    alive2[np.flatnonzero(alive)[::kill_every]] = False
    born = np.flatnonzero(~alive)[::2]
    alive2[born] = True
    pos2[born] = rng.uniform(0.0, 0.35, (len(born), 3))
    rad2 = rad.copy()
    rad2[born] = 0.0055
    return pos2, rad2, alive2, born


def brute_pairs(pos, rad, alive, skin, half, rtol=1e-5):
    """Pairs (i, j) with |x_i-x_j| < r_i+r_j+skin, in float64 from the given values.

    Returns (sure, ambiguous): pairs clearly inside, and pairs within rtol of the
    threshold (whose inclusion depends on rounding in the tested dtype)."""
    p = np.asarray(pos, np.float64)
    r = np.asarray(rad, np.float64)
    a = np.asarray(alive)
    ids = np.flatnonzero(a)
    d = np.linalg.norm(p[ids, None, :] - p[None, ids, :], axis=-1)
    thr = r[ids, None] + r[None, ids] + np.float64(skin)
    off = ~np.eye(len(ids), dtype=bool)
    sure = (d < thr * (1 - rtol)) & off
    amb = (np.abs(d - thr) <= thr * rtol) & off
    if half:
        up = np.triu(np.ones_like(off), 1)
        sure &= up
        amb &= up
    to_set = lambda m: {(int(ids[i]), int(ids[j])) for i, j in zip(*np.nonzero(m))}
    return to_set(sure), to_set(amb)


def list_pairs(nbrs):
    idx = np.asarray(nbrs.idx)
    c = idx.shape[0]
    rows, cols = np.nonzero(idx < c)
    out = [(int(i), int(idx[i, k])) for i, k in zip(rows, cols)]
    s = set(out)
    assert len(s) == len(out), "duplicate entries in a row"
    return s


def assert_matches(nbrs, pos, rad, alive, skin):
    got = list_pairs(nbrs)
    if nbrs.half:   # each pair once, in its owner's row (both orders never)
        assert all(nb.owner_row(i, j) == i for i, j in got), "a pair outside its owner's row"
        got = {(min(i, j), max(i, j)) for i, j in got}
    sure, amb = brute_pairs(pos, rad, alive, skin, nbrs.half)
    assert len(amb) <= 2
    missing = sure - got
    extra = got - sure - amb
    assert not missing, f"missed pairs: {sorted(missing)[:5]}"
    assert not extra, f"false pairs: {sorted(extra)[:5]}"
    if nbrs.half:
        assert all(i < j for i, j in got)
    else:
        assert all((j, i) in got for i, j in got)
    idx = np.asarray(nbrs.idx)
    assert np.all(idx[~np.asarray(alive)] == idx.shape[0]), "dead row has entries"
    assert not np.isin(idx, np.flatnonzero(~np.asarray(alive))).any(), "dead partner"
    return got


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize(
    "method,half,dtype",
    [(m, h, d) for h in (False, True) for m, d in
     [("cell", "float32"), ("cell", "float64"), ("dense", "float32")]],
)
def test_matches_brute_force(method, half, dtype):
    """(dense in float64 is compared with the cell list bit for bit further below)"""
    pos, rad, alive = polydisperse(1, dtype=dtype)
    nbrs = nb.allocate(pos, rad, alive, skin=SKIN, half=half, method=method)
    assert nbrs.config.method == method
    assert nbrs.idx.shape == (len(pos), nbrs.max_neighbors)
    assert nbrs.idx.dtype == jnp.int32
    assert nbrs.ref_positions.dtype == jnp.dtype(dtype)
    assert not bool(nb.did_overflow(nbrs))
    assert_matches(nbrs, pos, rad, alive, SKIN)

    # rebuild under an outer jit after motion, deaths and births: same shapes, exact
    pos2, rad2, alive2, _ = moved_deaths_births(pos, rad, alive, seed=2, jitter=0.01, kill_every=7, dtype=dtype)
    n2 = nb.update(nbrs, jnp.asarray(pos2), jnp.asarray(rad2), jnp.asarray(alive2))  # jitted
    assert n2.idx.shape == nbrs.idx.shape
    if bool(nb.did_overflow(n2)):  # sizes were measured on the first configuration
        n2 = nb.reallocate(n2, pos2, rad2, alive2)
        assert not bool(nb.did_overflow(n2))
    assert_matches(n2, pos2, rad2, alive2, SKIN)


def test_cell_equals_dense_and_wide_stencil(dtype):
    """Cell (default, with a box, with a finer cell and reach 2) and dense lists agree."""
    pos, rad, alive = polydisperse(3, dtype=dtype, c=600)
    ref = list_pairs(nb.allocate(pos, rad, alive, skin=SKIN, method="dense", row_chunk=256))
    variants = [
        # with a box, processed in chunks of 128 rows (600 is not a multiple)
        dict(box_lower=(0.0, 0.0, 0.0), box_upper=(0.35, 0.35, 0.35), row_chunk=128),
        dict(cell_size=0.06),  # 2*r_max + skin = 0.102 -> reach 2
    ]
    for kw in variants:
        n = nb.allocate(pos, rad, alive, skin=SKIN, method="cell", **kw)
        if "cell_size" in kw:
            assert n.config.reach == 2
        assert not bool(nb.did_overflow(n))
        assert list_pairs(n) == ref


def test_stencil_capacity_is_the_fullest_neighbourhood_of_a_heap():
    """A heap of 6 mm fragments beside two 50 mm parents (the grid's cell is set by the
    parents): the cell list equals the brute force, and its per-particle read length is the
    most particles around one particle, bounded by independent counts (a particle's
    3 x 3 x 3 cells hold every particle within a cell in each axis and none beyond two),
    not 9 x the fullest row of cells."""
    rng = np.random.default_rng(5)
    heap = rng.uniform(0.0, 1.0, (700, 3)) * np.array([0.8, 0.08, 0.04])   # a long, flat heap
    pos = np.concatenate([heap, [[0.5, 0.5, 0.5], [0.6, 0.5, 0.5]]])
    rad = np.concatenate([rng.uniform(0.005, 0.006, 700), [0.05, 0.05]])
    alive = np.ones(len(pos), bool)
    n = nb.allocate(pos, rad, alive, skin=SKIN, method="cell", half=True)
    assert not bool(nb.did_overflow(n))
    assert_matches(n, pos, rad, alive, SKIN)
    a, mult = n.config.cell_size, n.config.capacity_multiplier
    cheb = np.max(np.abs(pos[:, None] - pos[None]), axis=-1)
    within_one, within_two = (cheb < a).sum(1).max(), (cheb < 2 * a).sum(1).max()
    L = n.config.cell_capacity
    assert np.ceil(mult * within_one) <= L <= np.ceil(mult * within_two)
    assert L < 0.6 * len(pos)   # no particle reads the whole heap


@pytest.mark.parametrize("method", ["cell", "dense"])
def test_rows_evaluated_live_first_give_the_whole_list(method):
    """Builds in row chunks evaluate only the chunks holding live rows (a breaking charge's
    slot window is mostly dead): the list equals the one built in a single chunk over every
    row, entry for entry, with live rows scattered among many dead ones, after an update too."""
    pos, rad, alive = polydisperse(5, c=640, dead_frac=0.6)
    whole = nb.allocate(pos, rad, alive, skin=SKIN, method=method, row_chunk=640)
    chunked = nb.allocate(pos, rad, alive, skin=SKIN, method=method, row_chunk=48,
                          max_neighbors=whole.config.max_neighbors,
                          **({"cell_capacity": whole.config.cell_capacity} if method == "cell" else {}))
    assert chunked.config.row_chunk == 48 and whole.config.row_chunk == 640
    np.testing.assert_array_equal(np.asarray(chunked.idx), np.asarray(whole.idx))
    assert_matches(chunked, pos, rad, alive, SKIN)
    born = np.flatnonzero(~alive)[:30]                 # some dead slots come alive (fragments)
    alive2, pos2, rad2 = alive.copy(), pos.copy(), rad.copy()
    alive2[born], rad2[born] = True, 0.005
    pos2[born] = pos[np.flatnonzero(alive)[:30]] + 0.004
    moved = [jax.jit(nb.update)(n, pos2, rad2, alive2) for n in (whole, chunked)]
    np.testing.assert_array_equal(np.asarray(moved[1].idx), np.asarray(moved[0].idx))
    assert_matches(moved[1], pos2, rad2, alive2, SKIN)


def lattice(n=7, spacing=0.03, r=0.01):
    g = np.arange(n) * spacing
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return pos, np.full(len(pos), r), np.ones(len(pos), bool)


@pytest.mark.parametrize("method", ["cell", "dense"])
def test_overflow_sticky_and_reallocate(method):
    pos, rad, alive = lattice()  # isolated spheres: K measured as 0 -> 1
    kw = dict(dense_threshold=100) if method == "cell" else dict(method="dense")
    nbrs = nb.allocate(pos, rad, alive, skin=SKIN, **kw)
    assert nbrs.config.method == method  # automatic choice above the threshold
    assert not bool(nb.did_overflow(nbrs))
    crowded = pos.copy()
    rng = np.random.default_rng(0)
    crowded[:60] = 0.1 + rng.uniform(-0.015, 0.015, (60, 3))  # a dense cluster
    n1 = nb.update(nbrs, crowded, rad, alive)
    assert bool(nb.did_overflow(n1))
    assert int(n1.error) & nb.NEIGHBOR_OVERFLOW
    if method == "cell":
        assert int(n1.error) & nb.CELL_OVERFLOW
    # a truncated list still holds no false pair
    sure, amb = brute_pairs(crowded, rad, alive, SKIN, False)
    assert list_pairs(n1) <= sure | amb
    # sticky: crowding gone, flag stays set (maybe_update in a scan: see below)
    n2 = nb.update(n1, pos, rad, alive)
    n3 = nb.update(n2, pos + 0.01, rad, alive)
    assert int(n3.build_count) == int(nbrs.build_count) + 3 == 4
    assert bool(nb.did_overflow(n2)) and bool(nb.did_overflow(n3))
    # reallocate recovers an exact list; a twin built large from the start agrees
    big = nb.reallocate(n3, crowded, rad, alive)
    assert not bool(nb.did_overflow(big))
    assert big.max_neighbors > nbrs.max_neighbors
    assert big.config.method == method
    got = assert_matches(big, crowded, rad, alive, SKIN)
    twin = nb.allocate(crowded, rad, alive, skin=SKIN, method=method, capacity_multiplier=3.0)
    assert list_pairs(twin) == got
    # and both agree after later updates, back at the lattice
    assert list_pairs(nb.update(big, pos, rad, alive)) == list_pairs(nb.update(twin, pos, rad, alive))
    # at_least: a list measured on the sparse lattice keeps the crowded list's sizes as
    # floors (what a re-allocation does), and lists the same pairs
    floored = nb.allocate(pos, rad, alive, skin=SKIN, **kw, at_least=big.config)
    assert floored.max_neighbors == big.max_neighbors > nbrs.max_neighbors
    assert floored.config.cell_capacity == max(big.config.cell_capacity, nbrs.config.cell_capacity)
    assert list_pairs(floored) == list_pairs(nbrs)
    with pytest.raises(ValueError, match="at_least"):
        nb.allocate(pos, rad, alive, skin=SKIN, at_least=big)


def test_forced_small_capacities_flag_overflow():
    pos, rad, alive = polydisperse(4, dtype="float32")
    small = nb.allocate(pos, rad, alive, skin=SKIN, method="cell", capacity_multiplier=0.5)
    assert int(small.error) & nb.NEIGHBOR_OVERFLOW and int(small.error) & nb.CELL_OVERFLOW
    only_l = nb.allocate(pos, rad, alive, skin=SKIN, method="cell", cell_capacity=3)
    assert int(only_l.error) & nb.CELL_OVERFLOW
    fixed = nb.reallocate(only_l, pos, rad, alive)
    assert int(fixed.error) == 0
    assert_matches(fixed, pos, rad, alive, SKIN)


def test_overflow_in_scan_carry():
    """The list lives in a lax.scan carry; a transient crowding leaves the flag set."""
    pos, rad, alive = lattice()
    nbrs = nb.allocate(pos, rad, alive, skin=SKIN)
    target = pos.copy()
    target[:30] = 0.1
    frac = jnp.concatenate([jnp.linspace(0.0, 1.0, 20), jnp.linspace(1.0, 0.0, 20)])

    def step(n, f):
        p = jnp.asarray(pos) + f * (jnp.asarray(target) - jnp.asarray(pos))
        n = nb.maybe_update(n, p, jnp.asarray(rad), jnp.asarray(alive))
        return n, nb.did_overflow(n)

    final, flags = jax.jit(lambda n: lax.scan(step, n, frac))(nbrs)
    flags = np.asarray(flags)
    assert not flags[0] and flags[-1] and flags[20:].all()
    assert int(final.build_count) > 20


def test_needs_rebuild():
    dtype = "float32"
    pos, rad, alive = polydisperse(5, dtype=dtype)
    n = nb.allocate(pos, rad, alive, skin=SKIN, method="dense")
    pos, rad, alive = (jnp.asarray(v) for v in (pos, rad, alive))
    i = int(np.flatnonzero(np.asarray(alive))[7])
    d = int(np.flatnonzero(~np.asarray(alive))[4])
    unit = jnp.asarray(np.array([0.6, 0.0, 0.8]), dtype)
    moved = lambda f, k=i: pos.at[k].add(f * SKIN * unit)
    assert not bool(nb.needs_rebuild(n, pos, alive, rad))
    assert not bool(nb.needs_rebuild(n, moved(0.49), alive, rad))
    assert bool(nb.needs_rebuild(n, moved(0.51), alive, rad))
    assert bool(nb.needs_rebuild(n, moved(0.51)))  # alive and radii are optional
    # dead slots may move arbitrarily (or be NaN)
    assert not bool(nb.needs_rebuild(n, pos.at[d].set(jnp.nan), alive, rad))
    assert not bool(nb.needs_rebuild(n, moved(100.0, d), alive, rad))
    # a dead slot becomes alive (a fragment), or an alive one dies
    assert bool(nb.needs_rebuild(n, pos, alive.at[d].set(True), rad))
    assert bool(nb.needs_rebuild(n, pos, alive.at[i].set(False), rad))
    # NaN alive position; radius growth counts as displacement
    assert bool(nb.needs_rebuild(n, pos.at[i, 0].set(jnp.nan), alive, rad))
    assert not bool(nb.needs_rebuild(n, pos, alive, rad.at[i].add(-0.001)))
    assert bool(nb.needs_rebuild(n, moved(0.3), alive, rad.at[i].add(0.21 * SKIN)))
    # maybe_update rebuilds exactly when needed
    assert int(nb.maybe_update(n, moved(0.49), rad, alive).build_count) == 1
    assert int(nb.maybe_update(n, moved(0.51), rad, alive).build_count) == 2


def test_stale_list_holds_all_contacts_within_half_skin():
    """The Verlet guarantee: displacements <= skin/2 keep every contact in the list.
    (float32 state, float64 radii: the radii are cast to the positions' dtype.)"""
    dtype = "float32"
    pos, rad, alive = polydisperse(6, dtype=dtype)
    rad = rad.astype(np.float64)
    n = nb.allocate(pos, rad, alive, skin=SKIN, method="cell")
    assert n.ref_radii.dtype == jnp.float32
    rad = rad.astype(np.float32)
    rng = np.random.default_rng(6)
    step = rng.normal(size=pos.shape)
    step *= (0.499 * SKIN) / np.linalg.norm(step, axis=1, keepdims=True)
    new = (pos + step).astype(dtype)
    assert not bool(nb.needs_rebuild(n, jnp.asarray(new), jnp.asarray(alive)))
    contacts, _ = brute_pairs(new, rad, alive, 0.0, False, rtol=1e-4)
    assert contacts and contacts <= list_pairs(n)


def test_outside_grid_not_lost():
    dtype = "float32"
    pos, rad, alive = polydisperse(7, dtype=dtype, c=400)
    box = dict(box_lower=(0.0, 0.0, 0.0), box_upper=(0.35, 0.35, 0.35))
    n = nb.allocate(pos, rad, alive, skin=SKIN, method="cell", capacity_multiplier=2.0, **box)
    assert not bool(nb.outside_grid(n))
    # some particles leave the box in different directions, one pair far away together
    out = pos.copy()
    ids = np.flatnonzero(alive)
    out[ids[:6]] += np.array([[0.5, 0, 0], [-0.5, 0, 0], [0, 0.4, 0], [0, 0, -2.0], [3.0, 3.0, 3.0], [3.0, 3.0, 3.0]])
    out[ids[5]] = out[ids[4]] + 0.001
    n2 = nb.update(n, out, rad, alive)
    assert bool(nb.outside_grid(n2))
    assert not bool(nb.did_overflow(n2))  # clamping is exact: a warning, not an error
    got = assert_matches(n2, out, rad, alive, SKIN)
    assert (min(ids[4], ids[5]), max(ids[4], ids[5])) in {(min(p), max(p)) for p in got}
    # a crowd of outside particles piles into the boundary cells: flagged, then fixed
    crowd = out.copy()
    crowd[ids[:150]] = np.array([5.0, 0.1, 0.1]) + 0.02 * np.random.default_rng(0).random((150, 3))
    n3 = nb.update(n2, crowd, rad, alive)
    assert bool(nb.did_overflow(n3))
    n4 = nb.reallocate(n3, crowd, rad, alive)
    assert not bool(nb.did_overflow(n4))
    assert_matches(n4, crowd, rad, alive, SKIN)


def test_radius_too_large_for_grid_is_flagged():
    dtype = "float32"
    pos, rad, alive = polydisperse(8, dtype=dtype)
    small = np.where(rad > 0.01, 0.006, rad).astype(dtype)  # all parents broken
    n = nb.allocate(pos, small, alive, skin=SKIN, method="cell")
    n2 = nb.update(n, pos, rad, alive)  # big particles appear
    assert int(n2.error) & nb.RADIUS_OVERFLOW
    assert bool(nb.did_overflow(n2))
    # declaring the largest radius up front avoids it
    m = nb.allocate(pos, small, alive, skin=SKIN, method="cell", max_radius=0.05,
                    max_neighbors=120, capacity_multiplier=3.0)
    m2 = nb.update(m, pos, rad, alive)
    assert int(m2.error) == 0
    assert_matches(m2, pos, rad, alive, SKIN)
    assert_matches(nb.reallocate(n2, pos, rad, alive), pos, rad, alive, SKIN)


def test_invalid_alive_input_is_flagged():
    pos, rad, alive = lattice(n=4)
    n = nb.allocate(pos, rad, alive, skin=SKIN)
    bad = pos.copy()
    bad[3, 1] = np.nan
    n2 = nb.update(n, bad, rad, alive)
    assert int(n2.error) & nb.INVALID_INPUT
    neg = rad.copy()
    neg[0] = -1.0
    assert int(nb.update(n, pos, neg, alive).error) & nb.INVALID_INPUT
    assert "non-finite" in " ".join(nb.describe_error(n2))


def test_pair_helpers():
    pos, rad, alive = polydisperse(9, c=200)
    for half in (True,):
        n = nb.allocate(pos, rad, alive, skin=SKIN, half=half)
        m = np.asarray(nb.pair_mask(n))
        assert m.shape == n.idx.shape and m.dtype == bool
        i, j, mask = (np.asarray(v) for v in nb.pair_indices(n))
        assert np.array_equal(mask, m.reshape(-1))
        assert {(int(a), int(b)) for a, b in zip(i[mask], j[mask])} == list_pairs(n)
        assert np.all(j[~mask] == n.sentinel)
        # the sentinel works with a padded array or take(mode="fill")
        xp = jnp.concatenate([jnp.asarray(pos), jnp.zeros((1, 3))])
        assert xp[n.idx].shape == n.idx.shape + (3,)
    # flat compaction of the real entries
    want = list_pairs(n)
    f = jax.jit(nb.compact_pairs, static_argnums=1)
    i, j, m, over = (np.asarray(v) for v in f(n, len(want) + 5))
    assert not over and m.sum() == len(want)
    assert {(int(a), int(b)) for a, b in zip(i[m], j[m])} == want
    assert np.all(i[~m] == n.sentinel) and np.all(j[~m] == n.sentinel)
    i, j, m, over = (np.asarray(v) for v in f(n, len(want) - 1))
    assert over and m.all()
    assert {(int(a), int(b)) for a, b in zip(i, j)} < want
    with pytest.raises(ValueError, match="max_pairs"):
        nb.compact_pairs(n, 0)


def test_bad_input_raises():
    pos, rad, alive = lattice(n=3)
    ok = dict(skin=SKIN)
    cases = [
        ((pos[:, :2], rad, alive), ok, "positions"),
        ((pos.astype(int), rad, alive), ok, "positions"),
        ((pos, rad[:-1], alive), ok, "radii"),
        ((pos, rad, alive.astype(int)), ok, "alive"),
        ((pos, -rad, alive), ok, "radii"),
        ((np.full_like(pos, np.nan), rad, alive), ok, "positions"),
        ((pos, rad, alive), dict(skin=-1.0), "skin"),
        ((pos, rad, alive), dict(skin=SKIN, capacity_multiplier=0.0), "capacity_multiplier"),
        ((pos, rad, alive), dict(skin=SKIN, method="octree"), "method"),
        ((pos, rad, alive), dict(skin=SKIN, box_lower=(0, 0, 0)), "box_upper"),
        ((pos, rad, alive), dict(skin=SKIN, box_lower=(0, 0, 0), box_upper=(1, -1, 1)), "box_upper"),
        ((pos, rad, alive), dict(skin=SKIN, cell_size=0.0), "cell_size"),
        ((pos, rad, alive), dict(skin=SKIN, max_neighbors=0), "max_neighbors"),
        ((pos, rad, alive), dict(skin=SKIN, half="yes"), "half"),
    ]
    for args, kw, word in cases:
        with pytest.raises(ValueError, match=word):
            nb.allocate(*args, **kw)
    n = nb.allocate(pos, rad, alive, skin=SKIN)
    assert n.config.method == "dense"  # automatic choice for small C
    with pytest.raises(ValueError, match="positions"):
        nb.update(n, pos[:-1], rad[:-1], alive[:-1])
    with pytest.raises(ValueError, match="dtype"):
        nb.update(n, pos.astype(np.float32), rad, alive)
    with pytest.raises(ValueError, match="alive"):
        nb.needs_rebuild(n, pos, alive.astype(np.int32))



def test_the_grid_does_not_change_when_the_largest_particle_breaks():
    """With ``max_radius`` the grid is set by the largest shape whether or not one is alive:
    a float32 radius of it rounds off its float64 value, and a grid that moved by that
    rounding when the parent broke was a new compile (and dropped the kept capacities)."""
    R = 0.0115                                  # float32(R) != R
    assert float(np.float32(R)) != R
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 0.2, (300, 3)).astype(np.float32)
    rad = np.full(300, 0.003, np.float32)
    rad[0] = R
    alive = np.ones(300, bool)
    grid = lambda alv: nb.allocate(pos, rad, alv, skin=0.001, method="cell", max_radius=R,
                                   box_lower=(0, 0, 0), box_upper=(0.2, 0.2, 0.2)).config
    broken = alive.copy()
    broken[0] = False
    a, b = grid(alive), grid(broken)
    assert (a.cell_size, a.grid_shape, a.supported_span) == (b.cell_size, b.grid_shape, b.supported_span)
