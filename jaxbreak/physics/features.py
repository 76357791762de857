"""Narrow-phase features of the scene's polyhedra, padded into the shape table.

Only scenes whose polyhedra meet other polyhedra, spheres or triangle-mesh walls need them
(planes use the vertices alone), so :class:`~jaxbreak.shapes.ShapeTable.features` stays
None otherwise.  Spheres get the features of a tiny tetrahedron: finite, never selected.
"""
from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from jaxbreak.physics.narrowphase import polyhedron_features, stack_features

__all__ = ["attach_features", "FEATURE_FLOAT_KEYS", "pair_buckets", "support_bound_table", "facing_face_table",
           "SUPPORT_CELLS"]

FEATURE_FLOAT_KEYS = ("vertices", "face_normals", "face_offsets", "edge_dirs", "support_bound")
#: cells per cube face edge of the support-bound table (6 n^2 directions, about 7 degrees apart)
SUPPORT_CELLS = 12
_PLACEHOLDER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * 1e-6


@functools.lru_cache(maxsize=4096)
def _raw_features(vertices_bytes: bytes, n: int, is_sphere: bool):
    pts = _PLACEHOLDER if is_sphere else np.frombuffer(vertices_bytes, np.float64).reshape(n, 3)
    return polyhedron_features(pts)


def _raw(t):
    v = np.ascontiguousarray(np.asarray(t.vertices, np.float64).reshape(-1, 3))
    return _raw_features(v.tobytes(), len(v), bool(t.is_sphere))


def pair_buckets(templates, *, smallest: int = 16):
    """Size classes of the polyhedra for the fast pair test (``face_sat_contact``).

    A pair is evaluated with the vertex and face counts of its larger shape's class, so
    that two 12-vertex fragments do not pay for a 100-vertex parent's V F products.
    Classes are powers of two >= ``smallest`` of max(vertices, faces) of each hull.

    Returns ``(buckets, bucket_of)``: ``buckets`` a tuple of (V_b, F_b), the most vertices
    and faces of a shape in class b; ``bucket_of`` a list of each shape's class (spheres:
    class 0, never evaluated by the polyhedron test).
    """
    size = []
    for t in templates:
        f = _raw(t)
        size.append((len(f["vertices"]), len(f["face_normals"])))
    key = lambda v, f: max(smallest, 1 << (max(v, f) - 1).bit_length())
    classes = sorted({key(v, f) for (v, f), t in zip(size, templates) if not t.is_sphere} or {smallest})
    bucket_of = [0 if t.is_sphere else classes.index(key(v, f)) for (v, f), t in zip(size, templates)]
    buckets = []
    for b in range(len(classes)):
        members = [vf for vf, c, t in zip(size, bucket_of, templates) if c == b and not t.is_sphere] or [(4, 4)]
        buckets.append((max(v for v, _ in members), max(f for _, f in members)))
    return tuple(buckets), bucket_of


def _cube_map(n: int):
    """The cells of a cube map of directions, in the order of ``pair_geometry.cube_cell``:
    ``(t, alpha)``, (6 n^2, 3) normalised cell centres and (6 n^2,) the largest angle from
    each centre to its cell's corners."""
    edges = -1.0 + 2.0 * np.arange(n + 1) / n
    mid = 0.5 * (edges[:-1] + edges[1:])
    dirs, alpha = [], []
    for face in range(6):
        k, sign = face // 2, 1.0 if face % 2 == 0 else -1.0
        for iu in range(n):
            for iv in range(n):
                def direction(a, b):
                    w = np.zeros(3)
                    w[k], w[(k + 1) % 3], w[(k + 2) % 3] = sign, a, b
                    return w / np.linalg.norm(w)
                t = direction(mid[iu], mid[iv])
                corners = [direction(edges[iu + a], edges[iv + b]) for a in (0, 1) for b in (0, 1)]
                dirs.append(t)
                alpha.append(max(np.arccos(np.clip(c @ t, -1.0, 1.0)) for c in corners))
    return np.asarray(dirs), np.asarray(alpha)


def support_bound_table(vertices, n: int = SUPPORT_CELLS) -> np.ndarray:
    """(S, 6 n^2) upper bounds of each shape's support function h(w) = max_v v . w [m] over the
    cells of a cube map of directions (body frame; lookup: ``pair_geometry.support_upper``).

    ``vertices`` (S, V, 3) body-frame vertices (padded by repetition).  Cell c holds the
    directions whose cube point (w / max|w_k|) lies in its square; t_c is its normalised
    centre and alpha_c the largest angle from t_c to its corners, so that the cap of angular
    radius alpha_c around t_c holds the cell (a convex spherical quadrilateral).  For a
    vertex at angle theta from t_c, v . w <= |v| cos(max(theta - alpha_c, 0)) over the cap;
    the maximum over the vertices bounds h(w) for every unit w in the cell: a bound, never an
    estimate, plus a margin of 1e-5 R (R = max |v|) for the rounding of the lookup in float32.
    """
    v = np.asarray(vertices, np.float64)
    dirs, alpha = _cube_map(n)
    cos_a, sin_a = np.cos(alpha), np.sin(alpha)
    out = np.empty((len(v), len(dirs)))
    step = max(1, (1 << 22) // max(v.shape[1] * len(dirs), 1))     # shapes per block (bounded memory)
    for a in range(0, len(v), step):
        vb = v[a:a + step]
        norm2 = np.einsum("svk,svk->sv", vb, vb)[..., None]                       # (s, V, 1)
        along = vb @ dirs.T                                                       # (s, V, D) = |v| cos(theta)
        across = np.sqrt(np.maximum(norm2 - along * along, 0.0))                 # |v| sin(theta)
        # the cap of angular radius alpha around t holds the cell: v . w <= |v| cos(max(theta - alpha, 0))
        reach = np.where(along >= np.sqrt(norm2) * cos_a, np.sqrt(norm2), along * cos_a + across * sin_a)
        out[a:a + step] = reach.max(axis=1) + 1e-5 * np.sqrt(norm2.max(axis=1))
    return out


def facing_face_table(face_normals, n: int = SUPPORT_CELLS) -> np.ndarray:
    """(S, 6 n^2) int32: per shape and cube-map cell (as :func:`support_bound_table`), the
    face whose normal points most along the cell's centre direction (body frame).

    A lookup instead of an argmax over the faces per pair
    (``pair_geometry.facing_faces_separated``): any face is one of the face SAT's axes, so a
    face that is not quite the most facing one for a direction inside the cell still proves
    what it proves; on a breaking charge the table's faces separate 99.9 % of the pairs the
    exact argmax separates.  ``face_normals`` (S, F, 3), padded by repetition."""
    dirs, _ = _cube_map(n)
    normals = np.asarray(face_normals, np.float64)
    out = np.empty((len(normals), len(dirs)), np.int32)
    step = max(1, (1 << 22) // max(normals.shape[1] * len(dirs), 1))
    for a in range(0, len(normals), step):
        out[a:a + step] = np.argmax(normals[a:a + step] @ dirs.T, axis=1)
    return out


def attach_features(table, templates, *, dtype="float32", pair_classes=None):
    """Return ``table`` with ``features`` set: a dict of (S, ...) arrays (see narrowphase),
    and ``pair_bucket`` (S,) when ``pair_classes`` (the ``bucket_of`` list of
    :func:`pair_buckets`) is given."""
    raw = [_raw(t) for t in templates]
    sizes = {k: max(len(f[k]) for f in raw) for k in ("vertices", "face_normals", "edges", "edge_dirs", "triangles")}
    padded = [polyhedron_features(_PLACEHOLDER if t.is_sphere else t.vertices,
                                  max_vertices=sizes["vertices"], max_faces=sizes["face_normals"],
                                  max_edges=sizes["edges"], max_edge_dirs=sizes["edge_dirs"],
                                  max_triangles=sizes["triangles"]) for t in templates]
    stacked = stack_features(padded)
    stacked["support_bound"] = support_bound_table(stacked["vertices"])
    stacked["facing_face"] = facing_face_table(stacked["face_normals"])
    f = jnp.dtype(dtype)
    feats = {k: jnp.asarray(v, f if k in FEATURE_FLOAT_KEYS else None) for k, v in stacked.items()}
    pair_bucket = None if pair_classes is None else jnp.asarray(pair_classes, jnp.int32)
    return dataclasses.replace(table, features=feats, pair_bucket=pair_bucket)
