"""The fixed-capacity particle state and its sticky error bits.

The state holds ``C`` slots (a static Python int); ``alive`` masks the used ones.  Breakage
fills dead slots with fragments, so C must leave room for them.  Errors found under jit set
:class:`~jaxbreak.core.errors.ErrorCode` bits in ``errors`` that stay set (sticky); the
runner checks them between chunks and raises or re-runs (see :mod:`jaxbreak.runner`).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.core import quaternion as quat
from jaxbreak.core.validation import SLOT_BYTES, check_memory, finite_number

__all__ = ["ParticleState", "make_state", "random_orientations", "resize_state", "live_extent", "capacity_bucket",
           "SLOT_FIELDS"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ParticleState:
    """State of C particle slots (SI units, world frame unless stated).

    Attributes:
      position: (C, 3) centroid [m].
      velocity: (C, 3) [m/s].
      orientation: (C, 4) unit quaternion body -> world (w, x, y, z).
      angular_velocity: (C, 3) world frame [rad/s].
      mass: (C,) [kg];  inertia: (C, 3) principal moments (body frame) [kg m^2].
      shape_id, material_id: (C,) int32 indices into the scene's shape and material tables.
      alive: (C,) bool.
      level: (C,) int32 breakage level L (1 for initial particles, paper §4).
      cf_prev2, cf_prev1, max_cf: (C,) CF(t-2), CF(t-1), maxCF [N] (paper Eq. 4).
      breakage_timer: (C,) int32 steps until the replacement is evaluated (paper §5.2).
      compressive_force: (C,) CF of the last step [N] = sum of the normal-force magnitudes
        acting on the particle (walls and particles).
      key: (C, 2) uint32 per-particle PRNG key data; fragments derive theirs from the
        parent's, so random draws do not depend on slot order or padding.
      wall_spring: (C, W, 3) tangential spring per particle-wall pair [m].
      step: () int32;  time: () [s];  errors: () int32 sticky :class:`ErrorCode` bits.
      breakage_events: () int32 number of particle replacements so far.
      slots_needed: () int32 the most slots breakage (or a feed) has asked for when it ran
        out of free slots (0: never); the runner grows the capacity to fit it and re-runs the chunk.
      flow: :class:`~jaxbreak.world.flow.FlowState` feed/outlet accounting, or None (scenes
        without a feed or outlet).
      impacts: :class:`~jaxbreak.world.flow.ImpactState` wall-impact statistics, or None.
    """

    position: jax.Array
    velocity: jax.Array
    orientation: jax.Array
    angular_velocity: jax.Array
    mass: jax.Array
    inertia: jax.Array
    shape_id: jax.Array
    material_id: jax.Array
    alive: jax.Array
    level: jax.Array
    cf_prev2: jax.Array
    cf_prev1: jax.Array
    max_cf: jax.Array
    breakage_timer: jax.Array
    compressive_force: jax.Array
    key: jax.Array
    wall_spring: jax.Array
    step: jax.Array
    time: jax.Array
    errors: jax.Array
    breakage_events: jax.Array
    slots_needed: jax.Array
    flow: object = None
    impacts: object = None

    @property
    def capacity(self) -> int:
        return self.position.shape[-2]

    @property
    def dtype(self):
        return self.position.dtype

    def replace(self, **changes) -> "ParticleState":
        return dataclasses.replace(self, **changes)


def _as_array(value, shape, name, dtype=np.float64):
    arr = np.asarray(value, dtype)
    if arr.shape != shape:
        try:
            arr = np.broadcast_to(arr, shape).copy()
        except ValueError:
            raise ValueError(f"{name} must have shape {shape} (or broadcast to it), got {np.shape(value)}") from None
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


#: default bound of :func:`make_state`'s start overlap check (fraction of the smaller radius)
MAX_INITIAL_OVERLAP = 0.5


def check_initial_overlap(position, volume, limit: float = MAX_INITIAL_OVERLAP) -> None:
    """A ValueError naming the pair if two particles start overlapped by more than ``limit``
    times the smaller volume-equivalent radius (such a start makes them fly apart at
    unphysical speeds)."""
    from scipy.spatial import cKDTree

    limit = finite_number(limit, "max_initial_overlap")
    if limit < 0:
        raise ValueError(f"max_initial_overlap must be >= 0, got {limit!r}")
    pos = np.asarray(position, np.float64)
    if len(pos) < 2:
        return
    r = np.cbrt(3.0 * np.asarray(volume, np.float64) / (4.0 * np.pi))
    pairs = cKDTree(pos).query_pairs(2.0 * float(r.max()), output_type="ndarray")
    if len(pairs) == 0:
        return
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(pos[i] - pos[j], axis=1)
    ratio = (r[i] + r[j] - d) / np.minimum(r[i], r[j])
    k = int(np.argmax(ratio))
    if ratio[k] > limit:
        raise ValueError(
            f"position: particles {int(i[k])} and {int(j[k])} start overlapped by {100 * ratio[k]:.0f} % of the "
            f"smaller radius ({int(np.sum(ratio > limit))} pair(s) above max_initial_overlap = {limit:g}); "
            "move them apart or pass max_initial_overlap=None")


def make_state(*, capacity: int, shapes, densities: Sequence[float], position, shape_id,
               material_id=0, velocity=0.0, orientation=None, angular_velocity=0.0, n_walls: int = 0,
               seed: int = 0, dtype="float32", max_initial_overlap: float | None = MAX_INITIAL_OVERLAP) -> ParticleState:
    """Build a state on the host.

    Args:
      capacity: number of slots C (>= number of particles; leave room for fragments).
      shapes: the scene's list of :class:`~jaxbreak.shapes.ShapeTemplate` (ids index it).
      densities: material densities [kg/m^3] (ids index it).
      position: (N, 3) [m]; shape_id, material_id: (N,) ints or scalars.
      velocity, angular_velocity: (N, 3) or broadcastable; orientation (N, 4) (default identity).
      n_walls: number of walls W (for the per-wall tangential springs).
      seed: root of the per-particle keys.
      max_initial_overlap: the largest overlap two particles may start with, as a fraction
        of the smaller one's volume-equivalent radius (None: no check).
    Raises:
      ValueError: N > capacity, NaN input, unknown shape or material ids, bad quaternions.
    """
    pos = np.asarray(position, np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"position must be an (N, 3) array, got shape {pos.shape}")
    n = pos.shape[0]
    if int(capacity) != capacity or capacity < 1:
        raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
    if n > capacity:
        raise ValueError(f"capacity ({capacity}) is below the particle count ({n})")
    check_memory(f"capacity {int(capacity)}", int(capacity), bytes_per_slot=SLOT_BYTES + 24 * int(n_walls))
    pos = _as_array(pos, (n, 3), "position")
    vel = _as_array(velocity, (n, 3), "velocity")
    omega = _as_array(angular_velocity, (n, 3), "angular_velocity")
    if orientation is None:
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    else:
        q = _as_array(orientation, (n, 4), "orientation")
        norms = np.linalg.norm(q, axis=1)
        if np.any(np.abs(norms - 1) > 1e-6):
            raise ValueError("orientation must hold unit quaternions (w, x, y, z)")
        q = q / norms[:, None]
    sid = np.asarray(np.broadcast_to(shape_id, (n,)))
    mid = np.asarray(np.broadcast_to(material_id, (n,)))
    if not (np.issubdtype(sid.dtype, np.integer) and np.issubdtype(mid.dtype, np.integer)):
        raise ValueError("shape_id and material_id must be integers")
    if n and (sid.min() < 0 or sid.max() >= len(shapes)):
        raise ValueError(f"shape_id must be in [0, {len(shapes)}), got values in [{sid.min()}, {sid.max()}]")
    if n and (mid.min() < 0 or mid.max() >= len(densities)):
        raise ValueError(f"material_id must be in [0, {len(densities)}), got values in [{mid.min()}, {mid.max()}]")
    dens = np.asarray(densities, np.float64)
    vol = np.array([shapes[s].volume for s in sid])
    if max_initial_overlap is not None:
        check_initial_overlap(pos, vol, max_initial_overlap)
    inertia = np.array([shapes[s].inertia_per_density for s in sid]).reshape(n, 3) * dens[mid][:, None]

    def pad(a, fill=0):
        out = np.full((capacity,) + a.shape[1:], fill, dtype=a.dtype)
        out[:n] = a
        return out

    f = jnp.dtype(dtype)
    # Key of particle i = fold_in(run key, i): independent of the capacity and of padding.
    root = jax.random.key(seed)
    keys = jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(root, i)))(jnp.arange(capacity))
    idle_q = np.tile([1.0, 0.0, 0.0, 0.0], (capacity, 1))
    idle_q[:n] = q
    return ParticleState(
        position=jnp.asarray(pad(pos), f),
        velocity=jnp.asarray(pad(vel), f),
        orientation=jnp.asarray(idle_q, f),
        angular_velocity=jnp.asarray(pad(omega), f),
        mass=jnp.asarray(pad(vol * dens[mid], 1.0), f),   # dead slots: harmless unit mass
        inertia=jnp.asarray(pad(inertia, 1.0), f),
        shape_id=jnp.asarray(pad(sid.astype(np.int32)), jnp.int32),
        material_id=jnp.asarray(pad(mid.astype(np.int32)), jnp.int32),
        alive=jnp.asarray(pad(np.ones(n, bool), False)),
        level=jnp.asarray(pad(np.ones(n, np.int32)), jnp.int32),
        cf_prev2=jnp.zeros(capacity, f), cf_prev1=jnp.zeros(capacity, f), max_cf=jnp.zeros(capacity, f),
        breakage_timer=jnp.zeros(capacity, jnp.int32),
        compressive_force=jnp.zeros(capacity, f),
        key=keys,
        wall_spring=jnp.zeros((capacity, max(int(n_walls), 0), 3), f),
        step=jnp.zeros((), jnp.int32), time=jnp.zeros((), f), errors=jnp.zeros((), jnp.int32),
        breakage_events=jnp.zeros((), jnp.int32), slots_needed=jnp.zeros((), jnp.int32),
    )


def random_orientations(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4) uniform random unit quaternions (host)."""
    return quat.random_np(np.random.default_rng(seed), n)


# ------------------------------------------------------------------------------ capacity

#: Per-slot fields (leading axis: the slot; after a batch axis under vmap); the others
#: (step, time, errors, breakage_events, slots_needed) are per state.
SLOT_FIELDS = ("position", "velocity", "orientation", "angular_velocity", "mass", "inertia", "shape_id",
               "material_id", "alive", "level", "cf_prev2", "cf_prev1", "max_cf", "breakage_timer",
               "compressive_force", "key", "wall_spring")

#: What a dead slot holds (every stage masks dead slots, so only finiteness matters):
#: unit mass and inertia, the identity orientation, zeros elsewhere.
_DEAD = {"mass": 1.0, "inertia": 1.0, "orientation": (1.0, 0.0, 0.0, 0.0)}


def capacity_bucket(n: int, *, minimum: int = 16, steps: int = 1) -> int:
    """The size bucket for ``n`` slots: the next power of two >= max(n, minimum), so that a
    growing scene compiles its step for only a few capacities; with ``steps`` > 1 (a power
    of two), the next of ``steps`` equal steps per octave (4: ..., 1024, 1280, 1536, 1792,
    2048, ...), for lists whose cost is worth more than a compile."""
    n = max(int(n), int(minimum), 1)
    top = 1 << (n - 1).bit_length()
    if steps <= 1 or top < 2 * steps:
        return top
    grain = top // (2 * steps)
    return -(-n // grain) * grain


def live_extent(state: ParticleState) -> int:
    """Host: one past the highest alive slot over a (possibly batched) state (0 if none)."""
    alive = np.asarray(state.alive).reshape(-1, state.alive.shape[-1]).any(axis=0)
    idx = np.flatnonzero(alive)
    return int(idx[-1]) + 1 if idx.size else 0


def resize_state(state: ParticleState, capacity: int) -> ParticleState:
    """The same particles in ``capacity`` slots: dead slots appended, or dead slots cut from
    the end (host; works on batched states, slot axis = the last-but-``k`` axis of each field).

    Exact both ways: slots below ``capacity`` keep their values bit for bit, so a run on the
    resized state equals the run on the original one (every stage masks dead slots, and
    breakage fills the lowest free slots first).  Cutting an alive slot is a ValueError.
    """
    capacity = int(capacity)
    C = state.capacity
    if capacity < 1:
        raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
    if capacity == C:
        return state
    if capacity < C and live_extent(state) > capacity:
        raise ValueError(f"capacity {capacity} would cut alive particles (highest alive slot "
                         f"{live_extent(state) - 1})")
    batch = state.position.ndim - 2
    changes = {}
    for name in SLOT_FIELDS:
        x = getattr(state, name)
        if capacity < C:
            changes[name] = x[(slice(None),) * batch + (slice(0, capacity),)]
            continue
        shape = x.shape[:batch] + (capacity - C,) + x.shape[batch + 1:]
        fill = _DEAD.get(name, 0)
        pad = jnp.broadcast_to(jnp.asarray(fill, x.dtype), shape)
        changes[name] = jnp.concatenate([x, pad], axis=batch)
    if state.impacts is not None:
        from jaxbreak.world.flow import resize_impacts

        changes["impacts"] = resize_impacts(state.impacts, capacity, batch)
    return state.replace(**changes)
