"""The pattern library's HDF5 file (format ``jaxbreak.pattern_library``, version 1).

The schema is documented in ``docs/patterns.md``; :func:`save_library` writes atomically
and :func:`load_library` reads back bit-identical arrays.
"""
from __future__ import annotations

import os

import numpy as np

from jaxbreak.breakage.library import LibraryShape, Pattern, PatternLibrary
from jaxbreak.core.files import atomic_hdf5
from jaxbreak.world.shapes import ShapeTemplate

__all__ = ["FORMAT_VERSION", "save_library", "load_library"]

FORMAT_VERSION = 1
_FORMAT_NAME = "jaxbreak.pattern_library"


def save_library(library: PatternLibrary, path) -> str:
    """Write ``library`` to an HDF5 file atomically (temp file + ``os.replace``).

    Schema (format version 1) in ``docs/patterns.md``.  Returns the path.
    """
    import h5py

    if not isinstance(library, PatternLibrary):
        raise ValueError(f"library must be a PatternLibrary, got {type(library).__name__}")
    path = os.fspath(path)
    sh = library.shapes
    strs = h5py.string_dtype()
    with atomic_hdf5(path) as h5:
        a = h5.attrs
        a["format"] = _FORMAT_NAME
        a["format_version"] = FORMAT_VERSION
        a["units"] = "SI: m, kg, kg/m^3; size class labels in mm"
        a["density"] = float(library.density)
        a["size_classes"] = np.array(library.size_classes, dtype=object).astype(strs)
        a["initial_class"] = library.initial_class
        a["levels"] = int(library.levels)
        a["seed"] = int(library.seed)
        a["explosion_offset"] = float(library.explosion_offset)
        a["parent_name"] = sh[0].name
        g = h5.create_group("shapes")
        g.create_dataset("name", data=np.array([s.name for s in sh], dtype=object), dtype=strs)
        g.create_dataset("size_class", data=np.array([s.size_class for s in sh], dtype=object), dtype=strs)
        g.create_dataset("class_index", data=np.array([s.class_index for s in sh], np.int32))
        g.create_dataset("level", data=np.array([s.level for s in sh], np.int32))
        g.create_dataset("parent", data=np.array([s.parent for s in sh], np.int32))
        g.create_dataset("breakable", data=np.array([s.breakable for s in sh], bool))
        g.create_dataset("is_sphere", data=np.array([s.template.is_sphere for s in sh], bool))
        g.create_dataset("radius", data=np.array([s.template.radius for s in sh], np.float64))
        g.create_dataset("volume", data=np.array([s.template.volume for s in sh], np.float64))
        g.create_dataset("mass", data=np.array([library.density * s.template.volume for s in sh], np.float64))
        g.create_dataset("inertia_per_density", data=np.stack([s.template.inertia_per_density for s in sh]))
        g.create_dataset("frame_origin", data=np.stack([s.template.frame_origin for s in sh]))
        g.create_dataset("frame_rotation", data=np.stack([s.template.frame_rotation for s in sh]))
        nv = [len(s.template.vertices) for s in sh]
        nt = [len(s.template.faces) for s in sh]
        g.create_dataset("vertex_offset", data=np.concatenate([[0], np.cumsum(nv)]).astype(np.int64))
        g.create_dataset("vertices", data=np.concatenate([s.template.vertices for s in sh]).reshape(-1, 3))
        g.create_dataset("face_offset", data=np.concatenate([[0], np.cumsum(nt)]).astype(np.int64))
        g.create_dataset("faces", data=np.concatenate([s.template.faces for s in sh]).reshape(-1, 3).astype(np.int64))
        p = h5.create_group("patterns")
        pats = library.patterns
        p.create_dataset("parent", data=np.array([q.parent for q in pats], np.int32))
        p.create_dataset("class_index", data=np.array([q.class_index for q in pats], np.int32))
        p.create_dataset("size_class", data=np.array([library.size_classes[q.class_index] for q in pats], dtype=object), dtype=strs)
        p.create_dataset("kind", data=np.array([q.kind for q in pats], dtype=object), dtype=strs)
        p.create_dataset("n_seeds", data=np.array([q.n_seeds for q in pats], np.int64))
        p.create_dataset("seed_ratio", data=np.array([q.seed_ratio for q in pats], np.float64))
        nf = [q.n_fragments for q in pats]
        p.create_dataset("fragment_offset", data=np.concatenate([[0], np.cumsum(nf)]).astype(np.int64))
        p.create_dataset("fragment_shape", data=np.concatenate([q.fragments for q in pats] + [np.zeros(0, np.int64)]).astype(np.int64))
        p.create_dataset("fragment_position", data=np.concatenate([q.translations for q in pats] + [np.zeros((0, 3))]))
        p.create_dataset("fragment_rotation", data=np.concatenate([q.rotations for q in pats] + [np.zeros((0, 3, 3))]))
        p.create_dataset("fragment_quaternion", data=np.concatenate([q.quaternions for q in pats] + [np.zeros((0, 4))]))
    return path


def load_library(path) -> PatternLibrary:
    """Read a library written by :func:`save_library` (bit-identical arrays)."""
    import h5py

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path {path!r} is not a file")
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path!r} is not a readable HDF5 file ({' '.join(str(err).split())})") from None
    with h5:
        a = h5.attrs
        if a.get("format") != _FORMAT_NAME:
            raise ValueError(f"{path!r} is not a jaxbreak pattern library (format attribute {a.get('format')!r})")
        version = a.get("format_version")
        if version is None:
            raise ValueError(f"{path!r}: pattern library without its format_version attribute")
        try:
            version = int(version)
        except (TypeError, ValueError):
            raise ValueError(f"{path!r}: format_version must be an integer, got {version!r}") from None
        if version != FORMAT_VERSION:
            raise ValueError(f"{path!r} has format_version {version}, this code reads {FORMAT_VERSION}")
        try:
            return _read_library(h5)
        except KeyError as err:
            why = " ".join(str(err.args[0] if err.args else err).split())
            raise ValueError(f"{path!r}: pattern library with a missing member ({why})") from None
        except (ValueError, TypeError, IndexError, OSError) as err:
            raise ValueError(f"{path!r}: damaged pattern library ({' '.join(str(err).split())})") from None


def _read_library(h5) -> PatternLibrary:
    a = h5.attrs
    classes = tuple(str(c.decode() if isinstance(c, bytes) else c) for c in a["size_classes"])
    g = h5["shapes"]
    names = list(g["name"].asstr()[()])
    sclass = list(g["size_class"].asstr()[()])
    cidx, level, parent = g["class_index"][()], g["level"][()], g["parent"][()]
    breakable, is_sphere = g["breakable"][()], g["is_sphere"][()]
    radius, volume = g["radius"][()], g["volume"][()]
    inertia, origin, rot = g["inertia_per_density"][()], g["frame_origin"][()], g["frame_rotation"][()]
    voff, verts = g["vertex_offset"][()], g["vertices"][()]
    foff, faces = g["face_offset"][()], g["faces"][()]
    shapes = []
    for k in range(len(names)):
        t = ShapeTemplate(
            name=names[k], is_sphere=bool(is_sphere[k]), radius=float(radius[k]), volume=float(volume[k]),
            inertia_per_density=np.array(inertia[k]), vertices=np.array(verts[voff[k]:voff[k + 1]]),
            faces=np.array(faces[foff[k]:foff[k + 1]]), frame_origin=np.array(origin[k]),
            frame_rotation=np.array(rot[k]), size_class=sclass[k], breakable=bool(breakable[k]))
        shapes.append(LibraryShape(t, int(level[k]), int(parent[k]), int(cidx[k])))
    p = h5["patterns"]
    kinds = list(p["kind"].asstr()[()])
    off = p["fragment_offset"][()]
    fshape, fpos, frot = p["fragment_shape"][()], p["fragment_position"][()], p["fragment_rotation"][()]
    pats = [Pattern(int(p["parent"][q]), int(p["class_index"][q]), kinds[q], int(p["n_seeds"][q]),
                    float(p["seed_ratio"][q]), np.array(fshape[off[q]:off[q + 1]]),
                    np.array(fpos[off[q]:off[q + 1]]), np.array(frot[off[q]:off[q + 1]]))
            for q in range(len(kinds))]
    return PatternLibrary(shapes, pats, classes, str(a["initial_class"]), float(a["density"]),
                          int(a["levels"]), int(a["seed"]), float(a["explosion_offset"]))
