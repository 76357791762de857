"""The feed and outlet stages (see :mod:`jaxbreak.world.flow` for what they do).

Both run after the integration (and after breakage): the outlet removes the particles
whose centre is in the outlet box, then the feed inserts at most one particle into the
lowest free slot.  Neither depends on the number of slots: a clear-region test is a
reduction over the alive particles, the slot is the lowest free one, and the inserted
particle's draws come from the feed's key and its index k, so a run that grows its slot
window equals a run that had enough slots from the start.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbreak.core import quaternion as quat
from jaxbreak.core.errors import ErrorCode
from jaxbreak.world.state import ParticleState

__all__ = ["outlet_stage", "feed_stage", "feed_key", "FEED_KEY_SALT"]

_replace = dataclasses.replace

#: folded into the run's seed for the feed's keys (apart from the initial particles' keys
#: fold_in(key(seed), slot))
FEED_KEY_SALT = 0x7EED0000


def feed_key(seed: int):
    return jax.random.fold_in(jax.random.key(int(seed)), FEED_KEY_SALT)


def outlet_stage(cfg, params, state: ParticleState) -> ParticleState:
    """Remove the alive particles whose centre lies in the outlet box; count them per shape."""
    lo = jnp.asarray(cfg.outlet[0], state.dtype)
    hi = jnp.asarray(cfg.outlet[1], state.dtype)
    inside = state.alive & jnp.all((state.position >= lo) & (state.position <= hi), axis=-1)
    S = state.flow.out_count.shape[0]
    out = state.flow.out_count + jnp.zeros(S, jnp.int32).at[state.shape_id].add(inside.astype(jnp.int32))
    return state.replace(alive=state.alive & ~inside, flow=_replace(state.flow, out_count=out))


def _uniform_quaternion(key, dtype):
    """A uniformly distributed unit quaternion (Shoemake)."""
    u1, u2, u3 = jax.random.uniform(key, (3,), dtype)
    a, b = jnp.sqrt(1 - u1), jnp.sqrt(u1)
    t2, t3 = 2 * jnp.pi * u2, 2 * jnp.pi * u3
    return jnp.stack([b * jnp.cos(t3), a * jnp.sin(t2), a * jnp.cos(t2), b * jnp.sin(t3)])


def feed_stage(cfg, params, state: ParticleState) -> ParticleState:
    """Insert the next particle of the feed if it is due and the region is clear (one per
    step at most; ``FeedConfig`` is ``cfg.feed``)."""
    fc = cfg.feed
    f = state.dtype
    flow = state.flow
    C = state.capacity
    shapes = params.shapes
    ids = jnp.asarray(fc.shape_ids, jnp.int32)
    rho = params.pairs.density[fc.material]
    class_mass = rho * shapes.volume[ids]                                   # (n,)
    k = flow.n_inserted
    key_k = jax.random.fold_in(feed_key(fc.seed), k)
    u = jax.random.uniform(jax.random.fold_in(key_k, 0), (), f)
    j = jnp.minimum(jnp.sum(jnp.asarray(fc.cdf, f) < u), len(fc.cdf) - 1)  # size class of particle k
    sid = ids[j]
    m = class_mass[j]
    r = jnp.asarray(fc.radii, f)[j]
    # due: the mass the feed owes at the end of this step covers particle k
    t_end = (state.step + 1).astype(f) * jnp.asarray(cfg.dt, f)
    fed_mass = jnp.sum(flow.fed_count.astype(f) * class_mass)
    window = jnp.clip(t_end, fc.start, fc.stop) - fc.start
    due = fc.mass_flow * window >= fed_mass + m
    # a new position (and orientation) each attempt: fold in the step
    kp = jax.random.fold_in(key_k, state.step + 1)
    lo, hi = jnp.asarray(fc.lower, f), jnp.asarray(fc.upper, f)
    pos = lo + r + jax.random.uniform(jax.random.fold_in(kp, 0), (3,), f) * (hi - lo - 2 * r)
    q = _uniform_quaternion(jax.random.fold_in(kp, 1), f)
    others = shapes.radius[state.shape_id]
    d = state.position - pos
    dist2 = quat.dot3(d, d)
    reach = others + r + fc.gap
    clear = ~jnp.any(state.alive & (dist2 < reach * reach))
    free = ~state.alive
    has_free = jnp.any(free)
    slot = jnp.argmax(free).astype(jnp.int32)                               # lowest free slot
    insert = due & clear & has_free
    overflow = due & clear & ~has_free
    tgt = jnp.where(insert, slot, C)

    def put(field, value):
        return field.at[tgt].set(jnp.asarray(value, field.dtype), mode="drop")

    inertia = rho * shapes.inertia_per_density[sid]
    changes = dict(
        position=put(state.position, pos), velocity=put(state.velocity, jnp.asarray(fc.velocity, f)),
        orientation=put(state.orientation, q), angular_velocity=put(state.angular_velocity, jnp.zeros(3, f)),
        mass=put(state.mass, m), inertia=put(state.inertia, inertia), shape_id=put(state.shape_id, sid),
        material_id=put(state.material_id, fc.material), alive=put(state.alive, True), level=put(state.level, 1),
        cf_prev2=put(state.cf_prev2, 0), cf_prev1=put(state.cf_prev1, 0), max_cf=put(state.max_cf, 0),
        compressive_force=put(state.compressive_force, 0), breakage_timer=put(state.breakage_timer, 0),
        key=put(state.key, jax.random.key_data(jax.random.fold_in(key_k, 2))),
        wall_spring=put(state.wall_spring, jnp.zeros(state.wall_spring.shape[1:], f)),
        errors=state.errors | jnp.where(overflow, ErrorCode.SLOT_OVERFLOW, 0).astype(jnp.int32),
        slots_needed=jnp.maximum(state.slots_needed, jnp.where(overflow, C + 1, 0)).astype(jnp.int32),
        flow=_replace(flow, fed_count=flow.fed_count.at[jnp.where(insert, j, len(fc.cdf))].add(1, mode="drop"),
                      n_inserted=flow.n_inserted + insert.astype(jnp.int32),
                      n_deferred=flow.n_deferred + (due & ~clear).astype(jnp.int32)),
    )
    if state.impacts is not None:
        imp = state.impacts
        changes["impacts"] = _replace(imp, touching=imp.touching.at[tgt].set(False, mode="drop"),
                                      last_wall=imp.last_wall.at[tgt].set(-1, mode="drop"))
    return state.replace(**changes)
