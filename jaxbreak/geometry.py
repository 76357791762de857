"""Particle-wall narrow phase: one contact (depth, normal, point) per particle and wall.

Normals point from the wall into the particle.  Spheres are exact; a polyhedron's contact
with a plane has depth = the deepest vertex penetration and a point that is the
penetration-weighted mean of the penetrating vertices projected on the plane, which moves
continuously as vertices enter and leave (vertex, edge and face contacts alike) and keeps
the stiffness independent of how many vertices touch.
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["plane_contacts", "world_vertices"]


def world_vertices(position, rotation, body_vertices):
    """(C, 3), (C, 3, 3), (C, V, 3) -> (C, V, 3) world-frame vertices."""
    return position[:, None, :] + jnp.einsum("cij,cvj->cvi", rotation, body_vertices)


def plane_contacts(walls, position, radius, is_sphere, vertices=None):
    """Contacts of C particles with the P planes/rectangles of ``walls``.

    Args:
      walls: :class:`~jaxbreak.walls.WallTable`.
      position: (C, 3) centroids [m];  radius: (C,) sphere radii [m];  is_sphere: (C,) bool.
      vertices: (C, V, 3) world vertices of polyhedra, or None when the scene has none.
    Returns:
      depth (C, P) [m] (<= 0: no contact), normal (C, P, 3), point (C, P, 3) [m].
    """
    n = walls.plane_normal                               # (P, 3)
    c = walls.plane_point
    height = jnp.einsum("cpk,pk->cp", position[:, None, :] - c[None], n)   # centroid above plane
    sphere_depth = radius[:, None] - height
    sphere_point = position[:, None, :] - height[..., None] * n[None]   # centroid projected on the plane
    if vertices is None:
        depth, point = sphere_depth, sphere_point
    else:
        vh = jnp.einsum("cvk,pk->cpv", vertices, n) - jnp.einsum("pk,pk->p", c, n)[None, :, None]
        pen = -vh                                            # (C, P, V) penetration per vertex
        poly_depth = jnp.max(pen, axis=-1)
        w = jnp.maximum(pen, 0)
        wsum = jnp.sum(w, axis=-1)
        has = wsum > 0
        # deepest vertex when nothing penetrates (only used for masking anyway)
        w = jnp.where(has[..., None], w, jnp.where(pen == poly_depth[..., None], 1.0, 0.0).astype(w.dtype))
        wsum = jnp.sum(w, axis=-1)
        proj = vertices[:, None, :, :] + pen[..., None] * n[None, :, None, :]          # on the plane
        poly_point = jnp.einsum("cpv,cpvk->cpk", w, proj) / wsum[..., None]
        depth = jnp.where(is_sphere[:, None], sphere_depth, poly_depth)
        point = jnp.where(is_sphere[:, None, None], sphere_point, poly_point)
    # Bounded rectangles: ignore contacts whose point falls outside.
    rel = point - c[None]
    inside = (jnp.abs(jnp.einsum("cpk,pk->cp", rel, walls.plane_u)) <= walls.plane_half[None, :, 0]) & \
             (jnp.abs(jnp.einsum("cpk,pk->cp", rel, walls.plane_v)) <= walls.plane_half[None, :, 1])
    # A bounded rectangle is a one-sided plate: a particle whose centroid is behind it (below
    # a belt, say) does not touch it (an infinite plane stays a half-space: nothing may pass).
    bounded = jnp.isfinite(walls.plane_half[None, :, 0]) | jnp.isfinite(walls.plane_half[None, :, 1])
    inside = inside & ~(bounded & (height < 0))
    depth = jnp.where(inside, depth, -jnp.ones_like(depth))
    normal = jnp.broadcast_to(n[None], point.shape)
    return depth, normal, point
