"""Pictures, written atomically: particle snapshots, the pattern library (paper Fig. 2), wall
impact spectra and walls coloured by impacts or breakage events."""
from __future__ import annotations


import numpy as np

from jaxbreak.breakage.library import PatternLibrary
from jaxbreak.core.files import save_png
from jaxbreak.core.validation import finite_number as _finite

__all__ = ["snapshot_png", "snapshot3d_png", "snapshot3d_polygons", "plot_library", "impact_spectra_png",
           "wall_map_png", "wall_values_by_triangle"]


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
    save_png(fig, path)


def _sphere_mesh(radius: float, n_lon: int = 10, n_lat: int = 6):
    """A coarse UV sphere (drawing only): vertices (V, 3) [m], outward triangles (T, 3)."""
    lat = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack([np.sin(lat)[:, None] * np.cos(lon), np.sin(lat)[:, None] * np.sin(lon),
                     np.cos(lat)[:, None] * np.ones_like(lon)], -1).reshape(-1, 3)
    verts = radius * np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    faces = []
    last = len(verts) - 1
    for j in range(n_lon):
        faces.append([0, 1 + j, 1 + (j + 1) % n_lon])
        b = 1 + (n_lat - 2) * n_lon
        faces.append([last, b + (j + 1) % n_lon, b + j])
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
            faces += [[a, a + n_lon, b], [b, a + n_lon, b + n_lon]]
    return verts, np.asarray(faces, np.int64)


def snapshot3d_polygons(geometry, position, orientation, shape_id, alive, *, box=None, time: float | None = None):
    """What :func:`snapshot3d_png` draws, as data: every live particle as its polyhedron
    (spheres as a coarse 100-triangle mesh on their radius) at its pose, and the walls.

    Args:
      geometry: :class:`~jaxbreak.io.geometry.SceneGeometry` of the scene.
      position (C, 3) [m], orientation (C, 4) unit quaternions, shape_id (C,), alive (C,).
      box: (2, 3) [m] region for clipping unbounded planes; default: the live particles'
        bounding box grown by its largest side / 4 (at least 0.05 m), with every bounded
        wall (rectangle, mesh) inside the region drawn whole.
      time: [s] of the state: moving walls drawn where they are then, opened gates left
        out (:func:`jaxbreak.io.geometry.placed_walls`); None: the walls as built.
    Returns dict: ``triangles`` (T, 3, 3) [m] of the particles, ``owner`` (T,) particle slot,
    ``group`` (T,) colour group (size-class index, or shape id where the shapes have no
    class), ``labels`` (names of the groups), ``walls`` (W, 3, 3) [m] wall triangles,
    ``wall_owner`` (W,) wall index, ``box`` (2, 3) the drawn region (walls that miss it left out).
    """
    from jaxbreak.io.geometry import placed_walls, pose_vertices, wall_surfaces

    pos = np.asarray(position, np.float64).reshape(-1, 3)
    quat = np.asarray(orientation, np.float64).reshape(-1, 4)
    sid = np.asarray(shape_id).reshape(-1).astype(int)
    live = np.flatnonzero(np.asarray(alive).reshape(-1))
    classes = geometry.size_class_ids()
    by_class = bool(len(classes)) and bool(np.all(classes[np.unique(sid[live])] >= 0)) if len(live) else False
    labels = list(geometry.class_names) if by_class else [s.name for s in geometry.shapes]
    meshes = {}
    tris, owner, group = [], [], []
    for i in live:
        k = sid[i]
        if k not in meshes:
            s = geometry.shapes[k]
            meshes[k] = _sphere_mesh(s.radius) if s.is_sphere or not len(s.vertices) else (s.vertices, s.faces)
        verts, faces = meshes[k]
        t = pose_vertices(verts, pos[i], quat[i])[faces]
        tris.append(t)
        owner.append(np.full(len(t), i))
        group.append(np.full(len(t), classes[k] if by_class else k))
    tris = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
    owner = np.concatenate(owner) if owner else np.zeros(0, int)
    group = np.concatenate(group) if group else np.zeros(0, int)
    if box is None:
        if len(tris):
            lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        else:
            lo, hi = -np.full(3, 0.5), np.full(3, 0.5)
        pad = max(float(np.max(hi - lo)) / 4, 0.05)
        lo, hi = lo - pad, hi + pad
        for _, w in placed_walls(geometry.walls, time):     # bounded walls near the particles are drawn whole
            if w.kind == "mesh":
                pts = np.asarray(w.triangles).reshape(-1, 3)
            elif np.all(np.isfinite(w.half_extents)):
                hu, hv = w.half_extents
                pts = np.array([w.point + a * hu * w.u_axis + b * hv * w.v_axis for a in (-1, 1) for b in (-1, 1)])
            else:
                continue
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
        if geometry.domain is not None:
            lo, hi = np.maximum(lo, geometry.domain[0]), np.minimum(hi, geometry.domain[1])
        box = np.stack([lo, hi])
    box = np.asarray(box, np.float64).reshape(2, 3)
    points, wtri, wown = wall_surfaces(geometry.walls, box, time=time)
    walls = points[wtri] if len(wtri) else np.zeros((0, 3, 3))
    # walls that miss the region (a side wall beyond it) are not drawn
    tol = 1e-9 * max(float(np.max(box[1] - box[0])), 1.0)
    near = np.all((walls >= box[0] - tol) & (walls <= box[1] + tol), axis=-1).any(-1)
    return {"triangles": tris, "owner": owner, "group": group, "labels": labels,
            "walls": walls[near], "wall_owner": wown[near], "box": box}


def snapshot3d_png(path: str, geometry, position, orientation, shape_id, alive, *, title: str = "",
                   box=None, elev: float = 25.0, azim: float = -60.0, dpi: int = 110,
                   size: float = 6.5, time: float | None = None) -> str:
    """A 3-D snapshot (matplotlib mplot3d): every live particle drawn as its polyhedron,
    coloured by size class (legend), shaded by a fixed light, with the plate and walls as
    translucent grey surfaces (unbounded planes clipped to ``box``, see
    :func:`snapshot3d_polygons`).  Back faces are culled; particles and walls are one
    collection, so matplotlib depth-sorts them together.  Written atomically; returns the path.

    Args: as :func:`snapshot3d_polygons`; ``elev``, ``azim`` the view [degrees]; ``size``
    the figure side [inch].
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    d = snapshot3d_polygons(geometry, position, orientation, shape_id, alive, box=box, time=time)
    e, a = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    light = np.array([0.4, -0.5, 0.77])
    light /= np.linalg.norm(light)
    cmap = plt.get_cmap("tab10")
    tri = d["triangles"]
    polys, colours = [], []
    if len(tri):
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        front = normal @ eye > 0.0
        shade = 0.45 + 0.55 * np.clip(normal[front] @ light, 0.0, 1.0)
        base = np.array([cmap(int(g) % 10)[:3] for g in range(len(d["labels"]))])[d["group"][front]]
        polys.extend(tri[front])
        colours.extend(np.concatenate([np.clip(base * shade[:, None], 0, 1), np.ones((len(base), 1))], 1))
    walls = d["walls"]
    if len(walls):
        polys.extend(walls)
        colours.extend([(0.55, 0.57, 0.6, 0.18)] * len(walls))
    fig = plt.figure(figsize=(size, size))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    if polys:
        edges = [c if c[3] == 1 else (0.3, 0.3, 0.35, 0.35) for c in colours]
        ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=edges, linewidths=0.2))
    lo, hi = d["box"]
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-9)))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
    used = sorted(set(d["group"].tolist()))
    if used:
        ax.legend(handles=[Patch(color=cmap(g % 10), label=str(d["labels"][g])) for g in used],
                  title="size class" if geometry.class_names else "shape", loc="upper left", fontsize=8)
    ax.set_title(title)
    return save_png(fig, path, dpi=dpi)


def plot_library(library: PatternLibrary, path, *, shape=0, explode: float | None = None,
                 dpi: int = 110, panel_size: float = 3.2) -> str:
    """PNG like the paper's Fig. 2: a shape and its pattern for every finer class.

    One 3-D panel for the shape (default the initial particle) and one per pattern, each
    fragment in its own colour, drawn at its pose plus ``explode`` [m] more along the
    centroid direction (default 10 % of the shape radius, as Fig. 2's +2 mm on 40 mm;
    display only, the library is not changed).  Written atomically.  Returns the path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    k = library.shape_index(shape)
    root = library.shapes[k]
    extra = 0.1 * root.template.radius if explode is None else _finite(explode, "explode")
    pats = [p for p in library.patterns if p.parent == k]
    if not pats:
        raise ValueError(f"shape {root.name!r} has no patterns to plot")
    fig = plt.figure(figsize=(panel_size * (1 + len(pats)), panel_size + 0.4))
    cmap = plt.get_cmap("tab20")
    light = np.array([0.4, -0.5, 0.77])
    light /= np.linalg.norm(light)
    elev, azim = np.radians(20.0), np.radians(-60.0)
    eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    lim = 1.02 * (root.template.radius + max(extra, 0.0) + abs(library.explosion_offset) * library.levels)

    def draw(ax, solids, title):
        polys, colours = [], []
        for n, (verts, faces) in enumerate(solids):
            tri = verts[faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
            front = normal @ eye > 0.0  # convex solids: back faces are hidden anyway
            shade = 0.45 + 0.55 * np.clip(normal[front] @ light, 0.0, 1.0)
            base = np.array(cmap(n % 20)[:3])
            polys.extend(tri[front])
            colours.extend(np.clip(base[None] * shade[:, None], 0, 1))
        # edges in the face colour hide the anti-aliasing seams between triangles
        ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=colours, linewidths=0.3))
        ax.set_xlim(-lim, lim), ax.set_ylim(-lim, lim), ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1), zoom=1.3)
        ax.view_init(elev=20.0, azim=-60.0)
        ax.set_axis_off()
        ax.set_title(title, fontsize=9)

    ax = fig.add_subplot(1, 1 + len(pats), 1, projection="3d")
    mass_g = 1e3 * library.density * root.template.volume
    draw(ax, [(root.template.vertices, root.template.faces)], f"{root.name}\n{root.size_class} mm, {mass_g:.1f} g")
    for n, p in enumerate(pats):
        solids = []
        for f, t, r in zip(p.fragments, p.translations, p.rotations):
            tmpl = library.shapes[int(f)].template
            dist = np.linalg.norm(t)
            shift = extra * t / dist if dist > 0 else np.zeros(3)
            solids.append((t + shift + tmpl.vertices @ r.T, tmpl.faces))
        ax = fig.add_subplot(1, 1 + len(pats), 2 + n, projection="3d")
        draw(ax, solids, f"{library.size_classes[p.class_index]} mm\n{p.n_fragments} fragments ({p.kind})")
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.86, wspace=0.0)
    return save_png(fig, path, dpi=dpi)


#: the three impact spectra of :func:`impact_spectra_png`: summary key, axis label, edges key
_SPECTRA = (("normal_energy_J_histogram", "normal impact energy ½ m v_n² [J]", "edges_J"),
            ("tangential_energy_J_histogram", "tangential impact energy ½ m v_t² [J]", "edges_J"),
            ("normal_specific_energy_J_per_kg_histogram", "normal specific energy v_n²/2 [J/kg]", "edges_J_per_kg"))


def impact_spectra_png(path: str, wall_impacts: dict, *, title: str = "", dpi: int = 110) -> str:
    """Impact energy spectra per wall (what Rocky and EDEM call collision statistics): one
    panel each for the normal and the tangential impact energy [J] and the normal specific
    energy [J/kg] (the paper's Eq. 6), impacts per bin as a step line per wall group on a
    logarithmic energy axis; the legend gives each group's impacts and breakage events.
    Bins below the first and above the last edge are drawn at the ends.  Written atomically.

    Args: ``wall_impacts``: the ``wall_impacts`` summary of a scene with impact statistics
    (:func:`jaxbreak.scenes.chute.wall_impact_summary`)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    groups = {k: g for k, g in wall_impacts.items() if "n_impacts" in g}
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, (key, label, edges_key) in zip(axes, _SPECTRA):
        for name, g in groups.items():
            h = g.get(key)
            if h is None or not g["n_impacts"]:
                continue
            edges = np.asarray(h[edges_key], np.float64)
            counts = np.concatenate([[h["below_first_edge"]], h["counts"], [h["above_last_edge"]]])
            # the open end bins drawn one bin wide past the ends
            lo, hi = edges[0] ** 2 / edges[1], edges[-1] ** 2 / edges[-2]
            ax.stairs(counts, np.concatenate([[lo], edges, [hi]]),
                      label=f"{name}: {g['n_impacts']} impacts, {g['n_breakage_events']} breakages")
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("impacts per bin")
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        axes[0].legend(fontsize=7, loc="upper left")
    else:
        for ax in axes:
            ax.text(0.5, 0.5, "no wall impacts", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path, dpi=dpi)


def wall_values_by_triangle(geometry, values, wall_owner) -> np.ndarray:
    """(T,) the per-wall ``values`` ((W,) in the wall table's order: planes first, then
    mesh patches — the impact statistics' wall axis) of drawn wall triangles whose
    ``wall_owner`` (T,) is an index into ``geometry.walls``."""
    order = [k for k, w in enumerate(geometry.walls) if w.kind == "plane"] + [
        k for k, w in enumerate(geometry.walls) if w.kind == "mesh"]
    table = np.empty(len(geometry.walls), int)
    table[order] = np.arange(len(order))
    return np.asarray(values, np.float64)[table[np.asarray(wall_owner, int)]]


def wall_map_png(path: str, geometry, panels: dict, *, title: str = "", box=None, elev: float = 25.0,
                 azim: float = -60.0, dpi: int = 110, time: float | None = None) -> str:
    """The walls coloured by per-wall values, one 3-D panel per entry of ``panels``
    (label -> (W,) values in the wall table's order, e.g. impacts and breakage events per
    wall and mesh patch), each with its colour bar (logarithmic where the values span a
    decade or more); walls with 0 drawn light grey.  ``box``
    (2, 3) [m]: the drawn region (default: every bounded wall's extent).  Written atomically."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from jaxbreak.io.geometry import placed_walls, wall_surfaces

    if box is None:
        pts = []
        for _, w in placed_walls(geometry.walls, time):
            if w.kind == "mesh":
                pts.append(np.asarray(w.triangles).reshape(-1, 3))
            elif np.all(np.isfinite(w.half_extents)):
                hu, hv = w.half_extents
                pts.append(np.array([w.point + a * hu * w.u_axis + b * hv * w.v_axis for a in (-1, 1) for b in (-1, 1)]))
        pts = np.concatenate(pts) if pts else np.array([[-0.5] * 3, [0.5] * 3])
        box = np.stack([pts.min(0), pts.max(0)])
    box = np.asarray(box, np.float64).reshape(2, 3)
    points, tri, owner = wall_surfaces(geometry.walls, box, time=time)
    polys = points[tri] if len(tri) else np.zeros((0, 3, 3))
    fig = plt.figure(figsize=(6.5 * max(len(panels), 1), 6.5))
    for i, (label, values) in enumerate(panels.items()):
        ax = fig.add_subplot(1, max(len(panels), 1), i + 1, projection="3d")
        v = wall_values_by_triangle(geometry, values, owner) if len(tri) else np.zeros(0)
        top = max(float(v.max()) if len(v) else 0.0, 1.0)
        cmap = plt.get_cmap("viridis")
        # counts spanning decades (a belt's hundreds of impacts, a plate's few): a log scale
        norm = matplotlib.colors.LogNorm(1.0, top) if top >= 10 else plt.Normalize(0.0, top)
        colours = [(0.85, 0.85, 0.87, 0.35) if x <= 0 else (*cmap(norm(max(x, 1.0 if top >= 10 else x)))[:3], 0.9)
                   for x in v]
        if len(polys):
            ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=(0.3, 0.3, 0.35, 0.3),
                                                 linewidths=0.2))
        lo, hi = box
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-9)))
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=norm)
        fig.colorbar(sm, ax=ax, shrink=0.6, label=label)
        ax.set_title(label)
    fig.suptitle(title)
    return save_png(fig, path, dpi=dpi)
