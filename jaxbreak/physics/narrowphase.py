"""Narrow-phase contact geometry: one contact (depth, normal, point) per pair.

Every pair function is pure, jittable and vmappable (write it for one pair, ``jax.vmap``
it over a batch) and returns ``(depth, normal, point)``:

* ``depth`` > 0 is overlap.  For separated pairs it is <= 0 (a lower bound of minus the
  gap, documented per function); the caller masks.
* ``normal`` is a unit vector pointing FROM body A TO body B: translating B by
  ``depth * normal`` removes the overlap, and the force on B is ``+F_n * normal``.
* ``point`` is a contact point in world coordinates (near the middle of the overlap
  region; see each function).

All inputs are in world coordinates.  Float arrays take their dtype from the inputs (no
float64 literals), so float32 and float64 both work under strict dtype promotion.
Degenerate configurations (touching, coincident centres, parallel edges, zero-area
triangles) are evaluated on safe stand-in values and selected with ``jnp.where``, so they
never produce NaN values or NaN gradients.

Functions
---------
``sphere_sphere``, ``sphere_polyhedron``, ``sphere_triangle``,
``polyhedron_polyhedron`` (``sat_full`` / ``sat_gauss`` give depth and normal only),
``polyhedron_triangle``, ``polyhedron_plane``, plus ``closest_point_triangle``.
Host side: ``polyhedron_features`` (numpy, body frame) and ``transform_features`` (jnp,
body -> world), ``stack_features``.

Feature layout (``polyhedron_features``; every key is an array, the dict is a pytree)
------------------------------------------------------------------------------------
==================  =========  ==========================================================
``vertices``        (V, 3)     hull vertices; padded by repeating vertex 0
``vertex_mask``     (V,)       True for real vertices
``face_normals``    (F, 3)     unit outward normals of the *merged* (coplanar triangles
                               joined) faces; padded by repeating face 0
``face_offsets``    (F,)       d with ``n . x <= d`` inside (d = max_v n . v)
``face_mask``       (F,)
``edges``           (E, 2)     int32 vertex indices of the real edges (between two
                               different merged faces); padded by repeating edge 0
``edge_faces``      (E, 2)     int32 indices of the two faces adjacent to each edge
``edge_mask``       (E,)
``edge_dirs``       (D, 3)     unit edge directions, deduplicated (parallel and
                               anti-parallel edges merged); padded by repeating dir 0
``edge_dir_mask``   (D,)
``triangles``       (T, 3)     int32 outward-wound hull triangles (for exterior closest
                               points); padded by repeating triangle 0
``triangle_mask``   (T,)
==================  =========  ==========================================================

Maxima / minima / support values never need the masks (padding repeats real entries);
only the contact-point sums of ``polyhedron_polyhedron`` use them (a repeated vertex would
otherwise count twice).

Polyhedron-polyhedron: why SAT (and not GJK/EPA)
------------------------------------------------
For convex polytopes A, B the overlap along a unit direction u is the support function
of the Minkowski difference, ``h(u) = max_A u.x - min_B u.x``.  The penetration depth
(minimum translational distance) is ``min_u h(u)`` and the minimum is attained at a facet
normal of ``A - B``; those facet normals are the face normals of A, minus the face
normals of B, and (some of) the cross products of an edge of A with an edge of B.  So
the separating-axis test (SAT) -- the minimum of ``h`` over these candidate axes -- gives
the *exact* depth and normal.  Every candidate value is a true support value (an upper
bound of the depth), so extra or duplicated candidates are harmless and the evaluation
is a fixed-size, branch-free reduction: ideal for ``jit``/``vmap`` on accelerators.
GJK/EPA instead iterate a data-dependent number of times with a growing polytope (EPA),
which maps to ``while_loop``s whose cost is set by the worst pair in a batch and whose
gradient is awkward.  Two SAT flavours are provided:

* ``sat_full`` (``method="full"``): all pairs of *unique* edge directions, both signs,
  each axis evaluated by projecting all vertices.  Cost ``~ D_a D_b (V_a + V_b)``
  multiply-adds.  Needs only (vertices, face normals, edge directions); used for
  triangles.
* ``sat_gauss`` (``method="gauss"``, default): the edge pairs whose arcs intersect on the
  Gauss map are exactly the edge pairs that form a facet of ``A - B``; for those the
  support points are the edges themselves, so ``h`` is one dot product.  The Gauss-map
  test is 4 dot products per pair, with no vertex projection: about 5-8x fewer flops
  and no ``(D_a D_b, V)`` intermediate.  Needs ``edges`` and ``edge_faces``.

Near-parallel edge pairs (``|e_a x e_b| < sqrt(eps) |e_a||e_b|``) are skipped: for exactly
parallel edges the Minkowski "face" degenerates to an edge whose neighbouring facets are
face normals already in the set, so the skip costs at most ``~sqrt(eps) * size`` in the
depth.

Separated pairs: the SAT value is negative and ``-depth`` is a lower bound of the true
gap (the gap is attained at a vertex-vertex or other non-facet direction in general).

Contact point (polyhedron-polyhedron, polyhedron-triangle)
-----------------------------------------------------------
A weighted mean of the vertices of the intersection polytope of each body with the other
body dilated by ``tau = max(depth, 0)`` (all face planes pushed out by tau):

* vertices of A inside ``B_tau`` (and of B inside ``A_tau``), weight
  ``clip(m, 0, tau)`` with m the vertex's slack in ``B_tau`` (min over faces);
* the points where an edge of A enters and leaves ``B_tau`` (Cyrus-Beck clipping of the
  edge against all face planes of ``B_tau``: ``t_in = max`` of the entering parameters,
  ``t_out = min`` of the leaving ones), weights ``clip(min(t_in L, (t_out - t_in) L), 0,
  tau)`` and ``clip(min((1 - t_out) L, (t_out - t_in) L), 0, tau)`` (L = edge length),
  and the same for B's edges against ``A_tau``.

Robust candidates all weigh tau (the point is essentially the mean of those vertices)
and a weight fades to 0 over a length tau exactly where its candidate appears or
disappears (a vertex reaching the dilated surface, a clipped point reaching the edge's
end, a clipped segment shrinking to nothing), so the point moves continuously; ``t_in``
and ``t_out`` are continuous when the entering face changes.  The dilation makes the
construction robust in exactly aligned configurations (equal boxes stacked flush: edges
lying in the other body's face planes) and it is also defined for face-face contacts in
which no vertex is inside the other body (crossed bars).  The point is symmetric in A
and B and lies in ``A_tau n B_tau``; for a flat contact it sits on the mid plane of the
dilated layer (for a wall: on the wall plane).  Moving the point along the normal does
not change the torque of a normal force, so only its lateral position matters for the
normal force.  Duplicated (padding) faces are harmless (repeated constraints); padding
vertices and edges are excluded with ``vertex_mask`` / ``edge_mask``.  Cost
``~ (5 V_a + 10 E_a) F_b + (5 V_b + 10 E_b) F_a`` flops.  If no candidate has weight
(separated, or touching with depth 0) the midpoint of the two support features
(centroids of the extreme vertices) along the normal is returned.

``contact_point="vertices"`` keeps only the vertex candidates (cost ``~ 5 V_a F_b + 5 V_b
F_a``): close to the default when vertices carry the contact (vertex-face, a box resting
on a larger face), but edge-edge contacts and face-face contacts with no vertex inside the
other body (crossed bars) then fall back to the support midpoint, which jumps when
that fallback switches on or off.

Cost per pair (flops, defaults) for 32-vertex particles: simple polyhedra (Voronoi-like,
~48 edges, ~18 faces, ~48 unique edge directions): face axes 2*18*64*5 ~ 12k, Gauss-map
edge axes 48*48*~60 ~ 140k (``sat_full``: 48*48*(~20 + 64*5 + 128) ~ 1.1M), contact point
~2*(5*32 + 10*48)*18 ~ 25k: ~ 0.18 MFLOP.  Triangulated 32-vertex hulls (60 faces, 90
edges): ~ 36k + 90*90*60 ~ 490k + ~2*(160 + 900)*60 ~ 130k: ~ 0.65 MFLOP (``sat_full``
~ 3.8 MFLOP).  Intermediates are O(E_a E_b) (Gauss) or O(D_a D_b (V_a + V_b)) (full).
"""
from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from scipy.spatial import ConvexHull

__all__ = [
    "sphere_sphere",
    "sphere_polyhedron",
    "sphere_triangle",
    "closest_point_triangle",
    "sat_full",
    "sat_gauss",
    "polyhedron_polyhedron",
    "polyhedron_triangle",
    "polyhedron_plane",
    "intersection_point",
    "polyhedron_features",
    "transform_features",
    "stack_features",
    "FLOAT_KEYS",
]

FLOAT_KEYS = ("vertices", "face_normals", "face_offsets", "edge_dirs")
_HI = jax.lax.Precision.HIGHEST


# ----------------------------------------------------------------------------- helpers
def _eps(x) -> float:
    return float(jnp.finfo(jnp.asarray(x).dtype).eps)


def _tiny(x) -> float:
    return float(jnp.finfo(jnp.asarray(x).dtype).tiny)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def _pair_dot(x, y):
    """(n,3), (m,3) -> (n,m) dot products (elementwise: exact f32, fusable, no TF32)."""
    return jnp.sum(x[:, None, :] * y[None, :, :], axis=-1)


def _safe_norm(v, threshold_sq):
    """|v| and ``ok = |v|^2 > threshold_sq``; |v| is 0 (with zero gradient) where not ok."""
    sq = _dot(v, v)
    ok = sq > threshold_sq
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1)), 0), ok


def _unit_z(v):
    return jnp.zeros_like(v).at[..., 2].set(1)


def _normalize(v, threshold_sq, fallback):
    n, ok = _safe_norm(v, threshold_sq)
    return jnp.where(ok[..., None], v / jnp.where(ok, n, 1)[..., None], fallback), ok


# ----------------------------------------------------------------------------- spheres
def sphere_sphere(center_a, radius_a, center_b, radius_b):
    """Sphere A - sphere B.

    depth = r_a + r_b - |c_b - c_a| (exact signed gap when negative); normal = unit
    (c_b - c_a) (+z for coincident centres); point = middle of the overlap segment on the
    centre line.
    """
    d = center_b - center_a
    thr = (_eps(d) * (radius_a + radius_b)) ** 2
    normal, _ = _normalize(d, thr, _unit_z(d))
    dist = _dot(d, normal)
    depth = radius_a + radius_b - dist
    point = center_a + normal * (radius_a - 0.5 * depth)
    return depth, normal, point


def _closest_point_segment(p, a, b):
    ab = b - a
    den = _dot(ab, ab)
    ok = den > 0
    t = jnp.clip(_dot(p - a, ab) / jnp.where(ok, den, 1), 0, 1)
    t = jnp.where(ok, t, 0)
    return a + t[..., None] * ab


def closest_point_triangle(p, tri):
    """Closest point to ``p`` (..., 3) on the triangle ``tri`` (..., 3, 3) (broadcasts).

    Projection onto the plane if it falls inside, otherwise the closest of the three
    edge segments.  Degenerate (zero-area) triangles use the segments only.
    """
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac = b - a, c - a
    n = jnp.cross(ab, ac)
    nn = _dot(n, n)
    scale = _dot(ab, ab) + _dot(ac, ac)
    ok = nn > (_eps(p) * scale) ** 2
    q = p - n * (_dot(n, p - a) / jnp.where(ok, nn, 1))[..., None]
    inside = (ok & (_dot(jnp.cross(b - a, q - a), n) >= 0)
              & (_dot(jnp.cross(c - b, q - b), n) >= 0)
              & (_dot(jnp.cross(a - c, q - c), n) >= 0))
    s = jnp.stack([_closest_point_segment(p, a, b), _closest_point_segment(p, b, c),
                   _closest_point_segment(p, c, a)], axis=-2)
    d2 = _dot(s - p[..., None, :], s - p[..., None, :])
    k = jnp.argmin(d2, axis=-1)
    best = jnp.take_along_axis(s, k[..., None, None], axis=-2)[..., 0, :]
    return jnp.where(inside[..., None], q, best)


def _triangle_normal(tri):
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    n = jnp.cross(e1, e2)
    thr = (_eps(tri) * (_dot(e1, e1) + _dot(e2, e2))) ** 2 + _tiny(tri)
    return _normalize(n, thr, _unit_z(n))[0]


def sphere_triangle(center, radius, tri):
    """Triangle (body A, a two-sided wall) - sphere (body B).

    Args:
      center: (3,) sphere centre; radius: scalar; tri: (3, 3) triangle vertices (rows).
    Returns:
      depth = radius - distance(centre, triangle); normal from the closest point on the
      triangle to the centre (the triangle's normal, oriented towards the centre, when
      the centre lies on the triangle); point = middle of the overlap segment.
    """
    q = closest_point_triangle(center, tri)
    v = center - q
    size = jnp.sqrt(_dot(tri[1] - tri[0], tri[1] - tri[0]) + _dot(tri[2] - tri[0], tri[2] - tri[0]))
    thr = (_eps(v) * (radius + size)) ** 2 + _tiny(v)
    nt = _triangle_normal(tri)
    nt = jnp.where(_dot(nt, v) < 0, -nt, nt)
    normal, _ = _normalize(v, thr, nt)
    dist = _dot(v, normal)
    depth = radius - dist
    point = center - normal * (radius - 0.5 * depth)
    return depth, normal, point


def sphere_polyhedron(center, radius, vertices, face_normals, face_offsets, triangles):
    """Sphere (body A) - convex polyhedron (body B), exact.

    Args:
      center (3,), radius: the sphere.
      vertices (V, 3), face_normals (F, 3), face_offsets (F,): the polyhedron (world
        frame, ``n . x <= d`` inside); triangles (T, 3) int: its hull triangulation
        (all from ``transform_features``; padding by repetition is harmless).
    Returns:
      Centre inside: ``depth = r - s`` with s = max face slack (< 0), normal = -(outward
      normal of the nearest face).  Centre outside: ``depth = r - dist`` to the closest
      boundary point q (face, edge or vertex, min over triangles), normal = unit(q - c).
      The normal points from the sphere into the polyhedron.  point = middle of the
      overlap segment along the normal.
    """
    s_f = _dot(face_normals, center) - face_offsets
    i_f = jnp.argmax(s_f)
    s = s_f[i_f]
    n_f = face_normals[i_f]
    q_t = closest_point_triangle(center, vertices[triangles])
    d2 = _dot(q_t - center, q_t - center)
    q = q_t[jnp.argmin(d2)]
    v = q - center
    thr = (_eps(v) * radius) ** 2 + _tiny(v)
    n_out, ok = _normalize(v, thr, -n_f)
    dist = _dot(v, n_out)
    inside = s <= 0
    depth = jnp.where(inside, radius - s, radius - dist)
    normal = jnp.where((inside | ~ok)[..., None], -n_f, n_out)
    point = center + normal * (radius - 0.5 * depth)
    return depth, normal, point


# ----------------------------------------------------------------------------- SAT
def _face_axes(verts_a, normals_a, verts_b, normals_b):
    """Overlap along A's outward normals and along minus B's outward normals."""
    h_a = jnp.max(_pair_dot(verts_a, normals_a), 0) - jnp.min(_pair_dot(verts_b, normals_a), 0)
    h_b = jnp.max(_pair_dot(verts_b, normals_b), 0) - jnp.min(_pair_dot(verts_a, normals_b), 0)
    return jnp.concatenate([h_a, h_b]), jnp.concatenate([normals_a, -normals_b], 0)


def _select(h, axes):
    k = jnp.argmin(h)
    return h[k], axes[k]


def sat_full(verts_a, face_normals_a, edge_dirs_a, verts_b, face_normals_b, edge_dirs_b):
    """Exact penetration depth and normal (A -> B) of two convex polytopes by SAT.

    Candidate axes: A's face normals, minus B's face normals, and ``+-unit(e_a x e_b)``
    for every pair of edge directions (parallel pairs skipped).  Each is scored by the
    support overlap ``h(u) = max_A u.x - min_B u.x``; the minimum is the depth.  Works for
    degenerate (flat) bodies such as triangles given both face normals.

    Returns:
      (depth, normal).
    """
    h_f, axes_f = _face_axes(verts_a, face_normals_a, verts_b, face_normals_b)
    c = jnp.cross(edge_dirs_a[:, None, :], edge_dirs_b[None, :, :]).reshape(-1, 3)
    scale = (_dot(edge_dirs_a, edge_dirs_a)[:, None] * _dot(edge_dirs_b, edge_dirs_b)[None, :]).reshape(-1)
    c2 = _dot(c, c)
    valid = c2 > _eps(c) * scale + _tiny(c)
    u = c / jnp.sqrt(jnp.where(valid, c2, 1))[:, None]
    pa, pb = _pair_dot(verts_a, u), _pair_dot(verts_b, u)
    h_p = jnp.where(valid, jnp.max(pa, 0) - jnp.min(pb, 0), jnp.inf)
    h_m = jnp.where(valid, jnp.max(pb, 0) - jnp.min(pa, 0), jnp.inf)
    return _select(jnp.concatenate([h_f, h_p, h_m]), jnp.concatenate([axes_f, u, -u], 0))


def sat_gauss(verts_a, face_normals_a, edges_a, edge_faces_a,
              verts_b, face_normals_b, edges_b, edge_faces_b):
    """Exact penetration depth and normal (A -> B) by SAT with Gauss-map edge culling.

    An edge of A (adjacent outward face normals a, b) and an edge of B (c, d) give a facet
    of ``A - B`` iff the great arcs a-b and (-c)-(-d) intersect.  With ``n_ab = a x b``,
    ``n_cd = c x d`` (either sign convention of c, d gives the same cross product) the
    minor arcs a-b and c'-d' (c' = -c, d' = -d) intersect iff
    ``(c'.n_ab)(d'.n_ab) < 0`` (c', d' on both sides of a-b's plane),
    ``(a.n_cd)(b.n_cd) < 0`` and ``(b.n_cd)(d'.n_ab) < 0`` (the two crossing points on
    the common line are the same, not antipodal: with x on arc a-b and y on arc c'-d',
    ``sign(x.m) = -sign(b.n_cd)`` and ``sign(y.m) = sign(d'.n_ab)`` for
    ``m = n_ab x n_cd``).  For such a pair the axis is ``u = unit(e_a x e_b)`` oriented
    along ``a + b`` and ``h(u) = u.(p_a - p_b)`` with p_a, p_b any points of the edges.

    Args:
      verts (V, 3), face_normals (F, 3), edges (E, 2) int, edge_faces (E, 2) int per body.
    Returns:
      (depth, normal).
    """
    h_f, axes_f = _face_axes(verts_a, face_normals_a, verts_b, face_normals_b)
    a, b = face_normals_a[edge_faces_a[:, 0]], face_normals_a[edge_faces_a[:, 1]]
    c, d = -face_normals_b[edge_faces_b[:, 0]], -face_normals_b[edge_faces_b[:, 1]]
    n_ab, n_cd = jnp.cross(a, b), jnp.cross(c, d)
    cn, dn = _pair_dot(n_ab, c), _pair_dot(n_ab, d)
    an, bn = _pair_dot(a, n_cd), _pair_dot(b, n_cd)
    facet = (cn * dn < 0) & (an * bn < 0) & (bn * dn < 0)
    pa = verts_a[edges_a[:, 0]]
    ea = verts_a[edges_a[:, 1]] - pa
    pb = verts_b[edges_b[:, 0]]
    eb = verts_b[edges_b[:, 1]] - pb
    u = jnp.cross(ea[:, None, :], eb[None, :, :])                       # (Ea, Eb, 3)
    u2 = _dot(u, u)
    scale = _dot(ea, ea)[:, None] * _dot(eb, eb)[None, :]
    valid = facet & (u2 > _eps(u) * scale + _tiny(u))
    u = u / jnp.sqrt(jnp.where(valid, u2, 1))[..., None]
    u = jnp.where((_dot(u, (a + b)[:, None, :]) < 0)[..., None], -u, u)
    h_e = jnp.where(valid, _dot(u, pa[:, None, :] - pb[None, :, :]), jnp.inf)
    return _select(jnp.concatenate([h_f, h_e.reshape(-1)]),
                   jnp.concatenate([axes_f, u.reshape(-1, 3)], 0))


# ----------------------------------------------------------------------------- contact point
def _support_centroid(v, vmask, u):
    """Mean of the (masked) vertices within sqrt(eps) * max|x| of max u.x (ties robust)."""
    s = jnp.where(vmask, _dot(v, u), -jnp.inf)
    top = jnp.max(s)
    band = jnp.sqrt(_eps(v)) * jnp.max(jnp.abs(v)) + _tiny(v)
    w = jnp.where(vmask & (s >= top - band), 1, 0).astype(v.dtype)
    return jnp.sum(w[:, None] * v, 0) / jnp.sum(w)


def _candidates(va, vmask_a, edges_a, emask_a, nb, db, tau, with_edges):
    """Weight and weighted position sums of A's candidates against ``B_tau`` (see the
    module docstring): A's vertices inside ``B_tau`` and A's edges clipped by it."""
    sv = db + tau - jnp.sum(va[:, None, :] * nb[None, :, :], -1)      # (V, F) slacks in B_tau
    w_v = jnp.where(vmask_a, jnp.clip(jnp.min(sv, -1), 0, tau), 0)
    if not with_edges:
        return jnp.sum(w_v), jnp.sum(w_v[:, None] * va, 0)
    s0, s1 = sv[edges_a[:, 0]], sv[edges_a[:, 1]]                      # (E, F)
    n0, n1 = s0 < 0, s1 < 0
    cross = n0 != n1
    tc = jnp.where(cross, s0 / jnp.where(cross, s0 - s1, 1), 0)
    t_in = jnp.max(jnp.where(n0, jnp.where(n1, 1, tc), 0), -1)
    t_out = jnp.min(jnp.where(n1, jnp.where(n0, 0, tc), 1), -1)
    p0 = va[edges_a[:, 0]]
    e = va[edges_a[:, 1]] - p0
    length, _ = _safe_norm(e, 0)
    seg = jax.nn.relu(t_out - t_in) * length
    w_in = jnp.where(emask_a, jnp.clip(jnp.minimum(t_in * length, seg), 0, tau), 0)
    w_out = jnp.where(emask_a, jnp.clip(jnp.minimum((1 - t_out) * length, seg), 0, tau), 0)
    p_in = p0 + t_in[:, None] * e
    p_out = p0 + t_out[:, None] * e
    w = jnp.sum(w_v) + jnp.sum(w_in) + jnp.sum(w_out)
    wp = (jnp.sum(w_v[:, None] * va, 0) + jnp.sum(w_in[:, None] * p_in, 0)
          + jnp.sum(w_out[:, None] * p_out, 0))
    return w, wp


def _check_mode(contact_point):
    if contact_point not in ("intersection", "vertices"):
        raise ValueError(f"contact_point must be 'intersection' or 'vertices', got {contact_point!r}")
    return contact_point == "intersection"


def intersection_point(fa, fb, depth, normal, *, contact_point="intersection"):
    """Contact point of two convex bodies (world feature dicts), see the module docstring.

    Uses ``vertices, vertex_mask, face_normals, face_offsets`` and (for "intersection")
    ``edges, edge_mask`` of both.
    """
    with_edges = _check_mode(contact_point)
    tau = jax.nn.relu(depth)
    va, vb = fa["vertices"], fb["vertices"]
    w1, p1 = _candidates(va, fa["vertex_mask"], fa.get("edges"), fa.get("edge_mask"),
                         fb["face_normals"], fb["face_offsets"], tau, with_edges)
    w2, p2 = _candidates(vb, fb["vertex_mask"], fb.get("edges"), fb.get("edge_mask"),
                         fa["face_normals"], fa["face_offsets"], tau, with_edges)
    w, p = w1 + w2, p1 + p2
    ok = w > _tiny(w)
    fallback = 0.5 * (_support_centroid(va, fa["vertex_mask"], normal)
                      + _support_centroid(vb, fb["vertex_mask"], -normal))
    return jnp.where(ok, p / jnp.where(ok, w, 1), fallback)


def polyhedron_polyhedron(fa, fb, *, method="gauss", contact_point="intersection"):
    """Convex polyhedron A - convex polyhedron B (world-frame feature dicts).

    Args:
      fa, fb: dicts from ``transform_features``.
      method: "gauss" (``sat_gauss``, needs edges/edge_faces) or "full" (``sat_full``).
      contact_point: "intersection" (default) or "vertices" (cheaper; module docstring).
    Returns:
      (depth, normal, point): exact penetration depth (min translational distance),
      its unit direction from A to B, and the contact point.
    """
    if method == "gauss":
        depth, normal = sat_gauss(fa["vertices"], fa["face_normals"], fa["edges"], fa["edge_faces"],
                                  fb["vertices"], fb["face_normals"], fb["edges"], fb["edge_faces"])
    elif method == "full":
        depth, normal = sat_full(fa["vertices"], fa["face_normals"], fa["edge_dirs"],
                                 fb["vertices"], fb["face_normals"], fb["edge_dirs"])
    else:
        raise ValueError(f"method must be 'gauss' or 'full', got {method!r}")
    return depth, normal, intersection_point(fa, fb, depth, normal, contact_point=contact_point)


_PRISM_EDGES = np.array([[0, 1], [1, 2], [2, 0], [3, 4], [4, 5], [5, 3], [0, 3], [1, 4], [2, 5]],
                        np.int32)


def polyhedron_triangle(f, tri, *, contact_point="intersection"):
    """Triangle (body A, a two-sided wall) - convex polyhedron (body B).

    Depth and normal: exact SAT (``sat_full``) with the triangle as a flat body (its
    3 vertices, face normals +n and -n, its 3 edge directions).  Two-sided: the normal
    points from the triangle into the particle along whichever side needs the smaller
    translation (so a particle pushed more than half way through flips over).

    Contact point: the intersection point (module docstring) of the particle with the
    thin prism swept by the triangle by ``max(depth, 0)`` away from the particle (the
    wall's penetrated layer); for a flat contact it lies on the triangle's plane, in the
    middle of the contact patch.  ``contact_point="vertices"`` (cheaper) keeps only the
    vertex candidates: for a flat contact, the middle of the particle's penetrating face.

    Args:
      f: world feature dict of the particle; tri: (3, 3) triangle vertices (rows).
    """
    e = jnp.roll(tri, -1, axis=0) - tri
    nt = _triangle_normal(tri)
    depth, normal = sat_full(tri, jnp.stack([nt, -nt]), e,
                             f["vertices"], f["face_normals"], f["edge_dirs"])
    nw = jnp.where(_dot(nt, normal) < 0, -nt, nt)
    h = jax.nn.relu(depth)
    verts = jnp.concatenate([tri, tri - h * nw], 0)
    centroid = jnp.mean(tri, 0)
    thr = (_eps(e) * jnp.max(_dot(e, e))) ** 2 + _tiny(e)
    m, _ = _normalize(jnp.cross(e, nw), thr, e)
    m = jnp.where((_dot(m, tri - centroid) < 0)[:, None], -m, m)
    normals = jnp.concatenate([nw[None], -nw[None], m], 0)
    offsets = jnp.concatenate([_dot(nw, tri[0])[None], (h - _dot(nw, tri[0]))[None], _dot(m, tri)])
    prism = dict(vertices=verts, vertex_mask=jnp.ones(6, bool), face_normals=normals,
                 face_offsets=offsets, edges=jnp.asarray(_PRISM_EDGES), edge_mask=jnp.ones(9, bool))
    return depth, normal, intersection_point(prism, f, depth, normal, contact_point=contact_point)


def polyhedron_plane(vertices, plane_normal, plane_offset, vertex_mask=None):
    """Infinite plane wall ``n . x = d`` (body A; unit n points into the free space) -
    polyhedron (body B).

    depth = max over vertices of ``d - n . x``; normal = n; point = penetration-weighted
    average of the penetrating vertices (continuous as vertices enter/leave), or the
    deepest vertex when none penetrates.  ``vertex_mask`` (V,) excludes padding (without
    it a repeated vertex counts twice in the average; the depth is unaffected).
    """
    pen = plane_offset - _dot(vertices, plane_normal)
    depth = jnp.max(pen)
    w = jax.nn.relu(pen)
    if vertex_mask is not None:
        w = jnp.where(vertex_mask, w, 0)
    sw = jnp.sum(w)
    ok = sw > _tiny(sw)
    point = jnp.where(ok, jnp.sum(w[:, None] * vertices, 0) / jnp.where(ok, sw, 1),
                      vertices[jnp.argmax(pen)])
    return depth, plane_normal, point


# ----------------------------------------------------------------------------- features
def _pad(x, n, name):
    if n is None:
        return x, np.ones(len(x), bool)
    if n < len(x):
        raise ValueError(f"{name}={n} is smaller than the required {len(x)}")
    mask = np.zeros(n, bool)
    mask[:len(x)] = True
    return np.concatenate([x, np.repeat(x[:1], n - len(x), axis=0)], 0), mask


def polyhedron_features(vertices, *, max_vertices=None, max_faces=None, max_edges=None,
                        max_edge_dirs=None, max_triangles=None, coplanar_tol=1e-9,
                        parallel_tol=1e-9):
    """Body-frame narrow-phase features of the convex hull of ``vertices`` (numpy).

    Coplanar hull triangles are merged into faces (normals within ``coplanar_tol`` and
    offsets within ``coplanar_tol * size``; the merged normal is the area-weighted mean,
    its offset ``max_v n . v``), real edges are the triangle edges between two different
    faces, and edge directions are deduplicated when ``|e1 x e2| < parallel_tol`` (unit
    vectors; only (numerically) exactly parallel edges are merged, so ``sat_full`` stays
    exact).
    The vertex frame is kept as given (no recentring).  Arrays are padded to the
    ``max_*`` sizes by repeating entry 0 (see the module docstring for the layout).

    Returns:
      dict of numpy arrays (float64 / int32 / bool).
    """
    pts = np.asarray(vertices, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        raise ValueError("vertices must be an (N>=4, 3) array")
    hull = ConvexHull(pts)
    vid = np.asarray(hull.vertices)
    remap = -np.ones(len(pts), np.int64)
    remap[vid] = np.arange(len(vid))
    verts = pts[vid]
    tris = remap[hull.simplices]
    eqn = hull.equations[:, :3]
    tn = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    flip = np.einsum("ij,ij->i", tn, eqn) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    tn[flip] = -tn[flip]
    size = float(np.max(np.linalg.norm(verts - verts.mean(0), axis=1)))
    unit = eqn / np.linalg.norm(eqn, axis=1, keepdims=True)
    toff = np.einsum("ij,ij->i", unit, verts[tris[:, 0]])
    close = ((np.linalg.norm(unit[:, None] - unit[None], axis=2) < coplanar_tol)
             & (np.abs(toff[:, None] - toff[None]) < coplanar_tol * size))
    reps, face_of = np.unique(np.argmax(close, axis=1), return_inverse=True)   # first close one
    nf = len(reps)
    normals = np.zeros((nf, 3))
    np.add.at(normals, face_of, tn)          # area-weighted (|tn| = 2 * area)
    bad = np.linalg.norm(normals, axis=1) < 1e-300
    normals[bad] = unit[reps[bad]]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.max(verts @ normals.T, axis=0)
    # edges between different merged faces
    adj = {}
    for t, (i, j, k) in enumerate(tris):
        for u, v in ((i, j), (j, k), (k, i)):
            adj.setdefault((min(u, v), max(u, v)), []).append(t)
    edges, edge_faces = [], []
    for (u, v), ts in sorted(adj.items()):
        if len(ts) != 2:
            raise ValueError("hull triangulation is not a closed 2-manifold")
        f1, f2 = face_of[ts[0]], face_of[ts[1]]
        if f1 != f2:
            edges.append((u, v))
            edge_faces.append((f1, f2))
    edges = np.asarray(edges, np.int32).reshape(-1, 2)
    edge_faces = np.asarray(edge_faces, np.int32).reshape(-1, 2)
    dirs = verts[edges[:, 1]] - verts[edges[:, 0]]
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    par = np.linalg.norm(np.cross(dirs[:, None], dirs[None]), axis=2) < parallel_tol
    dirs = dirs[np.argmax(par, axis=1) == np.arange(len(dirs))].reshape(-1, 3)
    out = {}
    out["vertices"], out["vertex_mask"] = _pad(verts, max_vertices, "max_vertices")
    out["face_normals"], out["face_mask"] = _pad(normals, max_faces, "max_faces")
    out["face_offsets"], _ = _pad(offsets, max_faces, "max_faces")
    out["edges"], out["edge_mask"] = _pad(edges, max_edges, "max_edges")
    out["edge_faces"], _ = _pad(edge_faces, max_edges, "max_edges")
    out["edge_dirs"], out["edge_dir_mask"] = _pad(dirs, max_edge_dirs, "max_edge_dirs")
    out["triangles"], out["triangle_mask"] = _pad(tris.astype(np.int32), max_triangles, "max_triangles")
    return out


def stack_features(features_list):
    """Stack same-padded feature dicts along a new leading axis (numpy)."""
    keys = features_list[0].keys()
    return {k: np.stack([f[k] for f in features_list]) for k in keys}


def transform_features(features, rotation, translation):
    """Body-frame features -> world frame: ``x_world = R @ x_body + t``.

    Float arrays are cast to ``rotation.dtype``; integer index arrays and masks are passed
    through.  ``face_offsets`` become ``d + (R n) . t``.  Works under ``vmap`` (one body
    per call).
    """
    rotation = jnp.asarray(rotation)
    dt = rotation.dtype
    translation = jnp.asarray(translation, dt)
    out = {k: jnp.asarray(v) for k, v in features.items() if k not in FLOAT_KEYS}
    rot = lambda x: jnp.einsum("ij,...j->...i", rotation, jnp.asarray(x, dt), precision=_HI)
    out["vertices"] = rot(features["vertices"]) + translation
    out["face_normals"] = rot(features["face_normals"])
    out["face_offsets"] = jnp.asarray(features["face_offsets"], dt) + _dot(out["face_normals"], translation)
    out["edge_dirs"] = rot(features["edge_dirs"])
    return out
