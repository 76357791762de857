"""Narrow-phase features of the scene's polyhedra, padded into the shape table.

Only scenes whose polyhedra meet other polyhedra, spheres or triangle-mesh walls need them
(planes use the vertices alone), so :class:`~jaxbreak.shapes.ShapeTable.features` stays
None otherwise.  Spheres get the features of a tiny tetrahedron: finite, never selected.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxbreak.physics.narrowphase import polyhedron_features, stack_features

__all__ = ["attach_features", "FEATURE_FLOAT_KEYS"]

FEATURE_FLOAT_KEYS = ("vertices", "face_normals", "face_offsets", "edge_dirs")
_PLACEHOLDER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * 1e-6


def attach_features(table, templates, *, dtype="float32"):
    """Return ``table`` with ``features`` set: a dict of (S, ...) arrays (see narrowphase)."""
    raw = [polyhedron_features(_PLACEHOLDER if t.is_sphere else t.vertices) for t in templates]
    sizes = {k: max(len(f[k]) for f in raw) for k in ("vertices", "face_normals", "edges", "edge_dirs", "triangles")}
    padded = [polyhedron_features(_PLACEHOLDER if t.is_sphere else t.vertices,
                                  max_vertices=sizes["vertices"], max_faces=sizes["face_normals"],
                                  max_edges=sizes["edges"], max_edge_dirs=sizes["edge_dirs"],
                                  max_triangles=sizes["triangles"]) for t in templates]
    stacked = stack_features(padded)
    f = jnp.dtype(dtype)
    feats = {k: jnp.asarray(v, f if k in FEATURE_FLOAT_KEYS else None) for k, v in stacked.items()}
    return dataclasses.replace(table, features=feats)
