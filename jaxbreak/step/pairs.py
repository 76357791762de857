"""The particle-pair stage: ONE contact per candidate pair whose bounding spheres overlap.

The force on B (the partner j) is +F, on A (the row i) −F, both with their lever-arm
torques, so linear and angular momentum are conserved pair by pair.

Separation cache (``PairState.gap``, polyhedron pairs tested by size class): when a pair's
tests prove the two bodies apart by a gap g (along the centre line, a facing face or the
face SAT's best axis: a separating axis with every point of A below and every point of B
above, so their distance is at least g), the gap is kept, and every step it shrinks by the
most the two bodies' points can have moved towards each other in the last drift,
|v_B - v_A| Δt + √3 (|ω_A| R_A + |ω_B| R_B) Δt (R: bounding radius; the rotation is five
turns about body axes by ω_a Δt/2 ... ω_a Δt, so a point moves at most Σ|ω_a| R Δt ≤ √3 |ω| R Δt)
plus the rounding of the drift.  While it is positive the pair cannot touch and is not
tested: in a breaking charge ~12 % of the pairs whose bounding spheres overlap need a test
in a step instead of all of them (benchmark (e), docs/benchmarks.md).  A slot whose key
changed (a fragment or a fed particle took it) forgets its gaps.  A pair whose gap is
skipped is truly separated, so the result can differ from the uncached step only where the
face SAT would report a contact between bodies that do not touch (an edge-edge
separation, which the face normals cannot see).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbreak.broadphase.contact_lists import PairState, pair_entries
from jaxbreak.core import quaternion as quat
from jaxbreak.core.compaction import compact_mask, pad_row, take_or_zero
from jaxbreak.core.errors import ErrorCode
from jaxbreak.physics.pair_geometry import pair_contacts
from jaxbreak.physics.response import Body, accumulate, respond
from jaxbreak.step.contacts import pair_contacts_of
from jaxbreak.step.forces import Forces
from jaxbreak.step.walls import sphere_contact_point

__all__ = ["pair_stage", "remaining_separation", "rounding_scale", "touching_bound"]

_SQRT3 = 3 ** 0.5


def _norm(x):
    return jnp.sqrt(quat.dot3(x, x))


def rounding_scale(state, geo, i, j):
    """(E,) [m]: |x_A| + |x_B| + R_A + R_B of pairs ``i``, ``j``, the size the rounding of
    their positions and gaps in the state's precision scales with."""
    take = lambda x, k: pad_row(x)[k]
    return (_norm(take(state.position, i)) + _norm(take(state.position, j)) +
            take(geo.radius, i) + take(geo.radius, j))


def remaining_separation(pairs: PairState, state, geo, i, j, entry, dt, scale=None):
    """(E,) [m]: the cached gap of candidates ``entry`` (pairs ``i``, ``j``, (E,) each) less the
    most the two bodies' points can have moved towards each other in the last drift (see the
    module docstring); positive: the pair cannot touch.  Slots whose key changed since the
    gaps were stored (a new particle) count as unknown (0).  ``scale``: the pairs'
    :func:`rounding_scale`, if the caller has it."""
    take = lambda x, k: pad_row(x)[k]
    gap = take_or_zero(pairs.gap, entry)
    new = jnp.any(state.key != pairs.seen_key, axis=1)
    gap = jnp.where(take(new, i) | take(new, j), 0, gap)
    if scale is None:
        scale = rounding_scale(state, geo, i, j)
    spin = _norm(take(state.angular_velocity, i)) * take(geo.radius, i) + \
        _norm(take(state.angular_velocity, j)) * take(geo.radius, j)
    # the drift's rounding (x + v dt in the state's precision) and 5 % on the turn for the
    # change of the body-frame components of ω within the step (O(|ω| Δt) < 1e-2)
    eps = jnp.finfo(gap.dtype).eps
    moved = (_norm(take(state.velocity, j) - take(state.velocity, i)) + 1.05 * _SQRT3 * spin) * dt + 4 * eps * scale
    return gap - moved


def touching_bound(cfg) -> int | None:
    """The most pair entries that can touch in a step, from the size classes' static list
    lengths (only their face SATs report a depth > 0: the full-SAT lists with the
    facing-face test, else the class lists); None when spheres or one padded table are
    evaluated too."""
    if not cfg.bucketed_pairs or cfg.has_spheres:
        return None
    return int(sum(cfg.sat_capacity if cfg.sat_capacity else cfg.pair_capacity))


def pair_stage(cfg, params, state, geo, pairs: PairState, forces: Forces, select=None):
    """Forces from particle pairs (after the broad phase): returns ``(forces, state, pairs)``
    with the pair springs, the active-pair list and its overflow bit updated in ``pairs``;
    with ``select`` (:class:`~jaxbreak.step.contacts.ContactSelection`) the selected
    particles' pair contacts in ``forces.contacts["pair"]`` (overflow: a bit in ``state``)."""
    C = state.capacity
    nbrs, spring = pairs.nbrs, pairs.spring
    L = pairs.candidates.shape[0]
    with jax.named_scope("entries"):
        i, j, entry, count = pair_entries(pairs, state.position, geo.radius, state.alive)
    slots, max_active = pairs.active_slots, pairs.max_active
    if slots is not None:
        overflow = count > slots.shape[0]
        nbrs = dataclasses.replace(nbrs, error=nbrs.error | jnp.where(
            overflow, ErrorCode.CONTACT_OVERFLOW, 0).astype(jnp.int32))
        slots, max_active = entry, jnp.maximum(max_active, count)
    alive = pad_row(state.alive)
    valid = (j < C) & alive[i] & alive[j]
    cache = pairs.gap is not None and cfg.bucketed_pairs
    evaluate = valid
    if cache:
        with jax.named_scope("separation_cache"):
            scale = rounding_scale(state, geo, i, j)   # also the margin of the gaps kept below
            remaining = remaining_separation(pairs, state, geo, i, j, entry, cfg.dt, scale)
            apart = remaining > 0
            evaluate = valid & ~apart
    with jax.named_scope("geometry"):
        found = pair_contacts(cfg, params, state, geo, i, j, evaluate, separation=cache)
        depth, normal, point, class_overflow = found.depth, found.normal, found.point, found.overflow
    depth = jnp.where(valid, depth, -1)
    if cfg.bucketed_pairs:   # a size class's list exceeded (its bits): the runner grows it, re-runs
        state = state.replace(errors=state.errors | class_overflow)
    take = lambda x, k: pad_row(x)[k]
    E = i.shape[0]

    def contacts(e):
        """Responses of the entries ``e`` (indices into the E entries; E: none), their sums per
        particle (force, torque, CF, contacts) and the springs they hold."""
        ok = e < E
        k = jnp.minimum(e, E - 1)
        ii, jj = jnp.where(ok, i[k], C), jnp.where(ok, j[k], C)
        dep, nrm = jnp.where(ok, depth[k], -1), normal[k]
        fl = jnp.where(ok, entry[k], L)
        mat_i, mat_j = take(state.material_id, ii), take(state.material_id, jj)
        # a sphere B's contact point at R_B - share·δ (materials.overlap_share: mid-overlap for
        # equal materials), as against a wall: the same lever arm on a huge sphere as on a plane
        pt = sphere_contact_point(point[k], take(state.position, jj), take(geo.radius, jj),
                                  take(geo.is_sphere, jj) & take(geo.is_sphere, ii), dep, nrm,
                                  params.pairs.overlap_share[mat_i, mat_j])
        m_i, m_j = take(state.mass, ii), take(state.mass, jj)
        r_i, r_j = take(geo.radius, ii), take(geo.radius, jj)
        body = lambda q: Body(take(state.position, q), take(state.velocity, q), take(state.angular_velocity, q))
        r = respond(cfg.law, params.pairs, mat_i, mat_j, dep, nrm, pt, body(ii), body(jj), m_i * m_j / (m_i + m_j),
                    r_i * r_j / (r_i + r_j), take_or_zero(spring, fl), cfg.dt)
        # one scatter for both partners: B (j) gets +F, A (i) gets -F, each with its lever arm
        sums = accumulate(jnp.concatenate([jj, ii]), jnp.concatenate([r.force, -r.force]),
                          jnp.concatenate([r.torque_b, r.torque_a]), jnp.concatenate([r.normal_force, r.normal_force]),
                          jnp.concatenate([r.touching, r.touching]), C)
        # entries not responded here do not touch: their springs are dropped (zero)
        held = jnp.zeros((L, 3), r.spring.dtype).at[fl].set(r.spring, mode="drop")
        return sums, held, (ii, jj, r)

    with jax.named_scope("respond"):
        # only touching entries carry a force: respond on those (a few per cent of the
        # candidates in a breaking charge), on a list as long as the full-SAT lists (only
        # their pairs can touch), else on E/8 with all E for a step with more
        short = max(E // 8, 64)
        bound = touching_bound(cfg)
        if select is None and bound is not None and bound <= short:
            # only pairs of the size classes' full-SAT lists can touch: a list that long
            # always holds them (no fallback)
            touch, _ = compact_mask((depth > 0)[:, None], bound)
            out, spring = contacts(touch)[:2]
        elif select is None and short < E:
            touch, n_touch = compact_mask((depth > 0)[:, None], short)
            out, spring = jax.lax.cond(n_touch <= short, lambda: contacts(touch)[:2],
                                       lambda: contacts(jnp.arange(E, dtype=jnp.int32))[:2])
        else:
            out, spring, (i_r, j_r, r) = contacts(jnp.arange(E, dtype=jnp.int32))
    pairs = dataclasses.replace(pairs, nbrs=nbrs, spring=spring, active_slots=slots, max_active=max_active)
    if pairs.max_class is not None and found.class_counts is not None:   # the runner sizes the classes by it
        pairs = dataclasses.replace(pairs, max_class=jnp.maximum(pairs.max_class, found.class_counts))
    if cache:   # pairs tested now keep what they proved (less a rounding margin), the others shrink
        margin = 16 * jnp.finfo(depth.dtype).eps * scale
        kept = jnp.where(apart, remaining, jnp.maximum(found.gap - margin, 0)).astype(pairs.gap.dtype)
        gap = jnp.zeros((L,), kept.dtype).at[entry].set(kept, mode="drop")
        pairs = dataclasses.replace(pairs, gap=gap, seen_key=state.key)
    forces = forces.add(*out)
    if select is not None:
        seen, bits = pair_contacts_of(select, i_r, j_r, r, C)
        forces, state = forces.with_contacts("pair", seen), state.replace(errors=state.errors | bits)
    return forces, state, pairs
