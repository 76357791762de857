"""ParaView output: a ``.pvd`` time series of ``.vtu`` files, written with meshio.

:func:`write_vtk` writes a folder::

    particles.pvd          time series of the polyhedral particles (if any)
    particles_00000.vtu    one file per frame: each alive particle as its polyhedron (VTK
                           polyhedron cells, the shape's vertices moved to the particle's
                           position and orientation); cell data below
    spheres.pvd            time series of the spherical particles (if any)
    spheres_00000.vtu      one file per frame: one point (vertex cell) per alive sphere, point
                           data below plus "radius" (ParaView: Glyph filter, sphere glyph,
                           scale array "radius", scale factor 2; or the Point Gaussian
                           representation with "radius" as the scale array)
    walls.vtu              the walls and wall meshes as triangles (unbounded planes clipped
                           to the scene's domain, else to the particles' extent); cell data
                           "wall" (wall index), "material", "velocity" (surface velocity of
                           a belt) and "translation" (rigid motion) [m/s]
    walls.pvd              instead, where a wall moves or a gate opens: a time series of
    walls_00000.vtu        the walls at each frame's time (moved walls where they are then,
                           opened gates left out; same cell data)

Per-particle data (cell data of particles_*.vtu, point data of spheres_*.vtu), SI units:
``id`` (slot index), ``shape_id``, ``size_class`` (index into the scene's classes, -1 none),
``level`` (breakage level), ``mass`` [kg], ``position`` (centroid) [m], ``velocity`` [m/s],
``angular_velocity`` [rad/s], ``compressive_force`` [N].  The runner's frames do not hold
angular velocity and compressive force: they are filled from the final state for the last
frame (where it is given) and NaN elsewhere.  The times [s] are in the ``.pvd`` files.

meshio is used (pure Python, numpy only, maintained, reads back what it writes, so the tests
check the files with the writer's own reader); the `vtk` package or pyvista would pull in the
whole VTK C++ library (hundreds of MB) for what is, here, writing arrays.  The ``.pvd``
collection is a few lines of XML, written with ``xml.etree``.  Every file is written atomically.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import numpy as np

from jaxbreak.core.files import atomic_path
from jaxbreak.io.geometry import SceneGeometry, rotation_matrices, wall_surfaces

__all__ = ["write_vtk", "write_vtk_runs", "write_pvd", "read_pvd", "export_result_vtk", "PARTICLE_FIELDS"]

#: per-particle arrays and their SI units (documented in docs/results_format.md too)
PARTICLE_FIELDS = {"id": "1", "shape_id": "1", "size_class": "1", "level": "1", "mass": "kg", "position": "m",
                   "velocity": "m/s", "angular_velocity": "rad/s", "compressive_force": "N", "radius": "m"}


def _folder(folder) -> str:
    folder = os.fspath(folder)
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise ValueError(f"vtk: {folder!r} exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(folder))
    if not os.path.isdir(parent):
        raise ValueError(f"vtk: cannot make folder {folder!r}: {parent!r} does not exist")
    os.makedirs(folder, exist_ok=True)
    return folder


def write_pvd(path, entries) -> str:
    """Write a ParaView collection: ``entries`` is a list of (time [s], file name relative to
    the .pvd's folder).  Written atomically.  Returns the path."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, name in entries:
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0", file=name)
    ET.indent(root)
    with atomic_path(path, ".pvd") as tmp:
        ET.ElementTree(root).write(tmp, xml_declaration=True, encoding="utf-8")
    return os.fspath(path)


def read_pvd(path) -> list[tuple[float, str]]:
    """(time, file) of every data set of a ``.pvd`` collection, in file order."""
    root = ET.parse(path).getroot()
    return [(float(d.get("timestep")), d.get("file")) for d in root.iter("DataSet")]


def _write_mesh(path, mesh) -> None:
    import meshio

    with atomic_path(path, ".vtu") as tmp:
        meshio.write(tmp, mesh, file_format="vtu")


def _take(frames, key, k, replicate, batched):
    x = np.asarray(frames[key][k])
    return x[replicate] if batched else x


def _extra(final, name, replicate, batched, capacity, ndim):
    """A final-state field ((C,) or (C, 3)) for the last frame, or None."""
    if final is None:
        return None
    x = final.get(name) if isinstance(final, dict) else getattr(final, name, None)
    if x is None:
        return None
    x = np.asarray(x)
    if batched and x.ndim == ndim + 1:
        x = x[replicate]
    return x if x.ndim == ndim and x.shape[0] == capacity else None


def _box(geometry: SceneGeometry, frames, batched, replicate):
    """Where unbounded planes are drawn: the domain, else the particles' extent (all
    frames) together with the walls' reference points, padded."""
    if geometry.domain is not None:
        return np.asarray(geometry.domain, np.float64)
    pos = np.asarray(frames["position"], np.float64)
    alive = np.asarray(frames["alive"], bool)
    if batched:
        pos, alive = pos[:, replicate], alive[:, replicate]
    pts = [pos[alive]] if alive.any() else []
    pts += [np.asarray(w.point, np.float64)[None] for w in geometry.walls if w.kind == "plane"]
    pts = np.concatenate(pts) if pts else np.zeros((1, 3))
    lo, hi = pts.min(0), pts.max(0)
    rmax = max([s.radius for s in geometry.shapes] or [0.0])
    pad = max(0.1 * float(np.max(hi - lo)), 4 * rmax, 1e-3)
    return np.stack([lo - pad, hi + pad])


def write_walls_vtu(path, geometry: SceneGeometry, box, time: float | None = None) -> str | None:
    """The walls as triangles (see the module doc), at ``time`` [s] (None: as built);
    None (nothing written) without walls."""
    import meshio

    if not geometry.walls:
        return None
    pts, tris, owner = wall_surfaces(geometry.walls, box, time=time)
    per_wall = lambda name, width: np.array([getattr(w, name) for w in geometry.walls], np.float64).reshape(
        -1, width)[owner]
    mats = np.array([w.material for w in geometry.walls], np.int32)[owner]
    mesh = meshio.Mesh(pts, [("triangle", tris)],
                       cell_data={"wall": [owner.astype(np.int32)], "material": [mats],
                                  "velocity": [per_wall("velocity", 3)], "translation": [per_wall("translation", 3)]})
    _write_mesh(path, mesh)
    return os.fspath(path)


def _shape_faces(geometry: SceneGeometry):
    """Per shape: (body vertices actually used by faces, faces re-indexed to them)."""
    out = []
    for s in geometry.shapes:
        if s.is_sphere or len(s.faces) == 0:
            out.append(None)
            continue
        used, inverse = np.unique(np.asarray(s.faces).reshape(-1), return_inverse=True)
        out.append((np.asarray(s.vertices, np.float64)[used], inverse.reshape(-1, 3)))
    return out


def write_vtk(folder, frames: dict, geometry: SceneGeometry, *, final=None, replicate: int = 0) -> dict:
    """Write the frames (the runner's ``SimulationResult.frames``, or a result file's) as a
    ParaView time series in ``folder`` (made if missing; see the module doc).

    ``final``: the final :class:`~jaxbreak.world.state.ParticleState` (or a dict of its
    arrays) whose angular velocity and compressive force go into the last frame.  Frames of
    replicates (a batched run) are written for ``replicate``.  Returns the paths written:
    {"particles": .pvd or None, "spheres": .pvd or None, "walls": .vtu, .pvd (walls that
    move or open) or None, "frames": n}.
    """
    import meshio

    folder = _folder(folder)
    pos_all = np.asarray(frames["position"])
    batched = pos_all.ndim == 4
    if batched and not (0 <= int(replicate) < pos_all.shape[1]):
        raise ValueError(f"replicate must be in 0..{pos_all.shape[1] - 1}, got {replicate!r}")
    n_frames, capacity = pos_all.shape[0], pos_all.shape[-2]
    n_shapes = len(geometry.shapes)
    is_sphere = np.array([s.is_sphere for s in geometry.shapes], bool)
    radius = np.array([s.radius for s in geometry.shapes], np.float64)
    size_class = geometry.size_class_ids()
    faces = _shape_faces(geometry)
    sid_all = np.asarray(frames["shape_id"])
    alive_all = np.asarray(frames["alive"], bool)
    if sid_all.size and (sid_all.min() < 0 or sid_all.max() >= n_shapes):
        raise ValueError(f"frames refer to shape ids up to {int(sid_all.max())} but the geometry has {n_shapes} shapes")
    any_poly = bool(np.any(alive_all & ~is_sphere[sid_all])) if n_frames else False
    any_sphere = bool(np.any(alive_all & is_sphere[sid_all])) if n_frames else False
    times = np.asarray(frames["time"], np.float64)
    if batched and times.ndim == 2:
        times = times[:, replicate]
    poly_entries, sphere_entries = [], []
    for k in range(n_frames):
        t = float(times[k])
        alive = _take(frames, "alive", k, replicate, batched).astype(bool)
        sid = _take(frames, "shape_id", k, replicate, batched).astype(np.int64)
        pos = _take(frames, "position", k, replicate, batched).astype(np.float64)
        quat = _take(frames, "orientation", k, replicate, batched).astype(np.float64)
        data = {"id": np.arange(capacity, dtype=np.int32), "shape_id": sid.astype(np.int32),
                "size_class": size_class[sid].astype(np.int32),
                "level": (_take(frames, "level", k, replicate, batched).astype(np.int32) if "level" in frames
                          else np.ones(capacity, np.int32)),
                "mass": _take(frames, "mass", k, replicate, batched).astype(np.float64), "position": pos,
                "velocity": _take(frames, "velocity", k, replicate, batched).astype(np.float64)}
        for name, width in (("angular_velocity", 3), ("compressive_force", 0)):
            x = (_take(frames, name, k, replicate, batched) if name in frames else
                 _extra(final, name, replicate, batched, capacity, 2 if width else 1) if k == n_frames - 1 else None)
            shape = (capacity, width) if width else (capacity,)
            data[name] = np.full(shape, np.nan) if x is None else np.asarray(x, np.float64).reshape(shape)
        if any_poly:
            sel = np.nonzero(alive & ~is_sphere[sid])[0]
            sel = sel[np.argsort([len(faces[s][0]) for s in sid[sel]], kind="stable")]   # see below
            rot = rotation_matrices(quat[sel])
            points, cells, base = [], [], 0
            for n, i in enumerate(sel):
                verts, tri = faces[sid[i]]
                points.append(pos[i] + verts @ rot[n].T)
                cells.append(list(tri + base))
                base += len(verts)
            # meshio groups polyhedra by vertex count on reading: cells sorted by vertex
            # count keep the cell data in order for its reader too
            blocks = _polyhedron_blocks(cells)
            mesh = meshio.Mesh(np.concatenate(points) if points else np.zeros((0, 3)), blocks,
                               cell_data={key: _split(v[sel], blocks) for key, v in data.items()} if blocks else {})
            name = f"particles_{k:05d}.vtu"
            _write_mesh(os.path.join(folder, name), mesh)
            poly_entries.append((t, name))
        if any_sphere:
            sel = np.nonzero(alive & is_sphere[sid])[0]
            point_data = {key: v[sel] for key, v in data.items()}
            point_data["radius"] = radius[sid[sel]]
            cells = [("vertex", np.arange(len(sel)).reshape(-1, 1))] if len(sel) else []
            mesh = meshio.Mesh(pos[sel], cells, point_data=point_data)
            name = f"spheres_{k:05d}.vtu"
            _write_mesh(os.path.join(folder, name), mesh)
            sphere_entries.append((t, name))
    box = _box(geometry, frames, batched, replicate)
    out = {"particles": None, "spheres": None, "frames": n_frames}
    if geometry.walls and geometry.walls_change:   # the walls of each frame, at its time
        entries = [(float(times[k]), f"walls_{k:05d}.vtu") for k in range(n_frames)]
        for t, name in entries:
            write_walls_vtu(os.path.join(folder, name), geometry, box, time=t)
        out["walls"] = write_pvd(os.path.join(folder, "walls.pvd"), entries)
    else:
        out["walls"] = write_walls_vtu(os.path.join(folder, "walls.vtu"), geometry, box)
    if poly_entries:
        out["particles"] = write_pvd(os.path.join(folder, "particles.pvd"), poly_entries)
    if sphere_entries:
        out["spheres"] = write_pvd(os.path.join(folder, "spheres.pvd"), sphere_entries)
    return out


def write_vtk_runs(folder, frames: dict, geometry: SceneGeometry, *, final=None) -> dict:
    """:func:`write_vtk` for a run or a batch of replicates: one run (or a batch of one) is
    written into ``folder`` itself, replicate r of a larger batch into
    ``folder/replicate_<rrr>``.  Returns {"folder": folder, "replicates": R, "frames": n}."""
    folder = _folder(folder)
    pos = np.asarray(frames["position"])
    n_rep = pos.shape[1] if pos.ndim == 4 else 1
    for r in range(n_rep):
        target = folder if n_rep == 1 else os.path.join(folder, f"replicate_{r:03d}")
        write_vtk(target, frames, geometry, final=final, replicate=r)
    return {"folder": os.fspath(folder), "replicates": n_rep, "frames": int(pos.shape[0])}


def _polyhedron_blocks(cells):
    """meshio cell blocks "polyhedron<V>" of consecutive cells with V vertices each."""
    blocks = []
    for faces in cells:
        n = len(np.unique(np.concatenate(faces))) if faces else 0
        key = f"polyhedron{n}"
        if blocks and blocks[-1][0] == key:
            blocks[-1][1].append(faces)
        else:
            blocks.append((key, [faces]))
    return blocks


def _split(values, blocks):
    out, start = [], 0
    for _, cells in blocks:
        out.append(values[start:start + len(cells)])
        start += len(cells)
    return out


def export_result_vtk(path, folder) -> dict:
    """Convert a result file (:func:`jaxbreak.io.results.write_result`) to a ParaView time
    series in ``folder`` (see :func:`write_vtk_runs`)."""
    from jaxbreak.io.results import read_result

    data = read_result(path)
    if data["geometry"] is None or not data["geometry"].shapes:
        raise ValueError(f"{os.fspath(path)!r} holds no shape geometry: it cannot be drawn")
    if "position" not in data["frames"]:
        raise ValueError(f"{os.fspath(path)!r} holds no frames")
    return write_vtk_runs(folder, data["frames"], data["geometry"], final=data.get("final_state"))

