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

__all__ = ["attach_features", "FEATURE_FLOAT_KEYS", "pair_buckets"]

FEATURE_FLOAT_KEYS = ("vertices", "face_normals", "face_offsets", "edge_dirs")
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
    f = jnp.dtype(dtype)
    feats = {k: jnp.asarray(v, f if k in FEATURE_FLOAT_KEYS else None) for k, v in stacked.items()}
    pair_bucket = None if pair_classes is None else jnp.asarray(pair_classes, jnp.int32)
    return dataclasses.replace(table, features=feats, pair_bucket=pair_bucket)
