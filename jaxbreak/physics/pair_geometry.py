"""Particle-pair narrow phase: ONE contact (depth, normal, point) per candidate pair.

Sphere-sphere and sphere-polyhedron are exact; polyhedron pairs use either the exact
separating-axis test with the intersection-centroid point
(:func:`jaxbreak.physics.narrowphase.polyhedron_polyhedron`) or the fast face-normal SAT
(:func:`face_sat_contact`), chosen at trace time by ``StepConfig.exact_polyhedra``.
Normals point from particle A (``i``) to particle B (``j``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbreak.core.compaction import pad_row
from jaxbreak.physics import narrowphase as nph

__all__ = ["face_sat_contact", "pair_contacts"]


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
    take = lambda x, k: pad_row(x)[k]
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
