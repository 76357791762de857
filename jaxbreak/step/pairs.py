"""The particle-pair stage: ONE contact per candidate pair whose bounding spheres overlap.

The force on B (the partner j) is +F, on A (the row i) −F, both with their lever-arm
torques, so linear and angular momentum are conserved pair by pair.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbreak.broadphase.contact_lists import PairState, pair_entries
from jaxbreak.core.compaction import pad_row
from jaxbreak.core.errors import ErrorCode
from jaxbreak.physics.pair_geometry import pair_contacts
from jaxbreak.physics.response import Body, accumulate, respond
from jaxbreak.step.contacts import pair_contacts_of
from jaxbreak.step.forces import Forces
from jaxbreak.step.walls import sphere_contact_point

__all__ = ["pair_stage"]


def pair_stage(cfg, params, state, geo, pairs: PairState, forces: Forces, select=None):
    """Forces from particle pairs (after the broad phase): returns ``(forces, state, pairs)``
    with the pair springs, the active-pair list and its overflow bit updated in ``pairs``;
    with ``select`` (:class:`~jaxbreak.step.contacts.ContactSelection`) the selected
    particles' pair contacts in ``forces.contacts["pair"]`` (overflow: a bit in ``state``)."""
    C = state.capacity
    nbrs, spring = pairs.nbrs, pairs.spring
    idx = nbrs.idx
    K = idx.shape[1]
    with jax.named_scope("entries"):
        i, j, flat, count = pair_entries(pairs, idx, state.position, geo.radius, state.alive)
    slots, max_active = pairs.active_slots, pairs.max_active
    if slots is not None:
        overflow = count > slots.shape[0]
        nbrs = dataclasses.replace(nbrs, error=nbrs.error | jnp.where(
            overflow, ErrorCode.CONTACT_OVERFLOW, 0).astype(jnp.int32))
        slots, max_active = flat, jnp.maximum(max_active, count)
    alive = pad_row(state.alive)
    valid = (j < C) & alive[i] & alive[j]
    with jax.named_scope("geometry"):
        depth, normal, point, class_overflow = pair_contacts(cfg, params, state, geo, i, j, valid)
    # a sphere B's contact point at R_B - share·δ (materials.overlap_share: mid-overlap for
    # equal materials), as against a wall: the same lever arm on a huge sphere as on a plane
    mat_i, mat_j = pad_row(state.material_id)[i], pad_row(state.material_id)[j]
    point = sphere_contact_point(point, pad_row(state.position)[j], pad_row(geo.radius)[j],
                                 pad_row(geo.is_sphere)[j] & pad_row(geo.is_sphere)[i], depth, normal,
                                 params.pairs.overlap_share[mat_i, mat_j])
    depth = jnp.where(valid, depth, -1)
    if cfg.bucketed_pairs:   # a size class's list exceeded (its bits): the runner grows it, re-runs
        state = state.replace(errors=state.errors | class_overflow)
    take = lambda x, k: pad_row(x)[k]
    m_i, m_j = take(state.mass, i), take(state.mass, j)
    r_i, r_j = take(geo.radius, i), take(geo.radius, j)
    body = lambda k: Body(take(state.position, k), take(state.velocity, k), take(state.angular_velocity, k))
    s_in = pad_row(spring.reshape(C * K, 3))[flat]
    with jax.named_scope("respond"):
        r = respond(cfg.law, params.pairs, take(state.material_id, i), take(state.material_id, j), depth, normal, point,
                    body(i), body(j), m_i * m_j / (m_i + m_j), r_i * r_j / (r_i + r_j), s_in, cfg.dt)
    # one scatter for both partners: B (j) gets +F, A (i) gets -F, each with its lever arm
    out = accumulate(jnp.concatenate([j, i]), jnp.concatenate([r.force, -r.force]),
                     jnp.concatenate([r.torque_b, r.torque_a]), jnp.concatenate([r.normal_force, r.normal_force]),
                     jnp.concatenate([r.touching, r.touching]), C)
    # candidates not evaluated cannot touch: their springs are dropped (zero)
    spring = jnp.zeros((C * K, 3), r.spring.dtype).at[flat].set(r.spring, mode="drop").reshape(C, K, 3)
    pairs = dataclasses.replace(pairs, nbrs=nbrs, spring=spring, active_slots=slots, max_active=max_active)
    forces = forces.add(*out)
    if select is not None:
        seen, bits = pair_contacts_of(select, i, j, r, C)
        forces, state = forces.with_contacts("pair", seen), state.replace(errors=state.errors | bits)
    return forces, state, pairs
