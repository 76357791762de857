"""Particle-wall narrow phase: one contact (depth, normal, point) per particle-plane entry.

The wall stage evaluates a flat list of (particle, plane) entries: all C x P of them, or
only those whose bounding sphere reaches the plane (compacted, see
:func:`plane_entries`).  Normals point from the wall into the particle.  Spheres are
exact; a polyhedron's contact with a plane has depth = the deepest vertex penetration and
a point that is the penetration-weighted mean of the penetrating vertices projected on
the plane, which moves continuously as vertices enter and leave (vertex, edge and face
contacts alike) and keeps the stiffness independent of how many vertices touch.

Bounded rectangles have edges: a sphere past a free rim touches the closest point of the
face (edge and corner contacts, normal through that point); a polyhedron is held by its
vertices over the face (those hanging past a free rim do not count).  Edges shared with a
coplanar rectangle (seams of a tiled floor, ``WallTable.plane_open``) give no edge contact:
the neighbour has the face contact.  A rim edge cutting into a polyhedron's face with no
vertex over the plate (a particle tipping over the end of a belt) is found by
:func:`rim_candidates` and evaluated exactly by :func:`rim_contacts` (the separating-axis
test against the rectangle's two triangles, as the mesh patches' fallback), on a short
compacted list in the wall stage.  Not covered: strips (a rectangle with an infinite
extent), and a particle whose centroid has sunk below the plate's plane (one-sided plates).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbreak.core.compaction import compact_mask
from jaxbreak.core.quaternion import matvec
from jaxbreak.physics import narrowphase as nph

__all__ = ["plane_contacts", "plane_entries", "plane_heights", "plane_reach", "rectangle_triangles", "rim_candidates",
           "rim_contacts", "world_vertices"]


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


def _weighted_sum(w, points):
    """(E, 3): the sums over V of ``w`` (E, V) times ``points`` (E, V, 3), per component
    over the last axis: XLA CPU's reduction over the middle axis of (E, V, 3) took 2 ms a
    step for 786 entries of 98 vertices."""
    return jnp.stack([jnp.sum(w * points[..., k], axis=-1) for k in range(3)], axis=-1)


def _infinite_plane_contacts(walls, plane, position, radius, is_sphere, vertices, n_vertices):
    """:func:`plane_contacts` of scenes whose planes are all unbounded (static
    ``walls.bounded`` False): no bounds, edges or seams to evaluate."""
    n = walls.plane_normal[plane]
    c = walls.plane_point[plane]
    height = _dot3(position - c, n)
    sphere_depth = radius - height
    sphere_point = position - height[:, None] * n
    if vertices is None:
        return sphere_depth, n, sphere_point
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
    poly_point = _weighted_sum(w, proj) / wsum[:, None]
    return (jnp.where(is_sphere, sphere_depth, poly_depth), n,
            jnp.where(is_sphere[:, None], sphere_point, poly_point))


def _beyond(half, is_open, a, b):
    """(past any edge, past a free rim, past a seam) of in-plane coordinates ``a``, ``b``
    (E,) or (E, V) of rectangles with half extents ``half`` (E, 2) and free rims
    ``is_open`` (E, 4) (+u, -u, +v, -v)."""
    shape = (half.shape[0],) + (1,) * (a.ndim - 1)
    hu, hv = half[:, 0].reshape(shape), half[:, 1].reshape(shape)
    past = (a > hu, a < -hu, b > hv, b < -hv)
    op = [is_open[:, k].reshape(shape) for k in range(4)]
    rim = (past[0] & op[0]) | (past[1] & op[1]) | (past[2] & op[2]) | (past[3] & op[3])
    # a point exactly on a seam belongs to one tile only: the + sides are half-open
    seam = ((a >= hu) & ~op[0]) | (past[1] & ~op[1]) | ((b >= hv) & ~op[2]) | (past[3] & ~op[3])
    return past[0] | past[1] | past[2] | past[3], rim, seam


def plane_contacts(walls, plane, position, radius, is_sphere, vertices=None, n_vertices=None):
    """Contacts of a flat list of E particle-plane entries.

    Args:
      walls: :class:`~jaxbreak.walls.WallTable`;  plane: (E,) plane index of each entry.
      position: (E, 3) centroids [m];  radius: (E,) sphere radii [m];  is_sphere: (E,) bool.
      vertices: (E, V, 3) world vertices of the entries' particles, or None when the scene
        has no polyhedra;  n_vertices: (E,) how many of them are real (the rest is padding,
        ignored), or None: all.
    Returns:
      depth (E,) [m] (<= 0: no contact), normal (E, 3) (the plane's; for a sphere past a
      free rim, from the closest rim point to its centre), point (E, 3) [m] (on the face).
    """
    if not walls.bounded:
        return _infinite_plane_contacts(walls, plane, position, radius, is_sphere, vertices, n_vertices)
    n = walls.plane_normal[plane]                                   # (E, 3)
    c = walls.plane_point[plane]
    u, v = walls.plane_u[plane], walls.plane_v[plane]
    half = walls.plane_half[plane]
    is_open = walls.plane_open[plane]                               # (E, 4) +u, -u, +v, -v rims
    height = _dot3(position - c, n)                                 # centroid above plane
    rel_c = position - c
    a_c, b_c = _dot3(rel_c, u), _dot3(rel_c, v)

    beyond = lambda a, b: _beyond(half, is_open, a, b)

    # Spheres: the closest point of the bounded face (face, edge or corner contact).  Past a
    # free rim the contact is with the rim itself: depth R - |x - q|, normal (x - q)/|x - q|,
    # q the centre clamped to the rectangle, so a sphere whose centre is past the edge but
    # still overlapping is pushed off the rim (a floor with a hole is not one diameter wider).
    # Past a seam (a coplanar rectangle continues the face) the neighbour has the contact.
    past_c, _, seam_c = beyond(a_c, b_c)
    q = c + jnp.clip(a_c, -half[:, 0], half[:, 0])[:, None] * u + jnp.clip(b_c, -half[:, 1], half[:, 1])[:, None] * v
    d = position - q
    dist = jnp.sqrt(jnp.maximum(_dot3(d, d), 1e-300))
    sphere_depth = jnp.where(past_c, radius - dist, radius - height)
    sphere_normal = jnp.where(past_c[:, None], d / dist[:, None], n)
    sphere_point = jnp.where(past_c[:, None], q, position - height[:, None] * n)    # on the face
    sphere_ok = ~seam_c
    if vertices is None:
        depth, point, normal, ok = sphere_depth, sphere_point, sphere_normal, sphere_ok
    else:
        pen = -(_dot3(vertices, n[:, None, :]) - _dot3(c, n)[:, None])   # (E, V) penetration per vertex
        use = jnp.ones(pen.shape, bool)
        if n_vertices is not None:   # padding repeats vertex 0: it must not weigh more
            use = jnp.arange(pen.shape[1], dtype=jnp.int32)[None, :] < n_vertices[:, None]
        finite_pen = jnp.where(use, pen, 0)
        proj = vertices + finite_pen[..., None] * n[:, None, :]          # on the plane
        # Polyhedra: only the vertices over the face or past a seam count (a vertex hanging
        # past a free rim is not held by the plate): depth = the deepest, point = their
        # penetration-weighted mean projected on the plane; a point past a seam belongs to
        # the neighbour.  Infinite planes: every vertex.
        rel_v = proj - c[:, None, :]
        _, rim_v, _ = beyond(_dot3(rel_v, u[:, None, :]), _dot3(rel_v, v[:, None, :]))
        pen = jnp.where(use & ~rim_v, pen, -jnp.inf)
        poly_depth = jnp.max(pen, axis=-1)
        w = jnp.maximum(pen, 0)
        has = jnp.sum(w, axis=-1) > 0
        # deepest vertex when nothing penetrates (only used for masking anyway)
        w = jnp.where(has[:, None], w, jnp.where(pen == poly_depth[:, None], 1.0, 0.0).astype(w.dtype))
        wsum = jnp.sum(w, axis=-1)
        poly_point = _weighted_sum(w, proj) / jnp.where(wsum > 0, wsum, 1)[:, None]
        poly_depth = jnp.where(jnp.isfinite(poly_depth), poly_depth, -1)
        rel_p = poly_point - c
        _, _, seam_p = beyond(_dot3(rel_p, u), _dot3(rel_p, v))
        depth = jnp.where(is_sphere, sphere_depth, poly_depth)
        point = jnp.where(is_sphere[:, None], sphere_point, poly_point)
        normal = jnp.where(is_sphere[:, None], sphere_normal, n)
        ok = jnp.where(is_sphere, sphere_ok, ~seam_p)
    # A bounded rectangle is a one-sided plate: a particle whose centroid is behind it (below
    # a belt, say) does not touch it (an infinite plane stays a half-space: nothing may pass).
    bounded = jnp.isfinite(half[:, 0]) | jnp.isfinite(half[:, 1])
    ok = ok & ~(bounded & (height < 0))
    depth = jnp.where(ok, depth, -jnp.ones_like(depth))
    return depth, normal, point


def rim_candidates(walls, plane, position, bounding_radius, is_sphere, depth, vertices, n_vertices=None):
    """(E,) bool: the polyhedron entries the vertex rule of :func:`plane_contacts` leaves
    without a contact (``depth`` <= 0) that can still touch the plate through a free rim —
    a rim edge cutting into one of the particle's faces with no vertex over the plate (a
    particle tipping over the end of a belt).  Such an entry: a bounded rectangle (both
    extents finite), centroid on the free side, a free rim within the bounding radius of
    the centroid, and a vertex below the plate's plane.  :func:`rim_contacts` evaluates them."""
    n, c = walls.plane_normal[plane], walls.plane_point[plane]
    u, v, half, is_open = walls.plane_u[plane], walls.plane_v[plane], walls.plane_half[plane], walls.plane_open[plane]
    rel = position - c
    height, a, b = _dot3(rel, n), _dot3(rel, u), _dot3(rel, v)
    hu, hv = half[:, 0], half[:, 1]
    finite = jnp.isfinite(hu) & jnp.isfinite(hv)
    hu_f, hv_f = jnp.where(finite, hu, 0), jnp.where(finite, hv, 0)
    # squared in-plane distance of the centroid to each rim segment (+u, -u, +v, -v)
    along_v = (b - jnp.clip(b, -hv_f, hv_f)) ** 2
    along_u = (a - jnp.clip(a, -hu_f, hu_f)) ** 2
    rims = jnp.stack([(a - hu_f) ** 2 + along_v, (a + hu_f) ** 2 + along_v,
                      (b - hv_f) ** 2 + along_u, (b + hv_f) ** 2 + along_u], -1)
    near = jnp.any(is_open & (rims + (height * height)[:, None] < (bounding_radius * bounding_radius)[:, None]), -1)
    pen = _dot3(c, n)[:, None] - _dot3(vertices, n[:, None, :])          # (E, V) below the plane
    if n_vertices is not None:
        pen = jnp.where(jnp.arange(pen.shape[1], dtype=jnp.int32)[None, :] < n_vertices[:, None], pen, -1)
    return (~is_sphere) & finite & (height >= 0) & near & (depth <= 0) & jnp.any(pen > 0, -1)


def rectangle_triangles(walls, plane):
    """(E, 2, 3, 3): the two triangles (corners −−, +−, ++ and −−, ++, −+ in (u, v)) of
    the bounded rectangles ``plane`` (E,) (both extents finite)."""
    c, u, v, half = walls.plane_point[plane], walls.plane_u[plane], walls.plane_v[plane], walls.plane_half[plane]
    du, dv = half[:, :1] * u, half[:, 1:] * v
    mm, pm, pp, mp = c - du - dv, c + du - dv, c + du + dv, c - du + dv
    return jnp.stack([jnp.stack([mm, pm, pp], 1), jnp.stack([mm, pp, mp], 1)], 1)


def rim_contacts(walls, plane, features):
    """Exact contacts of R polyhedron entries with their rectangles (the rim fallback of
    :func:`rim_candidates`): the separating-axis contact with each of the rectangle's two
    triangles (:func:`~jaxbreak.physics.narrowphase.polyhedron_triangle`, as the mesh
    patches' fallback at a patch boundary), the deeper one, with its intersection point
    (on the rim where the rim cuts a face).  A contact whose point lies
    past a seam belongs to the coplanar neighbour and is dropped.

    Args: plane (R,);  features: the entries' world-frame feature dicts (leading axis R).
    Returns depth (R,) [m] (<= 0: none), normal (R, 3) (from the plate into the particle),
    point (R, 3) [m]."""
    tris = rectangle_triangles(walls, plane)                                      # (R, 2, 3, 3)
    # the intersection point (the rim's clipped segment counts): the vertex candidates alone
    # have none for a rim inside a face, and would put the point between rim and face centre
    d, nrm, pt = jax.vmap(lambda f, ts: jax.vmap(lambda t: nph.polyhedron_triangle(
        f, t, contact_point="intersection"))(ts))(features, tris)                  # (R, 2), (R, 2, 3)
    best = jnp.argmax(d, axis=1)
    depth = jnp.take_along_axis(d, best[:, None], 1)[:, 0]
    normal = jnp.take_along_axis(nrm, best[:, None, None], 1)[:, 0]
    point = jnp.take_along_axis(pt, best[:, None, None], 1)[:, 0]
    rel = point - walls.plane_point[plane]
    _, _, seam = _beyond(walls.plane_half[plane], walls.plane_open[plane],
                         _dot3(rel, walls.plane_u[plane]), _dot3(rel, walls.plane_v[plane]))
    return jnp.where(seam, -jnp.ones_like(depth), depth), normal, point
