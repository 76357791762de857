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

import contextlib
import json
import os
import tempfile

import numpy as np

__all__ = ["atomic_path", "write_result", "write_json", "read_result", "snapshot_png"]


@contextlib.contextmanager
def atomic_path(path: str, suffix: str = ""):
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise ValueError(f"output directory {directory!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix or os.path.splitext(path)[1], dir=directory)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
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
            json.dump(_jsonable(data), fh, indent=2)
            fh.write("\n")


def write_result(path: str, result, *, summary: dict, scene=None) -> None:
    """Write a :class:`~jaxbreak.simulate.SimulationResult` to HDF5 atomically."""
    import h5py

    with atomic_path(path, ".h5") as tmp:
        with h5py.File(tmp, "w") as fh:
            g = fh.create_group("frames")
            for k, v in result.frames.items():
                g.create_dataset(k, data=np.asarray(v), compression="gzip" if np.asarray(v).size > 1000 else None)
            r = fh.create_group("records")
            for k, v in _flatten(result.records).items():
                r.create_dataset(k, data=np.asarray(v))
            s = fh.create_group("summary")
            s.attrs["json"] = json.dumps(_jsonable(summary))
            for k, v in _jsonable(summary).items():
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


def snapshot_png(path: str, position, mass, alive, *, radius=None, title: str = "", mass_max=None,
                 view=(0, 2)) -> None:
    """A 2-D scatter snapshot coloured by particle mass (blue = light, red = heavy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = np.asarray(position)[np.asarray(alive)]
    m = np.asarray(mass)[np.asarray(alive)]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    size = 4.0 if radius is None else (np.asarray(radius)[np.asarray(alive)] * 2000) ** 2 / 10
    sc = ax.scatter(pos[:, view[0]], pos[:, view[1]], c=m * 1000, s=size, cmap="jet", vmin=0,
                    vmax=(mass_max or (m.max() if len(m) else 1)) * 1000)
    fig.colorbar(sc, ax=ax, label="particle mass [g]")
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[view[0]] + " [m]")
    ax.set_ylabel("xyz"[view[1]] + " [m]")
    ax.set_title(title)
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
