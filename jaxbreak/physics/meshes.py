"""Particle - triangle-mesh wall contacts: one contact per particle and planar patch.

Every step each particle's candidate triangles (closest-point distance below its radius
plus a margin) are ranked and the nearest ``max_triangles`` are evaluated exactly
(:func:`~jaxbreak.narrowphase.sphere_triangle`; polyhedra: the plane contact of their
vertices over the patch, else, at a patch boundary, :func:`polyhedron_triangle` on a
short compacted list).  More
candidates than that sets the sticky ``MESH_OVERFLOW`` bit (the runner raises): a missed
contact is never silent.  Within a patch (coplanar triangles) the deepest triangle gives
the contact, so a particle on the seam of two triangles of one flat wall feels one contact.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbreak.core.compaction import compact_mask
from jaxbreak.physics import narrowphase as nph

__all__ = ["mesh_contacts", "mesh_reach", "MAX_TRIANGLES_PER_PARTICLE", "CANDIDATE_MARGIN"]

MAX_TRIANGLES_PER_PARTICLE = 8

#: a triangle is a candidate of a particle within its bounding radius x (1 + this)
CANDIDATE_MARGIN = 0.05


def mesh_reach(walls, position, bounding_radius, alive, margin=0.0):
    """(C,) bool: alive particles with a mesh triangle within their candidate distance
    (bounding radius x (1 + :data:`CANDIDATE_MARGIN`)) + ``margin`` [m] — the only
    particles whose mesh contacts (:func:`mesh_contacts`) can be non-empty while none moves
    more than ``margin``.  C x T closest points: for a list selected at neighbour-list
    builds, not every step."""
    if walls.tri.shape[0] == 0:
        return jnp.zeros(position.shape[:1], bool)
    dist = _triangle_distances(walls.tri, position)
    radius = jnp.asarray(bounding_radius)
    reach = radius + CANDIDATE_MARGIN * radius + jnp.asarray(margin)   # mesh_contacts' candidates + margin
    return jnp.asarray(alive) & jnp.any(dist < reach[:, None], axis=1)


def _triangle_distances(tri, position):
    """(C, T) [m]: the distance of each particle centre to each triangle (T, 3, 3)."""
    closest = jax.vmap(lambda p: jax.vmap(lambda t: nph.closest_point_triangle(p, t))(tri))(position)  # (C,T,3)
    return jnp.linalg.norm(closest - position[:, None, :], axis=-1)


def mesh_contacts(walls, position, radius, is_sphere, rotation=None, shape_id=None, features=None,
                  max_triangles: int = MAX_TRIANGLES_PER_PARTICLE, sat_capacity: int | None = None, valid=None):
    """Contacts of C particles with the Q mesh patches.

    Polyhedra on a planar patch take the plane contact of their vertices over the patch
    (:func:`_planar_patch_rule`); only the candidate triangles of a patch that no
    penetrating vertex is over, and whose plane the particle crosses (edge-on contacts at
    the patch boundary), need the exact SAT contact: with ``sat_capacity`` those (particle,
    triangle) pairs are compacted into a list of that length (more: ``sat_overflow``, the
    runner grows it), else every candidate is evaluated.  ``valid`` (C,) bool: the rows that
    are live particles (None: all); the others (dead slots, a list's padding rows) take no
    place in that list.  A polyhedron wholly on one side of a patch's plane gets no SAT.

    Returns depth (C, Q), normal (C, Q, 3) (from the wall into the particle), point
    (C, Q, 3), an overflow flag (more candidate triangles than ``max_triangles``) and
    ``sat_overflow``.
    """
    tri = walls.tri                                        # (T, 3, 3)
    T, Q = tri.shape[0], walls.n_patches
    C = position.shape[0]
    k = min(max_triangles, T)
    dist = _triangle_distances(tri, position)
    margin = CANDIDATE_MARGIN * radius[:, None]
    cand = dist < radius[:, None] + margin
    overflow = jnp.any(jnp.sum(cand, axis=1) > k)
    _, idx = jax.lax.top_k(-dist, k)                       # (C, k) nearest triangles
    chosen = jnp.take_along_axis(cand, idx, axis=1)
    tris = tri[idx]                                        # (C, k, 3, 3)
    owner = walls.tri_owner[idx]                           # (C, k)
    d_s, n_s, p_s = jax.vmap(jax.vmap(nph.sphere_triangle, (None, None, 0)))(position, radius, tris)
    sat_overflow = jnp.zeros((), bool)
    if features is not None:
        feats = {key: v[shape_id] for key, v in features.items()}
        world = jax.vmap(nph.transform_features)(feats, rotation, position)
        use, plane_depth, plane_point, crosses, facing = _planar_patch_rule(walls, world["vertices"], tris, owner, chosen,
                                                                          position)
        at_owner = lambda x: jnp.take_along_axis(x, owner, axis=1)                   # (C, Q) -> (C, k)
        need = chosen & ~is_sphere[:, None] & ~at_owner(use) & at_owner(crosses)
        if valid is not None:
            need = need & valid[:, None]
        sat = lambda f, t: nph.polyhedron_triangle(f, t, contact_point="intersection")
        if sat_capacity is None:   # every candidate (the reference the list is tested against)
            d_p, n_p, p_p = jax.vmap(lambda f, ts: jax.vmap(lambda t: sat(f, t))(ts))(world, tris)
            d_p = jnp.where(need, d_p, -1)
        else:   # the few pairs that need it, compacted
            flat, count = compact_mask(need, sat_capacity)                          # (S,) i k + j, padded C k
            sat_overflow = count > sat_capacity
            row = jnp.minimum(flat // k, C - 1)
            rows = {key: v[row] for key, v in world.items()}
            d_f, n_f, p_f = jax.vmap(sat)(rows, tris.reshape(C * k, 3, 3)[jnp.minimum(flat, C * k - 1)])
            put = lambda x, fill: jnp.full((C * k,) + x.shape[1:], fill, x.dtype).at[flat].set(x, mode="drop")
            d_p, n_p, p_p = (put(d_f, -1).reshape(C, k), put(n_f, 0).reshape(C, k, 3),
                             put(p_f, 0).reshape(C, k, 3))
        sph = is_sphere[:, None]
        d_s = jnp.where(sph, d_s, d_p)
        n_s = jnp.where(sph[..., None], n_s, n_p)
        p_s = jnp.where(sph[..., None], p_s, p_p)
    d_s = jnp.where(chosen, d_s, -jnp.ones_like(d_s))
    in_patch = owner[..., None] == jnp.arange(Q, dtype=owner.dtype)[None, None, :]           # (C, k, Q)
    scored = jnp.where(in_patch, d_s[..., None], -jnp.inf)
    best = jnp.argmax(scored, axis=1)                      # (C, Q)
    depth = jnp.take_along_axis(d_s, best, axis=1)
    has = jnp.any(in_patch & chosen[..., None], axis=1)
    depth = jnp.where(has, depth, -jnp.ones_like(depth))
    normal = jnp.take_along_axis(n_s, best[..., None], axis=1)
    point = jnp.take_along_axis(p_s, best[..., None], axis=1)
    if features is not None:   # the plane contact where a penetrating vertex is over the patch
        use = use & ~is_sphere[:, None]
        depth = jnp.where(use, plane_depth, depth)
        normal = jnp.where(use[..., None], facing[..., None] * walls.patch_normal[None], normal)
        point = jnp.where(use[..., None], plane_point, point)
    return depth, normal, point, overflow, sat_overflow


def _planar_patch_rule(walls, verts, tris, owner, chosen, centre):
    """Polyhedra on a planar patch: the plane contact of the vertices that project inside
    the patch (identical to an analytic plane wall, seams of the patch included), on the
    side of the patch the particle's centre ``centre`` (C, 3) is on: a mesh patch is a
    two-sided wall, as it is for spheres (:func:`~jaxbreak.physics.narrowphase.sphere_triangle`)
    and in LIGGGHTS/EDEM.  (One-sided, a particle meeting a plate from behind its normal had
    every vertex "penetrating" at once and was pulled through it: a chute's baffle wound
    the wrong way launched fragments at 100 m/s.)

    Returns ``use`` (C, Q): a penetrating vertex projects inside a candidate triangle of
    the patch; the plane contact's depth (C, Q) and point (C, Q, 3); ``crosses`` (C, Q):
    the particle has vertices on both sides of the patch's plane (where ``use`` is False,
    only those can touch the patch: edge-on at its boundary, the exact SAT's case);
    ``facing`` (C, Q): +1 where the centre is on the normal's side (or on the plane), else
    −1 (the contact normal is ``facing`` x the patch normal)."""
    Q = walls.n_patches
    n_q = walls.patch_normal                                          # (Q, 3)
    p0 = walls.tri[jnp.argmax(walls.tri_owner[:, None] == jnp.arange(Q, dtype=walls.tri_owner.dtype)[None], 0), 0]
    off = jnp.sum(n_q * p0, -1)                                       # (Q,)
    height = jnp.einsum("ck,qk->cq", centre, n_q) - off[None, :]      # (C, Q) centre above the plane
    facing = jnp.where(height >= 0, 1.0, -1.0).astype(verts.dtype)
    # below the plane on the centre's side (negation is exact: the front side's numbers as before)
    pen = facing[..., None] * (off[None, :, None] - jnp.einsum("cvk,qk->cqv", verts, n_q))  # (C, Q, V)
    # barycentric inside-test of each vertex's projection on each selected triangle
    a, b, c = tris[:, :, 0], tris[:, :, 1], tris[:, :, 2]             # (C, k, 3)
    nrm = jnp.cross(b - a, c - a)
    area2 = jnp.sum(nrm * nrm, -1)
    x = verts[:, None, :, :]                                          # (C, 1, V, 3)

    def side(p, q):
        return jnp.einsum("ckvi,cki->ckv", jnp.cross(q[:, :, None] - p[:, :, None], x - p[:, :, None]), nrm)

    inside_tri = (side(a, b) >= 0) & (side(b, c) >= 0) & (side(c, a) >= 0) & (area2 > 0)[..., None]
    inside_tri = inside_tri & chosen[..., None]
    in_q = owner[..., None] == jnp.arange(Q, dtype=owner.dtype)[None, None, :]        # (C, k, Q)
    inside = jnp.einsum("ckv,ckq->cqv", inside_tri.astype(verts.dtype), in_q.astype(verts.dtype)) > 0
    w = jnp.where(inside, jnp.maximum(pen, 0), 0)
    wsum = jnp.sum(w, -1)
    use = wsum > 0
    proj = verts[:, None] + pen[..., None] * (facing[..., None] * n_q[None])[:, :, None, :]
    plane_point = jnp.einsum("cqv,cqvk->cqk", w, proj) / jnp.where(use, wsum, 1)[..., None]
    plane_depth = jnp.max(jnp.where(inside, pen, -jnp.inf), -1)
    crosses = jnp.any(pen > 0, -1) & jnp.any(pen < 0, -1)
    return use, plane_depth, plane_point, crosses, facing
