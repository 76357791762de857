"""The two-level cell list (neighbors._build_split): fragments on a fine grid, parents on the
coarse one.  It must give the same list as the one-grid build and the O(C^2) brute force."""
import dataclasses

import numpy as np
import pytest

import jax

from jaxbreak.broadphase import neighbors as nb
from jaxbreak.broadphase.contact_lists import split_radius_for

from test_neighbors import SKIN, assert_matches, brute_pairs, list_pairs, moved_deaths_births, polydisperse

SPLIT = 0.006   # polydisperse(): fragments of 5-6 mm beside 10 % parents of 50 mm


@pytest.mark.parametrize("half,dtype", [(True, "float32"), (True, "float64"), (False, "float32")])
def test_split_grid_equals_one_grid_and_brute_force(half, dtype):
    pos, rad, alive = polydisperse(11, c=480, dtype=dtype)
    one = nb.allocate(pos, rad, alive, skin=SKIN, half=half, method="cell")
    two = nb.allocate(pos, rad, alive, skin=SKIN, half=half, method="cell", split_radius=SPLIT)
    cfg = two.config
    assert cfg.split_radius == SPLIT and len(cfg.cell_capacities) == 3
    # why: a fragment's stencils (its fine one, the parents of its coarse one) hold far fewer
    # particles than the coarse stencil a one-grid list reads for it
    assert cfg.fine_cell_capacity + cfg.large_cell_capacity < 0.5 * one.config.cell_capacity
    assert cfg.fine_cell_size < 0.2 * cfg.cell_size
    assert not bool(nb.did_overflow(two))
    assert_matches(two, pos, rad, alive, SKIN)
    assert list_pairs(two) == list_pairs(one)

    # motion, deaths and births of fragments and of a parent, rebuilt under jit
    pos2, rad2, alive2, born = moved_deaths_births(pos, rad, alive, seed=12, jitter=0.004, kill_every=9, dtype=dtype)
    rad2[born[0]] = 0.05                      # a large one appears too
    lists = [jax.jit(nb.update)(n, pos2, rad2, alive2) for n in (one, two)]
    lists = [nb.reallocate(n, pos2, rad2, alive2) if bool(nb.did_overflow(n)) else n for n in lists]
    assert_matches(lists[1], pos2, rad2, alive2, SKIN)
    assert list_pairs(lists[1]) == list_pairs(lists[0])


def test_split_grid_rows_in_chunks_give_the_whole_list():
    """Small and large rows are evaluated by separate row loops, live rows first: in small
    chunks the list is the one of a single chunk, entry for entry."""
    pos, rad, alive = polydisperse(13, c=640, dead_frac=0.5)
    whole = nb.allocate(pos, rad, alive, skin=SKIN, half=True, method="cell", split_radius=SPLIT)
    assert whole.config.row_chunk == 640 and whole.config.fine_row_chunk == 640   # one chunk each
    chunked = dataclasses.replace(whole, config=dataclasses.replace(whole.config, row_chunk=7, fine_row_chunk=48))
    moved = pos + 0.001
    a, b = (jax.jit(nb.update)(n, moved, rad, alive) for n in (whole, chunked))
    np.testing.assert_array_equal(np.asarray(a.idx), np.asarray(b.idx))
    assert_matches(b, moved, rad, alive, SKIN)


def test_split_grid_stencil_overflow_is_flagged_and_reallocated():
    """A fine or large stencil capacity too small sets CELL_OVERFLOW (the list may miss
    pairs, never holds a false one); reallocate() measures all three again."""
    pos, rad, alive = polydisperse(14, c=480, dtype="float32")
    exact = nb.allocate(pos, rad, alive, skin=SKIN, half=True, method="cell", split_radius=SPLIT)
    L, Lf, Ll = exact.config.cell_capacities
    for forced in ((L, 2, Ll), (L, Lf, 1), (3, Lf, Ll)):
        cut = nb.allocate(pos, rad, alive, skin=SKIN, half=True, method="cell", split_radius=SPLIT,
                          cell_capacity=forced, max_neighbors=exact.max_neighbors)
        assert cut.config.cell_capacities == forced
        assert int(cut.error) & nb.CELL_OVERFLOW, forced
        sure, amb = brute_pairs(pos, rad, alive, SKIN, True)
        assert {(min(i, j), max(i, j)) for i, j in list_pairs(cut)} <= sure | amb
        fixed = nb.reallocate(cut, pos, rad, alive)
        assert int(fixed.error) == 0 and fixed.config.split_radius == SPLIT
        assert list_pairs(fixed) == list_pairs(exact)
    # a crowd of fragments after a list was sized on the loose state: flagged at the update
    crowded = pos.copy()
    small = np.flatnonzero(alive & (rad <= SPLIT))[:80]
    crowded[small] = 0.2 + np.random.default_rng(0).uniform(-0.008, 0.008, (80, 3))
    over = nb.update(exact, crowded, rad, alive)
    assert bool(nb.did_overflow(over))
    grown = nb.reallocate(over, crowded, rad, alive)
    assert not bool(nb.did_overflow(grown))
    assert grown.config.fine_cell_capacity > Lf
    assert_matches(grown, crowded, rad, alive, SKIN)


def test_split_grid_bad_options_raise():
    pos, rad, alive = polydisperse(15, c=300)
    with pytest.raises(ValueError, match="split_radius"):
        nb.allocate(pos, rad, alive, skin=SKIN, method="cell", split_radius=-1.0)
    with pytest.raises(ValueError, match="cell_capacity"):
        nb.allocate(pos, rad, alive, skin=SKIN, method="cell", cell_capacity=(10, 10, 10))
    # the dense method has no grid: the option is accepted and unused
    dense = nb.allocate(pos, rad, alive, skin=SKIN, method="dense", split_radius=SPLIT)
    assert dense.config.split_radius is None


def test_split_radius_for_picks_the_largest_shape_at_most_half_the_largest():
    assert split_radius_for([0.02, 0.0097, 0.005, 0.0033]) == 0.0097
    assert split_radius_for([0.02, 0.01]) == 0.01
    assert split_radius_for([0.02, 0.015, 0.011]) is None     # nearly monodisperse: one grid
    assert split_radius_for([0.01]) is None
