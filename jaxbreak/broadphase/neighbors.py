"""Fixed-capacity contact-candidate (neighbour) lists with a Verlet skin.

A :class:`NeighborList` stores, for every particle slot ``i`` of a state of static
capacity ``C``, the indices of the particles ``j`` that satisfy

    |x_i - x_j| < r_i + r_j + skin,        i != j, both alive,

where ``r`` is a *bounding* radius (a sphere's radius, a polyhedron's circumscribed
radius about its centroid).  The list has the static shape ``(C, K)`` (``int32``) and is
padded with the sentinel ``C`` ("no neighbour").  Callers either pad their per-particle
arrays with one extra dummy row (so that ``x_padded[idx]`` is valid), or use
``jnp.take(x, idx, axis=0, mode="fill", fill_value=...)``; :func:`pair_mask` gives the
valid entries.  Dead slots never appear in a freshly built list, neither as rows with
entries nor as partners.

Two layouts (static option ``half``):

* full list: each pair appears twice, in row ``i`` and in row ``j``;
* half list: the pair ``(i, j)`` appears once, in the row of its *owner*
  (:func:`owner_row`): ``min(i, j)`` when ``i + j`` is even, else ``max(i, j)``.  Always
  the same row for the same pair, and each particle owns about half of its pairs whatever
  its slot — with "row min(i, j)" the lowest slot of a fragment cluster (fragments take
  consecutive slots) would hold all the cluster's pairs and set the width K for every row.

Two construction methods (static option ``method``):

* ``"cell"``: a uniform grid.  Particles are hashed to cells, sorted by cell id
  (x fastest), and for every particle the ``(2R+1)**2`` rows of ``2R+1`` consecutive
  cells around it are scanned.  Because the cells of one row are consecutive in the
  sorted order, each row is one contiguous segment of the sorted particles; a particle's
  (2R+1)**2 segments are laid end to end and read with one static length
  ``cell_capacity`` (the *stencil* capacity: the most particles around one particle, all
  its segments together), so a particle pays for the particles actually near it, not for
  (2R+1)**2 times the fullest segment of the grid (in a heap of fragments beside a few
  parents the two differ ~6x).  The cell size ``a`` and reach ``R`` satisfy
  ``R * a >= 2 * r_max + skin`` (default ``R = 1``, ``a = 2 r_max + skin``, slightly
  enlarged against rounding), so no pair can be missed; small particles share cells,
  which makes ``cell_capacity`` grow with the radius ratio.  Cost
  ``O(C * cell_capacity)`` plus a sort.
* ``"dense"``: all ``C**2`` pairs, processed in row chunks.  Used automatically for
  ``C <= dense_threshold``; it is also the reference of the tests.

The usage follows jax-md's ``partition`` module: sizes are measured on the host by
:func:`allocate`, the list is rebuilt under ``jit`` by :func:`update` /
:func:`maybe_update` with fixed shapes, and capacity problems are recorded in *sticky*
error bits (they stay set through later updates).  After a run, the host checks
:func:`did_overflow` and, if set, calls :func:`reallocate` and re-runs the steps
since the last good state.

Error bits (``nbrs.error``, an ``int32`` scalar):

* ``NEIGHBOR_OVERFLOW``: some row had more than ``K`` neighbours (entries were dropped);
* ``CELL_OVERFLOW``: the stencil of a particle held more than ``cell_capacity``
  particles (candidates were dropped);
* ``RADIUS_OVERFLOW``: an alive particle's radius is too large for the grid
  (``2 r_max + skin > R * a``), so pairs may have been missed;
* ``INVALID_INPUT``: an alive particle had a non-finite position or a non-finite or
  negative radius;
* ``OUTSIDE_GRID`` (warning only, *not* counted by :func:`did_overflow`): an alive
  particle lay outside the grid box.  Its cell index is clamped onto the boundary cells,
  which is exact (clamping never increases the cell distance of two particles) but may
  crowd the boundary cells; that in turn shows as ``CELL_OVERFLOW``.  :func:`reallocate`
  grows the grid to cover the particles.
* ``CONTACT_OVERFLOW``: set by the force code (``jaxbreak.pairs``), not by the list:
  more candidate pairs had overlapping bounding spheres than its active-pair capacity
  (the compacted list the narrow phase runs on).
* ``WALL_LIST_OVERFLOW``: set by ``jaxbreak.pairs`` at a build: more particle-plane
  entries within reach than the wall list holds.
* ``CANDIDATE_OVERFLOW``: set by :mod:`jaxbreak.broadphase.contact_lists` at a build: the
  list holds more real pairs than its compacted candidate list.
* ``MESH_LIST_OVERFLOW``: set there at a build: more particles within reach of a mesh
  patch than the mesh list holds.

Rebuild criterion (:func:`needs_rebuild`): an alive particle moved by more than
``skin / 2`` since the last build (radius growth counts as motion), or the alive mask
changed in any way (a fragment became alive: it must get neighbours; a particle died: it
must leave the other rows).  Between rebuilds every contact (``|x_i - x_j| < r_i + r_j``)
is in the list.

Notes for the force code:

* Entries are *candidates* (bounding spheres plus skin), not contacts: the narrow phase
  must test each pair itself.  Mask with :func:`pair_mask` (or the ``mask`` of
  :func:`pair_indices`); index particle arrays padded with one dummy row at ``C``.
* Call :func:`maybe_update` (with the current ``alive`` and ``radii``) every step; it
  costs one reduction when no rebuild is due.  A breakage event changes ``alive`` and so
  forces a rebuild at the next call.  Never use a list that was built for other
  ``alive``: dead partners are only excluded at build time.
* After a ``lax.scan``, check :func:`did_overflow` on the host; on overflow call
  :func:`reallocate` (new static shapes: the step function recompiles) and redo the
  steps from the last state that was good.
* If larger particles may appear later than at allocation (none alive yet), pass
  ``max_radius`` to :func:`allocate`; otherwise ``RADIUS_OVERFLOW`` is raised.
* In polydisperse packings ``K`` is set by the few large particles; most ``(C, K)``
  slots are padding.  :func:`compact_pairs` packs the real entries into a flat list of
  static length, for pair computations that are expensive.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax

from jaxbreak.core.compaction import compact_mask, pad_row, row_prefix_sum
from jaxbreak.core.errors import LIST_OVERFLOW, ErrorCode, error_names
from jaxbreak.core.validation import optional_positive_int

__all__ = [
    "NeighborConfig",
    "NeighborList",
    "allocate",
    "update",
    "needs_rebuild",
    "maybe_update",
    "did_overflow",
    "reallocate",
    "pair_mask",
    "pair_indices",
    "compact_pairs",
    "owner_row",
    "outside_grid",
    "describe_error",
    "NEIGHBOR_OVERFLOW",
    "CELL_OVERFLOW",
    "RADIUS_OVERFLOW",
    "INVALID_INPUT",
    "OUTSIDE_GRID",
    "CONTACT_OVERFLOW",
    "WALL_LIST_OVERFLOW",
    "CANDIDATE_OVERFLOW",
    "MESH_LIST_OVERFLOW",
    "OVERFLOW_BITS",
]

# The list's ``error`` field holds :class:`~jaxbreak.core.errors.ErrorCode` bits (one set of
# bits for the state and the lists); the names are kept here for the list's users.
NEIGHBOR_OVERFLOW = int(ErrorCode.NEIGHBOR_OVERFLOW)
CELL_OVERFLOW = int(ErrorCode.CELL_OVERFLOW)
RADIUS_OVERFLOW = int(ErrorCode.RADIUS_OVERFLOW)
INVALID_INPUT = int(ErrorCode.INVALID_INPUT)
OUTSIDE_GRID = int(ErrorCode.OUTSIDE_GRID)
CONTACT_OVERFLOW = int(ErrorCode.CONTACT_OVERFLOW)
WALL_LIST_OVERFLOW = int(ErrorCode.WALL_LIST_OVERFLOW)
CANDIDATE_OVERFLOW = int(ErrorCode.CANDIDATE_OVERFLOW)
MESH_LIST_OVERFLOW = int(ErrorCode.MESH_LIST_OVERFLOW)
#: the bits that mean "the list may be missing pairs" (grow and re-run); INVALID_INPUT is
#: fatal (non-finite input: growing the list cannot help) and OUTSIDE_GRID a warning.
OVERFLOW_BITS = int(LIST_OVERFLOW)

# Relative safety margin between the largest pair span the grid must resolve and the
# span it is built for; covers floating point rounding of the cell coordinates.
_SPAN_MARGIN = 1e-3
# Upper bound on the number of elements of the per-chunk candidate arrays.  On CPU a
# chunk's (rows, stencil) arrays should stay in cache: on a fragment heap (6 286 live of
# 8 192 slots, stencils of 2 057) a build took 225 ms with 2^22 elements a chunk, ~100 ms
# with 2^18 (and only as many rows as are live are evaluated, in fewer wasted rows).
_CHUNK_ELEMENTS_CPU = 1 << 18
_CHUNK_ELEMENTS_ACCELERATOR = 1 << 22


def _chunk_elements() -> int:
    return _CHUNK_ELEMENTS_CPU if jax.default_backend() == "cpu" else _CHUNK_ELEMENTS_ACCELERATOR


def _row_chunk(capacity: int, per_row: int) -> int:
    """Rows a chunk of the build evaluates (static): the candidate arrays of one chunk
    hold at most :func:`_chunk_elements` entries."""
    return max(1, min(int(capacity), _chunk_elements() // max(int(per_row), 1)))
# Up to this capacity, allocate() measures K with the dense method (one compilation less).
_DENSE_MEASURE_LIMIT = 4096


# --------------------------------------------------------------------------------------
# Data structures
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NeighborConfig:
    """Static (hashable) description of a neighbour list; part of the pytree metadata.

    Changing any field changes array shapes or traced constants and thus recompiles.
    """

    capacity: int  # C, number of particle slots
    max_neighbors: int  # K, entries per row
    half: bool
    method: str  # "cell" or "dense"
    skin: float
    row_chunk: int  # rows processed per chunk (== capacity: no chunking)
    # --- cell grid (method == "cell"; placeholders for "dense") ---
    cell_capacity: int  # L, particles in one row's stencil ((2R+1)**2 segments of 2R+1 cells)
    cell_size: float
    reach: int  # R
    grid_lower: tuple
    grid_shape: tuple
    supported_span: float  # the largest r_i + r_j + skin the grid resolves
    # --- user options, kept so that reallocate() can redo allocate() ---
    capacity_multiplier: float = 1.25
    box_lower: Optional[tuple] = None
    box_upper: Optional[tuple] = None
    requested_cell_size: Optional[float] = None
    requested_max_radius: Optional[float] = None
    max_cells: int = 1 << 21
    # --- two-level grid (method == "cell" with a split radius; see _build_split) ---
    split_radius: Optional[float] = None  # particles with r <= split_radius are "small"
    fine_cell_size: float = 0.0           # the fine grid's cell, ~2 split_radius + skin
    fine_grid_shape: tuple = ()           # (same lower corner as the coarse grid)
    fine_supported_span: float = 0.0
    fine_cell_capacity: int = 1   # small particles in a small row's fine stencil
    large_cell_capacity: int = 1  # large particles in a small row's coarse stencil
    fine_row_chunk: int = 1       # small rows processed per chunk

    @property
    def num_cells(self) -> int:
        nx, ny, nz = self.grid_shape
        return nx * ny * nz

    @property
    def cell_capacities(self) -> tuple:
        """The stencil capacities: ``(cell_capacity,)``, with a split radius
        ``(cell_capacity, fine_cell_capacity, large_cell_capacity)``."""
        if self.split_radius is None:
            return (self.cell_capacity,)
        return (self.cell_capacity, self.fine_cell_capacity, self.large_cell_capacity)

    def fine_view(self) -> "NeighborConfig":
        """The fine grid as a config of its own (reach 1), for the shared grid helpers."""
        return dataclasses.replace(self, cell_size=self.fine_cell_size, grid_shape=self.fine_grid_shape, reach=1,
                                   supported_span=self.fine_supported_span, cell_capacity=self.fine_cell_capacity,
                                   row_chunk=self.fine_row_chunk, split_radius=None)


@dataclasses.dataclass(frozen=True)
class NeighborList:
    """Neighbour list pytree (can live in a ``lax.scan`` carry).

    Attributes:
      idx: ``(C, K)`` int32, partner indices; ``C`` (== ``capacity``) is the sentinel.
      error: int32 scalar, sticky error bits (see module docstring).
      ref_positions: ``(C, 3)`` positions at the last build.
      ref_radii: ``(C,)`` radii at the last build.
      ref_alive: ``(C,)`` alive mask at the last build.
      build_count: int32 scalar, number of builds, the one in allocate() included.
      config: static :class:`NeighborConfig`.
    """

    idx: jax.Array
    error: jax.Array
    ref_positions: jax.Array
    ref_radii: jax.Array
    ref_alive: jax.Array
    build_count: jax.Array
    config: NeighborConfig

    @property
    def capacity(self) -> int:
        return self.config.capacity

    @property
    def max_neighbors(self) -> int:
        return self.config.max_neighbors

    @property
    def half(self) -> bool:
        return self.config.half

    @property
    def sentinel(self) -> int:
        return self.config.capacity


jax.tree_util.register_dataclass(
    NeighborList,
    data_fields=["idx", "error", "ref_positions", "ref_radii", "ref_alive", "build_count"],
    meta_fields=["config"],
)


# --------------------------------------------------------------------------------------
# Small helpers for the force code
# --------------------------------------------------------------------------------------


def pair_mask(nbrs: NeighborList) -> jax.Array:
    """``(C, K)`` bool: True where ``nbrs.idx`` holds a real partner (not the sentinel)."""
    return nbrs.idx < nbrs.config.capacity


def pair_indices(nbrs: NeighborList):
    """Flattened pair arrays ``(i, j, mask)``, each of shape ``(C*K,)``.

    ``i`` is the row (always a valid slot), ``j`` the partner (sentinel ``C`` where
    ``mask`` is False).  With a half list each pair appears once, with a full list twice.
    """
    c, k = nbrs.idx.shape
    i = jnp.repeat(jnp.arange(c, dtype=jnp.int32), k)
    j = nbrs.idx.reshape(-1)
    return i, j, j < c


def compact_pairs(nbrs: NeighborList, max_pairs: int):
    """Flat list of the real entries, for force code whose per-pair cost is high.

    Returns ``(i, j, mask, overflow)``: ``i``, ``j`` int32 of static shape
    ``(max_pairs,)`` (sentinel ``C`` in both beyond the last pair), ``mask`` bool, and
    ``overflow`` (bool scalar: more than ``max_pairs`` entries; the excess is dropped).
    Useful with polydisperse packings, where ``K`` is set by the few large particles and
    most of the ``(C, K)`` slots are padding.  Jittable; ``max_pairs`` is static.
    """
    if isinstance(max_pairs, bool) or int(max_pairs) != max_pairs or int(max_pairs) < 1:
        raise ValueError(f"max_pairs must be a positive integer, got {max_pairs!r}")
    max_pairs = int(max_pairs)
    c, k = nbrs.idx.shape
    slots, count = compact_mask(pair_mask(nbrs), max_pairs)
    live = slots < c * k
    i = jnp.where(live, slots // k, c)
    j = jnp.where(live, pad_row(nbrs.idx.reshape(-1))[slots], c)
    return i, j, live, count > max_pairs


def did_overflow(nbrs: NeighborList) -> jax.Array:
    """Bool scalar: the list may be missing pairs (sticky; see ``OVERFLOW_BITS``)."""
    return (nbrs.error & OVERFLOW_BITS) != 0


def outside_grid(nbrs: NeighborList) -> jax.Array:
    """Bool scalar: a particle was outside the grid box at some build (warning, sticky)."""
    return (nbrs.error & OUTSIDE_GRID) != 0


def describe_error(error) -> list:
    """Host helper: the descriptions of the bits set in ``error`` (an int or a NeighborList)."""
    if isinstance(error, NeighborList):
        error = error.error
    return error_names(int(np.asarray(error)))


# --------------------------------------------------------------------------------------
# Traced construction
# --------------------------------------------------------------------------------------


def _pair_test(xi, xj, ri, rj, skin):
    """The pair criterion, shared by both methods so that they agree bit for bit."""
    d0 = xj[..., 0] - xi[..., 0]
    d1 = xj[..., 1] - xi[..., 1]
    d2 = xj[..., 2] - xi[..., 2]
    dist2 = d0 * d0 + d1 * d1 + d2 * d2
    thr = (ri + rj) + skin
    return (thr > 0) & (dist2 < thr * thr)


def _compact(cand, mask, k, sentinel):
    """Pack the entries of ``cand`` where ``mask`` (both ``(B, P)``) into ``(B, k)`` rows
    padded with ``sentinel``; entries beyond ``k`` are dropped.  Also returns the counts."""
    b = mask.shape[0]
    m = mask.astype(jnp.int32)
    slot = row_prefix_sum(m) - 1
    flat = slot + k * jnp.arange(b, dtype=jnp.int32)[:, None]
    flat = jnp.where(mask & (slot < k), flat, b * k)  # b * k is out of bounds: dropped
    out = jnp.full((b * k,), sentinel, dtype=jnp.int32)
    out = out.at[flat.reshape(-1)].set(cand.astype(jnp.int32).reshape(-1), mode="drop")
    return out.reshape(b, k), jnp.sum(m, axis=1)


def _map_rows(cfg: NeighborConfig, row_fn, finish_fn, c, live):
    """Apply ``row_fn`` (one row -> candidates) vectorised over a chunk of rows and
    ``finish_fn`` (chunk -> outputs) to its result, chunk by chunk over the rows.

    Rows are taken live ones first and only as many chunks as hold live rows are
    evaluated (a ``fori_loop`` with a traced trip count), so a build costs what the live
    particles cost, not the capacity: a breaking charge keeps its slot window sized for the
    fragments to come.  A dead row's output is the one ``row_fn`` gives for any dead row
    (nothing found), so the result is the same as evaluating every row.
    """

    def chunk(rows):
        return finish_fn(jax.vmap(row_fn)(rows))

    b = cfg.row_chunk
    if b >= c:
        return chunk(jnp.arange(c, dtype=jnp.int32))
    n = -(-c // b)
    # live rows first (stable); the padding repeats the last row (dead whenever one is)
    order = jnp.argsort(~live, stable=True).astype(jnp.int32)
    order = jnp.concatenate([order, jnp.full((n * b - c,), order[-1], jnp.int32)])
    dead = chunk(order[-1:])   # the output of a row with nothing found (if any row is dead)
    init = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (c,) + x.shape[1:]), dead)
    n_live = jnp.sum(live.astype(jnp.int32))

    def body(k, acc):
        rows = lax.dynamic_slice_in_dim(order, k * b, b)
        return jax.tree_util.tree_map(lambda a, o: a.at[rows].set(o), acc, chunk(rows))

    return lax.fori_loop(0, (n_live + b - 1) // b, body, init)


def _sanitize(positions, radii, alive):
    finite = jnp.all(jnp.isfinite(positions), axis=-1) & jnp.isfinite(radii)
    good = finite & (radii >= 0)
    live = alive & good
    bad = jnp.any(alive & ~good)
    zero = jnp.zeros((), positions.dtype)
    pos = jnp.where(live[:, None], positions, zero)
    rad = jnp.where(live, radii, zero)
    err = jnp.where(bad, INVALID_INPUT, 0).astype(jnp.int32)
    return pos, rad, live, err


def _cell_grid(cfg: NeighborConfig, pos, rad, live):
    """Hash live particles into cells and sort them.  Returns per-particle cell coords,
    the sort order, the segment start table and error bits."""
    dt = pos.dtype
    nx, ny, nz = cfg.grid_shape
    ncell = nx * ny * nz
    lo = jnp.asarray(cfg.grid_lower, dtype=dt)
    shape_f = jnp.asarray(cfg.grid_shape, dtype=dt)
    u = (pos - lo) / jnp.asarray(cfg.cell_size, dtype=dt)
    fu = jnp.floor(u)
    outside = live & jnp.any((fu < 0) | (fu >= shape_f), axis=-1)
    cell = jnp.clip(fu, jnp.zeros((), dt), shape_f - 1).astype(jnp.int32)  # clamped
    lin = cell[:, 0] + nx * (cell[:, 1] + ny * cell[:, 2])
    lin = jnp.where(live, lin, ncell)  # dead slots go behind every real cell
    order = jnp.argsort(lin, stable=True).astype(jnp.int32)
    counts = jnp.bincount(lin, length=ncell + 1)[:ncell].astype(jnp.int32)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts, dtype=jnp.int32)])
    rmax = jnp.max(jnp.where(live, rad, jnp.zeros((), dt)))
    too_big = (2 * rmax + cfg.skin) > cfg.supported_span
    err = jnp.where(jnp.any(outside), OUTSIDE_GRID, 0) | jnp.where(too_big, RADIUS_OVERFLOW, 0)
    return cell, order, start, err.astype(jnp.int32)


def _stencil(reach):
    o = np.arange(-reach, reach + 1, dtype=np.int32)
    dy, dz = np.meshgrid(o, o, indexing="ij")
    return jnp.asarray(dy.reshape(-1)), jnp.asarray(dz.reshape(-1))


def _segments(cfg: NeighborConfig, cell_i, start):
    """Segment bounds ``[a, b)`` (in sorted order) of the (2R+1)**2 rows around a cell."""
    nx, ny, nz = cfg.grid_shape
    r = cfg.reach
    dy, dz = _stencil(r)
    y = cell_i[1] + dy
    z = cell_i[2] + dz
    ok = (y >= 0) & (y < ny) & (z >= 0) & (z < nz)
    base = nx * (jnp.clip(y, 0, ny - 1) + ny * jnp.clip(z, 0, nz - 1))
    x0 = jnp.maximum(cell_i[0] - r, 0)
    x1 = jnp.minimum(cell_i[0] + r, nx - 1)
    a = start[base + x0]
    b = jnp.where(ok, start[base + x1 + 1], a)
    return a, b


def owner_row(i, j):
    """Host (numpy): the row of a half list that holds the pair (i, j): min(i, j) if i + j
    is even, else max(i, j)."""
    i, j = np.asarray(i), np.asarray(j)
    return np.where((i + j) % 2 == 0, np.minimum(i, j), np.maximum(i, j))


def _owns(i, j):
    """Row ``i`` holds the pair (i, j) in a half list (see :func:`owner_row`)."""
    return (j > i) == ((i + j) % 2 == 0)


def _stencil_slots(cfg: NeighborConfig, cell_i, start):
    """The sorted-order positions of the particles in the stencil of a cell, packed:
    ``(slots, valid, total)``, ``slots`` and ``valid`` (L,) with L = ``cell_capacity``.

    The (2R+1)**2 segments are laid end to end (in stencil order, each in sorted order),
    so a row pays for the particles actually around it, not for (2R+1)**2 times the
    fullest segment of the grid: in a heap of fragments next to a few parents the grid's
    cell is set by the parents (on the 160-particle charge after breakage 9 x the fullest
    segment, 592, is 5.7x the mean stencil, 934; with the capacity margin a row read 7 992
    slots before, 3 216 now).  ``total`` is the
    stencil's particle count; ``total > L`` means candidates were dropped.
    """
    a, b = _segments(cfg, cell_i, start)
    end = jnp.cumsum(b - a)                                  # (S,) segment ends in the row
    o = jnp.arange(cfg.cell_capacity, dtype=jnp.int32)
    # the segment of each offset: S compares per offset beat a binary search (XLA CPU)
    seg = jnp.sum((o[:, None] >= end[None, :]).astype(jnp.int32), axis=1)
    shift = a - (end - (b - a))                              # sorted position - offset, per segment
    slots = o + pad_row(shift)[seg]
    return slots, o < end[-1], end[-1]


def _split_grids(cfg: NeighborConfig, pos, rad, live):
    """The three sorted grids of a two-level list: ``(small, large, coarse, fine, large_grid,
    err)``; ``coarse``/``fine``/``large_grid`` each ``(cell, order, start)``: every live
    particle on the coarse grid, the small ones on the fine grid, the large ones alone on
    the coarse grid."""
    small = live & (rad <= jnp.asarray(cfg.split_radius, rad.dtype))
    large = live & ~small
    cell, order, start, err = _cell_grid(cfg, pos, rad, live)
    fine = cfg.fine_view()
    cell_f, order_f, start_f, err_f = _cell_grid(fine, pos, rad, small)
    _, order_l, start_l, _ = _cell_grid(cfg, pos, rad, large)
    return small, large, (cell, order, start), (cell_f, order_f, start_f), (order_l, start_l), err | err_f


def _build_split(cfg: NeighborConfig, pos, rad, live, count_only=False):
    """The two-level cell list of a polydisperse heap (fragments beside their parents).

    With one grid the cell is set by the largest particles (``2 r_max + skin``) and a
    fragment's stencil holds hundreds of other fragments it can never touch.  Here the
    particles with ``r <= split_radius`` ("small") are also hashed on a fine grid of cell
    ``2 split_radius + skin``: a small row scans the small particles of its fine stencil
    and the large particles of its coarse stencil (a separate sort of the large ones), a
    large row scans every particle of its coarse stencil.  Every pair is found from both of
    its rows exactly as with one grid (small-small on the fine grid, any pair with a large
    particle on the coarse one), so the half list's owner filter keeps the same pairs: the
    list equals the one-grid list (tested), at about ``(a_fine / a_coarse)^3`` of its cost
    for the small rows.
    """
    c = cfg.capacity
    k = cfg.max_neighbors
    small, large, (cell, order, start), (cell_f, order_f, start_f), (order_l, start_l), err = \
        _split_grids(cfg, pos, rad, live)
    fine = cfg.fine_view()
    large_view = dataclasses.replace(cfg, cell_capacity=cfg.large_cell_capacity)

    def small_row(i):
        s_f, valid_f, total_f = _stencil_slots(fine, cell_f[i], start_f)
        s_l, valid_l, total_l = _stencil_slots(large_view, cell[i], start_l)
        j = jnp.concatenate([order_f[jnp.minimum(s_f, c - 1)], order_l[jnp.minimum(s_l, c - 1)]])
        valid = jnp.concatenate([valid_f, valid_l])
        m = valid & small[i] & (j != i) & _pair_test(pos[i], pos[j], rad[i], rad[j], cfg.skin)
        if cfg.half:
            m = m & _owns(i, j)
        over = small[i] & ((total_f > cfg.fine_cell_capacity) | (total_l > cfg.large_cell_capacity))
        return j, m, over

    def finish(out):
        j, m, over = out
        if count_only:
            return jnp.sum(m.astype(jnp.int32), axis=1)
        found, n = _compact(j, m, k, c)
        return found, n, over

    out_l = _coarse_rows(cfg, pos, rad, large, (cell, order, start), count_only)
    out_s = _map_rows(fine, small_row, finish, c, small)
    if count_only:
        return jnp.where(large, out_l, out_s)
    idx = jnp.where(large[:, None], out_l[0], out_s[0])
    counts = jnp.where(large, out_l[1], out_s[1])
    over = jnp.any(out_l[2]) | jnp.any(out_s[2])
    return idx, counts, err | jnp.where(over, CELL_OVERFLOW, 0).astype(jnp.int32)


def _coarse_rows(cfg: NeighborConfig, pos, rad, rows, grid, count_only):
    """The rows ``rows`` (a ``(C,)`` mask) scanned over every particle of their coarse
    stencil on ``grid = (cell, order, start)``: the whole one-grid list, or the large rows
    of a two-level one.  Returns the counts (``count_only``) or ``(idx, counts,
    segment_overflow)`` as ``_map_rows`` gives them."""
    c = cfg.capacity
    cell, order, start = grid
    # one (C, 4) table in sorted order: a single gather per candidate
    packed = jnp.concatenate([pos, rad[:, None]], axis=1)[order]

    def row(i):
        s, valid, total = _stencil_slots(cfg, cell[i], start)
        s = jnp.minimum(s, c - 1)
        j = order[s]
        q = packed[s]
        m = valid & rows[i] & (j != i) & _pair_test(pos[i], q[:, :3], rad[i], q[:, 3], cfg.skin)
        if cfg.half:
            m = m & _owns(i, j)
        seg_over = rows[i] & (total > cfg.cell_capacity)
        return s, m, seg_over

    def finish(out):
        s, m, seg_over = out
        if count_only:
            return jnp.sum(m.astype(jnp.int32), axis=1)
        # compact the sorted positions, then look the partners up on the (B, K) result:
        # the (B, L) candidates are not materialised for the scatter
        found, n = _compact(s, m, cfg.max_neighbors, c)
        return jnp.where(found < c, pad_row(order)[found], c), n, seg_over

    return _map_rows(cfg, row, finish, c, rows)


def _build_cell(cfg: NeighborConfig, pos, rad, live, count_only=False):
    if cfg.split_radius is not None:
        return _build_split(cfg, pos, rad, live, count_only)
    cell, order, start, err = _cell_grid(cfg, pos, rad, live)
    out = _coarse_rows(cfg, pos, rad, live, (cell, order, start), count_only)
    if count_only:
        return out
    idx, counts, seg_over = out
    return idx, counts, err | jnp.where(jnp.any(seg_over), CELL_OVERFLOW, 0).astype(jnp.int32)


def _build_dense(cfg: NeighborConfig, pos, rad, live, count_only=False):
    c = cfg.capacity
    k = cfg.max_neighbors
    js = jnp.arange(c, dtype=jnp.int32)

    def row(i):
        m = live & live[i] & (js != i) & _pair_test(pos[i], pos, rad[i], rad, cfg.skin)
        if cfg.half:
            m = m & _owns(i, js)
        return m

    def finish(m):
        if count_only:
            return jnp.sum(m.astype(jnp.int32), axis=1)
        return _compact(jnp.broadcast_to(js, m.shape), m, k, c)

    if count_only:
        return _map_rows(cfg, row, finish, c, live)
    idx, counts = _map_rows(cfg, row, finish, c, live)
    return idx, counts, jnp.zeros((), jnp.int32)


def _build(cfg: NeighborConfig, positions, radii, alive):
    pos, rad, live, err = _sanitize(positions, radii, alive)
    if cfg.method == "cell":
        idx, counts, err2 = _build_cell(cfg, pos, rad, live)
    else:
        idx, counts, err2 = _build_dense(cfg, pos, rad, live)
    err = err | err2
    err = err | jnp.where(jnp.max(counts) > cfg.max_neighbors, NEIGHBOR_OVERFLOW, 0).astype(jnp.int32)
    return idx, counts, err


def _check_traced_inputs(nbrs: NeighborList, positions, radii, alive):
    cfg = nbrs.config
    c = cfg.capacity
    positions = jnp.asarray(positions)
    radii = jnp.asarray(radii)
    alive = jnp.asarray(alive)
    if positions.shape != (c, 3):
        raise ValueError(f"positions must have shape ({c}, 3), got {positions.shape}")
    if radii.shape != (c,):
        raise ValueError(f"radii must have shape ({c},), got {radii.shape}")
    if alive.shape != (c,):
        raise ValueError(f"alive must have shape ({c},), got {alive.shape}")
    if alive.dtype != jnp.bool_:
        raise ValueError(f"alive must be a boolean mask, got dtype {alive.dtype}")
    ref_dt = nbrs.ref_positions.dtype
    if positions.dtype != ref_dt:
        raise ValueError(
            f"positions dtype {positions.dtype} differs from the list's {ref_dt}; reallocate")
    if not jnp.issubdtype(radii.dtype, jnp.floating):
        raise ValueError(f"radii must be floating point, got dtype {radii.dtype}")
    return positions, radii.astype(ref_dt), alive


@jax.jit
def update(nbrs: NeighborList, positions, radii, alive) -> NeighborList:
    """Rebuild the list from scratch with the static sizes of ``nbrs`` (jittable).

    Error bits are OR-ed into ``nbrs.error`` (sticky).  On overflow the returned list is
    truncated (never contains false pairs, but may lack some) and must not be trusted:
    check :func:`did_overflow` on the host and :func:`reallocate`.
    """
    positions, radii, alive = _check_traced_inputs(nbrs, positions, radii, alive)
    positions = lax.stop_gradient(positions)
    radii = lax.stop_gradient(radii)
    idx, _, err = _build(nbrs.config, positions, radii, alive)
    return NeighborList(
        idx=idx,
        error=nbrs.error | err,
        ref_positions=positions,
        ref_radii=radii,
        ref_alive=alive,
        build_count=nbrs.build_count + 1,
        config=nbrs.config,
    )


@jax.jit
def needs_rebuild(nbrs: NeighborList, positions, alive=None, radii=None) -> jax.Array:
    """Bool scalar: the list must be rebuilt before it can be trusted for ``positions``.

    True if an alive particle moved more than ``skin / 2`` since the last build (plus
    its radius growth, if ``radii`` is given), if a position is non-finite, or if
    ``alive`` (when given) differs from the mask of the last build.
    """
    cfg = nbrs.config
    positions = lax.stop_gradient(jnp.asarray(positions))
    if positions.shape != (cfg.capacity, 3):
        raise ValueError(f"positions must have shape ({cfg.capacity}, 3), got {positions.shape}")
    dt = nbrs.ref_positions.dtype
    if positions.dtype != dt:
        raise ValueError(f"positions dtype {positions.dtype} differs from the list's {dt}")
    d = positions - nbrs.ref_positions
    disp = jnp.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    if radii is not None:
        radii = lax.stop_gradient(jnp.asarray(radii))
        if radii.shape != (cfg.capacity,):
            raise ValueError(f"radii must have shape ({cfg.capacity},), got {radii.shape}")
        grow = radii.astype(dt) - nbrs.ref_radii
        disp = disp + jnp.maximum(grow, jnp.zeros((), dt))
    changed = jnp.zeros((), jnp.bool_)
    if alive is None:
        alive_now = nbrs.ref_alive
    else:
        alive_now = jnp.asarray(alive)
        if alive_now.shape != (cfg.capacity,) or alive_now.dtype != jnp.bool_:
            raise ValueError(f"alive must be a boolean mask of shape ({cfg.capacity},)")
        changed = jnp.any(alive_now != nbrs.ref_alive)
    moved = alive_now & ~(disp <= 0.5 * cfg.skin)  # NaN counts as moved
    return changed | jnp.any(moved)


@jax.jit
def maybe_update(nbrs: NeighborList, positions, radii, alive) -> NeighborList:
    """``update`` if :func:`needs_rebuild` else ``nbrs`` unchanged (jittable)."""
    return lax.cond(
        needs_rebuild(nbrs, positions, alive, radii),
        lambda: update(nbrs, positions, radii, alive),
        lambda: nbrs,
    )


# --------------------------------------------------------------------------------------
# Host side: allocation
# --------------------------------------------------------------------------------------


def _as_host(positions, radii, alive):
    pos = np.asarray(positions)
    rad = np.asarray(radii)
    alv = np.asarray(alive)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must have shape (C, 3), got {pos.shape}")
    c = pos.shape[0]
    if c < 1:
        raise ValueError("positions must hold at least one particle slot")
    if not np.issubdtype(pos.dtype, np.floating):
        raise ValueError(f"positions must be floating point, got dtype {pos.dtype}")
    if pos.dtype not in (np.float32, np.float64):
        raise ValueError(f"positions must be float32 or float64, got dtype {pos.dtype}")
    if rad.shape != (c,):
        raise ValueError(f"radii must have shape ({c},), got {rad.shape}")
    if not np.issubdtype(rad.dtype, np.floating):
        raise ValueError(f"radii must be floating point, got dtype {rad.dtype}")
    if alv.shape != (c,):
        raise ValueError(f"alive must have shape ({c},), got {alv.shape}")
    if alv.dtype != np.bool_:
        raise ValueError(f"alive must be a boolean mask, got dtype {alv.dtype}")
    rad = rad.astype(pos.dtype)
    if not np.all(np.isfinite(pos[alv])):
        raise ValueError("positions of alive particles must be finite")
    if not np.all(np.isfinite(rad[alv])) or np.any(rad[alv] < 0):
        raise ValueError("radii of alive particles must be finite and >= 0")
    return pos, rad, alv


def _fit_cells(extent, a, max_cells):
    """The grid shape covering ``extent`` (3,) with cubic cells of side ``a``, the cell
    enlarged until the grid has at most ``max_cells`` cells: ``(shape, a)``."""
    while True:
        shape = np.maximum(1, np.ceil(np.asarray(extent, np.float64) / a - 1e-9)).astype(np.int64)
        if int(np.prod(shape)) <= max_cells:
            return shape, a
        a *= 1.25 * (np.prod(shape) / max_cells) ** (1.0 / 3.0)


def _grid(pos, rad, alv, skin, box_lower, box_upper, cell_size, max_radius, max_cells):
    """Choose the grid: returns (lower, shape, cell_size, reach, supported_span)."""
    rmax = float(np.max(rad[alv])) if np.any(alv) else 0.0
    if max_radius is not None:
        # in the radii's precision: a float32 radius of the largest shape rounds above or below
        # its float64 value, and the grid must not change when that particle breaks (a new
        # cell size is a new compile, and capacities measured on the old grid are not kept)
        rmax = max(rmax, float(np.asarray(max_radius, rad.dtype)))
    span = 2.0 * rmax + skin
    # The grid resolves span * (1 + 2 margin); the traced check accepts spans up to
    # span * (1 + margin): one margin for rounding of the check, one for the cell hash.
    span_cells = span * (1.0 + 2.0 * _SPAN_MARGIN)
    if span_cells <= 0:  # all radii zero and no skin: any positive cell works
        span_cells = 1.0
    if cell_size is None:
        a = span_cells
        reach = 1
    else:
        # the reach the requested size asks for, the cell enlarged by the margin if needed
        reach = max(1, math.ceil(span_cells / (float(cell_size) * (1.0 + 3.0 * _SPAN_MARGIN))))
        a = max(float(cell_size), span_cells / reach)
    if np.any(alv):
        p = pos[alv].astype(np.float64)
        lo = p.min(axis=0) - 0.5 * a
        hi = p.max(axis=0) + 0.5 * a
        if box_lower is not None:  # the box, grown to hold particles already outside it
            lo = np.where(p.min(axis=0) < box_lower, lo, box_lower)
            hi = np.where(p.max(axis=0) > box_upper, hi, box_upper)
    elif box_lower is not None:
        lo = np.asarray(box_lower, np.float64)
        hi = np.asarray(box_upper, np.float64)
    else:
        lo = np.zeros(3)
        hi = np.full(3, a)
    shape, a_fit = _fit_cells(np.maximum(hi - lo, a), a, max_cells)
    if a_fit != a:  # cells enlarged to fit max_cells: fewer of them reach the span
        a = a_fit
        reach = max(1, math.ceil(span_cells / a))
    supported = reach * a / (1.0 + _SPAN_MARGIN)
    return tuple(float(v) for v in lo), tuple(int(v) for v in shape), float(a), int(reach), float(supported)


@functools.partial(jax.jit, static_argnums=0)
def _max_segment(cfg: NeighborConfig, positions, radii, alive):
    pos, rad, live, _ = _sanitize(positions, radii, alive)
    cell, _, start, _ = _cell_grid(cfg, pos, rad, live)
    a, b = jax.vmap(lambda ci: _segments(cfg, ci, start))(cell)
    return jnp.max(jnp.where(live, jnp.sum(b - a, axis=1), 0))   # the fullest stencil


@functools.partial(jax.jit, static_argnums=0)
def _max_split_segments(cfg: NeighborConfig, positions, radii, alive):
    """The fullest stencils of a two-level list: (every particle around a large row,
    small particles in a small row's fine stencil, large ones in its coarse stencil)."""
    pos, rad, live, _ = _sanitize(positions, radii, alive)
    small, large, (cell, _, start), (cell_f, _, start_f), (_, start_l), _ = _split_grids(cfg, pos, rad, live)
    fine = cfg.fine_view()

    def count(view, cells, table, rows):
        a, b = jax.vmap(lambda ci: _segments(view, ci, table))(cells)
        return jnp.max(jnp.where(rows, jnp.sum(b - a, axis=1), 0))

    return count(cfg, cell, start, large), count(fine, cell_f, start_f, small), count(cfg, cell, start_l, small)


def _fine_grid(shape_c, a_c, split_radius, skin, max_cells):
    """The fine grid of a two-level list over the coarse grid's box (``shape_c`` cells of
    side ``a_c``): ``(shape, cell, supported_span)`` for pairs of particles of radius <=
    ``split_radius``."""
    span_cells = (2.0 * split_radius + skin) * (1.0 + 2.0 * _SPAN_MARGIN)
    ext = np.asarray(shape_c, np.float64) * a_c
    shape, a = _fit_cells(ext, max(span_cells, 1e-30), max_cells)
    return tuple(int(v) for v in shape), float(a), float(a / (1.0 + _SPAN_MARGIN))


@functools.partial(jax.jit, static_argnums=0)
def _max_count(cfg: NeighborConfig, positions, radii, alive):
    pos, rad, live, _ = _sanitize(positions, radii, alive)
    fn = _build_cell if cfg.method == "cell" else _build_dense
    return jnp.max(fn(cfg, pos, rad, live, count_only=True))


def _dense_counting_config(cfg: NeighborConfig) -> NeighborConfig:
    chunk = _row_chunk(cfg.capacity, cfg.capacity)
    return dataclasses.replace(cfg, method="dense", row_chunk=chunk)


@functools.partial(jax.jit, static_argnums=0)
def _max_segment_and_count(cfg: NeighborConfig, positions, radii, alive):
    """Both measurements in one compilation (small C): the neighbour count is taken
    with the dense method, which gives the same pairs as an untruncated cell list."""
    seg = _max_segment(cfg, positions, radii, alive)
    return seg, _max_count(_dense_counting_config(cfg), positions, radii, alive)


def config_with_capacity(cfg: NeighborConfig, capacity: int) -> NeighborConfig:
    """``cfg`` for ``capacity`` slots (everything else kept; the row chunk re-bounded)."""
    per_row = capacity if cfg.method == "dense" else cfg.cell_capacity
    row_chunk = _row_chunk(capacity, per_row)
    fine_chunk = _row_chunk(capacity, cfg.fine_cell_capacity + cfg.large_cell_capacity)
    return dataclasses.replace(cfg, capacity=int(capacity), row_chunk=row_chunk, fine_row_chunk=fine_chunk)


def allocate(
    positions,
    radii,
    alive,
    *,
    skin: float,
    capacity_multiplier: float = 1.25,
    half: bool = False,
    box_lower=None,
    box_upper=None,
    method: str = "auto",
    dense_threshold: int = 256,
    cell_size: Optional[float] = None,
    max_radius: Optional[float] = None,
    max_neighbors: Optional[int] = None,
    cell_capacity: Optional[int] = None,
    row_chunk: Optional[int] = None,
    max_cells: int = 1 << 21,
    split_radius: Optional[float] = None,
    at_least: Optional[NeighborConfig] = None,
) -> NeighborList:
    """Measure the static sizes on the host and build the first list (not jittable).

    Args:
      positions, radii, alive: ``(C, 3)`` float, ``(C,)`` float, ``(C,)`` bool.  numpy
        or jax arrays; the dtype of ``positions`` is the list's dtype (radii are cast).
      skin: Verlet skin (>= 0, same length unit as the positions).
      capacity_multiplier: measured maxima (neighbours per row, particles in a stencil) are multiplied by this to leave room for rearrangement (> 0; values
        below 1 make the first list overflow, which is only useful for testing).
      half: build the half list (each pair once, in its :func:`owner_row`) instead of the full one.
      box_lower, box_upper: optional ``(3,)`` bounds of the domain; the grid covers this
        box (grown where alive particles already lie outside it).  Without them it covers
        the particles' bounding box plus half a cell.  Particles that later leave the grid
        are clamped onto its boundary cells (exact; ``OUTSIDE_GRID`` warning bit).
      method: ``"cell"``, ``"dense"`` or ``"auto"`` (dense iff ``C <= dense_threshold``).
      cell_size: grid cell size; default ``2 * r_max + skin`` (reach 1).  A smaller cell
        uses a wider stencil, ``R = ceil((2 r_max + skin) / cell_size)`` (the cell is
        enlarged by up to 0.5 % so that e.g. half the default gives ``R = 2``).
      max_radius: the largest bounding radius the grid must support (default: the
        largest alive radius now).  Set it if larger particles can appear later.
      max_neighbors, cell_capacity: force the static sizes ``K`` and ``L`` instead of
        measuring them (with a split radius ``cell_capacity`` may be the tuple of
        :attr:`NeighborConfig.cell_capacities`; an int sets the coarse one only).
      split_radius: ``"cell"`` only: a two-level grid (:func:`_build_split`) for
        polydisperse states; particles of bounding radius <= this are also hashed on a
        fine grid of cell ``2 split_radius + skin``.  The list is the same; the build
        costs less where many small particles sit beside a few large ones.  None: one grid.
      row_chunk: rows processed per chunk (bounds the memory of the candidate arrays;
        default: automatic).
      max_cells: upper bound on the number of grid cells (the cell size grows if needed).
      at_least: a :class:`NeighborConfig` (e.g. an overflowed list's) whose ``K`` and cell
        capacities are floors for the measured ones: a re-allocation never shrinks a list
        (the cell capacities only where the grid geometry is the same).  None: measure only.
    """
    if at_least is not None and not isinstance(at_least, NeighborConfig):
        raise ValueError(f"at_least must be a NeighborConfig or None, got {type(at_least).__name__}")
    pos, rad, alv = _as_host(positions, radii, alive)
    c = pos.shape[0]
    try:
        skin = float(skin)
    except (TypeError, ValueError):
        raise ValueError(f"skin must be a number, got {skin!r}") from None
    if not math.isfinite(skin) or skin < 0:
        raise ValueError(f"skin must be finite and >= 0, got {skin!r}")
    capacity_multiplier = float(capacity_multiplier)
    if not math.isfinite(capacity_multiplier) or capacity_multiplier <= 0:
        raise ValueError(f"capacity_multiplier must be finite and > 0, got {capacity_multiplier!r}")
    if not isinstance(half, (bool, np.bool_)):
        raise ValueError(f"half must be a bool, got {half!r}")
    half = bool(half)
    if method not in ("auto", "cell", "dense"):
        raise ValueError(f"method must be 'auto', 'cell' or 'dense', got {method!r}")
    if (box_lower is None) != (box_upper is None):
        raise ValueError("box_lower and box_upper must be given together")
    if box_lower is not None:
        bl = np.asarray(box_lower, np.float64)
        bu = np.asarray(box_upper, np.float64)
        if bl.shape != (3,):
            raise ValueError(f"box_lower must have shape (3,), got {bl.shape}")
        if bu.shape != (3,):
            raise ValueError(f"box_upper must have shape (3,), got {bu.shape}")
        if not (np.all(np.isfinite(bl)) and np.all(np.isfinite(bu)) and np.all(bu > bl)):
            raise ValueError("box_upper must be finite and > box_lower in every axis")
        box_lower = tuple(float(v) for v in bl)
        box_upper = tuple(float(v) for v in bu)
    if cell_size is not None:
        cell_size = float(cell_size)
        if not math.isfinite(cell_size) or cell_size <= 0:
            raise ValueError(f"cell_size must be finite and > 0, got {cell_size!r}")
    if max_radius is not None:
        max_radius = float(max_radius)
        if not math.isfinite(max_radius) or max_radius < 0:
            raise ValueError(f"max_radius must be finite and >= 0, got {max_radius!r}")
    max_neighbors = optional_positive_int(max_neighbors, "max_neighbors")
    forced_cells = None
    if isinstance(cell_capacity, tuple):
        if split_radius is None or len(cell_capacity) != 3:
            raise ValueError("cell_capacity may be a tuple only with a split_radius: "
                             f"(coarse, fine, large) stencil capacities, got {cell_capacity!r}")
        forced_cells = tuple(optional_positive_int(x, "cell_capacity") for x in cell_capacity)
        cell_capacity = forced_cells[0]
    cell_capacity = optional_positive_int(cell_capacity, "cell_capacity")
    row_chunk = optional_positive_int(row_chunk, "row_chunk")
    max_cells = optional_positive_int(max_cells, "max_cells")
    if split_radius is not None:
        split_radius = float(split_radius)
        if not math.isfinite(split_radius) or split_radius < 0:
            raise ValueError(f"split_radius must be finite and >= 0, got {split_radius!r}")
    dense_threshold = int(dense_threshold)
    if method == "auto":
        method = "dense" if c <= dense_threshold else "cell"

    if method == "cell":
        lo, shape, a, reach, supported = _grid(
            pos, rad, alv, skin, box_lower, box_upper, cell_size, max_radius, max_cells)
    else:
        lo, shape, a, reach, supported = (0.0, 0.0, 0.0), (1, 1, 1), 1.0, 1, math.inf

    base = NeighborConfig(
        capacity=c, max_neighbors=1, half=half, method=method, skin=skin, row_chunk=c,
        cell_capacity=1, cell_size=a, reach=reach, grid_lower=lo, grid_shape=shape,
        supported_span=supported, capacity_multiplier=capacity_multiplier,
        box_lower=box_lower, box_upper=box_upper, requested_cell_size=cell_size,
        requested_max_radius=max_radius, max_cells=max_cells,
    )
    jpos = jnp.asarray(pos)
    jrad = jnp.asarray(rad)
    jalv = jnp.asarray(alv)

    def grow(n):
        return max(1, int(math.ceil(n * capacity_multiplier)))

    measured_count = None
    if method != "cell":
        split_radius = None
    if split_radius is not None:
        fshape, fa, fsupported = _fine_grid(shape, a, split_radius, skin, max_cells)
        base = dataclasses.replace(base, split_radius=split_radius, fine_cell_size=fa, fine_grid_shape=fshape,
                                   fine_supported_span=fsupported)
        segs = _max_split_segments(base, jpos, jrad, jalv)
        caps = [grow(int(x)) for x in segs] if forced_cells is None else list(forced_cells)
        if cell_capacity is not None:
            caps[0] = cell_capacity
        prev = at_least
        if (prev is not None and prev.split_radius == split_radius and prev.cell_size == a and prev.reach == reach
                and prev.fine_cell_size == fa):
            caps = [max(x, y) for x, y in zip(caps, prev.cell_capacities)]
        cell_capacity = caps[0]
        small_row = caps[1] + caps[2]
        fine_chunk = _row_chunk(c, small_row)
        base = dataclasses.replace(base, fine_cell_capacity=caps[1], large_cell_capacity=caps[2],
                                   fine_row_chunk=fine_chunk)
        if c <= _DENSE_MEASURE_LIMIT and max_neighbors is None:   # the same pairs, one compile less
            measured_count = int(_max_count(_dense_counting_config(base), jpos, jrad, jalv))
    if method == "cell" and split_radius is not None:
        per_row = cell_capacity
    elif method == "cell":
        seg = None
        if c <= _DENSE_MEASURE_LIMIT and max_neighbors is None:
            seg, cnt = _max_segment_and_count(base, jpos, jrad, jalv)
            measured_count = int(cnt)
        if cell_capacity is None:
            if seg is None:
                seg = _max_segment(base, jpos, jrad, jalv)
            cell_capacity = grow(int(seg))
            prev = at_least
            if (prev is not None and prev.method == "cell" and prev.cell_size == a
                    and prev.reach == reach):
                cell_capacity = max(cell_capacity, prev.cell_capacity)
        per_row = cell_capacity
    else:
        cell_capacity = 1
        per_row = c
    if row_chunk is None:
        row_chunk = _row_chunk(c, per_row)
    row_chunk = min(row_chunk, c)
    base = dataclasses.replace(base, cell_capacity=cell_capacity, row_chunk=row_chunk)
    if max_neighbors is None:
        # With the measured cell capacity nothing is truncated, so this is exact.
        if measured_count is None:
            measured_count = int(_max_count(base, jpos, jrad, jalv))
        max_neighbors = grow(measured_count)
        if at_least is not None:
            max_neighbors = max(max_neighbors, at_least.max_neighbors)
    cfg = dataclasses.replace(base, max_neighbors=max_neighbors)
    empty = NeighborList(
        idx=jnp.full((c, max_neighbors), c, jnp.int32),
        error=jnp.zeros((), jnp.int32),
        ref_positions=jpos,
        ref_radii=jrad,
        ref_alive=jalv,
        build_count=jnp.zeros((), jnp.int32),
        config=cfg,
    )
    return update(empty, jpos, jrad, jalv)


def reallocate(nbrs: NeighborList, positions, radii, alive, *,
               capacity_multiplier: Optional[float] = None) -> NeighborList:
    """Host helper: a new list for the current configuration, never smaller than ``nbrs``.

    Redoes :func:`allocate` with the options ``nbrs`` was allocated with (re-measuring
    the grid, the cell capacity and ``K``), keeping ``K`` (and the cell capacity, if the
    grid geometry is unchanged) at least as large as before.  The error bits are cleared.
    """
    cfg = nbrs.config
    mult = cfg.capacity_multiplier if capacity_multiplier is None else capacity_multiplier
    common = dict(
        skin=cfg.skin, capacity_multiplier=mult, half=cfg.half, box_lower=cfg.box_lower,
        box_upper=cfg.box_upper, method=cfg.method, cell_size=cfg.requested_cell_size,
        max_radius=cfg.requested_max_radius, max_cells=cfg.max_cells, split_radius=cfg.split_radius,
    )
    return allocate(positions, radii, alive, at_least=cfg, **common)
