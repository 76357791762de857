"""Particle-particle contacts: neighbour list + narrow phase + contact laws.

A half neighbour list (pair (i, j) in row min(i, j), :mod:`jaxbreak.neighbors`) gives the
candidate pairs; each pair gets ONE contact from the exact narrow phase
(:mod:`jaxbreak.narrowphase`: sphere-sphere, sphere-polyhedron, separating-axis
polyhedron-polyhedron).  The force on B (the partner j) is +F, on A (the row i) −F, both
with their lever-arm torques, so linear and angular momentum are conserved pair by pair.

The tangential spring of each pair is carried in ``PairState.spring`` (C, K, 3) next to the
partner index it belongs to; when the list is rebuilt the springs are re-matched to the new
rows by partner id, and a pair that is not in contact any more drops its spring.
The list is rebuilt inside the step when a particle moved more than half the skin or the
alive mask changed (fragments); its overflow bits are sticky and the runner re-allocates
larger lists and re-runs the chunk.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import narrowphase as nph
from . import neighbors as nb
from .contact import contact_forces
from .geometry import plane_reach

__all__ = ["PairState", "allocate_pairs", "reallocate_pairs", "overflowed", "broad_phase", "pair_stage",
           "pair_contacts"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairState:
    """Neighbour list plus per-pair contact history (lives in the scan carry)."""

    nbrs: nb.NeighborList
    spring: jax.Array        # (C, K, 3) tangential spring of row i's k-th pair
    partner: jax.Array       # (C, K) int32 partner the spring belongs to (C = none)
    active_slots: jax.Array | None = None  # (M,) int32 flat entries evaluated at the last step;
    #                                         M = active-pair capacity (static); None: all C K
    max_active: jax.Array | None = None    # int32 scalar: most active pairs seen (for sizing)
    wall_slots: jax.Array | None = None    # (M_w,) int32 particle-plane entries (flat i P + p) within
    #                                         reach of a plane + skin/2 at the last build; None: per step
    max_wall: jax.Array | None = None      # int32 scalar: most such entries seen (for sizing)

    @property
    def config(self):
        return self.nbrs.config


def _radii(params, state):
    return params.shapes.radius[state.shape_id]


def _skin(scene) -> float:
    if scene.neighbor_skin is not None:
        return float(scene.neighbor_skin)
    # a fifth of the largest radius: rebuilds every ~0.1 r_max of motion, small K growth
    return 0.2 * max(s.radius for s in scene.all_shapes)


def allocate_pairs(scene, params, state, *, max_neighbors=None, cell_capacity=None,
                   capacity_multiplier: float = 1.5, active_capacity="auto", wall_capacity="auto") -> PairState:
    """Host side: size and build the first neighbour list for ``state``.

    Args:
      max_neighbors, cell_capacity: neighbour-list sizes (default: measured, x multiplier).
      active_capacity: length M of the compacted list of candidate pairs whose bounding
        spheres overlap, the only pairs the narrow phase evaluates; "auto": the larger of
        C/4 and ``capacity_multiplier`` x the current count (at most C K); None: evaluate all
        C K candidates (no compaction).  Overflow sets ``CONTACT_OVERFLOW`` (the runner
        re-allocates and re-runs the chunk).
      wall_capacity: length M_w of the particle-plane list rebuilt with the neighbour list
        (entries within reach of a plane + skin/2); "auto": the larger of C/8 and
        ``capacity_multiplier`` x the current count; None: the wall stage selects its
        entries itself every step.  Overflow sets ``WALL_LIST_OVERFLOW``.
    """
    radius = np.asarray(_radii(params, state))
    lo, hi = (None, None) if scene.domain is None else scene.domain
    nbrs = nb.allocate(np.asarray(state.position), radius, np.asarray(state.alive), skin=_skin(scene),
                       half=True, capacity_multiplier=capacity_multiplier, box_lower=lo, box_upper=hi,
                       max_radius=max(s.radius for s in scene.all_shapes),
                       max_neighbors=max_neighbors, cell_capacity=cell_capacity)
    C, K = nbrs.idx.shape
    count = lambda: int(jnp.sum(_bounding_overlap(nbrs.idx, state.position, jnp.asarray(radius), state.alive)))
    active_capacity = nb.resolve_capacity(active_capacity, "active_capacity", lambda: max(
        math.ceil(C / 4), math.ceil(capacity_multiplier * count()), 1))
    slots = None if active_capacity is None else jnp.full((min(active_capacity, C * K),), C * K, jnp.int32)
    P = len([w for w in scene.walls if w.kind == "plane"]) if scene.effects.walls else 0
    reach = lambda: int(jnp.sum(plane_reach(params.walls, state.position, radius, state.alive,
                                            0.5 * nbrs.config.skin)))
    # validated even without planes: a bad option is an error, not ignored
    wall_capacity = nb.resolve_capacity(wall_capacity, "wall_capacity", lambda: max(
        math.ceil(C / 8), math.ceil(capacity_multiplier * reach()), 1) if P else None)
    wall_slots = None if not (P and wall_capacity) else jnp.full((min(wall_capacity, C * P),), C * P, jnp.int32)
    pstate = PairState(nbrs=nbrs, spring=jnp.zeros((C, K, 3), state.dtype), partner=nbrs.idx,
                       active_slots=slots, max_active=jnp.zeros((), jnp.int32),
                       wall_slots=wall_slots, max_wall=jnp.zeros((), jnp.int32))
    return _build_wall_list(params, pstate, state.position, jnp.asarray(radius), state.alive)


def _build_wall_list(params, pstate: PairState, position, radius, alive) -> PairState:
    """Re-select the particle-plane entries (at a neighbour-list build)."""
    if pstate.wall_slots is None:
        return pstate
    # entries that can touch before the next build: no particle moves more than skin/2
    # between builds, and planes do not move
    reach = plane_reach(params.walls, position, radius, alive, 0.5 * pstate.nbrs.config.skin)
    slots, count = nb.compact_mask(reach, pstate.wall_slots.shape[0])
    bit = jnp.where(count > slots.shape[0], nb.WALL_LIST_OVERFLOW, 0).astype(jnp.int32)
    return dataclasses.replace(pstate, wall_slots=slots, max_wall=jnp.maximum(pstate.max_wall, count),
                               nbrs=dataclasses.replace(pstate.nbrs, error=pstate.nbrs.error | bit))


def reallocate_pairs(scene, params, state, old: PairState) -> PairState:
    """After an overflow: twice the capacity that overflowed (neighbour list and cells, the
    active-pair list or the wall list), the others kept at least as large as in ``old``."""
    cfg = old.nbrs.config
    err = int(old.nbrs.error)
    grow_list = bool(err & (nb.OVERFLOW_BITS & ~(nb.CONTACT_OVERFLOW | nb.WALL_LIST_OVERFLOW)))
    k = 2 * cfg.max_neighbors if grow_list else cfg.max_neighbors
    cells = (2 if grow_list else 1) * cfg.cell_capacity if cfg.method == "cell" else None

    def grown(slots, seen, bit):
        if slots is None:
            return None
        m = slots.shape[0]
        return max(2 * m if err & bit else m, int(seen))

    return allocate_pairs(scene, params, state, max_neighbors=k, cell_capacity=cells,
                          active_capacity=grown(old.active_slots, old.max_active, nb.CONTACT_OVERFLOW),
                          wall_capacity=grown(old.wall_slots, old.max_wall, nb.WALL_LIST_OVERFLOW))


def overflowed(pstate: PairState):
    return nb.did_overflow(pstate.nbrs)


def _rematch(spring, old_partner, new_idx, sentinel):
    """Springs of the old rows moved to the same partners in the new rows (else zero)."""
    # gather, not a batched (K x K) matmul: XLA CPU runs tiny batched matmuls very slowly
    match = (old_partner[:, None, :] == new_idx[:, :, None]) & (new_idx[:, :, None] < sentinel)   # (C, K, K)
    where = jnp.argmax(match, axis=2)
    found = jnp.any(match, axis=2)
    moved = jnp.take_along_axis(spring, where[..., None], axis=1)
    return jnp.where(found[..., None], moved, 0)


def face_sat_contact(fa, fb):
    """Fast polyhedron A - polyhedron B contact: separating axes over the face normals only.

    The overlap along a face normal is an upper bound of the true penetration depth and is
    exact for vertex-face and face-face contacts; edge-edge contacts (where the exact axis
    is an edge cross product) get a slightly larger depth.  Point: the middle of the two
    support features along the normal (vertices within a small tolerance of the extreme
    projections).  A body's support along its own face normal is that face's offset, so
    only the other body's vertices are projected: V_b F_a + V_a F_b dot products, about
    200x cheaper than the exact Gauss-map SAT with the intersection-centroid point
    (``narrowphase.polyhedron_polyhedron``).
    """
    va, vb = fa["vertices"], fb["vertices"]
    na, nb_ = fa["face_normals"], fb["face_normals"]
    over_a = fa["face_offsets"] - jnp.min(vb @ na.T, 0)              # along +n_a (from A to B)
    over_b = fb["face_offsets"] - jnp.min(va @ nb_.T, 0)             # along -n_b
    overlap = jnp.concatenate([over_a, over_b])
    axes = jnp.concatenate([na, -nb_], 0)
    k = jnp.argmin(overlap)
    depth = overlap[k]
    n = axes[k]
    pa, pb = va @ n, vb @ n
    tol = 1e-3 * jnp.maximum(jnp.max(pa) - jnp.min(pa), 1e-30) + jnp.maximum(depth, 0)
    wa = (pa >= jnp.max(pa) - tol) & fa["vertex_mask"]
    wb = (pb <= jnp.min(pb) + tol) & fb["vertex_mask"]
    ca = jnp.sum(jnp.where(wa[:, None], va, 0), 0) / jnp.maximum(jnp.sum(wa, dtype=va.dtype), 1)
    cb = jnp.sum(jnp.where(wb[:, None], vb, 0), 0) / jnp.maximum(jnp.sum(wb, dtype=vb.dtype), 1)
    return depth, n, 0.5 * (ca + cb)


def pair_contacts(cfg, params, state, geo, i, j):
    """(depth, normal, point) (E,), (E, 3), (E, 3) of E pairs: particle ``i`` (A) with ``j`` (B).

    ``i``, ``j`` index the particle arrays padded with one dummy row (the sentinel C).
    """
    take = lambda x, k: nb.pad_row(x)[k]
    xi, xj = take(state.position, i), take(state.position, j)
    ri, rj = take(geo.radius, i), take(geo.radius, j)
    if not cfg.has_polyhedra:
        return jax.vmap(nph.sphere_sphere)(xi, ri, xj, rj)
    si, sj = take(geo.is_sphere, i), take(geo.is_sphere, j)
    feats = {k: v[state.shape_id] for k, v in params.shapes.features.items()}
    world = jax.vmap(nph.transform_features)(feats, geo.rotation, state.position)
    wi = {k: take(v, i) for k, v in world.items()}
    wj = {k: take(v, j) for k, v in world.items()}
    if cfg.exact_polyhedra:
        poly = jax.vmap(lambda a, b: nph.polyhedron_polyhedron(a, b))
    else:
        poly = jax.vmap(face_sat_contact)
    depth, normal, point = poly(wi, wj)
    if cfg.has_spheres:
        def sph_poly(c, r, f):
            return nph.sphere_polyhedron(c, r, f["vertices"], f["face_normals"], f["face_offsets"], f["triangles"])

        d_ss, n_ss, p_ss = jax.vmap(nph.sphere_sphere)(xi, ri, xj, rj)
        d_sp, n_sp, p_sp = jax.vmap(sph_poly)(xi, ri, wj)          # i sphere, j polyhedron
        d_ps, n_ps, p_ps = jax.vmap(sph_poly)(xj, rj, wi)          # j sphere, i polyhedron
        pick = lambda a, b, c, d: jnp.where(
            (si & sj)[(...,) + (None,) * (a.ndim - 1)], a,
            jnp.where((si & ~sj)[(...,) + (None,) * (a.ndim - 1)], b,
                      jnp.where((~si & sj)[(...,) + (None,) * (a.ndim - 1)], c, d)))
        depth = pick(d_ss, d_sp, d_ps, depth)
        normal = pick(n_ss, n_sp, -n_ps, normal)
        point = pick(p_ss, p_sp, p_ps, point)
    return depth, normal, point


def _bounding_overlap(idx, position, bounding_radius, alive):
    """(C, K) bool: list entries whose partner is alive and whose bounding spheres overlap."""
    C = idx.shape[0]
    xj, rj, aj = nb.pad_row(position)[idx], nb.pad_row(bounding_radius)[idx], nb.pad_row(alive)[idx]
    d = xj - position[:, None, :]
    dist2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    reach = bounding_radius[:, None] + rj
    return (idx < C) & alive[:, None] & aj & (dist2 < reach * reach)


def pair_entries(pstate: "PairState", idx, position, bounding_radius, alive):
    """The candidate pairs the narrow phase evaluates: ``(i, j, flat, count)`` (E,) each.

    With an active-pair capacity (``pstate.active_slots``), only candidates whose bounding
    spheres overlap (the only ones that can touch) are kept, compacted to that static
    length and padded with i = j = C, flat = C K; else all C K entries of the list.
    ``flat = i K + k`` addresses the (C, K) spring array.
    """
    C, K = idx.shape
    j_all = idx.reshape(-1)
    if pstate.active_slots is None:
        flat = jnp.arange(C * K, dtype=jnp.int32)
        return flat // K, j_all, flat, jnp.zeros((), jnp.int32)
    flat, count = nb.compact_mask(_bounding_overlap(idx, position, bounding_radius, alive),
                                  pstate.active_slots.shape[0])
    live = flat < C * K
    return jnp.where(live, flat // K, C), jnp.where(live, nb.pad_row(j_all)[jnp.minimum(flat, C * K)], C), flat, count


def broad_phase(cfg, params, state, geo, pstate: PairState) -> PairState:
    """Rebuild the neighbour list if a particle moved more than skin/2 or ``alive``
    changed; on a rebuild, move the springs to their partners' new rows and re-select the
    particle-plane entries."""
    C = state.capacity
    nbrs = nb.maybe_update(pstate.nbrs, state.position, geo.radius, state.alive)

    def rebuilt():
        spring = _rematch(pstate.spring, pstate.partner, nbrs.idx, C)
        new = dataclasses.replace(pstate, nbrs=nbrs, spring=spring, partner=nbrs.idx)
        return _build_wall_list(params, new, state.position, geo.radius, state.alive)

    return jax.lax.cond(nbrs.build_count != pstate.nbrs.build_count, rebuilt,
                        lambda: dataclasses.replace(pstate, nbrs=nbrs))


def pair_stage(cfg, params, state, geo, pstate: PairState):
    """Forces from particle pairs (after :func:`broad_phase`): (force, torque, cf,
    n_contacts, new PairState)."""
    from .simulate import _pair_params, accumulate

    C = state.capacity
    nbrs, spring = pstate.nbrs, pstate.spring
    idx = nbrs.idx
    K = idx.shape[1]
    i, j, flat, count = pair_entries(pstate, idx, state.position, geo.radius, state.alive)
    slots, max_active = pstate.active_slots, pstate.max_active
    if slots is not None:
        overflow = count > slots.shape[0]
        nbrs = dataclasses.replace(nbrs, error=nbrs.error | jnp.where(overflow, nb.CONTACT_OVERFLOW, 0).astype(jnp.int32))
        slots, max_active = flat, jnp.maximum(max_active, count)
    alive = nb.pad_row(state.alive)
    valid = (j < C) & alive[i] & alive[j]
    depth, normal, point = pair_contacts(cfg, params, state, geo, i, j)
    depth = jnp.where(valid, depth, -1)
    take = lambda x, k: nb.pad_row(x)[k]
    x_i, x_j = take(state.position, i), take(state.position, j)
    w_i, w_j = take(state.angular_velocity, i), take(state.angular_velocity, j)
    arm_i, arm_j = point - x_i, point - x_j
    v_i = take(state.velocity, i) + jnp.cross(w_i, arm_i)
    v_j = take(state.velocity, j) + jnp.cross(w_j, arm_j)
    m_i, m_j = take(state.mass, i), take(state.mass, j)
    r_i, r_j = take(geo.radius, i), take(geo.radius, j)
    m_eff = m_i * m_j / (m_i + m_j)
    r_eff = r_i * r_j / (r_i + r_j)
    p = _pair_params(params.pairs, take(state.material_id, i), take(state.material_id, j))
    s_in = nb.pad_row(spring.reshape(C * K, 3))[flat]
    f, tau_roll, fn, s_out = contact_forces(cfg.law, p, depth, normal, v_j - v_i, w_j - w_i, m_eff, r_eff,
                                            s_in, cfg.dt)
    # one scatter for both partners: B (j) gets +F, A (i) gets -F, each with its lever arm
    force, torque, cf, n_contacts = accumulate(
        jnp.concatenate([j, i]), jnp.concatenate([f, -f]),
        jnp.concatenate([jnp.cross(arm_j, f) + tau_roll, -jnp.cross(arm_i, f) - tau_roll]),
        jnp.concatenate([fn, fn]), jnp.concatenate([depth > 0, depth > 0]), C)
    # candidates not evaluated cannot touch: their springs are dropped (zero)
    spring = jnp.zeros((C * K, 3), s_out.dtype).at[flat].set(s_out, mode="drop").reshape(C, K, 3)
    return force, torque, cf, n_contacts, dataclasses.replace(pstate, nbrs=nbrs, spring=spring, active_slots=slots,
                                                              max_active=max_active)
