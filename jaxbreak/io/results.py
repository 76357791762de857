"""Output: self-describing HDF5 results (h5py) and JSON summaries, written atomically (to a
temporary file in the target directory, then ``os.replace``), so a crash never leaves a
half-written file under the final name.

The HDF5 layout (format ``jaxbreak-result``, version :data:`FORMAT_VERSION`) is documented in
``docs/results_format.md``; in short::

    /                   attributes: format, format_version, jaxbreak_version, created (UTC ISO 8601)
    /frames/<name>      (n_frames, [R,] C, ...) sampled particle data; attribute "units"
    /records/<name>     ([R,] n_steps, ...) per-step values of the record function; "units"
    /final_state/<name> (([R,] C, ...) fields of the final state the frames do not hold
                        (angular_velocity, compressive_force, max_cf); "units"
    /summary            the run summary, typed: scalars and strings as attributes, lists as
                        datasets (attribute "units"), nested dictionaries as sub-groups,
                        None as an empty attribute; attribute "__keys__": the key order
    /geometry           shapes (vertices, faces, radius, ...), walls, size classes, domain

:func:`read_result` reads it back and refuses a file without the format attributes.
"""
from __future__ import annotations

import datetime
import json
import os

import numpy as np

from jaxbreak.core.files import atomic_hdf5, atomic_path

__all__ = ["write_result", "write_json", "read_result", "FORMAT_NAME", "FORMAT_VERSION", "UNITS", "units_for"]

FORMAT_NAME = "jaxbreak-result"
#: the layout's version; read_result reads files of this version (and refuses others)
FORMAT_VERSION = 1

#: SI units of the arrays jaxbreak writes, by dataset name ("1": dimensionless or a count/index)
UNITS = {
    "time": "s", "position": "m", "orientation": "1", "velocity": "m/s", "angular_velocity": "rad/s",
    "alive": "1", "shape_id": "1", "mass": "kg", "level": "1", "compressive_force": "N", "max_cf": "N",
    "kinetic_energy": "J", "max_compressive_force": "N", "n_alive": "1", "class_mass": "kg", "volume": "m^3",
    "cf": "N", "vz": "m/s", "z": "m", "contacts": "1", "value": "unknown",
    # geometry
    "vertices": "m", "faces": "1", "point": "m", "normal": "1", "u_axis": "1", "v_axis": "1",
    "half_extents": "m", "triangles": "m", "domain": "m", "class_names": "1",
}

#: name suffixes of summary values -> units (the summary spells units in its key names)
_SUFFIX_UNITS = (("_J_per_kg", "J/kg"), ("_N_per_m", "N/m"), ("_kg_m3", "kg/m^3"), ("_kg_s", "kg/s"),
                 ("_m_s", "m/s"), ("_m3", "m^3"), ("_Pa", "Pa"), ("_kg", "kg"), ("_N", "N"), ("_J", "J"),
                 ("_s", "s"), ("_m", "m"))


def units_for(name: str, extra: dict | None = None) -> str:
    """The SI unit of a dataset called ``name`` (its last path part): ``extra`` first, then
    :data:`UNITS`, then a unit spelled as the name's suffix (``..._m_s`` -> m/s), else
    "unknown" (a user record whose unit jaxbreak cannot know; pass ``units=`` to say it)."""
    base = name.rsplit("/", 1)[-1]
    for table in (extra or {}, UNITS):
        if name in table:
            return table[name]
        if base in table:
            return table[base]
    for suffix, unit in _SUFFIX_UNITS:
        if base.endswith(suffix):
            return unit
    return "unknown"


def jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "shape", None) == ():
        return obj.item()
    return obj


def write_json(path: str, data: dict) -> None:
    with atomic_path(path, ".json") as tmp:
        with open(tmp, "w") as fh:
            json.dump(jsonable(data), fh, indent=2)
            fh.write("\n")


# ---------------------------------------------------------------- writing

def _key(k: str) -> str:
    """An HDF5 link name for a dictionary key ('/' is the path separator)."""
    return str(k).replace("%", "%25").replace("/", "%2F")


def _unkey(k: str) -> str:
    return k.replace("%2F", "/").replace("%25", "%")


def _dataset(group, name, data, unit):
    import h5py

    data = np.asarray(data)
    if data.dtype.kind == "U":
        data = data.astype(h5py.string_dtype())
    big = data.size > 1000 and data.dtype.kind in "biuf"
    ds = group.create_dataset(name, data=data, compression="gzip" if big else None)
    ds.attrs["units"] = unit
    return ds


def _summary_units(key: str) -> str:
    """Summary values spell their unit in their key (``drop_height_m``); one without a unit
    suffix is a count or a fraction ("1")."""
    unit = units_for(key)
    return "1" if unit == "unknown" else unit


def _write_summary(group, summary: dict) -> None:
    import h5py

    group.attrs["__keys__"] = json.dumps([str(k) for k in summary])   # the summary's key order
    for k, v in summary.items():
        name = _key(k)
        if isinstance(v, dict):
            _write_summary(group.create_group(name, track_order=True), v)
        elif v is None:
            group.attrs[name] = h5py.Empty("f8")
        elif isinstance(v, bool):
            group.attrs.create(name, v, dtype=np.bool_)
        elif isinstance(v, (int, float, str)):
            group.attrs[name] = v
        elif isinstance(v, list):
            flat = _flat_list(v)
            if flat is None:   # ragged or mixed: keep it exactly, as JSON text
                ds = group.create_dataset(name, data=json.dumps(v), dtype=h5py.string_dtype())
                ds.attrs["encoding"] = "json"
                ds.attrs["units"] = _summary_units(k)
            else:
                _dataset(group, name, flat, _summary_units(k)).attrs["list"] = True
        else:
            group.attrs[name] = json.dumps(v)


def _flat_list(v):
    """A list of numbers, bools or strings (any nesting of equal lengths) as an array, else None."""
    try:
        arr = np.asarray(v)
    except ValueError:
        return None
    if arr.dtype.kind in "biufU" and arr.size:
        return arr
    if arr.size == 0:
        return np.zeros(0)
    return None


def _write_geometry(group, geometry) -> None:
    import h5py

    shapes = group.create_group("shapes", track_order=True)
    shapes.attrs["names"] = json.dumps([s.name for s in geometry.shapes])
    for k, s in enumerate(geometry.shapes):
        g = shapes.create_group(f"{k:05d}")
        g.attrs.update(name=s.name, is_sphere=np.bool_(s.is_sphere), radius=s.radius, volume=s.volume,
                       breakable=np.bool_(s.breakable))
        g.attrs["size_class"] = h5py.Empty("f8") if s.size_class is None else s.size_class
        g.attrs["units"] = json.dumps({"radius": "m", "volume": "m^3"})
        _dataset(g, "vertices", np.asarray(s.vertices, np.float64).reshape(-1, 3), "m")
        _dataset(g, "faces", np.asarray(s.faces, np.int64).reshape(-1, 3), "1")
    walls = group.create_group("walls", track_order=True)
    for k, w in enumerate(geometry.walls):
        g = walls.create_group(f"{k:05d}")
        g.attrs.update(name=w.name, kind=w.kind, material=int(w.material))
        for name, unit in (("point", "m"), ("normal", "1"), ("u_axis", "1"), ("v_axis", "1"),
                           ("half_extents", "m"), ("velocity", "m/s"), ("triangles", "m"), ("translation", "m/s"),
                           ("opens_at", "s")):
            _dataset(g, name, np.asarray(getattr(w, name), np.float64), unit)
    _dataset(group, "class_names", np.array(list(geometry.class_names), dtype=object).astype(h5py.string_dtype())
             if geometry.class_names else np.zeros(0, h5py.string_dtype()), "1")
    if geometry.domain is not None:
        _dataset(group, "domain", np.asarray(geometry.domain, np.float64), "m")


def write_result(path: str, result, *, summary: dict, scene=None, geometry=None, units: dict | None = None) -> None:
    """Write a :class:`~jaxbreak.runner.SimulationResult` to HDF5 atomically (layout:
    ``docs/results_format.md``).

    ``scene`` (or ``geometry``, a :class:`~jaxbreak.io.geometry.SceneGeometry`) supplies the
    shapes' and walls' geometry; ``units`` names the units of record values jaxbreak does not
    know (a user's record function): {"my_value": "N m"}."""

    from jaxbreak.core.version import VERSION

    if geometry is None and scene is not None:
        from jaxbreak.io.geometry import scene_geometry

        geometry = scene_geometry(scene)
    with atomic_hdf5(path) as fh:
        fh.attrs["format"] = FORMAT_NAME
        fh.attrs["format_version"] = np.int64(FORMAT_VERSION)
        fh.attrs["jaxbreak_version"] = VERSION
        fh.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        g = fh.create_group("frames", track_order=True)
        for k, v in result.frames.items():
            _dataset(g, k, v, units_for(k, units))
        r = fh.create_group("records", track_order=True)
        for k, v in _flatten(result.records).items():
            _dataset(r, k, v, units_for(k, units))
        state = getattr(result, "state", None)
        if state is not None:
            f = fh.create_group("final_state", track_order=True)
            for k in ("angular_velocity", "compressive_force", "max_cf"):
                if getattr(state, k, None) is not None:
                    _dataset(f, k, np.asarray(getattr(state, k)), units_for(k))
        _write_summary(fh.create_group("summary", track_order=True), jsonable(summary))
        if geometry is not None:
            _write_geometry(fh.create_group("geometry", track_order=True), geometry)


def _flatten(tree, prefix=""):
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/" if isinstance(v, dict) else f"{prefix}{k}"))
    else:
        out[prefix.rstrip("/") or "value"] = tree
    return out


# ---------------------------------------------------------------- reading

def _attr(v):
    import h5py

    if isinstance(v, h5py.Empty):
        return None
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, np.ndarray):
        return [_attr(x) for x in v.tolist()] if v.dtype.kind == "O" else v.tolist()
    return v


def _read_summary(group) -> dict:
    import h5py

    out = {}
    for k, v in group.attrs.items():
        if k != "__keys__":
            out[_unkey(k)] = _attr(v)
    for k, obj in group.items():
        if isinstance(obj, h5py.Group):
            out[_unkey(k)] = _read_summary(obj)
        elif obj.attrs.get("encoding") == "json":
            out[_unkey(k)] = json.loads(_attr(obj[()]))
        else:
            x = obj[()]
            if x.dtype.kind == "O":
                x = np.vectorize(lambda b: b.decode() if isinstance(b, bytes) else b, otypes=[object])(x)
            out[_unkey(k)] = x.tolist()
    order = json.loads(_attr(group.attrs["__keys__"])) if "__keys__" in group.attrs else []
    return {**{k: out[k] for k in order if k in out}, **out}


def _read_geometry(group):
    from jaxbreak.io.geometry import SceneGeometry, ShapeGeometry, WallGeometry

    shapes = []
    for k in sorted(group["shapes"]):
        g = group["shapes"][k]
        a = {n: _attr(v) for n, v in g.attrs.items()}
        shapes.append(ShapeGeometry(name=a["name"], is_sphere=a["is_sphere"], radius=a["radius"], volume=a["volume"],
                                    vertices=g["vertices"][()], faces=g["faces"][()], size_class=a["size_class"],
                                    breakable=a["breakable"]))
    walls = []
    for k in sorted(group["walls"]):
        g = group["walls"][k]
        walls.append(WallGeometry(name=_attr(g.attrs["name"]), kind=_attr(g.attrs["kind"]),
                                  material=int(g.attrs["material"]),
                                  **{n: g[n][()] for n in ("point", "normal", "u_axis", "v_axis", "half_extents",
                                                           "velocity", "triangles")},
                                  # files written before walls moved: static walls, no gates
                                  **({"translation": g["translation"][()]} if "translation" in g else {}),
                                  **({"opens_at": float(g["opens_at"][()])} if "opens_at" in g else {})))
    names = tuple(_attr(x) for x in group["class_names"][()]) if "class_names" in group else ()
    domain = group["domain"][()] if "domain" in group else None
    return SceneGeometry(shapes=tuple(shapes), walls=tuple(walls), class_names=names, domain=domain)


def read_result(path: str) -> dict:
    """Read a result file written by :func:`write_result`.

    Returns a dict::

        {"format": "jaxbreak-result", "format_version": 1, "jaxbreak_version": ..., "created": ...,
         "frames": {name: array}, "records": {name: array}, "final_state": {name: array},
         "summary": {...} (typed: the values as written; lists come back as lists),
         "units": {"frames/position": "m", "records/kinetic_energy": "J", ...},
         "geometry": SceneGeometry or None}

    A ValueError naming the file if it is not an HDF5 file, has no ``format`` /
    ``format_version`` attributes (not a jaxbreak result, or one written before the format
    was versioned), or has a version this jaxbreak cannot read.
    """
    import h5py

    name = os.fspath(path)
    try:
        fh = h5py.File(name, "r")
    except OSError as err:
        raise ValueError(f"{name!r} is not a readable HDF5 file ({err})") from None
    with fh:
        fmt, version = _attr(fh.attrs.get("format")), fh.attrs.get("format_version")
        if fmt != FORMAT_NAME or version is None:
            raise ValueError(f"{name!r} is not a versioned jaxbreak result file (no format / format_version "
                             f"attributes; expected format {FORMAT_NAME!r} version {FORMAT_VERSION}): "
                             f"re-run the simulation with this jaxbreak to write one")
        if int(version) != FORMAT_VERSION:
            raise ValueError(f"{name!r} has result format version {int(version)}; this jaxbreak reads "
                             f"version {FORMAT_VERSION}")
        units = {}
        out = {"format": fmt, "format_version": int(version),
               "jaxbreak_version": _attr(fh.attrs.get("jaxbreak_version")), "created": _attr(fh.attrs.get("created"))}
        for group in ("frames", "records", "final_state"):
            data = {}
            if group in fh:
                def visit(k, v, data=data, group=group):
                    if isinstance(v, h5py.Dataset):
                        data[k] = v[()]
                        units[f"{group}/{k}"] = _attr(v.attrs.get("units", "unknown"))
                fh[group].visititems(visit)
            out[group] = data
        out["summary"] = _read_summary(fh["summary"]) if "summary" in fh else {}
        out["units"] = units
        out["geometry"] = _read_geometry(fh["geometry"]) if "geometry" in fh else None
    return out
