"""Particle-wall narrow phase: one contact (depth, normal, point) per particle-plane entry.

The wall stage evaluates a flat list of (particle, plane) entries: all C x P of them, or
only those whose bounding sphere reaches the plane (compacted, see
:func:`plane_entries`).  Normals point from the wall into the particle.  Spheres are
exact; a polyhedron's contact with a plane has depth = the deepest vertex penetration and
a point that is the penetration-weighted mean of the penetrating vertices projected on
the plane, which moves continuously as vertices enter and leave (vertex, edge and face
contacts alike) and keeps the stiffness independent of how many vertices touch.
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxbreak.core.compaction import compact_mask
from jaxbreak.core.quaternion import matvec

__all__ = ["plane_contacts", "plane_entries", "plane_heights", "plane_reach", "world_vertices"]


def world_vertices(position, rotation, body_vertices):
    """(B, 3), (B, 3, 3), (B, V, 3) -> (B, V, 3) world-frame vertices."""
    return position[:, None, :] + matvec(rotation[:, None], body_vertices)


def _dot3(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def plane_heights(walls, position):
    """(C, P) signed height [m] of each centroid above each plane (positive: free side)."""
    n, c = walls.plane_normal, walls.plane_point
    offset = _dot3(c, n)
    return (position[:, None, 0] * n[None, :, 0] + position[:, None, 1] * n[None, :, 1]
            + position[:, None, 2] * n[None, :, 2]) - offset[None, :]


def plane_reach(walls, position, bounding_radius, alive, margin=0.0):
    """(C, P) bool: alive particles whose centroid is less than bounding radius + ``margin``
    (scalar or (C,)) [m] above a plane — the only entries that can touch it within that margin."""
    reach = jnp.asarray(bounding_radius) + jnp.asarray(margin)
    return jnp.asarray(alive)[:, None] & (plane_heights(walls, position) < reach[:, None])


def plane_entries(walls, position, bounding_radius, alive, capacity: int | None):
    """The (particle, plane) entries the wall stage evaluates.

    Args:
      position (C, 3), bounding_radius (C,) [m] (sphere radius or circumscribed radius),
      alive (C,);  capacity: static length of the compacted list, or None for all C x P.
    Returns:
      (particle (E,), plane (E,), flat (E,), count): ``flat = particle * P + plane``;
      compacted entries are those whose bounding sphere reaches the plane (the only ones
      that can touch it), padded with particle = C, flat = C * P.  ``count`` is the
      number of such entries (``count > capacity``: entries were dropped, an error).
    """
    C, P = position.shape[0], walls.n_planes
    if capacity is None:
        flat = jnp.arange(C * P, dtype=jnp.int32)
        return flat // P, flat % P, flat, jnp.zeros((), jnp.int32)
    flat, count = compact_mask(plane_reach(walls, position, bounding_radius, alive), capacity)
    particle = jnp.where(flat < C * P, flat // P, C)
    return particle, flat % P, flat, count


def plane_contacts(walls, plane, position, radius, is_sphere, vertices=None, n_vertices=None):
    """Contacts of a flat list of E particle-plane entries.

    Args:
      walls: :class:`~jaxbreak.walls.WallTable`;  plane: (E,) plane index of each entry.
      position: (E, 3) centroids [m];  radius: (E,) sphere radii [m];  is_sphere: (E,) bool.
      vertices: (E, V, 3) world vertices of the entries' particles, or None when the scene
        has no polyhedra;  n_vertices: (E,) how many of them are real (the rest is padding,
        ignored), or None: all.
    Returns:
      depth (E,) [m] (<= 0: no contact), normal (E, 3), point (E, 3) [m].
    """
    n = walls.plane_normal[plane]                                   # (E, 3)
    c = walls.plane_point[plane]
    height = _dot3(position - c, n)                                 # centroid above plane
    sphere_depth = radius - height
    sphere_point = position - height[:, None] * n                   # centroid projected on the plane
    if vertices is None:
        depth, point = sphere_depth, sphere_point
    else:
        pen = -(_dot3(vertices, n[:, None, :]) - _dot3(c, n)[:, None])   # (E, V) penetration per vertex
        if n_vertices is not None:   # padding repeats vertex 0: it must not weigh more
            real = jnp.arange(pen.shape[1], dtype=jnp.int32)[None, :] < n_vertices[:, None]
            pen = jnp.where(real, pen, -jnp.inf)
        poly_depth = jnp.max(pen, axis=-1)
        finite_pen = jnp.where(jnp.isfinite(pen), pen, 0)
        w = jnp.maximum(pen, 0)
        has = jnp.sum(w, axis=-1) > 0
        # deepest vertex when nothing penetrates (only used for masking anyway)
        w = jnp.where(has[:, None], w, jnp.where(pen == poly_depth[:, None], 1.0, 0.0).astype(w.dtype))
        wsum = jnp.sum(w, axis=-1)
        proj = vertices + finite_pen[..., None] * n[:, None, :]          # on the plane
        poly_point = jnp.sum(w[..., None] * proj, axis=1) / wsum[:, None]
        depth = jnp.where(is_sphere, sphere_depth, poly_depth)
        point = jnp.where(is_sphere[:, None], sphere_point, poly_point)
    # Bounded rectangles: ignore contacts whose point falls outside.
    rel = point - c
    half = walls.plane_half[plane]
    inside = (jnp.abs(_dot3(rel, walls.plane_u[plane])) <= half[:, 0]) & \
             (jnp.abs(_dot3(rel, walls.plane_v[plane])) <= half[:, 1])
    # A bounded rectangle is a one-sided plate: a particle whose centroid is behind it (below
    # a belt, say) does not touch it (an infinite plane stays a half-space: nothing may pass).
    bounded = jnp.isfinite(half[:, 0]) | jnp.isfinite(half[:, 1])
    inside = inside & ~(bounded & (height < 0))
    depth = jnp.where(inside, depth, -jnp.ones_like(depth))
    return depth, n, point
