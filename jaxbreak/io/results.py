"""Output: HDF5 results (h5py), JSON summaries and PNG snapshots — all written atomically
(to a temporary file in the target directory, then ``os.replace``), so a crash never leaves a
half-written file under the final name.

HDF5 layout of a result file::

    /frames/<name>      (n_frames, C, ...) sampled particle data: time, position, orientation,
                        velocity, alive, shape_id, mass, level
    /records/<name>     (n_steps, ...) per-step values of the record function
    /summary            attributes: the run summary (JSON-encodable scalars); nested values as
                        a JSON string attribute "json"
    /shapes             attribute "names" (JSON list) — shape id -> name
"""
from __future__ import annotations

import json

import numpy as np

from jaxbreak.core.files import atomic_hdf5, atomic_path

__all__ = ["write_result", "write_json", "read_result"]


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


def write_result(path: str, result, *, summary: dict, scene=None) -> None:
    """Write a :class:`~jaxbreak.simulate.SimulationResult` to HDF5 atomically."""
    with atomic_hdf5(path) as fh:
        g = fh.create_group("frames")
        for k, v in result.frames.items():
            g.create_dataset(k, data=np.asarray(v), compression="gzip" if np.asarray(v).size > 1000 else None)
        r = fh.create_group("records")
        for k, v in _flatten(result.records).items():
            r.create_dataset(k, data=np.asarray(v))
        s = fh.create_group("summary")
        s.attrs["json"] = json.dumps(jsonable(summary))
        for k, v in jsonable(summary).items():
            if isinstance(v, (int, float, str, bool)):
                s.attrs[k] = v
        if scene is not None:
            sh = fh.create_group("shapes")
            sh.attrs["names"] = json.dumps([t.name for t in scene.all_shapes])


def _flatten(tree, prefix=""):
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/" if isinstance(v, dict) else f"{prefix}{k}"))
    else:
        out[prefix.rstrip("/") or "value"] = tree
    return out


def read_result(path: str) -> dict:
    """Read a result file back: {"frames": {...}, "records": {...}, "summary": {...}}."""
    import h5py

    with h5py.File(path, "r") as fh:
        frames = {k: fh["frames"][k][()] for k in fh["frames"]}
        records = {}
        fh["records"].visititems(lambda k, v: records.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
        summary = json.loads(fh["summary"].attrs["json"])
    return {"frames": frames, "records": records, "summary": summary}
