"""One big scene across devices: a spatial domain decomposition of the step (``shard_map``).

The scene's box is cut into sub-domains along one or two axes (``split=(D,)`` or
``(D1, D2)``; the cuts at quantiles of the particles' coordinates, so every device owns about
as many particles).  Device ``d`` holds, in a fixed-capacity state of its own:

* the particles it **owns** (their centroid in its sub-domain at the chunk's start), and
* **ghosts**: copies of the particles other devices own whose centroid lies within the halo
  width ``h = 2 r_max + 2 delta`` of its sub-domain (``r_max`` the largest bounding radius,
  ``delta`` the halo margin: the most any particle may move within a chunk).

Every step each device runs the ordinary step (:func:`jaxbreak.step.make_step`: walls,
neighbour list, pairs, integration) on its owned particles and ghosts, then the ghosts are
refreshed from their owners (one ``all_to_all`` of the halo particles' kinematics, through
fixed-capacity send/receive tables).  An owned particle's result is exact: every particle
that can touch it within the chunk is present (it started within 2 r_max + 2 delta of it),
with its owner's state; a ghost's own result (it misses its partners outside the halo) is
thrown away by the refresh.  A pair of an owned particle and a ghost is computed on both
devices from the same inputs in the same roles, so both sides keep the same spring.

Between chunks (``chunk_steps``) the host gathers the owned particles and their pairs'
springs (keyed by the global slots of the two particles), cuts the sub-domains again from the
particles' new positions (load balance) and re-distributes them: particles **migrate** to the
device whose sub-domain they are in, with their wall springs and their pair springs.  Nothing
is lost silently:

* a particle that moved farther than ``delta`` within a chunk sets ``HALO_OVERFLOW`` (checked
  every step on every owned particle): the chunk is re-run from its start with ``delta``
  doubled (a partner may have been missing);
* every contact list of every device is sized on the host and grows on overflow as in
  :func:`jaxbreak.runner.simulate` (all devices share one size: one program); the chunk is
  re-run;
* the local capacities (slots, halo tables) are sized on the host for the chunk's exact
  membership, so migration cannot overflow.

Local slots keep the global slots' order and parity, so each pair sits in the same row of
its half neighbour list (:func:`jaxbreak.broadphase.neighbors.owner_row`) and is computed in
the same roles (A, B) as in the one-device run: the results equal that run to rounding
(the forces on a particle are summed in another order).

Breakage: a device breaks only its own particles (a ghost's compressive force misses its
partners elsewhere: ``make_step``'s ``breakable``); fragments are owned by their parent's
device and their motion is counted from their birth.  The halo is then 3 r_max + 3 delta
(a fragment reaches up to r_max beyond its parent's centre), and a chunk ends early, on
every device, after a step in which a particle broke that another device holds as a ghost
(its fragments may touch that device's particles) or a fragment of this chunk broke again;
the host re-distributes the fragments with their new global slots (the lowest free ones;
the global state grows when none are left).

Not built (a ``ValueError`` says so): feed and outlet (particles entering and leaving),
wall-impact statistics, per-step records; replicates (a batched state: see
:mod:`jaxbreak.core.devices`).  Test: ``tests/runner/test_domains.py``; design and figures:
``docs/parallel.md``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxbreak.broadphase.contact_lists import (allocate_pairs, chunk_start, larger_sizes, list_sizes, neighbor_skin,
                                               pair_capacities_for)
from jaxbreak.broadphase.neighbors import OVERFLOW_BITS
from jaxbreak.core.devices import batch_compiler_options, visible_devices
from jaxbreak.core.errors import NONFINITE, WARNING, ErrorCode, describe_errors
from jaxbreak.runner import SimulationError, cached_executable, grown_step_config, size_class_needs
from jaxbreak.step import make_step
from jaxbreak.world.scene import Scene, SceneParams
from jaxbreak.world.state import _DEAD, SLOT_FIELDS, ParticleState, capacity_bucket

__all__ = ["SPACE_AXIS", "Decomposition", "DomainResult", "decompose", "simulate_domains"]

#: the mesh axis name of the sub-domains
SPACE_AXIS = "space"
_SCALARS = ("step", "time", "errors", "breakage_events", "slots_needed")


@dataclasses.dataclass(frozen=True)
class Decomposition:
    """Host: which device holds which particles for one chunk (D devices, C local slots,
    H halo entries per device pair).

    Attributes:
      cuts: the sub-domain boundaries: ``(axis, (D1 - 1,) cuts)`` and, with two axes,
        ``(axis_b, (D1, D2 - 1) cuts)`` [m].
      lower, upper: (D, 3) each device's sub-domain (infinite on the outer sides) [m].
      owner: (N,) int the owning device of every global slot (-1: dead).
      local: (D, C) int the global slot in each local slot (N: padding, a dead slot).
      owned: (D, C) bool the local slots a device owns.
      send: (D, D, H) int32 ``send[o, e]``: the local slots of device o sent to device e each
        step (C: padding); recv: (D, D, H) int32 ``recv[e, o]``: where device e puts them.
      halo: the halo width h [m].
    """

    cuts: tuple
    lower: np.ndarray
    upper: np.ndarray
    owner: np.ndarray
    local: np.ndarray
    owned: np.ndarray
    send: np.ndarray
    recv: np.ndarray
    halo: float

    @property
    def n_owned(self) -> np.ndarray:
        return self.owned.sum(axis=1)

    @property
    def n_ghosts(self) -> np.ndarray:
        return (self.local < len(self.owner)).sum(axis=1) - self.n_owned


def _split_shape(split, n_devices: int) -> tuple:
    if split is None:
        return (n_devices,)
    try:
        shape = tuple(int(s) for s in split)
    except (TypeError, ValueError):
        raise ValueError(f"split must be (D,) or (D1, D2) sub-domains per axis, got {split!r}") from None
    if not 1 <= len(shape) <= 2 or min(shape) < 1 or any(s != t for s, t in zip(shape, split)):
        raise ValueError(f"split must be (D,) or (D1, D2) positive integers, got {split!r}")
    if math.prod(shape) != n_devices:
        raise ValueError(f"split {shape} makes {math.prod(shape)} sub-domains for {n_devices} devices")
    return shape


def _parity_slots(gids: np.ndarray) -> np.ndarray:
    """Local slots for the increasing global slots ``gids``: increasing, each of its global
    slot's parity (the half list's owner row, min or max by the parity of i + j, then picks
    the same particle), at most 2 len(gids)."""
    if len(gids) == 0:
        return np.zeros(0, np.int64)
    step = np.where(np.diff(gids) % 2 == 1, 1, 2)
    return gids[0] % 2 + np.concatenate([[0], np.cumsum(step)])


def widest_axes(position, n: int) -> tuple:
    """The ``n`` axes of the largest extents of ``position`` ((M, 3) [m], the alive
    particles), largest first (ties: the lower axis)."""
    p = np.asarray(position, np.float64)
    extent = p.max(axis=0) - p.min(axis=0) if len(p) else np.zeros(3)
    return tuple(int(a) for a in np.argsort(-extent, kind="stable")[:n])


def decompose(position, alive, shape: tuple, halo: float, *, axes=None, capacity: int = 0,
              halo_capacity: int = 0) -> Decomposition:
    """Host: cut the particles into ``shape`` sub-domains and choose each device's ghosts.

    Args:
      position: (N, 3) [m]; alive: (N,) bool (global slots).
      shape: ``(D,)`` or ``(D1, D2)`` sub-domains along ``axes`` (default: the axes of the
        largest extents of the alive particles, largest first).
      halo: the halo width h [m]: a particle within h of a sub-domain (Euclidean distance of
        its centroid to the box) is a ghost there.
      capacity, halo_capacity: the least local slots C and halo entries H (the previous
        chunk's, so that the compiled program is kept while it fits).
    """
    pos = np.asarray(position, np.float64)
    alive = np.asarray(alive, bool)
    N = len(pos)
    D = math.prod(shape)
    gid = np.flatnonzero(alive)
    p = pos[gid]
    if axes is None:
        axes = widest_axes(p, len(shape))
    lower = np.full((D, 3), -np.inf)
    upper = np.full((D, 3), np.inf)
    owner_of = np.zeros(len(gid), np.int64)
    a = axes[0]
    cuts_a = np.quantile(p[:, a], np.arange(1, shape[0]) / shape[0]) if len(p) else np.zeros(shape[0] - 1)
    slab = np.searchsorted(cuts_a, p[:, a], side="right")
    edges_a = np.concatenate([[-np.inf], cuts_a, [np.inf]])
    cuts = [(a, cuts_a)]
    inner = []
    for s in range(shape[0]):
        rows = np.flatnonzero(slab == s)
        if len(shape) == 1:
            sub, edges_b = np.zeros(len(rows), np.int64), None
        else:
            b = axes[1]
            q = p[rows, b]
            cuts_b = np.quantile(q, np.arange(1, shape[1]) / shape[1]) if len(q) else np.zeros(shape[1] - 1)
            inner.append(cuts_b)
            sub = np.searchsorted(cuts_b, q, side="right")
            edges_b = np.concatenate([[-np.inf], cuts_b, [np.inf]])
        owner_of[rows] = s * (shape[1] if len(shape) == 2 else 1) + sub
        for t in range(shape[1] if len(shape) == 2 else 1):
            d = s * (shape[1] if len(shape) == 2 else 1) + t
            lower[d, a], upper[d, a] = edges_a[s], edges_a[s + 1]
            if edges_b is not None:
                lower[d, axes[1]], upper[d, axes[1]] = edges_b[t], edges_b[t + 1]
    if len(shape) == 2:
        cuts.append((axes[1], np.asarray(inner)))
    # distance of every centroid to every sub-domain (0 inside)
    gap = np.maximum(lower[None] - p[:, None], 0) + np.maximum(p[:, None] - upper[None], 0)
    near = np.sqrt(np.sum(gap * gap, axis=-1)) <= halo            # (n, D)
    member = near.copy()
    member[np.arange(len(gid)), owner_of] = True
    slots = [None] * D
    sizes = []
    for d in range(D):
        rows = np.flatnonzero(member[:, d])            # increasing rows = increasing gids
        slots[d] = (rows, _parity_slots(gid[rows]))
        sizes.append(int(slots[d][1][-1]) + 1 if len(rows) else 0)
    # room for the next chunks' memberships (a new size is a new program)
    C = max(capacity_bucket(math.ceil(1.25 * max(sizes)) + 1, minimum=16, steps=2), int(capacity))
    local = np.full((D, C), N, np.int64)
    owned = np.zeros((D, C), bool)
    where = np.full((D, len(gid)), -1, np.int64)       # local slot of row r on device d
    for d, (rows, s) in enumerate(slots):
        local[d, s] = gid[rows]
        owned[d, s] = owner_of[rows] == d
        where[d, rows] = s
    counts = [[np.flatnonzero(member[:, e] & (owner_of == o) & (o != e)) for e in range(D)] for o in range(D)]
    H = max(capacity_bucket(math.ceil(1.25 * max([len(r) for c in counts for r in c] + [1])), minimum=8, steps=2),
            int(halo_capacity))
    send = np.full((D, D, H), C, np.int32)
    recv = np.full((D, D, H), C, np.int32)
    for o in range(D):
        for e in range(D):
            rows = counts[o][e]
            send[o, e, :len(rows)] = where[o, rows]
            recv[e, o, :len(rows)] = where[e, rows]
    owner = np.full(N, -1, np.int64)
    owner[gid] = owner_of
    return Decomposition(cuts=tuple(cuts), lower=lower, upper=upper, owner=owner, local=local, owned=owned,
                         send=send, recv=recv, halo=float(halo))


@dataclasses.dataclass
class DomainResult:
    """What :func:`simulate_domains` returns.

    Attributes:
      state: the final state in the input's global slots.
      n_steps: steps run;  devices: devices used;  split: sub-domains per axis.
      chunks: accepted chunks;  halo_reruns, list_reruns: chunks re-run for a wider halo or
        for grown contact lists.
      migrations: particles whose owner changed between chunks, summed over the run.
      owned, ghosts: (chunks, D) particles owned by and ghosts on each device per chunk.
      capacity, halo_capacity: the last local slots C and halo entries H;
      halo_margin: the last delta [m].
      timings: ``compile_s``, ``run_s``, ``host_s`` [s] and ``compiles``.
    """

    state: ParticleState
    n_steps: int
    devices: int
    split: tuple
    chunks: int
    halo_reruns: int
    list_reruns: int
    migrations: int
    owned: np.ndarray
    ghosts: np.ndarray
    capacity: int
    halo_capacity: int
    halo_margin: float
    timings: dict


def _local_states(G: dict, scalars: dict, dec: Decomposition):
    """The D local states (numpy, stacked on a leading axis) gathered from the global slot
    fields ``G`` (each with one dead row appended at index N)."""
    fields = {name: G[name][dec.local] for name in SLOT_FIELDS}
    D = dec.local.shape[0]
    fields.update({k: np.repeat(np.asarray(v)[None], D, axis=0) for k, v in scalars.items()})
    return fields


def _state(fields: dict, d: int | None = None) -> ParticleState:
    pick = (lambda x: x) if d is None else (lambda x: x[d])
    return ParticleState(**{k: jnp.asarray(pick(v)) for k, v in fields.items()})


def _pair_keys(pairs, gid_of_slot, n_global: int):
    """(L,) int64 keys ``gid_row * N + gid_partner`` of a pair state's candidates (-1 where
    padding) and the (L,) local rows."""
    idx = np.asarray(pairs.nbrs.idx)
    C, K = idx.shape
    cand = np.asarray(pairs.candidates)
    real = cand < C * K
    flat = np.minimum(cand, C * K - 1)
    row = np.where(real, flat // K, C)
    partner = np.where(real, idx.reshape(-1)[flat], C)
    ok = (row < C) & (partner < C)
    g = np.append(gid_of_slot, n_global)
    keys = np.where(ok, g[np.minimum(row, C)] * n_global + g[np.minimum(partner, C)], -1)
    return keys, row


def _allocate_all(scene, params, states, floors: dict):
    """One pair state per device, all of the same sizes (one program): ``floors`` (the sizes
    the run has used so far), or where none are given yet or a list built on them is already
    full, the largest each device measures ("auto", with its margin), in size buckets."""
    bucket = lambda v: capacity_bucket(v, minimum=8, steps=2)

    def build(sizes):
        explicit = {k: (v[0] if isinstance(v, tuple) and len(v) == 1 else v) for k, v in sizes.items()}
        pairs = [allocate_pairs(scene, params, s, separation_cache=False, **explicit) for s in states]
        if len({p.nbrs.config for p in pairs}) != 1:
            raise RuntimeError("internal: the sub-domains' neighbour lists differ in their static configuration")
        return pairs

    if floors:
        pairs = build(floors)
        if not any(int(p.nbrs.error) & OVERFLOW_BITS for p in pairs):
            return pairs, floors
    sizes = dict(floors)
    for s in states:
        sizes = larger_sizes(sizes, list_sizes(allocate_pairs(scene, params, s, separation_cache=False)))
    # in size buckets, kept by the next chunks: a few programs per run, not one a chunk
    sizes = {k: None if v is None else tuple(map(bucket, v)) if isinstance(v, tuple) else bucket(v)
             for k, v in sizes.items()}
    return build(sizes), sizes


#: The slot fields a ghost takes from its owner every step: those that enter an owned
#: particle's contact forces and change within a chunk.  The rest are the owner's at the
#: chunk's start and cannot change there for a ghost: mass, inertia, shape, material, alive,
#: level and key change only when a particle breaks, and a ghost's break ends the chunk on
#: every device (``stop``); its history (CF, maxCF, timer) and wall springs act only on the
#: ghost itself, whose motion the next refresh overwrites, and it never breaks here.
GHOST_FIELDS = ("position", "velocity", "orientation", "angular_velocity")


@functools.lru_cache(maxsize=16)
def _domain_chunk(cfg, n: int, devices: tuple):
    """The jitted chunk: ``n`` steps of every sub-domain, ghosts refreshed after each."""
    step = make_step(cfg)
    mesh = Mesh(np.asarray(devices), (SPACE_AXIS,))
    D = len(devices)

    def refresh(state, send, recv):
        """Ghosts take their owners' :data:`GHOST_FIELDS` (all of the state's float dtype),
        packed into one (C, 13) buffer: one all_to_all a step (a collective costs more than
        its bytes on CPU devices)."""
        fields = [getattr(state, name) for name in GHOST_FIELDS]
        if len({x.dtype for x in fields}) != 1:
            raise TypeError(f"internal: the ghost fields {GHOST_FIELDS} must share one dtype, got "
                            f"{[str(x.dtype) for x in fields]}")
        widths = [math.prod(x.shape[1:]) for x in fields]
        packed = jnp.concatenate([x.reshape(x.shape[0], -1) for x in fields], axis=1)     # (C, 13)
        buf = jnp.take(packed, send.reshape(-1), axis=0, mode="fill", fill_value=0).reshape(D, -1, packed.shape[1])
        got = jax.lax.all_to_all(buf, SPACE_AXIS, 0, 0, tiled=True).reshape(-1, packed.shape[1])
        packed = packed.at[recv.reshape(-1)].set(got, mode="drop")
        cols = np.cumsum([0] + widths)
        return state.replace(**{name: packed[:, a:b].reshape(x.shape)
                                for name, x, a, b in zip(GHOST_FIELDS, fields, cols[:-1], cols[1:])})

    def local(params, state, pairs, send, recv, owned, sent, margin):
        state, pairs, send, recv, owned, sent = jax.tree_util.tree_map(lambda x: x[0],
                                                                       (state, pairs, send, recv, owned, sent))
        breakage = cfg.effects.breakage

        def advance(carry):
            state, pairs, owned, start, born, stop = carry
            alive0, level0 = state.alive, state.level
            # ghosts never break here: their compressive force misses their partners elsewhere
            state, pairs, _ = step(params, state, pairs, breakable=owned if breakage else None)
            if breakage:
                # fragments: the parent's slot (fragment 0, level + 1) and the free slots filled
                new = state.alive & (~alive0 | (state.level != level0))
                parent = alive0 & (state.level != level0)
                # a parent that other devices hold as a ghost, or a fragment of this chunk:
                # its fragments may reach another sub-domain or lie outside the halo, so every
                # device stops after this step and the host re-distributes them
                stop = jax.lax.pmax(jnp.any(parent & (sent | born)).astype(jnp.int32), SPACE_AXIS) > 0
                owned, born = owned | new, born | new
                start = jnp.where(new[:, None], state.position, start)   # moves counted from birth
            state = refresh(state, send, recv)
            moved = state.position - start
            far = jnp.any(owned & state.alive & (jnp.sum(moved * moved, axis=-1) > margin * margin))
            state = state.replace(errors=state.errors | jnp.where(far, ErrorCode.HALO_OVERFLOW, 0).astype(jnp.int32))
            return state, pairs, owned, start, born, stop

        def body(carry, _):
            if breakage:   # after a stop the remaining steps of the chunk do nothing
                return jax.lax.cond(carry[-1], lambda c: c, advance, carry), None
            return advance(carry), None

        carry = (state, pairs, owned, state.position, jnp.zeros_like(owned), jnp.zeros((), bool))
        (state, pairs, owned, _, born, _), _ = jax.lax.scan(body, carry, None, length=n)
        return jax.tree_util.tree_map(lambda x: x[None], (state, pairs, owned, born))

    spec = PartitionSpec(SPACE_AXIS)
    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(PartitionSpec(), spec, spec, spec, spec, spec, spec,
                                                             PartitionSpec()),
                                 out_specs=(spec, spec, spec, spec), check_vma=False))


def _check_scene(scene: Scene, state: ParticleState):
    e = scene.effects
    if state.position.ndim != 2:
        raise ValueError("simulate_domains runs one state; replicates (a batched state) are sharded by "
                         "jaxbreak.simulate(..., devices=N)")
    if not e.particle_contact:
        raise ValueError("simulate_domains needs a scene with particle contacts (effects.particle_contact); "
                         "without them particles are independent: shard replicates instead")
    for flag in ("feed", "outlet", "impacts"):
        if getattr(e, flag):
            raise ValueError(f"simulate_domains does not support effects.{flag} yet (particles entering, leaving "
                             "or counted at walls); run this scene on one device")


def _springs_into(pairs, gids, n_global: int, keys, values):
    """``pairs`` with the springs of its candidates looked up by global slots in the sorted
    ``keys`` (row * N + partner) and ``values``; a pair stored the other way round (a
    fragment's pair whose roles changed with its global slot) takes the spring negated: the
    spring is B's displacement relative to A."""
    mine, _ = _pair_keys(pairs, gids, n_global)
    spring = np.zeros((len(mine), 3))
    if len(keys):
        a, b = np.divmod(np.maximum(mine, 0), n_global)
        for key, sign in ((mine, 1.0), (b * n_global + a, -1.0)):
            at = np.minimum(np.searchsorted(keys, key), len(keys) - 1)
            hit = (mine >= 0) & (keys[at] == key) & ~np.any(spring != 0, axis=1)
            spring[hit] = sign * values[at[hit]]
    return dataclasses.replace(pairs, spring=jnp.asarray(spring, pairs.spring.dtype))


def _springs_of(pairs, gids, owned, n_global: int):
    """(keys, springs) of the touching pairs whose row particle ``owned`` (C,) bool marks."""
    keys, row = _pair_keys(pairs, gids, n_global)
    spring = np.asarray(pairs.spring)
    keep = (keys >= 0) & np.append(owned, False)[np.minimum(row, len(owned))] & np.any(spring != 0, axis=1)
    return keys[keep], spring[keep]


def simulate_domains(scene: Scene, state: ParticleState, n_steps: int, *, devices: int | None = None,
                     split=None, axes=None, chunk_steps: int = 200, halo_margin: float | None = None,
                     params: SceneParams | None = None, throw: bool = True) -> DomainResult:
    """Run ``n_steps`` steps of ``scene`` from ``state`` decomposed over devices.

    Args:
      devices: the first this many visible devices (None: all).
      split: sub-domains per axis, ``(D,)`` or ``(D1, D2)`` with ``D1 D2`` devices (None:
        all along one axis).
      axes: the axes cut (default: those of the largest particle extents at the start, kept
        for the run).
      chunk_steps: steps between re-distributions (migration, load balance); each costs a
        host round trip.  With breakage a chunk also ends after a step in which a particle
        broke that another device holds as a ghost, or a fragment of the chunk broke again.
      halo_margin: delta [m], the most a particle may move within a chunk (the halo is
        2 r_max + 2 delta, with breakage 3 r_max + 3 delta: fragments reach up to r_max
        beyond their parent's centre); None: twice the farthest the fastest particle would
        go in a chunk under gravity, at least a twentieth of r_max.  Exceeded: the chunk
        re-runs with delta doubled.
      throw: raise :class:`~jaxbreak.runner.SimulationError` on an error bit (else stop and
        return the state with the bits set).
    Returns:
      :class:`DomainResult`; ``result.state`` has the input's slots, and with breakage more:
      fragments take the lowest free global slots (not the same as a one-device run's).
    """
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    if int(chunk_steps) != chunk_steps or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    if halo_margin is not None and not (isinstance(halo_margin, (int, float)) and math.isfinite(halo_margin)
                                        and halo_margin > 0):
        raise ValueError(f"halo_margin must be a positive length [m] (or None), got {halo_margin!r}")
    if axes is not None:
        axes = tuple(int(a) for a in axes)
        if len(set(axes)) != len(axes) or any(a not in (0, 1, 2) for a in axes):
            raise ValueError(f"axes must be distinct axes 0, 1 or 2, got {axes!r}")
    _check_scene(scene, state)
    devs = tuple(visible_devices(devices))
    shape = _split_shape(split, len(devs))
    if axes is not None and len(axes) != len(shape):
        raise ValueError(f"axes {axes} must name one axis per entry of split {shape}")
    params = scene.params() if params is None else params
    cfg = scene.step_config()
    breakage = scene.effects.breakage
    r_max = max(s.radius for s in scene.all_shapes)
    reach = 3 if breakage else 2     # halo = reach (r_max + delta)
    skin = neighbor_skin(scene)
    N = state.capacity
    dead = {name: np.full((1,) + getattr(state, name).shape[1:], _DEAD.get(name, 0), getattr(state, name).dtype)
            for name in SLOT_FIELDS}
    # the global slot fields, one dead row appended (index N: the local states' padding)
    G = {name: np.concatenate([np.asarray(getattr(state, name)), dead[name]]) for name in SLOT_FIELDS}
    scalars = {k: np.asarray(getattr(state, k)) for k in _SCALARS}
    if scalars["errors"] != 0:
        raise ValueError(f"state has error bits set: {describe_errors(int(scalars['errors']))}")
    alloc_scene, box = scene, None

    def grid_scene():
        """The lists' grid box: the scene's domain, else the particles' extent with room (one
        grid for every device and chunk: one program), grown when they leave it."""
        nonlocal alloc_scene, box
        if scene.domain is not None:
            return scene
        p = G["position"][:N][G["alive"][:N]]
        if len(p) and box is not None and np.all(p >= box[0]) and np.all(p <= box[1]):
            return alloc_scene
        lo, hi = (p.min(axis=0), p.max(axis=0)) if len(p) else (np.zeros(3), np.zeros(3))
        room = 0.25 * (hi - lo) + 2 * (2 * r_max + skin)
        box = (lo - room, hi + room)
        alloc_scene = dataclasses.replace(scene, domain=(tuple(box[0]), tuple(box[1])))
        return alloc_scene

    if halo_margin is None:
        v = np.linalg.norm(G["velocity"][:N][G["alive"][:N]], axis=-1)
        t = chunk_steps * cfg.dt
        g = float(np.linalg.norm(scene.gravity))
        halo_margin = max(2 * (float(v.max(initial=0.0)) * t + 0.5 * g * t * t), r_max / 20)
    margin = float(halo_margin)
    mesh = Mesh(np.asarray(devs), (SPACE_AXIS,))
    split_sharding = NamedSharding(mesh, PartitionSpec(SPACE_AXIS))
    params_placed = jax.device_put(params, NamedSharding(mesh, PartitionSpec()))
    spring_keys, spring_vals = np.zeros(0, np.int64), np.zeros((0, 3))
    floors: dict = {}
    C = H = 0
    timings = {"compile_s": 0.0, "run_s": 0.0, "compiles": 0}
    owned_log, ghost_log = [], []
    done = chunks = halo_reruns = list_reruns = migrations = 0
    last_owner = None
    D = len(devs)
    t_start = time.perf_counter()
    while done < n_steps:
        n = int(min(chunk_steps, n_steps - done))
        if axes is None:   # chosen once (the largest extents at the start): a cut that changed
            #                axis between chunks would move half the particles to other devices
            axes = widest_axes(G["position"][:N][G["alive"][:N]], len(shape))
        dec = decompose(G["position"][:N], G["alive"][:N], shape, reach * (r_max + margin), axes=axes,
                        capacity=C, halo_capacity=H)
        C, H = dec.local.shape[1], dec.send.shape[2]
        fields = _local_states(G, scalars, dec)
        states = [_state(fields, d) for d in range(D)]
        pairs, floors = _allocate_all(grid_scene(), params, states, floors)
        pairs = [chunk_start(_springs_into(p, dec.local[d], N, spring_keys, spring_vals)) for d, p in enumerate(pairs)]
        if cfg.pair_buckets is not None and cfg.pair_capacity is None:
            # polyhedron size classes: one capacity per class for every device (the largest)
            per = [pair_capacities_for(cfg, params, s, p) for s, p in zip(states, pairs)]
            cfg = dataclasses.replace(cfg, pair_capacity=tuple(map(max, zip(*[c[0] for c in per]))),
                                      sat_capacity=tuple(map(max, zip(*[c[1] for c in per]))))
        sent = np.zeros((D, C), bool)
        for d in range(D):
            sent[d, dec.send[d][dec.send[d] < C]] = True
        stacked_pairs = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *pairs)
        args = jax.device_put((_state(fields), stacked_pairs, dec.send, dec.recv, dec.owned, sent), split_sharding)
        args = (params_placed, *args, jnp.asarray(margin, G["position"].dtype))
        leaves, tree = jax.tree_util.tree_flatten(args)
        key = ("domains", cfg, n, devs, tree, tuple((x.shape, str(x.dtype)) for x in leaves))
        # kept in the runner's cache of compiled chunks (a later call of the same scene and
        # sizes reuses its program; runner.clear_compiled frees it near the map limit)
        exe = cached_executable(key, lambda: _domain_chunk(cfg, n, devs).lower(*args).compile(batch_compiler_options()),
                                timings, f"compiling the decomposed step ({D} sub-domains of {C} slots, chunks of "
                                         f"{n} steps) ...")
        t0 = time.perf_counter()
        out_state, out_pairs, out_owned, out_born = jax.block_until_ready(exe(*args))
        timings["run_s"] += time.perf_counter() - t0
        out = {k: np.asarray(getattr(out_state, k)) for k in SLOT_FIELDS + _SCALARS}
        out_pairs = jax.tree_util.tree_map(np.asarray, out_pairs)   # to the host once, sliced per device
        out_owned, out_born = np.asarray(out_owned), np.asarray(out_born)
        list_bits = int(np.bitwise_or.reduce(np.asarray(out_pairs.nbrs.error).reshape(-1)))
        bits = int(np.bitwise_or.reduce(out["errors"].reshape(-1))) | list_bits
        if bits & NONFINITE:
            if throw:
                raise SimulationError(f"step {int(out['step'].max())}: {describe_errors(bits & NONFINITE)}")
            # the last accepted state, with the bits that stopped the run
            scalars["errors"] = np.asarray(int(scalars["errors"]) | (bits & NONFINITE), scalars["errors"].dtype)
            break
        if bits & ErrorCode.HALO_OVERFLOW:
            # a particle went farther than delta: a partner may have been missing; wider halo
            margin *= 2
            halo_reruns += 1
            continue
        ends = lambda: [_state(out, d) for d in range(D)]
        end_pairs = lambda: [jax.tree_util.tree_map(lambda x: jnp.asarray(x[d]), out_pairs)
                             for d in range(D)]
        if list_bits & OVERFLOW_BITS:
            # grow every list that overflowed (and to what the chunk's end needs), re-run
            grown = {k: (tuple(2 * c for c in v) if isinstance(v, tuple) else 2 * v) if v is not None else None
                     for k, v in floors.items()}
            for s in ends():
                grown = larger_sizes(grown, list_sizes(allocate_pairs(grid_scene(), params, s, separation_cache=False)))
            floors = grown
            list_reruns += 1
            continue
        def needs():     # the size classes' (pair, sat) capacities: the largest any device needs
            per = [size_class_needs(cfg, params, s, p, p) for s, p in zip(ends(), end_pairs())]
            return tuple(tuple(map(max, zip(*[c[k] for c in per]))) for k in (0, 1))

        larger = grown_step_config(cfg, bits, needs)
        grew = larger is not None
        cfg = larger or cfg
        if bits & ErrorCode.SLOT_OVERFLOW:
            # a device's free slots ran out for fragments: more local slots
            C = capacity_bucket(max(2 * C, int(out["slots_needed"].max())), minimum=16, steps=2)
            grew = True
        if grew:
            list_reruns += 1
            continue
        # accepted: the owned particles and their pairs' springs back into the global slots;
        # fragments born in free local slots take the lowest free global slots
        gids = dec.local.copy()
        fresh = [np.flatnonzero(out_owned[d] & out_born[d] & (dec.local[d] == N)) for d in range(D)]
        n_new = sum(len(f) for f in fresh)
        free = np.flatnonzero(~G["alive"][:N])
        if n_new > len(free):     # the global state grows (dead slots appended)
            extra = capacity_bucket(N + n_new - len(free), minimum=16) - N
            G = {name: np.concatenate([G[name][:N]] + [dead[name]] * (extra + 1)) for name in SLOT_FIELDS}
            free = np.concatenate([free, np.arange(N, N + extra)])[:n_new]
            N += extra
        taken = iter(free[:n_new])
        for d in range(D):
            gids[d] = np.where(dec.local[d] == len(dec.owner), N, gids[d])   # padding: the (new) dead row
            for slot in fresh[d]:
                gids[d, slot] = next(taken)
        keys_all, vals_all = [], []
        for d in range(D):
            slots = np.flatnonzero(out_owned[d])
            for name in SLOT_FIELDS:
                G[name][gids[d, slots]] = out[name][d, slots]
            p = jax.tree_util.tree_map(lambda x: x[d], out_pairs)
            k, v = _springs_of(p, gids[d], out_owned[d], N)
            keys_all.append(k)
            vals_all.append(v)
        spring_keys = np.concatenate(keys_all)
        order = np.argsort(spring_keys)
        spring_keys, spring_vals = spring_keys[order], np.concatenate(vals_all)[order]
        start = scalars
        scalars = {"step": out["step"][0], "time": out["time"][0], "errors": np.bitwise_or.reduce(out["errors"]),
                   # each device counted the events of its own particles
                   "breakage_events": start["breakage_events"] + np.sum(out["breakage_events"] -
                                                                        start["breakage_events"]),
                   "slots_needed": out["slots_needed"].max()}
        scalars = {k: np.asarray(v, getattr(state, k).dtype) for k, v in scalars.items()}
        if last_owner is not None:
            m = min(len(last_owner), len(dec.owner))
            both = (last_owner[:m] >= 0) & (dec.owner[:m] >= 0)
            migrations += int(np.sum(last_owner[:m][both] != dec.owner[:m][both]))
        last_owner = dec.owner
        owned_log.append(dec.n_owned)
        ghost_log.append(dec.n_ghosts)
        done += int(scalars["step"] - start["step"])
        chunks += 1
        if int(scalars["errors"]) & ~WARNING and throw:
            raise SimulationError(f"step {int(scalars['step'])}: {describe_errors(int(scalars['errors']))}")
    final = ParticleState(**{name: jnp.asarray(G[name][:N]) for name in SLOT_FIELDS},
                          **{k: jnp.asarray(v, getattr(state, k).dtype) for k, v in scalars.items()})
    timings["host_s"] = max(time.perf_counter() - t_start - timings["compile_s"] - timings["run_s"], 0.0)
    return DomainResult(state=final, n_steps=done, devices=D, split=shape, chunks=chunks,
                        halo_reruns=halo_reruns, list_reruns=list_reruns, migrations=migrations,
                        owned=np.asarray(owned_log), ghosts=np.asarray(ghost_log), capacity=C, halo_capacity=H,
                        halo_margin=margin, timings=timings)
