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

import jax
import jax.numpy as jnp
import numpy as np

from . import narrowphase as nph
from . import neighbors as nb
from .contact import contact_forces

__all__ = ["PairState", "allocate_pairs", "reallocate_pairs", "overflowed", "pair_stage", "pair_contacts"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairState:
    """Neighbour list plus per-pair contact history (lives in the scan carry)."""

    nbrs: nb.NeighborList
    spring: jax.Array        # (C, K, 3) tangential spring of row i's k-th pair
    partner: jax.Array       # (C, K) int32 partner the spring belongs to (C = none)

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
                   capacity_multiplier: float = 1.5) -> PairState:
    """Host side: size and build the first neighbour list for ``state``."""
    radius = np.asarray(_radii(params, state))
    lo, hi = (None, None) if scene.domain is None else scene.domain
    nbrs = nb.allocate(np.asarray(state.position), radius, np.asarray(state.alive), skin=_skin(scene),
                       half=True, capacity_multiplier=capacity_multiplier, box_lower=lo, box_upper=hi,
                       max_radius=max(s.radius for s in scene.all_shapes),
                       max_neighbors=max_neighbors, cell_capacity=cell_capacity)
    C, K = nbrs.idx.shape
    return PairState(nbrs=nbrs, spring=jnp.zeros((C, K, 3), state.dtype), partner=nbrs.idx)


def reallocate_pairs(scene, params, state, old: PairState) -> PairState:
    """After an overflow: twice the neighbour and cell capacities of ``old``."""
    cfg = old.nbrs.config
    return allocate_pairs(scene, params, state, max_neighbors=2 * cfg.max_neighbors,
                          cell_capacity=2 * cfg.cell_capacity if cfg.method == "cell" else None)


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


def _pad(x):
    """Append one dummy row so that index C (the sentinel) is a valid gather."""
    return jnp.concatenate([x, x[:1]], 0)


def face_sat_contact(fa, fb):
    """Fast polyhedron A - polyhedron B contact: separating axes over the face normals only.

    The overlap along a face normal is an upper bound of the true penetration depth and is
    exact for vertex-face and face-face contacts; edge-edge contacts (where the exact axis
    is an edge cross product) get a slightly larger depth.  Point: the middle of the two
    support features along the normal (vertices within a small tolerance of the extreme
    projections).  About (F_a + F_b)(V_a + V_b) dot products: ~100x cheaper than the exact
    Gauss-map SAT with the intersection-centroid point (``narrowphase.polyhedron_polyhedron``).
    """
    va, vb = fa["vertices"], fb["vertices"]
    na, nb_ = fa["face_normals"], fb["face_normals"]
    axes = jnp.concatenate([na, -nb_], 0)                               # (Fa + Fb, 3), from A to B
    pa = va @ axes.T                                                    # (Va, F)
    pb = vb @ axes.T
    overlap = jnp.max(pa, 0) - jnp.min(pb, 0)
    k = jnp.argmin(overlap)
    depth = overlap[k]
    n = axes[k]
    tol = 1e-3 * jnp.maximum(jnp.max(pa[:, k]) - jnp.min(pa[:, k]), 1e-30) + jnp.maximum(depth, 0)
    wa = (pa[:, k] >= jnp.max(pa[:, k]) - tol) & fa["vertex_mask"]
    wb = (pb[:, k] <= jnp.min(pb[:, k]) + tol) & fb["vertex_mask"]
    ca = jnp.sum(jnp.where(wa[:, None], va, 0), 0) / jnp.maximum(jnp.sum(wa, dtype=va.dtype), 1)
    cb = jnp.sum(jnp.where(wb[:, None], vb, 0), 0) / jnp.maximum(jnp.sum(wb, dtype=vb.dtype), 1)
    return depth, n, 0.5 * (ca + cb)


def pair_contacts(cfg, params, state, geo, idx):
    """(depth, normal, point) (C, K), (C, K, 3), (C, K, 3) of row i with partner idx[i, k]."""
    j = idx
    pos = _pad(state.position)
    rad = _pad(geo.radius)
    sph = _pad(geo.is_sphere)
    xi, xj = state.position[:, None, :], pos[j]
    ri, rj = geo.radius[:, None], rad[j]
    si, sj = geo.is_sphere[:, None], sph[j]
    both = jax.vmap(jax.vmap(nph.sphere_sphere))
    if not cfg.has_polyhedra:
        return both(jnp.broadcast_to(xi, xj.shape), jnp.broadcast_to(ri, rj.shape), xj, rj)
    feats = {k: v[state.shape_id] for k, v in params.shapes.features.items()}
    world = jax.vmap(nph.transform_features)(feats, geo.rotation, state.position)
    wj = {k: _pad(v)[j] for k, v in world.items()}
    wi = {k: jnp.broadcast_to(v[:, None], (v.shape[0], j.shape[1]) + v.shape[1:]) for k, v in world.items()}
    if cfg.exact_polyhedra:
        poly = jax.vmap(jax.vmap(lambda a, b: nph.polyhedron_polyhedron(a, b)))
    else:
        poly = jax.vmap(jax.vmap(face_sat_contact))
    depth, normal, point = poly(wi, wj)
    if cfg.has_spheres:
        def sph_poly(c, r, f):
            return nph.sphere_polyhedron(c, r, f["vertices"], f["face_normals"], f["face_offsets"], f["triangles"])

        xi_b, ri_b = jnp.broadcast_to(xi, xj.shape), jnp.broadcast_to(ri, rj.shape)
        d_ss, n_ss, p_ss = both(xi_b, ri_b, xj, rj)
        d_sp, n_sp, p_sp = jax.vmap(jax.vmap(sph_poly))(xi_b, ri_b, wj)          # i sphere, j polyhedron
        d_ps, n_ps, p_ps = jax.vmap(jax.vmap(sph_poly))(xj, rj, wi)             # j sphere, i polyhedron
        pick = lambda a, b, c, d: jnp.where(
            (si & sj)[(...,) + (None,) * (a.ndim - 2)], a,
            jnp.where((si & ~sj)[(...,) + (None,) * (a.ndim - 2)], b,
                      jnp.where((~si & sj)[(...,) + (None,) * (a.ndim - 2)], c, d)))
        depth = pick(d_ss, d_sp, d_ps, depth)
        normal = pick(n_ss, n_sp, -n_ps, normal)
        point = pick(p_ss, p_sp, p_ps, point)
    return depth, normal, point


def pair_stage(cfg, params, state, geo, pstate: PairState):
    """Forces from particle pairs: (force, torque, cf, n_contacts, new PairState)."""
    C = state.capacity
    nbrs = nb.maybe_update(pstate.nbrs, state.position, geo.radius, state.alive)
    idx = nbrs.idx
    spring = _rematch(pstate.spring, pstate.partner, idx, C)
    valid = (idx < C) & state.alive[:, None] & _pad(state.alive)[idx]
    depth, normal, point = pair_contacts(cfg, params, state, geo, idx)
    depth = jnp.where(valid, depth, -1)
    j = idx
    vel, omega = _pad(state.velocity), _pad(state.angular_velocity)
    pos = _pad(state.position)
    arm_i = point - state.position[:, None, :]
    arm_j = point - pos[j]
    v_i = state.velocity[:, None, :] + jnp.cross(state.angular_velocity[:, None, :], arm_i)
    v_j = vel[j] + jnp.cross(omega[j], arm_j)
    w_rel = omega[j] - state.angular_velocity[:, None, :]
    m_i, m_j = state.mass[:, None], _pad(state.mass)[j]
    r_i, r_j = geo.radius[:, None], _pad(geo.radius)[j]
    m_eff = m_i * m_j / (m_i + m_j)
    r_eff = r_i * r_j / (r_i + r_j)
    from .simulate import _pair_params

    p = _pair_params(params.pairs, jnp.broadcast_to(state.material_id[:, None], idx.shape),
                     _pad(state.material_id)[j])
    f, tau_roll, fn, spring = contact_forces(cfg.law, p, depth, normal, v_j - v_i, w_rel, m_eff, r_eff,
                                             spring, cfg.dt)
    torque_j = jnp.cross(arm_j, f) + tau_roll
    torque_i = -jnp.cross(arm_i, f) - tau_roll
    cf_pair = jnp.maximum(fn, 0)
    touching = (depth > 0).astype(jnp.int32)
    flat = j.reshape(-1)
    force = -jnp.sum(f, 1)
    force = force.at[flat].add(f.reshape(-1, 3), mode="drop")
    torque = jnp.sum(torque_i, 1).at[flat].add(torque_j.reshape(-1, 3), mode="drop")
    cf = jnp.sum(cf_pair, 1).at[flat].add(cf_pair.reshape(-1), mode="drop")
    n_contacts = jnp.sum(touching, 1, dtype=jnp.int32).at[flat].add(touching.reshape(-1), mode="drop")
    return force, torque, cf, n_contacts, PairState(nbrs=nbrs, spring=spring, partner=idx)
