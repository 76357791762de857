"""Contact lists: what the narrow phase evaluates, sized on the host and refreshed under jit.

A half neighbour list (each pair once, in its owner's row: :mod:`jaxbreak.broadphase.neighbors`)
gives the candidate pairs; :class:`PairState` carries it with the per-pair tangential
springs, the compacted list of candidates whose bounding spheres overlap (the only pairs
the narrow phase evaluates) and the particle-plane entries within reach of a plane.

The list's real entries are compacted at each build into ``PairState.candidates`` (L,),
their flat addresses ``i K + k`` in increasing order: the step's per-pair work runs over
those L entries, not over the padded C x K table (a breaking charge fills ~11 % of it:
8 192 slots of which 3 806 alive, rows of 0 to 62 pairs in a table 96 wide).  The pair
history (tangential springs, separation cache) is carried per candidate, (L, 3) and (L,);
when the list is rebuilt it is re-matched to the new rows by partner id (a pair sits in its
owner's row in both lists), and a pair that is not in contact any more drops its spring.
The list is rebuilt inside the step when a particle moved more than half the skin or the
alive mask changed (fragments); its overflow bits are sticky and the runner re-allocates
larger lists and re-runs the chunk.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.broadphase import neighbors as nb
from jaxbreak.core import quaternion as quat
from jaxbreak.core.compaction import compact_mask, pad_row
from jaxbreak.core.errors import ErrorCode
from jaxbreak.core.validation import resolve_capacity
from jaxbreak.physics.pair_geometry import centre_line_separated, facing_faces_separated
from jaxbreak.physics.meshes import mesh_reach
from jaxbreak.physics.planes import plane_reach

__all__ = ["PairState", "neighbor_skin", "allocate_pairs", "reallocate_pairs", "overflowed", "broad_phase", "pair_entries",
           "wall_capacity_for", "pair_capacity_for", "pair_capacities_for", "resize_pairs", "move_springs",
           "move_history", "candidate_pairs", "shrink_if_slack", "shrink_classes", "chunk_start",
           "peak_class_capacities"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairState:
    """Neighbour list plus per-pair contact history (lives in the scan carry)."""

    nbrs: nb.NeighborList
    candidates: jax.Array    # (L,) int32 flat entries i K + k of the list's real pairs, increasing,
    #                          padded with C K; L = candidate capacity (static)
    max_candidates: jax.Array  # int32 scalar: most candidates seen at a build (for sizing)
    spring: jax.Array        # (L, 3) tangential spring of each candidate pair [m]
    active_slots: jax.Array | None = None  # (M,) int32 candidates (positions in ``candidates``)
    #                                         evaluated at the last step, increasing, padded
    #                                         with L; M = active-pair capacity; None: all L
    max_active: jax.Array | None = None    # int32 scalar: most active pairs seen (for sizing)
    wall_slots: jax.Array | None = None    # (M_w,) int32 particle-plane entries (flat i P + p) within
    #                                         reach of a plane + skin/2 at the last build; None: per step
    max_wall: jax.Array | None = None      # int32 scalar: most such entries seen (for sizing)
    gap: jax.Array | None = None           # (L,) separation cache [m]: a proven lower bound of the
    #                                         distance of each candidate pair, less the motion since
    #                                         (jaxbreak.step.pairs); 0 = unknown; None: no cache
    seen_key: jax.Array | None = None      # (C, 2) uint32: each slot's key when ``gap`` was last
    #                                         updated (a new particle in a slot has a new key)
    mesh_slots: jax.Array | None = None    # (M_m,) int32 particles within reach of a mesh patch
    #                                         + skin/2 at the last build, increasing, padded with
    #                                         C; None: the mesh stage evaluates all C particles
    max_mesh: jax.Array | None = None      # int32 scalar: most such particles seen (for sizing)
    max_class: jax.Array | None = None     # (2, B) int32: most pairs seen in a step per polyhedron
    #                                         size class (row 0) and left for its full SAT (row 1),
    #                                         for sizing StepConfig.pair_capacity / sat_capacity;
    #                                         None: no size classes

    @property
    def config(self):
        return self.nbrs.config


def _radii(params, state):
    return params.shapes.radius[state.shape_id]


def neighbor_skin(scene) -> float:
    """The Verlet skin [m] of a scene's neighbour list: ``scene.neighbor_skin``, or a fifth of
    the largest bounding radius."""
    if scene.neighbor_skin is not None:
        return float(scene.neighbor_skin)
    # a fifth of the largest radius: rebuilds every ~0.1 r_max of motion, small K growth
    return 0.2 * max(s.radius for s in scene.all_shapes)


def allocate_pairs(scene, params, state, *, max_neighbors=None, cell_capacity=None,
                   capacity_multiplier: float = 1.5, active_capacity="auto", wall_capacity="auto",
                   candidate_capacity="auto", cell_size=None, separation_cache: bool | None = None,
                   mesh_capacity="auto", at_least=None) -> PairState:
    """Host side: size and build the first neighbour list for ``state``.

    Args:
      max_neighbors, cell_capacity: neighbour-list sizes (default: measured, x multiplier).
      active_capacity: length M of the compacted list of candidate pairs whose bounding
        spheres overlap, the only pairs the narrow phase evaluates; "auto": the larger of
        N/4 (N alive particles), 8 and ``capacity_multiplier`` x the current count (at most C K); None: evaluate all
        C K candidates (no compaction).  Overflow sets ``CONTACT_OVERFLOW`` (the runner
        re-allocates and re-runs the chunk).
      candidate_capacity: length L of the list's real pairs compacted at each build
        (``PairState.candidates``: the step's per-pair work and the pair history run over
        these L, not over the C x K table); "auto": the larger of N and
        ``capacity_multiplier`` x the list's pairs now; None (and always without an active
        capacity): C K.  Overflow sets ``CANDIDATE_OVERFLOW`` (the runner re-allocates and
        re-runs the chunk).
      wall_capacity: length M_w of the particle-plane list rebuilt with the neighbour list
        (entries within reach of a plane + skin/2); "auto": the larger of N/8, 8 and
        ``capacity_multiplier`` x the current count; None: the wall stage selects its
        entries itself every step.  Overflow sets ``WALL_LIST_OVERFLOW``.
      mesh_capacity: length M_m of the list of particles within reach of a mesh patch
        (+ skin/2), rebuilt with the neighbour list; the mesh stage evaluates only those;
        "auto": the larger of N/8, 8 and ``capacity_multiplier`` x the current count; None
        (and with moving walls): every particle every step.  Overflow sets
        ``MESH_LIST_OVERFLOW``.
      cell_size: the grid's cell [m] (``neighbors.allocate``); None: the largest pair reach
        2 r_max + skin (a 3 x 3 x 3 stencil).  Half of it (5 x 5 x 5), sized for the state,
        took 0.85x the rebuild time of the run's full-reach list on the 160-particle breaking
        charge and 1.32x on the 40-particle one (docs/benchmarks.md (d), (e)): not a default.
      separation_cache: carry the pairs' proven separations (``PairState.gap``,
        :mod:`jaxbreak.step.pairs`), so that a polyhedron pair is tested again only once the
        two bodies may have moved that far; None: where polyhedron pairs are tested by size
        class (the fast SAT of a scene of parents and fragments), which is where it is used.
      at_least: a neighbour-list configuration whose ``K`` and cell capacities the measured
        ones are raised to, where its grid is the same (``neighbors.reallocate``'s rule).
    """
    radius = np.asarray(_radii(params, state))
    lo, hi = (None, None) if scene.domain is None else scene.domain
    radii = [s.radius for s in scene.all_shapes]
    skin = neighbor_skin(scene)
    nbrs = nb.allocate(np.asarray(state.position), radius, np.asarray(state.alive), skin=skin,
                       half=True, capacity_multiplier=capacity_multiplier, box_lower=lo, box_upper=hi,
                       max_radius=max(radii), cell_size=cell_size,
                       max_neighbors=max_neighbors, cell_capacity=cell_capacity,
                       split_radius=split_radius_for(radii), at_least=at_least)
    C, K = nbrs.idx.shape
    count = lambda: int(jnp.sum(_bounding_overlap(nbrs.idx, state.position, jnp.asarray(radius), state.alive)))
    n_real = int(jnp.sum(nbrs.idx < C))
    # floors follow the live particles, not the capacity: spare slots change nothing
    n_live = max(int(np.sum(np.asarray(state.alive))), 1)
    # and at least 8 entries: a small scene whose particles come together (a landing charge)
    # then does not re-run its first chunk for a list of one or two entries (a compile each)
    active_capacity = resolve_capacity(active_capacity, "active_capacity", lambda: max(
        math.ceil(n_live / 4), math.ceil(capacity_multiplier * count()), _MIN_LIST))
    candidate_capacity = resolve_capacity(candidate_capacity, "candidate_capacity", lambda: max(
        n_live, math.ceil(capacity_multiplier * n_real), 1))
    L = C * K if candidate_capacity is None or active_capacity is None else min(candidate_capacity, C * K)
    # a capacity given too small sets the bit: the step must not run on a cut list
    candidates, n_real, bit = _candidate_list(nbrs.idx, L)
    nbrs = dataclasses.replace(nbrs, error=nbrs.error | bit)
    slots = None if active_capacity is None else jnp.full((min(active_capacity, L),), L, jnp.int32)
    P = len([w for w in scene.walls if w.kind == "plane"]) if scene.effects.walls else 0
    reach = lambda: int(jnp.sum(plane_reach(params.walls, state.position, radius, state.alive,
                                            0.5 * nbrs.config.skin)))
    # validated even without planes: a bad option is an error, not ignored
    wall_capacity = resolve_capacity(wall_capacity, "wall_capacity", lambda: max(
        math.ceil(n_live / 8), math.ceil(capacity_multiplier * reach()), _MIN_LIST) if P else None)
    Q = params.walls.n_patches if scene.effects.walls and params.walls is not None else 0
    near_mesh = lambda: int(jnp.sum(mesh_reach(params.walls, state.position, radius, state.alive,
                                               0.5 * nbrs.config.skin)))
    mesh_capacity = resolve_capacity(mesh_capacity, "mesh_capacity", lambda: max(
        math.ceil(n_live / 8), math.ceil(capacity_multiplier * near_mesh()), _MIN_LIST) if Q else None)
    if params.walls is not None and params.walls.moving:
        # a list selected at a build would miss a wall that moved since: with moving walls
        # the plane and mesh stages evaluate their entries every step
        wall_capacity = mesh_capacity = None
    wall_slots = None if not (P and wall_capacity) else jnp.full((min(wall_capacity, C * P),), C * P, jnp.int32)
    mesh_slots = None if not (Q and mesh_capacity) else jnp.full((min(mesh_capacity, C),), C, jnp.int32)
    buckets = scene._pair_buckets()[0]
    if separation_cache is None:
        separation_cache = buckets is not None
    if separation_cache not in (True, False):
        raise ValueError(f"separation_cache must be True, False or None, got {separation_cache!r}")
    pstate = PairState(nbrs=nbrs, candidates=candidates, max_candidates=n_real,
                       spring=jnp.zeros((L, 3), state.dtype),
                       active_slots=slots, max_active=jnp.zeros((), jnp.int32),
                       wall_slots=wall_slots, max_wall=jnp.zeros((), jnp.int32),
                       mesh_slots=mesh_slots, max_mesh=None if mesh_slots is None else jnp.zeros((), jnp.int32),
                       gap=jnp.zeros((L,), state.dtype) if separation_cache else None,
                       seen_key=jnp.asarray(state.key) if separation_cache else None,
                       max_class=None if buckets is None else jnp.zeros((2, len(buckets)), jnp.int32))
    return _build_wall_list(params, pstate, state.position, jnp.asarray(radius), state.alive)


def split_radius_for(radii) -> float | None:
    """The split radius of the two-level neighbour grid (:func:`jaxbreak.broadphase.
    neighbors._build_split`) for a scene whose shapes have these bounding radii [m]: the
    largest at most half the largest (fragments beside their parents: a fine cell of at
    most ~half the coarse one, ~1/8 of its stencil); None when no shape is that small
    (one grid: a monodisperse or nearly monodisperse scene gains nothing)."""
    radii = np.asarray(radii, np.float64)
    small = radii[radii <= 0.5 * radii.max()] if radii.size else radii
    return float(small.max()) if small.size else None


def _compacted(mask, capacity: int, bit):
    """``(slots (capacity,), count, bit)``: :func:`~jaxbreak.core.compaction.compact_mask` of
    ``mask`` (R, K), and the int32 overflow ``bit`` if more than ``capacity`` entries were
    True (some were dropped), else 0."""
    slots, count = compact_mask(mask, capacity)
    return slots, count, jnp.where(count > capacity, bit, 0).astype(jnp.int32)


def _candidate_list(idx, capacity: int):
    """``(candidates (L,), count, bit)``: the flat entries ``i K + k`` of the real pairs of a
    list ``idx`` (C, K), increasing, padded with C K, how many there are, and the int32
    ``CANDIDATE_OVERFLOW`` bit if that is more than L (some were dropped), else 0."""
    return _compacted(idx < idx.shape[0], capacity, ErrorCode.CANDIDATE_OVERFLOW)


def _build_wall_list(params, pstate: PairState, position, radius, alive) -> PairState:
    """Re-select the particle-plane entries and the particles near a mesh patch (at a
    neighbour-list build)."""
    # entries that can touch before the next build: no particle moves more than skin/2
    # between builds, and the walls do not move (lists are off with moving walls)
    margin = 0.5 * pstate.nbrs.config.skin
    error = pstate.nbrs.error
    if pstate.wall_slots is not None:
        slots, count, bit = _compacted(plane_reach(params.walls, position, radius, alive, margin),
                                       pstate.wall_slots.shape[0], ErrorCode.WALL_LIST_OVERFLOW)
        pstate = dataclasses.replace(pstate, wall_slots=slots, max_wall=jnp.maximum(pstate.max_wall, count))
        error = error | bit
    if pstate.mesh_slots is not None:
        slots, count, bit = _compacted(mesh_reach(params.walls, position, radius, alive, margin)[:, None],
                                       pstate.mesh_slots.shape[0], ErrorCode.MESH_LIST_OVERFLOW)
        pstate = dataclasses.replace(pstate, mesh_slots=slots, max_mesh=jnp.maximum(pstate.max_mesh, count))
        error = error | bit
    return dataclasses.replace(pstate, nbrs=dataclasses.replace(pstate.nbrs, error=error))


def list_sizes(pstate: PairState) -> dict:
    """The sizes of a pair state's lists, as :func:`allocate_pairs`' keywords (a size None:
    the list is not in use): ``max_neighbors`` K, ``cell_capacity`` (a tuple a grid level, None
    for a dense list), ``active_capacity``, ``candidate_capacity``, ``wall_capacity``,
    ``mesh_capacity``."""
    cfg = pstate.nbrs.config
    return {"max_neighbors": cfg.max_neighbors,
            "cell_capacity": cfg.cell_capacities if cfg.method == "cell" else None,
            "active_capacity": None if pstate.active_slots is None else pstate.active_slots.shape[0],
            "candidate_capacity": pstate.candidates.shape[0],
            "wall_capacity": None if pstate.wall_slots is None else pstate.wall_slots.shape[0],
            "mesh_capacity": None if pstate.mesh_slots is None else pstate.mesh_slots.shape[0]}


def larger_sizes(a: dict, b: dict) -> dict:
    """Size by size the larger of two :func:`list_sizes` (a size None in one: the other's;
    cell capacities of grids with different levels: ``a``'s)."""
    def larger(x, y):
        if x is None or y is None:
            return x if y is None else y
        if isinstance(x, tuple):
            return tuple(max(u, v) for u, v in zip(x, y)) if len(x) == len(y) else x
        return max(x, y)

    return {key: larger(a.get(key), b.get(key)) for key in [*a, *(k for k in b if k not in a)]}


def reallocate_pairs(scene, params, state, old: PairState, start: PairState | None = None,
                     end_state=None, *, with_end_list: bool = False):
    """After an overflow: twice the capacity that overflowed (neighbour list and cells, the
    active-pair list or the wall list), the others kept at least as large as in ``old``.

    ``state``/``start``: the chunk's first state and pairs (the chunk is re-run from them):
    the list is built on ``state`` and ``start``'s springs (the contact history) are moved
    into it.  ``end_state``: the state at the overflowed chunk's end; the neighbour-list
    sizes measured there are used too, so a list that keeps growing (a charge breaking into
    fragments) is re-allocated once, not doubled chunk after chunk (each size a compile);
    so are the active-pair and wall lists (a truncated list hid how many they need).
    ``with_end_list``: return ``(pairs, end_list)``, ``end_list`` the complete list built on
    ``end_state`` (None if not built), for sizing what depends on it (the pair classes)."""
    cfg = old.nbrs.config
    err = int(old.nbrs.error)
    grow_list = bool(err & (nb.OVERFLOW_BITS & ~(ErrorCode.CONTACT_OVERFLOW | ErrorCode.WALL_LIST_OVERFLOW
                                                 | ErrorCode.MESH_LIST_OVERFLOW)))
    # double only what overflowed (a full cell also truncates the row counts, so K is then
    # taken from the end state's measurement below, not doubled blindly: doubling both made a
    # breaking charge's rows 2.4x longer than needed)
    other = bool(err & nb.RADIUS_OVERFLOW)
    k = (2 if err & nb.NEIGHBOR_OVERFLOW or other else 1) * cfg.max_neighbors
    factor = 2 if err & nb.CELL_OVERFLOW or other else 1
    cells = tuple(factor * c for c in cfg.cell_capacities) if cfg.method == "cell" else None

    def grown(slots, seen, bit):
        if slots is None:
            return None
        m = slots.shape[0]
        return max(2 * m if err & bit else m, int(seen))

    ahead = None
    active = grown(old.active_slots, old.max_active, ErrorCode.CONTACT_OVERFLOW)
    # C K (None) where every entry is evaluated; else the candidate list, grown as the others
    candidates = None if old.active_slots is None else grown(old.candidates, old.max_candidates,
                                                             ErrorCode.CANDIDATE_OVERFLOW)
    wall = grown(old.wall_slots, old.max_wall, ErrorCode.WALL_LIST_OVERFLOW)
    mesh = grown(old.mesh_slots, old.max_mesh, ErrorCode.MESH_LIST_OVERFLOW)
    # the active-pair list too: a truncated one hid what the size classes need (they count
    # only the pairs it held), and the re-run overflowed them next (a 40-particle charge)
    if (grow_list or err & ErrorCode.CONTACT_OVERFLOW) and end_state is not None:
        # the sizes the end state needs (x the allocation's multiplier): a better guess than 2x
        ahead = allocate_pairs(scene, params, end_state, max_neighbors=None,
                               active_capacity="auto" if active is not None else None,
                               wall_capacity="auto" if wall is not None else None,
                               mesh_capacity="auto" if mesh is not None else None, separation_cache=False)
        # raised to the end state's sizes, those in use only (a dense list keeps no cells,
        # an every-entry evaluation no candidate list)
        mine = {"max_neighbors": k, "cell_capacity": cells, "active_capacity": active,
                "candidate_capacity": candidates, "wall_capacity": wall, "mesh_capacity": mesh}
        raised = larger_sizes(mine, list_sizes(ahead))
        k, cells, active, candidates, wall, mesh = (None if mine[key] is None else raised[key] for key in mine)
    # a dense list that grew into a cell list (more slots): no cell capacity to grow, so the
    # start state's own measurement, raised to the end state's (fragments the start lacks:
    # an 8-particle charge re-ran its burst chunk once more for its fine cells otherwise)
    floor = ahead.nbrs.config if cells is None and ahead is not None and ahead.nbrs.config.method == "cell" else None
    if cells is not None and len(cells) == 1:
        cells = cells[0]
    new = allocate_pairs(scene, params, state, max_neighbors=k, cell_capacity=cells, active_capacity=active,
                         wall_capacity=wall, candidate_capacity=candidates, separation_cache=old.gap is not None,
                         mesh_capacity=mesh, at_least=floor)
    if start is not None:
        spring, gap = move_history(start, new.nbrs.idx, new.candidates)
        new = dataclasses.replace(new, spring=spring, gap=gap, seen_key=start.seen_key)
    return (new, ahead) if with_end_list else new


def shrink_if_slack(pstate: PairState, n_live: int, *, multiplier: float = 1.5) -> PairState | None:
    """Host: a shorter active-pair list and/or candidate list, each cut where it would be at
    most half as long sized for what the last chunk needed, else None (neither).  The new
    lengths are what :func:`allocate_pairs` gives on "auto": ``multiplier`` x the need
    (``max_active``, ``max_candidates``, counted since the chunk's start, and the
    candidates now), at least N/4 (and 8) and N (``n_live`` alive particles).

    For the flight after a burst: a breaking charge sizes its lists for the burst of new
    fragment pairs (the 160-particle charge: 104 940 active pairs and 221 615 candidates)
    and then needs far fewer as the fragments fly apart, while every step pays for the
    lists' length.  Exact: both lists hold their real entries first, in increasing order,
    then padding, so the cut drops padding only and every candidate keeps its history.
    One compile (with :func:`shrink_classes`, the same one); a list that grows again is
    grown as any other: re-allocated and the chunk re-run."""
    if pstate.active_slots is None:
        return None
    C, K = pstate.nbrs.idx.shape
    L, M = pstate.candidates.shape[0], pstate.active_slots.shape[0]
    n_live = max(int(n_live), 1)
    # candidates are counted at builds only (a chunk may have none); the active pairs every
    # step, so the last step's list is within max_active
    need_c = max(int(pstate.max_candidates), int(jnp.sum(pstate.candidates < C * K)))
    need_a = int(pstate.max_active)
    new_l = max(math.ceil(multiplier * need_c), n_live, 1)
    new_l = new_l if 2 * new_l <= L else L
    new_m = min(max(math.ceil(multiplier * need_a), math.ceil(n_live / 4), _MIN_LIST), new_l)
    new_m = new_m if 2 * new_m <= M or M > new_l else M   # never longer than the candidates
    if new_l == L and new_m == M:
        return None
    slots = pstate.active_slots[:new_m]
    return dataclasses.replace(
        pstate, candidates=pstate.candidates[:new_l], spring=pstate.spring[:new_l],
        gap=None if pstate.gap is None else pstate.gap[:new_l],
        active_slots=jnp.where(slots >= L, new_l, slots).astype(slots.dtype))


def shrink_classes(cfg, pstate: PairState, n_live: int, *, multiplier: float = 1.25):
    """Host: ``cfg`` with shorter polyhedron size-class lists (``pair_capacity``,
    ``sat_capacity``) where ``multiplier`` x the most pairs a class had in a step of the
    last chunk (``PairState.max_class``), in a size bucket, is at most half its capacity;
    None where no class would be cut.  Sized as :func:`pair_capacities_for` sizes them
    (floors N/16 and N/64 for ``n_live`` alive particles, quarter-octave buckets), from
    what the step counted instead of one state.  For the same flight after a burst as
    :func:`shrink_if_slack`: the 160-particle charge's classes were sized for 32 768 and
    16 384 pairs and later held a few hundred, while each step pays for their length
    (25 -> 15 ms a step).  A class list holds its pairs first, then padding: the cut drops
    padding only (the same contacts; forces to rounding, as XLA may sum arrays of another
    length in another order)."""
    sized = peak_class_capacities(cfg, pstate, n_live, multiplier=multiplier)
    if sized is None:
        return None
    cut = lambda new, old: tuple(n if 2 * n <= o else o for n, o in zip(new, old))
    pair = cut(sized[0], cfg.pair_capacity)
    sat = None if cfg.sat_capacity is None else tuple(min(a, b) for a, b in zip(cut(sized[1], cfg.sat_capacity), pair))
    if pair == tuple(cfg.pair_capacity) and sat == (None if cfg.sat_capacity is None else tuple(cfg.sat_capacity)):
        return None
    return dataclasses.replace(cfg, pair_capacity=pair, sat_capacity=sat)


#: the shortest "auto" active-pair and particle-plane lists (entries; capped at their tables)
_MIN_LIST = 8


def peak_class_capacities(cfg, pstate: PairState, n_live: int, *, multiplier: float = 1.5):
    """Host: ``(pair_capacity, sat_capacity)`` sized as :func:`pair_capacities_for` sizes
    them, from the most pairs each class (and its full SAT) had in one step of the chunk
    (``PairState.max_class``) instead of the chunk's end: after an overflow, what the re-run
    needs at the burst's peak (fragments have flown apart by the chunk's end, so sizing from
    the end alone re-ran a breaking chunk once per doubling).  A class that overflowed
    counted all its pairs; its full-SAT count then covers only the pairs its list held (a
    lower bound).  None without the counts."""
    if pstate is None or pstate.max_class is None or cfg.pair_capacity is None:
        return None
    most = np.asarray(pstate.max_class).reshape(-1, 2, len(cfg.pair_buckets)).max(0)
    n_live = max(int(n_live), 1)
    return (_class_capacities(most[0], n_live, 16, multiplier),
            None if cfg.sat_capacity is None else _class_capacities(most[1], n_live, 64, multiplier))


def chunk_start(pstate: PairState | None) -> PairState | None:
    """``pstate`` with its 'most seen' counters at zero: what a chunk needs is then what
    it counted (the runner keeps the run's maxima)."""
    if pstate is None:
        return None
    zero = jnp.zeros((), jnp.int32)
    return dataclasses.replace(pstate, max_active=zero, max_candidates=zero, max_wall=zero,
                               max_mesh=None if pstate.max_mesh is None else zero,
                               max_class=None if pstate.max_class is None else jnp.zeros_like(pstate.max_class))


def overflowed(pstate: PairState):
    return nb.did_overflow(pstate.nbrs)


def move_springs(spring, old_idx, old_candidates, entries, new_idx, new_candidates):
    """The springs of a list moved to the same pairs of a new list; pairs not in the new
    list are dropped (they were not touching: the new list holds every pair within reach).

    ``spring`` (L, d): one per candidate of the old list ``old_idx`` (C, K), whose
    candidates (flat entries, :func:`_candidate_list`) are ``old_candidates`` (L,);
    ``entries`` (M,): the candidates that can hold a spring (the active pairs evaluated at
    the last step; the others are zero), or None for all L; ``new_idx`` (C, K'), any width,
    and its candidates ``new_candidates`` (L',).  Returns (L', d).  A pair sits in the same
    row (its owner's, :func:`~jaxbreak.broadphase.neighbors.owner_row`) of both lists, so
    each spring is looked up in its own row of the new list (M K' compares, not C K K')
    and then in the new candidates, which increase (a binary search).  Any per-pair payload
    moves the same way (the separation cache: :func:`move_history`).
    """
    C, K = old_idx.shape
    K_new = new_idx.shape[1]
    L, L_new = old_candidates.shape[0], new_candidates.shape[0]
    if entries is None:
        entries = jnp.arange(L, dtype=jnp.int32)
    e = jnp.minimum(entries, L - 1)
    flat = old_candidates[e]
    live = (entries < L) & (flat < C * K)
    f = jnp.minimum(flat, C * K - 1)
    i = f // K
    j = old_idx.reshape(-1)[f]
    hit = new_idx[i] == j[:, None]                                              # (M, K')
    dest = i.astype(jnp.int32) * K_new + jnp.argmax(hit, axis=1).astype(jnp.int32)
    at = jnp.minimum(jnp.searchsorted(new_candidates, dest).astype(jnp.int32), L_new - 1)
    found = live & (j < C) & jnp.any(hit, axis=1) & (new_candidates[at] == dest)
    d = spring.shape[1:]
    return jnp.zeros((L_new,) + d, spring.dtype).at[jnp.where(found, at, L_new)].set(spring[e], mode="drop")


def move_history(pstate: "PairState", new_idx, new_candidates):
    """``(spring, gap)``: the pair history of ``pstate`` (tangential springs and, with a
    separation cache, the proven gaps; else None) moved to the list ``new_idx`` (C, K')
    with candidates ``new_candidates`` in one pass (:func:`move_springs`)."""
    move = functools.partial(move_springs, old_idx=pstate.nbrs.idx, old_candidates=pstate.candidates,
                             entries=pstate.active_slots, new_idx=new_idx, new_candidates=new_candidates)
    if pstate.gap is None:
        return move(pstate.spring), None
    moved = move(jnp.concatenate([pstate.spring, pstate.gap[:, None].astype(pstate.spring.dtype)], axis=-1))
    return moved[:, :3], moved[:, 3].astype(pstate.gap.dtype)


def _bounding_overlap(idx, position, bounding_radius, alive):
    """(C, K) bool: list entries whose partner is alive and whose bounding spheres overlap."""
    C = idx.shape[0]
    i = jnp.broadcast_to(jnp.arange(C, dtype=jnp.int32)[:, None], idx.shape)
    return _spheres_overlap(i, idx, position, bounding_radius, alive)


def _spheres_overlap(i, j, position, bounding_radius, alive):
    """Pairs ``i``, ``j`` (any shape, C = none) both alive with overlapping bounding spheres."""
    C = position.shape[0]
    take = lambda x, k: pad_row(x)[k]
    d = take(position, j) - take(position, i)
    dist2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    reach = take(bounding_radius, i) + take(bounding_radius, j)
    return (i < C) & (j < C) & take(alive, i) & take(alive, j) & (dist2 < reach * reach)


def candidate_pairs(pstate: "PairState"):
    """``(i, j)`` (L,) each: the rows and partners of the candidates (C where padding)."""
    idx = pstate.nbrs.idx
    C, K = idx.shape
    cand = pstate.candidates
    real = cand < C * K
    f = jnp.minimum(cand, C * K - 1)
    return jnp.where(real, f // K, C).astype(jnp.int32), jnp.where(real, idx.reshape(-1)[f], C)


def pair_entries(pstate: "PairState", position, bounding_radius, alive):
    """The candidate pairs the narrow phase evaluates: ``(i, j, entry, count)`` (E,) each.

    With an active-pair capacity (``pstate.active_slots``), only candidates whose bounding
    spheres overlap (the only ones that can touch) are kept, compacted to that static
    length and padded with i = j = C, entry = L; else all L candidates.  ``entry`` is the
    candidate's position in ``pstate.candidates``, which addresses the pair history
    (``spring``, ``gap``: (L, ...)).
    """
    i, j = candidate_pairs(pstate)
    L = i.shape[0]
    if pstate.active_slots is None:
        return i, j, jnp.arange(L, dtype=jnp.int32), jnp.zeros((), jnp.int32)
    entry, count = compact_mask(_spheres_overlap(i, j, position, bounding_radius, alive)[:, None],
                                pstate.active_slots.shape[0])
    live = entry < L
    e = jnp.minimum(entry, L - 1)
    C = position.shape[0]
    return jnp.where(live, i[e], C), jnp.where(live, j[e], C), entry, count


def broad_phase(cfg, params, state, geo, pstate: PairState) -> PairState:
    """Rebuild the neighbour list if a particle moved more than skin/2 or ``alive``
    changed; on a rebuild, compact its candidates, move the pair history to them and
    re-select the particle-plane entries."""
    nbrs = nb.maybe_update(pstate.nbrs, state.position, geo.radius, state.alive)

    def rebuilt():
        candidates, count, bit = _candidate_list(nbrs.idx, pstate.candidates.shape[0])
        spring, gap = move_history(pstate, nbrs.idx, candidates)
        new = dataclasses.replace(pstate, nbrs=dataclasses.replace(nbrs, error=nbrs.error | bit),
                                  candidates=candidates, max_candidates=jnp.maximum(pstate.max_candidates, count),
                                  spring=spring, gap=gap)
        return _build_wall_list(params, new, state.position, geo.radius, state.alive)

    return jax.lax.cond(nbrs.build_count != pstate.nbrs.build_count, rebuilt,
                        lambda: dataclasses.replace(pstate, nbrs=nbrs))




def wall_capacity_for(cfg, params, state, *, multiplier: float = 1.5, bucket: int | None = None) -> int | None:
    """Host: a capacity for the per-step particle-plane list of ``state`` (scenes without
    a neighbour list).

    The larger of N/8 (N alive particles; spare slots change nothing) and ``multiplier`` x
    the entries within two bounding radii of a plane (those that can reach it soon), at most
    None when the scene has no planes.  Not capped at C x P: the list's length must not
    depend on the number of slots (a growing run equals a run with spare slots).
    The step raises ``WALL_OVERFLOW`` when more entries are in reach; the runner then
    doubles the capacity and re-runs the chunk.
    """
    if not (cfg.effects.walls and cfg.n_planes) or state.capacity == 0:
        return None
    shape_id = np.asarray(state.shape_id)
    alive = np.asarray(state.alive)
    if bucket is not None:   # the particles of one vertex bucket (StepConfig.vertex_buckets)
        alive = alive & (np.asarray(params.shapes.vertex_bucket)[shape_id] == bucket)
    radius = np.asarray(params.shapes.radius)[shape_id]
    near = int(_entries_near_planes(params.walls, state.position, radius, alive))   # within 2 r
    n_live = int(alive.sum())
    return int(max(math.ceil(n_live / 8), math.ceil(multiplier * near), 1))


@jax.jit
def _entries_near_planes(walls, position, radius, alive):
    """The particle-plane entries within two bounding radii (jitted: one compile per shape,
    not one per eager operation)."""
    return jnp.sum(plane_reach(walls, position, radius, alive, radius))


@functools.partial(jax.jit, static_argnames=("buckets",))
def _pair_tests(features, pair_bucket, sid, rot, pos, i, j, buckets):
    """(centre line separates, class, facing faces separate) of pairs ``i``, ``j`` (E,):
    the step's tests, jitted (eager JAX would compile every operation for every new E)."""
    sep = centre_line_separated(features["support_bound"], sid[i], sid[j], rot[i], rot[j], pos[i], pos[j])
    cls = jnp.maximum(pair_bucket[sid[i]], pair_bucket[sid[j]])
    facing = jnp.zeros(i.shape, bool)
    for b, (nv, nf) in enumerate(buckets):   # as the step does: each class cut to its own size
        facing = jnp.where(cls == b, facing_faces_separated(features, sid[i], sid[j], rot[i], rot[j], pos[i], pos[j],
                                                            nv), facing)
    return sep, cls, facing


def _class_pairs(cfg, params, state, pstate: PairState):
    """Host: (class, facing-faces separated) (E,) numpy arrays of the polyhedron pairs the
    step evaluates now: bounding spheres overlapping, no separation in the cache (if the
    list has one), not separated along the centre line."""
    from jaxbreak.world.state import capacity_bucket

    shapes = params.shapes
    sid = state.shape_id
    ci, cj = candidate_pairs(pstate)
    sphere = pad_row(shapes.is_sphere[sid])
    over = _spheres_overlap(ci, cj, state.position, shapes.radius[sid], state.alive) & ~sphere[ci] & ~sphere[cj]
    if pstate.gap is not None:   # pairs whose separation is proven are not tested (step.pairs)
        over = over & (pstate.gap <= 0)
    sel = np.flatnonzero(np.asarray(over))
    n = len(sel)
    size = capacity_bucket(max(n, 1), minimum=256)          # few distinct lengths: few compiles
    i = np.zeros(size, np.int32)
    j = np.zeros(size, np.int32)
    i[:n], j[:n] = np.asarray(ci)[sel], np.asarray(cj)[sel]
    sep, cls, facing = (np.asarray(x)[:n] for x in _pair_tests(
        shapes.features, shapes.pair_bucket, sid, quat.to_matrix(state.orientation), state.position,
        jnp.asarray(i), jnp.asarray(j), tuple(map(tuple, cfg.pair_buckets))))
    return cls[~sep], facing[~sep]


def pair_capacities_for(cfg, params, state, pstate: PairState, *, multiplier: float = 1.25):
    """Host: ``(pair_capacity, sat_capacity)``, the capacities of the polyhedron-pair size
    classes (``cfg.pair_buckets``) for ``state`` and its list, from one pass over its pairs.

    ``pair_capacity`` (``StepConfig.pair_capacity``): per class, the larger of N/16 (N alive
    particles; spare slots change nothing), 8 and ``multiplier`` x its pairs whose bounding
    spheres overlap now and that their centre line does not separate (what the step
    evaluates); ``sat_capacity``: the same for the pairs of each class that the facing faces
    do not separate either (at least N/64), the full SAT's list.  Each in a size bucket (few
    distinct compiled steps).  ``(None, None)`` without pair classes.  Replicates (a leading
    batch axis): one capacity per class for the whole batch, the largest of the members.
    The step raises ``PAIR_BUCKET_OVERFLOW`` / ``SAT_OVERFLOW`` when a class has more; the
    runner grows and re-runs."""
    if cfg.pair_buckets is None or pstate is None:
        return None, None

    if state.position.ndim == 3:
        members = [pair_capacities_for(cfg, params, jax.tree_util.tree_map(lambda x: x[r], state),
                                       jax.tree_util.tree_map(lambda x: x[r], pstate), multiplier=multiplier)
                   for r in range(state.position.shape[0])]
        return tuple(tuple(max(c) for c in zip(*[m[k] for m in members])) for k in (0, 1))
    cls, facing = _class_pairs(cfg, params, state, pstate)
    n_live = int(jnp.sum(state.alive))
    B = len(cfg.pair_buckets)
    counts = lambda classes: np.bincount(classes, minlength=B)[:B]
    return (_class_capacities(counts(cls), n_live, 16, multiplier),
            _class_capacities(counts(cls[~facing]), n_live, 64, multiplier))


def _class_capacities(counts, n_live: int, share: int, multiplier: float) -> tuple:
    """Per size class: ``multiplier`` x its pairs, at least N/``share`` (N alive particles:
    spare slots change nothing) and 8, in a quarter-octave size bucket (a class's pairs cost
    V_b F_b each, more than a rare re-compile)."""
    from jaxbreak.world.state import capacity_bucket

    floor = math.ceil(int(n_live) / share)
    return tuple(capacity_bucket(max(math.ceil(multiplier * int(c)), floor, 8), minimum=8, steps=4) for c in counts)


def pair_capacity_for(cfg, params, state, pstate: PairState, *, multiplier: float = 1.25,
                      narrow: bool = False) -> tuple | None:
    """Host: one of :func:`pair_capacities_for`'s two: the candidates' list, or with
    ``narrow`` the full SAT's list.  None without pair classes."""
    return pair_capacities_for(cfg, params, state, pstate, multiplier=multiplier)[1 if narrow else 0]


def resize_pairs(pstate: PairState, capacity: int, n_planes: int) -> PairState:
    """The same lists for a state resized to ``capacity`` slots (host; see
    :func:`jaxbreak.world.state.resize_state`): rows appended empty (or cut, if empty),
    sentinels moved from C to the new capacity, flat list entries re-addressed
    (``n_planes``: the scene's plane count P of the wall list's ``i P + p`` entries).

    Exact: the partners, springs, build references and rebuild count are kept, so the run
    continues as if the lists had been allocated at the new capacity from the start.
    """
    nbrs = pstate.nbrs
    C, K = nbrs.idx.shape
    capacity = int(capacity)
    if capacity == C:
        return pstate
    if capacity < C and bool(jnp.any(nbrs.idx[capacity:] < C)):
        raise ValueError(f"capacity {capacity} would cut rows of the neighbour list that hold pairs")

    def rows(x, fill):
        if capacity < C:
            return x[:capacity]
        pad = jnp.broadcast_to(jnp.asarray(fill, x.dtype), (capacity - C,) + x.shape[1:])
        return jnp.concatenate([x, pad], 0)

    def partners(idx):
        return rows(jnp.where(idx >= C, capacity, idx), capacity)

    def flat(slots, width):
        return None if slots is None else jnp.where(slots >= C * width, capacity * width, slots)

    new_nbrs = dataclasses.replace(
        nbrs, idx=partners(nbrs.idx), ref_positions=rows(nbrs.ref_positions, 0), ref_radii=rows(nbrs.ref_radii, 0),
        ref_alive=rows(nbrs.ref_alive, False), config=nb.config_with_capacity(nbrs.config, capacity))
    # candidates i K + k keep their addresses (only the padding moves); the history and the
    # active list are per candidate, so they stay as they are
    return dataclasses.replace(
        pstate, nbrs=new_nbrs, candidates=flat(pstate.candidates, K), wall_slots=flat(pstate.wall_slots, n_planes),
        mesh_slots=flat(pstate.mesh_slots, 1),
        seen_key=None if pstate.seen_key is None else rows(pstate.seen_key, 0))
